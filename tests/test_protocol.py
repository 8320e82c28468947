"""The protocol of the introspection run: calibration out of sample, choices on validation,
intervals by a bootstrap over sequences, gains at rejection rates (introspection.evaluation,
introspection.metrics, models.regressor's calibrated map)."""

from __future__ import annotations

import numpy as np
import pytest

from introspect_jax.introspection import evaluation as E
from introspect_jax.introspection import metrics as M
from introspect_jax.introspection.config import IntrospectionConfig
from introspect_jax.models import regressor as hinge


def test_isotonic_knots_equal_scikit_learn():
    from sklearn.isotonic import IsotonicRegression

    rng = np.random.default_rng(0)
    for n in (1, 2, 7, 300):
        x = np.round(rng.normal(size=n), 1)  # ties
        y = (rng.random(n) < 1 / (1 + np.exp(-2 * x))).astype(float)
        w = rng.uniform(0.5, 2.0, n)
        knots, levels = hinge.isotonic_knots(x, y, w)
        ref = IsotonicRegression(out_of_bounds="clip").fit(x, y, sample_weight=w)
        xt = rng.normal(size=200) * 2
        # The same pooled means (sums of <= 300 terms in another order): ~1e-15.
        np.testing.assert_allclose(np.interp(xt, knots, levels), ref.predict(xt), atol=1e-12)
        assert np.all(np.diff(knots) > 0)


def test_calibrated_score_is_the_event_frequency_and_keeps_the_ranking():
    rng = np.random.default_rng(1)
    raw = rng.normal(size=4000)
    p = 1 / (1 + np.exp(-3 * raw))  # the true event probability given the raw value
    event = rng.random(4000) < p
    model = hinge.from_params({"w": np.zeros(1, np.float32), "b": np.zeros((), np.float32)})
    cal = hinge.calibrate(model, raw, event)
    s = np.asarray(hinge.score_map(cal, raw.astype(np.float32)), np.float64)
    # Increasing in the raw value (the tie-break), so the ranks survive up to float32's
    # resolution (about 3500 distinct values of 4000 here; the isotonic steps alone: ~30).
    order = np.argsort(raw)
    assert np.all(np.diff(s[order]) >= 0) and len(np.unique(s)) > 3000
    # It estimates the probability: binned, within the binomial noise of 400 frames a bin
    # (sd <= 0.025) plus the isotonic fit's own (a pooled step of ~100 frames: <= 0.05).
    bins = np.array_split(order, 10)
    for b in bins:
        assert abs(s[b].mean() - p[b].mean()) < 0.08
    with pytest.raises(ValueError, match="event"):
        hinge.calibrate(model, raw, event * 2.0)


def test_calibrated_map_of_raw_values_float32_cannot_separate_is_finite():
    # A nearly constant regressor: raw values differ below float32's resolution.
    model = hinge.from_params({"w": np.zeros(1, np.float32), "b": np.zeros((), np.float32)})
    raw = 0.3 + np.arange(50) * 1e-10
    cal = hinge.calibrate(model, raw, np.arange(50) % 2)
    assert np.all(np.diff(np.asarray(cal.knots)) > 0)
    s = np.asarray(hinge.score_map(cal, raw.astype(np.float32)))
    assert np.all(np.isfinite(s)) and abs(s.mean() - 0.5) < 0.01


