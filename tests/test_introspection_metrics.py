"""Evaluation metrics against direct loops, random permutations, hand examples and sklearn."""

import itertools
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from sklearn.metrics import roc_auc_score

from introspect_jax.introspection import metrics as M


def _errors(n=200, seed=0):
    return np.random.default_rng(seed).exponential(size=n)


def _score_sets(e, seed=1):
    rng = np.random.default_rng(seed)
    n = e.shape[0]
    return {
        "random": rng.random(n),
        "noisy": e + rng.normal(scale=0.5, size=n),
        "anti": -e,
        "constant": np.zeros(n),
        "discrete": rng.integers(0, 4, n).astype(float),
        "infinite": np.where(rng.random(n) < 0.1, np.inf, e),
    }


# --------------------------------------------------------------------------------------------
# Error vs failure rate.


def test_oracle_matches_direct_computation_and_bounds_all_curves():
    e = _errors()
    n = e.shape[0]
    rate, oracle = M.oracle_curve(e, num_points=101)  # r N = 2k: whole frames only
    s = np.sort(e)
    direct = [s[: n - 2 * k].mean() for k in range(100)] + [s[0]]  # r = 1: the last frame
    # float64 means of <= 200 positive errors (no cancellation), summed in another order:
    # <= 200 eps ~ 4e-14 relative; the same for the 1e-12 slacks and rtols in this file.
    np.testing.assert_allclose(oracle, direct, rtol=1e-12)
    np.testing.assert_array_equal(rate, np.linspace(0, 1, 101))
    for name, sc in _score_sets(e).items():
        _, curve = M.efr_curve(e, sc, num_points=101)
        assert np.all(oracle <= curve + 1e-12), name
    # Also at failure rates that cut frames fractionally.
    _, oracle_f = M.oracle_curve(e, num_points=37)
    for name, sc in _score_sets(e).items():
        assert np.all(oracle_f <= M.efr_curve(e, sc, num_points=37)[1] + 1e-12), name


def test_constant_scores_give_the_chance_curve():
    e = _errors(n=173)
    rate, flat = M.efr_curve(e, np.full(e.shape, 3.0), num_points=57)
    rate_c, chance = M.chance_curve(e, num_points=57)
    np.testing.assert_array_equal(rate, rate_c)
    np.testing.assert_allclose(flat, np.full(57, e.mean()), rtol=1e-12)
    np.testing.assert_allclose(chance, np.full(57, e.mean()), rtol=1e-15)  # the same np.mean


def test_random_scores_average_to_chance():
    e = _errors(n=100, seed=3)
    rng = np.random.default_rng(4)
    m = 3000
    curves = np.stack([M.efr_curve(e, rng.permutation(100), num_points=21)[1] for _ in range(m)])
    kept = np.maximum((1 - np.linspace(0, 1, 21)) * 100, 1)
    # Standard error of the mean of `kept` frames drawn without replacement, over m draws.
    se = e.std() / np.sqrt(kept) * np.sqrt(np.maximum(1 - kept / 100, 1 / 100)) / np.sqrt(m)
    # 5 standard errors (seeded: the same draws everywhere); 1e-12 for float64 rounding at r=0.
    assert np.all(np.abs(curves.mean(0) - e.mean()) < 5 * se + 1e-12)
    assert np.abs(curves.mean(0) - e.mean()).max() > 0  # it is an average, not the formula


def test_ties_are_rejected_proportionally_by_hand():
    e = np.array([1.0, 2.0, 3.0, 4.0])
    s = np.array([0.0, 1.0, 1.0, 2.0])
    rate, curve = M.efr_curve(e, s, num_points=9)
    # r=0: all; 1/8 (0.5 frame): half of the 4; 1/4: the 4 out; 3/8: the 4 and a quarter of
    # each of 2 and 3; 1/2: half of each; 3/4: both out; r=1: the last frame, 1.
    expected = [
        10 / 4,
        (10 - 0.5 * 4) / 3.5,
        6 / 3,
        (6 - 0.25 * 5) / 2.5,
        (6 - 0.5 * 5) / 2,
        (6 - 0.75 * 5) / 1.5,
        1.0,
        1.0,
        1.0,
    ]
    np.testing.assert_allclose(curve, expected, rtol=1e-12)
    np.testing.assert_allclose(rate, np.linspace(0, 1, 9))


