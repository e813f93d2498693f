"""Keyed poses the generated motion must pass through (numpy only, runs inside Blender).

An animator's key on a mapped bone (any keyframe type but ``GENERATED``) is a *pose*: at its
frame the bone takes the keyed rotation. Equal consecutive keys on one bone are a *hold*
over that stretch. The add-on (``addon/poses.py``) reads the keys; this module does the
maths on the solved rotations:

* :func:`spans_of` groups a bone's pose keys into spans (a single frame, or a hold).
* :func:`blend` bends the generated rotations into each span: inside a span the bone *is*
  the keyed rotation; over a lead-in window before it and a lead-out window after it the
  rotation goes from the generated one to the keyed one by a slerp whose weight is a quintic
  smoothstep (zero first and second derivative at both ends, so the motion joins with
  continuous position, speed and acceleration). Two spans closer than their two windows are
  joined directly (the bone goes from one pose to the next). Between windows the motion is
  the generated one, untouched: it follows the speech.
* :func:`choose_windows` picks each window's length: the shortest of :data:`WINDOWS_S`
  (from 0.4 s up) with which no joint moves faster than the capture does (the library's
  99th percentile of each joint's speed, :func:`speed_bound`), measured by forward
  kinematics of the rig (:func:`joint_positions`).
* :func:`pose_cost` is the matching search's pull towards library moments near a keyed pose
  (``matching.MatchedGeneration(poses=)``).

Rotations are pose-bone local rotations (the rotation part of ``PoseBone.matrix_basis``), as
``(w, x, y, z)`` quaternions; frames are scene frames at the scene rate ``fps``.
docs/matching.md ("Keyed poses") has the decisions and the measured numbers.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..common.errors import GestureError
from ..motion.retarget import RigRest, model_to_armature
from ..motion.rotations import make_continuous, quat_to_matrix
from ..motion.skeleton import JOINT_INDEX, JOINTS, N_JOINTS, PARENTS

#: Lead-in / lead-out lengths tried, shortest first (seconds): 0.4 s is about the
#: preparation of a gesture; longer ones only when the shorter ones move a joint faster
#: than the capture does (docs/matching.md, "Keyed poses").
WINDOWS_S = (0.4, 0.5, 0.6, 0.8, 1.0, 1.2)
#: Percentile of the library's joint speeds no blend may exceed.
SPEED_PERCENTILE = 99.0
#: Two keys on one bone count as a hold when every channel agrees to this (float32 keys).
HOLD_ATOL = 1e-6
#: Weight of the search's pose cost (per keyed moment and decision, in squared arm lengths).
POSE_WEIGHT = 4.0
#: Decisions before a keyed moment whose choice is pulled towards it (4 x 0.25 s: a clip
#: entered 1 s before has faded its blend to 2 %).
LOOKAHEAD = 4


@dataclass(frozen=True, eq=False)  # an array inside: spans are compared by identity
class Span:
    """One pose of one bone: scene frames ``first..last`` (equal for a single key, a hold
    otherwise) at the rotation ``quat`` ``(4,)`` (w, x, y, z), unit, local to the bone."""

    first: float
    last: float
    quat: np.ndarray


def smoothstep(u: np.ndarray) -> np.ndarray:
    """Quintic smoothstep ``6u^5 - 15u^4 + 10u^3`` of ``u`` clipped to [0, 1]."""
    u = np.clip(u, 0.0, 1.0)
    return u * u * u * (u * (6.0 * u - 15.0) + 10.0)


def slerp(a: np.ndarray, b: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Spherical interpolation of unit quaternions ``a``, ``b`` ``(T, 4)`` by ``w`` ``(T,)``
    (0 = a, 1 = b), the short way round; exactly ``b`` where ``w == 1``."""
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    dot = np.einsum("ti,ti->t", a, b)
    b = np.where(dot[:, None] < 0, -b, b)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    s = np.sin(theta)
    small = s < 1e-9
    wa = np.where(small, 1.0 - w, np.sin((1.0 - w) * theta) / np.where(small, 1.0, s))
    wb = np.where(small, w, np.sin(w * theta) / np.where(small, 1.0, s))
    out = wa[:, None] * a + wb[:, None] * b
    out /= np.linalg.norm(out, axis=1, keepdims=True)
    return np.where((w >= 1.0)[:, None], b, out)


