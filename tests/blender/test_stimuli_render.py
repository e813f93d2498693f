"""Rendering a MUSHRA-style study (addon/batch.py stimuli): every planned video exists, is
complete (streams, length), carries only its blinded id in its name, and a re-run resumes."""

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from ddcccae_core import study as stimuli
from ddcccae_core.study import video
from tests.blender.build_options import AUDASPACE
from tests.support import BATCH, batch, study_plan



def _plan(with_audio: bool) -> str:
    return study_plan(name="ci", seed=11, with_audio=with_audio, attention=1)


def _renderers(pid: int) -> list[int]:
    """The renderer processes ``batch.py stimuli`` (process ``pid``) has started."""
    kids = Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
    found = []
    for kid in kids:
        with contextlib.suppress(OSError):
            if b"render-job" in Path(f"/proc/{kid}/cmdline").read_bytes():
                found.append(int(kid))
    return found


def _cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime + stime


def _complete(out: Path, plan: Path) -> int:
    jobs = stimuli.expand(stimuli.load_plan(plan)).jobs
    return sum(video.is_complete(out / j["output"], duration_s=1.25, with_audio=AUDASPACE, fps=20) for j in jobs)


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    """The study rendered as a researcher's run may go: a renderer dies (SIGABRT, as glibc's
    ``free(): corrupted unsorted chunks`` abort does) and its job is retried; Ctrl-C stops the
    study after its first video, leaving no partial file and no temporary folder; the same
    command then resumes and renders the rest."""
    folder = tmp_path_factory.mktemp("study")
    plan = folder / "plan.toml"
    plan.write_text(_plan(AUDASPACE))
    out = folder / "out"
    systmp = folder / "systmp"
    systmp.mkdir()
    proc = subprocess.Popen([sys.executable, str(BATCH), "stimuli", str(plan), "--out", str(out), "--jobs", "2"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=dict(os.environ, TMPDIR=str(systmp)))
    try:
        deadline = time.monotonic() + 300
        while not _renderers(proc.pid) and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.1)
        victim = _renderers(proc.pid)[0]
        # Past the interpreter's start (faulthandler is on from PYTHONFAULTHANDLER, ~0.02 s of
        # CPU) and inside its import or render (importing bpy alone takes more): CPU time, not
        # a fixed wait, which on a fast machine could outlast the whole 25-frame job.
        while _cpu_seconds(victim) < 0.1 and time.monotonic() < deadline:
            time.sleep(0.01)
        os.kill(victim, signal.SIGABRT)
        lines = []
        for line in proc.stdout:
            lines.append(line)
            if " done in " in line:  # the first video is there: interrupt the rest
                break
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=30)
        lines += proc.stdout.readlines()
        stderr = proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
    first_run = "".join(lines)
    assert proc.returncode == 130, first_run[-3000:] + stderr[-3000:]
    assert stderr.strip().splitlines()[-1] == "interrupted" and "Traceback" not in stderr
    assert "renderer died (SIGABRT)" in first_run and "retrying (2 of 3)" in first_run
    assert "Fatal Python error: Aborted" in first_run  # its stderr tail, with the Python line it was on
    assert not list((out / ".partial").glob("*")) and not list(systmp.iterdir())
    rendered = _complete(out, plan)
    assert rendered >= 1
    done = batch("stimuli", str(plan), "--out", str(out), "--jobs", "2")
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    assert f"{rendered} already complete, {10 - rendered} to render" in done.stdout
    return plan, out, done.stdout


def test_every_planned_video_is_complete_and_blinded(study):
    plan, out, stdout = study
    expected = stimuli.expand(stimuli.load_plan(plan))
    assert len(expected.jobs) == 2 * 4 + 2  # segments × conditions + attention checks
    videos = sorted(p.name for p in (out / "videos").iterdir())
    assert videos == sorted(f"{j['id']}.mp4" for j in expected.jobs)
    key = json.loads((out / "key.json").read_text())
    conditions = {"N", "M", "SB", "MP"}
    for job in expected.jobs:
        path = out / job["output"]
        assert not any(c in path.stem for c in ("N_", "SB", "mean", "natural"))  # only the id
        streams = video.probe(path)
        assert streams["video"]["codec_name"] == "h264"
        assert (streams["video"]["width"], streams["video"]["height"]) == (160, 90)
        assert streams["video"]["duration"] == pytest.approx(1.25, abs=0.06)
        assert ("audio" in streams) == AUDASPACE
        assert key["stimuli"][job["id"]]["condition"] in conditions
    assert "[10/10]" in stdout and "left" in stdout  # progress across the study


