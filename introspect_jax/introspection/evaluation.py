"""The protocol of the introspection run: choices on validation sequences, figures on test ones.

* :func:`fit_calibrated_regressor`: one system's hinge regressor on fc8 with its C chosen on the
  validation sequences (out-of-fold normalised gain on the task error, folds by sequence), and
  its score calibrated there: an isotonic map (:func:`introspect_jax.models.regressor.
  calibrate`) of the **failure event** ``task failure > failure_event`` on raw values the
  regressor did not see in its fit, so the score is that event's probability and the paper's
  0.5 threshold reads "more likely to fail than not". With ``regressor_fit="validation"`` (the
  default) the regressor is fitted on the validation frames' fc8 (out of the network's training
  sample: the training frames' features are in-sample, and a regressor fitted on them is
  over-confident) and the calibration uses the out-of-fold raw values; with ``"train"`` (the
  paper's order) it is fitted on the training frames' fc8 and calibrated on the validation raw
  values.
* :func:`fit_combination`: the paper's closing suggestion, introspection + the perception's own
  confidence, as a logistic regression of the failure event on the out-of-fold raw score and the
  log confidence, fitted on validation.
* :func:`report`: on the test sequences, per error (task, safety, depth) and score
  (introspection, confidence, combination, softmax), the normalised EFR gain over the whole
  range and at the rejection rates, each with a 95 % percentile interval from a bootstrap over
  test sequences (:func:`~introspect_jax.introspection.metrics.bootstrap_groups`).

Nothing here looks at the test frames to choose anything: every fit and choice takes validation
arrays only; :func:`report` only measures.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from introspect_jax.introspection import metrics as M
from introspect_jax.models import regressor as hinge


def sequence_folds(groups: np.ndarray, k: int) -> list[np.ndarray]:
    """Frame indices of ``k`` folds of whole groups (sequences, in order of first appearance;
    fewer folds when there are fewer groups)."""
    g = np.asarray(groups)
    _, first, inv = np.unique(g, return_index=True, return_inverse=True)
    order = np.argsort(first)  # groups in order of appearance
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    k = max(1, min(int(k), len(order)))
    fold_of_group = np.array_split(np.arange(len(order)), k)
    fold = np.empty(len(order), int)
    for j, members in enumerate(fold_of_group):
        fold[members] = j
    frame_fold = fold[rank[inv]]
    return [np.flatnonzero(frame_fold == j) for j in range(k)]


def _fit(x, y, c_times_frames, cfg):
    return hinge.fit_hinge_regressor(x, y, C=c_times_frames / len(x), epsilon=cfg.epsilon)


def _raw(model, x) -> np.ndarray:
    return np.asarray(hinge.predict_raw(model, x), np.float64)


def _gain(errors, scores) -> float:
    ok = np.isfinite(errors)
    g = M.score_gains(errors[ok], scores[ok], rates=())["full"]
    return g if np.isfinite(g) else -np.inf


def fit_calibrated_regressor(
    fc8_val: np.ndarray,
    target_val: np.ndarray,
    groups_val: np.ndarray,
    cfg,
    *,
    fc8_train: np.ndarray | None = None,
    target_train: np.ndarray | None = None,
    prefit: hinge.HingeRegressor | None = None,
) -> tuple[hinge.HingeRegressor, np.ndarray, dict[str, Any]]:
    """One system's regressor, C chosen and score calibrated on validation (module docstring).

    Args:
      fc8_val: float32 (N, d) validation features; target_val: float32 (N,) task failure
        1 - y; groups_val: (N,) the sequence of each frame (the folds).
      cfg: the run's :class:`~introspect_jax.introspection.config.IntrospectionConfig`
        (``regressor_fit``, ``C_times_frames``, ``epsilon``, ``failure_event``,
        ``calibration_folds``).
      fc8_train, target_train: the training frames' (``regressor_fit="train"`` only).
      prefit: a regressor already fitted elsewhere (trained jointly with the network on the
        training frames): only calibrated here, on its validation raw values.
    Returns:
      ``(regressor with the "calibrated" score map, out-of-sample raw values of the
      validation frames (N,), info {"C", "C_times_frames", "validation_gain_by_C",
      "event_rate"})``.
    """
    y = np.asarray(target_val, np.float32)
    event = (y > cfg.failure_event).astype(np.float64)
    gains, oos = {}, {}
    if prefit is not None:
        raw = _raw(prefit, fc8_val)
        info = {"C": None, "C_times_frames": None, "validation_gain_by_C": {}}
        info["event_rate"] = float(event.mean())
        return hinge.calibrate(prefit, raw, event), raw, info
    if cfg.regressor_fit == "train":
        if fc8_train is None or target_train is None:
            raise ValueError('regressor_fit="train" needs the training features and targets')
        fitted = {}
        for c in cfg.C_times_frames:
            fitted[c] = _fit(fc8_train, target_train, c, cfg)
            oos[c] = _raw(fitted[c], fc8_val)
            gains[c] = _gain(y, oos[c])
        best = max(cfg.C_times_frames, key=lambda c: gains[c])
        model, n_fit = fitted[best], len(fc8_train)
    else:
        folds = sequence_folds(groups_val, cfg.calibration_folds)
        if len(folds) < 2:
            raise ValueError(
                "regressor_fit='validation' needs at least 2 validation sequences (the "
                f"out-of-fold calibration), got {len(folds)}"
            )
        for c in cfg.C_times_frames:
            raw = np.zeros(len(y))
            for idx in folds:
                rest = np.setdiff1d(np.arange(len(y)), idx)
                raw[idx] = _raw(_fit(fc8_val[rest], y[rest], c, cfg), fc8_val[idx])
            oos[c] = raw
            gains[c] = _gain(y, raw)
        best = max(cfg.C_times_frames, key=lambda c: gains[c])
        model, n_fit = _fit(fc8_val, y, best, cfg), len(fc8_val)
    model = hinge.calibrate(model, oos[best], event)
    info = {
        "C": best / n_fit,
        "C_times_frames": best,
        "validation_gain_by_C": {f"{c:g}": float(g) for c, g in gains.items()},
        "event_rate": float(event.mean()),
    }
    return model, oos[best], info


# ---------------------------------------------------------------------------------------------
# Introspection + confidence.


def _features(raw, confidence, cap):
    """(raw, log confidence) with the log confidence at most ``cap``: a perception without an
    estimate has confidence +inf ("no confidence at all", the VO on an empty map), which
    ranks above every finite value, as the cap does."""
    conf = np.log(np.maximum(np.asarray(confidence, np.float64), 1e-12))
    return np.stack([np.asarray(raw, np.float64), np.minimum(conf, cap)], -1)


def _log_cap(confidence) -> float:
    """1 above the largest finite log confidence (0 if none is finite)."""
    conf = np.log(np.maximum(np.asarray(confidence, np.float64), 1e-12))
    finite = conf[np.isfinite(conf)]
    return float(finite.max() + 1.0) if len(finite) else 0.0


def fit_combination(
    raw_val: np.ndarray, confidence_val: np.ndarray, event_val: np.ndarray, *, l2: float = 1e-3
) -> dict[str, np.ndarray]:
    """Logistic regression of the failure event on (raw introspection score, log confidence),
    standardised, by Newton's method with an ``l2`` penalty on the weights (not the bias);
    returns ``{"mean", "scale", "w", "b", "cap"}`` for :func:`combination_score` (``cap``: the
    log confidence given to an infinite confidence, from the validation frames)."""
    cap = _log_cap(confidence_val)
    x = _features(raw_val, confidence_val, cap)
    e = np.asarray(event_val, np.float64)
    mean, scale = x.mean(0), x.std(0)
    scale = np.where(scale > 0, scale, 1.0)
    z = np.concatenate([(x - mean) / scale, np.ones((len(x), 1))], 1)
    theta = np.zeros(3)
    reg = np.diag([l2 * len(x), l2 * len(x), 0.0])
    for _ in range(50):
        p = 1.0 / (1.0 + np.exp(-z @ theta))
        grad = z.T @ (p - e) + reg @ theta
        hess = (z * (p * (1 - p))[:, None]).T @ z + reg + 1e-9 * np.eye(3)
        step = np.linalg.solve(hess, grad)
        theta -= step
        if np.max(np.abs(step)) < 1e-10:
            break
    return {
        "mean": mean, "scale": scale, "w": theta[:2], "b": np.asarray(theta[2]),
        "cap": np.asarray(cap),
    }  # fmt: skip


def combination_score(params: Mapping[str, np.ndarray], raw, confidence) -> np.ndarray:
    """float64 (N,) probability of the failure event from :func:`fit_combination`'s fit."""
    x = (_features(raw, confidence, float(params["cap"])) - params["mean"]) / params["scale"]
    return 1.0 / (1.0 + np.exp(-(x @ params["w"] + params["b"])))


