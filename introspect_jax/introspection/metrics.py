"""Evaluation of failure scores: error-vs-failure-rate curves, risk-coverage, AURC, AUROC.

Data contract (host-side NumPy, float64 internally; every function is vectorised):

* ``errors``: float (N,), a per-frame error or loss, lower = better (e.g. the mean
  inverse-depth error of :func:`introspect_jax.introspection.targets.idepth_error`, 1/m).
  Must be finite; NaN frames raise a ``ValueError`` naming the argument, or are dropped with
  ``nan_policy="omit"`` (``idepth_error`` gives NaN on frames with too few pixels).
* ``failure_scores``: float (N,), higher = more likely to fail (the introspection model's
  score, or :func:`confidence_baseline`). ``+inf``/``-inf`` are allowed (they only rank);
  NaN is treated like a NaN error.

Ties: frames with equal scores are rejected (or accepted) *proportionally*: when a fraction of
a tie group must go, each member goes by that fraction. This equals the expectation over
random tie-breaking, so constant scores give exactly the chance curve.

:func:`confidence_baseline` is the one JAX function here (jit/vmap-able): the perception's own
uncertainty as a failure score.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

NAN_POLICIES = ("raise", "omit")


# --------------------------------------------------------------------------------------------
# Validation.


def _as_1d(x: ArrayLike, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != 1:
        raise ValueError(f"{name} must be 1-D (N,), got shape {a.shape}")
    return a


def _validate(
    errors: ArrayLike,
    scores: Mapping[str, ArrayLike],
    *,
    nan_policy: str,
    errors_name: str = "errors",
) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Check 1-D, equal lengths, finite errors and non-NaN scores; apply ``nan_policy``."""
    if nan_policy not in NAN_POLICIES:
        raise ValueError(f"nan_policy must be one of {NAN_POLICIES}, got {nan_policy!r}")
    e = _as_1d(errors, errors_name)
    s = {k: _as_1d(v, k) for k, v in scores.items()}
    for k, v in s.items():
        if v.shape != e.shape:
            raise ValueError(f"{k} has {v.shape[0]} frames but {errors_name} has {e.shape[0]}")
    if np.isinf(e).any():
        raise ValueError(f"{errors_name} has {int(np.isinf(e).sum())} infinite values")
    nan = {errors_name: np.isnan(e), **{k: np.isnan(v) for k, v in s.items()}}
    if nan_policy == "raise":
        for k, m in nan.items():
            if m.any():
                raise ValueError(
                    f"{k} has {int(m.sum())} NaN values (pass nan_policy='omit' to drop those frames)"
                )
    else:
        keep = ~np.logical_or.reduce(list(nan.values()))
        e = e[keep]
        s = {k: v[keep] for k, v in s.items()}
    if e.shape[0] == 0:
        raise ValueError(f"{errors_name} has no (non-NaN) frames")
    return e, s


def _check_num_points(num_points: int) -> None:
    if num_points < 2:
        raise ValueError(f"num_points must be >= 2, got {num_points}")


# --------------------------------------------------------------------------------------------
# The core: expected loss of the k lowest-scored frames, ties fractional.


def _cumulative_by_score(losses: np.ndarray, failure_scores: np.ndarray):
    """Breakpoints of ``A(k)``, the loss summed over the ``k`` lowest-scored frames.

    Frames are ordered by increasing failure score; a tie group is one segment, so ``A`` is
    linear inside it (fractional acceptance). Returns ``(counts, sums)``: float64 (G+1,), the
    number of frames and the loss sum accepted after each whole group (both start at 0);
    ``A(k) = np.interp(k, counts, sums)``.
    """
    order = np.argsort(failure_scores, kind="stable")
    s = failure_scores[order]
    l = losses[order]
    ends = np.flatnonzero(np.concatenate([s[1:] != s[:-1], [True]])) + 1  # group ends
    csum = np.concatenate([[0.0], np.cumsum(l)])
    counts = np.concatenate([[0], ends]).astype(np.float64)
    sums = csum[np.concatenate([[0], ends])]
    return counts, sums


def _lowest_group_mean(counts: np.ndarray, sums: np.ndarray) -> float:
    return float((sums[1] - sums[0]) / (counts[1] - counts[0]))


# --------------------------------------------------------------------------------------------
# Error vs failure rate.


