"""Key reduction (ddcccae_core.motion.keyreduce) on real captured motion: the error bound holds at
every frame in every rotation mode, the keys sit at the turning points, forced frames are
kept, and degenerate or bad input is handled. Blender's own playback of the written curves is
checked in tests/blender/test_simplify.py."""

import math

import numpy as np
import pytest

from ddcccae_core.motion import bvh, keyreduce, rotations
from ddcccae_core.common.errors import GestureError, RangeError
from tests.support import FIXTURES

BEAT_BVH = FIXTURES / "beat_scott" / "2_scott_0_1_1.bvh"  # real capture, 15 fps


@pytest.fixture(scope="module")
def capture():
    """(frames (T,), quaternions (T, J, 4) sign-continuous) of the moving joints of the BEAT
    take: its first 30 s at 15 fps, real motion with fast strokes."""
    take = bvh.read_bvh(BEAT_BVH)
    rot = bvh.local_rotations(take)[:450]
    quats = rotations.make_continuous(rotations.matrix_to_quat(rot))
    moving = np.ptp(quats, axis=0).max(axis=1) > 1e-3
    return np.arange(1.0, len(quats) + 1), quats[:, moving]


def channels(quats: np.ndarray, mode: str) -> np.ndarray:
    """(T, C) channel values of one bone in ``mode``, continuous, as addon/keyframes writes them."""
    if mode == "QUATERNION":
        return quats
    if mode == "AXIS_ANGLE":
        return rotations.quat_to_axis_angle(quats)
    return rotations.continuous_euler(rotations.quat_to_matrix(quats)[:, None], mode)[:, 0]


def played_error(frames, values, keys, mode) -> np.ndarray:
    """Degrees between the dense motion and the curves through float32 keys, every frame."""
    played = keyreduce.evaluate(frames[keys], values[keys].astype(np.float32), frames)
    return keyreduce.rotation_error_deg(played, values, mode)


@pytest.mark.parametrize("tolerance", [0.5, 1.0, 3.0])
def test_every_frame_of_real_motion_stays_within_the_tolerance(capture, tolerance):
    frames, quats = capture
    values = [quats[:, j] for j in range(quats.shape[1])]
    found = keyreduce.reduce_bones(frames, values, ["QUATERNION"] * len(values), tolerance)
    errors = np.concatenate([played_error(frames, v, k, "QUATERNION") for v, k in zip(values, found)])
    assert errors.max() <= tolerance
    share = sum(map(len, found)) / (len(frames) * len(values))
    assert share < 0.6  # fewer keys, even at 15 fps capture (fast strokes between frames)
    assert errors.mean() > 0.05 * tolerance  # the tolerance is used, not wasted on extra keys


@pytest.mark.parametrize("mode", ["XYZ", "ZXY", "YZX", "AXIS_ANGLE"])
def test_euler_and_axis_angle_bones_stay_within_the_tolerance(capture, mode):
    frames, quats = capture
    values = [channels(quats[:, j], mode) for j in range(0, quats.shape[1], 4)]
    found = keyreduce.reduce_bones(frames, values, [mode] * len(values), 1.0)
    for v, k in zip(values, found):
        assert played_error(frames, v, k, mode).max() <= 1.0
        assert len(k) < len(frames)


def test_bones_at_once_equal_bones_one_by_one(capture):
    frames, quats = capture
    values = [quats[:, j] for j in range(6)] + [channels(quats[:, 6], "XYZ")]
    modes = ["QUATERNION"] * 6 + ["XYZ"]
    together = keyreduce.reduce_bones(frames, values, modes, 1.0)
    for v, mode, k in zip(values, modes, together):
        assert np.array_equal(k, keyreduce.reduce_keys(frames, v, mode, 1.0))


def test_passes_split_to_bound_memory_find_the_same_keys(capture, monkeypatch):
    frames, quats = capture
    values = [quats[:, j] for j in range(5)]
    one_pass = keyreduce.reduce_bones(frames, values, ["QUATERNION"] * 5, 1.0)
    monkeypatch.setattr(keyreduce, "MAX_ROWS", 2 * len(frames))  # two bones per pass
    split = keyreduce.reduce_bones(frames, values, ["QUATERNION"] * 5, 1.0)
    assert all(np.array_equal(a, b) for a, b in zip(one_pass, split))


