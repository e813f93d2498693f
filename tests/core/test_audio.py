"""Reading speech files, mixing down, resampling, and every way audio input can be bad."""

import math

import numpy as np
import pytest
import soundfile as sf
from scipy.signal import resample_poly

from ddcccae_core.speech import audio
from ddcccae_core.common.errors import AudioError, GestureError
from tests.support import FIXTURES

SPEECH = FIXTURES / "speech" / "arctic_a0007.wav"          # 16 kHz PCM_16, 4 s
LONG_SPEECH = FIXTURES / "speech" / "2_scott_0_2_2.wav"    # 16 kHz PCM_16, 62 s


@pytest.fixture(scope="module")
def speech():
    x, sr = sf.read(SPEECH, dtype="float32")
    return x, sr


def snr_db(ref, test):
    ref = np.asarray(ref, np.float64)
    return 10 * np.log10(np.sum(ref ** 2) / np.sum((np.asarray(test, np.float64) - ref) ** 2))


# ---------------------------------------------------------------------------- reading

def test_load_wav_gives_float32_mono_at_the_file_rate(speech):
    x, sr = audio.load_audio(SPEECH)
    assert sr == 16000
    assert x.dtype == np.float32 and x.ndim == 1
    assert len(x) == sf.info(str(SPEECH)).frames == 64000
    np.testing.assert_array_equal(x, speech[0])


@pytest.mark.parametrize("fmt, subtype, exact", [("FLAC", "PCM_16", True), ("OGG", "VORBIS", False),
                                                 ("MP3", "MPEG_LAYER_III", False)])
def test_load_flac_ogg_mp3_copies_of_real_speech(tmp_path, speech, fmt, subtype, exact):
    x, sr = speech
    path = tmp_path / f"speech.{fmt.lower()}"
    sf.write(path, x, sr, format=fmt, subtype=subtype)
    y, sr_y = audio.load_audio(path)
    assert sr_y == sr and y.dtype == np.float32 and y.ndim == 1
    if exact:
        np.testing.assert_array_equal(y, x)      # FLAC is lossless
    else:
        # lossy codecs: the decoder may add priming samples; align by cross-correlation
        assert abs(len(y) - len(x)) < sr // 10
        n = min(len(x), len(y)) - 2000
        lags = range(-1200, 1201)
        best = max(lags, key=lambda k: float(np.dot(x[1200:n], y[1200 + k:n + k])))
        seg_x, seg_y = x[1200:n], y[1200 + best:n + best]
        assert np.corrcoef(seg_x, seg_y)[0, 1] > 0.95


def test_stereo_file_is_mixed_down_by_averaging(tmp_path, speech):
    x, sr = speech
    right = 0.5 * x[::-1]
    path = tmp_path / "stereo.wav"
    sf.write(path, np.stack([x, right], axis=1), sr, subtype="FLOAT")
    mono, _ = audio.load_audio(path)
    np.testing.assert_allclose(mono, (x.astype(np.float64) + right) / 2, rtol=0, atol=1e-7)
    both, _ = audio.load_audio(path, mono=False)
    assert both.shape == (len(x), 2) and both.dtype == np.float32
    np.testing.assert_array_equal(both[:, 1], right)


def test_to_mono_averages_channels_and_keeps_mono():
    stereo = np.array([[1.0, -1.0], [0.5, 0.25], [0.0, 1.0]], dtype=np.float32)
    np.testing.assert_array_equal(audio.to_mono(stereo), np.array([0.0, 0.375, 0.5], np.float32))
    mono = np.array([0.1, 0.2], dtype=np.float64)
    out = audio.to_mono(mono)
    assert out.dtype == np.float32 and out.shape == (2,)


# ---------------------------------------------------------------------------- resampling

@pytest.mark.parametrize("sr_in, sr_out", [(16000, 4000), (44100, 4000), (48000, 16000),
                                           (22050, 4000), (44100, 16000), (16000, 44100)])