def spans_of(frames, quats) -> list[Span]:
    """A bone's pose keys ``frames`` ``(K,)`` (increasing) with rotations ``quats`` ``(K, 4)``
    -> spans: a run of consecutive keys with the same rotation (to :data:`HOLD_ATOL`, either
    sign) is one hold."""
    frames = np.asarray(frames, np.float64)
    quats = np.asarray(quats, np.float64)
    out: list[Span] = []
    for f, q in zip(frames, quats):
        if out and (np.abs(out[-1].quat - q).max() <= HOLD_ATOL or np.abs(out[-1].quat + q).max() <= HOLD_ATOL):
            out[-1] = Span(out[-1].first, float(f), out[-1].quat)
        else:
            out.append(Span(float(f), float(f), q / np.linalg.norm(q)))
    return out


def _weights(frames: np.ndarray, spans: list[Span], w_in: list[float], w_out: list[float], base: np.ndarray):
    """The blend of one bone: target rotation ``(T, 4)`` and weight ``(T,)`` (1 = the pose)."""
    T = len(frames)
    weight = np.zeros(T)
    target = base.copy()
    n = len(spans)
    for i, sp in enumerate(spans):
        inside = (frames >= sp.first) & (frames <= sp.last)
        weight[inside] = 1.0
        target[inside] = sp.quat
        # lead-in, unless the previous span bridges into this one
        bridged_in = i > 0 and sp.first - spans[i - 1].last <= w_out[i - 1] + w_in[i]
        if not bridged_in:
            sel = (frames < sp.first) & (frames >= sp.first - w_in[i])
            u = (frames[sel] - (sp.first - w_in[i])) / max(w_in[i], 1e-9)
            weight[sel] = np.maximum(weight[sel], smoothstep(u))
            target[sel] = sp.quat
        if i + 1 < n and spans[i + 1].first - sp.last <= w_out[i] + w_in[i + 1]:
            nxt = spans[i + 1]  # a bridge: from this pose straight to the next one
            sel = (frames > sp.last) & (frames < nxt.first)
            u = smoothstep((frames[sel] - sp.last) / (nxt.first - sp.last))
            a = np.broadcast_to(sp.quat, (int(sel.sum()), 4))
            b = np.broadcast_to(nxt.quat, (int(sel.sum()), 4))
            target[sel] = slerp(a, b, u)
            weight[sel] = 1.0
        else:
            sel = (frames > sp.last) & (frames <= sp.last + w_out[i])
            u = (frames[sel] - sp.last) / max(w_out[i], 1e-9)
            weight[sel] = np.maximum(weight[sel], 1.0 - smoothstep(u))
            target[sel] = sp.quat
    return target, weight


def blend(frames, quats, poses: dict[int, list[Span]], windows: dict[int, tuple[list, list]]) -> np.ndarray:
    """Bend generated rotations through the poses.

    frames: ``(T,)`` scene frames of the keys; quats: ``(T, B, 4)`` generated local
    rotations; poses: bone column -> its spans (increasing, not overlapping); windows: bone
    column -> (lead-in lengths, lead-out lengths) in frames, one per span. Returns a new
    ``(T, B, 4)`` float64 array, continuous in sign; columns without poses are unchanged.
    """
    frames = np.asarray(frames, np.float64)
    out = np.array(quats, dtype=np.float64)
    for b, spans in poses.items():
        w_in, w_out = windows[b]
        gen = out[:, b]
        target, weight = _weights(frames, spans, w_in, w_out, gen)
        touched = weight > 0
        if touched.any():
            gen = gen.copy()
            gen[touched] = slerp(gen[touched], target[touched], weight[touched])
            out[:, b] = make_continuous(gen)
    return out


