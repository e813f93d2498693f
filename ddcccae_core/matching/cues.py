"""Gesture cues: a captured wave, bow or pointing hand whose stroke lands on a marker, joined
into the speech motion (numpy only, runs inside Blender).

A cue names a gesture of the vocabulary (``matching/library/vocabulary.py``), an optional
style and a time: ``wave@2.5``, ``wave-right:active@2.5``. For each cue, in model space at
20 fps (positions ``(T, 45, 3)`` cm, Hips-relative, BVH axes):

* **Placement.** The clip's stroke frame plays on the cue's frame ``round(seconds · 20)``;
  the clip is turned about the vertical to face where the speech motion faces over the
  frames the clip plays (the mean yaw of its shoulder line).
* **What it drives.** Each chain of the skeleton (spine, head, each arm) takes the clip's
  share for it (``vocabulary.chain_shares``, decided from the clip's motion when the
  vocabulary was built): a right-hand wave drives the right arm (1), the spine and head
  lightly (0.25-0.5), and not the left arm, which goes on with the speech motion.
* **How.** Bone by bone from the Spine outwards, every bone direction is a slerp from the
  speech motion's direction (carried along by the rotation its parent bone took, so the
  undriven arm rides on the turned chest) to the clip's, by ``share · envelope``; the
  chain is rebuilt with the speech motion's own bone lengths (so the clip takes the rig's
  proportions: its directions, not its lengths). The fingers are not driven: they keep the
  speech motion's shape, carried by the hand.
* **Joins.** The envelope is a quintic smoothstep over a lead-in before the clip's first
  frame and a lead-out after its last (the target held at the clip's first/last frame), the
  lead-in/lead-out of Keep Keyed Poses (``poses.smoothstep``, ``poses.WINDOWS_S``): each is
  the shortest of 0.4 ... 1.2 s (then 1.6, 2.0 s) with which no joint moves faster than the capture's p99
  (``poses.speed_bound`` of the library) or than the motion already does there.
* **Outside each window** (lead-in + clip + lead-out) the positions are the speech motion's,
  bit for bit; so are the keys retargeted from them (every later step is frame by frame).

``docs/matching.md`` ("Gesture cues") has the decisions and the measured numbers.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field

import numpy as np

from ..common import limits
from ..common.errors import GestureError
from ..motion.skeleton import JOINT_INDEX, JOINTS, N_JOINTS, PARENTS
from .library import vocabulary
from .options import FPS
from .poses import WINDOWS_S, joint_speeds, smoothstep

#: Joins tried after Keep Keyed Poses' ``WINDOWS_S`` (seconds): a whole-body gesture
#: entered from a wide speech pose (a bow) may need longer to stay within the capture's speeds.
LONGER_WINDOWS_S = (1.6, 2.0)

_CUE = re.compile(r"^\s*([A-Za-z0-9-]+)(?::([A-Za-z0-9-]+))?\s*$")


class CueError(GestureError):
    """A cue that cannot be placed (unknown gesture, outside the audio, two on one arm)."""


@dataclass(frozen=True)
class Cue:
    """A gesture ``name`` (``wave``, ``wave-right``) in ``style`` ("" = the default) whose
    stroke plays at ``seconds`` from the start of the audio."""

    name: str
    style: str
    seconds: float

    def __str__(self) -> str:
        return f"{self.name}{':' + self.style if self.style else ''}@{self.seconds:g}"


def parse_name(text: str) -> tuple[str, str] | None:
    """A marker's or cue's gesture part ``"wave"``, ``"wave-right"``, ``"wave:active"`` ->
    ``(name, style)`` lower-cased; None when it is not of that shape."""
    if not isinstance(text, str):
        return None
    m = _CUE.match(text)
    if not m:
        return None
    return m.group(1).lower(), (m.group(2) or "").lower()


def parse(text: str) -> Cue:
    """``"wave@2.5"`` / ``"wave-right:active@2.5"`` (seconds) -> :class:`Cue`; CueError for a
    missing ``@``, a bad name, a time that is not a finite number >= 0."""
    if not isinstance(text, str) or "@" not in text:
        raise CueError(f"--cue {text!r}: give GESTURE@SECONDS, e.g. wave@2.5 or bow:active@11")
    head, _, when = text.rpartition("@")
    name = parse_name(head)
    if name is None:
        raise CueError(f"--cue {text!r}: {head!r} is not a gesture name (e.g. wave, wave-right, bow:active)")
    try:
        seconds = float(when)
    except ValueError:
        raise CueError(f"--cue {text!r}: {when!r} is not a time in seconds") from None
    if not math.isfinite(seconds) or seconds < 0:
        raise CueError(f"--cue {text!r}: the time must be a number of seconds >= 0, got {when}")
    return Cue(name[0], name[1], seconds)


@dataclass
class Placed:
    """A cue resolved against a vocabulary and a take of ``n_frames`` (20 fps):
    ``clip`` the vocabulary clip (dict), ``first`` the output frame of the clip's frame 0,
    ``stroke`` the cue's output frame, ``shares`` ``(45,)`` per joint, ``arms`` the driven
    arm chains; ``lead_in`` / ``lead_out`` frames (set by :func:`apply`)."""

    cue: Cue
    clip: dict
    first: int
    stroke: int
    shares: np.ndarray
    arms: tuple
    lead_in: float = 0.0
    lead_out: float = 0.0
    measures: dict = field(default_factory=dict)

    @property
    def length(self) -> int:
        return len(self.clip["positions"])

    @property
    def window(self) -> tuple[int, int]:
        """Output frames ``(lo, hi)`` (hi exclusive, not clipped to the take) the cue changes."""
        return (int(math.floor(self.first - self.lead_in)) + 1,
                int(math.ceil(self.first + self.length - 1 + self.lead_out)))


def joint_shares(chains: dict) -> np.ndarray:
    """``(45,)`` the share of each joint from a clip's chain shares (fingers: 0)."""
    out = np.zeros(N_JOINTS)
    for chain, joints in vocabulary.CHAINS.items():
        for j in joints:
            out[JOINT_INDEX[j]] = float(chains.get(chain, 0.0))
    return out


