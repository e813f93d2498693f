"""The deep-CCA term: right values, and finite values and gradients where eigh-based CCA gives NaN."""

import numpy as np
import pytest
import torch

from ddcccae_core.research.model import cca_correlation


def _reference(h1: np.ndarray, h2: np.ndarray, ridge: float) -> float:
    """Independent formulation: symmetric inverse square roots by eigendecomposition (float64)."""
    a, b = h1 - h1.mean(0), h2 - h2.mean(0)
    n = len(a)
    s11 = a.T @ a / (n - 1) + ridge * np.eye(a.shape[1])
    s22 = b.T @ b / (n - 1) + ridge * np.eye(b.shape[1])
    s12 = a.T @ b / (n - 1)

    def inv_sqrt(s):
        w, v = np.linalg.eigh(s)
        return v @ np.diag(w ** -0.5) @ v.T

    sv = np.linalg.svd(inv_sqrt(s11) @ s12 @ inv_sqrt(s22), compute_uv=False)
    return float(sv.mean())


def _value_and_grads(h1, h2, ridge=1e-3):
    h1 = torch.tensor(h1, dtype=torch.float32, requires_grad=True)
    h2 = torch.tensor(h2, dtype=torch.float32, requires_grad=True)
    corr = cca_correlation(h1, h2, ridge=ridge)
    corr.backward()
    return corr.item(), h1.grad.numpy(), h2.grad.numpy()


def test_matches_eigendecomposition_reference_on_well_conditioned_data():
    rng = np.random.default_rng(0)
    x = rng.standard_normal((500, 6))
    y = x @ rng.standard_normal((6, 4)) + 0.5 * rng.standard_normal((500, 4))
    got = cca_correlation(torch.tensor(x), torch.tensor(y), ridge=1e-3).item()
    assert got == pytest.approx(_reference(x, y, 1e-3), abs=1e-10)


def test_linearly_related_views_correlate_fully_and_independent_views_do_not():
    rng = np.random.default_rng(1)
    x = rng.standard_normal((2000, 5))
    full = cca_correlation(torch.tensor(x), torch.tensor(x @ rng.standard_normal((5, 5)) + 3.0), ridge=1e-6)
    none = cca_correlation(torch.tensor(x), torch.tensor(rng.standard_normal((2000, 5))), ridge=1e-6)
    assert full.item() > 0.999
    assert none.item() < 0.1


def test_top_k_keeps_the_largest_correlations():
    rng = np.random.default_rng(2)
    x = rng.standard_normal((1000, 4))
    y = np.concatenate([x[:, :1], rng.standard_normal((1000, 3))], axis=1)  # one shared direction
    top1 = cca_correlation(torch.tensor(x), torch.tensor(y), ridge=1e-6, top_k=1).item()
    mean4 = cca_correlation(torch.tensor(x), torch.tensor(y), ridge=1e-6).item()
    assert top1 > 0.999 and mean4 < 0.35


@pytest.mark.parametrize("case", ["rank_deficient", "constant", "tiny_scale", "batch_smaller_than_dim"])
def test_value_and_gradients_stay_finite(case):
    rng = np.random.default_rng(3)
    y = rng.standard_normal((64, 10))
    if case == "rank_deficient":  # 32 columns spanning a 2-d space
        h = rng.standard_normal((64, 2)) @ rng.standard_normal((2, 32))
    elif case == "constant":  # e.g. a dead encoder: every row the same
        h = np.ones((64, 32)) * 0.7
    elif case == "tiny_scale":
        h = 1e-9 * rng.standard_normal((64, 32))
    else:  # 5 samples, 32 + 10 dimensions
        h, y = rng.standard_normal((5, 32)), y[:5]
    value, g1, g2 = _value_and_grads(h, y)
    assert np.isfinite(value) and 0.0 <= value < 1.0
    assert np.isfinite(g1).all() and np.isfinite(g2).all()
    if case == "constant":
        assert value == pytest.approx(0.0, abs=1e-12)


def test_rejects_mismatched_or_single_sample_batches():
    with pytest.raises(ValueError, match="2 samples"):
        cca_correlation(torch.zeros(1, 3), torch.zeros(1, 2))
    with pytest.raises(ValueError, match=r"\(N, d1\)"):
        cca_correlation(torch.zeros(4, 3), torch.zeros(5, 2))
