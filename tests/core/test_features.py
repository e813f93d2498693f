"""Speech feature shapes, frame counts and alignment; context windows; the standardiser."""

import dataclasses
import json

import numpy as np
import pytest

from ddcccae_core.speech import audio, features
from ddcccae_core.common.errors import AudioError, FeatureError, GestureError
from tests.support import FIXTURES

SPEECH = FIXTURES / "speech" / "arctic_a0007.wav"            # 16 kHz, exactly 4.000 s
BEAT = FIXTURES / "beat_scott" / "2_scott_0_1_1.wav"         # 16 kHz, 64.1 s


@pytest.fixture(scope="module")
def speech():
    return audio.load_audio(SPEECH)


@pytest.fixture(scope="module")
def beat_mfcc():
    x, sr = audio.load_audio(BEAT)
    return features.mfcc(x, sr)


# ---------------------------------------------------------------------------- shapes and counts

def test_both_streams_give_n_frames_rows(speech):
    x, sr = speech
    m = features.mfcc(x, sr)
    w = features.waveform_frames(x, sr)
    assert m.shape == (79, 39) and m.dtype == np.float32
    assert w.shape == (79, 500) and w.dtype == np.float32
    assert features.n_frames(len(x), sr) == 79            # floor(20 * 4 s) - 1
    assert np.isfinite(m).all()


@pytest.mark.parametrize("sr", [8000, 16000, 22050, 44100, 48000])
def test_frame_count_is_floor_20_duration_minus_1_at_every_rate(speech, sr):
    x16, _ = speech
    x = audio.resample(x16[:16000 * 3 + 4321], 16000, sr)  # 3.27 s
    duration = len(x) / sr
    expected = int(np.floor(20 * duration)) - 1
    assert features.n_frames(len(x), sr) == expected
    assert features.mfcc(x, sr).shape == (expected, 39)
    assert features.waveform_frames(x, sr).shape == (expected, 500)


def test_n_frames_table():
    assert features.n_frames(1599, 16000) == 0                 # shorter than one 100 ms frame
    assert features.n_frames(1600, 16000) == 1
    assert features.n_frames(2399, 16000) == 1
    assert features.n_frames(2400, 16000) == 2
    assert features.n_frames(44100 * 60, 44100) == 1199        # one minute
    assert features.mfcc_framing(44100) == (4410, 2205)
    assert features.mfcc_framing(16000) == (1600, 800)


def test_rates_off_the_50_ms_grid_are_analysed_at_16_khz(speech):
    x16, _ = speech
    x22 = audio.resample(x16, 16000, 22050)
    assert features.mfcc_rate(22050) == 16000 and features.mfcc_rate(44100) == 44100
    np.testing.assert_array_equal(features.mfcc(x22, 22050),
                                  features.mfcc(audio.resample(x22, 22050, 16000), 16000))


def test_mfcc_columns_are_named_in_output_order():
    names = features.MFCC_COLUMNS
    assert len(names) == 39
    assert names[:13] == tuple([f"mfcc[{i}]" for i in range(1, 13)] + ["logE"])
    assert names[12::13] == ("logE", "logE_de", "logE_de_de")


# ---------------------------------------------------------------------------- alignment

def burst(sr, start_s, length_s, total_s=3.0):
    """Silence with one burst of noise at [start_s, start_s + length_s)."""
    x = np.zeros(int(total_s * sr), np.float32)
    a, b = int(round(start_s * sr)), int(round((start_s + length_s) * sr))
    x[a:b] = np.random.default_rng(0).uniform(-0.5, 0.5, b - a)
    return x


@pytest.mark.parametrize("sr", [16000, 44100])
def test_mfcc_row_t_covers_t_over_20_to_t_over_20_plus_100_ms(sr):
    x = burst(sr, 1.0, 0.1)                                   # exactly MFCC frame 20
    log_e = features.mfcc(x, sr)[:, 12]
    assert int(np.argmax(log_e)) == 20
    silent = np.ones(len(log_e), bool)
    silent[18:23] = False                                     # frames overlapping [1.0, 1.1) s
    assert (log_e[silent] == 0.0).all()                       # ln(max(1, 0)): digital silence
    assert (log_e[19:22] > 10).all()                          # 19 and 21 hold half the burst


def test_waveform_row_t_is_centred_on_the_mfcc_frame_centre():
    sr = 4000                                                 # no resampling: check samples directly
    x = np.random.default_rng(1).uniform(-1, 1, sr * 2).astype(np.float32)
    w = features.waveform_frames(x, sr)
    t = 7
    np.testing.assert_array_equal(w[t], x[200 * t - 50: 200 * t + 450])
    np.testing.assert_array_equal(w[0, :50], 0.0)             # 12.5 ms before t = 0 are zeros
    np.testing.assert_array_equal(w[0, 50:], x[:450])
    assert w.shape[0] == features.n_frames(len(x), sr) == 39
    last = w.shape[0] - 1
    np.testing.assert_array_equal(w[last, :450], x[200 * last - 50: 200 * last + 400])


