"""Intervals on the distance flown per intervention (Fig. 6): the exact (Garwood) Poisson
interval of an intervention count given the distance flown, and a percentile bootstrap over
flights. Distances in metres."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np


def _poisson_cdf(k: int, mu: float) -> float:
    """P(X <= k) for X ~ Poisson(mu)."""
    if mu <= 0:
        return 1.0
    return float(sum(math.exp(i * math.log(mu) - mu - math.lgamma(i + 1)) for i in range(k + 1)))


def _solve(f, target: float, lo: float, hi: float) -> float:
    """Root of the decreasing f(mu) = target by bisection on [lo, hi]."""
    while f(hi) > target:
        hi *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if f(mid) > target else (lo, mid)
    return 0.5 * (lo + hi)


def poisson_interval(count: int, confidence: float = 0.95) -> tuple[float, float]:
    """Exact (Garwood) two-sided interval of a Poisson mean from one observed ``count``.

    ``lo`` solves ``P(X >= count | lo) = alpha / 2`` (0 when count = 0), ``hi`` solves
    ``P(X <= count | hi) = alpha / 2``; the same as the chi-square quantiles
    ``chi2(alpha/2, 2k) / 2`` and ``chi2(1 - alpha/2, 2k + 2) / 2``.
    """
    k = int(count)
    if k < 0:
        raise ValueError(f"poisson_interval: count must be >= 0, got {count}")
    a = 1.0 - confidence
    hi = _solve(lambda m: _poisson_cdf(k, m), a / 2, 0.0, k + 10.0)
    lo = 0.0 if k == 0 else _solve(lambda m: _poisson_cdf(k - 1, m), 1 - a / 2, 0.0, k + 10.0)
    return lo, hi


def distance_per_intervention(
    distance_m: float, interventions: int, confidence: float = 0.95
) -> dict[str, Any]:
    """``D / N`` with the interval ``[D / hi, D / lo]`` from :func:`poisson_interval`.

    Returns ``{"estimate", "lo", "hi"}`` in metres; ``estimate`` and ``hi`` are None (infinite)
    when there was no intervention (``lo`` is then the one-sided-like lower bound D / hi).
    """
    lo_mu, hi_mu = poisson_interval(interventions, confidence)
    est = distance_m / interventions if interventions else None
    return {
        "estimate": est,
        "lo": distance_m / hi_mu,
        "hi": distance_m / lo_mu if lo_mu > 0 else None,
    }


def bootstrap_interval(
    distances: Sequence[float],
    counts: Sequence[int],
    *,
    confidence: float = 0.95,
    resamples: int = 2000,
    seed: int = 0,
) -> tuple[float | None, float | None]:
    """Percentile bootstrap over flights of ``sum(D) / sum(N)`` (None where infinite)."""
    d = np.asarray(distances, np.float64)
    c = np.asarray(counts, np.float64)
    if d.size == 0:
        return None, None
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, d.size, (resamples, d.size))
    num, den = d[idx].sum(1), c[idx].sum(1)
    with np.errstate(divide="ignore"):
        ratio = np.where(den > 0, num / np.maximum(den, 1e-300), np.inf)
    a = 1.0 - confidence
    lo, hi = np.quantile(ratio, [a / 2, 1 - a / 2], method="inverted_cdf")  # inf-safe
    f = lambda x: float(x) if np.isfinite(x) else None
    return f(lo), f(hi)


def failure_sites(positions: Sequence[Sequence[float]], radius_m: float) -> int:
    """Distinct failure sites among intervention positions (N, 3) metres: the connected
    groups of positions chained within ``radius_m`` of each other (single linkage), so that the
    same trap met again and again counts once."""
    p = np.asarray(positions, np.float64).reshape(-1, 3)
    n = p.shape[0]
    if n == 0:
        return 0
    near = np.linalg.norm(p[:, None] - p[None], axis=-1) <= radius_m
    label = np.arange(n)
    for _ in range(n):  # propagate the smallest label through the links
        new = np.where(near, label[None, :], n).min(1)
        if np.array_equal(new, label):
            break
        label = new
    return int(np.unique(label).size)


def _binom_cdf(k: int, n: int, p: float) -> float:
    """P(X <= k) for X ~ Binomial(n, p)."""
    if k < 0:
        return 0.0
    if k >= n or p <= 0.0:
        return 1.0
    if p >= 1.0:
        return 0.0
    lp, lq = math.log(p), math.log1p(-p)
    c = lambda i: math.lgamma(n + 1) - math.lgamma(i + 1) - math.lgamma(n - i + 1)  # noqa: E731
    return float(min(1.0, sum(math.exp(c(i) + i * lp + (n - i) * lq) for i in range(k + 1))))


def _bisect_p(f, target: float) -> float:
    """Root in [0, 1] of the decreasing f(p) = target."""
    lo, hi = 0.0, 1.0
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if f(mid) > target else (lo, mid)
    return 0.5 * (lo + hi)


def rate_ratio_interval(
    dist_a: float, count_a: int, dist_b: float, count_b: int, confidence: float = 0.95
) -> tuple[float | None, float | None]:
    """Exact conditional interval of the ratio of distance per intervention of arm A to arm B
    (``(D_a / N_a) / (D_b / N_b)``, i.e. B's intervention rate over A's), interventions as
    Poisson processes in distance: given ``N = N_a + N_b``, ``N_a`` is binomial with
    ``p = r_a D_a / (r_a D_a + r_b D_b)``; the Clopper-Pearson interval of ``p`` maps to the
    ratio ``(1 - p) D_a / (p D_b)``. Defined when ``N > 0`` also with ``N_a = 0`` (then the
    upper end is infinite) where a bootstrap is degenerate; it assumes independent counts
    (interventions that cluster within a flight make it too narrow). Returns ``(lo, hi)``,
    None where infinite or undefined (``N = 0``: both None)."""
    na, nb = int(count_a), int(count_b)
    n = na + nb
    if n == 0 or dist_a <= 0 or dist_b <= 0:
        return None, None
    a = 1.0 - confidence
    # Clopper-Pearson: lo_p solves P(X >= na | p) = a/2, hi_p solves P(X <= na | p) = a/2.
    lo_p = 0.0 if na == 0 else _bisect_p(lambda q: _binom_cdf(na - 1, n, q), 1 - a / 2)
    hi_p = 1.0 if na == n else _bisect_p(lambda q: _binom_cdf(na, n, q), a / 2)
    to_ratio = lambda q: (1.0 - q) * dist_a / (q * dist_b)  # noqa: E731
    lo = to_ratio(hi_p) if hi_p < 1.0 else 0.0
    hi = to_ratio(lo_p) if lo_p > 0.0 else None
    return float(lo), (None if hi is None else float(hi))


def paired_ratio(
    dist_a: Sequence[float],
    count_a: Sequence[int],
    dist_b: Sequence[float],
    count_b: Sequence[int],
    *,
    confidence: float = 0.95,
    resamples: int = 2000,
    seed: int = 0,
) -> dict[str, Any]:
    """The ratio of distance per intervention of arm A to arm B, ``(sum D_a / sum N_a) /
    (sum D_b / sum N_b)``, with a percentile bootstrap over the pairs (entry k of each
    sequence is the same forest and seed flown by both arms; the pairs are resampled whole,
    so the interval keeps the pairing and the clustering of interventions within a flight).

    Returns ``{"estimate", "lo", "hi", "pairs", "interventions": [N_a, N_b], "distance_m":
    [D_a, D_b], "exact": [lo, hi]}``; ``lo`` and ``hi`` are None where infinite (resamples
    where neither arm had an intervention count as a ratio of 1); ``estimate`` is None where
    infinite (``N_a = 0 < N_b``) or undefined (no intervention in either arm). The bootstrap
    is degenerate when an arm has no intervention in any flight (every resample infinite);
    ``exact`` is :func:`rate_ratio_interval` of the totals beside it, defined then too.
    """
    da, ca = np.asarray(dist_a, np.float64), np.asarray(count_a, np.float64)
    db, cb = np.asarray(dist_b, np.float64), np.asarray(count_b, np.float64)
    if not (da.shape == ca.shape == db.shape == cb.shape) or da.ndim != 1:
        raise ValueError("paired_ratio: the four sequences must have one entry per pair")
    totals = {
        "interventions": [int(ca.sum()), int(cb.sum())],
        "distance_m": [round(float(da.sum()), 3), round(float(db.sum()), 3)],
        "exact": list(
            rate_ratio_interval(da.sum(), int(ca.sum()), db.sum(), int(cb.sum()), confidence)
        ),
    }
    if da.size == 0:
        return {"estimate": None, "lo": None, "hi": None, "pairs": 0, **totals}

    def ratio(sa, na, sb, nb):
        with np.errstate(divide="ignore", invalid="ignore"):
            return (sa * nb) / (na * sb)  # (sa / na) / (sb / nb); inf when na = 0

    est = ratio(da.sum(), ca.sum(), db.sum(), cb.sum())
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, da.size, (resamples, da.size))
    r = ratio(da[idx].sum(1), ca[idx].sum(1), db[idx].sum(1), cb[idx].sum(1))
    r = np.where(np.isnan(r), 1.0, r)  # neither arm failed in a resample: no difference seen
    a = 1.0 - confidence
    lo, hi = np.quantile(r, [a / 2, 1 - a / 2], method="inverted_cdf")
    f = lambda x: float(x) if np.isfinite(x) else None
    return {"estimate": f(est), "lo": f(lo), "hi": f(hi), "pairs": int(da.size), **totals}