def efr_curve(
    errors: ArrayLike,
    failure_scores: ArrayLike,
    *,
    num_points: int = 101,
    nan_policy: str = "raise",
) -> tuple[np.ndarray, np.ndarray]:
    """The error-vs-failure-rate curve: reject the highest-scored fraction r, average the rest.

    At each failure rate ``r`` in ``linspace(0, 1, num_points)`` the ``r N`` frames with the
    highest ``failure_scores`` are rejected (a tie group straddling the cut is rejected
    proportionally, and so is the fractional frame when ``r N`` is not an integer) and the
    mean error of the remaining ``(1 - r) N`` frames is reported. At ``r = 1`` nothing
    remains; the value there is the limit ``r -> 1``: the mean error of the lowest-scored tie
    group (the last frames standing), which keeps the curve continuous.

    Args:
      errors: float (N,) per-frame error, lower = better.
      failure_scores: float (N,), higher = more likely to fail.
      num_points: number of failure rates, >= 2.
      nan_policy: ``"raise"`` or ``"omit"`` (drop frames with a NaN error or score).
    Returns:
      ``(failure_rate, mean_error)``: float64 (num_points,) in [0, 1], and float64
      (num_points,) in the errors' units.
    """
    _check_num_points(num_points)
    e, s = _validate(errors, {"failure_scores": failure_scores}, nan_policy=nan_policy)
    counts, sums = _cumulative_by_score(e, s["failure_scores"])
    n = e.shape[0]
    rate = np.linspace(0.0, 1.0, num_points)
    kept = (1.0 - rate) * n
    kept_sum = np.interp(kept, counts, sums)
    with np.errstate(divide="ignore", invalid="ignore"):
        mean = kept_sum / kept
    mean[-1] = _lowest_group_mean(counts, sums)
    return rate, mean


def oracle_curve(
    errors: ArrayLike, *, num_points: int = 101, nan_policy: str = "raise"
) -> tuple[np.ndarray, np.ndarray]:
    """The best achievable curve: :func:`efr_curve` with the errors themselves as scores."""
    e = _as_1d(errors, "errors")
    return efr_curve(e, e, num_points=num_points, nan_policy=nan_policy)


def chance_curve(
    errors: ArrayLike, *, num_points: int = 101, nan_policy: str = "raise"
) -> tuple[np.ndarray, np.ndarray]:
    """The expected curve under random scores: flat at the mean error.

    Returns:
      ``(failure_rate, mean_error)``: float64 (num_points,) each.
    """
    _check_num_points(num_points)
    e, _ = _validate(errors, {}, nan_policy=nan_policy)
    return np.linspace(0.0, 1.0, num_points), np.full(num_points, float(np.mean(e)))


def curve_area(failure_rate: ArrayLike, mean_error: ArrayLike) -> float:
    """Trapezoidal area under a curve, errors' units (times failure rate)."""
    x = _as_1d(failure_rate, "failure_rate")
    y = _as_1d(mean_error, "mean_error")
    if x.shape != y.shape or x.shape[0] < 2:
        raise ValueError(
            f"need two equal-length curves of >= 2 points, got {x.shape} and {y.shape}"
        )
    return float(np.sum(np.diff(x) * 0.5 * (y[1:] + y[:-1])))


def normalised_gain(ours_area: float, chance_area: float, oracle_area: float) -> float:
    """``(chance - ours) / (chance - oracle)``: 0 = chance, 1 = oracle; NaN if chance == oracle."""
    den = chance_area - oracle_area
    if den == 0:
        return float("nan")
    return float((chance_area - ours_area) / den)


# --------------------------------------------------------------------------------------------
# Risk-coverage (Geifman & El-Yaniv 2017; Geifman, Uziel & El-Yaniv 2019).


def _failure_orientation(scores: np.ndarray, scores_are: str) -> np.ndarray:
    if scores_are == "failure":
        return scores
    if scores_are == "confidence":
        return -scores
    raise ValueError(f"scores_are must be 'failure' or 'confidence', got {scores_are!r}")


