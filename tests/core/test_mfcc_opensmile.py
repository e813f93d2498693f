"""features.mfcc against openSMILE itself (the `opensmile` package) on real speech.

The reference runs ``MFCC12_E_D_A_pyapi.conf`` with the paper's 100 ms frames and 50 ms hop.
The opensmile package hands openSMILE 16-bit integers (``(x * 32768).astype(int16)``, which
truncates), so every signal fed to both sides here is first put on that 16-bit grid: the
reference then sees exactly the samples ours sees. For every coefficient, the largest
difference must stay below 1e-4 of that coefficient's standard deviation over the file.
"""

import numpy as np
import opensmile
import pytest
import soundfile as sf
from scipy.signal import resample_poly

from ddcccae_core.speech import audio, features
from tests.support import FIXTURES

CONFIG = FIXTURES / "opensmile" / "mfcc" / "MFCC12_E_D_A_pyapi.conf"
TOLERANCE = 1e-4          # of each coefficient's standard deviation
SPEECH_16K = [FIXTURES / "speech" / "arctic_a0007.wav", FIXTURES / "speech" / "arctic_a0009.wav",
              FIXTURES / "speech" / "2_scott_0_2_2.wav", FIXTURES / "beat_scott" / "2_scott_0_1_1.wav"]


@pytest.fixture(scope="module")
def smile():
    return opensmile.Smile(feature_set=str(CONFIG), feature_level="lld",
                           options={"frameSize": 0.1, "frameStep": 0.05, "hifreq": 8000})


def on_16bit_grid(x):
    """The samples the opensmile package actually passes to openSMILE."""
    return (np.trunc(np.asarray(x, np.float64) * 32768) / 32768).astype(np.float32)


def reference(smile, x, sr):
    frame = smile.process_signal(x, sr)
    return frame.values.astype(np.float64), list(frame.columns)


def assert_parity(smile, x, sr, label):
    ref, _ = reference(smile, x, sr)
    ours = features.mfcc(x, sr)
    assert ours.shape == ref.shape, f"{label}: {ours.shape} frames vs openSMILE {ref.shape}"
    assert ours.dtype == np.float32
    err = np.abs(ours - ref).max(axis=0) / ref.std(axis=0)
    worst = int(np.argmax(err))
    print(f"{label}: {ref.shape[0]} frames, max |ours - openSMILE| / std = {err.max():.2e} "
          f"({features.MFCC_COLUMNS[worst]})")
    assert (err <= TOLERANCE).all(), {features.MFCC_COLUMNS[i]: float(err[i])
                                      for i in np.flatnonzero(err > TOLERANCE)}
    return err


@pytest.mark.parametrize("path", SPEECH_16K, ids=lambda p: p.name)
def test_mfcc_matches_opensmile_on_16khz_speech(smile, path):
    x, sr = audio.load_audio(path)
    assert sr == 16000
    assert_parity(smile, on_16bit_grid(x), sr, f"{path.name} @ 16 kHz")


@pytest.mark.parametrize("path", [SPEECH_16K[0], SPEECH_16K[3]], ids=lambda p: p.name)
def test_mfcc_matches_opensmile_on_44k1_speech_file(smile, path, tmp_path):
    x16, _ = sf.read(path, dtype="float32")
    x44 = on_16bit_grid(resample_poly(x16.astype(np.float64), 441, 160))
    wav = tmp_path / "speech_44k1.wav"
    sf.write(wav, x44, 44100, subtype="PCM_16")            # the file is 16-bit, as Trinity's is
    x, sr = audio.load_audio(wav)
    assert sr == 44100
    np.testing.assert_array_equal(x, x44)
    assert_parity(smile, x, sr, f"{path.name} @ 44.1 kHz")


def test_mfcc_matches_opensmile_on_stereo_44k1_mixdown(smile, tmp_path):
    """A stereo file is mixed down by averaging; openSMILE is given that same mono mix.

    (Handed a 2-channel signal, the opensmile package analyses only its first channel, so
    the mix is made before both implementations.) The right channel is another take of
    real speech, nudged by at most one 16-bit step so that every average is on the 16-bit
    grid and the reference sees exactly our mix.
    """
    left16, _ = sf.read(SPEECH_16K[2], dtype="float32", frames=16000 * 20)
    right16, _ = sf.read(SPEECH_16K[3], dtype="float32", frames=16000 * 20)
    left = np.trunc(resample_poly(left16.astype(np.float64), 441, 160) * 32768 * 0.9)
    right = np.trunc(resample_poly(right16.astype(np.float64), 441, 160) * 32768 * 0.9)
    right -= (left + right) % 2                            # left + right even: the mean is an integer
    wav = tmp_path / "stereo_44k1.wav"
    sf.write(wav, np.stack([left, right], axis=1).astype(np.int16), 44100, subtype="PCM_16")
    mono, sr = audio.load_audio(wav)
    assert sr == 44100
    np.testing.assert_array_equal(mono, ((left + right) / 2 / 32768).astype(np.float32))
    assert_parity(smile, mono, sr, "stereo 44.1 kHz mix")


def test_mfcc_columns_are_opensmiles(smile):
    x, sr = audio.load_audio(SPEECH_16K[0])
    _, columns = reference(smile, on_16bit_grid(x), sr)
    names = [c.replace("pcm_fftMag_", "").replace("pcm_LOGenergy", "logE") for c in columns]
    assert tuple(names) == features.MFCC_COLUMNS


def test_frame_count_matches_opensmile_for_odd_lengths(smile):
    """openSMILE drops the last partial frame; so does n_frames, for any length."""
    x, sr = audio.load_audio(SPEECH_16K[0])
    x = on_16bit_grid(x)
    for n in (1600, 1601, 2399, 2400, 2401, 40000 + 799, 40000 + 800):
        ref, _ = reference(smile, x[:n], sr)
        assert features.n_frames(n, sr) == ref.shape[0] == features.mfcc(x[:n], sr).shape[0], n


@pytest.mark.parametrize("rate", [8000, 32000, 48000])
def test_mfcc_matches_opensmile_at_other_rates(smile, rate):
    """8 kHz: the mel bank stops at the 4 kHz Nyquist rate instead of 8 kHz; 32/48 kHz: other FFT sizes."""
    x16, _ = audio.load_audio(SPEECH_16K[1])
    x = on_16bit_grid(audio.resample(x16, 16000, rate))
    assert_parity(smile, x, rate, f"{SPEECH_16K[1].name} @ {rate // 1000} kHz")