def test_ties_equal_the_average_over_all_tie_breaks():
    e = np.array([0.3, 1.2, 0.7, 2.0, 0.1, 0.9])
    s = np.array([1.0, 2.0, 2.0, 2.0, 0.0, 1.0])
    _, tied = M.efr_curve(e, s, num_points=7)  # r N integer: no fractional frame
    groups = [np.flatnonzero(s == v) for v in np.unique(s)]
    curves = []
    for perms in itertools.product(*[itertools.permutations(g) for g in groups]):
        jitter = np.zeros(6)
        for p in perms:
            jitter[list(p)] = np.arange(len(p)) * 1e-3
        curves.append(M.efr_curve(e, s + jitter, num_points=7)[1])
    np.testing.assert_allclose(tied, np.mean(curves, axis=0), rtol=1e-12)


def test_area_and_normalised_gain():
    e = _errors()
    sc = _score_sets(e)
    oracle = M.curve_area(*M.oracle_curve(e))
    chance = M.curve_area(*M.chance_curve(e))
    assert chance == pytest.approx(e.mean(), rel=1e-12)  # flat curve over [0, 1]
    x = np.linspace(0, 1, 11)
    assert M.curve_area(x, x**2) == pytest.approx(np.trapezoid(x**2, x), rel=1e-12)
    assert M.normalised_gain(oracle, chance, oracle) == 1.0
    assert M.normalised_gain(chance, chance, oracle) == 0.0
    noisy = M.curve_area(*M.efr_curve(e, sc["noisy"]))
    assert 0 < M.normalised_gain(noisy, chance, oracle) < 1
    assert M.normalised_gain(M.curve_area(*M.efr_curve(e, sc["anti"])), chance, oracle) < 0
    assert np.isnan(M.normalised_gain(1.0, 1.0, 1.0))


# --------------------------------------------------------------------------------------------
# Risk-coverage.


def _aurc_loop(losses, confidence):
    order = np.argsort(-confidence, kind="stable")
    total, risks = 0.0, []
    for i, j in enumerate(order, start=1):
        total += losses[j]
        risks.append(total / i)
    return np.mean(risks), np.array(risks)


def test_aurc_against_direct_loop():
    rng = np.random.default_rng(7)
    e = rng.exponential(size=150)
    conf = -e + rng.normal(scale=0.7, size=150)  # no ties
    ref, risks = _aurc_loop(e, conf)
    cov, risk = M.risk_coverage(e, conf, scores_are="confidence")
    np.testing.assert_allclose(risk, risks, rtol=1e-12)
    np.testing.assert_allclose(cov, np.arange(1, 151) / 150)
    assert M.aurc(e, conf, scores_are="confidence") == pytest.approx(ref, rel=1e-12)
    assert M.aurc(e, -conf) == pytest.approx(ref, rel=1e-12)  # as failure scores
    # 0-1 losses too.
    f = (e > 1.0).astype(float)
    assert M.aurc(f, conf, scores_are="confidence") == pytest.approx(
        _aurc_loop(f, conf)[0], rel=1e-12
    )


def test_e_aurc_nonnegative_and_zero_for_oracle():
    e = _errors(seed=9)
    for name, sc in _score_sets(e).items():
        assert M.e_aurc(e, sc) >= -1e-12, name
    assert M.e_aurc(e, e) == 0.0  # the AURC minus itself, computed the same way: exactly 0
    assert M.e_aurc(e, -e) > 0
    # For 0-1 losses the optimal AURC approaches r + (1 - r) ln(1 - r) (Geifman et al. 2019).
    rng = np.random.default_rng(10)
    f = (rng.random(20000) < 0.3).astype(float)
    r = f.mean()
    # The formula is the n -> infinity limit: O(1/n) off at n = 20000 (7e-6 here).
    assert M.aurc(f, f) == pytest.approx(r + (1 - r) * np.log(1 - r), abs=2e-3)
    # Random scores: AURC about the error rate, E-AURC about r - optimal. A statistical bound:
    # the early risks (few frames) scatter by ~sqrt(r (1 - r) / i); 6e-4 off here (seeded).
    assert M.aurc(f, rng.random(20000)) == pytest.approx(r, abs=0.02)


