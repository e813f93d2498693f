"""FGD, beat consistency and L1div on the bundled BEAT take, and ``evaluate --motion`` with its
report page, opened in headless Chromium with the network blocked."""

from __future__ import annotations

import contextlib
import csv
import io
import json

import numpy as np
import pytest
from scipy import linalg

from ddcccae_core import cli
from ddcccae_core.common.errors import FeatureError
from ddcccae_core.motion import bvh
from ddcccae_core.research import beats, dataset, fgd, scoring
from ddcccae_core.speech import audio
from tests.support import FIXTURES, ROOT

BEAT = FIXTURES / "beat_scott"
TAKE = BEAT / "2_scott_0_1_1"
#: Small encoders for the tests (the default trains 40 epochs); the CLI test passes the same.
EPOCHS = 8
SETTINGS = fgd.Settings(epochs=EPOCHS)


@pytest.fixture(scope="session")
def split():
    takes = dataset.load_corpus(BEAT)
    return dataset.split_validation(takes)


@pytest.fixture(scope="session")
def encoder_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("fgd_encoders")


@pytest.fixture(scope="session")
def reference(split, encoder_dir):
    """The scoring reference of the bundled take, with 3 small encoders (trained once, kept in a
    session folder that the command-line test reuses)."""
    tr, va = split
    onsets = scoring.take_onsets(BEAT)
    return scoring.prepare(tr, va, onsets=onsets, settings=SETTINGS, encoder_seeds=3, folder=encoder_dir)


# ----------------------------------------------------------------------------- Fréchet distance

def _scipy_frechet(a, b):
    """The reference formula (GENEA / pytorch-fid): scipy's sqrtm of the covariance product."""
    ma, mb = a.mean(0), b.mean(0)
    ca, cb = np.cov(a, rowvar=False), np.cov(b, rowvar=False)
    root = linalg.sqrtm(ca @ cb).real
    return float((ma - mb) @ (ma - mb) + np.trace(ca) + np.trace(cb) - 2 * np.trace(root))


def test_frechet_equals_the_sqrtm_formula_in_both_branches():
    rng = np.random.default_rng(0)
    a = rng.standard_normal((200, 8)) @ rng.standard_normal((8, 8))
    b = rng.standard_normal((150, 8)) * 2 + 1
    # d < n: the symmetric eigen route; float64 sums of ~1e3-sized terms, relative 1e-9
    assert fgd.frechet(a, b) == pytest.approx(_scipy_frechet(a, b), rel=1e-9)
    # d > n: the Gram route (rank-deficient covariances, as raw 4050-d windows)
    a, b = rng.standard_normal((20, 60)), rng.standard_normal((25, 60)) + 0.3
    assert fgd.frechet(a, b) == pytest.approx(_scipy_frechet(a, b), rel=1e-6)
    assert abs(fgd.frechet(a, a)) < 1e-9 * float((a * a).sum())
    with pytest.raises(FeatureError):
        fgd.frechet(a[:1], b)


# ----------------------------------------------------------------------------- FGD on the capture

def test_fgd_of_motion_against_itself_is_zero_and_grows_with_noise(reference):
    ref = reference
    assert len(ref.encoders) == 3 and len({e.sha256 for e in ref.encoders}) == 3
    same = fgd.score(ref.encoders, ref.valid, [ref.valid], bootstrap=0)
    # exact in theory; float32 embeddings of 32 windows: |FGD| below 1e-6 of the floor
    assert abs(same.fgd) < 1e-6 * ref.floor.fgd and abs(same.fgd_raw) < 1e-6 * ref.floor.fgd_raw
    enc = ref.encoders[0]
    s = ref.settings
    clean = fgd.windows(ref.valid, enc.norm, s.window, s.scored_stride)
    shaped = fgd.shaped_noise(ref.train, enc.norm, s, len(clean), seed=3)
    white = np.random.default_rng(3).standard_normal(clean.shape).astype(np.float32)
    for noise in (shaped, white):
        values = [fgd.score_windows(ref.encoders, clean, clean + k * noise) for k in (0.25, 0.5, 1.0, 2.0)]
        assert all(b > a for a, b in zip(values, values[1:])), values


def test_validity_check_still_pose_and_heavy_noise_score_worse_than_the_floor(reference):
    c = reference.check
    assert c["ok"] and c["still"] > c["floor"] and c["noise"] > c["floor"]
    f = reference.floor
    assert f.n_reference == 32 and f.n_test == 48  # 25 s -> 32 windows; 2 x 19.4 s -> 2 x 24
    assert f.low < f.fgd < f.high  # a normal bootstrap interval around the value, and a spread over seeds
    assert f.fgd_sd > 0


