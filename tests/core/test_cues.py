"""Gesture cues (ddcccae_core/matching/cues.py) and the gesture vocabulary
(matching/library/vocabulary.py) on real data: the bundled vocabulary (Bandai Namco capture),
the bundled model and library generating from real speech, and two real BVH takes.

The numbers the issue asks for are checked here in model space (the rigs' are in
tests/blender/test_cues_blender.py): wave frequency and amplitude, bow flexion, guide
extension, join speeds against the capture's p99, positions outside the cue windows."""

import json
import math
import zipfile
from pathlib import Path

import numpy as np
import pytest

from ddcccae_core import matching
from ddcccae_core.common.errors import GestureError, LibraryError
from ddcccae_core.matching import cues, library, poses
from ddcccae_core.matching.library import vocabulary
from ddcccae_core.model import runtime
from ddcccae_core.motion.skeleton import JOINTS
from ddcccae_core.speech import audio

ROOT = Path(__file__).resolve().parents[2]
BANDAI = ROOT / "tests" / "fixtures" / "bandai"
WAVE_TAKE = BANDAI / "dataset-2_wave-right-hand_normal_001.bvh"
GUIDE_TAKE = BANDAI / "dataset-1_guide_normal_001.bvh"
SPEECH = ROOT / "examples" / "speech_librivox_kittens.ogg"


@pytest.fixture(scope="module")
def speech_motion():
    """12 s of matched motion from real read speech, the bundled model and library, seed 0."""
    model = runtime.load_model()
    x, sr = audio.load_audio(SPEECH)
    return matching.generate(model, x, sr)


@pytest.fixture(scope="module")
def vocab():
    return vocabulary.load()


@pytest.fixture(scope="module")
def bound():
    return cues.capture_bound(library.load())


def play(P, vocab, bound, *specs):
    placed = cues.place([cues.parse(s) for s in specs], vocab, len(P))
    return cues.apply(P, placed, bound=bound), placed


def clip_rows(pc, T):
    rows = np.arange(pc.first, pc.first + pc.length)
    ok = (rows >= 0) & (rows < T)
    return rows[ok], np.flatnonzero(ok)


# --------------------------------------------------------------------------- vocabulary

def test_bundled_vocabulary_covers_the_gestures_in_two_styles_with_licence_and_lengths(vocab):
    have = {(c["label"], c["style"]) for c in vocab.clips}
    for label in ("wave-right", "wave-left", "wave-both", "raise-right", "raise-left", "raise-both",
                  "bow", "bye", "guide"):
        assert {(label, "normal"), (label, "active")} <= have, label
    for c in vocab.clips:
        seconds = len(c["positions"]) / 20
        # the takes of raise-up-*-active last 1.25-1.5 s in all: the clip is the whole take
        assert 1.25 <= seconds <= vocabulary.MAX_CLIP_S, (c["label"], seconds)
        assert c["licence"].startswith("CC BY-NC 4.0") and "Bandai Namco" in c["attribution"]
        assert 0 <= c["stroke"] < len(c["positions"])
        assert np.isfinite(c["positions"]).all()
    assert vocab.library.manifest["joints"] == list(JOINTS)
    # small enough to ship (the whole file; the extension zip deflates it further)
    assert vocabulary.BUNDLED_VOCABULARY.stat().st_size < 1_000_000


def test_rebuilt_from_the_recipe_takes_in_the_repo_matches_the_bundled_clip(vocab):
    """The wave take in the fixtures, built as the recipe builds it, is the bundled clip."""
    clip, mask, entry = vocabulary.clip_from_bvh(WAVE_TAKE, label="wave-right", style="normal", user=False)
    bundled = vocab.find("wave-right", "normal")
    assert entry["trim_s"] == bundled["trim_s"] and entry["stroke"] == bundled["stroke"]
    # the bundled clip is re-proportioned to the first clip (this one): its carried joints
    # are this clip's up to float32 storage (~100 cm: 1e-5 relative); the filled ones are
    # filled again after the turn to face +Z (the smallest rotation depends on the frame)
    assert mask.sum() == 12  # Spine, Chest, Neck, Head and both arm chains of 4
    np.testing.assert_allclose(bundled["positions"][:, mask], clip[:, mask], atol=1e-4)
    assert np.abs(bundled["positions"] - clip).max() < 0.5  # cm


