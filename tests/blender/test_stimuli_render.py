"""Rendering a MUSHRA-style study (addon/batch.py stimuli): every planned video exists, is
complete (streams, length), carries only its blinded id in its name, and a re-run resumes."""

import json
import subprocess
import sys

import pytest

from ddcccae_core import stimuli, video
from tests.blender.build_options import AUDASPACE
from tests.support import FIXTURES, GENEA2020_FBX, ROOT

BATCH = ROOT / "addon" / "batch.py"

PLAN = """
[study]
name = "ci"
seed = 11
with_audio = {with_audio}

[render]
character = "{rig}"
resolution = [160, 90]
fps = 20
lead_in_s = 0.25

[[segments]]
audio = "{fixtures}/beat_scott/2_scott_0_1_1.wav"
bvh = "{fixtures}/beat_scott/2_scott_0_1_1.bvh"
start_s = 12.0
end_s = 13.0

[[segments]]
audio = "{fixtures}/beat_scott/2_scott_0_1_1.wav"
bvh = "{fixtures}/beat_scott/2_scott_0_1_1.bvh"
start_s = 44.0
end_s = 45.0

[[conditions]]
name = "N"
kind = "natural"

[[conditions]]
name = "M"
kind = "mismatched"

[[conditions]]
name = "SB"
kind = "model"
model = "{root}/ddcccae_core/models/default"

[[conditions]]
name = "MP"
kind = "mean_pose"

[participants]
count = 2

[attention]
per_participant = 1
"""


def _batch(*args):
    return subprocess.run([sys.executable, str(BATCH), *args], capture_output=True, text=True, timeout=900)


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    folder = tmp_path_factory.mktemp("study")
    plan = folder / "plan.toml"
    plan.write_text(PLAN.format(root=ROOT, rig=GENEA2020_FBX, fixtures=FIXTURES, with_audio=str(AUDASPACE).lower()))
    out = folder / "out"
    done = _batch("stimuli", str(plan), "--out", str(out), "--jobs", "2")
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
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
    assert "10/10" in stdout and "left" in stdout  # progress across the study


def test_rerun_skips_complete_videos_and_redoes_a_broken_one(study):
    plan, out, _ = study
    jobs = stimuli.read_jobs(out / "jobs.json")
    broken = out / jobs[3]["output"]
    broken.write_bytes(broken.read_bytes()[:2000])  # an interrupted, truncated file
    done = _batch("stimuli", str(plan), "--out", str(out))
    assert done.returncode == 0, done.stderr[-2000:]
    assert "9 already complete, 1 to render" in done.stdout
    assert video.is_complete(broken, duration_s=1.25, with_audio=AUDASPACE, fps=20)


def test_shards_cover_the_plan_exactly(study, tmp_path):
    plan, out, _ = study
    jobs = stimuli.read_jobs(out / "jobs.json")
    # Rendering shard 2/3 into the finished folder renders nothing and says so.
    done = _batch("stimuli", str(plan), "--out", str(out), "--shard", "2/3")
    assert done.returncode == 0 and f"{len(stimuli.shard(jobs, 2, 3))} already complete" in done.stdout
    ids = [j["id"] for i in (1, 2, 3) for j in stimuli.shard(jobs, i, 3)]
    assert sorted(ids) == sorted(j["id"] for j in jobs)


def test_bad_plan_exits_with_one_line(tmp_path):
    plan = tmp_path / "bad.toml"
    plan.write_text("[study]\nname = 'x'\n")
    done = _batch("stimuli", str(plan), "--out", str(tmp_path / "o"))
    assert done.returncode == 2  # a mistake in the plan
    assert done.stderr.strip().startswith("error:") and len(done.stderr.strip().splitlines()) == 1
