"""Ratings analysis: Table 3 statistics cross-checked with SciPy, attention checks, files, bad input."""

import csv
import io
import json
import math
import struct
import subprocess
import sys

import numpy as np
import pytest
from scipy import stats

from ddcccae_core.research import ratings
from ddcccae_core.common.errors import GestureError, StudyError
from ddcccae_core.study import KEY_FORMAT
from tests.support import ROOT

CONDITIONS = ["N", "M", "SB", "MP"]
TRUE_MEAN = {"N": 72, "M": 55, "SB": 50, "MP": 25}


def make_key(n_segments=6):
    stim = {}
    for s in range(1, n_segments + 1):
        for c in CONDITIONS:
            stim[f"{c.lower()}{s:02d}xxxxxxx"] = {"segment": s, "condition": c, "attention_check": None}
        stim[f"at{s:02d}xxxxxxxx"] = {"segment": s, "condition": "SB",
                                      "attention_check": {"expected": 20 + s, "tolerance": 3}}
    return {"format": KEY_FORMAT, "version": 1, "study": "unit", "conditions": CONDITIONS, "stimuli": stim}


def make_sessions(key, n_participants=30, seed=0, failing=()):
    """Participants rating every segment's page; a participant-level offset makes ratings
    correlated within a participant, as in real tests."""
    rng = np.random.default_rng(seed)
    sessions = []
    n_seg = max(s["segment"] for s in key["stimuli"].values())
    for p in range(n_participants):
        pid = f"P{p + 1:02d}"
        offset = rng.normal(0, 8)
        trials = []
        for s in rng.permutation(n_seg) + 1:
            entries = []
            for c in CONDITIONS:
                score = int(np.clip(round(TRUE_MEAN[c] + offset + rng.normal(0, 12)), 0, 100))
                entries.append({"video": f"{c.lower()}{s:02d}xxxxxxx", "score": score})
            if s == 1:
                expected = key["stimuli"][f"at{s:02d}xxxxxxxx"]["attention_check"]["expected"]
                entries.append({"video": f"at{s:02d}xxxxxxxx", "score": expected + (30 if pid in failing else 2)})
            trials.append({"page": f"page-{s:02d}", "stimuli": entries})
        sessions.append({"format": "ddcccae-ratings", "participant": pid, "trials": trials})
    return sessions


def write(tmp_path, name, data):
    path = tmp_path / name
    path.write_text(json.dumps(data), encoding="utf-8")
    return path


@pytest.fixture
def study(tmp_path):
    key = make_key()
    key_path = write(tmp_path, "key.json", key)
    sessions = make_sessions(key, failing={"P03", "P17"})
    paths = [write(tmp_path, f"ratings_{s['participant']}.json", s) for s in sessions]
    return key, key_path, sessions, paths


# ----------------------------------------------------------------------------- statistics


def test_median_ci_matches_the_order_statistic_table():
    # The textbook table of distribution-free CIs for the median: n = 14 at >= 99% is
    # [x(2), x(13)] (99.8%); [x(3), x(12)] covers only 98.7%.
    x = np.arange(1.0, 15.0) * 3
    med, lo, hi = ratings.median_ci(x, 0.01)
    assert (med, lo, hi) == (np.median(x), x[1], x[12])
    med, lo, hi = ratings.median_ci(np.arange(1.0, 15.0), 0.05)  # 95%: [x(4), x(11)] covers 94.3% < 95
    assert (lo, hi) == (3.0, 12.0)
    assert math.isnan(ratings.median_ci(np.arange(7.0), 0.01)[1])  # 0.5^7 > 0.005: no interval exists


