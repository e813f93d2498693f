"""Study planning: a plan on real speech/motion -> blinded jobs, key, participant pages, shards."""

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import soundfile

from ddcccae_core import study as stimuli
from ddcccae_core.speech import audio
from ddcccae_core.common.errors import GestureError
from ddcccae_core.common.errors import StudyError
from tests.support import FIXTURES, GENEA2020_FBX, ROOT

WAV = FIXTURES / "beat_scott" / "2_scott_0_1_1.wav"  # 64.1 s
BVH = FIXTURES / "beat_scott" / "2_scott_0_1_1.bvh"  # 957 frames at 15 fps = 63.8 s
RIG = GENEA2020_FBX
EXAMPLE = ROOT / "presets" / "stimuli" / "example.toml"


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory):
    """A real (tiny, randomly initialised) exported model folder for model conditions."""
    import torch

    from ddcccae_core.research import export
    from ddcccae_core.speech import features
    from ddcccae_core.research.model import AutoencoderConfig, GestureModel, ModelConfig, PostFilterConfig

    torch.manual_seed(0)
    small = dict(speech_ae=AutoencoderConfig(hidden=(16,), embed=8), motion_ae=AutoencoderConfig(hidden=(16,), embed=8),
                 postfilter=PostFilterConfig(hidden=(16,), embed=8, hop=10))
    net = GestureModel(ModelConfig(system="d-dcccae", speech_kind="mfcc", **small))
    norm = {"speech": features.Standardiser(mean=np.zeros(39), std=np.ones(39)).to_dict(),
            "motion": features.Standardiser(mean=np.zeros(135), std=np.ones(135)).to_dict()}
    return export.write_model(net, {"normalisation": norm, "config": {"model": net.config.to_dict()}},
                              tmp_path_factory.mktemp("model") / "tiny")


def plan_text(model_dir, *, seed=7, segments=None, conditions=None, extra=""):
    segments = segments if segments is not None else f"""
[[segments]]
audio = "{WAV}"
bvh = "{BVH}"
start_s = 10.0
end_s = 18.0

[[segments]]
audio = "{WAV}"
bvh = "{BVH}"
start_s = 40.0
end_s = 46.0
"""
    conditions = conditions if conditions is not None else f"""
[[conditions]]
name = "N"
kind = "natural"

[[conditions]]
name = "M"
kind = "mismatched"

[[conditions]]
name = "SB"
kind = "model"
model = "{model_dir}"

[[conditions]]
name = "MP"
kind = "mean_pose"
"""
    return f"""
[study]
name = "unit"
seed = {seed}
with_audio = true

[render]
character = "{RIG}"
resolution = [640, 360]
fps = 20
lead_in_s = 0.5

[participants]
count = 6

[attention]
per_participant = 1
tolerance = 3
{extra}
{segments}
{conditions}
"""


def write_plan(tmp_path, text, name="plan.toml"):
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


@pytest.fixture
def study(tmp_path, model_dir):
    return stimuli.expand(stimuli.load_plan(write_plan(tmp_path, plan_text(model_dir))))


def test_one_job_per_segment_and_condition_plus_attention_checks(study):
    plan, key = study.plan, study.key
    stim = [s for s in key["stimuli"].values() if s["attention_check"] is None]
    checks = [s for s in key["stimuli"].values() if s["attention_check"] is not None]
    assert len(study.jobs) == 2 * 4 + 2 == len(key["stimuli"])
    assert sorted((s["segment"], s["condition"]) for s in stim) == sorted(
        (seg, c) for seg in (1, 2) for c in ("N", "M", "SB", "MP"))
    assert [c["segment"] for c in checks] == [1, 2]
    assert key["conditions"] == ["N", "M", "SB", "MP"]
    for job in study.jobs:
        assert set(job) == set(stimuli.JOB_FIELDS)
        assert job["output"] == f"videos/{job['id']}.mp4"
        assert re.fullmatch(r"[a-z2-7]{12}", job["id"])
        assert job["render"] == plan.render and job["render"]["character"] == str(RIG.resolve())
        assert job["with_audio"] is True
    assert len({j["id"] for j in study.jobs}) == len(study.jobs)