def test_keys_sit_on_the_turning_points():
    """A forearm swinging 40 degrees back and forth (uneven strokes): every reversal is a key,
    exactly on its frame, and the handles there are flat (no overshoot past the pose)."""
    frames = np.arange(0.0, 240.0)
    phase = 2 * np.pi * (frames / 37.0 + 0.15 * np.sin(frames / 23.0))
    angle = np.radians(20.0) * np.sin(phase) + np.radians(5.0) * np.sin(frames / 61.0)
    quats = rotations.quat_from_axis_angle(np.array([0.6, 0.0, 0.8]), angle)
    keys = keyreduce.reduce_keys(frames, quats, "QUATERNION", 1.0)
    turns = np.flatnonzero((np.diff(angle)[:-1] > 0) != (np.diff(angle)[1:] > 0)) + 1
    assert len(turns) >= 10
    assert set(turns) <= set(keys)
    assert len(keys) < len(frames) / 4
    h1x, h1y, h2x, h2y = keyreduce.handles(frames[keys], quats[keys])
    at = np.searchsorted(keys, turns)
    y = quats[keys][at]
    # the x and z channels turn with the angle: flat handles there
    np.testing.assert_array_equal(h1y[at][:, [1, 3]], y[:, [1, 3]])
    np.testing.assert_array_equal(h2y[at][:, [1, 3]], y[:, [1, 3]])


def test_auto_clamped_handles_never_overshoot_their_keys():
    """Blender's AUTO_CLAMPED guarantee, on random keys: between two keys the curve stays
    between their values, and an inner key's handles span 0.39 of each gap."""
    rng = np.random.default_rng(3)
    xk = np.cumsum(rng.integers(1, 12, 60)).astype(float)
    yk = rng.normal(size=(60, 3))
    x = np.linspace(xk[0], xk[-1], 4000)
    y = keyreduce.evaluate(xk, yk, x)
    j = np.clip(np.searchsorted(xk, x, side="right") - 1, 0, len(xk) - 2)
    lo = np.minimum(yk[j], yk[j + 1]) - 1e-12
    hi = np.maximum(yk[j], yk[j + 1]) + 1e-12
    assert ((y >= lo) & (y <= hi)).all()
    h1x, _, h2x, _ = keyreduce.handles(xk, yk)
    gap_before, gap_after = np.diff(xk)[:-1], np.diff(xk)[1:]
    capped = (gap_before <= 5 * gap_after) & (gap_after <= 5 * gap_before)
    fraction = 1.0 / keyreduce.HANDLE_LENGTH
    np.testing.assert_allclose(((xk[1:-1] - h1x[1:-1]) / gap_before)[capped], fraction, rtol=1e-12)
    np.testing.assert_allclose(((h2x[1:-1] - xk[1:-1]) / gap_after)[capped], fraction, rtol=1e-12)
    np.testing.assert_array_equal(keyreduce.evaluate(xk, yk, xk), yk)  # at a key: its value


def test_keep_frames_are_keys(capture):
    frames, quats = capture
    keep = [7.0, 8.0, 120.0, 333.0]
    keys = keyreduce.reduce_keys(frames, quats[:, 0], "QUATERNION", 2.0, keep_frames=keep)
    assert set(np.searchsorted(frames, keep)) <= set(keys)
    assert played_error(frames, quats[:, 0], keys, "QUATERNION").max() <= 2.0
    # per bone: only the named bone gets the forced key
    values = [quats[:, 0], quats[:, 1]]
    plain = keyreduce.reduce_bones(frames, values, ["QUATERNION"] * 2, 2.0)
    forced = keyreduce.reduce_bones(frames, values, ["QUATERNION"] * 2, 2.0, keep_frames={1: [333.0]})
    assert np.array_equal(forced[0], plain[0])
    assert 332 in forced[1]


