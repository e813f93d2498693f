"""The style, library, variety and seed options on the batch command line (addon/batch.py
generate) and in rendered stimulus studies (addon/batch.py stimuli)."""

import json

import pytest

from ddcccae_core.matching import library
from ddcccae_core import study as stimuli
from ddcccae_core.study import video
from tests.blender.build_options import AUDASPACE
from tests.support import FIXTURES, GENEA2020_FBX, ROOT, batch

SPEECH = FIXTURES / "speech" / "arctic_a0009.wav"


@pytest.fixture(scope="module")
def pymo_library(tmp_path_factory):
    lib = library.build([FIXTURES / "pymo" / "AV_8Walk_Meredith_HVHA_Rep1.bvh"], mirror=True)
    return library.save(lib, tmp_path_factory.mktemp("lib") / "pymo.npz")


def test_generate_with_a_library_file_and_the_model_style(tmp_path, pymo_library):
    outs = {}
    for style, extra in (("matched", ["--library", str(pymo_library), "--variety", "0.8", "--seed", "4"]),
                         ("model", [])):
        out = tmp_path / f"{style}.blend"
        bvh = tmp_path / f"{style}.bvh"
        done = batch("generate", "--audio", str(SPEECH), "--rig", str(GENEA2020_FBX), "--out", str(out),
                      "--bvh", str(bvh), "--style", style, *extra)
        assert done.returncode == 0, done.stderr[-2000:]
        assert out.is_file() and bvh.is_file()
        outs[style] = bvh.read_text()
    assert outs["matched"] != outs["model"]


@pytest.mark.parametrize("flags, message", [
    (["--style", "fancy"], "style must be one of matched, model, not 'fancy'"),
    (["--library", "no such library"], "no motion library 'no such library'"),
    (["--variety", "1.5"], "variety must be a number from 0 to 1, got 1.5"),
    (["--variety", "nan"], "variety must be a number from 0 to 1, got nan"),
    (["--seed", "-3"], "seed must be an integer from 0 to 4294967295, got -3"),
    (["--pause-seconds", "0.1"], "pause_seconds must be a number from 0.3 to 10, got 0.1"),
    (["--pause-seconds", "inf"], "pause_seconds must be a number from 0.3 to 10, got inf"),
    (["--style", "model", "--library", str(library.BUNDLED_LIBRARY)], "a library is used by style 'matched' only"),
    (["--style", "model", "--library", "x.npz"], "x.npz: file not found"),
])
def test_bad_style_options_are_one_line_and_write_nothing(tmp_path, flags, message):
    out = tmp_path / "o.blend"
    done = batch("generate", "--audio", str(SPEECH), "--rig", str(GENEA2020_FBX), "--out", str(out), *flags)
    assert done.returncode == 2  # a mistake in the input (docs/blender.md, exit statuses)
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], done.stderr
    assert not out.exists()


def test_a_corrupt_library_file_is_refused_and_left_as_it_was(tmp_path):
    broken = tmp_path / "broken.npz"
    broken.write_bytes(library.BUNDLED_LIBRARY.read_bytes()[:4000])
    content = broken.read_bytes()
    out = tmp_path / "o.blend"
    done = batch("generate", "--audio", str(SPEECH), "--rig", str(GENEA2020_FBX), "--out", str(out),
                  "--library", str(broken))
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 2 and len(lines) == 1 and "broken.npz" in lines[0], done.stderr
    assert broken.read_bytes() == content and not out.exists()


PLAN = """
[study]
name = "styles"
seed = 3
with_audio = {with_audio}

[render]
character = "{rig}"
resolution = [160, 90]
fps = 20
lead_in_s = 0.25

[[segments]]
audio = "{fixtures}/beat_scott/2_scott_0_1_1.wav"
start_s = 30.0
end_s = 31.0

[[conditions]]
name = "SB"
kind = "model"
model = "{root}/ddcccae_core/models/default"
style = "model"

[[conditions]]
name = "SL"
kind = "model"
model = "{root}/ddcccae_core/models/default"
style = "matched"
library = "{library}"

[attention]
per_participant = 0
"""


def test_a_study_renders_model_and_matched_conditions(tmp_path, pymo_library):
    plan = tmp_path / "plan.toml"
    plan.write_text(PLAN.format(root=ROOT, rig=GENEA2020_FBX, fixtures=FIXTURES, library=pymo_library,
                                with_audio=str(AUDASPACE).lower()))
    out = tmp_path / "out"
    done = batch("stimuli", str(plan), "--out", str(out), "--jobs", "2", timeout=900)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    key = json.loads((out / "key.json").read_text())
    jobs = stimuli.read_jobs(out / "jobs.json")
    assert sorted(key["stimuli"][j["id"]]["condition"] for j in jobs) == ["SB", "SL"]
    for job in jobs:
        assert job["motion"]["style"] == {"SB": "model", "SL": "matched"}[key["stimuli"][job["id"]]["condition"]]
        assert video.is_complete(out / job["output"], duration_s=1.25, with_audio=AUDASPACE, fps=20)
