"""Playing library runs with seamless blends: inertialisation with critically damped springs,
and the speed limiter that keeps every joint at or below the library's own maximum.

Positions are model space ``(T, 45, 3)`` float32 cm at 20 fps; half-lives in seconds.
"""

from __future__ import annotations

import math

import numpy as np

from ..common.errors import LibraryError
from ..motion.skeleton import N_JOINTS
from .options import FPS, REST_HALFLIFE
from .query import _Library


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
