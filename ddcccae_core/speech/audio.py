"""Audio in: reading files, checking samples, mono mix-down and resampling (numpy only).

Everything here runs inside Blender, where only numpy exists: the add-on gets samples from
Blender's ``aud`` module and passes them through :func:`validate_audio` / :func:`to_mono` /
:func:`resample`. Only :func:`load_audio` (command line, training) needs ``soundfile``, and
imports it when called.

Samples are float32 in [-1, 1] (full scale), shape ``(n,)`` for mono or ``(n, channels)``;
sample rates are integers in Hz.
"""

from __future__ import annotations

import math
import struct
from pathlib import Path

import numpy as np

from ..common import limits
from ..common.errors import AudioError

#: Kaiser window beta and filter half-length factor of the anti-aliasing filter, as in
#: scipy.signal.resample_poly's defaults (stop band ~ -55 dB, 10 zero crossings per side).
KAISER_BETA = 5.0
HALF_LEN_ZEROS = 10

# Outputs per block when resampling, so memory stays bounded for hour-long audio.
_BLOCK = 1 << 18


def load_audio(path, *, mono: bool = True) -> tuple[np.ndarray, int]:
    """Read an audio file (WAV, FLAC, OGG/Vorbis, and MP3 where libsndfile reads it).

    Returns ``(samples, sr)``: float32 samples at full scale ±1, shape ``(n,)`` when
    ``mono`` (channels averaged), else ``(n, channels)``; ``sr`` in Hz.
    Raises :class:`AudioError` naming the file if it is missing, a folder, not audio, empty,
    has NaN/Inf samples, a sample rate outside 4-384 kHz or a peak above 16 (+24 dBFS;
    ``docs/limits.md``).
    """
    path = Path(path)
    if path.is_dir():
        raise AudioError(f"{path} is a directory, not an audio file")
    if not path.exists():
        raise AudioError(f"audio file not found: {path}")
    if not path.is_file():
        raise AudioError(f"{path} is not an audio file (it is a device or a pipe)")
    try:
        import soundfile
    except ImportError as err:  # inside Blender: the add-on reads sound through aud instead
        raise AudioError(f"cannot read {path}: reading audio files needs the soundfile package") from err
    try:
        # the header first: its rate is checked before the samples are read
        info = soundfile.info(str(path))
        rate = info.samplerate
        if not limits.SAMPLE_RATE_MIN <= rate <= limits.SAMPLE_RATE_MAX:
            raise AudioError(f"{path}: sample rate {rate} Hz is outside {limits.SAMPLE_RATE_MIN}-"
                             f"{limits.SAMPLE_RATE_MAX} Hz (docs/limits.md)")
        hours = limits.MAX_FRAMES / 20.0 / 3600.0  # the longest motion, at the model's 20 fps
        if info.frames > hours * 3600.0 * rate:
            raise AudioError(f"{path}: {info.frames / rate / 3600.0:.1f} h of audio is longer than the "
                             f"{hours:.1f} h this program generates in one run (docs/limits.md); split it")
        samples, sr = soundfile.read(str(path), dtype="float32", always_2d=True)
    except (RuntimeError, soundfile.LibsndfileError, TypeError, ValueError) as err:
        raise AudioError(f"{path}: not a readable audio file ({err})") from None
    samples = validate_audio(samples, sr, source=str(path))
    peak = float(np.abs(samples).max())
    if peak > limits.AUDIO_MAX_PEAK:
        raise AudioError(f"{path}: peak sample {peak:.3g} is far beyond full scale (±1; at most "
                         f"{limits.AUDIO_MAX_PEAK:g} is accepted): not audio at full scale")
    return (to_mono(samples) if mono else samples), int(sr)


