"""The hinge-loss regressor against scikit-learn's LinearSVR, SciPy's SLSQP and finite differences."""

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from scipy.optimize import minimize
from sklearn.svm import LinearSVR

from introspect_jax.models import regressor as R

N, D = 300, 20


def _objective_np(w, b, x, y, *, C, epsilon, intercept_scaling):
    """liblinear's primal objective in float64 NumPy, written independently of the module."""
    w = np.asarray(w, np.float64)
    b = float(b)
    r = np.asarray(y, np.float64) - (np.asarray(x, np.float64) @ w + b)
    reg = 0.5 * w @ w + (0.0 if intercept_scaling is None else 0.5 * (b / intercept_scaling) ** 2)
    return reg + C * np.maximum(0.0, np.abs(r) - epsilon).sum()


def _data(case, seed=0):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(N, D))
    w = rng.normal(size=D)
    noise = 0.3 * rng.normal(size=N)
    if case == "outliers":  # heavier noise plus 10 % gross outliers
        noise = 1.0 * rng.normal(size=N) + (rng.random(N) < 0.1) * 10.0 * rng.normal(size=N)
    y = x @ w + 0.7 + noise
    return x.astype(np.float32), y.astype(np.float32)


def _sklearn(x, y, *, C, epsilon, intercept_scaling=1.0):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # ConvergenceWarning: we compare objectives anyway
        m = LinearSVR(
            C=C,
            epsilon=epsilon,
            loss="epsilon_insensitive",
            dual=True,
            tol=1e-10,
            max_iter=1_000_000,
            intercept_scaling=intercept_scaling,
            random_state=0,
        ).fit(x.astype(np.float64), y.astype(np.float64))
    return m.coef_, float(m.intercept_[0])


GAPS = {}  # measured relative gaps, printed with -s


@pytest.mark.parametrize("case", ["clean", "outliers"])
@pytest.mark.parametrize("C,intercept_scaling", [(0.1, 1.0), (1.0, 1.0), (10.0, 1.0), (1.0, 10.0)])
def test_fit_matches_sklearn_objective(case, C, intercept_scaling):
    x, y = _data(case)
    eps = 0.1
    w_sk, b_sk = _sklearn(x, y, C=C, epsilon=eps, intercept_scaling=intercept_scaling)
    f_sk = _objective_np(w_sk, b_sk, x, y, C=C, epsilon=eps, intercept_scaling=intercept_scaling)
    p = R.fit_params(x, y, C=C, epsilon=eps, intercept_scaling=intercept_scaling)
    f = _objective_np(p["w"], p["b"], x, y, C=C, epsilon=eps, intercept_scaling=intercept_scaling)
    gap = (f - f_sk) / f_sk
    GAPS[(case, C, intercept_scaling)] = gap
    print(f"{case} C={C} s={intercept_scaling}: ours {f:.6f} sklearn {f_sk:.6f} gap {gap:+.2e}")
    # The fit minimises a Huber-smoothed hinge (final smoothing mu = 1e-4 (std y + eps)): its
    # exact objective may sit up to C N mu / 2 (<= 2e-3 relative here) above the optimum, plus
    # the solvers' stopping; measured <= 6e-5 (printed with -s). The same 1% in the fits below.
    assert abs(gap) < 0.01
    # The module's objective is the same formula, in float32: 300 nonnegative terms, residuals
    # ~1e-6 off each: ~sqrt(N) eps ~ 1e-6 relative (<= 3e-7 measured).
    assert float(
        R.svr_objective(p, x, y, C=C, epsilon=eps, intercept_scaling=intercept_scaling)
    ) == (pytest.approx(f, rel=1e-5))


