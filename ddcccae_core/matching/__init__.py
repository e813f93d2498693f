"""Motion matching: the D-DCCCAE prediction renders itself from real captured motion.

numpy only (runs inside Blender). The model (:mod:`runtime`) predicts *when and where* the
body moves; this module finds, in a :class:`~.library.MotionLibrary` of real capture, the
stretches of motion that move that way and plays them with seamless blends, so the output
has the amplitude and texture of the capture. ``docs/matching.md`` has the design, the
costs, the measured numbers and the limits. All positions are model space: ``(T, 45, 3)``
float32, Hips-relative, BVH axes (Y up), centimetres, 20 fps.

The pipeline for one speech-feature sequence ``(T, Dx)``:

1. **Query.** The model's output ``(T, 45, 3)`` (:class:`runtime.Generation`; its post-filter
   runs when the model has one) and/or its predicted motion embedding r(f(X)) ``(T, 32)``.
   Per frame: positions and velocities of the arms and head (``FEATURE_JOINTS``), or the
   embedding; each side standardised with **its own** statistics (the model moves with ~1/8
   of the capture's amplitude; matching raw amplitude would pick the stillest library frames).
   The library side is the same features of the library (g(Y) of its 7-frame windows for the
   embedding), computed once per generation.
2. **Search.** A decision every ``hop`` frames: which library frame to play the next ``hop``
   frames from. Per decision the ``candidates`` library windows nearest to the query window
   (``window`` frames looked ahead) are found in bounded chunks of query x library distances,
   plus the continuations of the states kept. A beam (Viterbi over the pruned candidates with
   each state's recent path) minimises match cost + transition cost (pose and velocity of
   the frame a cut leaves against the frame it enters) + a cut cost (set by ``variety``;
   continuing a clip costs nothing) + a reuse cost (a window played within the last
   ``reuse_seconds``). A small seeded jitter on the candidates' match costs makes seeds differ.
   Continuation never crosses a clip boundary (``library.clip_starts``); joints with
   ``joint_mask`` False take no part in any cost.
3. **Blending.** Inertialisation: at each cut the jump in position and velocity between the
   motion being left and the motion entered becomes an offset that decays with a critically
   damped spring (half-life ``blend_halflife``), so position and velocity stay continuous.
   A final limiter keeps every joint's speed at or below the library's maximum for that joint.

:func:`make_generation` returns a step-wise object with the :class:`runtime.Generation`
interface (progress, cancel between steps); :func:`generate` runs it with callbacks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import Callable

import numpy as np

from ..speech import features, vad
from ..common import limits
from ..research import metrics
from ..model import runtime
from ..common.errors import GestureError, LibraryError
from ..motion.skeleton import JOINT_INDEX, N_JOINTS

STYLES = ("matched", "model")
DEFAULT_STYLE = "matched"
QUERIES = ("motion", "embedding", "both")
FPS = runtime.FPS

#: Joints whose positions and velocities describe a gesture for the search (arms and head),
#: with the weight each gets in the costs. Wrists carry a gesture, elbows its shape, the head
#: its beat.
FEATURE_JOINTS: dict[str, float] = {
    "RightHand": 1.0, "LeftHand": 1.0, "RightForeArm": 0.6, "LeftForeArm": 0.6, "Head": 0.3,
}
#: A library without these (joint_mask False) cannot be matched: they are what gestures are.
REQUIRED_JOINTS = ("RightForeArm", "RightHand", "LeftForeArm", "LeftHand")
#: Query-window frames compared, as offsets from the decision frame (the window looks ahead).
_BLOCK = 64  # decisions per distance block: fixed, so chunking never changes a result
#: At most this many library frames are cut targets per decision (a larger library uses every
#: n-th valid start; its continuations stay exact). 24,000 frames = 20 minutes at 20 fps.
CUT_TARGETS = 24_000
_SEED_MAX = 2**32 - 1
#: Pause lengths (s) at which the hands may settle (``MatchOptions.pause_seconds``; limits.py).
PAUSE_SECONDS_MIN, PAUSE_SECONDS_MAX = limits.PAUSE_SECONDS_MIN, limits.PAUSE_SECONDS_MAX
#: Gesture preparation starts this long before the voice, retraction this long after its end
#: (seconds; docs/matching.md, "Pauses and activity", has the measurement).
PREPARE_S = 0.2
RETRACT_S = 0.2
#: Half-life (s) of the blends into and out of rest: a retraction takes longer than a cut.
REST_HALFLIFE = 0.3
#: Share of the activity cost a continuation pays: all of it (measured: a free continuation
#: keeps playing a clip whose speed no longer fits the voice; docs/matching.md).
CONTINUE_ACTIVITY = 1.0
#: Cost of playing, at a decision, a library frame within ``hop`` frames of what another
#: character plays at the same decision (``make_generation(avoid=)``): as the reuse cost.
AVOID_COST = 2.0
#: Cost that keeps idle clips out of speech and gestures out of rest.
_MODE_COST = 1e3


@dataclass(frozen=True)
class MatchOptions:
    """How the search trades the costs off. Defaults measured on the BEAT validation part
    (``docs/matching.md``, "Measured") and frozen there.

    variety: 0..1; 0 favours long continuous clips (few cuts), 1 frequent cuts. Sets the cut
        cost between ``cut_cost_max`` (variety 0) and ``cut_cost_min`` (variety 1).
    seed: any int in 0..2**32-1; the same seed gives the same motion.
    query: "motion" (the model's output positions), "embedding" (r(f(X)) against g(Y)) or
        "both" (``embedding_weight`` of the embedding cost, the rest motion).
    hop: frames between two decisions (a clip is played for at least this long).
    window: frames of the query compared per decision (looks ahead of the decision frame).
    candidates: library windows kept per decision by match cost (top-K), plus continuations.
    beam: search states kept per decision.
    transition_weight: weight of the pose + velocity jump at a cut.
    reuse_cost, reuse_seconds: the cost of playing a window again within that time.
    jitter: standard deviation of the seeded noise on the candidates' match costs.
    blend_halflife: seconds for the inertialisation offset to halve.
    rest: rest in pauses: in a pause of at least ``pause_seconds`` the character plays the
        library's idle clips (a person standing) from ``RETRACT_S`` after the voice stops to
        ``PREPARE_S`` before it starts again; shorter pauses flow on (docs/matching.md,
        "Pauses and activity"). Needs the voice activity (``make_generation(voice=)``).
    pause_seconds: the shortest pause (s) in which the hands settle to rest, 0.3..10.
    activity_weight: weight of the activity cost, how far a candidate window's wrist speed
        (log, in library standard deviations) lies from the speed the prediction asks for.
    speech_weight: 0..1, the share of the match cost that compares the input speech (its
        MFCC, own-standardised) with the library's own speech (a library built with
        ``--speech``); 0 = motion only (the default: docs/matching.md, "Libraries with their
        speech").
    shape: 0..1, how far the match cost compares the *shape* of a window rather than its size:
        each query and library window feature is divided by its length to the power ``shape``
        (1: unit length, the cost is 2 − 2·cosine; 0: plain distances, where, when the query
        says little, the windows nearest the library's mean, the still ones, win).
    """

    variety: float = 0.5
    seed: int = 0
    query: str = "motion"
    embedding_weight: float = 0.5
    hop: int = 5
    window: int = 10
    candidates: int = 48
    beam: int = 24
    transition_weight: float = 2.0
    cut_cost_min: float = 0.05
    cut_cost_max: float = 1.5
    reuse_cost: float = 2.0
    reuse_seconds: float = 4.0
    jitter: float = 0.1
    blend_halflife: float = 0.25
    shape: float = 0.6
    rest: bool = True
    pause_seconds: float = 0.7
    activity_weight: float = 0.35
    speech_weight: float = 0.0

    @property
    def cut_cost(self) -> float:
        """The cost of one cut at this variety (linear between the two ends)."""
        return self.cut_cost_max + (self.cut_cost_min - self.cut_cost_max) * float(self.variety)

    def checked(self) -> "MatchOptions":
        """self, after checking every field's type and range (GestureError naming the field)."""
        v = self.variety
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0.0 <= float(v) <= 1.0:
            raise GestureError(f"variety must be a number from 0 to 1, got {v!r}")
        s = self.seed
        if isinstance(s, bool) or not isinstance(s, (int, np.integer)) or not 0 <= int(s) <= _SEED_MAX:
            raise GestureError(f"seed must be a whole number from 0 to {_SEED_MAX}, got {s!r}")
        if self.query not in QUERIES:
            raise GestureError(f"query must be one of {', '.join(QUERIES)}, got {self.query!r}")
        if not isinstance(self.rest, (bool, np.bool_)):
            raise GestureError(f"rest must be true or false, got {self.rest!r}")
        ints = {"hop": (1, 200), "window": (1, 400), "candidates": (1, 4096), "beam": (1, 1024)}
        for name, (lo, hi) in ints.items():
            x = getattr(self, name)
            if isinstance(x, bool) or not isinstance(x, (int, np.integer)) or not lo <= x <= hi:
                raise GestureError(f"{name} must be a whole number from {lo} to {hi}, got {x!r}")
        reals = {"embedding_weight": (0.0, 1.0), "shape": (0.0, 1.0), "transition_weight": (0.0, 1e3), "cut_cost_min": (0.0, 1e3),
                 "cut_cost_max": (0.0, 1e3), "reuse_cost": (0.0, 1e3), "reuse_seconds": (0.0, 60.0),
                 "jitter": (0.0, 10.0), "blend_halflife": (0.01, 5.0),
                 "pause_seconds": (PAUSE_SECONDS_MIN, PAUSE_SECONDS_MAX), "activity_weight": (0.0, 100.0),
                 "speech_weight": (0.0, 1.0)}
        for name, (lo, hi) in reals.items():
            x = getattr(self, name)
            if isinstance(x, bool) or not isinstance(x, (int, float)) or not lo <= float(x) <= hi:
                raise GestureError(f"{name} must be a number from {lo:g} to {hi:g}, got {x!r}")
        return self


def option_names() -> tuple[str, ...]:
    """The fields of :class:`MatchOptions`, for front ends that pass them through."""
    return tuple(f.name for f in fields(MatchOptions))


# --------------------------------------------------------------------------- the library side

@dataclass(frozen=True)
class _Library:
    """A checked library with what the search needs, computed once per generation.

    positions (N, 45, 3) float32; clip (N,) clip index of each frame; end (N,) the clip's end
    (exclusive) for each frame; start (N,) its start; vmax (45,) each joint's largest speed
    in the library, cm per frame (within clips); weights (J_f,) and joints (J_f,) of the
    feature joints it carries; idle (N,) bool, frames of idle clips (a person standing, played
    in pauses); speed (N,) float32, the mean speed of both wrists at each frame, cm per frame.
    """

    positions: np.ndarray
    clip: np.ndarray
    start: np.ndarray
    end: np.ndarray
    vmax: np.ndarray
    joints: np.ndarray
    weights: np.ndarray
    mean_pose: np.ndarray
    idle: np.ndarray
    speed: np.ndarray
    speech: np.ndarray | None = None

    @property
    def n(self) -> int:
        return int(self.positions.shape[0])


def _check_library(library) -> _Library:
    """LibraryError for a library that cannot be matched (empty, misshaped, no arm joints)."""
    try:
        pos = np.asarray(library.positions)
        starts = np.asarray(library.clip_starts, dtype=np.int64)
        mask = np.asarray(library.joint_mask, dtype=bool)
    except AttributeError as err:
        raise LibraryError(f"not a motion library ({err})") from None
    if pos.ndim != 3 or pos.shape[1:] != (N_JOINTS, 3):
        raise LibraryError(f"the motion library's positions must be (N, {N_JOINTS}, 3), got {pos.shape}")
    n = int(pos.shape[0])
    if n == 0:
        raise LibraryError("the motion library is empty (no frames)")
    if starts.ndim != 1 or len(starts) < 2 or starts[0] != 0 or starts[-1] != n or (np.diff(starts) <= 0).any():
        raise LibraryError(f"the motion library's clip_starts must rise from 0 to {n}, got {starts[:8]}...")
    if mask.shape != (N_JOINTS,):
        raise LibraryError(f"the motion library's joint_mask must be ({N_JOINTS},), got {mask.shape}")
    missing = [j for j in REQUIRED_JOINTS if not mask[JOINT_INDEX[j]]]
    if missing:
        raise LibraryError(f"the motion library lacks the arm joints {', '.join(missing)}: "
                           "its sources carry no arm motion to match")
    if not np.isfinite(pos).all():
        raise LibraryError("the motion library's positions hold NaN or Inf")
    pos = np.ascontiguousarray(pos, dtype=np.float32)
    lengths = np.diff(starts)
    clip = np.repeat(np.arange(len(lengths)), lengths)
    diff = np.diff(pos, axis=0)
    step = np.sqrt(np.einsum("njk,njk->nj", diff, diff))          # (N-1, 45) cm/frame
    step[starts[1:-1] - 1] = 0.0                                  # no speed across clip boundaries
    vmax = step.max(axis=0) if n > 1 else np.zeros(N_JOINTS, np.float32)
    joints = np.array([JOINT_INDEX[j] for j in FEATURE_JOINTS if mask[JOINT_INDEX[j]]], dtype=np.int64)
    weights = np.array([w for j, w in FEATURE_JOINTS.items() if mask[JOINT_INDEX[j]]], dtype=np.float32)
    idle_clips = np.zeros(len(lengths), bool)
    sources = (getattr(library, "manifest", None) or {}).get("sources")
    if isinstance(sources, list) and len(sources) == len(lengths):
        idle_clips = np.array([isinstance(e, dict) and e.get("idle") is True for e in sources], bool)
    idle = idle_clips[clip]
    wrists = [JOINT_INDEX["RightHand"], JOINT_INDEX["LeftHand"]]
    speed = np.zeros(n, np.float32)
    if n > 1:
        speed[1:] = step[:, wrists].mean(axis=1)
        speed[starts[:-1]] = speed[np.minimum(starts[:-1] + 1, n - 1)]  # a clip's first frame
    speech = None
    if getattr(library, "speech", None) is not None:
        has = library.speech_frames() if hasattr(library, "speech_frames") else np.ones(n, bool)
        if has.any():  # own-standardised over the frames that have speech; zeros elsewhere
            sp = np.asarray(library.speech, np.float32)
            speech = np.zeros_like(sp)
            speech[has] = features.Standardiser.fit(sp[has]).apply(sp[has])
    return _Library(speech=speech, positions=pos, clip=clip, start=starts[clip], end=starts[clip + 1],
                    vmax=vmax.astype(np.float64), joints=joints, weights=weights,
                    mean_pose=pos[~idle].mean(axis=0).astype(np.float32) if (~idle).any()
                    else pos.mean(axis=0).astype(np.float32), idle=idle, speed=speed)


def _velocity(pos: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """Per-frame velocity (cm/frame) by central differences inside each clip: same shape."""
    vel = np.zeros_like(pos)
    for a, b in zip(starts[:-1], starts[1:]):
        if b - a >= 2:
            vel[a:b] = np.gradient(pos[a:b], axis=0)
    return vel


def _motion_frames(pos: np.ndarray, starts: np.ndarray, lib: _Library,
                   fit: np.ndarray | None = None) -> np.ndarray:
    """Per-frame motion features ``(N, 6·J_f)``: feature-joint positions and velocities,
    standardised with the sequence's own statistics (of the frames ``fit`` (N,) bool marks,
    when any: the gestures, not the rests), weighted by sqrt(joint weight)."""
    p = pos[:, lib.joints].astype(np.float32)                     # (N, J_f, 3)
    f = np.concatenate([p, _velocity(p, starts)], axis=1).reshape(len(p), -1)
    f = features.Standardiser.fit(f[fit] if fit is not None and fit.sum() >= 2 else f).apply(f)
    w = np.sqrt(np.concatenate([lib.weights, lib.weights]))
    return f * np.repeat(w, 3)[None, :]


def _offsets(window: int) -> np.ndarray:
    """The frames of a window that enter its feature (about every third frame, ends included)."""
    k = max(1, min(window, 1 + (window - 1) // 3))
    return np.unique(np.round(np.linspace(0, window - 1, k)).astype(np.int64))


def _windows(frames: np.ndarray, first: np.ndarray, last: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Window features: per-frame features at ``first + offsets`` (held at ``last``), concatenated,
    divided by sqrt(their count) so a squared distance is a mean over dimensions."""
    idx = np.minimum(first[:, None] + offsets[None, :], last[:, None])
    out = frames[idx].reshape(len(first), -1)
    out /= np.sqrt(frames.shape[1] * len(offsets))
    return np.ascontiguousarray(out, dtype=np.float32)


def _embedding_frames(model: runtime.GestureModel, lib: _Library) -> np.ndarray:
    """g(Y) of every library frame's 7-frame window (edge-padded inside its clip), own-standardised."""
    g = runtime.read_network(model, "motion_encoder")
    if g is None:
        raise GestureError(f"{model.path}: the model has no motion encoder g; use query='motion'")
    y = model.motion_norm.apply(lib.positions.reshape(lib.n, -1))
    w = model.context
    out = np.empty((lib.n, g.out_dim), np.float32)
    for a in range(0, lib.n, 4096):
        b = min(lib.n, a + 4096)
        t = np.arange(a, b)
        idx = np.clip(t[:, None] + np.arange(-w, w + 1)[None, :], lib.start[t, None], lib.end[t, None] - 1)
        out[a:b] = g(y[idx].reshape(b - a, -1))
    return features.Standardiser.fit(out).apply(out)


def _predicted_embedding(model: runtime.GestureModel, speech: np.ndarray, chunk: int) -> np.ndarray:
    """r(f(X)) per frame ``(T, embed)``, own-standardised; chunked like :class:`runtime.Generation`."""
    if model.system != "d-dcccae":
        raise GestureError(f"query 'embedding' needs a d-dcccae model, {model.path} is {model.system!r}")
    T, w = len(speech), model.context
    out = None
    for a in range(0, T, chunk):
        b = min(T, a + chunk)
        idx = np.clip(np.arange(a - w, b + w), 0, T - 1)
        e = model.predict_frames(model.speech_norm.apply(speech[idx]), b - a,
                                 chain=("speech_encoder", "regression"))
        if out is None:
            out = np.empty((T, e.shape[1]), np.float32)
        out[a:b] = e
    return features.Standardiser.fit(out).apply(out)


# --------------------------------------------------------------------------- blending

def _spring(x0: np.ndarray, v0: np.ndarray, tau: np.ndarray, y: float):
    """Critically damped decay of an offset: position and velocity at times ``tau`` (frames).

    x(τ) = (x0 + (v0 + y·x0)·τ)·e^(−yτ), x'(τ) = (v0 − y·(v0 + y·x0)·τ)·e^(−yτ).
    x0, v0: ``(45, 3)``; tau: ``(L,)``; returns two ``(L, 45, 3)`` arrays.
    """
    j1 = v0 + y * x0
    t = tau[:, None, None]
    e = np.exp(-y * t)
    return (x0 + j1 * t) * e, (v0 - y * j1 * t) * e


def _render(lib: _Library, runs: list[tuple[int, int]], n_frames: int, halflife: float) -> np.ndarray:
    """Play ``runs`` of library frames one after the other with inertialised cuts.

    runs: ``(library start frame, length)`` each, lengths summing to ``n_frames``; a run never
    crosses its clip's end. Returns ``(n_frames, 45, 3)`` float32, every joint's speed at or
    below the library's maximum for that joint.
    """
    P = lib.positions.astype(np.float64)
    out = np.empty((n_frames, N_JOINTS, 3), np.float64)
    y_cut = 2.0 * math.log(2.0) / max(halflife * FPS, 1e-3)
    y_rest = min(y_cut, 2.0 * math.log(2.0) / (REST_HALFLIFE * FPS))
    y = y_cut
    x = np.zeros((N_JOINTS, 3))
    v = np.zeros((N_JOINTS, 3))
    t = 0
    prev_end = -1                                              # last library frame played
    for start, length in runs:
        if prev_end >= 0 and (start != prev_end + 1 or lib.clip[start] != lib.clip[prev_end]):
            # what the motion being left would do next (extrapolated at its clip's end) ...
            e = prev_end
            if e + 1 < lib.end[e]:
                cont, v_old = P[e + 1], P[e + 1] - P[e]
            else:
                v_old = P[e] - P[e - 1] if e - 1 >= lib.start[e] else np.zeros((N_JOINTS, 3))
                cont = P[e] + v_old
            # ... against what the motion entered does: the jump becomes the decaying offset
            v_new = (P[start + 1] - P[start]) if start + 1 < lib.end[start] else \
                ((P[start] - P[start - 1]) if start - 1 >= lib.start[start] else np.zeros((N_JOINTS, 3)))
            x = x + (cont - P[start])
            v = v + (v_old - v_new)
            # into or out of rest: the hands travel further, the blend takes longer
            y = y_rest if lib.idle[start] != lib.idle[prev_end] else y_cut
        tau = np.arange(length, dtype=np.float64)
        ox, ov = _spring(x, v, tau, y)
        out[t:t + length] = P[start:start + length] + ox
        x, v = _spring(x, v, np.array([float(length)]), y)
        x, v = x[0], v[0]
        t += length
        prev_end = start + length - 1
    return _limit_speed(out, lib.vmax).astype(np.float32)


def _limit_speed(out: np.ndarray, vmax: np.ndarray) -> np.ndarray:
    """Keep each joint's per-frame step at or below ``vmax`` (cm/frame, ``(45,)``).

    Where a step is too long the joint follows the target at the largest allowed step until
    it has caught up (no jumps, no lasting drift). In place on ``out`` (T, 45, 3) float64.
    """
    lim = vmax  # the library's own frames never trip it; float32 rounding later is ~1e-5 cm
    diff = np.diff(out, axis=0)
    step = np.sqrt(np.einsum("tjk,tjk->tj", diff, diff))
    bad = np.nonzero((step > lim * (1.0 + 1e-6)).any(axis=1))[0]
    if len(bad) == 0:
        return out
    target = out.copy()
    t = int(bad[0]) + 1
    T = len(out)
    while t < T:
        d = target[t] - out[t - 1]
        n = np.linalg.norm(d, axis=-1)
        scale = np.minimum(1.0, lim / np.maximum(n, 1e-12))
        out[t] = out[t - 1] + d * scale[:, None]
        if (scale >= 1.0).all():                               # caught up: jump to the next problem
            later = bad[bad >= t]
            if len(later) == 0:
                break
            t = int(later[0]) + 1
            # frames in between are the target's own (out == target there already)
            continue
        t += 1
    return out


def _cut_runs(lib: _Library, starts: np.ndarray, lengths: np.ndarray) -> list[tuple[int, int]]:
    """Merge consecutive decisions that continue each other inside one clip into runs ``(start, length)``."""
    runs: list[list[int]] = []
    for s, n in zip(starts.tolist(), lengths.tolist()):
        if runs and runs[-1][0] + runs[-1][1] == s and lib.clip[s] == lib.clip[runs[-1][0]]:
            runs[-1][1] += n
        else:
            runs.append([s, n])
    return [(a, b) for a, b in runs]


def _valid_starts(lib: _Library, play: int) -> np.ndarray:
    """Frames a decision may start at: ``play`` frames fit before the clip's end."""
    ok = np.arange(lib.n) + play <= lib.end
    if not ok.any():
        raise LibraryError(f"every clip of the motion library is shorter than {play} frames "
                           f"({play / FPS:g} s), too short to play")
    return ok


# --------------------------------------------------------------------------- pauses and activity

def rest_frames(voice: np.ndarray, pause_seconds: float) -> np.ndarray:
    """``(T,)`` bool, the frames the character rests in: inside every pause (run of non-speech
    frames of ``voice`` ``(T,)`` bool, 20 fps) of at least ``pause_seconds``, from
    ``RETRACT_S`` after the voice stops to ``PREPARE_S`` before it starts (a pause at the start
    or end of the audio rests from its edge)."""
    voice = np.asarray(voice, bool)
    T = len(voice)
    out = np.zeros(T, bool)
    retract, prepare = int(round(RETRACT_S * FPS)), int(round(PREPARE_S * FPS))
    for a, b in vad.pauses(voice, pause_seconds):
        lo = a if a == 0 else a + retract
        hi = b if b == T else b - prepare
        if hi > lo:
            out[lo:hi] = True
    return out


def _window_speed(speed: np.ndarray, first: np.ndarray, last: np.ndarray, window: int) -> np.ndarray:
    """Mean of ``speed`` (N,) over frames ``first .. first + window - 1`` (held at ``last``)."""
    idx = np.minimum(first[:, None] + np.arange(window)[None, :], last[:, None])
    return speed[idx].mean(axis=1)


class _Activity:
    """The activity cost and the rest/speech split of every decision.

    lib_log: (N,) log window speed of every library frame; target (S,) the log window speed
    each decision asks for (the prediction's speed envelope mapped onto the library's, in
    standard deviations); scale: 1 / the library's standard deviation; rest (S,) bool, the
    decisions inside a rest; idle (N,) bool, the library's idle frames.
    """

    def __init__(self, lib: _Library, query: np.ndarray, rest: np.ndarray, opts: MatchOptions,
                 avoid: np.ndarray | None = None):
        T, hop, w = len(query), opts.hop, opts.window
        self.hop = hop
        self.avoid = avoid  # (K, S) library frames other characters play at each decision
        dec = np.arange(0, T, hop)
        self.rest = rest[np.minimum(dec + hop // 2, T - 1)] if rest.any() else np.zeros(len(dec), bool)
        self.idle = lib.idle
        self.has_idle = bool(lib.idle.any())
        self.weight = float(opts.activity_weight)
        lib_speed = _window_speed(lib.speed.astype(np.float64), np.arange(lib.n), lib.end - 1, w)
        moving = ~lib.idle if (~lib.idle).any() else np.ones(lib.n, bool)
        eps_l = 0.05 * float(np.median(lib_speed[moving])) + 1e-6
        self.lib_log = np.log(lib_speed + eps_l)
        mu_l, sd_l = float(self.lib_log[moving].mean()), float(self.lib_log[moving].std()) + 1e-6
        v = metrics.wrist_speed(query) if T > 1 else np.zeros(0)  # (T-1,): frame 0 takes frame 1's
        v = np.concatenate([v[:1], v]) if len(v) else np.zeros(T)
        q_speed = _window_speed(v, dec, np.full(len(dec), T - 1), w)
        speaking = ~self.rest if (~self.rest).any() else np.ones(len(dec), bool)
        eps_q = 0.05 * float(np.median(q_speed[speaking])) + 1e-9
        q_log = np.log(q_speed + eps_q)
        mu_q, sd_q = float(q_log[speaking].mean()), float(q_log[speaking].std())
        z = (q_log - mu_q) / sd_q if sd_q > 1e-6 else np.zeros(len(dec))
        self.target = mu_l + sd_l * np.clip(z, -2.5, 2.5)
        self.scale = 1.0 / sd_l
        if not self.has_idle:  # no idle clips: rest is the library's calmest motion
            self.target[self.rest] = float(np.percentile(self.lib_log[moving], 2.0))

    def cost(self, s0: int, s1: int, idx: np.ndarray, continuing: bool = False) -> np.ndarray:
        """Extra cost of library frames ``idx`` ((C,) or (s1-s0, C)) for decisions [s0, s1)."""
        tgt = self.target[s0:s1]
        rest = self.rest[s0:s1]
        idx2 = idx if idx.ndim == 2 else idx[None, :]
        z = (self.lib_log[idx2] - tgt[:, None]) * self.scale
        w = self.weight * (CONTINUE_ACTIVITY if continuing else 1.0)
        weight = np.where(rest, 4.0 * w if not self.has_idle else 0.0, w)
        out = weight[:, None] * z * z
        if self.has_idle:
            out += _MODE_COST * (self.idle[idx2] != rest[:, None])
        if self.avoid is not None:  # never the same capture as another character, in sync
            for path in self.avoid:
                out += AVOID_COST * (np.abs(idx2 - path[s0:s1, None]) < self.hop)
        return out if idx.ndim == 2 else out[0]


# --------------------------------------------------------------------------- the search

class _Search:
    """Beam search over pruned candidates, one block of decisions at a time (see module doc)."""

    def __init__(self, lib: _Library, query_win: np.ndarray, lib_win: np.ndarray, lib_frames: np.ndarray,
                 n_frames: int, opts: MatchOptions, activity: _Activity | None = None):
        self.lib, self.opts = lib, opts
        self.activity = activity
        self.q, self.L = query_win, lib_win
        self.F = np.ascontiguousarray(lib_frames / np.sqrt(lib_frames.shape[1]), dtype=np.float32)
        self.F_sq = np.einsum("nd,nd->n", self.F, self.F)
        self._shifted = (np.arange(lib.n) + (opts.hop - 1)).astype(np.int32)      # for the reuse test
        self._arange = np.arange(opts.candidates + opts.beam)
        self._mark = np.zeros(lib.n, bool)
        self.T = n_frames
        self.hop = opts.hop
        self.S = -(-n_frames // opts.hop)                       # decisions
        self.play = min(opts.hop, n_frames)
        self.valid = _valid_starts(lib, self.play)
        n = lib.n
        nxt = np.arange(n) + self.hop
        inside = nxt < n
        self.cont_ok = np.zeros(n, bool)
        self.cont_ok[inside] = self.valid[nxt[inside]] & (lib.clip[nxt[inside]] == lib.clip[np.arange(n)[inside]])
        # the frame a cut leaves from: the one that would have been played next (held at the clip's end)
        self.leave = np.minimum(np.arange(n) + self.hop, lib.end - 1)
        self.F_leave, self.F_sq_leave = self.F[self.leave], self.F_sq[self.leave]   # per state, gathered once
        self.L_sq = np.einsum("nd,nd->n", self.L, self.L)
        # cut targets: every valid start, or every few for a large library (frames 0.05 s apart
        # are near duplicates); continuations are always exact
        cols = np.nonzero(self.valid)[0]
        self.cols = cols[::max(1, -(-len(cols) // CUT_TARGETS))]
        self.L_cols = np.ascontiguousarray(self.L[self.cols])
        self.L_cols_sq = self.L_sq[self.cols]
        self.k = int(min(opts.candidates, len(self.cols)))
        self.k2 = int(min(2 * self.k, len(self.cols)))
        self.memory = max(1, int(round(opts.reuse_seconds * FPS / self.hop)))
        self.cut = opts.cut_cost
        self.next_step = 0
        self.frames = np.empty((self.S, 0), np.int64)
        self._frames: list[np.ndarray] = []
        self._back: list[np.ndarray] = []
        self.cost = np.zeros(0)
        self.hist = np.zeros((0, self.memory), np.int32)
        self.state = np.zeros(0, np.int64)

    @property
    def done(self) -> bool:
        return self.next_step >= self.S

    def _candidates(self, s0: int, s1: int):
        """Top-K library windows by (jittered) match cost for decisions [s0, s1): indices, costs."""
        q = self.q[s0:s1]
        d = q @ self.L_cols.T                                    # (block, cut targets), in place from here
        d *= -2.0
        d += self.L_cols_sq[None, :]                             # |q|^2 is added to the chosen few only
        if self.activity is not None:
            d += self.activity.cost(s0, s1, np.broadcast_to(self.cols, (s1 - s0, len(self.cols))))
        if self.k2 < d.shape[1]:
            idx = np.argpartition(d, self.k2 - 1, axis=1)[:, :self.k2]
        else:
            idx = np.broadcast_to(np.arange(d.shape[1]), d.shape).copy()
        idx.sort(axis=1)
        cost = np.take_along_axis(d, idx, axis=1) + np.einsum("sd,sd->s", q, q)[:, None]
        idx = self.cols[idx]
        block = s0 // _BLOCK
        rng = np.random.default_rng([int(self.opts.seed), block])
        cost = cost + self.opts.jitter * rng.standard_normal(cost.shape)
        keep = np.argsort(cost, axis=1, kind="stable")[:, :self.k]
        return np.take_along_axis(idx, keep, axis=1), np.maximum(np.take_along_axis(cost, keep, axis=1), 0.0)

    def run_block(self) -> None:
        """Decisions [next_step, next_step + _BLOCK)."""
        s0 = self.next_step
        s1 = min(self.S, s0 + _BLOCK)
        cand_idx, cand_cost = self._candidates(s0, s1)
        o = self.opts
        for s in range(s0, s1):
            idx, mc = cand_idx[s - s0], cand_cost[s - s0]
            if s == 0:
                order = np.argsort(mc, kind="stable")[:o.beam]
                self.state = idx[order]
                self.cost = mc[order].astype(np.float64)
                self.hist = np.full((len(self.state), self.memory), -10**9, np.int32)
                self.hist[:, 0] = self.state
                self._frames.append(self.state.copy())
                self._back.append(np.zeros(len(self.state), np.int64))
                continue
            # continuations of the kept states join the candidates with their exact match cost
            # (a top-K entry equal to a continuation is dropped: the states stay distinct)
            st = self.state
            ok = self.cont_ok[st]
            cont = st[ok] + self.hop
            mark = self._mark
            mark[cont] = True
            keep = ~mark[idx]
            mark[cont] = False
            qs = self.q[s]
            cd = np.maximum(self.L_sq[cont] - 2.0 * (self.L[cont] @ qs) + qs @ qs, 0.0)
            if self.activity is not None:
                cd = cd + self.activity.cost(s, s + 1, cont, continuing=True)
            idx = np.concatenate([idx[keep], cont])
            mc = np.concatenate([mc[keep], cd])
            first_cont = len(idx) - len(cont)
            # transition cost: the frame a cut leaves vs the frame it enters (pose + velocity)
            tr = self.F_sq_leave[st][:, None] + self.F_sq[idx][None, :] - 2.0 * (self.F_leave[st] @ self.F[idx].T)
            np.maximum(tr, 0.0, out=tr)
            tr *= o.transition_weight
            tr += self.cut
            rows = np.nonzero(ok)[0]
            cols = first_cont + np.arange(len(cont))
            tr[rows, cols] = 0.0                                  # continuing a clip costs nothing
            tr += self.cost[:, None]                              # (B, C) path cost so far + this step
            best = np.argmin(tr, axis=0)                          # best predecessor per candidate
            new_cost = tr[best, self._arange[:len(idx)]] + mc
            if o.reuse_cost > 0:
                # reuse along the chosen predecessor's path: |c - h| < hop for a recent start h,
                # as one unsigned comparison, (c + hop - 1 - h) as uint32 < 2·hop - 1
                d = (self._shifted[idx][:, None] - self.hist[best]).view(np.uint32)
                near = np.logical_or.reduce(d < 2 * self.hop - 1, axis=1)
                near[cols[best[cols] == rows]] = False            # a continuation replays nothing
                new_cost += o.reuse_cost * near
            order = np.argsort(new_cost, kind="stable")[:o.beam]
            self.state = idx[order]
            self.cost = new_cost[order]
            self.hist = self.hist[best[order]]                    # a ring buffer of recent starts
            self.hist[:, s % self.memory] = self.state
            self._frames.append(self.state)
            self._back.append(best[order])
        self.next_step = s1

    def path(self) -> np.ndarray:
        """The best path's library start frame per decision ``(S,)``."""
        b = int(np.argmin(self.cost))
        out = np.empty(self.S, np.int64)
        for s in range(self.S - 1, -1, -1):
            out[s] = self._frames[s][b]
            b = int(self._back[s][b])
        return out


# --------------------------------------------------------------------------- generation objects

class _ModelGeneration:
    """The 'model' style: :class:`runtime.Generation` plus the pose amplitude scales around."""

    def __init__(self, model: runtime.GestureModel, speech: np.ndarray, *, chunk_frames: int):
        self._job = runtime.Generation(model, speech, chunk_frames=chunk_frames)
        self.mean_pose = model.motion_norm.mean.reshape(N_JOINTS, 3).astype(np.float32)
        self.style = "model"

    def step(self) -> bool:
        return self._job.step()

    def __getattr__(self, name):  # progress, done, total_steps, steps_done, result, n_frames
        return getattr(self._job, name)


class MatchedGeneration:
    """The 'matched' style, step by step: model chunks, then the features, the search blocks and
    the blend. Same interface as :class:`runtime.Generation`; :attr:`mean_pose` is the library's."""

    def __init__(self, model: runtime.GestureModel, speech: np.ndarray, library, options: MatchOptions,
                 *, chunk_frames: int = 2048, voice: np.ndarray | None = None,
                 mfcc: np.ndarray | None = None, avoid=None):
        self.options = options.checked()
        if isinstance(chunk_frames, bool) or not isinstance(chunk_frames, (int, np.integer)) or chunk_frames < 1:
            raise GestureError(f"chunk_frames must be a whole number >= 1, got {chunk_frames!r}")
        self._lib = _check_library(library)
        self.model = model
        self._job = runtime.Generation(model, speech, chunk_frames=chunk_frames)  # checks the speech
        self.speech = self._job.speech
        self.n_frames = self._job.n_frames
        self.voice = _check_voice(voice, self.n_frames)
        self.rest = rest_frames(self.voice, self.options.pause_seconds) if self.options.rest \
            else np.zeros(self.n_frames, bool)
        self.chunk_frames = int(chunk_frames)
        self.mfcc = None
        if self.options.speech_weight > 0:
            if self._lib.speech is None:
                raise GestureError("speech_weight needs a library with its speech "
                                   "(library build --speech, sources with their audio beside them)")
            m = None if mfcc is None else np.asarray(mfcc, dtype=np.float32)
            if m is None or m.ndim != 2 or m.shape[1] != 39 or abs(len(m) - self.n_frames) > 4:
                raise GestureError(f"speech_weight needs the input's MFCC ({self.n_frames}, 39) "
                                   f"(features.mfcc of the same audio), got {None if m is None else m.shape}")
            if len(m) < self.n_frames:
                m = np.concatenate([m, np.repeat(m[-1:], self.n_frames - len(m), axis=0)])
            self.mfcc = features.Standardiser.fit(m[:self.n_frames]).apply(m[:self.n_frames])
        self.mean_pose = self._lib.mean_pose
        self.style = "matched"
        _valid_starts(self._lib, min(self.options.hop, self.n_frames))  # fail before any work
        if self.options.query != "motion":
            if model.system != "d-dcccae" or "motion_encoder" not in model.meta.get("networks", {}):
                raise GestureError(f"query {self.options.query!r} needs a d-dcccae model with a motion "
                                   f"encoder g; {model.path} has none (use query='motion')")
        n_dec = -(-self.n_frames // self.options.hop)
        self._blocks_per_step = max(1, (self.chunk_frames // self.options.hop) // _BLOCK)
        n_search = -(-(-(-n_dec // _BLOCK)) // self._blocks_per_step)
        self.total_steps = self._job.total_steps + 1 + n_search + 1
        self.steps_done = 0
        self.result: np.ndarray | None = None
        self.query_positions: np.ndarray | None = None  # the model's output, kept for inspection
        self.path: np.ndarray | None = None              # library start frame per decision
        self._search: _Search | None = None
        self.avoid = None
        self.set_avoid(avoid)

    @property
    def progress(self) -> float:
        return self.steps_done / self.total_steps

    @property
    def done(self) -> bool:
        return self.result is not None

    def set_avoid(self, paths) -> None:
        """Other characters' ``path`` (library start frame per decision, same length) to keep
        away from (``make_generation(avoid=)``); before the search starts. None or [] clears it."""
        if self._search is not None or self.path is not None:
            raise GestureError("avoid must be set before the search starts")
        if paths is None or len(paths) == 0:
            self.avoid = None
            return
        n_dec = -(-self.n_frames // self.options.hop)
        arrays = [np.asarray(p, dtype=np.int64).reshape(-1) for p in paths]
        if any(len(p) != n_dec for p in arrays):
            raise GestureError(f"avoid: each path must have {n_dec} decisions (another character's "
                               f"MatchedGeneration.path of the same length), got {[len(p) for p in arrays]}")
        self.avoid = np.stack(arrays)

    def step(self) -> bool:
        """Run one step; True once :attr:`result` is ready."""
        if self.result is not None:
            return True
        if not self._job.done:
            self._job.step()
        elif self._search is None:
            self._prepare()
        elif not self._search.done:
            for _ in range(self._blocks_per_step):
                if self._search.done:
                    break
                self._search.run_block()
        else:
            self._finish()
        self.steps_done = min(self.steps_done + 1, self.total_steps)
        return self.result is not None

    def _prepare(self) -> None:
        o, lib = self.options, self._lib
        self.query_positions = self._job.result
        T = self.n_frames
        lib_starts = np.concatenate([np.unique(lib.start), [lib.n]])
        offsets = _offsets(o.window)
        dec = np.arange(0, T, o.hop)
        parts_q, parts_l, frames_l = [], [], None
        gestures = ~lib.idle  # the standardisation describes gestures, not rests
        if o.query in ("motion", "both"):
            fq = _motion_frames(self.query_positions, np.array([0, T]), lib, fit=~self.rest)
            fl = _motion_frames(lib.positions, lib_starts, lib, fit=gestures)
            wq = (1.0 - o.embedding_weight if o.query == "both" else 1.0) * (1.0 - o.speech_weight)
            parts_q.append(np.sqrt(wq) * _windows(fq, dec, np.full(len(dec), T - 1), offsets))
            parts_l.append(np.sqrt(wq) * _windows(fl, np.arange(lib.n), lib.end - 1, offsets))
            frames_l = fl
        if o.query in ("embedding", "both"):
            eq = _predicted_embedding(self.model, self.speech, self.chunk_frames)
            el = _embedding_frames(self.model, lib)
            we = (o.embedding_weight if o.query == "both" else 1.0) * (1.0 - o.speech_weight)
            parts_q.append(np.sqrt(we) * _windows(eq, dec, np.full(len(dec), T - 1), offsets))
            parts_l.append(np.sqrt(we) * _windows(el, np.arange(lib.n), lib.end - 1, offsets))
        if o.speech_weight > 0:  # the input's speech against the library's own
            ws = np.sqrt(o.speech_weight)
            parts_q.append(ws * _windows(self.mfcc, dec, np.full(len(dec), T - 1), offsets))
            parts_l.append(ws * _windows(lib.speech, np.arange(lib.n), lib.end - 1, offsets))
        if frames_l is None:  # the transition cost always compares poses and velocities
            frames_l = _motion_frames(lib.positions, lib_starts, lib, fit=gestures)
        q = np.ascontiguousarray(np.concatenate(parts_q, axis=1), dtype=np.float32)
        L = np.ascontiguousarray(np.concatenate(parts_l, axis=1), dtype=np.float32)
        if o.shape > 0:
            for w in (q, L):
                w /= np.maximum(np.sqrt(np.einsum("nd,nd->n", w, w)), 1e-6)[:, None] ** o.shape
        # the activity object also keeps idle clips out of speech, so it exists whenever the
        # library has idle clips, even with rest off or no activity cost
        activity = _Activity(lib, self.query_positions, self.rest, o, self.avoid) \
            if (o.activity_weight > 0 or self.rest.any() or lib.idle.any() or self.avoid is not None) else None
        self._search = _Search(lib, q, L, frames_l, T, o, activity)

    def _finish(self) -> None:
        o = self.options
        path = self._search.path()
        lengths = np.minimum(o.hop, self.n_frames - np.arange(len(path)) * o.hop)
        self.path = path
        self.result = _render(self._lib, _cut_runs(self._lib, path, lengths), self.n_frames, o.blend_halflife)
        self._search = None


def _load_library(library):
    if library is None or (isinstance(library, str) and library == ""):
        from . import library as library_module  # the bundled library
        return library_module.load()
    if isinstance(library, (str, bytes)) or hasattr(library, "__fspath__"):
        from . import library as library_module
        return library_module.load(library)
    return library


def _check_voice(voice, n_frames: int) -> np.ndarray:
    """The voice activity as ``(n_frames,)`` bool (None: speech throughout)."""
    if voice is None:
        return np.ones(n_frames, bool)
    v = np.asarray(voice)
    if v.ndim != 1 or v.dtype != np.bool_:
        raise GestureError(f"voice must be a (T,) bool array (vad.voice_activity(...).speech), got {v.shape} {v.dtype}")
    if abs(len(v) - n_frames) > 4:  # speech rows and motion frames of one file differ by < 4
        raise GestureError(f"voice has {len(v)} frames, the speech features {n_frames}: not the same audio")
    return vad.fit_frames(v, n_frames)


def make_generation(model: runtime.GestureModel, speech: np.ndarray, *, style: str = DEFAULT_STYLE,
                    library=None, options: MatchOptions = MatchOptions(), chunk_frames: int = 2048,
                    voice: np.ndarray | None = None, mfcc: np.ndarray | None = None, avoid=None):
    """A step-wise generation for speech features ``(T, Dx)`` (``model.speech_features``), T >= 1.

    style: "matched" (motion matching on the model's prediction; default) or "model" (the
    model's output as it is). library: a MotionLibrary, a path to a library ``.npz``, or
    None / "" for the bundled one (ignored for "model"). voice: ``(T,)`` bool, somebody
    speaks (``vad.voice_activity(samples, sr).speech`` of the same audio; None: speech
    throughout, so the character never rests). mfcc: ``(T, 39)`` ``features.mfcc`` of the same
    audio, needed when ``options.speech_weight`` > 0. avoid: the ``path`` of other characters'
    matched generations of the same length and library (a scene): library frames they play at
    a decision cost ``AVOID_COST`` there, so two characters never play the same capture in
    sync. The returned object has the
    :class:`runtime.Generation` interface (``step() -> bool``, ``progress``, ``done``,
    ``total_steps``, ``steps_done``, ``result`` ``(T, 45, 3)`` float32) and ``mean_pose``
    ``(45, 3)``: the pose :func:`apply_amplitude` scales around. Bad options, speech or
    library raise GestureError subclasses before any work.
    """
    if style not in STYLES:
        raise GestureError(f"unknown style {style!r}: choose {' or '.join(STYLES)}")
    if not isinstance(options, MatchOptions):
        raise GestureError(f"options must be MatchOptions, got {type(options).__name__}")
    options.checked()
    if style == "model":
        return _ModelGeneration(model, speech, chunk_frames=chunk_frames)
    return MatchedGeneration(model, speech, _load_library(library), options, chunk_frames=chunk_frames,
                             voice=voice, mfcc=mfcc, avoid=avoid)


def run(job, *, progress: Callable[[float], None] | None = None,
        cancel: Callable[[], bool] | None = None) -> np.ndarray:
    """Step a generation to its end; progress(fraction) after each step, cancel() before each
    (True raises :class:`runtime.GenerationCancelled`). Returns ``job.result``."""
    while True:
        if cancel is not None and cancel():
            raise runtime.GenerationCancelled(f"cancelled after {job.steps_done} of {job.total_steps} steps")
        finished = job.step()
        if progress is not None:
            progress(job.progress)
        if finished:
            return job.result


def generate(model: runtime.GestureModel, samples: np.ndarray, sr: int, *, style: str = DEFAULT_STYLE,
             library=None, options: MatchOptions = MatchOptions(), chunk_frames: int = 2048,
             progress: Callable[[float], None] | None = None,
             cancel: Callable[[], bool] | None = None) -> np.ndarray:
    """Mono audio ``(n,)`` float32 at ``sr`` Hz -> positions ``(T, 45, 3)`` float32 at 20 fps
    (the voice activity of the same audio decides the pauses, ``vad.voice_activity``)."""
    speech = model.speech_features(samples, sr)
    voice = vad.voice_activity(samples, sr).speech if style == "matched" else None
    mfcc = features.mfcc(samples, sr) if style == "matched" and options.speech_weight > 0 else None
    job = make_generation(model, speech, style=style, library=library,
                          options=options, chunk_frames=chunk_frames, voice=voice, mfcc=mfcc)
    return run(job, progress=progress, cancel=cancel)


def apply_amplitude(positions: np.ndarray, mean_pose: np.ndarray, amplitude: float) -> np.ndarray:
    """The one amplitude rule: ``mean_pose + amplitude · (positions − mean_pose)``.

    positions ``(T, 45, 3)``, mean_pose ``(45, 3)`` (``job.mean_pose``); amplitude >= 0
    (1 = as generated). Returns float32, a new array.
    """
    a = amplitude
    if isinstance(a, bool) or not isinstance(a, (int, float)) or not (math.isfinite(a) and a >= 0):
        raise GestureError(f"amplitude must be a number >= 0, got {a!r}")
    pos = np.asarray(positions, dtype=np.float32)
    mean = np.asarray(mean_pose, dtype=np.float32).reshape(1, N_JOINTS, 3)
    if a == 1.0:
        return pos.copy()
    return (mean + np.float32(a) * (pos - mean)).astype(np.float32)


# --------------------------------------------------------------------------- evaluation controls

#: Frames per window of the random-selection control: the matched default's mean run length
#: on the BEAT validation part (docs/matching.md), so both controls cut about as often.
RANDOM_SEGMENT = 30


def _check_n(n_frames) -> int:
    if isinstance(n_frames, bool) or not isinstance(n_frames, (int, np.integer)) or not 1 <= n_frames <= 10**8:
        raise GestureError(f"n_frames must be a whole number from 1 to 10**8, got {n_frames!r}")
    return int(n_frames)


def random_selection(library, n_frames: int, *, seed: int, segment_frames: int = RANDOM_SEGMENT,
                     halflife: float = MatchOptions.blend_halflife) -> np.ndarray:
    """Evaluation control: library windows of ``segment_frames`` chosen uniformly at random
    (seeded) from its gesturing clips (not the idle ones), played with the matched style's
    blending. ``(n_frames, 45, 3)`` float32."""
    n = _check_n(n_frames)
    replace(MatchOptions(), seed=seed).checked()
    lib = _check_library(_load_library(library))
    seg = max(1, min(int(segment_frames), n))
    valid = _valid_starts(lib, seg)
    if (valid & ~lib.idle).any():  # the controls gesture: idle clips are for rests
        valid &= ~lib.idle
    starts = np.nonzero(valid)[0]
    rng = np.random.default_rng([int(seed), 1])
    k = -(-n // seg)
    picks = starts[rng.integers(0, len(starts), k)]
    lengths = np.minimum(seg, n - np.arange(k) * seg)
    return _render(lib, _cut_runs(lib, picks, lengths), n, halflife)


def library_loop(library, n_frames: int, *, halflife: float = MatchOptions.blend_halflife) -> np.ndarray:
    """Evaluation control: the library's gesturing clips (not the idle ones) played in order from
    its first frame, clip after clip, looping, with the matched style's blending at every clip
    change. ``(n_frames, 45, 3)``."""
    n = _check_n(n_frames)
    lib = _check_library(_load_library(library))
    bounds = np.concatenate([np.unique(lib.start), [lib.n]])
    clips = [(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:]) if not lib.idle[a]] or \
        [(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:])]  # the controls gesture: no idle clips
    runs, t, c = [], 0, 0
    n_clips = len(clips)
    while t < n:
        a, b = clips[c % n_clips]
        length = min(b - a, n - t)
        runs.append((a, length))
        t += length
        c += 1
    return _render(lib, runs, n, halflife)