def test_encoders_are_reused_for_the_same_split_and_retrained_for_other_settings(reference, split, encoder_dir,
                                                                                 tmp_path):
    train = reference.train
    again = fgd.encoders(train, SETTINGS, seeds=3, folder=encoder_dir)
    assert [e.sha256 for e in again] == [e.sha256 for e in reference.encoders]
    meta = json.loads((encoder_dir / "encoder_w30_seed0.json").read_text())
    assert meta["weights_sha256"] == reference.encoders[0].sha256 and meta["settings"]["epochs"] == EPOCHS
    # another setting in the same file name: retrained, with a note
    folder = tmp_path / "enc"
    folder.mkdir()
    for suffix in (".npz", ".json"):
        (folder / f"encoder_w30_seed0{suffix}").write_bytes((encoder_dir / f"encoder_w30_seed0{suffix}").read_bytes())
    notes = []
    other = fgd.encoders(train, fgd.Settings(epochs=1), seeds=1, folder=folder, report=notes.append)
    assert notes and "retraining" in notes[0] and other[0].sha256 != reference.encoders[0].sha256
    assert json.loads((folder / "encoder_w30_seed0.json").read_text())["settings"]["epochs"] == 1
    # damaged weights: refused by their sha256, retrained
    z = dict(np.load(folder / "encoder_w30_seed0.npz"))
    z["norm_mean"] = z["norm_mean"] + 1
    key = next(k for k in z if k.startswith("net."))
    z[key] = z[key] + 1
    np.savez(folder / "encoder_w30_seed0.npz", **z)
    notes.clear()
    fgd.encoders(train, fgd.Settings(epochs=1), seeds=1, folder=folder, report=notes.append)
    assert notes and "sha256" in notes[0]


# ----------------------------------------------------------------------------- BC and L1div

def _motion_with_beats(times: np.ndarray, n: int) -> np.ndarray:
    """Still capture pose whose wrists swing so that their speed is 0 exactly at ``times`` (s)."""
    m = bvh.upper_body_positions(bvh.read_bvh(TAKE.with_suffix(".bvh")))
    pose = np.repeat(m[:1], n, axis=0).astype(np.float64)
    t = np.arange(n) / 20.0
    # position = integral of a speed that is |sin| between consecutive beats: zero speed at each beat
    edges = np.concatenate([[0.0], np.sort(times), [t[-1] + 1.0]])
    seg = np.clip(np.searchsorted(edges, t, side="right") - 1, 0, len(edges) - 2)
    phase = (t - edges[seg]) / (edges[seg + 1] - edges[seg])
    swing = 10.0 * (1 - np.cos(np.pi * phase)) * np.where(seg % 2 == 0, 1, -1) + 10.0 * (seg % 2 == 1) * 2
    for j in beats.BEAT_JOINTS:
        pose[:, beats.JOINT_INDEX[j], 0] += swing
    return pose


def test_bc_of_beats_on_the_onsets_is_one_and_of_beats_half_a_second_late_low():
    x, sr = audio.load_audio(TAKE.with_suffix(".wav"))
    onsets = beats.audio_onsets(x, sr)
    n = 600  # 30 s
    on = onsets[onsets < (n - 1) / 20]
    # sparse onsets (at least 1 s apart), so that a shifted beat does not land on another onset
    sparse = [on[0]]
    for o in on[1:]:
        if o - sparse[-1] >= 1.0:
            sparse.append(o)
    sparse = np.array(sparse)
    variant = beats.Variant(order=2, threshold=1.0)
    placed = _motion_with_beats(sparse, n)
    # beats fall on the nearest 50 ms frame: d <= 25 ms, exp(-0.025^2 / 0.18) > 0.996
    assert beats.beat_consistency(placed, sparse, variant=variant) > 0.99
    late = _motion_with_beats(sparse + 0.5, n)
    assert beats.beat_consistency(late, sparse, variant=variant) < 0.5
    # on librosa's own dense onsets (every 0.13 s in the median) BC saturates: measured, documented
    dense = beats.consistency(on, [on + 0.5])
    assert 0.85 < dense < 1.0


