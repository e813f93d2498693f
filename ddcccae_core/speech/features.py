"""Speech features at 20 fps, context windows and standardisation (numpy only).

Two speech streams, both one row per 50 ms so that row ``t`` pairs with motion frame ``t``:

* :func:`mfcc` — openSMILE's MFCC12_E_D_A with 100 ms frames and a 50 ms hop, ``(T, 39)``,
  matching the ``opensmile`` package run with ``MFCC12_E_D_A_pyapi.conf`` (see
  docs/features.md for every detail reproduced and the measured parity);
* :func:`waveform_frames` — the raw waveform at 4 kHz in 125 ms windows, ``(T, 500)``.

Both give :func:`n_frames` rows for the same audio; row ``t`` is centred on
``t/20 + 0.05`` s (the MFCC frame covers ``[t/20, t/20 + 0.1)`` s, the waveform window
``[t/20 - 0.0125, t/20 + 0.1125)`` s).

Then the windows the networks see (:func:`stack_context` / :func:`unstack_context` for the
7-frame autoencoders, :func:`frame_windows` / :func:`overlap_add` for the 30-frame
post-filter) and the per-dimension :class:`Standardiser` stored with a model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from .audio import resample, resampled_length, validate_audio, validate_sample_rate
from ..common.errors import FeatureError
from ..common import limits

FPS = int(limits.MODEL_FPS)   # feature and motion frame rate (frames per second)

# MFCC12_E_D_A, as configured in MFCC12_E_D_A_pyapi.conf with the paper's 100 ms / 50 ms.
MFCC_FRAME_S = 0.1            # frame length, seconds
MFCC_HOP_S = 0.05             # frame step, seconds (= 1 / FPS)
MFCC_FALLBACK_SR = 16000      # rates whose 50 ms hop is not a whole number of samples go here
PREEMPHASIS = 0.97            # per-frame pre-emphasis y[n] = x[n] - k x[n-1]
N_MEL = 26                    # triangular mel bands from 0 Hz ...
MEL_HIFREQ = 8000.0           # ... to 8 kHz (or the Nyquist rate if lower)
N_CEPS = 12                   # cepstral coefficients 1..12 (c0 is replaced by log energy)
CEP_LIFTER = 22.0             # HTK sinusoidal lifter
DELTA_WIN = 2                 # regression window of the deltas and accelerations, frames
# HTK (and openSMILE's htkcompatible=1) works on 16-bit integer sample values. openSMILE reads
# int16 as int/32767 and scales back by 32767; our samples are int/32768 (soundfile, Blender,
# the opensmile package), so 32768 brings them to the same integer units.
HTK_SCALE = 32768.0
N_MFCC = 3 * (N_CEPS + 1)     # 39 columns

MFCC_COLUMNS: tuple[str, ...] = tuple(
    [f"mfcc[{i}]" for i in range(1, N_CEPS + 1)] + ["logE"]
    + [f"mfcc_de[{i}]" for i in range(1, N_CEPS + 1)] + ["logE_de"]
    + [f"mfcc_de_de[{i}]" for i in range(1, N_CEPS + 1)] + ["logE_de_de"]
)
"""Column names of :func:`mfcc`, in openSMILE's output order."""

# Raw waveform stream (paper §3.1: 4 kHz, 125 ms = 500 samples; hop 50 ms instead of 67 ms).
WAVE_SR = 4000                # Hz
WAVE_WIN = 500                # samples per window (125 ms)
WAVE_HOP = 200                # samples per hop (50 ms = one motion frame at 20 fps)
WAVE_LEAD = 50                # samples (12.5 ms) the window starts before t/20 s

#: The smallest standard deviation :meth:`Standardiser.fit` keeps, relative to the largest
#: standard deviation of the data, and in absolute terms (for all-constant data).
STD_FLOOR_REL = 1e-3
STD_FLOOR_ABS = 1e-8


# --------------------------------------------------------------------------------------
# framing and alignment