# --------------------------------------------------------------------------- speeds

def limit_near(positions, spans20, vmax, margin: int) -> np.ndarray:
    """The matched motion near keyed poses at capture speed: in ``first - margin .. last +
    margin`` of every span (20 fps frames, ``spans20`` [(first, last)]) no joint steps more
    than ``vmax`` ``(45,)`` (units per frame); where the motion is faster the joint follows it
    at that step until it has caught up (``matching._limit_speed``; a motion that never slows
    down is faded back into over ``margin`` frames, two margins past the stretch), so there is
    no jump and no lasting drift; elsewhere the motion is unchanged. positions ``(T, 45, 3)``; returns
    float32. The blends into the poses then start from motion no faster than the capture."""
    from .blend import _limit_speed
    out = np.asarray(positions, np.float64).copy()
    T = len(out)
    ranges = sorted((max(0, int(a) - margin), min(T, int(b) + margin + 1)) for a, b in spans20)
    merged: list[list[int]] = []
    for lo, hi in ranges:
        if merged and lo <= merged[-1][1]:
            merged[-1][1] = max(merged[-1][1], hi)
        elif hi > lo:
            merged.append([lo, hi])
    for lo, end in merged:
        target = out.copy()
        hi = end
        while True:  # grow the stretch (up to two margins) until the limited motion has caught up
            seg = target[lo:hi].copy()
            _limit_speed(seg, vmax)
            caught = np.abs(seg[-1] - target[hi - 1]).max() <= 1e-9
            if caught or hi >= T or hi >= end + 2 * margin:
                break
            hi = min(T, hi + margin)
        if not caught:  # a motion faster than the capture throughout: fade back into it
            n = min(margin, hi - end)
            if n > 0:
                w = smoothstep(np.arange(1, n + 1) / n)[:, None, None]
                seg[-n:] = (1 - w) * seg[-n:] + w * target[hi - n:hi]
        out[lo:hi] = seg
    return out.astype(np.float32)



def speed_bound(positions, clip_starts, joint_mask=None, idle=None, fps: float = 20.0) -> np.ndarray:
    """``(45,)`` the :data:`SPEED_PERCENTILE` of each joint's speed in a library, in arm
    lengths per second (scale-free, so it compares with any rig). positions ``(N, 45, 3)``
    at ``fps``; clip_starts ``(C+1,)``; joint_mask ``(45,)`` (absent joints get inf); idle
    ``(N,)`` bool frames left out (idle clips are not gestures)."""
    pos = np.asarray(positions, np.float64)
    starts = np.asarray(clip_starts, np.int64)
    step = np.linalg.norm(np.diff(pos, axis=0), axis=-1)              # (N-1, 45)
    keep = np.ones(len(step), bool)
    keep[starts[1:-1] - 1] = False                                     # not across clips
    if idle is not None:
        keep &= ~np.asarray(idle, bool)[1:]
    if not keep.any():
        raise GestureError("the motion library has no moving frames to measure speeds on")
    bound = np.percentile(step[keep], SPEED_PERCENTILE, axis=0) * fps / arm_length(pos)
    # a joint that never moves in the library (a spine held still by its capture) has no
    # speed to go by: no bound rather than a bound of zero
    bound = np.where(bound > 0, bound, np.inf)
    if joint_mask is not None:
        bound = np.where(np.asarray(joint_mask, bool), bound, np.inf)
    return bound


def arm_length(positions) -> float:
    """Median length of upper arm + forearm, both sides, of ``(T, 45, 3)`` positions (their unit)."""
    p = np.asarray(positions, np.float64)
    total = []
    for side in ("Left", "Right"):
        a, f, h = (JOINT_INDEX[f"{side}{j}"] for j in ("Arm", "ForeArm", "Hand"))
        total.append(np.linalg.norm(p[:, f] - p[:, a], axis=-1) + np.linalg.norm(p[:, h] - p[:, f], axis=-1))
    length = float(np.median(np.concatenate(total)))
    if not length > 0:
        raise GestureError("the arms have zero length: no speed can be measured")
    return length


