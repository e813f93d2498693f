"""The library side and the query side of a search, as features: positions and velocities
of the arms and head (``FEATURE_JOINTS``) or the model's motion embedding, each side
standardised with its own statistics.

Inputs are model space ``(T, 45, 3)`` float32 cm at 20 fps; outputs ``(T, D)`` float32.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..common.errors import GestureError, LibraryError
from ..model import runtime
from ..motion.skeleton import JOINT_INDEX, N_JOINTS
from ..speech import features
from .options import FEATURE_JOINTS, REQUIRED_JOINTS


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