# ---------------------------------------------------------------------------------------------
# The test report.


def report(
    errors: Mapping[str, np.ndarray],
    scores: Mapping[str, np.ndarray],
    groups: np.ndarray,
    cfg,
    *,
    seed: int = 0,
) -> dict[str, Any]:
    """Gains with bootstrap intervals on the test frames.

    Args:
      errors: ``{error name: (N,)}`` (NaN where undefined: those frames are left out of that
        error's figures).
      scores: ``{score name: (N,) or (S, N)}`` failure scores, higher = more likely to fail;
        with S rows (e.g. one per training seed) each statistic and the AUROC are the mean of
        the rows' (every row on the same resample).
      groups: (N,) the test sequence of each frame (the bootstrap resamples sequences).
      cfg: ``rejection_rates``, ``bootstrap``, ``efr_points``.
    Returns:
      ``{error: {"frames", "sequences", "mean_error", "scores": {score: {"full": {"value",
      "low", "high", ...}, "r0.1": ..., "auroc": float}}}}``.
    """
    out: dict[str, Any] = {}
    for ename, err in errors.items():
        err = np.asarray(err, np.float64)
        ok = np.isfinite(err)
        e, g = err[ok], np.asarray(groups)[ok]
        res: dict[str, Any] = {
            "frames": int(ok.sum()),
            "sequences": len(np.unique(g)),
            "mean_error": float(e.mean()) if len(e) else float("nan"),
            "scores": {},
        }
        if len(e) < 2 or np.all(e == e[0]):
            out[ename] = res
            continue
        fail = e > np.median(e)
        for sname, sc in scores.items():
            rows = np.atleast_2d(np.asarray(sc, np.float64))[:, ok]

            def stat(idx, rows=rows, e=e):
                per = [
                    M.score_gains(
                        e[idx], s[idx], rates=cfg.rejection_rates, num_points=cfg.efr_points
                    )
                    for s in rows
                ]
                return {k: float(np.mean([p[k] for p in per])) for k in per[0]}

            r = M.bootstrap_groups(g, stat, num_samples=cfg.bootstrap, seed=seed)
            one_class = fail.all() or not fail.any()
            r["auroc"] = None if one_class else float(np.mean([M.auroc(fail, s) for s in rows]))
            res["scores"][sname] = r
        out[ename] = res
    return out