def test_fit_standardized_matches_sklearn_after_scaling():
    rng = np.random.default_rng(3)
    x = (rng.normal(size=(N, D)) * rng.uniform(0.1, 30.0, D) + rng.normal(size=D) * 50).astype(
        np.float32
    )
    y = ((x - x.mean(0)) / x.std(0) @ rng.normal(size=D) + 2.0 + 0.5 * rng.normal(size=N)).astype(
        np.float32
    )
    model = R.fit_hinge_regressor(x, y, C=1.0, epsilon=0.1)
    xs = (x.astype(np.float64) - x.mean(0)) / x.std(0)  # StandardScaler
    w_sk, b_sk = _sklearn(xs, y, C=1.0, epsilon=0.1)
    f_sk = _objective_np(w_sk, b_sk, xs, y, C=1.0, epsilon=0.1, intercept_scaling=1.0)
    f = _objective_np(
        model.params["w"], model.params["b"], xs, y, C=1.0, epsilon=0.1, intercept_scaling=1.0
    )
    print(f"standardised: ours {f:.6f} sklearn {f_sk:.6f} gap {(f - f_sk) / f_sk:+.2e}")
    assert abs(f - f_sk) / f_sk < 0.01
    assert float(model.objective) == pytest.approx(f, rel=1e-4)
    # Predictions on raw features use the stored standardisation: float32 (x - mean) / scale
    # with |mean| <~ 150 and scale >= 0.1 puts ~2e-5 in a feature, ~1e-4 over 20 features.
    np.testing.assert_allclose(
        np.asarray(R.predict_raw(model, x)),
        xs @ np.asarray(model.params["w"]) + float(model.params["b"]),
        rtol=1e-4,
        atol=1e-3,
    )


def test_fit_free_intercept_matches_slsqp():
    """intercept_scaling=None (unpenalised b): sklearn cannot do it; SciPy's SLSQP on the QP can."""
    rng = np.random.default_rng(1)
    n, d, C, eps = 80, 5, 1.0, 0.1
    x = rng.normal(size=(n, d))
    y = x @ rng.normal(size=d) + 3.0 + rng.normal(size=n)
    # min 0.5|w|^2 + C sum xi  s.t.  |y - A [w; b]| <= eps + xi, xi >= 0, over v = [w, b, xi].
    a = np.hstack([x, np.ones((n, 1))])
    g = np.vstack([np.hstack([-a, -np.eye(n)]), np.hstack([a, -np.eye(n)])])
    h = np.concatenate([eps - y, eps + y])
    v0 = np.concatenate([np.zeros(d + 1), np.abs(y) + 1.0])
    res = minimize(
        lambda v: 0.5 * v[:d] @ v[:d] + C * v[d + 1 :].sum(),
        v0,
        jac=lambda v: np.concatenate([v[:d], [0.0], np.full(n, C)]),
        constraints=[{"type": "ineq", "fun": lambda v: h - g @ v, "jac": lambda v: -g}],
        bounds=[(None, None)] * (d + 1) + [(0, None)] * n,
        method="SLSQP",
        options={"maxiter": 1000, "ftol": 1e-12},
    )
    assert res.success
    f_ref = _objective_np(res.x[:d], res.x[d], x, y, C=C, epsilon=eps, intercept_scaling=None)
    p = R.fit_params(
        x.astype(np.float32), y.astype(np.float32), C=C, epsilon=eps, intercept_scaling=None
    )
    f = _objective_np(p["w"], p["b"], x, y, C=C, epsilon=eps, intercept_scaling=None)
    print(f"free intercept: ours {f:.6f} SLSQP {f_ref:.6f} gap {(f - f_ref) / f_ref:+.2e}")
    assert abs(f - f_ref) / f_ref < 0.01
    # The free-intercept problem is a different one: sklearn's penalised-intercept solution
    # (its b shrunk towards 0 from ~3) is clearly worse on this objective.
    w_sk, b_sk = _sklearn(x, y, C=C, epsilon=eps, intercept_scaling=1.0)
    f_sk = _objective_np(w_sk, b_sk, x, y, C=C, epsilon=eps, intercept_scaling=None)
    assert f_sk > f_ref * 1.001 and abs(b_sk - float(p["b"])) > 1e-2