def joint_positions(rig: RigRest, bone_map: dict[str, str], names, quats) -> np.ndarray:
    """Forward kinematics: model-space joint positions ``(T, 45, 3)`` (Hips-relative, BVH
    axes, the rig's units) of the rig posed with local rotations ``quats`` ``(T, K, 4)`` on
    the bones ``names`` (K) and every other bone at its ``pose_basis``. Joints the map leaves
    out take their nearest mapped ancestor's position (as libraries from actions do)."""
    quats = np.asarray(quats, np.float64)
    T = quats.shape[0]
    col = {n: i for i, n in enumerate(names)}
    mats, parents = rig.matrices, rig.parents
    world = np.empty((len(rig.names), T, 4, 4))
    inv = np.linalg.inv(mats)
    for b in rig.order:
        p = parents[b]
        rel = mats[b] if p < 0 else inv[p] @ mats[b]
        basis = np.broadcast_to(rig.pose_basis[b], (T, 4, 4)).copy()
        if rig.names[b] in col:
            basis[:, :3, :3] = quat_to_matrix(quats[:, col[rig.names[b]]])
        world[b] = (world[p] if p >= 0 else np.eye(4)) @ rel @ basis
    heads = world[:, :, :3, 3]                                          # (B, T, 3)
    where = {j: rig.index(b) for j, b in bone_map.items()}
    low = next(j for j in ("Spine", "Spine1", "Spine2", "Spine3", "Neck") if j in where)
    hips = parents[where[low]] if parents[where[low]] >= 0 else where[low]
    axes = model_to_armature(rig, bone_map)
    out = np.zeros((T, N_JOINTS, 3))
    for j, name in enumerate(JOINTS):
        if name in where:
            out[:, j] = (heads[where[name]] - heads[hips]) @ axes
        elif PARENTS[j] >= 0:
            out[:, j] = out[:, PARENTS[j]]
    return out


def joint_speeds(positions, fps: float, arm: float) -> np.ndarray:
    """``(T, 45)`` speed of each joint in arm lengths per second (row t: from frame t-1 to t;
    row 0 copies row 1)."""
    p = np.asarray(positions, np.float64)
    v = np.linalg.norm(np.diff(p, axis=0), axis=-1) * fps / arm
    return np.concatenate([v[:1], v]) if len(v) else np.zeros((len(p), N_JOINTS))


def _window_rows(frames, spans, w_in, w_out):
    """Per span, the frame rows of its lead-in and of its lead-out (bridges count for both)."""
    rows = []
    for i, sp in enumerate(spans):
        lead_in = np.nonzero((frames >= sp.first - w_in[i]) & (frames <= sp.first))[0]
        lead_out = np.nonzero((frames >= sp.last) & (frames <= sp.last + w_out[i]))[0]
        rows.append((lead_in, lead_out))
    return rows


@dataclass
class WindowChoice:
    """What :func:`choose_windows` decided: per bone column (lead-in, lead-out) lengths in
    frames, per span; ``too_close``: (bone column, frame a, frame b, speed / bound) for two
    spans the rig cannot move between at capture speed; ``speeds`` the final joint speeds
    ``(T, 45)`` (arm lengths per second); ``bound`` ``(45,)``."""

    windows: dict
    too_close: list
    speeds: np.ndarray
    bound: np.ndarray
    quats: np.ndarray


