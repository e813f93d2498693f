"""Voice activity on real speech: the BEAT take against its word timings, and speech with known
silences made from the fixtures (levels, noise at stated SNRs, 8-bit, MP3)."""

import io

import numpy as np
import pytest
import soundfile

from ddcccae_core.speech import audio, features, vad
from ddcccae_core.research import dataset
from tests.support import FIXTURES

BEAT = FIXTURES / "beat_scott"
SPEECH = FIXTURES / "speech"


@pytest.fixture(scope="module")
def beat():
    x, sr = audio.load_audio(BEAT / "2_scott_0_1_1.wav")
    words = dataset.textgrid_words(BEAT / "2_scott_0_1_1.TextGrid")
    return x, sr, words


def test_beat_take_against_its_word_timings(beat):
    x, sr, words = beat
    act = vad.voice_activity(x, sr)
    assert act.n_frames == features.n_frames(len(x), sr)
    truth = dataset.word_frames(words, act.n_frames)
    accuracy = float((act.speech == truth).mean())
    pauses = vad.pauses(truth, 0.3)  # word gaps of 0.3 s and more: 10 in the take
    recall = float(np.mean([(~act.speech[a:b]).mean() for a, b in pauses]))
    long = vad.pauses(truth, 1.0)
    # measured 0.969 and 0.969 (docs/features.md); the margins are for other BLAS/FFT rounding,
    # which moves a threshold crossing by a frame at most
    assert accuracy >= 0.95, accuracy
    assert recall >= 0.9, recall
    assert len(long) == 2 and all((~act.speech[a:b]).mean() > 0.95 for a, b in long)


def _gapped():
    a7, sr = audio.load_audio(SPEECH / "arctic_a0007.wav")
    a9, _ = audio.load_audio(SPEECH / "arctic_a0009.wav")
    gap = np.zeros(4 * sr, np.float32)
    parts = [a7, gap, a9, gap, a7]
    return np.concatenate(parts), sr, parts, gap


def _silence_truth(parts, gap, sr, n):
    t = np.arange(n) / 20.0 + 0.05  # row centres
    silent, pos = np.zeros(n, bool), 0
    for p in parts:
        if p is gap:  # 0.15 s margins: the row's 100 ms frame must lie inside the gap
            silent |= (t > pos / sr + 0.15) & (t < (pos + len(p)) / sr - 0.15)
        pos += len(p)
    return silent


def _mp3(x, sr):
    buf = io.BytesIO()
    soundfile.write(buf, x, sr, format="MP3")
    buf.seek(0)
    return soundfile.read(buf, dtype="float32")


@pytest.mark.parametrize("case", ["clean", "-30 dB", "white 20 dB SNR", "hum 10 dB SNR", "8-bit", "mp3"])
def test_known_silences_are_found_at_any_level_noise_and_coding(case):
    x, sr, parts, gap = _gapped()
    rng = np.random.default_rng(0)
    rms = float(np.sqrt(np.mean(parts[0] ** 2)))
    if case == "-30 dB":
        x = x * np.float32(10 ** (-30 / 20))
    elif case.startswith("white"):
        x = x + (rng.standard_normal(len(x)) * rms * 10 ** (-20 / 20)).astype(np.float32)
    elif case.startswith("hum"):
        t = np.arange(len(x)) / sr
        hum = np.sin(2 * np.pi * 50 * t) + 0.5 * np.sin(2 * np.pi * 150 * t)
        x = x + (hum / hum.std() * rms * 10 ** (-10 / 20)).astype(np.float32)
    elif case == "8-bit":
        x = (np.round(x * 127) / 127).astype(np.float32)
    elif case == "mp3":
        x, sr = _mp3(x, sr)
    act = vad.voice_activity(x, sr)
    silent = _silence_truth(parts, gap, sr, act.n_frames)
    assert not act.speech[silent].any()
    # the utterances hold their own leading and trailing silences (~20 % of their frames)
    assert act.speech[~silent].mean() > 0.6
    long = vad.pauses(act.speech, 2.0)
    assert len(long) == 2 and all(b - a >= 70 for a, b in long)  # both 4 s gaps, 3.5 s at least


def test_silence_and_noise_throughout_are_no_speech():
    sr = 16000
    assert not vad.voice_activity(np.zeros(10 * sr, np.float32), sr).speech.any()
    noise = (np.random.default_rng(1).standard_normal(10 * sr) * 0.01).astype(np.float32)
    assert not vad.voice_activity(noise, sr).speech.any()
    x, sr = audio.load_audio(SPEECH / "arctic_a0009.wav")
    assert vad.voice_activity(x, sr).speech.mean() > 0.5  # one utterance: speech, not a pause


def test_bad_audio_is_refused_like_the_features():
    with pytest.raises(Exception, match="voice activity"):
        vad.voice_activity(np.zeros(10, np.float32), 16000)
    with pytest.raises(Exception, match="NaN|Inf|finite"):
        vad.voice_activity(np.full(16000, np.nan, np.float32), 16000)