def test_motion_sources_cut_to_the_segment_with_lead_in(study):
    by = {(s["segment"], s["condition"]): vid for vid, s in study.key["stimuli"].items() if not s["attention_check"]}
    job = {j["id"]: j for j in study.jobs}
    n1, n2 = job[by[1, "N"]], job[by[2, "N"]]
    assert n1["audio"] == {"path": str(WAV.resolve()), "start_s": 9.5, "end_s": 18.0}
    assert n1["duration_s"] == 8.5 and n2["duration_s"] == 6.5
    assert n1["motion"] == {"kind": "bvh", "bvh": str(BVH.resolve()), "start_s": 9.5, "end_s": 18.0}
    # M: the other segment's natural motion over this segment's speech, same length, same
    # kind of job as N (the job list does not tell them apart), never overlapping its own.
    m1, m2 = job[by[1, "M"]], job[by[2, "M"]]
    assert m1["audio"] == n1["audio"] and m1["motion"]["kind"] == "bvh"
    assert (m1["motion"]["start_s"], m1["motion"]["end_s"]) == (39.5, 48.0)
    assert (m2["motion"]["start_s"], m2["motion"]["end_s"]) == (9.5, 16.0)
    assert study.key["stimuli"][by[1, "M"]]["motion_from_segment"] == 2
    sb = job[by[1, "SB"]]["motion"]
    assert sb["kind"] == "model" and Path(sb["model"]).joinpath("model.json").is_file()
    assert job[by[2, "MP"]]["motion"] == {"kind": "mean_pose", "bvh": str(BVH.resolve())}
    checks = [j for j in study.jobs if j["overlay"]]
    for j in checks:
        expected = study.key["stimuli"][j["id"]]["attention_check"]["expected"]
        assert j["overlay"]["text"] == f"Attention! Please rate this video {expected}."
        assert 0 < j["overlay"]["start_s"] < j["overlay"]["end_s"] == j["duration_s"]


def test_every_job_of_a_segment_is_framed_on_the_same_captured_motions(study):
    """The renderer frames each segment's camera on ``job['framing']``: one list per segment,
    shared by all its conditions and attention checks, holding every captured motion they
    show (natural, the mismatched donor's, the mean pose) and no model output."""
    job = {j["id"]: j for j in study.jobs}
    for segment in (1, 2):
        ids = [vid for vid, s in study.key["stimuli"].items() if s["segment"] == segment]
        framings = [job[vid]["framing"] for vid in ids]
        assert len(ids) == 5 and all(f == framings[0] for f in framings)
        shown = [job[vid]["motion"] for vid in ids if job[vid]["motion"]["kind"] != "model"]
        assert all(m in framings[0] for m in shown)
        assert len(framings[0]) == 3 and all(m["kind"] != "model" for m in framings[0])


def test_a_segment_of_model_conditions_only_is_framed_on_its_natural_motion(tmp_path, model_dir):
    text = plan_text(model_dir, conditions=f"""
[[conditions]]
name = "SB"
kind = "model"
model = "{model_dir}"
""")
    jobs = stimuli.expand(stimuli.load_plan(write_plan(tmp_path, text))).jobs
    assert jobs[0]["framing"] == [{"kind": "bvh", "bvh": str(BVH.resolve()), "start_s": 9.5, "end_s": 18.0}]