def test_a_hold_needs_keys_only_at_its_ends():
    """A pose held from frame 40 to 70 (the poses engineer keeps its ends): Blender's clamp
    flattens both ends' handles (level neighbours), so the curve is exactly the pose in between
    and no key lands inside."""
    frames = np.arange(0.0, 120.0)
    angle = np.radians(25.0) * np.sin(frames / 11.0)
    angle[40:71] = angle[40]
    quats = rotations.quat_from_axis_angle(np.array([0.0, 0.6, 0.8]), angle)
    keys = keyreduce.reduce_keys(frames, quats, "QUATERNION", 0.5, keep_frames=[40.0, 70.0])
    assert {40, 70} <= set(keys) and not set(keys) & set(range(41, 70))
    played = keyreduce.evaluate(frames[keys], quats[keys], frames[40:71])
    # the Bernstein weights sum to 1 up to rounding: the pose to 1 ulp
    np.testing.assert_allclose(played, np.broadcast_to(quats[40], played.shape), rtol=0, atol=4e-16)


def test_degenerate_curves():
    frames = np.arange(10.0, 60.0)
    still = np.tile([0.9, 0.1, 0.3, 0.3], (50, 1)) / np.linalg.norm([0.9, 0.1, 0.3, 0.3])
    assert keyreduce.reduce_keys(frames, still, "QUATERNION", 1.0).tolist() == [0, 49]
    assert keyreduce.reduce_keys([5.0], still[:1], "QUATERNION", 1.0).tolist() == [0]
    assert keyreduce.reduce_keys([5.0, 6.0], still[:2], "QUATERNION", 1.0).tolist() == [0, 1]
    moving = rotations.quat_from_axis_angle(np.array([0.0, 1.0, 0.0]), np.linspace(0, 1, 50))
    assert keyreduce.reduce_keys(frames, moving, "QUATERNION", 0.0).tolist() == list(range(50))
    assert keyreduce.reduce_bones(frames, [], [], 1.0) == []


@pytest.mark.parametrize("tolerance", [-0.1, math.nan, math.inf, 45.01, "1", True, None])
def test_bad_tolerance_is_refused(tolerance):
    with pytest.raises(RangeError, match="simplify"):
        keyreduce.reduce_keys(np.arange(3.0), np.tile([1.0, 0, 0, 0], (3, 1)), "QUATERNION", tolerance)


def test_bad_arrays_are_refused():
    frames = np.arange(4.0)
    q = np.tile([1.0, 0, 0, 0], (4, 1))
    bad = q.copy()
    bad[2, 1] = np.nan
    cases = [
        (frames, bad, "QUATERNION", {}, "finite"),
        (frames, q[:, :3], "QUATERNION", {}, "shape"),
        (frames, q, "XYZ", {}, "shape"),
        (frames, q, "EULER", {}, "rotation mode"),
        (frames[::-1], q, "QUATERNION", {}, "increasing"),
        (np.array([0, 1, np.nan, 3]), q, "QUATERNION", {}, "finite"),
        (np.zeros(0), q[:0], "QUATERNION", {}, "non-empty"),
        (frames, q, "QUATERNION", {"keep_frames": [1.5]}, "frame 1.5"),
        (frames, q, "QUATERNION", {"keep_frames": [9.0]}, "frame 9"),
        (frames, q, "QUATERNION", {"keep_frames": [np.nan]}, "finite"),
    ]
    for f, v, mode, kw, words in cases:
        with pytest.raises(GestureError, match=words):
            keyreduce.reduce_keys(f, v, mode, 1.0, **kw)
    with pytest.raises(GestureError, match="bone outside"):
        keyreduce.reduce_bones(frames, [q], ["QUATERNION"], 1.0, keep_frames={3: [1.0]})


@pytest.mark.parametrize("n_frames", [3, 4, 5])
def test_a_motion_that_keys_every_frame_keeps_every_frame(n_frames):
    # Random rotations a frame apart turn at every frame: every frame is a key, and no stretch
    # between keys is left to check (once an IndexError on the empty check).
    rng = np.random.default_rng(0)
    values = []
    for _ in range(2):
        q = rng.normal(size=(n_frames, 4))
        q /= np.linalg.norm(q, axis=1, keepdims=True)
        values.append(q * np.sign(q[:, :1]))
    found = keyreduce.reduce_bones(np.arange(n_frames, dtype=float), values, ["QUATERNION"] * 2, 1.0)
    assert [list(f) for f in found] == [list(range(n_frames))] * 2