def test_a_wave_take_is_trimmed_to_its_preparation_a_few_cycles_and_its_retraction():
    clip, _mask, entry = vocabulary.clip_from_bvh(WAVE_TAKE, label="wave-right", user=False)
    # the take waves for ~5 s: its middle cycles are cut at two same-phase turning points
    assert len(entry["trim_s"]) == 2 and 1.5 <= len(clip) / 20 <= 4.0
    hand = clip[:, JOINTS.index("RightHand"), 1]
    # it starts and ends with the hand low (the preparation and the retraction are kept)
    assert hand[0] < hand.min() + 0.2 * np.ptp(hand) and hand[-1] < hand.min() + 0.3 * np.ptp(hand)
    # no jump at the cut: no step larger than the clip's own fastest step elsewhere
    steps = np.linalg.norm(np.diff(clip, axis=0), axis=-1).max(axis=1)
    cut = int(round((entry["trim_s"][0][1] - entry["trim_s"][0][0]) * 20))
    assert steps[cut - 1:cut + 1].max() <= steps.max()
    # the stroke is the wave's middle: hand raised there
    assert hand[entry["stroke"]] > hand.min() + 0.5 * np.ptp(hand)
    assert entry["chains"]["right_arm"] == 1.0 and entry["chains"]["left_arm"] == 0.0
    assert entry["chains"]["spine"] < 0.5


def test_stroke_detection_and_override_for_guide():
    clip, _m, entry = vocabulary.clip_from_bvh(GUIDE_TAKE, label="guide", user=False)
    reach = vocabulary._hand_excursion(clip, "right")
    assert entry["stroke"] == entry["stroke_detected"] == int(np.argmax(reach))
    _c, _m, over = vocabulary.clip_from_bvh(GUIDE_TAKE, label="guide", user=False, stroke_s=1.0)
    assert over["stroke"] == 20 - int(round(entry["trim_s"][0][0] * 20)) and over["stroke_detected"] == entry["stroke"]
    with pytest.raises(LibraryError, match="outside the clip"):
        vocabulary.clip_from_bvh(GUIDE_TAKE, label="guide", user=False, stroke_s=60.0)


def test_user_clip_length_bounds_and_labels(tmp_path):
    with pytest.raises(LibraryError, match="0.3-30 s"):
        vocabulary.clip_from_bvh(GUIDE_TAKE, label="shrug", trim_s=(0.0, 0.2))
    with pytest.raises(LibraryError, match="label"):
        vocabulary.clip_from_bvh(GUIDE_TAKE, label="Big Wave")
    clip, _m, entry = vocabulary.clip_from_bvh(GUIDE_TAKE, label="point-ahead")  # a user's whole take
    assert entry["gesture"] == "point-ahead" and len(clip) == 57


def test_vocabulary_file_round_trip_and_refusals(tmp_path, vocab):
    lib = vocabulary.build([GUIDE_TAKE], labels=["point-ahead"], styles=["calm"], user=True)
    path = library.save(lib, tmp_path / "mine.npz")
    mine = vocabulary.load(path)
    assert mine.find("point-ahead")["style"] == "calm"
    # a plain motion library is not a vocabulary
    with pytest.raises(LibraryError, match="without gesture labels"):
        vocabulary.load(library.BUNDLED_LIBRARY)
    # a newer gestures format
    newer = library.load(path)
    newer.manifest["gestures"]["format_version"] = vocabulary.GESTURES_FORMAT_VERSION + 1
    library.save(newer, tmp_path / "newer.npz")
    with pytest.raises(LibraryError, match="newer"):
        vocabulary.load(tmp_path / "newer.npz")
    # another skeleton: the joint list in the manifest is not the model's
    other = tmp_path / "other.npz"
    with zipfile.ZipFile(path) as zin, zipfile.ZipFile(other, "w") as zout:
        for item in zin.infolist():
            data = zin.read(item)
            if item.filename == "manifest.npy":
                import io
                m = json.loads(bytes(np.load(io.BytesIO(data), allow_pickle=False)).decode())
                m["joints"] = m["joints"][::-1]
                buf = io.BytesIO()
                np.save(buf, np.frombuffer(json.dumps(m).encode(), np.uint8), allow_pickle=False)
                data = buf.getvalue()
            zout.writestr(item, data)
    with pytest.raises(LibraryError):
        vocabulary.load(other)


# --------------------------------------------------------------------------- cue parsing and placement

@pytest.mark.parametrize("text, message", [
    ("wave", "GESTURE@SECONDS"),
    ("wave@-1", ">= 0"),
    ("wave@nan", ">= 0"),
    ("wave@inf", ">= 0"),
    ("wave@soon", "not a time"),
    ("wa ve@2", "not a gesture name"),
])
def test_bad_cue_text(text, message):
    with pytest.raises(cues.CueError, match=message):
        cues.parse(text)