def validate_audio(samples, sr, *, source: str = "audio") -> np.ndarray:
    """Check samples and rate; return them as a C-contiguous float32 array of the same shape.

    ``samples``: ``(n,)`` or ``(n, channels)``, float at full scale ±1, or integer PCM (scaled
    to ±1 as soundfile does: int16 / 32768, uint8 (x − 128) / 128); ``sr``: positive integer Hz.
    Raises :class:`AudioError` (naming ``source``) for a bad rate, wrong rank, no samples,
    no channels or a NaN/Inf sample (its index and time are given).
    """
    sr = validate_sample_rate(sr, what=f"{source}: sample rate")
    x = np.asarray(samples)
    if x.dtype.kind not in "fiu":
        raise AudioError(f"{source}: samples must be real numbers, got dtype {x.dtype}")
    if x.dtype.kind in "iu" and x.size:
        # integer PCM → full scale ±1 as soundfile reads it (int16 / 32768, uint8 offset by 128)
        full = float(2 ** (8 * x.dtype.itemsize - 1))
        x = (x.astype(np.float64) - (full if x.dtype.kind == "u" else 0.0)) / full
    if x.ndim not in (1, 2):
        raise AudioError(f"{source}: samples must have shape (n,) or (n, channels), got {x.shape}")
    if x.shape[0] == 0:
        raise AudioError(f"{source}: contains no samples (zero-length audio)")
    if x.ndim == 2 and x.shape[1] == 0:
        raise AudioError(f"{source}: has no channels, shape {x.shape}")
    x = np.ascontiguousarray(x, dtype=np.float32)
    # a float64 sum of float32 samples cannot overflow: it is finite iff every sample is
    if not math.isfinite(float(x.sum(dtype=np.float64))):
        finite = np.isfinite(x).reshape(x.shape[0], -1).all(axis=1)
        first = int(np.argmin(finite))
        raise AudioError(f"{source}: sample {first} (t = {first / sr:.3f} s) is NaN or infinite")
    return x


def to_mono(samples) -> np.ndarray:
    """Mix down to mono by averaging the channels: ``(n,)`` or ``(n, channels)`` → ``(n,)`` float32."""
    x = np.asarray(samples)
    if x.ndim == 1:
        return np.array(x, dtype=np.float32)
    if x.ndim != 2:
        raise AudioError(f"samples must have shape (n,) or (n, channels), got {x.shape}")
    if x.shape[1] == 0:
        raise AudioError(f"audio has no channels, shape {x.shape}")
    # average in float64 so a mix of full-scale channels stays exact
    return x.mean(axis=1, dtype=np.float64).astype(np.float32)