# --------------------------------------------------------------------------------------------
# Gradients.


def _fd_grad(f, x, h=1e-6):
    x = np.asarray(x, np.float64)
    g = np.zeros_like(x)
    for i in np.ndindex(x.shape):
        e = np.zeros_like(x)
        e[i] = h
        g[i] = (f(x + e) - f(x - e)) / (2 * h)
    return g


@pytest.mark.parametrize("which", ["svr_objective", "hinge_loss", "hinge_loss_smoothed"])
@pytest.mark.parametrize("intercept_scaling", [1.0, None])
def test_gradients_match_finite_differences(which, intercept_scaling):
    rng = np.random.default_rng(5)
    n, d, eps = 12, 4, 0.3
    with jax.enable_x64(True):
        x = rng.normal(size=(n, d))
        w = rng.normal(size=d)
        b = 0.4
        y = x @ w + b + rng.normal(size=n)
        u = np.abs(y - x @ w - b) - eps
        assert np.min(np.abs(u)) > 1e-3 and np.min(np.abs(u - 0.5)) > 1e-3  # away from kinks
        kw = {"C": 2.0, "epsilon": eps, "intercept_scaling": intercept_scaling}
        if which == "svr_objective":
            fn = lambda p, x: R.svr_objective(p, x, y, **kw)
        elif which == "hinge_loss":
            fn = lambda p, x: R.hinge_loss(p, x, y, **kw)
        else:
            fn = lambda p, x: R.hinge_loss(p, x, y, smoothing=0.5, **kw)
        fn = jax.jit(fn)
        params = {"w": jnp.asarray(w), "b": jnp.asarray(b)}
        gp, gx = jax.grad(fn, argnums=(0, 1))(params, jnp.asarray(x))
        assert gx.dtype == jnp.float64
        fd_w = _fd_grad(lambda w_: float(fn({"w": jnp.asarray(w_), "b": params["b"]}, x)), w)
        fd_b = _fd_grad(
            lambda b_: float(fn({"w": params["w"], "b": jnp.asarray(b_)}, x)), np.array(b)
        )
        fd_x = _fd_grad(lambda x_: float(fn(params, jnp.asarray(x_))), x)
        # float64, away from kinks, pieces at most quadratic (central differences exact): only
        # round-off, eps |f| / h ~ 3e-9 for |f| <~ 30 and h = 1e-6.
        np.testing.assert_allclose(np.asarray(gp["w"]), fd_w, rtol=1e-6, atol=1e-8)
        np.testing.assert_allclose(float(gp["b"]), fd_b, rtol=1e-6, atol=1e-8)
        np.testing.assert_allclose(np.asarray(gx), fd_x, rtol=1e-6, atol=1e-8)
        assert np.count_nonzero(np.abs(fd_x) > 1e-3) >= n * d // 2  # not trivially zero


def test_subgradient_at_the_kink_is_zero():
    # |r| == epsilon exactly (representable values): the gradient is the inside-tube one, 0.
    x = jnp.zeros((3, 2), jnp.float32)
    y = jnp.array([0.5, -0.5, 0.5], jnp.float32)
    g = jax.grad(lambda p: R.svr_objective(p, x, y, C=1.0, epsilon=0.5, intercept_scaling=None))(
        R.init_params(2)
    )
    assert float(g["b"]) == 0.0 and np.all(np.asarray(g["w"]) == 0.0)
    # epsilon = 0 and r = 0: |r| has no NaN gradient, and it is 0.
    g0 = jax.grad(lambda b: jnp.sum(R.epsilon_insensitive(b - jnp.zeros(3), epsilon=0.0)))(0.0)
    assert float(g0) == 0.0
    # Just outside the tube the slope is -C per frame (d/db of |y - b| for y > b).
    g1 = jax.grad(lambda p: R.svr_objective(p, x, y, C=1.0, epsilon=0.25, intercept_scaling=None))(
        R.init_params(2)
    )
    assert float(g1["b"]) == pytest.approx(-1.0)  # two frames pull up, one down


