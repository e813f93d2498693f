"""BVH reading/writing, forward kinematics and resampling, on the real fixture captures."""

import json
import math
import re

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ddcccae_core.motion import bvh, skeleton
from ddcccae_core import cli
from ddcccae_core.common.errors import BVHError, FeatureError, GestureError, SkeletonError
from tests.support import FIXTURES

TRINITY = FIXTURES / "trinity" / "gesticulator_output_trinity_skeleton.bvh"
BEAT = FIXTURES / "beat_scott" / "2_scott_0_1_1.bvh"
PYMO = FIXTURES / "pymo" / "AV_8Walk_Meredith_HVHA_Rep1.bvh"


@pytest.fixture(scope="module")
def trinity():
    return bvh.read_bvh(TRINITY)


@pytest.fixture(scope="module")
def beat():
    return bvh.read_bvh(BEAT)


@pytest.fixture(scope="module")
def pymo():
    return bvh.read_bvh(PYMO)


@pytest.fixture(scope="module")
def captures(trinity, beat, pymo):
    return {"trinity": trinity, "beat": beat, "pymo": pymo}


def reference_fk(b: bvh.BVH, frame: int):
    """Joint by joint with scipy: intrinsic Euler angles in channel order, positions replace offsets."""
    pos, rot, col = {}, {}, 0
    for i, chans in enumerate(b.channels):
        values = b.motion[frame, col:col + len(chans)]
        col += len(chans)
        t = b.offsets[i].copy()
        axes, angles = "", []
        for name, v in zip(chans, values):
            if name.endswith("position"):
                t["XYZ".index(name[0])] = v
            else:
                axes += name[0]
                angles.append(v)
        r = Rotation.from_euler(axes, angles, degrees=True) if axes else Rotation.identity()
        p = b.parents[i]
        if p < 0:
            pos[i], rot[i] = t, r
        else:
            pos[i], rot[i] = pos[p] + rot[p].apply(t), rot[p] * r
    return (np.array([pos[i] for i in range(b.n_joints)]),
            np.array([rot[i].as_matrix() for i in range(b.n_joints)]))


# --- parsing the real files ------------------------------------------------------------


def test_parses_the_three_captures(trinity, beat, pymo):
    assert (trinity.n_joints, trinity.n_frames, trinity.fps) == (57, 520, 20.0)
    assert (beat.n_joints, beat.n_frames, beat.fps) == (75, 957, 15.0)
    assert (pymo.n_joints, pymo.n_frames, pymo.fps) == (23, 1064, 120.0)
    assert pymo.frame_time == pytest.approx(0.008333)
    assert trinity.names[:3] == ["Hips", "Spine", "Spine1"] and trinity.parents[0] == -1
    assert trinity.names[trinity.parents[trinity.index("RightHandIndex2")]] == "RightHandIndex1"
    assert trinity.motion.shape == (520, 6 + 56 * 3)
    assert np.allclose(trinity.offsets[trinity.index("Spine")], [0.0, 13.2085, -1.60436])
    # Trinity writes "End site", BEAT and PyMO "End Site": both are read.
    assert (len(trinity.end_sites), len(beat.end_sites), len(pymo.end_sites)) == (14, 13, 7)
    assert np.allclose(pymo.end_sites[pymo.index("Head")], [0.0, 17.1, 0.0], atol=20)


def test_channel_orders(trinity, beat, pymo):
    assert trinity.channels[0] == ["Xposition", "Yposition", "Zposition",
                                   "Zrotation", "Xrotation", "Yrotation"]
    assert all(c == ["Zrotation", "Xrotation", "Yrotation"] for c in trinity.channels[1:])
    for b in (beat, pymo):
        assert b.channels[0] == ["Xposition", "Yposition", "Zposition", "Xrotation", "Yrotation", "Zrotation"]
        assert all(c == ["Xrotation", "Yrotation", "Zrotation"] for c in b.channels[1:])