def test_waveform_click_lands_in_the_middle_of_its_row():
    sr = 16000
    x = np.zeros(sr * 3, np.float32)
    click = int(1.05 * sr)                                    # the centre of row 20: 20/20 + 0.05 s
    x[click] = 1.0
    w = features.waveform_frames(x, sr)
    assert int(np.argmax(np.abs(w[20]))) == 250               # middle of the 500-sample window
    assert w.shape[1] == 500


def test_mfcc_frame_of_real_speech_depends_only_on_its_100_ms(speech):
    x, sr = speech
    full = features.mfcc(x, sr)
    t = 30
    # the same 100 ms alone, padded with other speech outside: the static coefficients agree
    part = x[t * 800 - 4000: t * 800 + 1600 + 4000]
    local = features.mfcc(part, sr)
    np.testing.assert_allclose(local[5, :13], full[t, :13], rtol=0, atol=1e-4)


# ---------------------------------------------------------------------------- context windows

@pytest.mark.parametrize("width", [0, 1, 3, 5])
def test_stack_unstack_round_trip_is_exact(beat_mfcc, width):
    x = beat_mfcc[:200]
    s = features.stack_context(x, width)
    assert s.shape == (200, 2 * width + 1, 39) and s.dtype == np.float32
    np.testing.assert_array_equal(s[:, width], x)             # centre slot is the frame itself
    np.testing.assert_array_equal(features.unstack_context(s), x)


def test_stack_context_holds_neighbours_and_repeats_edges(beat_mfcc):
    x = beat_mfcc[:10]
    s = features.stack_context(x, 3)
    np.testing.assert_array_equal(s[5], x[2:9])
    np.testing.assert_array_equal(s[0], x[[0, 0, 0, 0, 1, 2, 3]])
    np.testing.assert_array_equal(s[9], x[[6, 7, 8, 9, 9, 9, 9]])
    one = features.stack_context(x[:1], 3)
    np.testing.assert_array_equal(one[0], np.repeat(x[:1], 7, axis=0))


def test_unstack_context_is_the_mean_of_every_estimate_without_padding():
    t, k = 4, 3
    w = np.arange(t * k, dtype=np.float32).reshape(t, k, 1)   # window t slot j estimates frame t+j-1
    out = features.unstack_context(w)[:, 0]
    # frame 0: (0,1) slot1 and (1,0) slot0 -> values 1, 3; the padded slot (0,0) is ignored
    expected = [np.mean([1, 3]), np.mean([2, 4, 6]), np.mean([5, 7, 9]), np.mean([8, 10])]
    np.testing.assert_allclose(out, expected)