def choose_windows(frames, quats, poses: dict[int, list[Span]], *, fps: float, bound: np.ndarray,
                   positions_of, arm: float) -> WindowChoice:
    """Each lead-in and lead-out the shortest of :data:`WINDOWS_S` with which no joint moves
    faster than ``bound`` ``(45,)`` (arm lengths / s) inside it, or than the generated motion
    itself already does there (a window never makes a joint faster than either); the longest
    when none does. A window also stops half-way to a neighbouring span of the same bone.

    positions_of(quats (T, B, 4)) -> (T, 45, 3) joint positions (:func:`joint_positions`);
    arm: the rig's arm length in those units. Returns a :class:`WindowChoice` with the
    blended rotations.
    """
    frames = np.asarray(frames, np.float64)
    base_speed = joint_speeds(positions_of(quats), fps, arm)
    lengths = [s * fps for s in WINDOWS_S]
    level = {b: ([0] * len(sp), [0] * len(sp)) for b, sp in poses.items()}
    settled = {b: ([False] * len(sp), [False] * len(sp)) for b, sp in poses.items()}

    def current():
        return {b: ([lengths[k] for k in level[b][0]], [lengths[k] for k in level[b][1]]) for b in poses}

    for _round in range(len(lengths)):
        windows = current()
        out = blend(frames, quats, poses, windows)
        speed = joint_speeds(positions_of(out), fps, arm)
        changed = False
        for b, spans in poses.items():
            rows = _window_rows(frames, spans, *windows[b])
            for i, (r_in, r_out) in enumerate(rows):
                for side, r in ((0, r_in), (1, r_out)):
                    if settled[b][side][i] or len(r) == 0:
                        settled[b][side][i] = True
                        continue
                    limit = np.maximum(bound, base_speed[r].max(axis=0))
                    if (speed[r] <= limit * (1 + 1e-9)).all() or level[b][side][i] == len(lengths) - 1:
                        settled[b][side][i] = True
                    else:
                        level[b][side][i] += 1
                        changed = True
        if not changed:
            break
    windows = current()
    out = blend(frames, quats, poses, windows)
    speed = joint_speeds(positions_of(out), fps, arm)
    too_close = []
    for b, spans in poses.items():
        for i in range(len(spans) - 1):
            a, c = spans[i].last, spans[i + 1].first
            if c - a <= windows[b][1][i] + windows[b][0][i + 1]:  # bridged
                r = np.nonzero((frames > a) & (frames <= c))[0]
                if len(r):
                    ratio = float((speed[r] / bound).max())
                    if ratio > 1.0:
                        too_close.append((b, a, c, ratio))
    return WindowChoice(windows, too_close, speed, bound, out)


# --------------------------------------------------------------------------- the search

@dataclass(frozen=True)
class PoseTargets:
    """Keyed moments for the matching search, in model space at 20 fps.

    frames: ``(P,)`` int, output frames (20 fps) of the keyed moments; positions: ``(P, 45,
    3)`` the keyed pose through the rig (library units and proportions); joints: ``(P, 45)``
    bool, the joints the keyed bones move (the ones compared); scale: the library's arm
    length (the unit of the cost); weight: :data:`POSE_WEIGHT`.
    """

    frames: np.ndarray
    positions: np.ndarray
    joints: np.ndarray
    scale: float
    weight: float = POSE_WEIGHT

    def cost(self, lib_positions: np.ndarray, lib_end: np.ndarray, hop: int, s0: int, s1: int,
             idx: np.ndarray) -> np.ndarray:
        """Extra cost ``(s1 - s0, C)`` of library frames ``idx`` ((C,) or (s1-s0, C)) at
        decisions [s0, s1): for a keyed moment within :data:`LOOKAHEAD` decisions after a
        decision (or inside it), the squared distance (in arm lengths, over the compared
        joints) between the keyed pose and the library frame that plays at that moment if
        the clip entered there continues (held at its clip's last frame). Looking ahead
        matters: a cut shows its clip only once its blend has faded (half-life 0.25 s), so
        the clip must be entered before the moment; a path that continues through it pays
        the cost at each of those decisions, one that cuts late pays the earlier, larger
        ones. lib_end: ``(N,)`` each library frame's clip end (exclusive)."""
        idx2 = idx if idx.ndim == 2 else idx[None, :]
        out = np.zeros(idx2.shape)
        for f, pose, mask in zip(self.frames, self.positions, self.joints):
            last = int(f) // hop
            for s in range(max(s0, last - LOOKAHEAD), min(s1, last + 1)):
                row = idx2[s - s0]
                frame = np.minimum(row + (int(f) - s * hop), lib_end[row] - 1)
                d = lib_positions[frame][:, mask] - pose[mask][None]
                out[s - s0] += self.weight * np.einsum("cjk,cjk->c", d, d) / (self.scale ** 2 * max(1, mask.sum()))
        return out if idx.ndim == 2 else out[0]


