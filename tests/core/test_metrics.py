"""Metrics: analytic motions with known answers, scikit-learn's CCA as the reference, bad input."""

import numpy as np
import pytest
from sklearn.cross_decomposition import CCA

from ddcccae_core.research import metrics
from ddcccae_core.common.errors import FeatureError, GestureError
from tests.support import FIXTURES

FPS = 20.0


def _correlated_pair(rng, n=3000):
    """Two low-dimensional streams sharing one latent signal, mixed by random full-rank maps."""
    z = rng.standard_normal((n, 1))
    x = np.hstack([z + 0.5 * rng.standard_normal((n, 1)), rng.standard_normal((n, 2))]) @ rng.standard_normal((3, 3))
    y = np.hstack([z + 0.8 * rng.standard_normal((n, 1)), rng.standard_normal((n, 1))]) @ rng.standard_normal((2, 2))
    return x, y


# --------------------------------------------------------------------------- local CCA

def test_first_canonical_correlation_matches_sklearn():
    x, y = _correlated_pair(np.random.default_rng(0))
    ours = metrics.local_cca(x, y, segment=len(x), max_dims=None, ridge=0.0)
    cca = CCA(n_components=1, max_iter=10_000, tol=1e-12).fit(x, y)
    xs, ys = cca.transform(x, y)
    theirs = np.corrcoef(xs[:, 0], ys[:, 0])[0, 1]
    assert ours == pytest.approx(theirs, abs=1e-3)
    # and the latent model's population value: corr = 1 / sqrt(1.25 * 1.64)
    assert ours == pytest.approx(1 / np.sqrt(1.25 * 1.64), abs=0.03)


def test_local_cca_is_the_mean_over_segments_computed_independently():
    rng = np.random.default_rng(1)
    x, y = _correlated_pair(rng, n=1000)
    y[500:] = rng.standard_normal((500, 2))          # second half: no relation at all
    per_segment = metrics.local_cca_segments(x, y, segment=500, max_dims=None, ridge=0.0)
    assert per_segment.shape == (2,)
    first_alone = metrics.local_cca(x[:500], y[:500], segment=500, max_dims=None, ridge=0.0)
    assert per_segment[0] == pytest.approx(first_alone, abs=0.02)   # only the PCA basis differs
    assert per_segment[0] > 0.5 > per_segment[1]
    assert metrics.local_cca(x, y, segment=500, max_dims=None, ridge=0.0) == pytest.approx(per_segment.mean())


def test_segments_have_one_length_and_cover_every_frame():
    starts, length = metrics.segment_starts(1290, 200)
    assert length == 200 and len(starts) == 7
    assert starts[0] == 0 and starts[-1] + length == 1290
    assert (np.diff(starts) <= length).all() and (np.diff(starts) > 0).all()
    starts, length = metrics.segment_starts(150, 200)
    assert starts.tolist() == [0] and length == 150


def test_high_dimensional_noise_does_not_reach_one():
    # 7 x 500 stacked "waveform" against 135-d "motion" on 200-frame segments: without the
    # dimension reduction every segment would give exactly 1.0.
    rng = np.random.default_rng(2)
    x = rng.standard_normal((600, 3500)).astype(np.float32)
    y = rng.standard_normal((600, 135))
    value = metrics.local_cca(x, y)
    assert 0.1 < value < 0.6
    unreduced = metrics.local_cca(x[:, :300], y, max_dims=None, ridge=1e-6)
    assert unreduced > 0.99


def test_identical_streams_correlate_perfectly_and_scaling_does_not_matter():
    rng = np.random.default_rng(3)
    x = rng.standard_normal((600, 5))
    assert metrics.local_cca(x, x, max_dims=None, ridge=0.0) == pytest.approx(1.0, abs=1e-9)
    y = x @ rng.standard_normal((5, 5)) * 1000.0 + 7.0
    assert metrics.local_cca(x, y, max_dims=None, ridge=0.0) == pytest.approx(1.0, abs=1e-6)


def test_constant_stream_gives_zero_not_nan():
    x = np.random.default_rng(4).standard_normal((400, 3))
    assert metrics.local_cca(x, np.ones((400, 4))) == 0.0


@pytest.mark.parametrize("x, y, fragment", [
    (np.zeros((100, 3)), np.zeros((90, 3)), "100 frames but y has 90"),
    (np.zeros((100,)), np.zeros((100, 3)), "(T, D)"),
    (np.full((100, 2), np.nan), np.zeros((100, 3)), "NaN"),
    (np.zeros((2, 2)), np.zeros((2, 3)), "at least 3 frames"),
])
def test_local_cca_bad_input(x, y, fragment):
    with pytest.raises(FeatureError) as err:
        metrics.local_cca(x, y)
    assert fragment in str(err.value)