def test_smoothed_loss_bounds():
    r = jnp.linspace(-3.0, 3.0, 601)
    exact = R.epsilon_insensitive(r, epsilon=0.5)
    smooth = R.epsilon_insensitive(r, epsilon=0.5, smoothing=0.2)
    # Slack for float32 rounding of values <= 2.5 (ulp 2.4e-7): the bounds are equalities
    # where |r| <= epsilon (both 0) and beyond the smoothing band (exact - smooth = 0.2 / 2).
    assert np.all(np.asarray(smooth) <= np.asarray(exact) + 1e-7)
    assert np.all(np.asarray(exact - smooth) <= 0.1 + 1e-6)


# --------------------------------------------------------------------------------------------
# jit, vmap, joint training.


def test_loss_jit_and_vmap_over_targets():
    rng = np.random.default_rng(2)
    x = jnp.asarray(rng.normal(size=(50, 6)), jnp.float32)
    ys = jnp.asarray(rng.normal(size=(4, 50)), jnp.float32)
    p = {"w": jnp.asarray(rng.normal(size=6), jnp.float32), "b": jnp.float32(0.2)}
    f = lambda y: R.hinge_loss(p, x, y, C=1.0, epsilon=0.1)
    eager = np.array([float(f(y)) for y in ys])
    # Other programs (vmap, jit) may sum the 50 nonnegative terms in another order: <= 50 eps/2
    # = 3e-6 relative, plus ~1e-6 from each residual's rounding.
    np.testing.assert_allclose(np.asarray(jax.jit(jax.vmap(f))(ys)), eager, rtol=1e-5)
    np.testing.assert_allclose(float(jax.jit(f)(ys[0])), eager[0], rtol=1e-5)
    # hinge_loss is svr_objective / (C N).
    so = float(R.svr_objective(p, x, ys[0], C=3.0, epsilon=0.1))
    # The same sum, scaled differently: a few roundings (~3e-7).
    assert float(R.hinge_loss(p, x, ys[0], C=3.0, epsilon=0.1)) == pytest.approx(
        so / (3.0 * 50), rel=1e-6
    )
    # A mask drops frames: the same as slicing them away. A 50-term (20 zeros) and a 30-term
    # sum reduce in other orders: <= 30 eps/2 ~ 2e-6 relative.
    mask = jnp.arange(50) < 30
    assert float(R.hinge_loss(p, x, ys[0], C=1.0, epsilon=0.1, mask=mask)) == pytest.approx(
        float(R.hinge_loss(p, x[:30], ys[0, :30], C=1.0, epsilon=0.1)), rel=1e-5
    )


def test_fit_params_vmap_over_targets():
    rng = np.random.default_rng(4)
    x = rng.normal(size=(60, 5)).astype(np.float32)
    ys = (rng.normal(size=(3, 5)) @ x.T + 0.2 * rng.normal(size=(3, 60))).astype(np.float32)
    kw = {"C": 1.0, "epsilon": 0.1, "steps": 300, "refine_steps": 300}
    batched = jax.vmap(lambda y: R.fit_params(x, y, **kw))(jnp.asarray(ys))
    for i in range(3):
        f_b = _objective_np(
            batched["w"][i], batched["b"][i], x, ys[i], C=1.0, epsilon=0.1, intercept_scaling=1.0
        )
        w_sk, b_sk = _sklearn(x, ys[i], C=1.0, epsilon=0.1)
        f_sk = _objective_np(w_sk, b_sk, x, ys[i], C=1.0, epsilon=0.1, intercept_scaling=1.0)
        assert abs(f_b - f_sk) / f_sk < 0.01


