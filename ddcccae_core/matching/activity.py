"""Pauses and activity: where the character rests (long pauses, silence) and how busy its
gestures are while the voice is active (``docs/matching.md``, "Pauses and activity").

Voice activity is ``(T,)`` bool at 20 fps; speeds cm per frame.
"""

from __future__ import annotations

import numpy as np

from ..motion.skeleton import wrist_speed
from ..speech import vad
from .options import _MODE_COST, AVOID_COST, CONTINUE_ACTIVITY, FPS, PREPARE_S, RETRACT_S, MatchOptions
from .query import _Library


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
        v = wrist_speed(query) if T > 1 else np.zeros(0)  # (T-1,): frame 0 takes frame 1's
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