# --------------------------------------------------------------------------- MSE

def test_mse_in_training_standard_deviations():
    rng = np.random.default_rng(5)
    target = rng.standard_normal((50, 45, 3)) * 10.0
    std = np.full((45, 3), 10.0)
    pred = target + 10.0                                  # off by one training std everywhere
    assert metrics.mse(pred, target, std=std) == pytest.approx(1.0)
    assert metrics.mse(pred, target) == pytest.approx(100.0)
    with pytest.raises(FeatureError, match="differs"):
        metrics.mse(pred[:10], target)
    with pytest.raises(FeatureError, match="positive"):
        metrics.mse(pred, target, std=np.zeros((45, 3)))


# --------------------------------------------------------------------------- jerk / acceleration

def _trajectory(fn, n=40, joints=2):
    t = np.arange(n) / FPS
    pos = np.zeros((n, joints, 3))
    pos[:, :, 0] = fn(t)[:, None]
    return pos


def test_constant_velocity_has_zero_acceleration_and_jerk():
    pos = _trajectory(lambda t: 30.0 * t + 2.0)
    assert metrics.average_acceleration(pos, FPS) == pytest.approx(0.0, abs=1e-9)
    assert metrics.average_jerk(pos, FPS) == pytest.approx(0.0, abs=1e-6)
    assert metrics.speed_values(pos, FPS) == pytest.approx(np.full((39, 2), 30.0))


def test_cubic_has_its_analytic_jerk_and_a_parabola_its_acceleration():
    # x = c t^3: third derivative 6c exactly, also for finite differences
    assert metrics.average_jerk(_trajectory(lambda t: 5.0 * t ** 3), FPS) == pytest.approx(30.0, rel=1e-6)
    assert metrics.average_acceleration(_trajectory(lambda t: 4.0 * t ** 2), FPS) == pytest.approx(8.0, rel=1e-9)
    # fps-aware: the same motion sampled at 60 fps has the same jerk in units/s^3
    t60 = np.arange(120) / 60.0
    pos60 = np.zeros((120, 1, 3))
    pos60[:, 0, 1] = 5.0 * t60 ** 3
    assert metrics.average_jerk(pos60, 60.0) == pytest.approx(30.0, rel=1e-6)


def test_jerk_is_the_norm_over_xyz():
    pos = np.zeros((10, 1, 3))
    t = np.arange(10) / FPS
    pos[:, 0, 0] = 3.0 * t ** 3 / 6
    pos[:, 0, 2] = 4.0 * t ** 3 / 6
    assert metrics.average_jerk(pos, FPS) == pytest.approx(5.0, rel=1e-6)


@pytest.mark.parametrize("positions, fragment", [
    (np.zeros((3, 45, 3)), "at least 4 frames"),
    (np.zeros((10, 45)), "(T, J, 3)"),
])
def test_jerk_bad_input(positions, fragment):
    with pytest.raises(GestureError) as err:
        metrics.average_jerk(positions)
    assert fragment in str(err.value)


def test_bad_frame_rate():
    with pytest.raises(FeatureError, match="positive"):
        metrics.average_acceleration(np.zeros((10, 2, 3)), fps=0)


# --------------------------------------------------------------------------- histograms

def test_hellinger_identical_zero_disjoint_one_and_normalised():
    a = np.array([1.0, 4.0, 3.0, 0.0])
    assert metrics.hellinger(a, a) == pytest.approx(0.0, abs=1e-12)
    assert metrics.hellinger(a, 10 * a) == pytest.approx(0.0, abs=1e-12)
    assert metrics.hellinger([1, 2, 0, 0], [0, 0, 3, 1]) == pytest.approx(1.0)
    # two bins, p = (1, 0), q = (1/2, 1/2): sqrt(1 - sqrt(1/2))
    assert metrics.hellinger([1, 0], [1, 1]) == pytest.approx(np.sqrt(1 - np.sqrt(0.5)))
    with pytest.raises(FeatureError, match="empty"):
        metrics.hellinger([0, 0], [1, 1])
    with pytest.raises(FeatureError, match="same length"):
        metrics.hellinger([1, 0, 1], [1, 1])


def test_speed_histograms_on_shared_edges():
    slow = _trajectory(lambda t: 5.0 * t)      # 5 units/s
    fast = _trajectory(lambda t: 15.0 * t)     # 15 units/s
    edges = metrics.shared_edges(metrics.speed_values(slow), metrics.speed_values(fast), n_bins=10)
    assert edges[0] == 0 and edges[-1] == pytest.approx(15.0)
    h_slow = metrics.histogram(metrics.speed_values(slow), edges)
    h_fast = metrics.histogram(metrics.speed_values(fast), edges)
    assert h_slow.sum() == h_fast.sum() == 39 * 2
    assert metrics.hellinger(h_slow, h_fast) == pytest.approx(1.0)
    assert metrics.hellinger(h_slow, metrics.histogram(metrics.speed_values(slow), edges)) == 0.0
    # GENEA default edges span 0-20 cm/s; 25 cm/s falls outside and is not counted
    h = metrics.histogram(metrics.speed_values(_trajectory(lambda t: 25.0 * t)), metrics.GENEA_SPEED_EDGES)
    assert h.sum() == 0


