"""Key reduction with an error bound: few Bézier keys, at the extremes, that Blender plays
back within a tolerance of the dense motion (numpy only; runs inside Blender).

The dense motion is one key per scene frame per channel. :func:`reduce_keys` keeps, per bone,
the frames at which ALL the bone's channels get a key (an animator edits a pose, not a
channel), such that the bone's rotation evaluated at every frame from the reduced curves, as
Blender evaluates them, stays within ``tolerance_deg`` of the dense rotation.

How Blender plays the reduced curves back is modelled here (:func:`handles`,
:func:`evaluate`), from Blender's own ``calchandleNurb_intern`` (blenkernel ``curve.cc``) and
``BKE_fcurve_handles_recalc`` / ``fcurve_eval_keyframes_interpolate`` (``fcurve.cc``), for
the keys :mod:`addon.keyframes` writes: interpolation ``BEZIER``, both handles
``AUTO_CLAMPED``, the F-curve's ``auto_smoothing = 'NONE'``, constant extrapolation:

- an inner key's handles point along the mean of the slopes to its neighbours
  (``dy/dx`` of each side), each reaching ``2 / (2 * 2.5614) = 0.39`` of its side's frame
  gap, a side's gap capped at 5x the other's;
- clamped: a key that is an extreme among its neighbours (both neighbours on one side, or
  level) gets flat handles; otherwise a handle that would pass its neighbour's value stops
  at it and the other handle is turned to stay in line with it;
- the first and last key have flat handles (constant extrapolation), at the same 0.39 of
  their one gap;
- between two keys the curve is the cubic Bézier of (key, its right handle, the next key's
  left handle, next key) in (frame, value): the frame's Bézier parameter is solved from the
  frame coordinate (monotonic here), the value follows; at a key the value is the key's.

Rotation error is the angle of the rotation between the two: for quaternion channels the
evaluated 4 values are normalised (as Blender does before it builds the bone's matrix); Euler
channels in the bone's order; axis-angle as (angle, axis), the axis normalised.

The keys: the first and last frame, every ``keep_frames`` frame (the animator's poses land
exactly), every frame where the bone nearly stops (a turning point of the gesture,
:data:`STOP_RATIO`), and, while some frame is out of tolerance, in each stretch between two
keys that has one, a key at its worst frame: the frame where the dense motion is farthest
from the curve so far, i.e. the extreme of the motion against it (Douglas-Peucker on the
played-back curve). A new key changes its own and its neighbours' handles, so each round
re-evaluates the stretches next to new keys; each round adds at least one key, so at most T
rounds. The bones of one rotation mode are laid end to end (up to :data:`MAX_ROWS` frames x
bones at a time) and reduced by one numpy step per round for all of them (:func:`reduce_bones`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

from ..common import limits
from ..common.errors import GestureError
from .retarget import ROTATION_MODES
from .rotations import EULER_ORDERS, quat_from_axis_angle, quat_mul

#: Blender's auto-handle length constant (calchandleNurb_intern): a handle reaches
#: ``tvec * gap / (|tvec.x| * HANDLE_LENGTH)`` with ``tvec.x = 2``, i.e. 0.39 of the gap.
HANDLE_LENGTH = 2.5614
#: A side's gap counts at most this many times the other side's (calchandleNurb_intern).
MAX_GAP_RATIO = 5.0
#: The reduction aims this far (degrees) below the tolerance, so that Blender's float32 keys
#: and arithmetic stay within it: a float32 key value is off by up to 6e-8 of its size
#: (~7e-6 degrees of rotation for unit quaternions), float32 cubic evaluation by about as much;
#: 1e-3 degrees is over 100x that.
MARGIN_DEG = 1e-3
#: Newton steps solving the frame coordinate of a Bézier segment for its parameter; the frame
#: coordinate is a monotonic cubic close to linear (handles at 0.39 instead of 1/3 of the
#: gap, or less where one gap is over 5x the other), so from a first-order inverse it converges
#: to float64 precision in 2 to 4 steps.
NEWTON_STEPS = 12
#: A bone turns where its angular speed falls to below 1/STOP_RATIO of the peaks on both
#: sides (and it turns by more than the tolerance): every such frame is a key from the start
#: (the extremes of a gesture, where an animator puts keys). Measured on a minute of
#: generated motion (docs/blender.md, "Simplify"): 14.8 % of the dense keys at 1 degree
#: against 14.7 % placing every key by error alone, in 0.11 s instead of 0.18 s.
STOP_RATIO = 4.0
#: Rows (frames x bones) reduced in one pass. A round costs the pass's key count on top of the
#: rows it re-evaluates, and a longer pass needs more rounds, so very long passes are slow:
#: measured on a 10-minute take (45 bones x 15,350 frames), passes of 2**17 rows took 0.9 s
#: against 1.5-1.7 s in one pass (2**16 and 2**18 about as fast). About 30 float64 per row:
#: ~30 MB. A minute at 24 fps (45 x 1440 = 65,000 rows) is one pass.
MAX_ROWS = 2 ** 17


def channel_count(mode: str) -> int:
    """Channels of a bone keyed in ``mode`` (a ``PoseBone.rotation_mode``): 4 or 3."""
    if mode not in ROTATION_MODES:
        raise GestureError(f"rotation mode must be one of {', '.join(ROTATION_MODES)}, not {mode!r}")
    return 3 if mode in EULER_ORDERS else 4


def check_tolerance(tolerance_deg, what: str = "simplify") -> float:
    """The tolerance (degrees) as a float in :data:`limits.SIMPLIFY_MIN_DEG` ..
    :data:`limits.SIMPLIFY_MAX_DEG`; RangeError naming ``what`` otherwise (NaN too)."""
    return limits.check_number(tolerance_deg, what, limits.SIMPLIFY_MIN_DEG, limits.SIMPLIFY_MAX_DEG)


def handles(xk: np.ndarray, yk: np.ndarray, ends: np.ndarray | None = None, at: np.ndarray | None = None) -> tuple:
    """Blender's AUTO_CLAMPED handles of keys at frames ``xk`` ``(n,)`` (increasing) with
    values ``yk`` ``(n, C)`` (C F-curves keyed at the same frames). Returns ``(left x (m,),
    left y (m, C), right x (m,), right y (m, C))`` in frames and value units, for the keys at
    positions ``at`` ``(m,)`` (default: all n).

    ends: optional ``(n,)`` int, 0 for an inner key, 1 for the first key of a curve, 2 for
    its last: several curves laid end to end in one array (each with 2 keys or more), as
    :func:`reduce_bones` evaluates every bone at once. Default: one curve."""
    xk = np.asarray(xk, dtype=np.float64)
    yk = np.asarray(yk, dtype=np.float64)
    n = len(xk)
    at = np.arange(n) if at is None else np.asarray(at)
    x, y = xk[at], yk[at]
    if n < 2:  # BKE_fcurve_handles_recalc leaves a single key alone
        return x.copy(), y.copy(), x.copy(), y.copy()
    if ends is None:
        ends = np.zeros(n, dtype=np.int8)
        ends[0], ends[-1] = 1, 2
    length = 2.0 * HANDLE_LENGTH  # tvec.x * 2.5614, tvec.x = 1 + 1 (gaps measured along x)
    before, after = np.maximum(at - 1, 0), np.minimum(at + 1, n - 1)
    prev, nxt = yk[before], yk[after]
    first, last = ends[at] == 1, ends[at] == 2
    # gap to the previous and to the next key; an end key's missing neighbour is the mirror
    # of the other, so both its gaps and slopes are its one gap's (its values are flattened)
    la, lb = x - xk[before], xk[after] - x
    la = np.where(first, lb, la)
    lb = np.where(last, la, lb)
    slope_a, slope_b = (y - prev) / la[:, None], (nxt - y) / lb[:, None]
    slope_a = np.where(first[:, None], slope_b, slope_a)
    slope_b = np.where(last[:, None], slope_a, slope_b)
    tv = slope_a + slope_b  # tvec.y, (m, C)
    la_c, lb_c = np.minimum(la, MAX_GAP_RATIO * lb), np.minimum(lb, MAX_GAP_RATIO * la)
    h1x, h2x = x - 2.0 * la_c / length, x + 2.0 * lb_c / length
    left = y - tv * (la_c / length)[:, None]
    right = y + tv * (lb_c / length)[:, None]
    d1, d2 = prev - y, nxt - y
    extreme = ((d1 <= 0) & (d2 <= 0)) | ((d1 >= 0) & (d2 >= 0))
    rising = d1 <= 0  # the previous key is below (the next one above, not an extreme)
    left_violate = ~extreme & np.where(rising, prev > left, prev < left)
    right_violate = ~extreme & np.where(rising, nxt < right, nxt > right)
    left = np.where(extreme, y, np.where(left_violate, prev, left))
    right = np.where(extreme, y, np.where(right_violate, nxt, right))
    # The clamped handle's partner is turned into line with it (left first, as Blender).
    gl, gr = (h1x - x)[:, None], (x - h2x)[:, None]
    right = np.where(left_violate, y + (y - left) / gl * gr, right)
    left = np.where(right_violate & ~left_violate, y + (y - right) / gr * gl, left)
    flat = (first | last)[:, None]  # first and last keys: flat (constant extrapolation)
    return h1x, np.where(flat, y, left), h2x, np.where(flat, y, right)


def evaluate(xk: np.ndarray, yk: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Values ``(N, C)`` at frames ``x`` ``(N,)`` of the Bézier F-curves Blender builds from
    keys at frames ``xk`` ``(n,)`` (increasing) with values ``yk`` ``(n, C)`` (see the module
    docstring); constant before the first and after the last key."""
    xk = np.asarray(xk, dtype=np.float64)
    yk = np.asarray(yk, dtype=np.float64)
    x = np.asarray(x, dtype=np.float64)
    if len(xk) == 1:
        return np.broadcast_to(yk[0], (len(x), yk.shape[1])).copy()
    j = np.clip(np.searchsorted(xk, x, side="right") - 1, 0, len(xk) - 2)
    y = _evaluate_stretches(xk, yk, handles(xk, yk), j, np.clip(x, xk[0], xk[-1]))
    y[x <= xk[0]] = yk[0]
    y[x >= xk[-1]] = yk[-1]
    return y