@pytest.mark.parametrize("n", [8, 9, 30, 125, 1000])
def test_median_ci_is_the_inverted_sign_test(n):
    # Independent check with scipy.stats.binomtest: a value m is inside the 99% interval
    # exactly when the sign test of "median = m" is not rejected at 0.01 (continuous data).
    rng = np.random.default_rng(n)
    x = rng.normal(50, 15, n)
    med, lo, hi = ratings.median_ci(x, 0.01)
    assert med == pytest.approx(np.median(x))
    xs = np.sort(x)
    mids = (xs[:-1] + xs[1:]) / 2  # one probe between each pair of order statistics
    inside = [m for m in mids if stats.binomtest(int((x < m).sum()), n, 0.5).pvalue > 0.01]
    assert lo == pytest.approx(xs[xs < min(inside)].max()) and hi == pytest.approx(xs[xs > max(inside)].min())
    k = int(np.searchsorted(xs, lo)) + 1
    coverage = 1 - 2 * stats.binom.cdf(k - 1, n, 0.5)
    assert coverage >= 0.99 and 1 - 2 * stats.binom.cdf(k, n, 0.5) < 0.99


def test_mean_ci_equals_scipys_t_interval():
    x = np.random.default_rng(1).integers(0, 101, 250).astype(float)
    mean, half = ratings.mean_ci(x, 0.01)
    lo, hi = stats.t.interval(0.99, len(x) - 1, loc=x.mean(), scale=stats.sem(x))
    assert mean == pytest.approx(x.mean()) and half == pytest.approx((hi - lo) / 2)
    assert math.isnan(ratings.mean_ci([40.0])[1])


def test_holm_on_a_known_example():
    # p = (0.01, 0.04, 0.03, 0.005): sorted 0.005·4 = 0.02, 0.01·3 = 0.03, 0.03·2 = 0.06,
    # 0.04·1 = 0.04 -> 0.06 (monotone); back in the given order:
    adj = ratings.holm([0.01, 0.04, 0.03, 0.005])
    assert adj == pytest.approx([0.03, 0.06, 0.06, 0.02])
    assert ratings.holm([0.5, 0.9]) == pytest.approx([1.0, 1.0])
    adj = ratings.holm([0.02, float("nan"), 0.01])
    assert adj[0] == pytest.approx(0.02) and math.isnan(adj[1]) and adj[2] == pytest.approx(0.02)


def test_pairwise_tests_pair_ratings_by_participant_and_page_and_agree_with_scipy(study):
    key, _, sessions, paths = study
    r = ratings.collect(paths, key)
    rows = ratings.pairwise_tests(r)
    assert [(t["a"], t["b"]) for t in rows] == [("N", "M"), ("N", "SB"), ("N", "MP"), ("M", "SB"),
                                               ("M", "MP"), ("SB", "MP")]
    ps = []
    for t in rows:
        x, y = [], []
        for s in sessions:
            if s["participant"] in ("P03", "P17"):
                continue
            for trial in s["trials"]:
                by = {e["video"][:2].rstrip("0123456789"): e["score"] for e in trial["stimuli"]}
                x.append(by[t["a"].lower()])
                y.append(by[t["b"].lower()])
        ref = stats.wilcoxon(x, y)
        assert t["n_pairs"] == len(x) == 28 * 6
        assert t["statistic"] == pytest.approx(ref.statistic) and t["p"] == pytest.approx(ref.pvalue)
        ps.append(ref.pvalue)
    m = len(ps)
    order = np.argsort(ps)
    expected = np.maximum.accumulate(np.minimum(1, (m - np.arange(m)) * np.array(ps)[order]))
    assert [rows[i]["p_holm"] for i in order] == pytest.approx(expected)
    sig = {(t["a"], t["b"]): t["significant"] for t in rows}
    assert sig["N", "MP"] and sig["N", "M"] and sig["SB", "MP"]


# ----------------------------------------------------------------------------- reading


def test_attention_checks_are_dropped_and_failing_participants_excluded(study):
    key, _, _, paths = study
    r = ratings.collect(paths, key)
    assert set(r.participants_dropped) == {"P03", "P17"}
    assert "rated 51, asked for 21" in r.participants_dropped["P03"]
    assert len(r.participants_kept) == 28 and "P03" not in r.participant
    assert sorted(set(r.condition)) == sorted(CONDITIONS)  # checks never become ratings
    assert len(r.scores("SB")) == 28 * 6