# --------------------------------------------------------------------------------------------
# AUROC.


@pytest.mark.parametrize("kind", ["continuous", "ties", "constant"])
def test_auroc_matches_sklearn(kind):
    rng = np.random.default_rng(11)
    n = 300
    fail = rng.random(n) < 0.35
    if kind == "continuous":
        s = fail + rng.normal(size=n)
    elif kind == "ties":
        s = np.clip(np.round(fail + rng.normal(size=n)), -1, 2)  # four tied levels
    else:
        s = np.ones(n)
    ours = M.auroc(fail, s)
    # Both: float64 ratios of pair counts (~1e5 pairs), exact up to ~1e-16 rounding.
    assert ours == pytest.approx(roc_auc_score(fail, s), abs=1e-12)
    if kind == "constant":
        assert ours == 0.5


def test_auroc_inf_scores_and_one_class():
    rng = np.random.default_rng(12)
    fail = rng.random(100) < 0.5
    s = fail + rng.normal(size=100)
    s_inf = np.where(s > 1.5, np.inf, s)
    s_big = np.where(s > 1.5, 1e9, s)
    assert M.auroc(fail, s_inf) == pytest.approx(roc_auc_score(fail, s_big), abs=1e-12)
    with pytest.raises(ValueError, match="both failing and non-failing"):
        M.auroc(np.zeros(10), np.arange(10.0))


# --------------------------------------------------------------------------------------------
# The perception's own confidence.


def _baseline_loop(var, valid):
    out = np.empty(var.shape[0], np.float64)
    for i in range(var.shape[0]):
        vals = [
            var[i, r, c] for r in range(var.shape[1]) for c in range(var.shape[2]) if valid[i, r, c]
        ]
        out[i] = np.mean(vals) if vals else np.inf
    return out


def test_confidence_baseline_against_loop_jit_vmap():
    rng = np.random.default_rng(13)
    var = rng.exponential(scale=1e-3, size=(5, 6, 7)).astype(np.float32)
    var[rng.random(var.shape) < 0.4] = 0.0  # not estimated
    var[0, 0, 0] = np.nan
    var[1, 2, 3] = np.inf
    var[4] = 0.0  # a frame with nothing estimated
    default_valid = np.isfinite(var) & (var > 0)
    ref = _baseline_loop(var, default_valid)
    assert np.isinf(ref[4])
    eager = np.asarray(M.confidence_baseline(var))
    # float32 means of <= 42 positive values (no cancellation) against float64 loops: the sum
    # rounds by <= 42 eps/2 ~ 2.5e-6 relative, whatever the order (jit, vmap).
    np.testing.assert_allclose(eager, ref, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(jax.jit(M.confidence_baseline)(var)), ref, rtol=1e-5)
    per_frame = jax.vmap(M.confidence_baseline)(jnp.asarray(var))
    np.testing.assert_allclose(np.asarray(per_frame), ref, rtol=1e-5)
    # An explicit mask, also under vmap with the mask batched.
    mask = rng.random(var.shape) < 0.5
    ref_m = _baseline_loop(var, mask & np.isfinite(var))
    got = jax.vmap(M.confidence_baseline)(jnp.asarray(var), jnp.asarray(mask))
    np.testing.assert_allclose(np.asarray(got), ref_m, rtol=1e-5)
    with pytest.raises(ValueError, match="valid must have"):
        M.confidence_baseline(var, mask[:2])


# --------------------------------------------------------------------------------------------
# Summary and validation.


