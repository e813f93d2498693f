"""Stimulus plans: a model condition names its style (the paper's output or motion matching) and
optionally a library, so one study compares model, matched, natural motion and the anchors."""

import numpy as np
import pytest

from ddcccae_core.motion.skeleton import JOINTS
from ddcccae_core.matching import library
from ddcccae_core import study as stimuli
from ddcccae_core.common.errors import StudyError
from tests.support import FIXTURES, GENEA2020_FBX, ROOT

WAV = FIXTURES / "beat_scott" / "2_scott_0_1_1.wav"
BVH = FIXTURES / "beat_scott" / "2_scott_0_1_1.bvh"
MODEL = ROOT / "ddcccae_core" / "models" / "default"


def _plan(tmp_path, conditions: str):
    path = tmp_path / "plan.toml"
    path.write_text(f"""
[study]
name = "styles"
seed = 5

[render]
character = "{GENEA2020_FBX}"

[[segments]]
audio = "{WAV}"
bvh = "{BVH}"
start_s = 20.0
end_s = 23.0

[[conditions]]
name = "N"
kind = "natural"
{conditions}

[attention]
per_participant = 0
""", encoding="utf-8")
    return path


def _model(name, extra=""):
    return f'\n[[conditions]]\nname = "{name}"\nkind = "model"\nmodel = "{MODEL}"\n{extra}\n'


@pytest.fixture(scope="module")
def other_library(tmp_path_factory):
    """A library of another speaker's skeleton (the PyMO capture), saved as a user would."""
    lib = library.build([FIXTURES / "pymo" / "AV_8Walk_Meredith_HVHA_Rep1.bvh"])
    return library.save(lib, tmp_path_factory.mktemp("lib") / "pymo.npz")


def test_model_and_matched_conditions_render_different_motion(tmp_path, other_library):
    plan = stimuli.load_plan(_plan(tmp_path, _model("SB", 'style = "model"') + _model("SM")
                                   + _model("SL", f'style = "matched"\nlibrary = "{other_library}"')))
    assert [(c.name, c.style, c.library) for c in plan.conditions] == [
        ("N", None, None), ("SB", "model", None), ("SM", "matched", None), ("SL", "matched", other_library)]
    jobs = {stimuli.study_key(plan)["stimuli"][j["id"]]["condition"]: j for j in stimuli.plan_jobs(plan)}
    assert jobs["SB"]["motion"]["style"] == "model" and jobs["SM"]["motion"]["library"] is None
    assert jobs["SL"]["motion"]["library"] == str(other_library)

    pos = {name: stimuli.job_positions(jobs[name]) for name in ("N", "SB", "SM", "SL")}
    n = round(jobs["SB"]["duration_s"] * 20)
    assert all(p.shape == (n, 45, 3) and np.isfinite(p).all() for p in pos.values())
    wrist = [JOINTS.index(j) for j in ("LeftHand", "RightHand")]
    spread = {k: float(p[:, wrist].std(axis=0).mean()) for k, p in pos.items()}
    # The matched output moves like capture; the model's own output barely moves (the issue's
    # 1/6 - 1/8 of natural amplitude), and the two libraries give two different motions.
    assert spread["SM"] > 2 * spread["SB"], spread
    assert np.abs(pos["SM"] - pos["SL"]).max() > 1.0


def test_a_job_list_without_style_renders_the_model_output(tmp_path):
    """Job lists written before styles existed were model-only: they stay so."""
    plan = stimuli.load_plan(_plan(tmp_path, _model("SB", 'style = "model"')))
    job = next(j for j in stimuli.plan_jobs(plan) if j["motion"]["kind"] == "model")
    old = dict(job, motion={k: v for k, v in job["motion"].items() if k not in ("style", "library")})
    np.testing.assert_array_equal(stimuli.job_positions(old), stimuli.job_positions(job))


@pytest.mark.parametrize("extra, message", [
    ('style = "fancy"', r"\[\[conditions\]\] 2 \(SB\): unknown style 'fancy' \(one of matched, model\)"),
    ("style = 3", r"\(SB\): unknown style 3"),
    ('style = "model"\nlibrary = "x.npz"', r"\(SB\): library applies to style = \"matched\" only"),
    ('library = "missing.npz"', r"\[\[conditions\]\] 2: library: file not found: .*missing.npz"),
    ("pause_seconds = 0.1", r"pause_seconds"),
    ('pause_seconds = "long"', r"pause_seconds"),
    ('rest = "yes"', r"\(SB\): rest must be true or false, got 'yes'"),
    ('style = "model"\nrest = false', r"\(SB\): rest applies to style = \"matched\" only"),
])
def test_bad_style_or_library_names_the_plan_and_condition(tmp_path, extra, message):
    path = _plan(tmp_path, _model("SB", extra))
    with pytest.raises(StudyError, match=message) as err:
        stimuli.load_plan(path)
    assert str(err.value).startswith(str(path))


def test_style_on_a_natural_condition_and_a_corrupt_library_are_refused(tmp_path):
    path = _plan(tmp_path, '\n[[conditions]]\nname = "MP"\nkind = "mean_pose"\nstyle = "matched"\n')
    with pytest.raises(StudyError, match=r"\(MP\): style applies to model conditions only, not mean_pose"):
        stimuli.load_plan(path)
    broken = tmp_path / "broken.npz"
    broken.write_bytes(library.BUNDLED_LIBRARY.read_bytes()[:3000])
    with pytest.raises(StudyError, match=r"\(SB\): library: .*broken.npz"):
        stimuli.load_plan(_plan(tmp_path, _model("SB", f'library = "{broken}"')))


def test_rest_options_reach_the_jobs_and_the_motion(tmp_path):
    plan = stimuli.load_plan(_plan(tmp_path, _model("SM") + _model("SR", "rest = false\npause_seconds = 2.0")))
    jobs = {stimuli.study_key(plan)["stimuli"][j["id"]]["condition"]: j for j in stimuli.plan_jobs(plan)}
    assert (jobs["SM"]["motion"]["rest"], jobs["SM"]["motion"]["pause_seconds"]) == (True, 0.7)
    assert (jobs["SR"]["motion"]["rest"], jobs["SR"]["motion"]["pause_seconds"]) == (False, 2.0)
    assert "rest" not in next(j for j in jobs.values() if j["motion"]["kind"] == "bvh")["motion"]