def resampled_length(n: int, sr_in: int, sr_out: int) -> int:
    """Number of samples :func:`resample` returns for ``n`` input samples: ``ceil(n·sr_out/sr_in)``."""
    g = math.gcd(int(sr_in), int(sr_out))
    up, down = sr_out // g, sr_in // g
    return -(-n * up // down)


def _design_filter(up: int, down: int) -> tuple[np.ndarray, int]:
    """Kaiser-windowed-sinc low-pass for rational resampling at ``up``/``down`` (coprime).

    Cut-off at the lower of the two Nyquist rates (``1/max(up, down)`` of the upsampled
    Nyquist); DC gain ``up`` so the upsampled signal keeps its amplitude. Returns
    ``(h, half_len)``, ``h`` of length ``2·half_len + 1``, float64, linear phase.
    """
    max_rate = max(up, down)
    half_len = HALF_LEN_ZEROS * max_rate
    m = np.arange(2 * half_len + 1, dtype=np.float64) - half_len
    h = np.sinc(m / max_rate) * np.kaiser(2 * half_len + 1, KAISER_BETA)
    return h * (up / h.sum()), half_len


def resample(samples, sr_in: int, sr_out: int) -> np.ndarray:
    """Band-limited rational resampling of mono audio (polyphase Kaiser-windowed sinc).

    ``samples``: ``(n,)`` at ``sr_in`` Hz → ``(resampled_length(n, sr_in, sr_out),)`` float32 at
    ``sr_out`` Hz, zero-phase (sample 0 stays at t = 0), zeros assumed outside the signal.
    The same filter and alignment as ``scipy.signal.resample_poly(x, up, down)`` with its
    default Kaiser window (beta 5), in numpy only: output ``k`` is
    ``sum_n x[n] · h[k·down − n·up + half_len]``, computed phase by phase as a strided
    matrix-vector product, so an hour of speech takes about a second.
    """
    x = validate_audio(samples, sr_in, source="audio to resample")
    if x.ndim != 1:
        raise AudioError(f"resample expects mono samples (n,), got {x.shape}; mix down with to_mono")
    sr_out = validate_sample_rate(sr_out)
    sr_in = int(sr_in)
    if sr_in == sr_out:
        return x.copy()
    g = math.gcd(sr_in, sr_out)
    up, down = sr_out // g, sr_in // g
    h, half_len = _design_filter(up, down)
    n_in, n_out = len(x), resampled_length(len(x), sr_in, sr_out)
    taps = -(-len(h) // up)  # input samples per output, the same for every phase after padding
    h = np.concatenate([h, np.zeros(taps * up - len(h))])
    # Zero padding: `taps` before (windows reach back that far), enough after for the last output.
    last_needed = ((n_out - 1) * down + half_len) // up
    xp = np.concatenate([np.zeros(taps, np.float32), x,
                         np.zeros(max(0, last_needed - n_in + 1), np.float32)])
    windows = np.lib.stride_tricks.sliding_window_view(xp, taps)
    y = np.empty(n_out, dtype=np.float32)
    for k0 in range(min(up, n_out)):
        t0 = k0 * down + half_len
        phase, n_max = t0 % up, t0 // up
        # taps of this phase, reversed so they pair with x[n_max - taps + 1 .. n_max] in order
        g_phase = h[phase::up][:taps][::-1].astype(np.float32)
        ks = np.arange(k0, n_out, up)
        start = n_max - taps + 1 + taps  # + taps: the left padding
        for b in range(0, len(ks), _BLOCK):
            m = np.arange(b, min(b + _BLOCK, len(ks)))
            rows = windows[start + m[0] * down: start + m[-1] * down + 1: down]
            # rows overlap when down < taps: BLAS cannot take that layout, einsum streams it
            y[ks[m]] = rows @ g_phase if down >= taps else np.einsum("ij,j->i", rows, g_phase)
    return y


def validate_sample_rate(sr, *, what: str = "sample rate") -> int:
    """``sr`` as a positive int (Hz), or :class:`AudioError`."""
    if isinstance(sr, bool) or not isinstance(sr, (int, np.integer, float)) or sr <= 0 \
            or (isinstance(sr, float) and not sr.is_integer()):
        raise AudioError(f"{what} must be a positive integer in Hz, got {sr!r}")
    return int(sr)


def audio_duration(path: Path) -> float:
    """Length of an audio file in seconds (soundfile if installed, else the WAV header)."""
    try:
        import soundfile
    except ImportError:  # inside Blender: read the RIFF header with the standard library
        return _wav_duration(path)
    try:
        info = soundfile.info(str(path))
    except (RuntimeError, soundfile.LibsndfileError, TypeError, ValueError) as err:
        raise AudioError(f"{path}: not a readable audio file ({err})") from None
    if info.frames <= 0 or info.samplerate <= 0:
        raise AudioError(f"{path}: audio file has no samples")
    return info.frames / info.samplerate

def _wav_duration(path: Path) -> float:
    data = path.read_bytes()
    if len(data) < 12 or data[:4] != b"RIFF" or data[8:12] != b"WAVE":
        raise AudioError(f"{path}: not a WAV file (install soundfile to read other formats)")
    pos, byte_rate, n_data = 12, None, None
    while pos + 8 <= len(data):
        chunk, size = data[pos:pos + 4], struct.unpack_from("<I", data, pos + 4)[0]
        if chunk == b"fmt " and size >= 16:
            byte_rate = struct.unpack_from("<I", data, pos + 16)[0]
        elif chunk == b"data":
            n_data = min(size, len(data) - pos - 8)
        pos += 8 + size + (size & 1)
    if not byte_rate or not n_data:
        raise AudioError(f"{path}: WAV file without a format or data chunk")
    return n_data / byte_rate
