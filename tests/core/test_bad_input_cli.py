"""Bad input, failed writes and Ctrl-C on ``python -m ddcccae_core``: one line, exit 2, nothing lost.

The cases (``bad_input_cases.CASES``, one per mistake or hostile file, by entry point) run
in-process through :func:`cli.main`; the write-failure and interrupt tests need a real
process (a file-size limit, a real SIGINT) and run one each.
"""

from __future__ import annotations

import os
import resource
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import soundfile

from ddcccae_core import cli
from tests.core.bad_input_cases import CASES, SENTINEL, SPEECH, damage, plan_toml, snapshot
from tests.support import ROOT


def _leftovers(d: Path) -> list[str]:
    """Temporary or probe files a run left behind (files.atomic_path / check_output_path names)."""
    return [str(p.relative_to(d)) for p in d.rglob("*") if ".tmp" in p.name or p.name.startswith(".ddcccae-probe")]


def _error_lines(stderr: str) -> list[str]:
    return [line for line in stderr.splitlines() if line.strip()]


def test_every_entry_point_has_hostile_cases():
    per_command = Counter(c.id.split("/")[0] for c in CASES)
    commands = {"features", "positions", "analyse", "train", "export", "generate", "evaluate", "plan", "ratings"}
    assert commands <= set(per_command), commands - set(per_command)
    assert min(per_command[c] for c in commands) >= 5 and len(CASES) >= 70
    assert len({c.id for c in CASES}) == len(CASES)


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_input_gives_one_error_line_and_touches_nothing(case, tmp_path, capsys):
    d = tmp_path / "case"
    d.mkdir()
    case.setup(d)
    before = snapshot(d)
    folders = {p for p in d.rglob("*") if p.is_dir()}
    try:
        status = cli.main(case.args(d))
    except SystemExit as exc:  # argparse's own exits (usage mistakes) go through Parser.error
        status = exc.code
    err = capsys.readouterr().err
    assert status == case.expect, err
    assert "Traceback" not in err
    assert "weights_only=False" not in err  # never advise loading a file in a way that runs its code
    lines = _error_lines(err)
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    assert damage(before, snapshot(d), case.forbid) == []
    assert _leftovers(d) == []
    assert sorted(str(p) for p in d.rglob("*") if p.is_dir() and p not in folders) == []  # no new folder


# ----------------------------------------------------------------------------- failed writes


def _limit_file_size(limit: int, *, ignore_sigxfsz: bool = True):
    def preexec():  # in the child, before Python starts
        if ignore_sigxfsz:  # writes beyond `limit` fail with EFBIG instead of killing the process
            signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
    return preexec


def _run(args, **kw):
    return subprocess.run([sys.executable, "-m", "ddcccae_core", *map(str, args)], cwd=ROOT,
                          capture_output=True, text=True, timeout=120, **kw)


@pytest.mark.parametrize("output, limit, ignore_sigxfsz", [
    ("existing.bvh", 60_000, True), ("existing.npy", 20_000, True),
    ("existing.bvh", 60_000, False),  # as `prlimit --fsize=60000 ...` runs it: the CLI ignores SIGXFSZ itself
])
def test_a_write_that_fails_midway_leaves_the_old_output_intact(tmp_path, output, limit, ignore_sigxfsz):
    # 4 s of speech: an 80-frame BVH (~140 kB) or a (80, 45, 3) float32 .npy (43 kB)
    existing = tmp_path / output
    existing.write_bytes(SENTINEL)
    proc = _run(["generate", SPEECH, "-o", existing],
                preexec_fn=_limit_file_size(limit, ignore_sigxfsz=ignore_sigxfsz))
    assert proc.returncode == 2, proc.stderr
    lines = _error_lines(proc.stderr)
    assert len(lines) == 1 and lines[0].startswith(f"error: cannot write {existing}"), proc.stderr
    assert ("File too large" if output.endswith(".bvh") else "stopped short") in lines[0]
    assert existing.read_bytes() == SENTINEL
    assert _leftovers(tmp_path) == []