def _evaluate_stretches(xk, yk, hd, j, x) -> np.ndarray:
    """Values ``(N, C)`` at frames ``x`` ``(N,)``, each between key ``j`` and ``j + 1``
    (``xk[j] <= x <= xk[j + 1]``), of keys ``xk`` ``(n,)``, ``yk`` ``(n, C)`` with handles
    ``hd`` (:func:`handles`). What depends on the stretch only is computed once per stretch."""
    h1x, h1y, h2x, h2y = hd
    step = np.diff(j)
    if (step >= 0).all():  # in order (the search's rows always are): no sort needed
        which = np.concatenate([[0], np.cumsum(step != 0)])
        used = j[np.concatenate([[True], step != 0])]
    else:
        used, which = np.unique(j, return_inverse=True)
    x0, x3 = xk[used], xk[used + 1]
    a, b, gap = h2x[used] - x0, x3 - h1x[used + 1], x3 - x0
    control = np.stack([yk[used], h2y[used], h1y[used + 1], yk[used + 1]], axis=1)  # (U, 4, C)
    over = a + b > gap
    if over.any():  # BKE_fcurve_correct_bezpart: handles longer together than the gap are
        # scaled to fit (never for the keys written here: 0.39 + 0.39 < 1)
        fac = np.where(over, gap / np.maximum(a + b, 1e-300), 1.0)
        a, b = fac * a, fac * b
        control[:, 1] = control[:, 0] + fac[:, None] * (control[:, 1] - control[:, 0])
        control[:, 2] = control[:, 3] - fac[:, None] * (control[:, 3] - control[:, 2])
    # in units of the gap from x0, so the frame coordinate runs 0..1; per row from here
    u = (x - x0[which]) / gap[which]
    c1, c2 = (a / gap)[which], (1.0 - b / gap)[which]
    # first-order inverse of x(t) = t + 3 s^2 t (c1 - 1/3) + 3 s t^2 (c2 - 2/3): off by about
    # (c1 - 1/3)^2 ~ 3e-3 of the gap, so two Newton steps reach 1e-10
    su = 1.0 - u
    t = np.clip(u - 3.0 * su * u * (su * (c1 - 1.0 / 3.0) + u * (c2 - 2.0 / 3.0)), 0.0, 1.0)
    for _ in range(NEWTON_STEPS):
        s = 1.0 - t
        residual = 3 * s * t * (s * c1 + t * c2) + t * t * t - u
        if np.abs(residual).max(initial=0.0) < 1e-10:  # of the gap: 1e-10 frames or less
            break
        slope = 3 * (s * s * c1 + 2 * s * t * (c2 - c1) + t * t * (1.0 - c2))
        t = np.clip(t - residual / slope, 0.0, 1.0)
    s = 1.0 - t
    weights = np.stack([s * s * s, 3 * s * s * t, 3 * s * t * t, t * t * t], axis=1)
    rows = control[which]
    y = np.einsum("nk,nkc->nc", weights, rows)
    at_key = u == 0.0  # exactly at a key Blender returns the key's value
    y[at_key] = rows[at_key, 0]
    return y


