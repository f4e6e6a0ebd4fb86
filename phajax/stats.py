"""Statistics with guarantees for Monte-Carlo runs: Clopper–Pearson intervals and the scenario bound."""

from __future__ import annotations

import math

import numpy as np
from jax.scipy.special import betainc


def _betainc(a, b, x) -> float:
    return float(betainc(float(a), float(b), float(x)))


def _beta_ppf(q: float, a: float, b: float) -> float:
    """Quantile of Beta(a, b) by bisection on the regularised incomplete beta function."""
    lo, hi = 0.0, 1.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if _betainc(a, b, mid) < q:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-15:
            break
    return 0.5 * (lo + hi)


def clopper_pearson(k: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Exact two-sided binomial confidence interval for k successes in n trials."""
    if n <= 0 or not 0 <= k <= n:
        raise ValueError(f"clopper_pearson: need 0 <= k <= n and n > 0, got k={k}, n={n}")
    alpha = 1.0 - confidence
    lo = 0.0 if k == 0 else _beta_ppf(alpha / 2, k, n - k + 1)
    hi = 1.0 if k == n else _beta_ppf(1 - alpha / 2, k + 1, n - k)
    return lo, hi


def scenario_bound(n: int, beta: float = 1e-3) -> float:
    """With n violation-free samples, P(violation) <= 1 − β^(1/n) with confidence 1 − β."""
    if n <= 0 or not 0 < beta < 1:
        raise ValueError(f"scenario_bound: need n > 0 and 0 < beta < 1, got n={n}, beta={beta}")
    return -math.expm1(math.log(beta) / n)


def describe(x: np.ndarray) -> dict:
    """mean, median, p95, p99, max of the finite values (NaN-free JSON: null when none)."""
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    if x.size == 0:
        return {"mean": None, "median": None, "p95": None, "p99": None, "max": None}
    return {"mean": float(np.mean(x)), "median": float(np.median(x)), "p95": float(np.percentile(x, 95)),
            "p99": float(np.percentile(x, 99)), "max": float(np.max(x))}


def compression_bound(n: int, k: int, beta: float = 0.05) -> float:
    """Scenario-theory bound on the violation probability of a decision that satisfies all of n
    i.i.d. scenarios and is reproduced from k of them (a compression set of data-dependent size):
    with confidence ≥ 1 − β, P(violation) ≤ ε(k) = 1 − (β / (n·C(n, k)))^(1/(n − k))
    (Campi & Garatti 2018, "Wait-and-judge scenario optimization", and Margellos, Prandini & Lygeros
    2015: P^n{V > ε} ≤ C(n, k)(1 − ε)^(n − k) for a fixed k, with β spread over the n possible k).
    It needs no convexity; it is looser than a held-out test on as many independent plants."""
    if not (isinstance(n, int) and isinstance(k, int)) or n <= 0 or not 0 <= k < n:
        raise ValueError(f"compression_bound: need integers 0 <= k < n, got k={k!r}, n={n!r}")
    if not 0.0 < beta < 1.0:
        raise ValueError(f"compression_bound: beta = {beta!r} must be in (0, 1)")
    log_c = math.lgamma(n + 1) - math.lgamma(k + 1) - math.lgamma(n - k + 1)
    return float(-math.expm1((math.log(beta) - math.log(n) - log_c) / (n - k)))