def test_job_positions_cut_every_kind_of_motion_source_to_the_video(study):
    from ddcccae_core.speech import audio
    from ddcccae_core.motion import bvh

    by = {(s["segment"], s["condition"]): vid for vid, s in study.key["stimuli"].items() if not s["attention_check"]}
    job = {j["id"]: j for j in study.jobs}
    take = bvh.upper_body_positions(bvh.read_bvh(BVH), fps=20)
    n = stimuli.job_positions(job[by[1, "N"]])
    assert n.shape == (170, 45, 3) and n.dtype == np.float32  # 8.5 s at 20 fps
    np.testing.assert_array_equal(n, take[190:360])  # 9.5 s .. 18 s
    np.testing.assert_array_equal(stimuli.job_positions(job[by[1, "M"]]), take[790:960])  # 39.5 s ..
    mp = stimuli.job_positions(job[by[2, "MP"]])
    assert mp.shape == (130, 45, 3) and np.ptp(mp, axis=0).max() == 0
    np.testing.assert_allclose(mp[0], take.mean(axis=0), rtol=1e-6)
    samples, sr = audio.load_audio(WAV)
    sb = stimuli.job_positions(job[by[1, "SB"]], samples=samples, sr=sr)
    assert sb.shape == (170, 45, 3) and np.isfinite(sb).all() and np.ptp(sb, axis=0).max() > 0
    np.testing.assert_array_equal(sb, stimuli.job_positions(job[by[1, "SB"]]))  # reads the file itself
    assert stimuli.job_positions(job[by[1, "SB"]], samples=samples, sr=sr, fps=30).shape == (255, 45, 3)
    with pytest.raises(StudyError, match="unknown motion kind 'video'"):
        stimuli.job_positions(dict(job[by[1, "N"]], motion={"kind": "video"}))


def test_mismatched_motion_runs_to_the_end_of_a_short_take(tmp_path, model_dir):
    # The donor segment ends at 63 s; this segment's video needs 20.5 s of motion: the
    # range moves earlier so it stays inside the BVH (last frame 956/15 = 63.73 s).
    segs = f"""
[[segments]]
audio = "{WAV}"
bvh = "{BVH}"
start_s = 1.0
end_s = 21.0

[[segments]]
audio = "{WAV}"
bvh = "{BVH}"
start_s = 58.0
end_s = 63.0
"""
    conds = '[[conditions]]\nname = "M"\nkind = "mismatched"\n'
    study = stimuli.expand(stimuli.load_plan(write_plan(tmp_path, plan_text(model_dir, segments=segs, conditions=conds))))
    m1 = next(j for j in study.jobs if not j["overlay"] and j["audio"]["start_s"] == 0.5)
    lo, hi = m1["motion"]["start_s"], m1["motion"]["end_s"]
    assert hi == pytest.approx(956 / 15) and hi - lo == pytest.approx(20.5)


def test_same_plan_and_seed_give_the_same_study_and_another_seed_does_not(tmp_path, model_dir):
    a = stimuli.expand(stimuli.load_plan(write_plan(tmp_path, plan_text(model_dir), "a.toml")))
    b = stimuli.expand(stimuli.load_plan(write_plan(tmp_path, plan_text(model_dir), "b.toml")))
    c = stimuli.expand(stimuli.load_plan(write_plan(tmp_path, plan_text(model_dir, seed=8), "c.toml")))
    assert a.jobs == b.jobs and a.key == b.key and a.pages == b.pages
    assert not {j["id"] for j in a.jobs} & {j["id"] for j in c.jobs}
    assert a.pages != c.pages
    # Ids depend on what a stimulus is, not on what else is in the plan: dropping a
    # condition keeps the other stimuli's ids.
    conds = f'[[conditions]]\nname = "N"\nkind = "natural"\n\n[[conditions]]\nname = "SB"\nkind = "model"\nmodel = "{model_dir}"\n'
    d = stimuli.expand(stimuli.load_plan(write_plan(tmp_path, plan_text(model_dir, conditions=conds), "d.toml")))
    ids = lambda s, cond: {v for v, x in s.key["stimuli"].items() if x["condition"] == cond and not x["attention_check"]}
    assert ids(d, "N") == ids(a, "N") and ids(d, "SB") == ids(a, "SB")


def test_participant_pages_show_every_condition_in_a_shuffled_order(study):
    key = study.key["stimuli"]
    assert list(study.pages) == [f"P{i:02d}" for i in range(1, 7)]
    orders = set()
    for pid, pages in study.pages.items():
        assert [p["id"] for p in pages] == ["page-01", "page-02"]
        assert sorted(key[p["videos"][0]]["segment"] for p in pages) == [1, 2]
        n_checks = 0
        for page in pages:
            segs = {key[v]["segment"] for v in page["videos"]}
            assert len(segs) == 1  # a page is one segment
            plain = [key[v]["condition"] for v in page["videos"] if not key[v]["attention_check"]]
            assert sorted(plain) == ["M", "MP", "N", "SB"]
            n_checks += sum(1 for v in page["videos"] if key[v]["attention_check"])
            orders.add(tuple(key[v]["condition"] for v in page["videos"]))
        assert n_checks == 1
    assert len(orders) > 3  # orders differ between participants