def _euler_to_quat(e: np.ndarray, order: str) -> np.ndarray:
    """``(N, 3)`` radians in Blender's Euler ``order`` (first letter applied first) to unit
    quaternions ``(N, 4)``."""
    q = np.zeros((len(e), 4))
    q[:, 0] = 1.0
    for ch in order:  # later axes act on the result of earlier ones: multiply from the left
        axis = np.zeros(3)
        axis["XYZ".index(ch)] = 1.0
        q = quat_mul(quat_from_axis_angle(np.broadcast_to(axis, (len(e), 3)), e[:, "XYZ".index(ch)]), q)
    return q


def to_quaternions(values: np.ndarray, mode: str) -> np.ndarray:
    """A bone's channel values ``(N, C)`` in rotation ``mode`` to the unit quaternions
    ``(N, 4)`` Blender poses the bone with."""
    values = np.asarray(values, dtype=np.float64)
    if mode == "QUATERNION":
        norm = np.linalg.norm(values, axis=1, keepdims=True)
        return np.where(norm > 1e-12, values / np.maximum(norm, 1e-300), [1.0, 0.0, 0.0, 0.0])
    if mode == "AXIS_ANGLE":
        axis = values[:, 1:]
        norm = np.linalg.norm(axis, axis=1, keepdims=True)
        q = quat_from_axis_angle(axis / np.maximum(norm, 1e-300), values[:, 0])
        return np.where(norm > 1e-12, q, [1.0, 0.0, 0.0, 0.0])  # no axis: no rotation
    return _euler_to_quat(values, mode)