def test_rerun_skips_complete_videos_and_redoes_a_broken_one(study):
    plan, out, _ = study
    jobs = stimuli.read_jobs(out / "jobs.json")
    broken = out / jobs[3]["output"]
    broken.write_bytes(broken.read_bytes()[:2000])  # an interrupted, truncated file
    done = batch("stimuli", str(plan), "--out", str(out))
    assert done.returncode == 0, done.stderr[-2000:]
    assert "9 already complete, 1 to render" in done.stdout
    assert video.is_complete(broken, duration_s=1.25, with_audio=AUDASPACE, fps=20)


def test_shards_cover_the_plan_exactly(study, tmp_path):
    plan, out, _ = study
    jobs = stimuli.read_jobs(out / "jobs.json")
    # Rendering shard 2/3 into the finished folder renders nothing and says so.
    done = batch("stimuli", str(plan), "--out", str(out), "--shard", "2/3")
    assert done.returncode == 0 and f"{len(stimuli.shard(jobs, 2, 3))} already complete" in done.stdout
    ids = [j["id"] for i in (1, 2, 3) for j in stimuli.shard(jobs, i, 3)]
    assert sorted(ids) == sorted(j["id"] for j in jobs)


def test_bad_plan_exits_with_one_line(tmp_path):
    plan = tmp_path / "bad.toml"
    plan.write_text("[study]\nname = 'x'\n")
    done = batch("stimuli", str(plan), "--out", str(tmp_path / "o"))
    assert done.returncode == 2  # a mistake in the plan
    assert done.stderr.strip().startswith("error:") and len(done.stderr.strip().splitlines()) == 1


def test_every_condition_of_a_segment_gets_one_camera_that_holds_head_and_hands(extension, tmp_path):
    """Framing (docs/stimuli.md): each segment's camera is framed on its captured motions,
    the same for every condition (attention checks too), and the character's head and hands
    stay in the picture in every frame of every condition."""
    import bpy
    import numpy as np
    from bpy_extras.object_utils import world_to_camera_view
    from mathutils import Vector

    stimuli_render = extension.module("addon.stimuli_render")
    render = extension.module("addon.render")
    plan = tmp_path / "plan.toml"
    plan.write_text(_plan(False))
    study = stimuli.expand(stimuli.load_plan(plan))
    cameras: dict[str, list] = {}
    for job in study.jobs:
        stage = stimuli_render.stage_job(job)
        scene, cam = stage.scene, stage.camera
        scene.render.resolution_x, scene.render.resolution_y = job["render"]["resolution"]
        segment = study.key["stimuli"][job["id"]]["segment"]
        cameras.setdefault(segment, []).append((job["id"], [tuple(r) for r in cam.matrix_world], cam.data.lens))
        meshes = render.character_meshes(stage.armature, scene, bpy.context.view_layer)
        assert "pCube4" not in {m.name for m in meshes} and len(meshes) > 40
        lowest = 1.0
        for frame in range(1, stage.n_frames + 1):
            scene.frame_set(frame)
            depsgraph = bpy.context.evaluated_depsgraph_get()
            for obj in meshes:
                ev = obj.evaluated_get(depsgraph)
                corners = [ev.matrix_world @ Vector(c) for c in ev.bound_box]  # the part's box
                uv = np.array([tuple(world_to_camera_view(scene, cam, c))[:2] for c in corners])
                assert uv.min() >= 0.0 and uv.max() <= 1.0, (job["id"], frame, obj.name, uv.min(0), uv.max(0))
                lowest = min(lowest, uv[:, 1].min())
        assert lowest < 0.5  # framed on the upper body, not on a far-away box around it
    assert len(cameras) == 2
    for segment, seen in cameras.items():
        first = seen[0]
        for vid, matrix, lens in seen[1:]:
            assert np.allclose(matrix, first[1], atol=1e-6) and lens == first[2], (segment, vid)