def place(cues, vocab: vocabulary.Vocabulary, n_frames: int, *, mapped=None) -> list[Placed]:
    """Resolve and check ``cues`` for a take of ``n_frames`` at 20 fps. mapped: the model
    joints the rig's bone map has (None: all). CueError, nothing placed, for an unknown
    gesture or style, a cue before 0 or past the take's end, a driven arm the rig does not
    map, or two cues whose clips overlap on the same arm."""
    cues = list(cues)
    if len(cues) > limits.MAX_CUES:
        raise CueError(f"{len(cues)} cues: at most {limits.MAX_CUES} per take")
    end_s = n_frames / FPS
    out = []
    for cue in cues:
        try:
            clip = vocab.find(cue.name, cue.style)
        except GestureError as err:
            raise CueError(f"cue {cue}: {err}") from None
        if not (0.0 <= cue.seconds <= end_s):
            raise CueError(f"cue {cue}: {cue.seconds:g} s lies outside the audio (0-{end_s:.2f} s)")
        arms = tuple(c for c in ("right_arm", "left_arm") if clip["chains"].get(c, 0.0) > 0)
        if mapped is not None:
            for arm in arms:
                side = "Right" if arm == "right_arm" else "Left"
                lacking = [j for j in (f"{side}Arm", f"{side}ForeArm", f"{side}Hand") if j not in mapped]
                if lacking:
                    raise CueError(f"cue {cue}: it moves the {side.lower()} arm, and the rig's bone map "
                                   f"has no bone for {', '.join(lacking)}")
        stroke = int(round(cue.seconds * FPS))
        out.append(Placed(cue, clip, stroke - int(clip["stroke"]), stroke,
                          joint_shares(clip["chains"]), arms))
    order = sorted(range(len(out)), key=lambda i: out[i].stroke)
    for x, i in enumerate(order):
        for k in order[x + 1:]:
            a, b = out[i], out[k]
            shared = set(a.arms) & set(b.arms)
            if shared and b.first < a.first + a.length:
                arm = sorted(shared)[0].replace("_arm", "")
                raise CueError(f"cues {a.cue} and {b.cue} both move the {arm} arm and lie "
                               f"{(b.stroke - a.stroke) / FPS:.2f} s apart, closer than the clips "
                               f"({a.length / FPS:.2f} s and {b.length / FPS:.2f} s): move one")
    return [out[i] for i in order]