def rotation_error_deg(a: np.ndarray, b: np.ndarray, mode: str) -> np.ndarray:
    """Angle (degrees) of the rotation between two poses of a bone, frame by frame: channel
    values ``a`` and ``b`` ``(N, C)`` in rotation ``mode``. Exact near zero (an atan2 of the
    quaternions' difference and sum, not an arccos of their dot product)."""
    qa, qb = to_quaternions(a, mode), to_quaternions(b, mode)
    sign = np.where(np.einsum("ij,ij->i", qa, qb) < 0, -1.0, 1.0)[:, None]
    diff = np.linalg.norm(qa - sign * qb, axis=1)
    total = np.linalg.norm(qa + sign * qb, axis=1)
    return np.degrees(4.0 * np.arctan2(diff, total))


def check_keep_frames(frames, keep_frames) -> np.ndarray:
    """Indices into ``frames`` ``(T,)`` of ``keep_frames`` (unique, increasing);
    GestureError naming a frame that is not one of ``frames`` or not finite."""
    frames = np.asarray(frames, dtype=np.float64)
    keep = np.asarray([] if keep_frames is None else keep_frames, dtype=np.float64).ravel()
    if not np.isfinite(keep).all():
        raise GestureError("keep_frames must be finite frames")
    where = np.searchsorted(frames, keep)
    missing = (where >= len(frames)) | (frames[np.minimum(where, len(frames) - 1)] != keep)
    if missing.any():
        raise GestureError(f"keep_frames must be frames of the motion: frame {keep[missing][0]:g} is not "
                           f"(the motion has frames {frames[0]:g} to {frames[-1]:g})")
    return np.unique(where)