def test_hinge_loss_in_a_jitted_joint_train_step():
    """Gradients flow through the regressor into a (toy) feature extractor, inside one jit."""
    rng = np.random.default_rng(6)
    inputs = jnp.asarray(rng.normal(size=(64, 8)), jnp.float32)
    targets = jnp.asarray(np.tanh(np.asarray(inputs) @ rng.normal(size=8)), jnp.float32)
    head = {"w": jnp.asarray(0.1 * rng.normal(size=6), jnp.float32), "b": jnp.float32(0.0)}
    params = {"net": jnp.asarray(0.3 * rng.normal(size=(8, 6)), jnp.float32), "head": head}
    opt = optax.adam(1e-2)

    def loss_fn(p):
        feats = jnp.tanh(inputs @ p["net"])
        return R.hinge_loss(p["head"], feats, targets, C=10.0, epsilon=0.05, smoothing=0.01)

    @jax.jit
    def step(p, st):
        loss, g = jax.value_and_grad(loss_fn)(p)
        upd, st = opt.update(g, st, p)
        return optax.apply_updates(p, upd), st, loss, g

    st = opt.init(params)
    p, st, loss0, g = step(params, st)
    assert float(jnp.abs(g["net"]).max()) > 0 and np.isfinite(float(loss0))
    for _ in range(200):
        p, st, loss, _ = step(p, st)
    assert float(loss) < 0.5 * float(loss0)


# --------------------------------------------------------------------------------------------
# The fitted model: score map, pytree, errors.


@pytest.fixture(scope="module")
def fitted():
    x, y = _data("clean", seed=7)
    return R.fit_hinge_regressor(x, y, C=1.0, epsilon=0.1), x, y


def test_cdf_score_map_range_and_monotone(fitted):
    model, x, _ = fitted
    raw_train = np.asarray(R.predict_raw(model, x))
    grid = jnp.linspace(raw_train.min() - 50.0, raw_train.max() + 50.0, 20001)
    s = np.asarray(R.score_map(model, grid))
    assert s.dtype == np.float32 and np.all((s >= 0) & (s <= 1))
    assert np.all(np.diff(s) >= 0)
    inside = (np.asarray(grid) > raw_train.min()) & (np.asarray(grid) < raw_train.max())
    assert np.all(np.diff(s[inside]) > 0)  # strictly increasing over the training range
    assert s[0] < 1e-3 and s[-1] > 1 - 1e-3
    # It is the empirical CDF of the training predictions (to within the knot spacing).
    ecdf = (np.argsort(np.argsort(raw_train)) + 0.5) / raw_train.shape[0]
    assert np.abs(np.asarray(R.predict(model, x)) - ecdf).max() < 1.5 / (model.knots.shape[0] - 1)
    # Rankings of the raw values survive, also off the training set.
    rng = np.random.default_rng(8)
    xt = (2.0 * rng.normal(size=(500, D))).astype(np.float32)
    raw, sc = np.asarray(R.predict_raw(model, xt)), np.asarray(R.predict(model, xt))
    o = np.argsort(raw)
    assert np.all(np.diff(sc[o]) >= 0)


def test_clip_score_map(fitted):
    _, x, y = fitted
    model = R.fit_hinge_regressor(x, y, score_map="clip")
    raw = np.asarray(R.predict_raw(model, x))
    assert raw.min() < 0 and raw.max() > 1  # the clip is exercised
    # predict and predict_raw are separate XLA programs; raw is a 20-term float32 dot with
    # sum|x w| <= 25: <= 20 eps/2 * 25 = 3e-5 apart in the worst order (the clip is exact).
    np.testing.assert_allclose(np.asarray(R.predict(model, x)), np.clip(raw, 0, 1), atol=3e-5)