# --------------------------------------------------------------------------- geometry

def _unit(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    n = np.linalg.norm(v, axis=-1)
    return v / np.maximum(n, 1e-12)[..., None], n


def _slerp_dirs(a: np.ndarray, b: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Unit vectors ``a``, ``b`` ``(..., 3)`` interpolated on the sphere by ``w`` ``(...)``."""
    dot = np.clip(np.sum(a * b, axis=-1), -1.0, 1.0)
    theta = np.arccos(dot)
    s = np.sin(theta)
    small = s < 1e-6
    wa = np.where(small, 1.0 - w, np.sin((1.0 - w) * theta) / np.where(small, 1.0, s))
    wb = np.where(small, w, np.sin(w * theta) / np.where(small, 1.0, s))
    out, _ = _unit(wa[..., None] * a + wb[..., None] * b)
    return out


def _swing(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``(..., 3, 3)`` the smallest rotations taking unit vectors ``a`` onto ``b`` ``(..., 3)``."""
    v = np.cross(a, b)
    c = np.sum(a * b, axis=-1)
    K = np.zeros(a.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    K[..., 1, 0], K[..., 2, 0], K[..., 2, 1] = v[..., 2], -v[..., 1], v[..., 0]
    return np.eye(3) + K + (K @ K) / np.maximum(1.0 + c, 1e-9)[..., None, None]


def _levels() -> list[np.ndarray]:
    """The joints by depth in the skeleton (Spine first): each level's parents are done."""
    depth = np.zeros(N_JOINTS, np.int64)
    for j in range(N_JOINTS):
        depth[j] = depth[PARENTS[j]] + 1 if PARENTS[j] >= 0 else 0
    return [np.flatnonzero(depth == d) for d in range(int(depth.max()) + 1)]


_LEVELS = _levels()


def drive(base: np.ndarray, target: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """The blend of one cue (module docstring, "How"): ``base`` and ``target`` ``(W, 45, 3)``,
    ``weights`` ``(W, 45)`` in [0, 1] -> ``(W, 45, 3)`` float64 with base's bone lengths.
    Frame by frame; the joints of one depth of the skeleton at once."""
    base = np.asarray(base, np.float64)
    target = np.asarray(target, np.float64)
    W = len(base)
    out = np.empty_like(base)
    rot = np.empty((W, N_JOINTS, 3, 3))
    for js in _LEVELS:
        ps = PARENTS[js]
        root = ps < 0
        pp = np.where(root, 0, ps)
        origin_b = np.where(root[None, :, None], 0.0, base[:, pp])
        origin_t = np.where(root[None, :, None], 0.0, target[:, pp])
        d_base, length = _unit(base[:, js] - origin_b)
        carry = np.where(root[None, :, None, None], np.eye(3), rot[:, pp])
        carried = np.einsum("wjik,wjk->wji", carry, d_base)
        w = weights[:, js]
        d_t, _ = _unit(target[:, js] - origin_t)
        d = np.where((w > 0)[..., None], _slerp_dirs(carried, d_t, w), carried)
        rot[:, js] = np.where((w > 0)[..., None, None], _swing(carried, d) @ carry, carry)
        start = np.where(root[None, :, None], 0.0, out[:, pp])
        out[:, js] = start + length[..., None] * d
    return out


def envelope(frames: np.ndarray, first: float, last: float, lead_in: float, lead_out: float) -> np.ndarray:
    """``(W,)`` weight at output ``frames``: 0 -> 1 by a quintic smoothstep over ``lead_in``
    frames before ``first``, 1 on the clip ``first..last``, 1 -> 0 over ``lead_out`` after."""
    f = np.asarray(frames, np.float64)
    w = np.ones(len(f))
    before, after = f < first, f > last
    w[before] = smoothstep((f[before] - (first - lead_in)) / max(lead_in, 1e-9))
    w[after] = 1.0 - smoothstep((f[after] - last) / max(lead_out, 1e-9))
    return w


def _facing_yaw(positions: np.ndarray, pc: Placed) -> float:
    """The speech motion's mean facing (radians about +Y) over the frames the clip plays."""
    T = len(positions)
    a, b = max(0, min(T - 1, pc.first)), max(1, min(T, pc.first + pc.length))
    yaw = vocabulary.facing(np.asarray(positions[a:b], np.float64))
    return float(np.arctan2(np.sin(yaw).mean(), np.cos(yaw).mean()))


def _inputs(positions: np.ndarray, pc: Placed, lead_in: float, lead_out: float, yaw: float,
            part: tuple[float, float] | None = None):
    """What :func:`drive` needs for the output frames one cue changes (only those in
    ``part`` = (first, last) frames, if given): ``(rows, base, target, weights)``."""
    T = len(positions)
    clip = np.asarray(pc.clip["positions"], np.float64)
    n = len(clip)
    lo = max(0, int(math.floor(pc.first - lead_in)) + 1)
    hi = min(T, int(math.ceil(pc.first + n - 1 + lead_out)))
    if part is not None:
        lo, hi = max(lo, int(math.floor(part[0]))), min(hi, int(math.ceil(part[1])) + 1)
    rows = np.arange(lo, max(lo, hi))
    base = positions[rows].astype(np.float64)
    target = vocabulary.turn(clip[np.clip(rows - pc.first, 0, n - 1)], yaw)
    e = envelope(rows, pc.first, pc.first + n - 1, lead_in, lead_out)
    return rows, base, target, e[:, None] * pc.shares[None, :]


def _blend_one(positions: np.ndarray, pc: Placed, lead_in: float, lead_out: float, yaw: float):
    """``(rows, new rows)``: the output frames one cue changes and their positions."""
    rows, base, target, w = _inputs(positions, pc, lead_in, lead_out, yaw)
    return rows, (drive(base, target, w) if len(rows) else base)


def _joins(positions: np.ndarray, pc: Placed, side: int, lengths, lead_in: float, yaw: float) -> list:
    """Every candidate join of one side (0: lead-in, 1: lead-out; the lead-in's length given
    for the lead-out) blended in one :func:`drive` call (the blend is frame by frame): per
    length ``(rows, new rows, lead_in, lead_out)``, only the join's frames and one either side."""
    last = pc.first + pc.length - 1
    parts = []
    for L in lengths:
        li, lo_ = (L, lengths[-1]) if side == 0 else (lead_in, L)
        part = (pc.first - L - 1, pc.first + 1) if side == 0 else (last - 1, last + L + 1)
        parts.append((_inputs(positions, pc, li, lo_, yaw, part), li, lo_))
    cat = [np.concatenate([p[0][k] for p in parts]) for k in (1, 2, 3)]
    new = drive(*cat) if len(cat[0]) else cat[0]
    out, at = [], 0
    for (rows, *_), li, lo_ in parts:
        out.append((rows, new[at:at + len(rows)], li, lo_))
        at += len(rows)
    return out


def _join_rows(rows: np.ndarray, pc: Placed, lead_in: float, lead_out: float):
    """Indices into ``rows`` of the lead-in up to the clip's first frame and of the lead-out
    from its last frame (the steps inside the clip are the capture's own)."""
    n = pc.length
    a = np.nonzero((rows >= pc.first - lead_in) & (rows <= pc.first))[0]
    b = np.nonzero((rows >= pc.first + n - 1) & (rows <= pc.first + n - 1 + lead_out))[0]
    return a, b


def apply(positions: np.ndarray, placed: list[Placed], *, bound: np.ndarray) -> np.ndarray:
    """Play the placed cues in ``positions`` ``(T, 45, 3)`` (20 fps, model space); returns
    float32 ``(T, 45, 3)``, equal to ``positions`` bit for bit outside every cue's window.

    bound: ``(45,)`` the capture's p99 joint speed (arm lengths / s, ``poses.speed_bound``).
    Each cue's lead-in and lead-out is chosen (module docstring, "Joins"), the cues are
    applied one after the other in time order, and each :class:`Placed` gets its
    ``lead_in``, ``lead_out`` (frames) and ``measures`` (``join_speed_ratio``: the fastest
    joint in its joins over the larger of ``bound`` and the motion's own speed there).
    """
    out = np.array(positions, dtype=np.float32)
    if not placed:
        return out
    from .poses import arm_length

    arm = arm_length(out)
    lengths = [s * FPS for s in WINDOWS_S + LONGER_WINDOWS_S]
    for pc in placed:
        base_all = out.astype(np.float64)
        clip = np.asarray(pc.clip["positions"], np.float64)
        v_clip = joint_speeds(clip, FPS, arm_length(clip))
        yaw = _facing_yaw(base_all, pc)
        chosen = {}
        for side in (0, 1):  # lead-in, then lead-out: each the shortest within the speeds
            key = ("join_in" if side == 0 else "join_out") + "_speed_ratio"
            chosen[side] = lengths[-1]
            for k, (rows, new, li, lo_) in enumerate(_joins(base_all, pc, side, lengths, chosen.get(0, 0.0), yaw)):
                r = _join_rows(rows, pc, li, lo_)[side]
                if len(r) < 2:  # the join lies outside the take (a cue at its start or end)
                    pc.measures[key] = 0.0
                    chosen[side] = lengths[k]
                    break
                speed = joint_speeds(new, FPS, arm)[r[1:]]
                own = np.maximum(joint_speeds(base_all[rows], FPS, arm)[r[1:]].max(axis=0),
                                 v_clip[:3].max(axis=0) if side == 0 else v_clip[-3:].max(axis=0))
                ratio = float((speed / np.maximum(bound, own)).max())
                pc.measures[key] = ratio
                if ratio <= 1.0 + 1e-9:
                    chosen[side] = lengths[k]
                    break
        pc.lead_in, pc.lead_out = chosen[0], chosen[1]
        rows, new = _blend_one(base_all, pc, pc.lead_in, pc.lead_out, yaw)
        out[rows] = new.astype(np.float32)
    return out


def windows_mask(n_frames: int, placed: list[Placed]) -> np.ndarray:
    """``(n_frames,)`` bool: the output frames some cue's window covers."""
    m = np.zeros(n_frames, bool)
    for pc in placed:
        lo, hi = pc.window
        m[max(0, lo):max(0, min(n_frames, hi))] = True
    return m


def capture_bound(library) -> np.ndarray:
    """``(45,)`` the p99 joint speed (arm lengths / s) of a motion library's gesturing
    frames (``poses.speed_bound``; idle clips left out): what the joins stay within."""
    from .poses import speed_bound
    from .query import _check_library

    lib = _check_library(library)
    return speed_bound(library.positions, library.clip_starts, library.joint_mask, lib.idle)


# --------------------------------------------------------------------------- measures

def _body_frame(p: np.ndarray) -> np.ndarray:
    """Positions ``(T, 45, 3)`` turned to face +Z frame by frame (so 'sideways' is x)."""
    return vocabulary.turn(p, -vocabulary.facing(p))


def wave_measure(p: np.ndarray, side: str = "right") -> tuple[float, float]:
    """``(frequency Hz, amplitude in arm lengths)`` of a wave in ``p`` ``(T, 45, 3)`` at 20
    fps: the wrist's sideways offset from its shoulder in the body's frame; frequency from
    the turning points of the same phase (peaks) over the time between the first and the
    last, amplitude the median half peak-to-trough swing between consecutive turning points."""
    S = "Right" if side == "right" else "Left"
    q = _body_frame(np.asarray(p, np.float64))
    x = (q[:, JOINT_INDEX[f"{S}Hand"], 0] - q[:, JOINT_INDEX[f"{S}Arm"], 0]) / vocabulary.arm_length(q)
    k = np.arange(1, len(x) - 1)
    peaks = k[(x[k] >= x[k - 1]) & (x[k] > x[k + 1])]
    troughs = k[(x[k] <= x[k - 1]) & (x[k] < x[k + 1])]
    if len(peaks) < 2 or len(troughs) < 1:
        return 0.0, 0.0
    freq = (len(peaks) - 1) / ((peaks[-1] - peaks[0]) / FPS)
    turns = np.sort(np.concatenate([peaks, troughs]))
    swings = np.abs(np.diff(x[turns])) / 2.0
    return float(freq), float(np.median(swings))


def spine_flexion(p: np.ndarray) -> np.ndarray:
    """``(T,)`` degrees between the spine (Spine -> Neck) and the vertical."""
    v = np.asarray(p, np.float64)[:, JOINT_INDEX["Neck"]] - np.asarray(p, np.float64)[:, JOINT_INDEX["Spine"]]
    return np.degrees(np.arccos(np.clip(v[:, 1] / np.maximum(np.linalg.norm(v, axis=-1), 1e-12), -1, 1)))


def arm_extension(p: np.ndarray, side: str = "right") -> np.ndarray:
    """``(T,)`` shoulder-to-wrist distance over upper arm + forearm length (1 = straight)."""
    S = "Right" if side == "right" else "Left"
    q = np.asarray(p, np.float64)
    a, f, h = (q[:, JOINT_INDEX[f"{S}{j}"]] for j in ("Arm", "ForeArm", "Hand"))
    return np.linalg.norm(h - a, axis=-1) / (np.linalg.norm(f - a, axis=-1) + np.linalg.norm(h - f, axis=-1))


# --------------------------------------------------------------------------- keys

def scene_inside(frames, placed: list[Placed], *, start_frame: float, fps: float) -> np.ndarray:
    """``(F,)`` bool: the scene ``frames`` (keyed from ``start_frame`` at ``fps``) whose
    positions some cue changes. A scene frame is resampled linearly from the 20 fps frames
    either side of it (``bvh.resample_positions``), so it is inside when either is (or, for
    the rounding of the resampler's times, the one before)."""
    u = (np.asarray(frames, np.float64) - start_frame) * FPS / fps
    k = np.floor(u).astype(np.int64)
    inside = np.zeros(len(u), bool)
    for pc in placed:
        lo, hi = pc.window  # rows lo..hi-1 changed
        inside |= (k + 1 >= lo) & (k - 1 < hi)
    return inside


def splice_keys(base, with_cues, inside) -> tuple[np.ndarray, int]:
    """Regenerate Range's rule for cues: ``base`` (the keys without cues) and ``with_cues``
    rotations ``(F, B, 4)`` -> ``base`` bit for bit where ``inside`` ``(F,)`` is False, and
    ``with_cues`` inside, each stretch turned to the sign of the key before it (so the keys
    stay continuous: q and -q are one rotation, not one key value). Returns ``(keys, sign
    mismatches)``: stretches whose last key meets the key after it with the other sign
    (a cue whose path turns a bone a full extra turn against the speech motion's)."""
    out = np.array(base, dtype=np.asarray(base).dtype, copy=True)
    new = np.asarray(with_cues)
    inside = np.asarray(inside, bool)
    edges = np.flatnonzero(np.diff(np.concatenate([[0], inside.astype(np.int8), [0]])))
    mismatches = 0
    for a, b in zip(edges[::2], edges[1::2]):
        seg = np.array(new[a:b], np.float64)
        ref = np.asarray(out[a - 1], np.float64) if a > 0 else seg[0]
        # continuous within the stretch, starting from the key before it
        dots = np.einsum("tbi,tbi->tb", seg[1:], seg[:-1])
        flips = np.concatenate([np.zeros((1, seg.shape[1])), np.cumsum(dots < 0, axis=0)]) % 2
        seg = np.where(flips[..., None] == 1, -seg, seg)
        first = np.einsum("bi,bi->b", seg[0], ref)
        seg = np.where((first < 0)[None, :, None], -seg, seg)
        if b < len(out):
            mismatches += int((np.einsum("bi,bi->b", seg[-1], np.asarray(out[b], np.float64)) < 0).sum())
        out[a:b] = seg.astype(out.dtype)
    return out, mismatches