def _c_round(x: float) -> int:
    """C's round(): half away from zero (openSMILE rounds frame sizes in samples this way)."""
    return int(math.floor(x + 0.5)) if x >= 0 else -int(math.floor(-x + 0.5))


def mfcc_rate(sr: int) -> int:
    """The rate :func:`mfcc` analyses audio of rate ``sr`` at (Hz).

    ``sr`` itself when 50 ms is a whole number of samples (every rate divisible by 20:
    8, 16, 32, 44.1, 48 kHz...), else :data:`MFCC_FALLBACK_SR`: openSMILE would round the hop
    (22.05 kHz → 1103 samples) and its frames would drift off 20 fps (1.6 s per hour).
    """
    return int(sr) if int(sr) % FPS == 0 else MFCC_FALLBACK_SR


def mfcc_framing(sr: int) -> tuple[int, int]:
    """``(frame_length, hop)`` in samples at rate ``sr``, rounded as openSMILE's cFramer does."""
    period = 1.0 / sr
    return _c_round(MFCC_FRAME_S / period), _c_round(MFCC_HOP_S / period)


def n_frames(n_samples: int, sr: int) -> int:
    """Rows that :func:`mfcc` and :func:`waveform_frames` give for ``n_samples`` at ``sr`` Hz.

    ``floor((n - L) / H) + 1`` full 100 ms frames (L = 100 ms, H = 50 ms in samples), i.e.
    ``floor(20 · duration) - 1`` for rates divisible by 20; 0 if shorter than one frame.
    Trim speech and motion to ``min(n_frames(...), motion_frames)`` to pair them.
    """
    sr = validate_sample_rate(sr)
    rate = mfcc_rate(sr)
    n = max(0, int(n_samples))
    n = resampled_length(n, sr, rate) if rate != sr else n
    length, hop = mfcc_framing(rate)
    return max(0, (n - length) // hop + 1)


def _speech_input(samples, sr: int, what: str) -> np.ndarray:
    """Validated mono float32 samples that hold at least one 100 ms frame."""
    x = validate_audio(samples, sr, source=what)
    if x.ndim != 1:
        raise FeatureError(f"{what}: expected mono samples (n,), got shape {x.shape}; "
                           f"mix down with audio.to_mono first")
    if n_frames(len(x), sr) < 1:
        raise FeatureError(f"{what}: audio is {len(x) / sr * 1000:.1f} ms long, shorter than "
                           f"one {MFCC_FRAME_S * 1000:.0f} ms feature frame")
    return x


# --------------------------------------------------------------------------------------
# MFCC12_E_D_A (openSMILE-exact)

@lru_cache(maxsize=8)
def _mel_filterbank(sr: int, length: int) -> np.ndarray:
    """openSMILE's cMelspec triangular filters for an FFT of next_pow2(length): ``(n_bins, 26)``.

    Reproduces its arithmetic (float32 where openSMILE uses FLOAT_DMEM): bin spacing from
    the frame size in seconds stretched by the zero padding, HTK mel scale
    ``1127 ln(1 + f/700)``, 28 equally spaced mel edges from 0 to ``hifreq``, bins strictly
    between DC and the ``hifreq`` bin, each split between the two bands around it.
    """
    f32 = np.float32
    nfft = 1 << (length - 1).bit_length()
    frame_size_sec = MFCC_FRAME_S * (nfft / length)   # cTransformFFT rescales the frame size
    f0 = f32(1.0 / frame_size_sec)                     # Hz per FFT bin
    fs = f32(nfft / frame_size_sec)
    hifreq = f32(MEL_HIFREQ)
    if hifreq > fs / f32(2.0):
        hifreq = fs / f32(2.0)

    def mel(f):
        return (1127.0 * np.log(1.0 + np.asarray(f, np.float64) / 700.0)).astype(f32)

    hi_mel = mel(hifreq)
    band_step = f32(hi_mel / f32(N_MEL + 1))
    edges = (np.arange(N_MEL + 2, dtype=f32) * band_step).astype(f32)   # lofreq = 0
    n_hi = min(_c_round(float(hifreq / f0)), nfft // 2 + 1)
    bins = np.arange(1, n_hi)
    bin_mel = mel(bins.astype(f32) * f0)
    upper = np.searchsorted(edges, bin_mel, side="left")          # edges[upper-1] < m <= edges[upper]
    lower = upper - 1
    falling = ((edges[upper] - bin_mel) / (edges[upper] - edges[lower])).astype(f32)
    weights = np.zeros((nfft // 2 + 1, N_MEL), dtype=np.float64)
    # the bin sits on the falling slope of band lower-1 and the rising slope of band lower
    ok = lower - 1 >= 0
    weights[bins[ok], lower[ok] - 1] += falling[ok]
    ok = lower <= N_MEL - 1
    weights[bins[ok], lower[ok]] += (f32(1.0) - falling[ok])
    return weights


@lru_cache(maxsize=1)
def _dct_lifter() -> np.ndarray:
    """``(26, 12)`` DCT-II basis times HTK lifter and sqrt(2/26), as cMfcc computes c1..c12."""
    i = np.arange(1, N_CEPS + 1, dtype=np.float64)
    m = np.arange(N_MEL, dtype=np.float64)
    cos = np.cos(np.pi * (i[None, :] / N_MEL) * (m[:, None] + 0.5)).astype(np.float32)
    lifter = (1.0 + CEP_LIFTER / 2.0 * np.sin(np.pi * i / CEP_LIFTER)).astype(np.float32)
    return cos.astype(np.float64) * lifter.astype(np.float64) * math.sqrt(2.0 / N_MEL)


def _delta(x: np.ndarray, n_out: int, pad_right: int) -> np.ndarray:
    """HTK regression deltas over ±DELTA_WIN frames, edges repeated.

    ``x``: ``(T, D)``; returns ``(n_out, D)`` for frames 0..n_out-1, with ``x`` padded by
    DELTA_WIN copies of its first row and ``pad_right`` copies of its last row.
    """
    w = DELTA_WIN
    xp = np.concatenate([np.repeat(x[:1], w, axis=0), x, np.repeat(x[-1:], pad_right, axis=0)])
    norm = 2.0 * sum(i * i for i in range(1, w + 1))
    out = np.zeros((n_out, x.shape[1]), dtype=np.float64)
    for i in range(1, w + 1):
        out += i * (xp[w + i: w + i + n_out] - xp[w - i: w - i + n_out])
    return out / norm


def mfcc(samples, sr: int) -> np.ndarray:
    """MFCC12_E_D_A at 20 fps, as openSMILE computes it: ``(T, 39)`` float32, T = :func:`n_frames`.

    ``samples``: ``(n,)`` float32 mono, full scale ±1, at ``sr`` Hz (rates not divisible by
    20 are first resampled to 16 kHz, see :func:`mfcc_rate`). Row ``t`` describes the
    100 ms frame starting at ``t/20`` s. Columns (:data:`MFCC_COLUMNS`): mfcc[1..12], log
    energy, their 13 deltas, then their 13 accelerations.

    Per frame: log energy ``ln(max(1, 32768² Σx²))`` of the raw frame (16-bit units);
    pre-emphasis (0.97, within the frame), Hamming window, |FFT|² zero-padded to the next power of two,
    26 mel bands (0-8 kHz, same 16-bit units), ``ln(max(1, band))``, DCT-II, lifter 22.
    Deltas: regression over ±2 frames, edges repeated; accelerations: the same over the
    deltas, whose two frames past the end are computed from the repeated last frame
    (openSMILE's end-of-input processing).
    Raises :class:`AudioError` / :class:`FeatureError` for empty, non-finite, multi-channel
    or too-short (< 100 ms) audio.
    """
    x = _speech_input(samples, sr, "mfcc")
    rate = mfcc_rate(sr)
    if rate != sr:
        x = resample(x, sr, rate)
    length, hop = mfcc_framing(rate)
    n = (len(x) - length) // hop + 1
    nfft = 1 << (length - 1).bit_length()
    frames = np.lib.stride_tricks.sliding_window_view(x, length)[::hop][:n]
    # pre-emphasis and window in float32 as openSMILE does them; FFT and logs in float64
    window = (0.54 - 0.46 * np.cos(2.0 * np.pi * np.arange(length) / (length - 1))).astype(np.float32)
    k = np.float32(PREEMPHASIS)
    fbank = _mel_filterbank(rate, length) * (HTK_SCALE * HTK_SCALE)
    n_bins = int(np.flatnonzero(fbank.any(axis=1))[-1]) + 1    # bins above hifreq carry no weight
    fbank = fbank[:n_bins]
    dct = _dct_lifter()
    base = np.empty((n, N_CEPS + 1), dtype=np.float64)
    block = 64                      # frames per block: the working set stays in cache
    emph = np.empty((block, length), dtype=np.float32)
    for b in range(0, n, block):
        f = frames[b: b + block]
        e = emph[: len(f)]
        energy = np.einsum("ij,ij->i", f, f, dtype=np.float64) * (HTK_SCALE * HTK_SCALE)
        base[b: b + block, N_CEPS] = np.log(np.maximum(energy, 1.0))
        e[:, 0] = (np.float32(1.0) - k) * f[:, 0]
        np.subtract(f[:, 1:], k * f[:, :-1], out=e[:, 1:])
        e *= window
        spec = np.fft.rfft(e, n=nfft, axis=1)[:, :n_bins]
        power = spec.real ** 2 + spec.imag ** 2
        mel = power @ fbank
        base[b: b + block, :N_CEPS] = np.log(np.maximum(mel, 1.0)) @ dct
    delta_ext = _delta(base, n + DELTA_WIN, pad_right=2 * DELTA_WIN)   # 2 frames past the end
    accel = _delta(delta_ext, n, pad_right=0)
    return np.concatenate([base, delta_ext[:n], accel], axis=1).astype(np.float32)


# --------------------------------------------------------------------------------------
# raw waveform

def waveform_frames(samples, sr: int) -> np.ndarray:
    """The waveform at 4 kHz in 125 ms windows every 50 ms: ``(T, 500)`` float32, T = :func:`n_frames`.

    ``samples``: ``(n,)`` float32 mono at ``sr`` Hz, resampled to 4 kHz (band-limited,
    :func:`audio.resample`); values stay at full scale ±1. Row ``t`` holds 4 kHz samples
    ``200 t - 50 .. 200 t + 449``, i.e. ``[t/20 - 12.5 ms, t/20 + 112.5 ms)``, centred on the
    same instant as MFCC row ``t``; the 50 samples before t = 0 and any needed past the end
    of the audio are zeros. (The paper hops 67 ms; 50 ms keeps one row per 20 fps motion frame.)
    """
    x = _speech_input(samples, sr, "waveform_frames")
    n = n_frames(len(x), sr)
    x4 = resample(x, sr, WAVE_SR) if sr != WAVE_SR else x
    need = (n - 1) * WAVE_HOP + WAVE_WIN
    padded = np.zeros(max(need, WAVE_LEAD + len(x4)), dtype=np.float32)
    padded[WAVE_LEAD: WAVE_LEAD + len(x4)] = x4
    windows = np.lib.stride_tricks.sliding_window_view(padded, WAVE_WIN)[::WAVE_HOP][:n]
    return np.ascontiguousarray(windows, dtype=np.float32)


# --------------------------------------------------------------------------------------
# one entry point for the model's input

FEATURE_DIMS = {"mfcc": N_MFCC, "wave": WAVE_WIN}
"""Columns of each speech feature kind (the ``feature`` field of a model's config)."""


def speech_features(samples, sr: int, kind: str, *, analysis_sr: int | None = None) -> np.ndarray:
    """The speech stream a model was trained on: ``(T, FEATURE_DIMS[kind])`` float32, 20 fps.

    ``kind``: ``"mfcc"`` (:func:`mfcc`) or ``"wave"`` (:func:`waveform_frames`).
    ``analysis_sr``: resample to this rate (Hz) first. MFCCs depend on the rate they are
    computed at (log energy shifts by ln(frame samples), e.g. +1.01 from 16 to 44.1 kHz, and
    c2 by ~0.17 std), so a model stores its training rate and passes it here.
    """
    if kind not in FEATURE_DIMS:
        raise FeatureError(f"unknown speech feature kind {kind!r}; expected one of {sorted(FEATURE_DIMS)}")
    x = _speech_input(samples, sr, f"speech_features({kind!r})")
    if analysis_sr is not None and int(analysis_sr) != int(sr):
        x, sr = resample(x, sr, analysis_sr), int(analysis_sr)
    return mfcc(x, sr) if kind == "mfcc" else waveform_frames(x, sr)


# --------------------------------------------------------------------------------------
# context windows

def _as_frames(x, what: str) -> np.ndarray:
    a = np.asarray(x)
    if a.ndim != 2:
        raise FeatureError(f"{what}: expected frames of shape (T, D), got {a.shape}")
    if a.shape[0] == 0:
        raise FeatureError(f"{what}: no frames (shape {a.shape})")
    if a.dtype.kind not in "fiu":
        raise FeatureError(f"{what}: expected real numbers, got dtype {a.dtype}")
    return a


def _check_int(value, name: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise FeatureError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def stack_context(x, width: int = 3) -> np.ndarray:
    """Windows of ``2·width + 1`` frames around every frame: ``(T, D)`` → ``(T, 2·width+1, D)``.

    Window ``t`` holds frames ``t-width .. t+width``; frames before the start / past the end
    repeat the first / last frame. Same dtype as ``x``.
    """
    a = _as_frames(x, "stack_context")
    width = _check_int(width, "width", 0)
    idx = np.clip(np.arange(a.shape[0])[:, None] + np.arange(-width, width + 1)[None, :],
                  0, a.shape[0] - 1)
    return a[idx]


def unstack_context(windows) -> np.ndarray:
    """Overlap-add context windows back to frames: ``(T, 2·width+1, D)`` → ``(T, D)``.

    Output frame ``s`` is the mean of every window's estimate of frame ``s`` (window ``t``
    slot ``j`` estimates frame ``t + j - width``); slots that fall before the start or past
    the end (the padding of :func:`stack_context`) are ignored. Accumulates in float64, so
    ``unstack_context(stack_context(x)) == x`` exactly for float32 ``x``. Same dtype as input.
    """
    w = np.asarray(windows)
    if w.ndim != 3:
        raise FeatureError(f"unstack_context: expected windows of shape (T, 2*width+1, D), got {w.shape}")
    t, k, _ = w.shape
    if t == 0 or k % 2 == 0:
        raise FeatureError(f"unstack_context: need T >= 1 windows of an odd length, got {w.shape}")
    width = k // 2
    acc = np.zeros((t, w.shape[2]), dtype=np.float64)
    count = np.zeros(t, dtype=np.float64)
    for j in range(k):
        off = j - width                       # window t, slot j → frame t + off
        lo, hi = max(0, -off), min(t, t - off)
        if lo < hi:
            acc[lo + off: hi + off] += w[lo:hi, j]
            count[lo + off: hi + off] += 1.0
    return (acc / count[:, None]).astype(w.dtype if w.dtype.kind == "f" else np.float32)


def frame_windows(x, size: int, hop: int) -> np.ndarray:
    """Cut ``(T, D)`` frames into windows of ``size`` frames every ``hop``: ``(N, size, D)``.

    ``N = max(1, ceil((T - size) / hop) + 1)``: the windows cover every frame; the last one
    (or the only one when ``T < size``) is padded by repeating the last frame.
    ``1 <= hop <= size``. Undo with ``overlap_add(windows, hop, T)``.
    """
    a = _as_frames(x, "frame_windows")
    size = _check_int(size, "size", 1)
    hop = _check_int(hop, "hop", 1)
    if hop > size:
        raise FeatureError(f"frame_windows: hop {hop} > size {size} would leave frames uncovered")
    t = a.shape[0]
    n = max(1, -(-(t - size) // hop) + 1)
    idx = np.minimum(np.arange(n)[:, None] * hop + np.arange(size)[None, :], t - 1)
    return a[idx]


def overlap_add(windows, hop: int, length: int) -> np.ndarray:
    """Overlap-add ``(N, size, D)`` windows placed every ``hop`` frames into ``(length, D)``.

    Frame ``s`` is the mean of the estimates of every window that covers it; estimates at
    or past ``length`` (padding) are dropped. Exact inverse of :func:`frame_windows` for
    float32 input. Raises :class:`FeatureError` if a frame below ``length`` is not covered.
    """
    w = np.asarray(windows)
    if w.ndim != 3 or w.shape[0] == 0 or w.shape[1] == 0:
        raise FeatureError(f"overlap_add: expected windows of shape (N, size, D), got {w.shape}")
    hop = _check_int(hop, "hop", 1)
    length = _check_int(length, "length", 1)
    n, size, d = w.shape
    acc = np.zeros((length, d), dtype=np.float64)
    count = np.zeros(length, dtype=np.float64)
    starts = np.arange(n) * hop
    for j in range(size):
        pos = starts + j
        keep = pos < length
        acc[pos[keep]] += w[keep, j]          # positions are distinct for a fixed slot j
        count[pos[keep]] += 1.0
    if not count.all():
        gap = int(np.argmin(count))
        raise FeatureError(f"overlap_add: frame {gap} of {length} is covered by no window "
                           f"({n} windows of {size} frames every {hop})")
    return (acc / count[:, None]).astype(w.dtype if w.dtype.kind == "f" else np.float32)


# --------------------------------------------------------------------------------------
# standardisation

@dataclass(frozen=True, eq=False)
class Standardiser:
    """Per-dimension standardisation ``(x - mean) / std`` with training-set statistics.

    ``mean``, ``std``: ``(D,)`` float32, std > 0. Stored in model.json via :meth:`to_dict`.
    """

    mean: np.ndarray
    std: np.ndarray

    def __post_init__(self):
        if np.ndim(self.mean) != 1 or np.ndim(self.std) != 1 \
                or np.shape(self.mean) != np.shape(self.std) or np.size(self.mean) == 0:
            raise FeatureError(f"Standardiser: mean and std must be (D,) vectors of one length, got "
                               f"{np.shape(self.mean)} and {np.shape(self.std)}")
        mean = np.array(self.mean, dtype=np.float32)
        std = np.array(self.std, dtype=np.float32)
        if not (np.isfinite(mean).all() and np.isfinite(std).all()) or (std <= 0).any():
            raise FeatureError("Standardiser: mean must be finite and std finite and > 0 "
                               f"(std min {float(np.min(std))})")
        mean.setflags(write=False)      # frozen all the way down: statistics belong to a model
        std.setflags(write=False)
        object.__setattr__(self, "mean", mean)
        object.__setattr__(self, "std", std)

    @property
    def dim(self) -> int:
        """D, the number of dimensions."""
        return int(self.mean.shape[0])

    @classmethod
    def fit(cls, x) -> "Standardiser":
        """Statistics of ``(N, D)`` data (or ``(..., D)``, flattened over the leading axes).

        Population std (ddof 0), floored at ``max(STD_FLOOR_REL · max_d std_d, STD_FLOOR_ABS)``
        so constant dimensions map to 0 instead of dividing by zero.
        """
        a = np.asarray(x)
        if a.ndim < 2 or a.shape[-1] == 0 or a.size == 0:
            raise FeatureError(f"Standardiser.fit: expected data of shape (N, D), got {a.shape}")
        a = a.reshape(-1, a.shape[-1]).astype(np.float64)
        if not np.isfinite(a).all():
            row = int(np.argmin(np.isfinite(a).all(axis=1)))
            raise FeatureError(f"Standardiser.fit: row {row} has NaN or infinite values")
        mean = a.mean(axis=0)
        std = a.std(axis=0)
        floor = max(STD_FLOOR_REL * float(std.max()), STD_FLOOR_ABS)
        return cls(mean=mean, std=np.maximum(std, floor))

    @classmethod
    def fit_parts(cls, parts) -> "Standardiser":
        """:meth:`fit` of the parts' concatenation, one part at a time: for a corpus too large
        to concatenate (float64 copies of one part at a time, never of all).

        parts: an iterable of ``(N_i, D)`` (or ``(..., D)``) arrays of one D; empty parts are
        skipped. Each part's count, mean and sum of squared deviations (M2) in float64, merged
        with Chan, Golub & LeVeque's pairwise update (``δ = μ_b − μ_a``, ``μ = μ_a + δ·n_b/n``,
        ``M2 = M2_a + M2_b + δ²·n_a·n_b/n``); population std and floors as :meth:`fit`, and the
        same FeatureError for a NaN or infinite row (numbered in the concatenation).
        """
        n, mean, m2, dim = 0, None, None, None
        for part in parts:
            a = np.asarray(part)
            if a.ndim < 2 or a.shape[-1] == 0 or (dim is not None and a.shape[-1] != dim):
                raise FeatureError(f"Standardiser.fit_parts: expected parts of shape (N, {dim or 'D'}), "
                                   f"got {a.shape}")
            dim = a.shape[-1]
            a = a.reshape(-1, dim)
            if not len(a):
                continue
            a = a.astype(np.float64)
            if not np.isfinite(a).all():
                row = n + int(np.argmin(np.isfinite(a).all(axis=1)))
                raise FeatureError(f"Standardiser.fit: row {row} has NaN or infinite values")
            k, mu = len(a), a.mean(axis=0)
            q = ((a - mu) ** 2).sum(axis=0)
            if mean is None:
                n, mean, m2 = k, mu, q
                continue
            total = n + k
            delta = mu - mean
            mean = mean + delta * (k / total)
            m2 = m2 + q + delta * delta * (n * k / total)
            n = total
        if mean is None:
            raise FeatureError("Standardiser.fit_parts: expected data of shape (N, D), got no rows")
        std = np.sqrt(m2 / n)
        floor = max(STD_FLOOR_REL * float(std.max()), STD_FLOOR_ABS)
        return cls(mean=mean, std=np.maximum(std, floor))

    def _check(self, x, what: str) -> np.ndarray:
        a = np.asarray(x)
        if a.ndim < 1 or a.shape[-1] != self.dim:
            raise FeatureError(f"Standardiser.{what}: last axis must have {self.dim} dimensions, "
                               f"got shape {a.shape}")
        return a

    def apply(self, x) -> np.ndarray:
        """``(..., D)`` → ``(x - mean) / std``, float32."""
        a = self._check(x, "apply")
        return ((a - self.mean) / self.std).astype(np.float32)

    def invert(self, x) -> np.ndarray:
        """``(..., D)`` standardised → original units, ``x · std + mean``, float32."""
        a = self._check(x, "invert")
        return (a * self.std + self.mean).astype(np.float32)

    def to_dict(self) -> dict:
        """``{"mean": [D floats], "std": [D floats]}``, plain JSON-able lists."""
        return {"mean": [float(v) for v in self.mean], "std": [float(v) for v in self.std]}

    @classmethod
    def from_dict(cls, d) -> "Standardiser":
        """Inverse of :meth:`to_dict`; :class:`FeatureError` if keys or lengths are wrong."""
        if not isinstance(d, dict) or "mean" not in d or "std" not in d:
            raise FeatureError(f"Standardiser.from_dict: expected a dict with 'mean' and 'std', got "
                               f"{type(d).__name__} {sorted(d) if isinstance(d, dict) else ''}")
        try:
            mean = np.asarray(d["mean"], dtype=np.float64)
            std = np.asarray(d["std"], dtype=np.float64)
        except (TypeError, ValueError) as err:
            raise FeatureError(f"Standardiser.from_dict: mean/std must be lists of numbers ({err})") from None
        if mean.ndim != 1 or std.ndim != 1:
            raise FeatureError(f"Standardiser.from_dict: mean and std must be flat lists, got "
                               f"shapes {mean.shape} and {std.shape}")
        return cls(mean=mean, std=std)