def risk_coverage(
    losses: ArrayLike,
    scores: ArrayLike,
    *,
    scores_are: str = "failure",
    nan_policy: str = "raise",
) -> tuple[np.ndarray, np.ndarray]:
    """The empirical risk-coverage curve.

    Frames are ranked from most to least confident (lowest failure score first, or highest
    confidence with ``scores_are="confidence"``); the risk at coverage ``k / N`` is the mean
    loss of the ``k`` most confident frames, for ``k = 1 .. N`` (ties: the expectation over
    random tie-breaking, i.e. fractional acceptance of a tie group).

    Args:
      losses: float (N,) per-frame loss (e.g. error, or 0-1 failure).
      scores: float (N,) failure scores (higher = worse) or confidences (higher = better).
      scores_are: ``"failure"`` or ``"confidence"``.
      nan_policy: ``"raise"`` or ``"omit"``.
    Returns:
      ``(coverage, risk)``: float64 (N,) ``k / N``, and float64 (N,) in the losses' units.
    """
    l, s = _validate(losses, {"scores": scores}, nan_policy=nan_policy, errors_name="losses")
    counts, sums = _cumulative_by_score(l, _failure_orientation(s["scores"], scores_are))
    n = l.shape[0]
    k = np.arange(1, n + 1, dtype=np.float64)
    return k / n, np.interp(k, counts, sums) / k


def aurc(
    losses: ArrayLike,
    scores: ArrayLike,
    *,
    scores_are: str = "failure",
    nan_policy: str = "raise",
) -> float:
    """Area under the risk-coverage curve, ``(1/N) sum_k risk(k/N)`` (Geifman et al. 2019).

    Lower = better; losses' units. Args as in :func:`risk_coverage`.
    """
    _, risk = risk_coverage(losses, scores, scores_are=scores_are, nan_policy=nan_policy)
    return float(np.mean(risk))


def e_aurc(
    losses: ArrayLike,
    scores: ArrayLike,
    *,
    scores_are: str = "failure",
    nan_policy: str = "raise",
) -> float:
    """Excess AURC: :func:`aurc` minus the AURC of the optimal ranking (by the losses themselves).

    The optimal AURC is computed on the same frames with the same empirical definition (so it
    is exactly 0 for the oracle score and >= 0 otherwise); for 0-1 losses it approaches the
    paper's closed form ``r + (1 - r) ln(1 - r)`` (``r``: the error rate) as N grows.
    """
    l, s = _validate(losses, {"scores": scores}, nan_policy=nan_policy, errors_name="losses")
    return aurc(l, s["scores"], scores_are=scores_are) - aurc(l, l)


# --------------------------------------------------------------------------------------------
# AUROC.


def _average_ranks(x: np.ndarray) -> np.ndarray:
    """1-based ranks, ties getting their average rank (as scipy.stats.rankdata)."""
    order = np.argsort(x, kind="stable")
    s = x[order]
    n = s.shape[0]
    starts = np.flatnonzero(np.concatenate([[True], s[1:] != s[:-1]]))
    ends = np.concatenate([starts[1:], [n]])
    avg = 0.5 * (starts + ends + 1)  # mean of ranks starts+1 .. ends
    group = np.cumsum(np.concatenate([[True], s[1:] != s[:-1]])) - 1
    ranks = np.empty(n)
    ranks[order] = avg[group]
    return ranks


def auroc(failure_binary: ArrayLike, scores: ArrayLike, *, nan_policy: str = "raise") -> float:
    """Area under the ROC curve of ``scores`` for detecting ``failure_binary`` (ties count 1/2).

    The probability that a random failing frame scores higher than a random non-failing one,
    ties counting one half (as ``sklearn.metrics.roc_auc_score``).

    Args:
      failure_binary: (N,) bool or 0/1, 1 = failure.
      scores: float (N,) failure scores, higher = more likely to fail.
      nan_policy: ``"raise"`` or ``"omit"`` (drop frames with a NaN score).
    Returns:
      float in [0, 1].
    Raises:
      ValueError: if only one class is present.
    """
    f = _as_1d(failure_binary, "failure_binary")
    if not np.isin(f, (0.0, 1.0)).all():
        raise ValueError("failure_binary must hold only 0/1 (or bool) values")
    f, s = _validate(f, {"scores": scores}, nan_policy=nan_policy, errors_name="failure_binary")
    pos = f == 1
    n_pos, n_neg = int(pos.sum()), int((~pos).sum())
    if n_pos == 0 or n_neg == 0:
        raise ValueError(
            f"AUROC needs both failing and non-failing frames, got {n_pos} and {n_neg}"
        )
    r = _average_ranks(s["scores"])
    return float((r[pos].sum() - n_pos * (n_pos + 1) / 2.0) / (n_pos * n_neg))