def below(joint_names) -> np.ndarray:
    """``(45,)`` bool: the joints strictly below any of ``joint_names`` in the skeleton
    (what rotating their bones moves)."""
    out = np.zeros(N_JOINTS, bool)
    keyed = {JOINT_INDEX[j] for j in joint_names}
    for j in range(N_JOINTS):  # the skeleton lists parents before children
        p = int(PARENTS[j])
        out[j] = p >= 0 and (p in keyed or out[p])
    return out


# --------------------------------------------------------------------------- Regenerate Range

def crossfade(frames, old, new, a: float, b: float, join: float) -> np.ndarray:
    """Regenerate Range's blend: ``old`` and ``new`` rotations ``(T, B, 4)`` at scene frames
    ``frames`` ``(T,)`` -> the new motion inside ``a..b``, faded in from the old one over
    ``join`` frames after ``a`` and back out to it over ``join`` frames before ``b`` by a
    slerp with a quintic smoothstep weight: at ``a`` and ``b`` it is the old motion, with its
    speed (the weight's slope is zero there), so the joins are continuous in position and
    speed. Frames outside ``a..b`` keep ``old``."""
    frames = np.asarray(frames, np.float64)
    join = max(float(join), 1e-9)
    w = smoothstep((frames - a) / join) * smoothstep((b - frames) / join)
    w[(frames <= a) | (frames >= b)] = 0.0
    old = np.asarray(old, np.float64)
    new = np.asarray(new, np.float64)
    out = old.copy()
    inside = w > 0
    for k in range(old.shape[1]):
        out[inside, k] = slerp(old[inside, k], new[inside, k], w[inside])
        out[:, k] = make_continuous(out[:, k])
    return out


def choose_join(frames, old, new, a: float, b: float, *, fps: float, bound: np.ndarray, positions_of,
                arm: float) -> tuple[float, np.ndarray, np.ndarray]:
    """The shortest join of :data:`WINDOWS_S` (at most half of ``a..b``) with which no joint
    in the two join windows moves faster than ``bound`` or than the old or the new motion
    already does there; returns ``(join in frames, blended (T, B, 4), speeds (R, 45) of the
    join frames measured)``."""
    frames = np.asarray(frames, np.float64)
    half = max(1.0, (b - a) / 2.0)
    out = speed = None
    join = 1.0
    for s in WINDOWS_S:
        join = min(s * fps, half)
        out = crossfade(frames, old, new, a, b, join)
        # only the frames of the two joins (and one either side) are posed and measured
        rows = np.nonzero(((frames >= a - 1) & (frames <= a + join + 1))
                          | ((frames >= b - join - 1) & (frames <= b + 1)))[0]
        v_old, v_new, speed = (joint_speeds(positions_of(q[rows]), fps, arm) for q in (old, new, out))
        gaps = np.nonzero(np.diff(rows) > 1)[0] + 1  # a speed across the gap between the joins is no speed
        for v in (v_old, v_new, speed):
            v[gaps] = 0.0
        limit = np.maximum(bound, np.maximum(v_old.max(axis=0), v_new.max(axis=0)))
        if (speed <= limit * (1 + 1e-9)).all() or join >= half:
            break
    return join, out, speed