def test_participants_who_see_some_segments_see_each_equally_often(tmp_path, model_dir):
    segs = f'[[segments]]\naudio = "{WAV}"\nbvh = "{BVH}"\nsplit_s = 6.0\nmax_segments = 6\n'
    text = plan_text(model_dir, segments=segs).replace("count = 6", "count = 6\npages = 2")
    study = stimuli.expand(stimuli.load_plan(write_plan(tmp_path, text)))
    counts = np.zeros(6, int)
    for pages in study.pages.values():
        assert len(pages) == 2
        for page in pages:
            counts[study.key["stimuli"][page["videos"][0]]["segment"] - 1] += 1
    assert counts.tolist() == [2] * 6


def test_split_cuts_the_take_into_fixed_segments_after_the_lead_in(tmp_path, model_dir):
    segs = f'[[segments]]\naudio = "{WAV}"\nbvh = "{BVH}"\nsplit_s = 8.0\n'
    plan = stimuli.load_plan(write_plan(tmp_path, plan_text(model_dir, segments=segs)))
    # motion ends at 63.73 s: 0.5 + 7 × 8 = 56.5 <= 63.73 < 64.5
    assert [(s.start_s, s.end_s) for s in plan.segments] == [(0.5 + 8 * k, 8.5 + 8 * k) for k in range(7)]


def test_shards_partition_the_plan(study):
    ids = [j["id"] for j in study.jobs]
    for n in (1, 2, 3, 4, 7, 13):
        parts = [[j["id"] for j in stimuli.shard(study.jobs, i, n)] for i in range(1, n + 1)]
        flat = [x for p in parts for x in p]
        assert sorted(flat) == sorted(ids) and len(flat) == len(set(flat))
        assert max(map(len, parts)) - min(map(len, parts)) <= 1
    assert stimuli.parse_shard("2/4") == (2, 4)
    for bad in ("0/4", "5/4", "a/b", "3"):
        with pytest.raises(StudyError, match="shard"):
            stimuli.parse_shard(bad)