def test_a_plan_whose_write_fails_leaves_no_temporary_files(tmp_path):
    plan = tmp_path / "p.toml"
    plan.write_text(plan_toml())
    study = tmp_path / "study"
    study.mkdir()
    (study / "jobs.json").write_bytes(SENTINEL)  # the first file plan writes
    proc = _run(["plan", plan, "--out", study], preexec_fn=_limit_file_size(4000))
    assert proc.returncode == 2, proc.stderr
    lines = _error_lines(proc.stderr)
    assert len(lines) == 1 and lines[0].startswith("error: cannot write"), proc.stderr
    assert (study / "jobs.json").read_bytes() == SENTINEL
    assert _leftovers(tmp_path) == []
    # and without the limit the same plan writes the study
    assert _run(["plan", plan, "--out", study]).returncode == 0
    assert (study / "jobs.json").read_bytes() != SENTINEL


# ----------------------------------------------------------------------------- Ctrl-C


def _cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime + stime


def _sigint_as_in_a_terminal() -> None:
    # A test run started in the background of a script (`cmd &`, nohup) inherits SIGINT
    # ignored, and Python then keeps ignoring it; a user's terminal gives the default.
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _children_cpu_seconds() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def test_ctrl_c_exits_130_with_one_line_and_keeps_the_old_output(tmp_path):
    samples, sr = soundfile.read(SPEECH, dtype="float32")
    # What the imports and start-up cost on this machine: the same command on 1 s of speech.
    short_audio = tmp_path / "short.wav"
    soundfile.write(short_audio, samples[:sr], sr)
    before = _children_cpu_seconds()
    assert subprocess.run([sys.executable, "-m", "ddcccae_core", "generate", str(short_audio), "-o",
                           str(tmp_path / "short.npy")], cwd=ROOT, capture_output=True).returncode == 0
    start_up = _children_cpu_seconds() - before
    long_audio = tmp_path / "long.wav"
    soundfile.write(long_audio, np.tile(samples, 450), sr)  # 30 min: ~10x the start-up in CPU time
    existing = tmp_path / "existing.bvh"
    existing.write_bytes(SENTINEL)
    proc = subprocess.Popen([sys.executable, "-m", "ddcccae_core", "generate", str(long_audio), "-o", str(existing)],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=_sigint_as_in_a_terminal)
    try:
        # Interrupt once the imports are done and the generation is running: a fixed number of
        # CPU seconds would be too early on a slow machine or after the end on a fast one.
        deadline = time.monotonic() + 300
        while (_cpu_seconds(proc.pid) < start_up * 1.2 + 0.1 and proc.poll() is None
               and time.monotonic() < deadline):
            time.sleep(0.05)
        assert proc.poll() is None, "generation finished before it could be interrupted"
        sent = time.monotonic()
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)
        stopped_after = time.monotonic() - sent
    finally:
        proc.kill()
    assert proc.returncode == 130, err
    assert err == "interrupted\n"
    assert "wrote" not in out
    assert stopped_after < 15.0  # the next bytecode after the current numpy call; generous for a loaded machine
    assert existing.read_bytes() == SENTINEL
    assert _leftovers(tmp_path) == []


@pytest.mark.parametrize("argv, message", [
    (["export", "{d}/ckpt.pt", "--out", "{d}/model"], "not a checkpoint (neither a zip nor a pickle archive"),
    (["generate", "{d}/speech.wav", "--variety", "-1e30", "-o", "{d}/o.npy"], "--variety must be a number from 0 to 1, got -1e+30"),
    (["generate", "{d}/speech.wav", "--seed", "-3", "-o", "{d}/o.npy"], "--seed must be an integer from 0 to"),
    (["generate", "{d}/speech.wav", "--pause-seconds", "-inf", "-o", "{d}/o.npy"], "--pause-seconds must be a number"),
])
def test_messages_say_what_is_wrong(tmp_path, capsys, argv, message):
    (tmp_path / "ckpt.pt").write_text("just some text, not a checkpoint\n")
    (tmp_path / "speech.wav").write_bytes(SPEECH.read_bytes())
    try:
        status = cli.main([a.format(d=tmp_path) for a in argv])
    except SystemExit as exc:
        status = exc.code
    err = capsys.readouterr().err.strip().splitlines()
    assert status == 2 and len(err) == 1 and message in err[0], err
    assert not (tmp_path / "model").exists() and not (tmp_path / "o.npy").exists()
