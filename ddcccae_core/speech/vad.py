"""Voice activity from the audio itself: when somebody speaks, and how loudly (numpy only).

Runs inside Blender (numpy and the standard library). One row per 50 ms, the rows of the
speech features (``features.n_frames``): row ``t`` is the 100 ms frame starting at ``t/20`` s
(centred at ``t/20 + 0.05`` s), so row ``t`` pairs with motion frame ``t`` as the model's
speech rows do (``docs/features.md``, "Pairing with motion").

Per frame: the level (dB of the mean square, DC removed) and the spectral flatness
(geometric over arithmetic mean of the power spectrum, 100 Hz - 4 kHz; near 0 for voiced
speech, near 1 for white noise). The file's noise floor is a low percentile of the levels,
its speech level a high one; a frame enters speech above a threshold between the two and
leaves it below a lower one (hysteresis), so the decision does not depend on the recording
level, and a noise floor raises both thresholds with it. Then short gaps are bridged (a
stop consonant, a breath inside a phrase) and short bursts removed (a click, a lip smack, a
breath between phrases: short, noise-like). ``docs/features.md``, "Voice activity", has the
method and its measured accuracy against word timings.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import features
from .audio import resample
from ..common.errors import FeatureError

FPS = features.FPS
VAD_SR = 16000                 # analysis rate (speech energy lies below 4 kHz)
FRAME_S, HOP_S = 0.1, 0.05     # the speech features' framing
FLOOR_PERCENTILE = 5.0         # of the frame levels: the noise floor
LEVEL_PERCENTILE = 95.0        # the speech level (the pause definition uses it too)
ENTER, LEAVE = 0.6, 0.3        # thresholds, as fractions of the floor-to-speech span in dB
MAX_BELOW_SPEECH_DB = 30.0     # ... never more than this below the speech level (clean audio)
MIN_SPAN_DB = 8.0              # a smaller span: no pause can be told from speech
SILENT_DB = -60.0              # a file whose speech level is below this is silence throughout
BRIDGE_S = 0.2                 # gaps up to this long inside speech are speech
MIN_BURST_S = 0.1              # speech shorter than this is dropped ...
NOISY_BURST_S = 0.4            # ... and so is a burst up to this long that sounds like noise:
VOICED_FLATNESS = 0.1         # below the enter threshold only voiced-like frames stay speech:
                              # flatness under this, or under half the noise floor's
NOISY_FLATNESS = 0.35          # median flatness above this (breath, rustle; voiced speech ~0.05)
_TINY = 1e-12


@dataclass(frozen=True)
class VoiceActivity:
    """The voice activity of one file, one row per 50 ms (20 fps).

    speech: ``(T,)`` bool, somebody speaks. level: ``(T,)`` float32 in 0..1, the frame's
    level between the file's noise floor (0) and its speech level (1), in dB, clipped.
    level_db: ``(T,)`` float32 dB re full scale. flatness: ``(T,)`` float32 in 0..1.
    floor_db, speech_db: the file's noise floor and speech level (dB re full scale).
    """

    speech: np.ndarray
    level: np.ndarray
    level_db: np.ndarray
    flatness: np.ndarray
    floor_db: float
    speech_db: float

    @property
    def n_frames(self) -> int:
        return int(len(self.speech))


def runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """The runs of True in a ``(T,)`` bool array as ``(start, end)`` frame pairs, end exclusive."""
    m = np.concatenate([[False], np.asarray(mask, bool), [False]])
    edges = np.flatnonzero(m[1:] != m[:-1])
    return [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2])]


def pauses(speech: np.ndarray, min_seconds: float = 0.0) -> list[tuple[int, int]]:
    """The pauses (runs of non-speech frames) at least ``min_seconds`` long, ``(start, end)``
    frames at 20 fps, end exclusive; the silence before the first word and after the last counts."""
    n = max(1, int(round(min_seconds * FPS)))
    return [(a, b) for a, b in runs(~np.asarray(speech, bool)) if b - a >= n]


def _frame_measures(x: np.ndarray, sr: int, n_rows: int) -> tuple[np.ndarray, np.ndarray]:
    """Level (dB re full scale) and spectral flatness of ``n_rows`` 100 ms frames."""
    if sr != VAD_SR:
        x = resample(x, sr, VAD_SR)
    length, hop = int(FRAME_S * VAD_SR), int(HOP_S * VAD_SR)
    need = (n_rows - 1) * hop + length
    if len(x) < need:  # resampling may round a file's length down by a sample
        x = np.concatenate([x, np.zeros(need - len(x), np.float32)])
    frames = np.lib.stride_tricks.sliding_window_view(x, length)[::hop][:n_rows]
    nfft = 2048
    lo, hi = int(100 * nfft / VAD_SR), int(4000 * nfft / VAD_SR)
    window = np.hanning(length).astype(np.float32)
    level = np.empty(n_rows, np.float64)
    flat = np.empty(n_rows, np.float64)
    for a in range(0, n_rows, 256):  # bounded working set for hour-long audio
        f = frames[a:a + 256].astype(np.float64)
        f = f - f.mean(axis=1, keepdims=True)
        level[a:a + 256] = 10.0 * np.log10(np.einsum("ij,ij->i", f, f) / length + _TINY)
        p = np.abs(np.fft.rfft(f * window, n=nfft, axis=1)[:, lo:hi]) ** 2 + _TINY
        flat[a:a + 256] = np.exp(np.log(p).mean(axis=1)) / p.mean(axis=1)
    return level, flat


def _hysteresis(level: np.ndarray, voiced: np.ndarray, enter: float, leave: float) -> np.ndarray:
    """In speech from a frame above ``enter`` until the level falls below ``leave``, both ways
    in time, where frames under ``enter`` must sound voiced (``voiced``, flatter spectra are
    breaths and room noise): a word's soft start and end belong to it, a breath beside it not."""
    above = (level > leave) & (voiced | (level > enter))
    out = np.zeros(len(level), bool)
    for a, b in runs(above):
        if (level[a:b] > enter).any():
            out[a:b] = True
    return out