def test_cue_text_and_marker_names():
    assert cues.parse("wave-right:active@2.5") == cues.Cue("wave-right", "active", 2.5)
    assert cues.parse_name("Bow") == ("bow", "")
    assert cues.parse_name("wave:active") == ("wave", "active")
    assert cues.parse_name("F_012") is None or cues.parse_name("F_012")[0] == "f_012"


def test_placement_refusals(vocab):
    T = 240  # 12 s
    with pytest.raises(cues.CueError, match="unknown gesture 'cartwheel'"):
        cues.place([cues.parse("cartwheel@2")], vocab, T)
    with pytest.raises(cues.CueError, match="no style 'sleepy'.*active, normal"):
        cues.place([cues.parse("wave:sleepy@2")], vocab, T)
    with pytest.raises(cues.CueError, match="outside the audio"):
        cues.place([cues.parse("wave@12.5")], vocab, T)
    with pytest.raises(cues.CueError, match="both move the right arm"):
        cues.place([cues.parse("wave@3"), cues.parse("guide@4.5")], vocab, T)
    with pytest.raises(cues.CueError, match="no bone for LeftArm"):
        cues.place([cues.parse("wave-left@3")], vocab, T, mapped=set(JOINTS) - {"LeftArm"})
    # a right-hand and a left-hand gesture may overlap
    placed = cues.place([cues.parse("wave-left@3"), cues.parse("guide@3.5")], vocab, T)
    assert [p.cue.name for p in placed] == ["wave-left", "guide"]
    # a bare gesture with sides is its right-hand clip
    assert cues.place([cues.parse("wave@3")], vocab, T)[0].clip["label"] == "wave-right"


# --------------------------------------------------------------------------- generation with cues

def test_outside_the_windows_the_motion_is_the_same_bit_for_bit(speech_motion, vocab, bound):
    P = speech_motion
    Q, placed = play(P, vocab, bound, "wave@2.5", "bow@9")
    inside = cues.windows_mask(len(P), placed)
    assert inside.any() and (~inside).any()
    assert np.array_equal(Q[~inside], P[~inside])  # max |difference| = 0
    assert np.abs(Q[inside] - P[inside]).max() > 10.0  # and the cue did something (cm)
    # the same seed without cues is the same motion: cues change nothing before the blend
    again = matching.generate(runtime.load_model(), *audio.load_audio(SPEECH))
    assert np.array_equal(again, P)


def test_wave_frequency_and_amplitude_at_the_cue(speech_motion, vocab, bound):
    for spec, side in (("wave@3", "right"), ("wave-left:active@4", "left"), ("wave-both@6", "right")):
        Q, (pc,) = play(speech_motion, vocab, bound, spec)
        rows, k = clip_rows(pc, len(Q))
        f_out, a_out = cues.wave_measure(Q[rows], side)
        f_clip, a_clip = cues.wave_measure(pc.clip["positions"][k], side)
        assert abs(f_out / f_clip - 1) <= 0.15, (spec, f_out, f_clip)
        assert a_out >= 0.8 * a_clip, (spec, a_out, a_clip)


def test_the_other_arm_goes_on_with_the_speech(speech_motion, vocab, bound):
    P = speech_motion
    Q, (pc,) = play(P, vocab, bound, "wave@3")
    rows, _ = clip_rows(pc, len(P))
    J = JOINTS.index
    # the left hand relative to its shoulder keeps the speech motion's path (the chest turns a
    # little with the spine's light share: within a few cm), the right hand does not
    def rel(X, side):
        return X[rows, J(f"{side}Hand")] - X[rows, J(f"{side}Arm")]
    left = np.linalg.norm(rel(Q, "Left") - rel(P, "Left"), axis=-1)
    right = np.linalg.norm(rel(Q, "Right") - rel(P, "Right"), axis=-1)
    assert np.median(left) < 0.15 * np.median(right), (np.median(left), np.median(right))
    # fingers keep their shape around the hand: distances from the hand as in the speech motion
    for f in ("LeftHandIndex3", "RightHandIndex3", "RightHandThumb3"):
        side = "Left" if f.startswith("Left") else "Right"
        d_q = np.linalg.norm(Q[rows, J(f)] - Q[rows, J(f"{side}Hand")], axis=-1)
        d_p = np.linalg.norm(P[rows, J(f)] - P[rows, J(f"{side}Hand")], axis=-1)
        np.testing.assert_allclose(d_q, d_p, rtol=1e-4)  # float32 of ~10 cm