@pytest.mark.parametrize("frame_time, fps", [
    (0.008333, 120.0), (0.0666667, 15.0), (0.05, 20.0), (0.016667, 60.0),
    (0.033367, 30000 / 1001), (0.016683, 60000 / 1001), (0.03, 1 / 0.03),
])
def test_fps_undoes_frame_time_rounding(trinity, frame_time, fps):
    b = bvh.BVH(trinity.names, trinity.parents, trinity.offsets, trinity.channels,
                trinity.end_sites, frame_time, trinity.motion[:2])
    assert b.fps == pytest.approx(fps, rel=1e-9)


def test_crlf_tabs_spaces_braces_and_scientific_notation(tmp_path, trinity):
    text = TRINITY.read_text()
    head, motion = text.split("MOTION\n")
    lines = motion.splitlines()
    sci = "\n".join(lines[:2] + [" ".join(f"{float(v):.12e}" for v in row.split()) for row in lines[2:]])
    # Spaces for tabs, braces on the declaration line, "End Site" spelling, blank lines, CRLF.
    head = re.sub(r"\n\s*\{", " {", head).replace("\t", "   ").replace("End site", "End  Site")
    variant = (head + "MOTION\n" + sci.replace("\n", "  \n\n")).replace("\n", "\r\n")
    path = tmp_path / "variant.bvh"
    path.write_bytes(variant.encode())
    b = bvh.read_bvh(path)
    assert b.names == trinity.names and b.channels == trinity.channels
    assert np.array_equal(b.parents, trinity.parents) and np.array_equal(b.offsets, trinity.offsets)
    assert b.end_sites.keys() == trinity.end_sites.keys()
    assert b.frame_time == trinity.frame_time
    np.testing.assert_allclose(b.motion, trinity.motion, rtol=1e-11, atol=1e-12)


# --- writing ---------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["trinity", "beat", "pymo"])
def test_write_read_round_trip(tmp_path, captures, name):
    b = captures[name]
    path = bvh.write_bvh(tmp_path / f"{name}.bvh", b)
    raw = path.read_bytes()
    assert raw.startswith(b"HIERARCHY\nROOT Hips\n{\n\tOFFSET ") and b"\r" not in raw
    assert f"MOTION\nFrames: {b.n_frames}\nFrame Time: ".encode() in raw
    back = bvh.read_bvh(path)
    assert back.names == b.names and back.channels == b.channels
    assert np.array_equal(back.parents, b.parents)
    assert back.end_sites.keys() == b.end_sites.keys()
    for j, off in b.end_sites.items():
        np.testing.assert_allclose(back.end_sites[j], off, atol=1e-6)
    np.testing.assert_allclose(back.offsets, b.offsets, atol=1e-6)
    np.testing.assert_allclose(back.motion, b.motion, atol=1e-5)
    assert back.fps == b.fps
    np.testing.assert_allclose(bvh.forward_kinematics(back), bvh.forward_kinematics(b), atol=1e-4)


def test_write_refuses_inconsistent_motion(tmp_path, trinity):
    b = bvh.BVH(trinity.names, trinity.parents, trinity.offsets, trinity.channels,
                trinity.end_sites, trinity.frame_time, trinity.motion[:, :-1], source="take.bvh")
    with pytest.raises(BVHError, match=r"take.bvh: motion must be \(frames, 174\), got \(520, 173\)"):
        bvh.write_bvh(tmp_path / "x.bvh", b)
    assert not (tmp_path / "x.bvh").exists()


# --- forward kinematics ----------------------------------------------------------------