def test_hemvip_style_sessions_in_one_file(tmp_path):
    key = make_key(2)
    for info in key["stimuli"].values():
        info["attention_check"] = None  # HEMVIP results carry the expected score themselves
    sessions = []
    for pid, at_score in (("u1", "33"), ("u2", "60")):
        sessions.append({"userId": pid, "testId": "unit", "trials": [
            {"id": "page-01", "type": "video", "stimuli": [
                {"video": "n01xxxxxxx", "score": "80"}, {"video": "m01xxxxxxx", "score": "41"},
                {"video": "at01xxxxxxxx", "score": at_score, "attention_check": 33}]},
            {"id": "page-02", "type": "video", "stimuli": [
                {"video": "n02xxxxxxx", "score": 70}, {"video": "m02xxxxxxx", "score": 35}]}]})
    r = ratings.collect([write(tmp_path, "hemvip.json", sessions)], key)
    assert r.participants_kept == ["u1"] and list(r.participants_dropped) == ["u2"]
    assert r.scores("N").tolist() == [80.0, 70.0] and r.scores("M").tolist() == [41.0, 35.0]


def test_hemvip_own_session_format(tmp_path):
    # What HEMVIP stores: trials[].responses[] keyed by the stimulus name of the page config
    # (our blinded id; master's "at" for its attention check), scores as strings, the
    # questionnaire in 'participant', HEMVIP's Prolific id in 'userId', other page types. The
    # page ids carry the plan's participant, and the key's pages say which check "at" was.
    key = make_key(1)
    key["pages"] = {"P07": [{"id": "page-01", "videos": ["n01xxxxxxx", "mp01xxxxxxx", "at01xxxxxxxx"]}]}
    session = {"_id": "6b2b", "userId": "prolific-1", "testId": "unit",
               "participant": {"name": ["age"], "response": ["31"]}, "trials": [
                   {"id": "P07:page-01", "type": "video", "responses": [
                       {"stimulus": "n01xxxxxxx", "score": "77", "time": 9000},
                       {"stimulus": "mp01xxxxxxx", "score": "15"}, {"stimulus": "at", "score": "21"}]},
                   {"id": "P07:page-02", "type": "videopc", "responses": [{"stimulus": "n01xxxxxxx", "score": "1"}]}]}
    r = ratings.collect([write(tmp_path, "hemvip.json", [session])], key)
    assert r.participants_kept == ["P07"] and r.hemvip_users == {"P07": "prolific-1"}
    assert list(zip(r.condition, r.score)) == [("N", 77.0), ("MP", 15.0)]
    session["trials"][0]["responses"][2]["score"] = "25"  # asked for 21, tolerance 3
    r = ratings.collect([write(tmp_path, "hemvip.json", [session])], key)
    assert r.participants_dropped == {"P07": "attention check failed: rated 25, asked for 21 (page P07:page-01)"}


def test_hemvip_check_names_of_genea2022_and_genea2023(tmp_path):
    key = make_key(1)
    for name, score, dropped in (("at01xxxxxxxx_attn_check_21", "21", False), ("at01xxxxxxxx_attn_check_21", "30", True),
                                 ("at01xxxxxxxx_att_poor", "22", False), ("at01xxxxxxxx_att_poor", "40", True)):
        session = {"userId": "u", "testId": "unit", "trials": [{"id": "P01:page-01", "type": "video", "responses": [
            {"stimulus": "n01xxxxxxx", "score": "60"}, {"stimulus": name, "score": score}]}]}
        r = ratings.collect([write(tmp_path, "hemvip.json", session)], key)
        assert (list(r.participants_dropped) == ["P01"]) is dropped, (name, score)
    # a check name whose score or band is not the key's is no check of this study
    session["trials"][0]["responses"][1]["stimulus"] = "at01xxxxxxxx_attn_check_50"
    with pytest.raises(StudyError, match="not in the key"):
        ratings.collect([write(tmp_path, "hemvip.json", session)], key)