def test_model_is_a_pytree_under_jit(fitted):
    model, x, _ = fitted
    leaves = jax.tree_util.tree_leaves(model)
    assert all(isinstance(leaf, jax.Array) for leaf in leaves)
    # Another program (vmap: a dot per frame) may round raw by up to 3e-5 (see
    # test_clip_score_map); the CDF map's slope is <= 0.17, so scores move by <= 5e-6.
    np.testing.assert_allclose(
        np.asarray(jax.jit(R.predict)(model, x)),
        np.asarray(R.predict(model, x)),
        rtol=1e-6,
        atol=5e-6,
    )
    per_frame = jax.vmap(R.predict, in_axes=(None, 0))(model, jnp.asarray(x[:7]))
    np.testing.assert_allclose(
        np.asarray(per_frame), np.asarray(R.predict(model, x[:7])), rtol=1e-6, atol=5e-6
    )


def test_from_params_and_state_round_trip(fitted):
    from flax import serialization

    model, x, _ = fitted
    blob = serialization.msgpack_serialize({"r": R.to_state(model)})
    back = R.from_state(serialization.msgpack_restore(blob)["r"])
    assert back.score_map == "cdf"
    # msgpack keeps the float32 leaves bit for bit; the same program on them: exact.
    np.testing.assert_array_equal(np.asarray(R.predict(back, x)), np.asarray(R.predict(model, x)))
    # Jointly trained params without training features: the "clip" map, also as a bare dict.
    raw = R.from_params(model.params)
    assert raw.score_map == "clip" and raw.knots.shape == (0,)
    expect = np.clip(x @ np.asarray(model.params["w"]) + float(model.params["b"]), 0, 1)
    # numpy's float32 matmul vs XLA's dot: 20 terms, sum|x w| <= 25: <= 3e-5 in the worst order.
    np.testing.assert_allclose(np.asarray(R.predict(raw, x)), expect, rtol=1e-5, atol=3e-5)
    np.testing.assert_allclose(np.asarray(R.predict(model.params, x)), expect, rtol=1e-5, atol=3e-5)
    back_raw = R.from_state(
        serialization.msgpack_restore(serialization.msgpack_serialize(R.to_state(raw)))
    )
    assert back_raw.score_map == "clip"
    # With training features, from_params fits the cdf map as fit_hinge_regressor does.
    again = R.from_params(model.params, x, mean=model.mean, scale=model.scale)
    # Quantiles of raw predictions, maybe from another program: <= 3e-5 (see above), or exact.
    np.testing.assert_allclose(
        np.asarray(again.knots), np.asarray(model.knots), rtol=1e-6, atol=3e-5
    )
    with pytest.raises(ValueError, match="train_features"):
        R.from_params(model.params, score_map="cdf")


def test_wrong_shapes_and_nans_raise(fitted):
    model, x, y = fitted
    with pytest.raises(ValueError, match=r"\(\.\.\., 20\).*\(5, 19\)"):
        R.predict(model, x[:5, :19])
    with pytest.raises(ValueError, match=r"\(300, 21\)"):
        R.svr_objective(model.params, np.zeros((300, 21)), y, C=1.0, epsilon=0.1)
    with pytest.raises(ValueError, match=r"targets must have shape \(N,\) = \(300,\).*got \(10,\)"):
        R.hinge_loss(model.params, x, y[:10], C=1.0, epsilon=0.1)
    bad = x.copy()
    bad[3, 4] = np.nan
    with pytest.raises(ValueError, match="features has 1 non-finite"):
        R.fit_hinge_regressor(bad, y)
    bad_y = y.copy()
    bad_y[[0, 1]] = np.nan
    with pytest.raises(ValueError, match="targets has 2 non-finite"):
        R.fit_hinge_regressor(x, bad_y)
    with pytest.raises(ValueError, match="score_map"):
        R.fit_hinge_regressor(x, y, score_map="sigmoid")
    with pytest.raises(ValueError, match="smoothing_final"):
        R.fit_params(x, y, smoothing_final=0.0)
    with pytest.raises(ValueError, match="refine_stages"):
        R.fit_params(x, y, refine_steps=4, refine_stages=8)