def test_fk_by_hand_rotation_order():
    """Zrotation Xrotation means R = Rz @ Rx (intrinsic, as written), not Rx @ Rz."""
    text = TINY.replace("0 90 0 0 0 0 0 0 0\n1 91 0 90 0 0 0 90 0",
                        "0 0 0 90 90 0 0 0 0\n0 0 0 0 0 0 0 0 0")
    b = bvh.parse_bvh(text)
    p = bvh.forward_kinematics(b)
    # Root at the origin (position channels replace the OFFSET); Spine's offset (0, 10, 0):
    # Rx(90) takes it to (0, 0, 10), then Rz(90) leaves it there. Rx @ Rz would give (-10, 0, 0).
    np.testing.assert_allclose(p[0, 1], [0, 0, 10], atol=1e-12)
    np.testing.assert_allclose(p[1, 1], [0, 10, 0], atol=1e-12)


@pytest.mark.parametrize("name", ["trinity", "beat", "pymo"])
def test_fk_matches_scipy_reference(captures, name):
    b = captures[name]
    positions, rotations = bvh.forward_kinematics(b, rotations=True)
    assert positions.shape == (b.n_frames, b.n_joints, 3)
    for frame in (0, b.n_frames // 3, b.n_frames - 1):
        ref_p, ref_r = reference_fk(b, frame)
        np.testing.assert_allclose(positions[frame], ref_p, atol=1e-9)
        np.testing.assert_allclose(rotations[frame], ref_r, atol=1e-12)


def test_fk_any_channel_order_and_position_channels(trinity):
    """Every Euler order, random large angles, and translation channels on non-root joints."""
    rng = np.random.default_rng(7)
    orders = ["XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX"]
    channels = [["Yposition", "Xrotation", "Zposition", "Zrotation", "Yrotation"] if i % 5 == 0 else
                [f"{a}rotation" for a in orders[i % 6]] for i in range(trinity.n_joints)]
    n_ch = sum(map(len, channels))
    b = bvh.BVH(trinity.names, trinity.parents, trinity.offsets, channels, trinity.end_sites,
                trinity.frame_time, rng.uniform(-180, 180, (4, n_ch)))
    positions, rotations = bvh.forward_kinematics(b, rotations=True)
    for frame in range(4):
        ref_p, ref_r = reference_fk(b, frame)
        np.testing.assert_allclose(positions[frame], ref_p, atol=1e-9)
        np.testing.assert_allclose(rotations[frame], ref_r, atol=1e-12)


def test_fk_in_blocks_equals_fk_at_once(trinity, monkeypatch):
    whole_p, whole_r = bvh.forward_kinematics(trinity, rotations=True)
    monkeypatch.setattr(bvh, "_FK_BLOCK_FRAMES", 97)  # 520 frames: 5 full blocks and a partial one
    p, r = bvh.forward_kinematics(trinity, rotations=True)
    np.testing.assert_array_equal(p, whole_p)
    np.testing.assert_array_equal(r, whole_r)


def test_local_transforms_are_frame_major(beat):
    rot, trans = bvh.local_rotations(beat), bvh.local_translations(beat)
    assert rot.shape == (957, 75, 3, 3) and trans.shape == (957, 75, 3)
    j, f = beat.index("RightForeArm"), 400
    start = beat.channel_start()[j]
    ref = Rotation.from_euler("XYZ", beat.motion[f, start:start + 3], degrees=True).as_matrix()
    np.testing.assert_allclose(rot[f, j], ref, atol=1e-12)
    np.testing.assert_array_equal(trans[f, j], beat.offsets[j])
    np.testing.assert_array_equal(trans[:, 0], beat.motion[:, :3])  # root: channels, not OFFSET


def test_six_channels_with_offsets_pose_like_three(trinity):
    """A file that gives every joint position channels equal to its offset (ZEGGS style)."""
    rot_cols = np.concatenate([s + np.arange(3) + (3 if i == 0 else 0)
                               for i, s in enumerate(trinity.channel_start())])
    rots = trinity.motion[:, rot_cols].reshape(trinity.n_frames, trinity.n_joints, 3)
    pos = np.broadcast_to(trinity.offsets, rots.shape).copy()
    pos[:, 0] = trinity.motion[:, :3]
    six_channels = ["Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Yrotation"]
    six = bvh.BVH(trinity.names, trinity.parents, trinity.offsets, [six_channels] * trinity.n_joints,
                  trinity.end_sites, trinity.frame_time,
                  np.concatenate([pos, rots], axis=2).reshape(trinity.n_frames, -1))
    np.testing.assert_allclose(bvh.forward_kinematics(six), bvh.forward_kinematics(trinity), atol=1e-9)


@pytest.mark.parametrize("name", ["trinity", "beat", "pymo"])
def test_fk_on_real_capture_is_a_plausible_body(captures, name):
    b = captures[name]
    p = bvh.forward_kinematics(b)
    # Bones keep their length in every frame (joints without translation channels).
    for i, parent in enumerate(b.parents):
        length = np.linalg.norm(b.offsets[i])
        if parent < 0 or length < 1e-6 or any(c.endswith("position") for c in b.channels[i]):
            continue
        dist = np.linalg.norm(p[:, i] - p[:, parent], axis=1)
        np.testing.assert_allclose(dist, length, rtol=1e-4, err_msg=b.names[i])
    y = p[..., 1].mean(axis=0)  # Y is up
    head, hips = y[b.index("Head")], y[b.index("Hips")]
    # Units differ (BEAT cm, PyMO inches): compare with the hips' height above the lowest joint.
    assert head - hips > 0.4 * (hips - p[..., 1].min())
    assert y[b.index("LeftHand")] < head and y[b.index("RightHand")] < head


# --- resampling ------------------------------------------------------------------------


def test_resample_real_120fps_capture_to_20(pymo):
    p = bvh.forward_kinematics(pymo)
    out = bvh.resample_positions(p, pymo.fps, 20.0)
    assert pymo.duration == pytest.approx(8.86, abs=0.01)
    assert out.shape == (178, 23, 3) and out.dtype == np.float64
    # Walking is band-limited enough that the low-passed frames stay close to plain decimation
    # (this capture is in inches; the walker covers ~240 of them).
    err = np.abs(out - p[::6][:178])
    assert err.mean() < 0.02 and err.max() < 0.5


def test_resample_15fps_beat_up_to_20(beat):
    p = bvh.forward_kinematics(beat)
    out = bvh.resample_positions(p.astype(np.float32), 15.0, 20.0)
    assert out.shape == (1275, 75, 3) and out.dtype == np.float32
    # Output frame 4k is at 0.2k s = input frame 3k exactly; frames between are linear blends.
    np.testing.assert_allclose(out[::4], p[:1275 // 4 * 3 + 1:3], atol=1e-4)
    np.testing.assert_allclose(out[1], 0.25 * p[0] + 0.75 * p[1], atol=1e-4)


def test_integer_ratio_reproduces_decimation_of_band_limited_motion():
    t = np.arange(600) / 60.0
    x = np.stack([10 * np.sin(2 * np.pi * f * t + f) for f in (0.3, 1.0, 2.5, 4.0)], axis=1)
    out = bvh.resample_positions(x, 60.0, 20.0)
    assert out.shape == (200, 4)
    err = np.abs(out - x[::3])
    assert err[10:-10].max() < 1e-3 * 10  # interior: the filter is flat below 8 Hz
    assert err.max() < 0.03 * 10  # the first/last 0.5 s see the odd-reflection padding


def test_downsampling_suppresses_aliasing():
    """25 Hz at 120 fps would alias to 5 Hz at full amplitude under plain decimation."""
    x = np.sin(2 * np.pi * 25 * np.arange(1200) / 120.0)
    out = bvh.resample_positions(x, 120.0, 20.0)
    assert np.sqrt(np.mean(x[::6] ** 2)) > 0.7
    assert np.sqrt(np.mean(out[10:-10] ** 2)) < 1e-3


@pytest.mark.parametrize("fps_in", [120.0, 60.0, 59.94, 30.0, 24.0])
def test_anti_aliasing_response(fps_in):
    """At 20 fps out: motion up to 8 Hz keeps its amplitude, motion from 12 Hz up is removed.

    Between input frames linear interpolation adds its own, known error: at a fraction d
    of the way between two frames, at most d (1 - d) / 2 * (2 pi f / fps_in)^2 of the amplitude.
    """
    t = np.arange(int(20 * fps_in)) / fps_in  # 20 s
    t_out = np.arange(bvh.resampled_length(len(t), fps_in, 20.0)) / 20.0
    d = (t_out * fps_in) % 1.0
    inner = slice(10, -10)  # the filter's reach into the end padding
    for freq in (2.0, 7.0, 8.0):
        out = bvh.resample_positions(np.sin(2 * np.pi * freq * t), fps_in, 20.0)
        bound = 1e-3 + d * (1 - d) / 2 * (2 * np.pi * freq / fps_in) ** 2
        err = np.abs(out - np.sin(2 * np.pi * freq * t_out))
        assert np.all(err[inner] <= bound[inner]), f"{freq} Hz: {np.max(err[inner] - bound[inner])} over"
    for freq in [f for f in (12.5, 14.0, 25.0) if f < fps_in / 2 - 0.2]:  # 24 fps has no such band
        out = bvh.resample_positions(np.sin(2 * np.pi * freq * t), fps_in, 20.0)
        assert np.abs(out[inner]).max() < 2e-3, f"{freq} Hz"


@pytest.mark.parametrize("fps_in, fps_out", [
    (120.0, 20.0), (59.94, 20.0), (29.97, 20.0), (24.0, 20.0), (23.976, 20.0), (15.0, 20.0),
    (20.0, 59.94), (100.0, 30.0), (20.0, 20.0),
])
def test_linear_motion_is_reproduced_at_any_rate(fps_in, fps_out):
    n = 317
    t_in = np.arange(n) / fps_in
    x = np.stack([3.0 + 2.0 * t_in, -1.5 * t_in], axis=1)[:, None, :]  # (F, 1, 2)
    out = bvh.resample_positions(x, fps_in, fps_out)
    n_out = math.floor((n - 1) * fps_out / fps_in) + 1
    assert out.shape == (n_out, 1, 2)
    assert (n_out - 1) / fps_out <= t_in[-1] + 1e-9 < n_out / fps_out  # last frame inside, next outside
    t_out = np.arange(n_out) / fps_out
    np.testing.assert_allclose(out[:, 0, 0], 3.0 + 2.0 * t_out, atol=1e-9)
    np.testing.assert_allclose(out[:, 0, 1], -1.5 * t_out, atol=1e-9)


def test_resampled_length_exact_ratios():
    assert bvh.resampled_length(1064, 120.0, 20.0) == 178
    assert bvh.resampled_length(1069, 120.0, 20.0) == 179  # 8.9 s exactly: the last frame is kept
    assert bvh.resampled_length(1, 15.0, 20.0) == 1


@pytest.mark.parametrize("args, message", [
    ((np.zeros((0, 3)), 60.0, 20.0), "at least one frame"),
    ((np.zeros((5, 3)), 0.0, 20.0), "fps_in must be a positive frame rate, got 0.0"),
    ((np.zeros((5, 3)), 60.0, float("nan")), "fps_out must be a positive"),
    ((np.array([[0.0], [np.nan]]), 60.0, 20.0), "NaN or infinite"),
    ((np.array(["a", "b"]), 60.0, 20.0), "numeric"),
])
def test_resample_bad_input(args, message):
    with pytest.raises(FeatureError, match=re.escape(message)):
        bvh.resample_positions(*args)


# --- the model's motion stream ---------------------------------------------------------


def test_upper_body_positions_trinity(trinity):
    out = bvh.upper_body_positions(trinity)
    assert out.shape == (520, 45, 3) and out.dtype == np.float32
    p = bvh.forward_kinematics(trinity)
    idx = [trinity.index(n) for n in json.loads((FIXTURES / "trinity" / "upper_body_45.json").read_text())]
    np.testing.assert_allclose(out, p[:, idx] - p[:, :1], atol=1e-4)
    y = out[..., 1].mean(axis=0)
    head = skeleton.JOINT_INDEX["Head"]
    assert y[head] > 40  # cm above the hips
    assert y[skeleton.JOINT_INDEX["LeftHand"]] < y[head] and y[skeleton.JOINT_INDEX["RightHand"]] < y[head]
    assert bvh.upper_body_positions(trinity, fps=30.0).shape == (779, 45, 3)


def test_upper_body_positions_beat_is_resampled_to_20fps(beat):
    out = bvh.upper_body_positions(beat)
    assert out.shape == (1275, 45, 3) and out.dtype == np.float32
    assert np.isfinite(out).all()
    # BEAT's Spine1-3 and Head channels are zero, so the spine above Spine moves rigidly with it.
    spine, spine3 = skeleton.JOINT_INDEX["Spine"], skeleton.JOINT_INDEX["Spine3"]
    d = np.linalg.norm(out[:, spine3] - out[:, spine], axis=1)
    assert d.std() < 1e-2 * d.mean()


def test_upper_body_positions_names_the_missing_joints(pymo):
    with pytest.raises(SkeletonError) as info:
        bvh.upper_body_positions(pymo)
    msg = str(info.value)
    assert str(PYMO) in msg and "lacks 33 of the 45 upper-body joints" in msg
    assert "Spine1" in msg and "Neck1" in msg and "LeftHandPinky3" in msg
    assert "LeftHand," not in msg  # present joints are not listed


def test_cli_positions(tmp_path, capsys):
    out = tmp_path / "pos" / "trinity.npy"
    assert cli.main(["positions", str(TRINITY), "-o", str(out)]) == 0
    arr = np.load(out, allow_pickle=False)
    assert arr.shape == (520, 45, 3) and arr.dtype == np.float32
    assert cli.main(["positions", str(PYMO), "-o", str(tmp_path / "x.npy")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and "lacks 33" in err[0]


def test_trinity_rest_is_the_bundled_hierarchy(trinity):
    rest = bvh.trinity_rest()
    assert rest.names == trinity.names and rest.channels == trinity.channels
    assert np.array_equal(rest.parents, trinity.parents)
    np.testing.assert_allclose(rest.offsets, trinity.offsets)
    assert rest.n_frames == 1 and not rest.motion.any() and rest.fps == 20.0


# --- bad input -------------------------------------------------------------------------

TINY = """HIERARCHY
ROOT Hips
{
\tOFFSET 0 90 0
\tCHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
\tJOINT Spine
\t{
\t\tOFFSET 0 10 0
\t\tCHANNELS 3 Zrotation Xrotation Yrotation
\t\tEnd Site
\t\t{
\t\t\tOFFSET 0 5 0
\t\t}
\t}
}
MOTION
Frames: 2
Frame Time: 0.05
0 90 0 0 0 0 0 0 0
1 91 0 90 0 0 0 90 0
"""


def test_tiny_file_parses():
    b = bvh.parse_bvh(TINY)
    assert b.names == ["Hips", "Spine"] and b.n_frames == 2 and b.n_channels == 9
    np.testing.assert_allclose(bvh.forward_kinematics(b)[1, 1], [-9, 91, 0], atol=1e-12)


ROW0, ROW1 = "0 90 0 0 0 0 0 0 0", "1 91 0 90 0 0 0 90 0"
SPINE_CHANNELS = "CHANNELS 3 Zrotation Xrotation Yrotation"
ROOT_CHANNELS = "\tCHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation\n"

BAD = [
    # (what, text replaced in TINY, replacement, message, line of the error or None)
    ("no HIERARCHY", "HIERARCHY\n", "", "expected HIERARCHY", 1),
    ("not a BVH", TINY, "RIFF....WAVEfmt\n", "expected HIERARCHY at the start", 1),
    ("no MOTION", TINY[TINY.index("MOTION"):], "", "no MOTION line after the hierarchy", None),
    ("MOTION misspelt", "MOTION", "MOTIONS", "expected MOTION after the hierarchy", 16),
    ("no CHANNELS", f"\t\t{SPINE_CHANNELS}\n", "", "joint 'Spine' (line 6) has no CHANNELS line", None),
    ("root without CHANNELS", ROOT_CHANNELS, "", "joint 'Hips' (line 2) has no CHANNELS line", 5),
    ("CHANNELS count", SPINE_CHANNELS, "CHANNELS 3 Zrotation Xrotation",
     "CHANNELS of joint 'Spine': says 3 channels but lists 2", 9),
    ("CHANNELS not a number", "CHANNELS 3", "CHANNELS three", "channel count 'three' is not an integer", 9),
    ("CHANNELS unknown", "CHANNELS 3 Zrotation", "CHANNELS 3 Wrotation", "unknown channel 'Wrotation'", 9),
    ("OFFSET short", "OFFSET 0 10 0", "OFFSET 0 10", "OFFSET needs 3 numbers, found 2", 8),
    ("NaN offset", "OFFSET 0 10 0", "OFFSET 0 nan 0", "OFFSET has a NaN or infinite value", 8),
    ("unclosed", "\t}\n}\n", "\t}\n", "MOTION before the hierarchy is closed", 15),
    ("truncated", "Frames: 2", "Frames: 5", "'Frames: 5' but the file has only 2 motion rows", None),
    ("extra row", f"{ROW1}\n", f"{ROW1}\n{ROW0}\n", "more motion rows than 'Frames: 2'", 21),
    ("short row", ROW1, ROW1[:-2], "motion frame 1 has 8 values, the hierarchy has 9 channels", 20),
    ("long row", ROW0, ROW0 + " 0", "motion frame 0 has 10 values", 19),
    ("non-numeric", ROW1, "1 91 0 90 0 0 0 abc 0",
     "non-numeric value 'abc' in motion frame 1 (joint 'Spine' Xrotation)", 20),
    ("NaN", ROW0, "nan" + ROW0[1:], "'nan' (not finite) in motion frame 0 (joint 'Hips' Xposition)", 19),
    ("Inf", ROW1, ROW1[:-1] + "-inf", "'-inf' (not finite) in motion frame 1 (joint 'Spine' Yrotation)", 20),
    ("zero frame time", "Frame Time: 0.05", "Frame Time: 0",
     "frame time must be a positive number of seconds, found 0", 18),
    ("negative frame time", "Frame Time: 0.05", "Frame Time: -0.05",
     "frame time must be a positive number of seconds, found -0.05", 18),
    ("frame time text", "Frame Time: 0.05", "Frame Time: fast", "frame time 'fast' is not a number", 18),
    ("no Frames", "Frames: 2\n", "", "expected 'Frames: N' after MOTION", 17),
]


@pytest.mark.parametrize("what, old, new, message, line", BAD, ids=[b[0] for b in BAD])
def test_bad_bvh_gives_one_clear_error(tmp_path, what, old, new, message, line):
    assert old in TINY
    path = tmp_path / "take.bvh"
    path.write_text(TINY.replace(old, new, 1))
    with pytest.raises(BVHError) as info:
        bvh.read_bvh(path)
    msg = str(info.value)
    assert isinstance(info.value, GestureError)
    assert msg.startswith(f"{path}:" + (f"{line}: " if line else ""))
    assert message in msg


def test_unreadable_files(tmp_path):
    with pytest.raises(BVHError, match="no such BVH file"):
        bvh.read_bvh(tmp_path / "missing.bvh")
    with pytest.raises(BVHError, match="not a BVH file"):
        bvh.read_bvh(FIXTURES / "beat_scott" / "2_scott_0_1_1.wav")
    with pytest.raises(BVHError, match="cannot read"):
        bvh.read_bvh(tmp_path)