def test_evaluate_scores_summary():
    e = _errors(seed=14)
    sc = _score_sets(e)
    sc["oracle"] = e
    out = M.evaluate_scores(e, sc)
    json.dumps(out, allow_nan=False)  # strictly JSON-serialisable
    assert out["num_frames"] == 200 and out["num_failures"] == 100  # median threshold
    o = out["scores"]["oracle"]
    # float64 areas of the same curves (approx's rel 1e-6 against ~1e-15 rounding); the exact
    # values are exact by construction (x - x, a perfect or all-tied ranking).
    assert o["normalised_gain"] == pytest.approx(1.0) and o["e_aurc"] == 0.0 and o["auroc"] == 1.0
    assert o["area"] == pytest.approx(out["oracle_area"])
    c = out["scores"]["constant"]
    assert c["normalised_gain"] == pytest.approx(0.0, abs=1e-12) and c["auroc"] == 0.5
    assert out["chance_area"] == pytest.approx(e.mean())
    n = out["scores"]["noisy"]
    assert n["area"] == pytest.approx(M.curve_area(*M.efr_curve(e, sc["noisy"])))
    assert n["aurc"] == pytest.approx(M.aurc(e, sc["noisy"]))
    assert n["auroc"] == pytest.approx(roc_auc_score(e > np.median(e), sc["noisy"]))
    # A given threshold; one class only -> AUROC null.
    out2 = M.evaluate_scores(e, {"noisy": sc["noisy"]}, failure_threshold=1e9)
    assert out2["num_failures"] == 0 and out2["scores"]["noisy"]["auroc"] is None


def test_validation_and_nan_policy():
    e = _errors(n=50, seed=15)
    s = np.random.default_rng(16).random(50)
    with pytest.raises(ValueError, match="failure_scores has 49 frames but errors has 50"):
        M.efr_curve(e, s[:49])
    bad = e.copy()
    bad[[3, 7]] = np.nan
    with pytest.raises(ValueError, match="errors has 2 NaN"):
        M.efr_curve(bad, s)
    with pytest.raises(ValueError, match="errors has 2 NaN"):
        M.evaluate_scores(bad, {"s": s})
    s_bad = s.copy()
    s_bad[0] = np.nan
    with pytest.raises(ValueError, match="my_score has 1 NaN"):
        M.evaluate_scores(e, {"my_score": s_bad})
    with pytest.raises(ValueError, match="infinite"):
        M.efr_curve(np.where(np.arange(50) == 0, np.inf, e), s)
    with pytest.raises(ValueError, match="1-D"):
        M.efr_curve(e[None], s[None])
    # omit: the same as dropping those frames by hand, for every score at once.
    keep = ~np.isnan(bad) & ~np.isnan(s_bad)
    np.testing.assert_allclose(
        M.efr_curve(bad, s_bad, nan_policy="omit")[1], M.efr_curve(e[keep], s[keep])[1], rtol=1e-12
    )
    omitted = M.evaluate_scores(bad, {"a": s_bad, "b": s}, nan_policy="omit")
    direct = M.evaluate_scores(e[keep], {"a": s[keep], "b": s[keep]})
    assert omitted == direct  # the same computation on the same frames: equal exactly


def test_calibration_error_matches_sklearn_calibration_curve():
    from sklearn.calibration import calibration_curve

    from introspect_jax.introspection import evaluation as E

    rng = np.random.default_rng(5)
    score = rng.uniform(0, 1, 2000)
    event = rng.uniform(0, 1, 2000) < score**2  # over-confident: a real gap
    rows = E.reliability(score, event, bins=10)
    true, pred = calibration_curve(event, score, n_bins=10, strategy="uniform")
    counts = np.histogram(score, bins=np.linspace(0, 1, 11))[0]
    counts = counts[counts > 0]
    ref = np.sum(counts * np.abs(true - pred)) / counts.sum()
    # float64 means of <= 2000 values: ~1e-15 relative.
    np.testing.assert_allclose(E.calibration_error(rows), ref, rtol=1e-10)
    assert E.calibration_error(E.reliability(np.zeros(0), np.zeros(0, bool))) == 0.0