def test_hemvip_export_with_sessions_of_other_tests_and_posted_bodies(tmp_path):
    key = make_key(1)
    one = {"_id": "a", "userId": "u1", "testId": "unit", "trials": [{"id": "P01:page-01", "type": "video", "responses": [
        {"stimulus": "n01xxxxxxx", "score": "60"}, {"stimulus": "m01xxxxxxx", "score": "20"}]}]}
    other = dict(one, _id="b", userId="u2", testId="pilot")
    r = ratings.collect([write(tmp_path, "output.json", [one, other])], key)
    assert r.participants_kept == ["P01"] and r.sessions_ignored == 1
    r = ratings.collect([write(tmp_path, "output.json", [one, other])], key, test_id="pilot")
    assert r.participants_kept == ["P01"] and r.hemvip_users == {"P01": "u2"} and r.sessions_ignored == 1
    with pytest.raises(StudyError, match="no sessions of test 'unit' \\(1 of other tests ignored"):
        ratings.collect([write(tmp_path, "output.json", [other])], key)
    # DataSender.js posts 'sessionJSON=' + the JSON, not URL-encoded; a saved body is read as it is
    posted = tmp_path / "save.txt"
    posted.write_text("sessionJSON=" + json.dumps(one), encoding="utf-8")
    assert ratings.collect([posted], key).score == [60.0, 20.0]


