"""Training as a SLURM job on the real one-node cluster (``cluster``, conftest.py).

``presets/slurm/train.sbatch`` runs ``srun torchrun … -m ddcccae_core train`` with the
rendezvous from ``SLURM_*``: a 2-rank job on the tiny preset (through the feature cache and
the shared, memory-mapped streams) runs to the end and trains the model, bit for bit, that
two ranks train outside the scheduler without the cache; a job whose rank is killed mid-epoch
fails with a clear line, its last checkpoint whole, and the same job submitted again
resumes from it and finishes. Every wait has a timeout.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import torch

from ddcccae_core.research import train
from tests.support import FIXTURES, ROOT

DATA = FIXTURES / "beat_scott"
TINY = ROOT / "presets" / "train" / "tiny.toml"
SCRIPT = ROOT / "presets" / "slurm" / "train.sbatch"
#: No job here runs longer (the tiny preset trains in about 15 s on two ranks).
JOB_TIMEOUT_S = 300


def _env(cluster) -> dict:
    env = dict(cluster.env)
    env.update({"DDCCCAE_PYTHON": sys.executable, "DDCCCAE_ROOT": str(ROOT), "RANKS_PER_NODE": "2",
                "TRAIN_TIMEOUT_S": "60"})
    return env


def _submit(cluster, out: Path, config: Path = TINY, *extra) -> str:
    log = out.parent / f"{out.name}-%j.log"
    done = subprocess.run(["sbatch", "--parsable", "--nodes=1", "--cpus-per-task=2", f"--output={log}",
                           "--time=00:10:00", str(SCRIPT), "--config", str(config), "--data", str(DATA),
                           "--out", str(out), "--quiet", *map(str, extra)], capture_output=True, text=True, env=_env(cluster),
                          timeout=60, cwd=out.parent)
    assert done.returncode == 0, done.stderr
    return done.stdout.strip().split(";")[0]


def _state(cluster, job_id: str) -> str:
    return cluster.tasks(job_id).get("?", "?")


def _log(out: Path, job_id: str) -> str:
    return (out.parent / f"{out.name}-{job_id}.log").read_text(errors="replace")


def test_a_two_rank_training_job_runs_to_the_end(cluster, tmp_path, capsys):
    out = tmp_path / "run"
    t0 = time.time()
    # through the feature cache: rank 0 fills it and writes the standardised streams, both map them
    job_id = _submit(cluster, out, TINY, "--cache", tmp_path / "cache")
    states = cluster.wait(job_id, JOB_TIMEOUT_S)
    took = time.time() - t0
    log = _log(out, job_id)
    assert set(states.values()) == {"COMPLETED"}, (states, log[-3000:])
    assert "1 node(s) x 2 rank(s), 1 thread(s) per rank" in log
    ckpt = torch.load(out / train.CHECKPOINT, weights_only=True)
    assert ckpt["progress"]["stage"] == "done" and ckpt["distributed"]["world_size"] == 2
    train_log = json.loads((out / "train_log.json").read_text())
    assert train_log["world_size"] == 2 and len(train_log["rank_timing"]["dcccae"]) == 2
    assert any(p.name.startswith("streams-") for p in (tmp_path / "cache").iterdir())
    # the same two ranks outside the scheduler (train --nproc-per-node 2, no cache): the same model
    local = tmp_path / "local"
    env = {k: v for k, v in os.environ.items() if not k.startswith("SLURM_")}
    done = subprocess.run([sys.executable, "-m", "ddcccae_core", "train", "--config", str(TINY), "--data", str(DATA),
                           "--out", str(local), "--quiet", "--nproc-per-node", "2", "--threads", "1"], cwd=ROOT,
                          env=env, capture_output=True, text=True, timeout=JOB_TIMEOUT_S)
    assert done.returncode == 0, done.stderr[-2000:]
    other = torch.load(local / train.CHECKPOINT, weights_only=True)
    # the same ranks, shares, operations and gloo's sum of two: the same bits
    for k in ckpt["state"]:
        assert torch.equal(ckpt["state"][k], other["state"][k]), k
    with capsys.disabled():
        print(f"\n[slurm] 2-rank training job (tiny preset, 3 epochs per stage): {took:.1f} s from sbatch to "
              f"the end; stages " + ", ".join(f"{s} {train_log['timing'][s]['seconds']:.1f} s" for s in train.STAGES))


def _rank_process(cluster, rank: int) -> int | None:
    marker, want = f"SLURM_CONF={cluster.conf}".encode() + b"\0", f"RANK={rank}".encode()
    for pid in cluster.ours():
        try:
            env = Path(f"/proc/{pid}/environ").read_bytes().split(b"\0")
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes()
        except OSError:
            continue
        if want in env and b"ddcccae_core" in cmd and b"torch.distributed.run" not in cmd:
            return pid
    return None


def test_a_rank_killed_mid_epoch_fails_the_job_and_the_job_again_resumes(cluster, tmp_path, capsys):
    cfg = tmp_path / "long.toml"
    cfg.write_text(TINY.read_text().replace("epochs_dcccae = 3", "epochs_dcccae = 300"))
    out = tmp_path / "run"
    job_id = _submit(cluster, out, cfg)
    deadline = time.monotonic() + JOB_TIMEOUT_S
    while not (out / train.CHECKPOINT).exists():
        assert _state(cluster, job_id) in ("PENDING", "RUNNING", "CONFIGURING"), _log(out, job_id)[-3000:]
        assert time.monotonic() < deadline, "no checkpoint written"
        time.sleep(0.05)
    pid = _rank_process(cluster, 1)
    assert pid is not None
    os.kill(pid, signal.SIGKILL)  # rank 1, mid-epoch (a checkpoint every 2 epochs of 300)
    t0 = time.monotonic()
    states = cluster.wait(job_id, 120)
    stopped = time.monotonic() - t0
    log = _log(out, job_id)
    assert set(states.values()) == {"FAILED"}, (states, log[-3000:])
    mid = torch.load(out / train.CHECKPOINT, weights_only=True)  # whole: written aside and moved in
    assert mid["progress"]["stage"] == "dcccae" and 0 < mid["progress"]["epoch"] < 300

    again = _submit(cluster, out, cfg)
    states = cluster.wait(again, JOB_TIMEOUT_S)
    log = _log(out, again)
    assert set(states.values()) == {"COMPLETED"}, (states, log[-3000:])
    assert f"stage dcccae, {mid['progress']['epoch']} epochs done; written by 2 ranks, resumed on 2" in log
    final = torch.load(out / train.CHECKPOINT, weights_only=True)
    assert final["progress"]["stage"] == "done" and len(final["history"]["dcccae"]) == 300
    with capsys.disabled():
        print(f"\n[slurm] rank 1 killed at epoch {mid['progress']['epoch']}: the job ended {stopped:.1f} s later; "
              f"resubmitted, it resumed there and finished")