def test_bow_flexion_at_the_stroke_and_when(speech_motion, vocab, bound):
    for spec in ("bow@6", "bow:active@6"):
        Q, (pc,) = play(speech_motion, vocab, bound, spec)
        flex = cues.spine_flexion(Q)
        clip_flex = cues.spine_flexion(pc.clip["positions"])[pc.clip["stroke"]]
        near = flex[pc.stroke - 2:pc.stroke + 3]  # +-0.1 s at 20 fps
        assert near.max() >= 0.8 * clip_flex, (spec, near.max(), clip_flex)
        # the deepest point of the bow is within 0.1 s of the marker
        lo = pc.stroke - 20
        assert abs(lo + int(np.argmax(flex[lo:pc.stroke + 21])) - pc.stroke) <= 2


def test_guide_arm_extension_at_the_stroke(speech_motion, vocab, bound):
    for spec in ("guide@5", "guide:active@5"):
        Q, (pc,) = play(speech_motion, vocab, bound, spec)
        out = cues.arm_extension(Q, "right")[pc.stroke]
        ref = cues.arm_extension(pc.clip["positions"], "right")[pc.clip["stroke"]]
        assert out >= 0.8 * ref, (spec, out, ref)


def test_join_speeds_within_the_capture(speech_motion, vocab, bound):
    """Every join is the shortest window that keeps each joint at or below the capture's p99
    (or the motion's own speed there); when even the longest does not, it is reported."""
    Q, placed = play(speech_motion, vocab, bound, "wave@2", "bow@6", "guide@9.5", "raise-left@10")
    for pc in placed:
        for key in ("join_in_speed_ratio", "join_out_speed_ratio"):
            # 5 %: what the longest join (2 s) leaves of a clip that starts or ends moving
            assert pc.measures[key] <= 1.05, (str(pc.cue), key, pc.measures[key])
    # no jump anywhere: no step faster than the fastest of the speech motion and the clips
    arm = poses.arm_length(Q)
    v = poses.joint_speeds(Q, 20, arm).max()
    v_ref = max(poses.joint_speeds(speech_motion, 20, arm).max(),
                max(poses.joint_speeds(pc.clip["positions"], 20,
                                                poses.arm_length(pc.clip["positions"])).max()
                    for pc in placed))
    assert v <= 1.05 * v_ref


def test_a_cue_near_the_end_plays_what_fits(speech_motion, vocab, bound):
    P = speech_motion
    Q, (pc,) = play(P, vocab, bound, f"bow@{len(P) / 20:.2f}")
    assert Q.shape == P.shape and np.isfinite(Q).all()
    Q0, (pc0,) = play(P, vocab, bound, "wave@0")
    assert np.isfinite(Q0).all()


# --------------------------------------------------------------------------- library build --label

def test_library_build_label_writes_a_vocabulary(tmp_path, capsys):
    from ddcccae_core import cli

    out = tmp_path / "mine.npz"
    rc = cli.main(["library", "build", "--label", "guide", "--label", "wave-right", "--style", "calm",
                   "--stroke", "1.0", "--stroke", "3.0", str(GUIDE_TAKE), str(WAVE_TAKE), "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    v = vocabulary.load(out)
    assert v.find("guide", "calm")["stroke"] == 20 and v.find("wave-right", "calm")["stroke"] == 60
    assert "gesture vocabulary of 2 clip(s)" in capsys.readouterr().out


@pytest.mark.parametrize("extra, message", [
    (["--label", "guide", "--stroke", "nan"], "stroke nan"),
    (["--label", "guide", "--stroke", "-1"], "outside the clip"),
    (["--label", "Guide!"], "gesture label"),
    (["--label", "guide", "--mirror"], "not for a vocabulary"),
    (["--style", "calm"], "give --label"),
    (["--label", "a", "--label", "b", "--label", "c"], "one per file"),
])
def test_library_build_label_bad_input_one_line_nothing_written(tmp_path, capsys, extra, message):
    from ddcccae_core import cli

    out = tmp_path / "v.npz"
    rc = cli.main(["library", "build", *extra, str(GUIDE_TAKE), str(WAVE_TAKE), "--out", str(out)])
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert rc == 2 and len(err) == 1 and message in err[0], err
    assert not out.exists() and list(tmp_path.iterdir()) == []