def reduce_keys(frames, values, mode: str, tolerance_deg: float, *, keep_frames=None) -> np.ndarray:
    """Indices of the frames to key, increasing, for one bone.

    frames: ``(T,)`` scene frames, strictly increasing (sub-frames allowed).
    values: ``(T, C)`` the bone's dense channel values in rotation ``mode`` (quaternions
        (w, x, y, z), axis-angle (angle rad, x, y, z), or Euler radians in that order),
        continuous along time (as :mod:`addon.keyframes` makes them).
    mode: the bone's ``rotation_mode``.
    tolerance_deg: 0 .. :data:`limits.SIMPLIFY_MAX_DEG`; 0 keeps every frame (the dense keys).
    keep_frames: frames (values of ``frames``) that must be keys (the animator's poses).

    Returns ``(K,)`` int indices into ``frames``: the first, the last, ``keep_frames``, and the
    extremes needed so that Blender's auto-clamped Bézier curves through ``values`` at those
    frames stay within ``tolerance_deg`` of ``values`` at every frame (:func:`evaluate`,
    :func:`rotation_error_deg`), with float32 key values as Blender stores them.
    GestureError for bad arrays, RangeError for a tolerance out of range.
    """
    return reduce_bones(frames, [values], [mode], tolerance_deg, keep_frames=keep_frames)[0]