def test_ratings_command_writes_table3_pairwise_tests_and_box_plot(study, tmp_path):
    key, key_path, _, paths = study
    out = tmp_path / "analysis"
    done = subprocess.run([sys.executable, "-m", "ddcccae_core", "ratings", *map(str, paths), "--out", str(out)],
                          cwd=ROOT, capture_output=True, text=True)  # key.json found beside the results
    assert done.returncode == 0, done.stderr
    assert "28 participants kept, 2 dropped" in done.stdout
    rows = list(csv.DictReader(io.StringIO((out / "table.csv").read_text())))
    assert list(rows[0]) == ratings.TABLE_COLUMNS
    assert [row["condition"] for row in rows] == CONDITIONS
    r = ratings.collect(paths, key)
    for row in rows:
        x = r.scores(row["condition"])
        med, lo, hi = ratings.median_ci(x)
        assert int(row["n"]) == len(x) == 168
        assert float(row["median"]) == med and (float(row["median_ci_low"]), float(row["median_ci_high"])) == (lo, hi)
        assert lo <= med <= hi
        assert float(row["mean"]) == pytest.approx(x.mean(), abs=1e-4)
        assert float(row["mean_ci"]) == pytest.approx(ratings.mean_ci(x)[1], abs=1e-4)
    means = {row["condition"]: float(row["mean"]) for row in rows}
    assert means["N"] > means["M"] > means["MP"]
    md = (out / "table.md").read_text()
    assert "| Condition | n | Median (99% CI) | Mean (99% CI) |" in md
    n_row = next(line for line in md.splitlines() if line.startswith("| N |"))
    assert "∈ [" in n_row and " ± " in n_row
    pw = list(csv.DictReader(io.StringIO((out / "pairwise.csv").read_text())))
    assert len(pw) == 6 and set(pw[0]) == {"a", "b", "n_pairs", "median_difference", "statistic", "p", "p_holm",
                                           "significant"}
    png = (out / "boxplot.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    width, height = struct.unpack(">II", png[16:24])
    assert width > 400 and height == 400
    summary = json.loads((out / "summary.json").read_text())
    assert summary["participants_dropped"].keys() == {"P03", "P17"}


BAD = [
    ("unknown video", lambda s: s["trials"][0]["stimuli"][0].update(video="zzzzzzzzzzzz"),
     r"participant P01, trial 1, video 'zzzzzzzzzzzz': not in the key"),
    ("score out of range", lambda s: s["trials"][1]["stimuli"][2].update(score=130),
     r"participant P01, trial 2, video .*: score must be a number from 0 to 100, got 130"),
    # NaN is no JSON: refused when the file is read (common/files.parse_json), as in every reader
    ("NaN score", lambda s: s["trials"][0]["stimuli"][0].update(score=float("nan")), r"NaN is not a JSON number"),
    ("'nan' score", lambda s: s["trials"][0]["stimuli"][0].update(score="nan"), r"participant P01, trial 1, .*score must be a number from 0 to 100, got nan"),
    ("no trials", lambda s: s.pop("trials"), r"session 1 has no 'trials' list"),
    ("no participant", lambda s: s.pop("participant"), r"session 1 has no participant id"),
]


@pytest.mark.parametrize("case, edit, message", BAD, ids=[b[0] for b in BAD])
def test_bad_results_raise_one_clear_error(tmp_path, case, edit, message):
    key = make_key(2)
    session = make_sessions(key, 1)[0]
    edit(session)
    path = write(tmp_path, "bad.json", session)
    with pytest.raises(GestureError, match=r"bad\.json: " + message):
        ratings.collect([path], key)


def test_bad_files_on_the_command_line(tmp_path):
    key = write(tmp_path, "key.json", make_key(2))
    good = write(tmp_path, "a.json", make_sessions(make_key(2), 1)[0])
    twice = write(tmp_path, "b.json", make_sessions(make_key(2), 1)[0])
    (tmp_path / "broken.json").write_text("{not json")
    cases = [([str(good), "--key", str(tmp_path / "nokey.json")], "nokey.json: no such key file"),
             ([str(tmp_path / "broken.json"), "--key", str(key)], "broken.json: not valid JSON"),
             ([str(good), str(twice), "--key", str(key)], "b.json: participant P01 also appears in"),
             ([str(tmp_path / "missing.json"), "--key", str(key)], "missing.json: no such results file"),
             ([str(good), "--key", str(good)], "a.json: not a study key"),
             ([str(good), "--key", str(key), "--alpha", "5"], "--alpha must be a number from 1e-06 to 0.5, got 5.0")]
    for args, message in cases:
        done = subprocess.run([sys.executable, "-m", "ddcccae_core", "ratings", *args, "--out", str(tmp_path / "o")],
                              cwd=ROOT, capture_output=True, text=True)
        assert done.returncode == 2 and message in done.stderr and done.stderr.count("\n") == 1, done.stderr


def test_the_analysis_reports_the_keys_leakage(tmp_path):
    from ddcccae_core import study as stimuli

    plan_key = stimuli.expand(stimuli.load_plan(ROOT / "presets" / "stimuli" / "example.toml")).key
    notes = ratings.leakage_notes(plan_key)
    assert notes == [
        "SB: its model was trained on 2 of 2 segments (12.15 s of their videos): not a test on unseen speech there",
        "SM: its library held the rated segment's own capture in 2 of 2 segments; the search went without it",
        "SM: its model was trained on 2 of 2 segments (12.15 s of their videos): not a test on unseen speech there"]
    assert ratings.leakage_notes(make_key()) == []              # keys from before the check: nothing to say
    # and it reaches table.md and summary.json
    key = make_key()
    for vid, info in key["stimuli"].items():
        if info["condition"] == "SB" and info["attention_check"] is None:
            info["leakage"] = {"library": {"holds_segment": True, "excluded": False, "allow_overlap": True},
                               "model_trained_on_s": None}
    key_path = write(tmp_path, "key.json", key)
    paths = [write(tmp_path, f"r{i}.json", s) for i, s in enumerate(make_sessions(key, n_participants=10))]
    summary = ratings.run_ratings(paths, key_path=key_path, out=tmp_path / "out", report=lambda m: None)
    assert summary["leakage"] == ["SB: its library held the rated segment's own capture in 6 of 6 segments and "
                                  "kept it (allow_overlap): its ratings there may be of replayed capture"]
    assert "Leakage (docs/stimuli.md):\n\n- SB: its library held" in (tmp_path / "out" / "table.md").read_text()
