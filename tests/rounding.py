"""Rounding-error bounds for tests that compare float32 results: they hold for any summation order.

A BLAS may sum a dot product sequentially, pairwise, in SIMD lanes, in blocks split over
threads, with or without FMA; MKL picks its code path by CPU and thread count (MKL_CBWR),
OpenBLAS by CPU. Whatever the order, a computed sum of terms that each went through at
most ``n`` float32 roundings is off from the exact sum by at most ``γ·Σ|terms|``:

- worst case, ``γ = n·u / (1 − n·u)`` (Higham, *Accuracy and Stability of Numerical
  Algorithms*, 2nd ed., §3.1), u = 2⁻²⁴ the unit roundoff of float32;
- modelling each rounding error as independent and mean-zero, ``γ̃ = exp(λ·√n·u + n·u²/(1 − u)) − 1``
  with probability at least ``1 − 2n·exp(−λ²(1 − u)²/2)`` (Higham & Mary, "A new approach
  to probabilistic rounding error analysis", SIAM J. Sci. Comput. 41(5), 2019). With λ = 10
  that is 1 − 2n·e⁻⁵⁰ (below 1e-17 for n ≤ 10⁴ per value; below 1e-10 over a million values).

``n`` counts the roundings along one term (the reduction lengths it passes, plus the
element-wise operations), not the number of terms. ``Σ|terms|`` is the same computation
evaluated on absolute values with every subtraction made an addition (its "shadow").
"""

import math

U32 = 2.0 ** -24  # unit roundoff of float32 (half its machine epsilon)
LAMBDA = 10.0


def gamma_worst(n: int, u: float = U32) -> float:
    """Deterministic bound factor for ``n`` roundings per term, any order."""
    assert n * u < 1
    return n * u / (1 - n * u)


def gamma(n: int, u: float = U32, lam: float = LAMBDA) -> float:
    """Probabilistic bound factor (Higham & Mary 2019) for ``n`` roundings per term, any order."""
    return math.expm1(lam * math.sqrt(n) * u + n * u * u / (1 - u))