def voice_activity(samples, sr: int) -> VoiceActivity:
    """Voice activity of mono audio ``(n,)`` float32 at ``sr`` Hz, one row per speech-feature
    row (``features.n_frames(n, sr)`` rows, at least one 100 ms frame of audio).

    Raises :class:`AudioError`/:class:`FeatureError` as the speech features do (empty,
    non-finite, multi-channel, shorter than 100 ms).
    """
    x = features._speech_input(samples, sr, "voice activity")
    n_rows = features.n_frames(len(x), sr)
    level, flat = _frame_measures(x, int(sr), n_rows)
    floor = float(np.percentile(level, FLOOR_PERCENTILE))
    top = float(np.percentile(level, LEVEL_PERCENTILE))
    span = top - floor
    if top < SILENT_DB:
        speech = np.zeros(n_rows, bool)
    elif span < MIN_SPAN_DB:
        # no quieter stretch to call a pause: one voice throughout, or noise throughout
        speech = np.full(n_rows, float(np.median(flat)) < NOISY_FLATNESS)
    else:
        enter = max(floor + ENTER * span, top - MAX_BELOW_SPEECH_DB)
        leave = max(floor + LEAVE * span, top - MAX_BELOW_SPEECH_DB - 5.0)
        quiet = level < floor + 0.2 * span
        noise_flatness = float(np.median(flat[quiet])) if quiet.any() else 1.0
        voiced = flat < max(VOICED_FLATNESS, 0.5 * noise_flatness)
        speech = _hysteresis(level, voiced, enter, leave)
        speech = _smooth(speech, flat)
    rel = np.clip((level - floor) / max(span, MIN_SPAN_DB), 0.0, 1.0)
    return VoiceActivity(speech=speech, level=rel.astype(np.float32), level_db=level.astype(np.float32),
                         flatness=flat.astype(np.float32), floor_db=floor, speech_db=top)


def _smooth(speech: np.ndarray, flat: np.ndarray) -> np.ndarray:
    """Bridge short gaps, then drop short or noise-like bursts."""
    out = speech.copy()
    bridge = int(round(BRIDGE_S * FPS))
    for a, b in runs(~out):
        if a > 0 and b < len(out) and b - a <= bridge:
            out[a:b] = True
    for a, b in runs(out):
        n = b - a
        if n < MIN_BURST_S * FPS or (n <= NOISY_BURST_S * FPS and float(np.median(flat[a:b])) > NOISY_FLATNESS):
            out[a:b] = False
    return out


def fit_frames(speech: np.ndarray, n_frames: int) -> np.ndarray:
    """A ``(T,)`` bool speech mask fitted to ``n_frames`` motion frames: cut, or its last row
    repeated (speech rows and the motion of one file differ by a few frames at most)."""
    s = np.asarray(speech, bool).reshape(-1)
    if len(s) == 0:
        raise FeatureError("voice activity has no frames")
    if len(s) >= n_frames:
        return s[:n_frames].copy()
    return np.concatenate([s, np.full(n_frames - len(s), s[-1])])