def reduce_bones(frames, values, modes, tolerance_deg: float, *, keep_frames=None) -> list:
    """:func:`reduce_keys` for B bones at once (one numpy step per round over the bones with
    the same rotation mode, up to :data:`MAX_ROWS` rows at a time, not a Python loop per bone).

    frames: ``(T,)``; values: B arrays ``(T, C_b)``; modes: B rotation modes; keep_frames:
    frames every bone keys, or a mapping ``{bone index: frames}`` for some bones.
    Returns B int arrays of frame indices.
    """
    tolerance_deg = check_tolerance(tolerance_deg)
    frames = np.asarray(frames, dtype=np.float64)
    if frames.ndim != 1 or len(frames) == 0:
        raise GestureError(f"frames must be a non-empty (T,) array, got shape {frames.shape}")
    if not np.isfinite(frames).all():
        raise GestureError("frames must be finite (no NaN or infinity)")
    if (np.diff(frames) <= 0).any():
        raise GestureError("frames must be strictly increasing")
    values, modes = list(values), list(modes)
    if len(values) != len(modes):
        raise GestureError(f"{len(values)} bones' values but {len(modes)} rotation modes")
    arrays = []
    for b, (v, mode) in enumerate(zip(values, modes)):
        v = np.asarray(v, dtype=np.float64)
        channels = channel_count(mode)
        if v.shape != (len(frames), channels):
            raise GestureError(f"values of bone {b} (rotation mode {mode}) must be (T={len(frames)}, "
                               f"{channels}), got shape {v.shape}")
        if not np.isfinite(v).all():
            raise GestureError(f"values of bone {b} must be finite (no NaN or infinity)")
        arrays.append(v)
    if isinstance(keep_frames, Mapping):
        if any(not isinstance(b, int) or not 0 <= b < len(arrays) for b in keep_frames):
            raise GestureError(f"keep_frames names a bone outside 0..{len(arrays) - 1}")
        keep = [check_keep_frames(frames, keep_frames.get(b)) for b in range(len(arrays))]
    else:
        keep = [check_keep_frames(frames, keep_frames)] * len(arrays)
    n = len(frames)
    if tolerance_deg == 0.0 or n <= 2:
        return [np.arange(n) for _ in arrays]
    out = [None] * len(arrays)
    per_pass = max(1, MAX_ROWS // n)  # bones laid end to end in one pass (time, memory)
    for mode in dict.fromkeys(modes):  # one pass per rotation mode, in order of appearance
        same = [b for b, m in enumerate(modes) if m == mode]
        for start in range(0, len(same), per_pass):
            group = same[start:start + per_pass]
            found = _reduce_group(frames, [arrays[b] for b in group], mode, tolerance_deg,
                                  [keep[b] for b in group])
            for b, k in zip(group, found):
                out[b] = k
    return out


def _closeness(evaluated: np.ndarray, dense_unit: np.ndarray, mode: str) -> np.ndarray:
    """cos(half the rotation angle) between evaluated channel values ``(N, C)`` and the dense
    rotations as unit quaternions ``(N, 4)``: 1 is equal, it falls as the error grows (a
    threshold on it is a threshold on the angle, without an arccos per frame)."""
    if mode == "QUATERNION":  # Blender normalises the evaluated quaternion
        dot = np.abs(np.einsum("ij,ij->i", evaluated, dense_unit))
        return dot / np.maximum(np.linalg.norm(evaluated, axis=1), 1e-300)
    return np.abs(np.einsum("ij,ij->i", to_quaternions(evaluated, mode), dense_unit))


def _stops(dense_unit: np.ndarray, tolerance_deg: float) -> np.ndarray:
    """Frames ``(K,)`` where a bone turns, from its rotations as unit quaternions ``(T, 4)``:
    its angular speed (central difference, frame t-1 to t+1) dips to below 1/:data:`STOP_RATIO`
    of the peak speed on both sides (up to the neighbouring dips), and the bone turns there by
    more than the tolerance (the rotation from this dip's pose to the previous and to the next
    dip's pose both exceed it: a hold's jitter is no turning point)."""
    if len(dense_unit) < 3:
        return np.zeros(0, dtype=np.int64)
    # 1 - |cos(half the angle)| ~ angle^2 / 8: a monotonic stand-in for the speed at a frame
    speed = np.full(len(dense_unit), np.inf)
    speed[1:-1] = 1.0 - np.abs(np.einsum("ij,ij->i", dense_unit[2:], dense_unit[:-2]))
    dips = np.flatnonzero((speed[1:-1] < speed[:-2]) & (speed[1:-1] <= speed[2:])) + 1
    dips = dips[speed[dips] > 0.0]  # a hold (the same pose frame after frame) is no turn: its
    # ends get keys where the error needs them, or from keep_frames
    if len(dips) == 0:
        return dips
    finite = np.where(np.isfinite(speed), speed, 0.0)
    splits = np.concatenate([[0], dips])
    peaks = np.maximum.reduceat(finite, splits)  # peaks[i]: from splits[i] up to splits[i + 1]
    left, right = peaks[:-1], peaks[1:]  # before and after each dip
    dips = dips[np.minimum(left, right) > STOP_RATIO ** 2 * speed[dips]]
    # the turn at each dip, to its neighbouring dips (the ends of the take for the outer ones)
    poses = dense_unit[np.concatenate([[0], dips, [len(dense_unit) - 1]])]
    cos_half = np.abs(np.einsum("ij,ij->i", poses[1:], poses[:-1]))  # between consecutive poses
    turn = np.maximum(cos_half[:-1], cos_half[1:]) < math.cos(math.radians(tolerance_deg) / 2.0)
    return dips[turn]


def _first_minimum(values: np.ndarray, groups: np.ndarray) -> np.ndarray:
    """Per run of equal ``groups`` (non-decreasing), the index of its smallest ``values``
    (the first, if tied), in O(N) instead of a sort."""
    starts = np.flatnonzero(np.concatenate([[True], groups[1:] != groups[:-1]]))
    lowest = np.minimum.reduceat(values, starts)
    lengths = np.diff(np.append(starts, len(values)))
    hits = np.flatnonzero(values == np.repeat(lowest, lengths))
    run = np.searchsorted(starts, hits, side="right") - 1
    return hits[np.concatenate([[True], run[1:] != run[:-1]])]


def _reduce_group(frames, arrays, mode, tolerance_deg, keep) -> list:
    """The key search for G bones of one rotation mode, laid end to end: bone g's frame f is
    row ``g * T + f``. Each round re-evaluates only the stretches next to new keys (a key
    moves its own and its neighbours' handles), so later rounds cost little."""
    n, g_count = len(frames), len(arrays)
    dense = np.concatenate(arrays)  # (G*T, C)
    stored = dense.astype(np.float32).astype(np.float64)  # what Blender's keys hold
    x = np.tile(frames.astype(np.float32).astype(np.float64), g_count)
    dense_unit = to_quaternions(dense, mode)
    target = max(tolerance_deg - MARGIN_DEG, 0.5 * tolerance_deg)
    threshold = math.cos(math.radians(target) / 2.0)
    base = np.arange(g_count) * n
    turns = [_stops(dense_unit[b:b + n], tolerance_deg) + b for b in base]
    keys = np.unique(np.concatenate([base, base + n - 1] + turns + [k + base[g] for g, k in enumerate(keep)]))
    ends = np.zeros(len(keys), dtype=np.int8)
    ends[keys % n == 0], ends[keys % n == n - 1] = 1, 2
    hd = handles(x[keys], stored[keys], ends)
    dirty = np.arange(len(keys) - 1)  # stretch s runs from keys[s] to keys[s + 1]
    for _ in range(len(dense)):  # each round adds a key: at most every frame
        dirty = dirty[ends[dirty] != 2]  # no stretch from a bone's last key to the next bone
        starts, stops = keys[dirty] + 1, keys[dirty + 1]
        lengths = stops - starts
        rows = np.arange(lengths.sum()) + np.repeat(starts - np.cumsum(lengths) + lengths, lengths)
        if len(rows) == 0:  # every frame next to a new key is a key: nothing left to check
            break
        stretch = np.repeat(dirty, lengths)
        xk, yk = x[keys], stored[keys]
        close = _closeness(_evaluate_stretches(xk, yk, hd, stretch, x[rows]), dense_unit[rows], mode)
        # only a re-evaluated stretch can be out of tolerance: any other had none last round
        # (or it would have got a key and been re-evaluated)
        bad = np.flatnonzero(close < threshold)
        if len(bad) == 0:
            break
        new = rows[bad[_first_minimum(close[bad], stretch[bad])]]  # the worst frame of each stretch
        old = keys
        keys = np.insert(old, np.searchsorted(old, new), new)
        at = np.searchsorted(keys, new)
        moved = np.searchsorted(keys, old)
        ends_old, ends = ends, np.zeros(len(keys), dtype=np.int8)
        ends[moved] = ends_old
        # new keys and their neighbours get new handles; every other key keeps its own
        changed = np.unique(np.clip((at[:, None] + np.arange(-1, 2)).ravel(), 0, len(keys) - 1))
        fresh = handles(x[keys], stored[keys], ends, changed)  # (keys has grown since xk, yk)
        grown = []
        for old_part, new_part in zip(hd, fresh):
            part = np.empty((len(keys),) + old_part.shape[1:])
            part[moved] = old_part
            part[changed] = new_part
            grown.append(part)
        hd = tuple(grown)
        dirty = np.unique(np.clip((at[:, None] + np.arange(-2, 2)).ravel(), 0, len(keys) - 2))
    return [keys[(keys >= b) & (keys < b + n)] - b for b in base]