def test_acceleration_values_of_a_parabola():
    acc = metrics.acceleration_values(_trajectory(lambda t: 4.0 * t ** 2), FPS)
    assert acc.shape == (38, 2) and acc == pytest.approx(np.full((38, 2), 8.0))


def test_reduction_of_a_real_stacked_waveform_matches_the_exact_svd():
    # Raw waveform frames have a nearly flat spectrum, the hard case for a fast subspace method.
    from ddcccae_core.speech import audio, features
    from tests.support import FIXTURES
    samples, sr = audio.load_audio(FIXTURES / "beat_scott" / "2_scott_0_1_1.wav")
    wave = features.waveform_frames(samples[: 30 * sr], sr)               # 30 s, (599, 500)
    x = features.stack_context(wave, 1).reshape(len(wave), -1).astype(np.float64)   # 1500-d
    a = (x - x.mean(0)) / x.std(0)
    _, s, vt = np.linalg.svd(a, full_matrices=False)
    assert s[7] / s[0] > 0.7                                              # flat: the hard case
    fast = metrics.principal_scores(x, 8)
    exact = a @ vt[:8].T
    # same subspace: every exact component is explained by the fast ones
    coef, *_ = np.linalg.lstsq(fast, exact, rcond=None)
    assert np.abs(fast @ coef - exact).max() < 1e-4 * np.abs(exact).max()
    y = np.random.default_rng(6).standard_normal((len(wave), 4))
    assert metrics.local_cca(fast, y, max_dims=None) == pytest.approx(metrics.local_cca(exact, y, max_dims=None), abs=1e-6)



def _genea(pred, target, std):
    sp, st = metrics.speed_values(pred), metrics.speed_values(target)
    edges = metrics.shared_edges(sp, st)
    return {"mse": metrics.mse(pred, target, std=std),
            "cca": metrics.local_cca(pred.reshape(len(pred), -1), target.reshape(len(target), -1)),
            "jerk": metrics.average_jerk(pred),
            "hellinger_speed": metrics.hellinger(metrics.histogram(sp, edges), metrics.histogram(st, edges))}


def test_measures_on_real_capture():
    from ddcccae_core.motion import bvh
    from tests.support import FIXTURES
    motion = bvh.upper_body_positions(bvh.read_bvh(FIXTURES / "beat_scott" / "2_scott_0_1_1.bvh"))
    std = np.maximum(motion.std(axis=0), 1e-3)
    same = _genea(motion, motion, std)
    # the ridge (1e-3 of the mean variance) shrinks a perfect correlation a little, at most to 1 / (1 + 1e-3)
    assert same["mse"] == 0.0 and 1 / 1.001 <= same["cca"] < 1.0
    assert same["hellinger_speed"] == 0.0
    # the same capture played 10 s late: same statistics, no frame-by-frame agreement
    late = _genea(np.roll(motion, 200, axis=0), motion, std)
    assert late["mse"] > 0.5 and late["cca"] < 0.95
    assert late["hellinger_speed"] < 0.1
    # smoothed to a crawl: far lower jerk, a speed histogram that moved away
    kernel = np.ones(15) / 15
    slow = _genea(np.apply_along_axis(lambda c: np.convolve(c, kernel, mode="same"), 0, motion), motion, std)
    assert slow["jerk"] < 0.2 * same["jerk"]
    assert slow["hellinger_speed"] > late["hellinger_speed"]


def test_wrist_amplitude_is_size_free_and_scales_with_the_motion():
    from ddcccae_core.motion import bvh as bvh_io

    take = bvh_io.upper_body_positions(bvh_io.read_bvh(FIXTURES / "beat_scott" / "2_scott_0_1_1.bvh")).astype(np.float64)
    a = metrics.wrist_amplitude(take)
    assert 0.05 < a < 1.0                                               # the capture: a fraction of shoulder width
    assert np.isclose(metrics.wrist_amplitude(take / 100.0), a)         # metres or cm: the same number
    mean = take.mean(axis=0)
    assert np.isclose(metrics.wrist_amplitude(mean + 2.0 * (take - mean)), 2.0 * a, rtol=0.02)
    assert metrics.wrist_amplitude(np.repeat(take[:1], 10, axis=0)) == 0.0
    with pytest.raises(FeatureError, match="wrist_amplitude"):
        metrics.wrist_amplitude(take[:1])