def test_resample_matches_scipy_resample_poly_on_speech(sr_in, sr_out):
    x16, _ = sf.read(LONG_SPEECH, dtype="float32", frames=16000 * 20)
    x = x16 if sr_in == 16000 else resample_poly(x16, sr_in // 50, 320).astype(np.float32)
    y = audio.resample(x, sr_in, sr_out)
    g = math.gcd(sr_in, sr_out)
    ref = resample_poly(x.astype(np.float64), sr_out // g, sr_in // g)
    assert y.dtype == np.float32
    assert y.shape == ref.shape == (audio.resampled_length(len(x), sr_in, sr_out),)
    snr = snr_db(ref, y)
    print(f"resample {sr_in}->{sr_out}: SNR vs scipy {snr:.1f} dB")
    assert snr > 60


@pytest.mark.parametrize("sr_in, sr_out", [(16000, 4000), (44100, 4000), (48000, 16000)])
def test_resample_removes_a_tone_above_the_new_nyquist(sr_in, sr_out):
    # the Kaiser filter's transition band ends 25 % above the new Nyquist rate
    tone_hz = 1.25 * sr_out / 2
    t = np.arange(sr_in * 2) / sr_in
    y = audio.resample(np.sin(2 * np.pi * tone_hz * t).astype(np.float32), sr_in, sr_out)
    middle = y[sr_out // 4: -sr_out // 4]                   # away from the edges
    rms = np.sqrt(np.mean(middle.astype(np.float64) ** 2))
    assert 20 * np.log10(rms / np.sqrt(0.5)) < -50          # no alias of the tone survives


def test_resample_keeps_a_tone_below_the_new_nyquist():
    sr_in, sr_out, f = 44100, 4000, 1000.0
    t = np.arange(sr_in * 2) / sr_in
    y = audio.resample(np.sin(2 * np.pi * f * t).astype(np.float32), sr_in, sr_out)
    ty = np.arange(len(y)) / sr_out
    expected = np.sin(2 * np.pi * f * ty)
    middle = slice(sr_out // 4, -sr_out // 4)
    assert snr_db(expected[middle], y[middle]) > 50         # same phase; pass-band ripple < 0.2 %
    assert np.abs(y[middle]).max() == pytest.approx(1.0, abs=2e-3)


@pytest.mark.parametrize("n", [1, 2, 7, 441])
@pytest.mark.parametrize("sr_in, sr_out", [(44100, 4000), (16000, 4000), (4000, 44100), (48000, 16000)])
def test_resample_very_short_signals_like_scipy(n, sr_in, sr_out):
    x = np.random.default_rng(n).uniform(-1, 1, n).astype(np.float32)
    g = math.gcd(sr_in, sr_out)
    ref = resample_poly(x.astype(np.float64), sr_out // g, sr_in // g)
    y = audio.resample(x, sr_in, sr_out)
    assert y.shape == ref.shape
    np.testing.assert_allclose(y, ref, rtol=0, atol=1e-5)


def test_resample_same_rate_is_a_copy(speech):
    x, sr = speech
    y = audio.resample(x, sr, sr)
    np.testing.assert_array_equal(y, x)
    assert y is not x


# ---------------------------------------------------------------------------- bad input

def test_missing_file_names_the_path(tmp_path):
    path = tmp_path / "nope.wav"
    with pytest.raises(AudioError, match="not found.*nope.wav"):
        audio.load_audio(path)


def test_text_file_named_wav(tmp_path):
    path = tmp_path / "notes.wav"
    path.write_text("these are words, not sound\n" * 20)
    with pytest.raises(AudioError, match="notes.wav.*not a readable audio file"):
        audio.load_audio(path)


def test_empty_file(tmp_path):
    path = tmp_path / "empty.wav"
    path.write_bytes(b"")
    with pytest.raises(AudioError, match="empty.wav"):
        audio.load_audio(path)


def test_zero_length_wav(tmp_path):
    path = tmp_path / "silent.wav"
    sf.write(path, np.zeros(0, np.float32), 16000, subtype="PCM_16")
    assert path.stat().st_size > 0                          # a valid header, no frames
    with pytest.raises(AudioError, match="silent.wav.*no samples"):
        audio.load_audio(path)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_samples_in_a_float_wav(tmp_path, speech, bad):
    x = speech[0].copy()
    x[16000] = bad
    path = tmp_path / "broken.wav"
    sf.write(path, x, 16000, subtype="FLOAT")
    with pytest.raises(AudioError, match=r"broken.wav.*sample 16000 \(t = 1.000 s\).*NaN or infinite"):
        audio.load_audio(path)


def test_directory_is_not_an_audio_file(tmp_path):
    with pytest.raises(AudioError, match="is a directory"):
        audio.load_audio(tmp_path)


@pytest.mark.parametrize("samples, sr, message", [
    (np.zeros(0, np.float32), 16000, "no samples"),
    (np.zeros((10, 2, 2), np.float32), 16000, r"shape \(n,\) or \(n, channels\)"),
    (np.zeros((10, 0), np.float32), 16000, "no channels"),
    (np.array(["a", "b"]), 16000, "real numbers"),
    (np.zeros(10, np.float32), 0, "positive integer"),
    (np.zeros(10, np.float32), -16000, "positive integer"),
    (np.zeros(10, np.float32), 16000.5, "positive integer"),
])
def test_validate_audio_rejects(samples, sr, message):
    with pytest.raises(AudioError, match=message):
        audio.validate_audio(samples, sr, source="strip 'Speech'")


def test_validate_audio_returns_contiguous_float32():
    x = np.linspace(-1, 1, 21)[::2]
    out = audio.validate_audio(x, 8000)
    assert out.dtype == np.float32 and out.flags.c_contiguous
    np.testing.assert_array_equal(out, x.astype(np.float32))


def test_integer_pcm_is_scaled_like_soundfile_reads_it(tmp_path, speech):
    x, sr = speech
    path = tmp_path / "pcm16.wav"
    sf.write(path, x, sr, subtype="PCM_16")
    as_int, _ = sf.read(path, dtype="int16")
    np.testing.assert_array_equal(audio.validate_audio(as_int, sr), audio.load_audio(path)[0])
    u8 = np.array([0, 128, 255], dtype=np.uint8)
    np.testing.assert_array_equal(audio.validate_audio(u8, sr), [-1.0, 0.0, 127 / 128])


def test_resample_rejects_stereo_and_bad_rates(speech):
    x, sr = speech
    with pytest.raises(AudioError, match="mono"):
        audio.resample(np.stack([x, x], axis=1), sr, 4000)
    with pytest.raises(AudioError, match="positive integer"):
        audio.resample(x, sr, 0)


def test_audio_errors_are_gesture_errors():
    assert issubclass(AudioError, GestureError)