def test_plan_command_writes_the_study_folder_and_keeps_the_key_apart(tmp_path, model_dir):
    plan = write_plan(tmp_path, plan_text(model_dir))
    out = tmp_path / "study"
    ids = stimuli.expand(stimuli.load_plan(plan)).key["stimuli"]
    links = tmp_path / "links.csv"  # the videos uploaded to Vimeo: HEMVIP configs are written
    links.write_text("id,url\n" + "".join(f"{v},https://vimeo.com/{900 + i}\n" for i, v in enumerate(ids)))
    done = subprocess.run([sys.executable, "-m", "ddcccae_core", "plan", str(plan), "--out", str(out),
                           "--video-urls", str(links)], cwd=ROOT, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert "10 jobs (2 segments × 4 conditions + 2 attention checks)" in done.stdout
    assert "HEMVIP master configs" in done.stdout
    jobs = stimuli.read_jobs(out / "jobs.json")
    key = json.loads((out / "key.json").read_text())
    assert {j["id"] for j in jobs} == set(key["stimuli"])
    # What the renderer and the participants get never says which condition a video is.
    for name in ("jobs.json", "rating_page.json", "rating_page.html", "hemvip/P01.json"):
        text = (out / name).read_text()
        assert '"condition"' not in text and '"SB"' not in text and '"segment"' not in text, name
    rows = (out / "key.csv").read_text().splitlines()
    assert rows[0] == "id,segment,audio,start_s,end_s,condition,attention_expected" and len(rows) == 11
    assert sorted(p.name for p in (out / "hemvip").iterdir()) == [f"P{i:02d}.json" for i in range(1, 7)]
    assert not [p for p in out.rglob(".*")]  # no temporary files left behind


def test_example_plan_runs_on_the_repository_data():
    plan = stimuli.load_plan(EXAMPLE)
    study = stimuli.expand(plan)
    assert plan.conditions[2].model == (ROOT / "ddcccae_core" / "models" / "default").resolve()
    assert [(s.start_s, s.end_s) for s in plan.segments] == [(10.0, 18.0), (40.0, 48.0)]
    assert {s.audio for s in plan.segments} == {WAV.resolve()} and {s.bvh for s in plan.segments} == {BVH.resolve()}
    assert [(c.name, c.kind, c.style) for c in plan.conditions] == [
        ("N", "natural", None), ("M", "mismatched", None), ("SB", "model", "model"), ("SM", "model", "matched"),
        ("MP", "mean_pose", None)]
    assert len(study.jobs) == 2 * 5 + 2 and plan.render["character"] == str(RIG.resolve())
    assert plan.with_audio and plan.participants == 4 and all(j["duration_s"] == 8.5 for j in study.jobs)


def test_audio_length_without_soundfile_reads_the_wav_header():
    # Inside Blender there is no soundfile: the RIFF reader must agree with libsndfile,
    # also for this float WAV that the standard library's wave module refuses.
    info = soundfile.info(str(WAV))
    assert audio._wav_duration(WAV) == pytest.approx(info.frames / info.samplerate, abs=1e-9)


BAD = [
    ("missing audio", lambda t: t.replace(f'audio = "{WAV}"\nbvh = "{BVH}"\nstart_s = 40.0',
                                          f'audio = "{WAV.with_name("nope.wav")}"\nbvh = "{BVH}"\nstart_s = 40.0'),
     r"\[\[segments\]\] 2: audio: file not found: .*nope\.wav"),
    ("beyond the end", lambda t: t.replace("end_s = 46.0", "end_s = 70.0"),
     r"\[\[segments\]\] 2: end_s = 70 s is beyond the end of .*2_scott_0_1_1\.wav \(64\.\d\d s\)"),
    ("unknown kind", lambda t: t.replace('kind = "mean_pose"', 'kind = "baseline"'),
     r"\[\[conditions\]\] 4 \(MP\): unknown condition kind 'baseline'"),
    ("duplicate name", lambda t: t.replace('name = "MP"', 'name = "N"'),
     r"\[\[conditions\]\] 4: duplicate condition name 'N' \(also \[\[conditions\]\] 1\)"),
    ("N without BVH", lambda t: t.replace(f'bvh = "{BVH}"\nstart_s = 40.0', "start_s = 40.0"),
     r"condition N \(natural\): needs natural motion, but segment 2 \(2_scott_0_1_1\.wav 40\.00-46\.00 s\) has no bvh"),
    ("malformed TOML", lambda t: t.replace("fps = 20", "fps = = 20"), r"not valid TOML \(.*line \d+"),
    ("no seed", lambda t: t.replace("seed = 7\n", ""), r"\[study\]: seed is required"),
    ("odd resolution", lambda t: t.replace("[640, 360]", "[641, 360]"), r"resolution must be \[width, height\]"),
    ("typo in a key", lambda t: t.replace("start_s = 10.0", "strat_s = 10.0"),
     r"\[\[segments\]\] 1: unknown key 'strat_s'"),
    ("no lead-in room", lambda t: t.replace("start_s = 10.0", "start_s = 0.2"),
     r"start_s = 0\.2 s leaves no room for the 0\.5 s lead-in"),
    ("unknown quality", lambda t: t.replace("fps = 20", 'fps = 20\nquality = "ultra"'),
     r"\[render\]: quality must be draft, standard, high or a sample count of 5, 8, 11, 16 or 32, got 'ultra'"),
    ("samples outside Blender's range", lambda t: t.replace("fps = 20", "fps = 20\nquality = 64"),
     r"\[render\]: quality must be .* 32, got 64"),
    ("quality of the wrong type", lambda t: t.replace("fps = 20", "fps = 20\nquality = true"),
     r"\[render\]: quality must be .*, got True"),
]


@pytest.mark.parametrize("case, edit, message", BAD, ids=[b[0] for b in BAD])
def test_bad_plans_raise_one_clear_error(tmp_path, model_dir, case, edit, message):
    path = write_plan(tmp_path, edit(plan_text(model_dir)))
    with pytest.raises(GestureError, match=message):
        stimuli.expand(stimuli.load_plan(path))
    done = subprocess.run([sys.executable, "-m", "ddcccae_core", "plan", str(path), "--out", str(tmp_path / "o")],
                          cwd=ROOT, capture_output=True, text=True)
    assert done.returncode == 2 and done.stderr.startswith("error: ") and done.stderr.count("\n") == 1
    assert "Traceback" not in done.stderr and not (tmp_path / "o").exists()


def test_a_model_folder_without_model_files_is_refused(tmp_path, model_dir):
    (tmp_path / "empty").mkdir()
    text = plan_text(model_dir).replace(f'model = "{model_dir}"', f'model = "{tmp_path / "empty"}"')
    with pytest.raises(GestureError, match=r"empty.model\.json: missing"):
        stimuli.load_plan(write_plan(tmp_path, text))


def test_a_bad_video_url_template_is_refused(tmp_path, model_dir):
    plan = write_plan(tmp_path, plan_text(model_dir))
    for url in ("videos/{name}.mp4", "videos/x.mp4", "videos/{id}{.mp4"):
        with pytest.raises(StudyError, match="must contain {id}"):
            stimuli.write_study(plan, tmp_path / "o", video_url=url)


def test_the_same_segment_twice_is_refused(tmp_path, model_dir):
    one = f'[[segments]]\naudio = "{WAV}"\nbvh = "{BVH}"\nstart_s = 10.0\nend_s = 18.0\n'
    with pytest.raises(StudyError, match=r"\[\[segments\]\] 2: segment 2 \(2_scott_0_1_1\.wav 10\.00-18\.00 s\): same audio file name "
                                         r"and range as segment 1"):
        stimuli.expand(stimuli.load_plan(write_plan(tmp_path, plan_text(model_dir, segments=one * 2))))


def test_mismatched_needs_two_segments(tmp_path, model_dir):
    one = f'[[segments]]\naudio = "{WAV}"\nbvh = "{BVH}"\nstart_s = 10.0\nend_s = 18.0\n'
    with pytest.raises(StudyError, match=r"condition M \(mismatched\): needs at least two segments"):
        stimuli.load_plan(write_plan(tmp_path, plan_text(model_dir, segments=one)))


def test_a_study_records_its_render_quality_and_refuses_to_resume_with_another(tmp_path, model_dir):
    """Every video of a study has the anti-aliasing its jobs.json records (the default is
    'standard'); the same folder written again with another quality is refused with one line
    naming both, and its files stay as they were."""
    out = tmp_path / "study"
    plan = write_plan(tmp_path, plan_text(model_dir))
    stimuli.write_study(plan, out, report=lambda *_: None)
    jobs = stimuli.read_jobs(out / "jobs.json")
    assert {j["render"]["quality"] for j in jobs} == {"standard"}
    stimuli.write_study(plan, out, report=lambda *_: None)  # a resume with the same plan is fine
    high = write_plan(tmp_path, plan_text(model_dir).replace("fps = 20", 'fps = 20\nquality = "high"'), "high.toml")
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    done = subprocess.run([sys.executable, "-m", "ddcccae_core", "plan", str(high), "--out", str(out)],
                          cwd=ROOT, capture_output=True, text=True)
    assert done.returncode == 2 and done.stderr.count("\n") == 1, done.stderr
    assert "started with render quality 'standard'" in done.stderr and "now says 'high'" in done.stderr
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before
    # A job list from before the setting: its videos have Blender's default 8 samples.
    data = json.loads((out / "jobs.json").read_text())
    for job in data["jobs"]:
        del job["render"]["quality"]
    (out / "jobs.json").write_text(json.dumps(data))
    with pytest.raises(StudyError, match="started with render quality 'high', the plan now says 'standard'"):
        stimuli.write_study(plan, out, report=lambda *_: None)
    stimuli.write_study(high, out, report=lambda *_: None)
    # A sample count is a quality of its own, stored as Blender's enum value.
    sixteen = write_plan(tmp_path, plan_text(model_dir).replace("fps = 20", "fps = 20\nquality = 16"), "16.toml")
    assert stimuli.load_plan(sixteen).render["quality"] == "16"