# --------------------------------------------------------------------------------------------
# The perception's own uncertainty as a baseline score.


def confidence_baseline(idepth_var: ArrayLike, valid: ArrayLike | None = None) -> jax.Array:
    """Mean per-pixel inverse-depth variance over the valid estimated pixels, as a failure score.

    Pure jnp (jit/vmap-able). A frame with no valid pixel gets ``+inf`` (the perception
    estimated nothing: the most suspicious score, ranked above every frame with an
    estimate; the metrics accept infinite scores).

    Args:
      idepth_var: float (..., H, W) inverse-depth variance, (1/m)^2.
      valid: optional bool (..., H, W), the estimated pixels; by default the pixels whose
        variance is finite and > 0.
    Returns:
      float32 (...), (1/m)^2, higher = less confident = more likely to fail.
    """
    v = jnp.asarray(idepth_var, jnp.float32)
    if v.ndim < 2:
        raise ValueError(f"idepth_var must have shape (..., H, W), got {v.shape}")
    ok = jnp.isfinite(v) & (v > 0)
    if valid is not None:
        m = jnp.asarray(valid, bool)
        if m.shape != v.shape:
            raise ValueError(f"valid must have idepth_var's shape {v.shape}, got {m.shape}")
        ok = m & jnp.isfinite(v)
    total = jnp.sum(jnp.where(ok, v, 0.0), axis=(-2, -1))
    n = jnp.sum(ok, axis=(-2, -1))
    return jnp.where(n > 0, total / jnp.maximum(n, 1).astype(jnp.float32), jnp.inf)


# --------------------------------------------------------------------------------------------
# Summary.