def test_frame_windows_overlap_add_round_trip(beat_mfcc):
    for t, size, hop in [(100, 30, 15), (100, 30, 30), (100, 30, 1), (30, 30, 10), (7, 30, 15), (1, 30, 15)]:
        x = beat_mfcc[:t]
        w = features.frame_windows(x, size, hop)
        n = max(1, -(-(t - size) // hop) + 1)
        assert w.shape == (n, size, 39)
        np.testing.assert_array_equal(features.overlap_add(w, hop, t), x)


def test_frame_windows_pads_short_input_with_the_last_frame(beat_mfcc):
    x = beat_mfcc[:7]
    w = features.frame_windows(x, 30, 15)
    assert w.shape == (1, 30, 39)
    np.testing.assert_array_equal(w[0, :7], x)
    np.testing.assert_array_equal(w[0, 7:], np.repeat(x[-1:], 23, axis=0))


def test_overlap_add_averages_overlapping_estimates():
    w = np.stack([np.full((4, 1), 1.0), np.full((4, 1), 3.0)]).astype(np.float32)  # hop 2
    out = features.overlap_add(w, 2, 6)[:, 0]
    np.testing.assert_array_equal(out, [1, 1, 2, 2, 3, 3])


# ---------------------------------------------------------------------------- standardiser

def test_standardiser_on_real_mfcc(beat_mfcc):
    st = features.Standardiser.fit(beat_mfcc)
    assert st.mean.shape == st.std.shape == (39,) and st.mean.dtype == st.std.dtype == np.float32
    z = st.apply(beat_mfcc)
    assert z.dtype == np.float32
    np.testing.assert_allclose(z.mean(axis=0), 0.0, atol=1e-4)
    np.testing.assert_allclose(z.std(axis=0), 1.0, atol=1e-4)
    np.testing.assert_allclose(st.invert(z), beat_mfcc, rtol=1e-5, atol=1e-4)
    windows = st.apply(features.stack_context(beat_mfcc))     # any leading shape, last axis D
    assert windows.shape == (len(beat_mfcc), 7, 39)


def test_standardiser_json_round_trip(beat_mfcc):
    st = features.Standardiser.fit(beat_mfcc)
    back = features.Standardiser.from_dict(json.loads(json.dumps(st.to_dict())))
    np.testing.assert_array_equal(back.mean, st.mean)
    np.testing.assert_array_equal(back.std, st.std)
    assert all(isinstance(v, float) for v in st.to_dict()["std"])


def test_standardiser_floors_constant_dimensions(beat_mfcc):
    x = beat_mfcc.copy()
    x[:, 5] = 3.0
    st = features.Standardiser.fit(x)
    assert st.std[5] == pytest.approx(features.STD_FLOOR_REL * float(st.std.max()))
    z = st.apply(x)
    assert np.isfinite(z).all() and (z[:, 5] == 0).all()
    constant = features.Standardiser.fit(np.ones((10, 3)))
    assert (constant.std == np.float32(features.STD_FLOOR_ABS)).all()


def _gamma64(n: int) -> float:
    u = 2.0 ** -53  # unit roundoff of float64
    return n * u / (1 - n * u)


def test_standardiser_fit_parts_is_fit_of_the_concatenation(beat_mfcc):
    x = (beat_mfcc + 40.0).astype(np.float32)  # an offset: the merge's mean correction matters
    x[:, 7] = 2.5  # a constant dimension: floored alike
    cuts = [0, 1, 250, 251, 900, len(x)]
    parts = [x[:0]] + [x[a:b] for a, b in zip(cuts, cuts[1:])]
    whole, streamed = features.Standardiser.fit(x), features.Standardiser.fit_parts(iter(parts))
    # Tolerance. Both accumulate in float64 (u = 2^-53), in different orders: fit sums all N
    # rows at once, fit_parts P part sums merged by Chan's update (at most 4 roundings per merge
    # on the chain of each value). A float64 sum of non-negative terms after n roundings each is
    # within γ_n of exact in any order (tests/rounding.py), so the two means differ by at most
    # 2·γ_(N+4P)·mean|x| and the two variances (sums of squares, 3 more roundings per term: the
    # subtraction, the square, the division by N) by 2·γ_(N+4P+3)·var; the deviations' first-
    # order dependence on the mean's error cancels (Σ(x − μ) = 0), leaving its square e²; the
    # square root halves a relative error and adds one rounding. Then each result is rounded to
    # float32 (half an ulp each): one float32 ulp between them.
    n, p = len(x), len(parts)
    e_mean = 2 * _gamma64(n + 4 * p) * np.abs(x.astype(np.float64)).mean(axis=0)
    std64 = x.astype(np.float64).std(axis=0)
    e_std = _gamma64(n + 4 * p + 4) * std64 + e_mean ** 2 / np.maximum(std64, whole.std)
    assert (np.abs(streamed.mean.astype(np.float64) - whole.mean) <= np.spacing(np.abs(whole.mean)) + e_mean).all()
    assert (np.abs(streamed.std.astype(np.float64) - whole.std) <= np.spacing(whole.std) + e_std).all()
    assert streamed.std[7] == whole.std[7] == np.float32(features.STD_FLOOR_REL * float(whole.std.max()))
    print(f"\nfit_parts vs fit, {n} rows in {p} parts: max |Δmean| {np.abs(streamed.mean - whole.mean).max():.3g}, "
          f"max |Δstd| {np.abs(streamed.std - whole.std).max():.3g}")
    # a NaN in a later part: fit's error, the row numbered in the concatenation
    bad = x.copy()
    bad[300, 4] = np.nan
    with pytest.raises(FeatureError, match="row 300 has NaN") as streamed_err:
        features.Standardiser.fit_parts([bad[:251], bad[251:]])
    with pytest.raises(FeatureError) as whole_err:
        features.Standardiser.fit(bad)
    assert str(streamed_err.value) == str(whole_err.value)
    with pytest.raises(FeatureError, match="got no rows"):
        features.Standardiser.fit_parts([x[:0]])
    with pytest.raises(FeatureError, match=r"shape \(N, 39\)"):
        features.Standardiser.fit_parts([x, x[:, :5]])


def test_standardiser_is_frozen(beat_mfcc):
    st = features.Standardiser.fit(beat_mfcc)
    with pytest.raises(dataclasses.FrozenInstanceError):
        st.mean = np.zeros(39, np.float32)
    with pytest.raises(ValueError, match="read-only"):
        st.std[0] = 1.0


@pytest.mark.parametrize("call, message", [
    (lambda st: st.apply(np.zeros((5, 38))), "39 dimensions"),
    (lambda st: st.invert(np.zeros(40)), "39 dimensions"),
    (lambda st: features.Standardiser.fit(np.zeros(5)), r"shape \(N, D\)"),
    (lambda st: features.Standardiser.fit(np.array([[1.0, np.nan]])), "row 0 has NaN"),
    (lambda st: features.Standardiser.from_dict({"mean": [0.0, 1.0]}), "'mean' and 'std'"),
    (lambda st: features.Standardiser.from_dict({"mean": [0.0, 1.0], "std": [1.0]}), "one length"),
    (lambda st: features.Standardiser.from_dict({"mean": [0.0], "std": [0.0]}), "> 0"),
    (lambda st: features.Standardiser.from_dict({"mean": ["a"], "std": [1.0]}), "numbers"),
])
def test_standardiser_rejects(beat_mfcc, call, message):
    st = features.Standardiser.fit(beat_mfcc)
    with pytest.raises(FeatureError, match=message):
        call(st)


# ---------------------------------------------------------------------------- bad input

@pytest.mark.parametrize("func", [features.mfcc, features.waveform_frames])
def test_speech_features_reject_bad_audio(speech, func):
    x, sr = speech
    with pytest.raises(AudioError, match="no samples"):
        func(np.zeros(0, np.float32), sr)
    bad = x.copy()
    bad[100] = np.nan
    with pytest.raises(AudioError, match="sample 100 .*NaN or infinite"):
        func(bad, sr)
    bad[100] = np.inf
    with pytest.raises(AudioError, match="NaN or infinite"):
        func(bad, sr)
    with pytest.raises(FeatureError, match=r"62.5 ms long, shorter than one 100 ms"):
        func(x[:1000], sr)
    with pytest.raises(FeatureError, match="mono"):
        func(np.stack([x, x], axis=1), sr)
    with pytest.raises(AudioError, match=r"shape \(n,\) or \(n, channels\)"):
        func(x.reshape(1, 1, -1), sr)
    with pytest.raises(AudioError, match="positive integer"):
        func(x, 0)


@pytest.mark.parametrize("call, message", [
    (lambda: features.stack_context(np.zeros(5)), r"shape \(T, D\)"),
    (lambda: features.stack_context(np.zeros((0, 3))), "no frames"),
    (lambda: features.stack_context(np.zeros((5, 3)), -1), "width must be an integer >= 0"),
    (lambda: features.stack_context(np.zeros((5, 3)), 1.5), "width"),
    (lambda: features.unstack_context(np.zeros((5, 3))), r"\(T, 2\*width\+1, D\)"),
    (lambda: features.unstack_context(np.zeros((5, 4, 3))), "odd"),
    (lambda: features.frame_windows(np.zeros((5, 3)), 30, 31), "hop 31 > size 30"),
    (lambda: features.frame_windows(np.zeros((5, 3)), 0, 1), "size"),
    (lambda: features.overlap_add(np.zeros((2, 30, 3)), 15, 60), "frame 45 of 60 is covered by no window"),
    (lambda: features.overlap_add(np.zeros((30, 3)), 15, 30), r"\(N, size, D\)"),
])
def test_window_functions_reject(call, message):
    with pytest.raises(FeatureError, match=message):
        call()


def test_feature_errors_are_gesture_errors():
    assert issubclass(FeatureError, GestureError)


def test_speech_features_dispatches_and_resamples_to_the_models_rate(speech):
    x, sr = speech
    np.testing.assert_array_equal(features.speech_features(x, sr, "mfcc"), features.mfcc(x, sr))
    np.testing.assert_array_equal(features.speech_features(x, sr, "wave"), features.waveform_frames(x, sr))
    at_44k = features.speech_features(x, sr, "mfcc", analysis_sr=44100)
    np.testing.assert_array_equal(at_44k, features.mfcc(audio.resample(x, sr, 44100), 44100))
    assert at_44k.shape == (features.n_frames(len(x), sr), features.FEATURE_DIMS["mfcc"])
    # the rate matters: log energy is ln(samples per frame) higher at 44.1 kHz
    shift = float(np.mean(at_44k[:, 12] - features.mfcc(x, sr)[:, 12]))
    assert shift == pytest.approx(np.log(4410 / 1600), abs=0.01)
    with pytest.raises(FeatureError, match="unknown speech feature kind 'mel'"):
        features.speech_features(x, sr, "mel")