def test_l1div_of_a_still_pose_is_zero_and_doubles_with_the_motion():
    m = bvh.upper_body_positions(bvh.read_bvh(TAKE.with_suffix(".bvh"))).astype(np.float64)
    still = np.repeat(m[100:101], 300, axis=0)
    # the frame mean of identical rows can differ from the row by one rounding: < 1e-12 cm
    assert beats.l1_diversity(still) < 1e-12
    centre = m.mean(axis=0)
    assert beats.l1_diversity(centre + 2 * (m - centre)) == pytest.approx(2 * beats.l1_diversity(m), rel=1e-9)
    assert beats.beat_consistency(still, np.array([1.0, 2.0])) == 0.0
    with pytest.raises(FeatureError):
        beats.l1_diversity(np.full((10, 45, 3), np.nan))


# ----------------------------------------------------------------------------- evaluate --motion, report.html

@pytest.fixture(scope="module")
def evaluated(tmp_path_factory, reference, encoder_dir):
    """``evaluate --motion GEN --data BEAT --out OUT`` on two systems: the take's own BVH (15 fps,
    resampled) and the natural positions written at 30 fps as .npy (``--motion-fps 30``)."""
    d = tmp_path_factory.mktemp("evaluate_motion")
    gen = d / "gen"
    (gen / "capture").mkdir(parents=True)
    (gen / "capture" / "2_scott_0_1_1.bvh").write_bytes(TAKE.with_suffix(".bvh").read_bytes())
    (gen / "npy30").mkdir()
    m = bvh.upper_body_positions(bvh.read_bvh(TAKE.with_suffix(".bvh")))
    np.save(gen / "npy30" / "2_scott_0_1_1.npy", bvh.resample_positions(m, 20.0, 30.0).astype(np.float32))
    out = d / "out"
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        status = cli.main(["evaluate", "--motion", str(gen), "--data", str(BEAT), "--out", str(out), "--quiet",
                           "--motion-fps", "30", "--fgd-epochs", str(EPOCHS), "--fgd-encoders", str(encoder_dir)])
    assert status == 0, err.getvalue()
    # mismatched frame rates are resampled, with a note; the session's encoders are reused
    notes = err.getvalue()
    assert "2_scott_0_1_1.bvh: resampled from 15 to 20 fps" in notes
    assert "2_scott_0_1_1.npy: resampled from 30 to 20 fps" in notes and "retraining" not in notes
    with open(out / "evaluation.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    return out, {r["label"]: r for r in rows}


def test_evaluate_motion_scores_other_systems_against_the_floor(evaluated, reference, capsys):
    out, rows = evaluated
    assert list(rows) == ["capture", "npy30", "mean pose", "natural motion"]
    assert [rows[k]["kind"] for k in rows] == ["model", "model", "mean", "natural"]
    cap, nat, npy, mean = rows["capture"], rows["natural motion"], rows["npy30"], rows["mean pose"]
    # the take's own capture is the reference itself: FGD 0, and the natural BC and L1div
    assert abs(float(cap["fgd"])) < 1e-6 * float(nat["fgd"])
    assert float(cap["bc"]) == pytest.approx(float(nat["bc"]), abs=1e-12)
    assert float(cap["l1div"]) == pytest.approx(float(nat["l1div"]), rel=1e-6)
    # 20 -> 30 -> 20 fps resampling smooths a little: near the reference, far below the floor
    assert 0 <= float(npy["fgd"]) < 0.2 * float(nat["fgd"])
    assert float(mean["fgd"]) > float(nat["fgd"]) and float(mean["l1div"]) < 1e-9 and float(mean["bc"]) == 0
    assert nat["fgd_vs_floor"] == "floor" and cap["encoder_sha256"] == reference.encoder_sha256[:16]
    assert {cap["window"], cap["fps"], cap["dataset"]} == {"30", "20.0", str(BEAT)}
    assert cap["fgd_windows"] == "32 test / 32 reference" and float(cap["fgd_sd"]) >= 0
    summary = json.loads((out / "evaluation.json").read_text())
    assert summary["fgd"]["check"]["ok"] and len(summary["fgd"]["encoders"]) == 3
    assert [e["sha256"] for e in summary["fgd"]["encoders"]] == [e.sha256 for e in reference.encoders]
    text = (out / "evaluation.md").read_text()
    assert "Validity check" in text and "BC: sigma 0.3 s" in text and "floor" in text


def test_measures_picks_a_subset(tmp_path, encoder_dir):
    gen = tmp_path / "gen"
    gen.mkdir()
    (gen / "2_scott_0_1_1.bvh").write_bytes(TAKE.with_suffix(".bvh").read_bytes())
    assert cli.main(["evaluate", "--motion", str(gen), "--data", str(BEAT), "--out", str(tmp_path / "o"),
                     "--quiet", "--measures", "l1div"]) == 0
    header = (tmp_path / "o" / "evaluation.csv").read_text().splitlines()[0].split(",")
    assert "l1div" in header and "kind" in header and not {"fgd", "fgd_raw", "bc"} & set(header)


CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--no-first-run"]


def test_report_opens_offline_with_every_image_and_the_csv_numbers(evaluated, tmp_path):
    from playwright.sync_api import sync_playwright

    out, rows = evaluated
    requests = []
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page()

            def route(r):  # the page's own folder only; anything else is the network
                requests.append(r.request.url)
                (r.continue_() if r.request.url.startswith(out.as_uri()) else r.abort())

            page.route("**/*", route)
            page.goto((out / "report.html").as_uri())
            page.wait_for_load_state("load")
            images = page.eval_on_selector_all(
                "img", "els => els.map(e => [e.getAttribute('src'), e.complete, e.naturalWidth, e.naturalHeight])")
            cells = page.eval_on_selector_all(
                "#measures tbody tr", "trs => trs.map(tr => [tr.querySelector('th').textContent, "
                "[...tr.querySelectorAll('td[data-column]')].map(td => [td.dataset.column, td.textContent])])")
            page.screenshot(path=str(tmp_path / "report.png"), full_page=True)
        finally:
            browser.close()
    assert all(u.startswith(out.as_uri()) for u in requests), requests
    assert sorted(i[0] for i in images) == sorted(["speed_histograms.png", "bc_raster.png", "fgd_bars.png",
                                                   "contact_sheet.png"])
    for src, complete, w, h in images:
        assert complete and w >= 400 and h >= 200, (src, w, h)
        assert (out / src).stat().st_size > 10_000
    assert [c[0] for c in cells] == list(rows)
    compared = 0
    for label, values in cells:
        for column, text in values:
            expected = rows[label][column]
            if text == "n/a":
                assert expected == ""
                continue
            digits = len(text.split(".")[1]) if "." in text else 0
            assert float(text) == pytest.approx(round(float(expected), digits), abs=10 ** -digits / 2 + 1e-12)
            compared += 1
    assert compared >= 20
    assert (tmp_path / "report.png").stat().st_size > 50_000


def test_evaluate_with_the_bundled_model_scores_every_row_and_kind(tmp_path, encoder_dir, reference):
    from ddcccae_core.research import evaluate

    out = tmp_path / "eval"
    summary = evaluate.run_evaluate([ROOT / "ddcccae_core" / "models" / "default"], BEAT, out, progress=False,
                                    fgd_settings=SETTINGS, encoder_dir=encoder_dir, seeds=2)
    rows = {r["label"]: r for r in summary["table2"]}
    assert [r["kind"] for r in summary["table2"]] == ["model", "matched", "random", "loop", "mean", "natural"]
    matched, natural = rows["matched (M_D-DCCCAE)"], rows["natural motion"]
    # seeded rows: the spread over the system's seeds beside BC and L1div, over encoder seeds beside FGD
    assert {"bc_sd", "l1div_sd", "fgd_sd", "fgd_seed_sd"} <= set(matched) and matched["seeds"] == 2
    assert "bc_sd" not in natural and natural["fgd"] == pytest.approx(reference.floor.fgd)
    # the matched default moves as much as the capture (L1div target 0.8-1.2 x natural)
    assert 0.8 <= matched["l1div"] / natural["l1div"] <= 1.2
    # every row unresolved from the floor is named as such in the text; no ranking is printed
    text = (out / "evaluation.md").read_text()
    assert {r["fgd_vs_floor"] for r in rows.values()} <= {"worse", "better", "unresolved", "floor"}
    unresolved = [k for k, r in rows.items() if r["fgd_vs_floor"] == "unresolved"]
    if unresolved:
        line = next(t for t in text.splitlines() if t.startswith("The reference is too small"))
        assert all(k in line for k in unresolved)
    assert "rank" not in text.replace("cannot rank", "")
    assert "The field's measures" in text and "| matched (M_D-DCCCAE) | matched |" in text
    assert (out / "report.html").exists() and all((out / n).stat().st_size > 10_000 for n in
                                                  ("speed_histograms.png", "fgd_bars.png"))