def _json_float(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def evaluate_scores(
    errors: ArrayLike,
    scores_by_name: Mapping[str, ArrayLike],
    *,
    num_points: int = 101,
    failure_threshold: float | None = None,
    nan_policy: str = "raise",
) -> dict:
    """Summarise each named failure score against the per-frame errors (JSON-serialisable).

    For every score: the area under its error-vs-failure-rate curve (lower = better), the
    normalised gain over chance (0 = chance, 1 = oracle), AURC and E-AURC with the errors as
    losses, and the AUROC for the binary failure ``errors > failure_threshold`` (default: the
    median error, so about half the frames fail). With ``nan_policy="omit"`` a frame is dropped
    if its error or any score is NaN, so all scores are compared on the same frames.

    Args:
      errors: float (N,) per-frame error, lower = better.
      scores_by_name: ``{name: float (N,)}`` failure scores, higher = more likely to fail.
      num_points: points of the error-vs-failure-rate curves.
      failure_threshold: errors above it are failures; ``None`` = median error.
      nan_policy: ``"raise"`` or ``"omit"``.
    Returns:
      ``{"num_frames", "num_points", "failure_threshold", "num_failures", "oracle_area",
      "chance_area", "oracle_aurc", "scores": {name: {"area", "normalised_gain", "aurc",
      "e_aurc", "auroc"}}}``: Python ints/floats; ``None`` where a value is undefined (gain
      when all errors are equal, AUROC when only one class is present).
    """
    _check_num_points(num_points)
    e, s = _validate(errors, dict(scores_by_name), nan_policy=nan_policy)
    thr = float(np.median(e)) if failure_threshold is None else float(failure_threshold)
    fail = e > thr
    one_class = fail.all() or not fail.any()
    oracle_area = curve_area(*oracle_curve(e, num_points=num_points))
    chance_area = curve_area(*chance_curve(e, num_points=num_points))
    oracle_aurc = aurc(e, e)
    out = {}
    for name, sc in s.items():
        area = curve_area(*efr_curve(e, sc, num_points=num_points))
        a = aurc(e, sc)
        out[name] = {
            "area": float(area),
            "normalised_gain": _json_float(normalised_gain(area, chance_area, oracle_area)),
            "aurc": float(a),
            "e_aurc": float(a - oracle_aurc),
            "auroc": None if one_class else float(auroc(fail, sc)),
        }
    return {
        "num_frames": int(e.shape[0]),
        "num_points": int(num_points),
        "failure_threshold": thr,
        "num_failures": int(fail.sum()),
        "oracle_area": float(oracle_area),
        "chance_area": float(chance_area),
        "oracle_aurc": float(oracle_aurc),
        "scores": out,
    }


# --------------------------------------------------------------------------------------------
# Gains at fixed rejection rates, and intervals by a bootstrap over sequences.


def kept_mean_error(errors: ArrayLike, failure_scores: ArrayLike, rate: float) -> float:
    """Mean error of the frames kept after rejecting the highest-scored fraction ``rate`` in
    [0, 1) (ties and the fractional frame rejected proportionally, as :func:`efr_curve`)."""
    if not 0.0 <= rate < 1.0:
        raise ValueError(f"rate must be in [0, 1), got {rate}")
    e, s = _validate(errors, {"failure_scores": failure_scores}, nan_policy="raise")
    counts, sums = _cumulative_by_score(e, s["failure_scores"])
    kept = (1.0 - rate) * e.shape[0]
    return float(np.interp(kept, counts, sums) / kept)


def gain_at_rejection(errors: ArrayLike, failure_scores: ArrayLike, rate: float) -> float:
    """``(chance - ours) / (chance - oracle)`` of the kept frames' mean error after rejecting
    the fraction ``rate``: 0 = chance, 1 = oracle; NaN when the oracle equals chance there."""
    e = _as_1d(errors, "errors")
    chance = float(np.mean(e))
    oracle = kept_mean_error(e, e, rate)
    ours = kept_mean_error(e, failure_scores, rate)
    return normalised_gain(ours, chance, oracle)


def score_gains(
    errors: ArrayLike,
    failure_scores: ArrayLike,
    *,
    rates=(0.1, 0.2, 0.3),
    num_points: int = 101,
) -> dict[str, float]:
    """``{"full": normalised EFR gain over the whole range, "r0.1": gain at 10 % rejection,
    ...}`` of one score (NaN where undefined)."""
    e = _as_1d(errors, "errors")
    s = _as_1d(failure_scores, "failure_scores")
    ours = curve_area(*efr_curve(e, s, num_points=num_points))
    chance = curve_area(*chance_curve(e, num_points=num_points))
    oracle = curve_area(*oracle_curve(e, num_points=num_points))
    out = {"full": normalised_gain(ours, chance, oracle)}
    for r in rates:
        out[f"r{r:g}"] = gain_at_rejection(e, s, r)
    return out


def bootstrap_groups(
    groups: ArrayLike,
    statistic,
    *,
    num_samples: int = 1000,
    level: float = 0.95,
    seed: int = 0,
) -> dict[str, Any]:
    """Percentile bootstrap over groups (e.g. sequences: frames of a sequence are not
    independent, so whole sequences are resampled with replacement).

    Args:
      groups: (N,) the group of each frame (any hashable values).
      statistic: ``index (M,) int -> {name: float}``: the statistics of the frames
        ``index`` (a resample: repeated groups repeat their frames).
      num_samples: bootstrap resamples; level: the interval's coverage.
    Returns:
      ``{name: {"value": on all frames, "low", "high": the interval, "samples": resamples
      where the statistic was finite}}``.
    """
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must be in (0, 1), got {level}")
    g = np.asarray(groups)
    names, inv = np.unique(g, return_inverse=True)
    members = [np.flatnonzero(inv == k) for k in range(len(names))]
    full = statistic(np.arange(len(g)))
    rng = np.random.default_rng(seed)
    draws: dict[str, list[float]] = {k: [] for k in full}
    for _ in range(int(num_samples)):
        pick = rng.integers(len(members), size=len(members))
        res = statistic(np.concatenate([members[k] for k in pick]))
        for k, v in res.items():
            if v is not None and np.isfinite(v):
                draws[k].append(float(v))
    a = (1.0 - level) / 2.0
    out = {}
    for k, v in full.items():
        d = np.asarray(draws[k])
        lo, hi = np.quantile(d, [a, 1.0 - a]) if len(d) else (np.nan, np.nan)
        out[k] = {
            "value": _json_float(float(v)) if v is not None else None,
            "low": _json_float(float(lo)),
            "high": _json_float(float(hi)),
            "samples": int(len(d)),
        }
    return out