def test_calibration_is_out_of_sample():
    # Features that are pure noise: a regressor fitted on them memorises its training frames.
    # Calibrated on its own (in-sample) raw values it would claim to separate failures; the
    # out-of-fold raw values of the validation folds show it cannot, so the calibrated score
    # is flat near the event rate.
    rng = np.random.default_rng(2)
    n, d = 240, 128
    fc8 = rng.normal(size=(n, d)).astype(np.float32)
    y = rng.random(n).astype(np.float32)  # task failure, unrelated to the features
    groups = np.repeat(np.arange(4), n // 4)
    cfg = IntrospectionConfig(C_times_frames=(50.0,), failure_event=0.5, calibration_folds=4)
    model, raw_oof, info = E.fit_calibrated_regressor(fc8, y, groups, cfg)
    event = y > 0.5
    in_sample = np.asarray(hinge.predict_raw(model, fc8), np.float64)
    # In sample the raw values rank the events well (memorised), out of fold they do not.
    assert M.auroc(event, in_sample) > 0.8
    assert abs(M.auroc(event, raw_oof) - 0.5) < 0.15  # 4 sd of the AUROC of noise, n = 240
    # The calibrated map, fitted on the out-of-fold values, stays near the event rate on new
    # frames: no confident score from memorised features (an in-sample map would spread 0-1).
    s = np.asarray(hinge.predict(model, rng.normal(size=(500, d)).astype(np.float32)))
    assert np.mean(np.abs(s - event.mean()) < 0.3) > 0.8
    in_map = hinge.calibrate(model, in_sample, event)
    s_in = np.asarray(hinge.predict(in_map, rng.normal(size=(500, d)).astype(np.float32)))
    assert np.std(s_in) > 2 * np.std(s)
    assert info["event_rate"] == pytest.approx(event.mean())


def test_c_is_chosen_on_validation_folds_of_whole_sequences():
    rng = np.random.default_rng(3)
    groups = np.repeat(["a", "b", "c", "d", "e"], 30)
    folds = E.sequence_folds(groups, 3)
    assert sorted(np.concatenate(folds).tolist()) == list(range(150))
    for f in folds:  # no sequence is split between folds
        assert all(set(groups[f]).isdisjoint(groups[g]) for g in folds if g is not f)
    # A signal in feature 0: every candidate is scored out of fold; the best one is taken.
    x = rng.normal(size=(150, 8)).astype(np.float32)
    y = np.clip(0.5 + 0.2 * x[:, 0] + 0.05 * rng.normal(size=150), 0, 1).astype(np.float32)
    cfg = IntrospectionConfig(C_times_frames=(1e-4, 5.0), calibration_folds=3)
    _, _, info = E.fit_calibrated_regressor(x, y, groups, cfg)
    gains = info["validation_gain_by_C"]
    assert info["C_times_frames"] == max((1e-4, 5.0), key=lambda c: gains[f"{c:g}"])
    assert gains["5"] > 0.5  # the signal is found out of fold
    assert info["C"] == pytest.approx(5.0 / 150)
    with pytest.raises(ValueError, match="at least 2 validation sequences"):
        E.fit_calibrated_regressor(x, y, np.zeros(150), cfg)


def test_combination_equals_scikit_learn_logistic_regression():
    from sklearn.linear_model import LogisticRegression

    rng = np.random.default_rng(4)
    raw = rng.normal(size=500)
    conf = np.exp(rng.normal(size=500))
    event = rng.random(500) < 1 / (1 + np.exp(-(raw + 0.5 * np.log(conf))))
    params = E.fit_combination(raw, conf, event, l2=1e-3)
    x = np.stack([raw, np.log(conf)], -1)
    z = (x - x.mean(0)) / x.std(0)
    # sklearn's C is the inverse of the penalty on the summed loss: 1 / (l2 n).
    ref = LogisticRegression(C=1 / (1e-3 * 500), tol=1e-12, max_iter=10_000).fit(z, event)
    np.testing.assert_allclose(params["w"], ref.coef_[0], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(params["b"], ref.intercept_[0], rtol=1e-5, atol=1e-6)
    p = E.combination_score(params, raw, conf)
    np.testing.assert_allclose(p, ref.predict_proba(z)[:, 1], atol=1e-6)
    # No estimate at all (the VO on an empty map): confidence +inf, ranked above every finite
    # one (its log at 1 above the largest finite one), never NaN; the same at test time.
    conf_inf = conf.copy()
    conf_inf[:5] = np.inf
    params = E.fit_combination(raw, conf_inf, event, l2=1e-3)
    x = np.stack([raw, np.log(conf_inf)], -1)
    x[:5, 1] = np.log(conf[5:]).max() + 1.0
    z = (x - x.mean(0)) / x.std(0)
    ref = LogisticRegression(C=1 / (1e-3 * 500), tol=1e-12, max_iter=10_000).fit(z, event)
    np.testing.assert_allclose(params["w"], ref.coef_[0], rtol=1e-5, atol=1e-6)
    test_conf = np.array([np.inf, 1e30, 1.0])  # beyond the cap: as the cap
    p = E.combination_score(params, np.zeros(3), test_conf)
    assert np.isfinite(p).all() and p[0] == p[1]


def test_gain_at_rejection_against_a_direct_computation():
    rng = np.random.default_rng(5)
    e = rng.random(100)
    s = e + rng.normal(0, 0.3, 100)
    for r in (0.1, 0.2, 0.3):
        keep = np.argsort(s)[: int(round((1 - r) * 100))]  # r N is an integer: no fraction
        ours = e[keep].mean()
        oracle = np.sort(e)[: len(keep)].mean()
        want = (e.mean() - ours) / (e.mean() - oracle)
        np.testing.assert_allclose(M.gain_at_rejection(e, s, r), want, rtol=1e-12)
    g = M.score_gains(e, e, rates=(0.1,))
    assert g["full"] == pytest.approx(1.0) and g["r0.1"] == pytest.approx(1.0)


def test_bootstrap_resamples_whole_sequences():
    rng = np.random.default_rng(6)
    groups = np.repeat(np.arange(20), 10)
    x = rng.normal(size=200) + np.repeat(rng.normal(size=20), 10)  # correlated within groups
    out = M.bootstrap_groups(groups, lambda i: {"mean": x[i].mean()}, num_samples=2000, seed=0)
    r = out["mean"]
    assert r["value"] == pytest.approx(x.mean()) and r["samples"] == 2000
    # The group means' standard error sets the width (not the frames'): 95 % ~ +-1.96 se.
    se = np.std(x.reshape(20, 10).mean(1), ddof=1) / np.sqrt(20)
    width = r["high"] - r["low"]
    assert 0.75 * 3.92 * se < width < 1.25 * 3.92 * se  # percentile bootstrap, 2000 draws
    # One group: every resample is that group, a zero-width interval.
    one = M.bootstrap_groups(np.zeros(10), lambda i: {"m": x[i].mean()}, num_samples=50)
    assert one["m"]["low"] == one["m"]["high"]


def test_report_gives_intervals_per_error_and_score():
    rng = np.random.default_rng(7)
    groups = np.repeat(np.arange(6), 20)
    err = rng.random(120)
    errors = {"task": err, "depth": np.where(rng.random(120) < 0.1, np.nan, err)}
    scores = {"introspection": err + rng.normal(0, 0.2, 120), "confidence": rng.random(120)}
    cfg = IntrospectionConfig(bootstrap=200)
    rep = E.report(errors, scores, groups, cfg)
    assert rep["task"]["frames"] == 120 and rep["task"]["sequences"] == 6
    assert rep["depth"]["frames"] == int(np.isfinite(errors["depth"]).sum())
    g = rep["task"]["scores"]["introspection"]
    assert g["full"]["low"] <= g["full"]["value"] <= g["full"]["high"]
    assert set(g) == {"full", "r0.1", "r0.2", "r0.3", "auroc"}
    assert g["full"]["value"] > rep["task"]["scores"]["confidence"]["full"]["value"]


def test_an_introspector_written_before_flow_mean_reads_back_as_subtracting(tmp_path):
    import json

    from introspect_jax.introspection.online import INTROSPECTOR_META, read_introspector_config

    meta = IntrospectionConfig().to_dict()
    meta.pop("flow_mean")
    (tmp_path / INTROSPECTOR_META).write_text(json.dumps(meta))
    assert read_introspector_config(tmp_path).flow_mean == "subtract"
    (tmp_path / INTROSPECTOR_META).write_text(IntrospectionConfig().to_json())
    assert read_introspector_config(tmp_path).flow_mean == "keep"