def bootstrap_curve(
    errors: np.ndarray, scores: np.ndarray, groups: np.ndarray, cfg, *, seed: int = 0
) -> tuple[np.ndarray, ...]:
    """``(failure_rate, mean_error, low, high)``: the EFR curve of ``scores`` and its pointwise
    95 % band from ``cfg.bootstrap`` resamples of the groups (NaN errors left out)."""
    e = np.asarray(errors, np.float64)
    ok = np.isfinite(e)
    e, s, g = e[ok], np.asarray(scores, np.float64)[ok], np.asarray(groups)[ok]
    fr, mean = M.efr_curve(e, s, num_points=cfg.efr_points)
    names, inv = np.unique(g, return_inverse=True)
    members = [np.flatnonzero(inv == k) for k in range(len(names))]
    rng = np.random.default_rng(seed)
    draws = []
    for _ in range(cfg.bootstrap):
        idx = np.concatenate([members[k] for k in rng.integers(len(members), size=len(members))])
        draws.append(M.efr_curve(e[idx], s[idx], num_points=cfg.efr_points)[1])
    if not draws:
        return fr, mean, mean, mean
    lo, hi = np.quantile(np.stack(draws), [0.025, 0.975], axis=0)
    return fr, mean, lo, hi


def reliability(score: np.ndarray, event: np.ndarray, bins: int = 10) -> dict[str, list]:
    """Reliability diagram data: per score bin ([0, 1] in ``bins`` equal bins) the mean score,
    the observed event frequency and the frame count (empty bins left out)."""
    s = np.clip(np.asarray(score, np.float64), 0.0, 1.0)
    ev = np.asarray(event, np.float64)
    k = np.minimum((s * bins).astype(int), bins - 1)
    rows = {"score": [], "frequency": [], "frames": []}
    for j in range(bins):
        m = k == j
        if m.any():
            rows["score"].append(float(s[m].mean()))
            rows["frequency"].append(float(ev[m].mean()))
            rows["frames"].append(int(m.sum()))
    return rows


def calibration_error(rows: dict[str, list]) -> float:
    """Expected calibration error of :func:`reliability`'s rows: the frame-weighted mean of
    ``|mean score - event frequency|`` over the bins (0 with no frames)."""
    n = np.asarray(rows["frames"], np.float64)
    gap = np.abs(np.asarray(rows["score"], np.float64) - np.asarray(rows["frequency"], np.float64))
    return float(np.sum(n * gap) / n.sum()) if n.sum() > 0 else 0.0
