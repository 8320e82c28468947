"""The three perception systems behind one interface: the depth CNN, the patch regressor and the
VO adapter -- their parts against independent references (numpy loops, the exact RBF Gram
matrix, sklearn Ridge, the NLL formulas), their fits on tiny simulated forests against a
constant baseline, the variance-error correlation, save/load, and the interface contract."""

import dataclasses
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.stats import spearmanr

from introspect_jax.data.sequence import InMemorySequence
from introspect_jax.models import depth_cnn as dcnn
from introspect_jax.perception import (
    DepthCNNConfig,
    DepthCNNPerception,
    NotFittedError,
    PatchRegressionConfig,
    PatchRegressionPerception,
    Perception,
    PerceptionFileError,
    PerceptionOutput,
    VOPerception,
    load_perception,
    make_perception,
)
from introspect_jax.perception import patch_regression as pr
from introspect_jax.perception.learned import downsample_idepth

# ---------------------------------------------------------------------------------------------
# Independent references.


def _np_patch_features(rgb, stride, windows, bins):
    """Loop-by-loop float64 reference of ``patch_features`` (the module docstring's recipe)."""
    rgb = np.asarray(rgb, np.float64)
    h, w, _ = rgb.shape
    grey = rgb[..., 0] * 0.299 + rgb[..., 1] * 0.587 + rgb[..., 2] * 0.114
    cl = lambda v, n: min(max(v, 0), n - 1)  # noqa: E731
    mag = np.zeros((h, w))
    hist = np.zeros((h, w, bins))
    for r in range(h):
        for c in range(w):
            gx = 0.5 * (grey[r, cl(c + 1, w)] - grey[r, cl(c - 1, w)])
            gy = 0.5 * (grey[cl(r + 1, h), c] - grey[cl(r - 1, h), c])
            m = math.hypot(gx, gy)
            theta = math.atan2(gy, gx) % math.pi
            u = theta / math.pi * bins - 0.5
            lo = math.floor(u)
            f = u - lo
            mag[r, c] = m
            hist[r, c, lo % bins] += m * (1 - f)
            hist[r, c, (lo + 1) % bins] += m * f

    def wmean(a, r, c, k):
        r0, c0 = r - k // 2, c - k // 2
        return a[max(r0, 0) : min(r0 + k, h), max(c0, 0) : min(c0 + k, w)].mean(axis=(0, 1))

    out = np.zeros((h // stride, w // stride, len(windows) * (14 + bins) + 1))
    for i in range(h // stride):
        for j in range(w // stride):
            r, c = stride * i + stride // 2, stride * j + stride // 2
            f = []
            for k in windows:
                for dr in (-1, 0, 1):
                    for dc in (-1, 0, 1):
                        f.append(wmean(grey, cl(r + dr * k, h), cl(c + dc * k, w), k))
                f.extend(wmean(rgb, r, c, k))
                f.append(math.sqrt(max(wmean(grey**2, r, c, k) - wmean(grey, r, c, k) ** 2, 0)))
                mg = wmean(mag, r, c, k)
                f.append(mg)
                f.extend(wmean(hist, r, c, k) / max(mg, 1e-6))
            f.append((stride * i + (stride - 1) / 2) / (h - 1) * 2 - 1)
            out[i, j] = f
    return out


def test_patch_features_match_a_numpy_loop_eager_jit_vmap():
    rng = np.random.default_rng(0)
    imgs = rng.uniform(size=(2, 12, 16, 3)).astype(np.float32)
    kw = dict(stride=2, windows=(2, 5), bins=4)
    ref = _np_patch_features(imgs[0], **kw)
    eager = np.asarray(pr.patch_features(jnp.asarray(imgs[0]), **kw))
    assert eager.shape == (6, 8, 2 * (14 + 4) + 1) and eager.dtype == np.float32
    # float32 window means (<= 25 values < 1: a few ulp), gradients and histograms; the std
    # feature sqrt(E g^2 - (E g)^2) cancels, amplifying rounding by E g^2 / (2 var) (~10 for
    # these windows, whose variances stay far from 0): a few 1e-6 against float64.
    np.testing.assert_allclose(eager, ref, atol=2e-5, rtol=1e-4)
    # jit is another program (fusion, FMAs): the same few ulp, amplified the same way (4e-7
    # measured): 1e-5.
    jitted = jax.jit(lambda x: pr.patch_features(x, **kw))(jnp.asarray(imgs[0]))
    np.testing.assert_allclose(np.asarray(jitted), eager, atol=1e-5)
    batched = jax.vmap(lambda x: pr.patch_features(x, **kw))(jnp.asarray(imgs))
    np.testing.assert_allclose(np.asarray(batched[1]), _np_patch_features(imgs[1], **kw), atol=2e-5)


def test_random_fourier_features_approximate_the_rbf_kernel():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(25, 6)).astype(np.float32)
    ell = 1.7
    omega, phase = pr.rff_params(jax.random.PRNGKey(0), 6, 40000, ell)
    z = np.asarray(pr.random_fourier_features(jnp.asarray(x), omega, phase), np.float64)
    d2 = ((x[:, None, :].astype(np.float64) - x[None, :, :]) ** 2).sum(-1)
    exact = np.exp(-d2 / (2 * ell**2))
    err = np.abs(z @ z.T - exact)
    # Monte Carlo, not rounding: 40000 features give a kernel error of std ~sqrt(1/D) ~ 5e-3.
    assert err.max() < 0.03 and err.mean() < 0.008
    # A wrong lengthscale is visibly wrong: the test can fail.
    assert np.abs(z @ z.T - np.exp(-d2 / (2 * (2 * ell) ** 2))).max() > 0.2


def test_normal_equations_and_ridge_match_sklearn_and_lstsq():
    from sklearn.linear_model import Ridge

    rng = np.random.default_rng(2)
    n, f, d = 301, 5, 40
    x = rng.normal(size=(n, f)).astype(np.float32)
    y = (np.sin(x[:, 0]) + 0.3 * x[:, 1] ** 2 + 0.05 * rng.normal(size=n)).astype(np.float32)
    w = np.stack([rng.uniform(size=n) * (rng.uniform(size=n) > 0.2), np.ones(n)], 1)
    w = w.astype(np.float32)
    omega, phase = pr.rff_params(jax.random.PRNGKey(3), f, d, 2.0)
    gram, rhs = pr.normal_equations(
        jnp.asarray(x), jnp.asarray(y), jnp.asarray(w), omega, phase, include_linear=True, chunk=64
    )
    phi = np.asarray(pr.design(jnp.asarray(x), omega, phase, True), np.float64)
    assert phi.shape == (n, d + f + 1) and gram.shape == (2, d + f + 1, d + f + 1)
    # float32 sums of 301 weighted products in chunks of 64. An entry's sum|terms| is <=
    # sqrt(G_ii G_jj) <= ~130 (Cauchy-Schwarz): ~sqrt(n) eps x 130 ~ 1e-4 at most where the
    # entry itself is small (7e-6 measured); rtol covers the large ones.
    np.testing.assert_allclose(gram[0], phi.T @ (w[:, :1] * phi), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(rhs[0], phi.T @ (w[:, 0] * y), rtol=1e-4, atol=1e-4)
    alpha = 0.3
    beta = np.asarray(pr.ridge_solve(gram[0], rhs[0], alpha))
    ref = Ridge(alpha=alpha, fit_intercept=False).fit(phi, y, sample_weight=w[:, 0]).coef_
    # float32 normal equations solved with ridge 0.3 (condition <~ 1e3): the Gram's ~1e-6
    # relative rounding times the condition, ~1e-3 at most (1e-5 measured; also below).
    np.testing.assert_allclose(beta, ref, rtol=2e-3, atol=2e-3)
    # The same ridge as an augmented least-squares problem.
    sw = np.sqrt(w[:, 1])[:, None]
    A = np.concatenate([sw * phi, math.sqrt(alpha) * np.eye(phi.shape[1])], 0)
    b = np.concatenate([sw[:, 0] * y, np.zeros(phi.shape[1])])
    lst = np.linalg.lstsq(A, b, rcond=None)[0]
    np.testing.assert_allclose(np.asarray(pr.ridge_solve(gram[1], rhs[1], alpha)), lst, atol=2e-3)


def test_regressor_variance_tracks_a_known_noise_level():
    """y = f(x) + sigma(x) eps: the out-of-fold log-residual model recovers sigma^2(x)."""
    rng = np.random.default_rng(4)
    n = 6000
    x = rng.uniform(-1, 1, size=(n, 2)).astype(np.float32)
    sigma = 0.02 + 0.1 * (x[:, 0] + 1) / 2
    y = (0.5 + 0.2 * np.sin(3 * x[:, 1]) + sigma * rng.normal(size=n)).astype(np.float32)
    fold = (np.arange(n) >= n // 2).astype(np.int32)
    params, metrics = jax.jit(
        pr.fit_regressor,
        static_argnames=(
            "num_fourier",
            "lengthscale",
            "include_linear",
            "ridge",
            "var_ridge",
            "residual_eps",
            "chunk",
        ),
    )(
        jnp.asarray(x),
        jnp.asarray(y),
        jnp.asarray(fold),
        jax.random.PRNGKey(0),
        num_fourier=128,
        lengthscale=0.5,
        include_linear=True,
        ridge=1e-4,
        var_ridge=1e-3,
        residual_eps=1e-4,
        chunk=1000,
    )
    xt = np.stack([np.linspace(-0.9, 0.9, 7), np.zeros(7)], 1).astype(np.float32)
    mean, var = pr.predict_cells(params, jnp.asarray(xt), include_linear=True)
    true_var = (0.02 + 0.1 * (xt[:, 0] + 1) / 2) ** 2
    # A statistical fit (noise sigma <= 0.12 over 6000 samples), not rounding: 8e-3 off here.
    np.testing.assert_allclose(np.asarray(mean), 0.5, atol=0.03)
    # Calibrated within a factor of 1.5 everywhere (the -1.27 log-chi^2 offset matters).
    ratio = np.asarray(var) / true_var
    assert np.all((ratio > 1 / 1.5) & (ratio < 1.5)), ratio
    assert float(metrics["oof_mae"]) >= float(metrics["train_mae"]) > 0


def test_downsample_idepth_matches_block_means():
    rng = np.random.default_rng(5)
    d = rng.uniform(1, 10, size=(8, 12)).astype(np.float32)
    d[rng.uniform(size=d.shape) < 0.3] = 0.0
    d[0, 0] = 80.0  # beyond max_depth: invalid
    idepth, valid = downsample_idepth(d, (6, 4), min_depth=0.3, max_depth=50.0)
    for i in range(4):
        for j in range(6):
            blk = d[2 * i : 2 * i + 2, 2 * j : 2 * j + 2].ravel()
            ok = (blk >= 0.3) & (blk <= 50)
            assert valid[i, j] == (ok.mean() >= 0.5)
            want = (1 / blk[ok]).mean() if valid[i, j] else 0.0
            # Means of <= 4 positive reciprocals in float32, summed in another order: ~3e-7.
            assert idepth[i, j] == pytest.approx(want, rel=1e-5)


@pytest.mark.parametrize("likelihood", ["gaussian", "laplace"])
def test_nll_matches_the_numpy_formula(likelihood):
    rng = np.random.default_rng(6)
    mean, target = rng.uniform(0.05, 0.5, size=(2, 3, 5, 7))
    log_var = rng.uniform(-8, -2, size=(3, 5, 7))
    mask = rng.uniform(size=(3, 5, 7)) > 0.3
    var = np.exp(log_var)
    if likelihood == "gaussian":
        nll = 0.5 * (np.log(2 * np.pi * var) + (mean - target) ** 2 / var)
    else:
        b = np.sqrt(var / 2)
        nll = np.log(2 * b) + np.abs(mean - target) / b
    fn = dcnn.LIKELIHOODS[likelihood]
    args = [jnp.asarray(a, jnp.float32) for a in (mean, log_var, target)] + [jnp.asarray(mask)]
    # float32 inputs (log_var rounded by <= 4.8e-7, so var by that relative) and a mean of ~73
    # terms that hardly cancel (sum |nll| <= 1.5 |sum nll|): ~1e-6 relative (1e-7 measured).
    assert float(fn(*args)) == pytest.approx(nll[mask].mean(), rel=1e-5)
    assert float(jax.jit(fn, static_argnames="beta")(*args, beta=0.5)) == pytest.approx(
        (nll * np.sqrt(var))[mask].sum() / mask.sum(), rel=1e-5
    )
    # The beta weight is a constant: d loss / d mean is the plain NLL's gradient times var^beta.
    g = jax.grad(lambda m: fn(m, *args[1:], beta=0.5))(args[0])
    g0 = jax.grad(lambda m: fn(m, *args[1:]))(args[0])
    # Elementwise: sqrt(var) from float32 log_var (~5e-7 relative) and a few roundings.
    np.testing.assert_allclose(np.asarray(g), np.asarray(g0) * np.sqrt(var), rtol=1e-4)


def test_depth_net_shapes_and_stable_parameter_names():
    model = dcnn.DepthNet(features=(4, 8, 8))
    x = jnp.full((2, 29, 37, 3), 0.5)
    variables = jax.jit(model.init)(jax.random.key(0, impl="rbg"), x)
    (mean, log_var), inter = jax.jit(model.apply)(variables, x)
    assert mean.shape == log_var.shape == (2, 29, 37)
    assert inter["enc2"].shape == (2, 8, 10, 8)
    names = set(variables["params"])
    assert {"stem_conv1", "stem_conv2", "enc1_conv1", "enc2_conv2", "dec0_conv", "head"} <= names
    # The untrained head predicts init_idepth and init_log_var, up to what its random init
    # adds (not rounding: ~2% of the mean and 0.025 in log_var here).
    np.testing.assert_allclose(np.asarray(mean), 0.2, rtol=0.1)
    np.testing.assert_allclose(np.asarray(log_var), -6.0, atol=0.2)
    with pytest.raises(ValueError, match="RGB"):
        model.apply(variables, jnp.zeros((2, 29, 37)))


# ---------------------------------------------------------------------------------------------
# Fits on tiny simulated forests.

SIZE = (160, 120)  # at lower resolutions SGBM is too noisy to be a useful ground truth


@pytest.fixture(scope="module")
def forests():
    """Two 12-frame training flights and a 10-frame held-out flight (other seeds), 160x120."""
    from introspect_jax.world.flight import FlightConfig
    from introspect_jax.world.simulate import simulate_sequence

    calm = FlightConfig(events=())  # short flights: the lead-in cruise only
    train = [
        simulate_sequence(seed=s, num_frames=12, image_size=SIZE, forest="summer", flight=calm)
        for s in (0, 1)
    ]
    test = simulate_sequence(seed=2, num_frames=10, image_size=SIZE, forest="summer", flight=calm)
    return train, test


CNN_CFG = DepthCNNConfig(
    internal_size=(48, 36), features=(8, 16, 32), steps=300, batch_size=8, beta=0.0
)
PR_CFG = PatchRegressionConfig(internal_size=(48, 36), num_fourier=256, max_train_cells=20_000)


@pytest.fixture(scope="module")
def fitted(forests):
    train, _ = forests
    out = {}
    for est in (DepthCNNPerception(CNN_CFG), PatchRegressionPerception(PR_CFG)):
        info = est.fit(train, progress=False)
        out[est.name] = (est, info)
    return out


def _truth(seq, kind):
    d = np.stack(
        [seq.stereo_depth(i) if kind == "stereo" else seq.depth(i) for i in range(len(seq))]
    )
    ok = (d >= 0.3) & (d <= 50)
    return np.where(ok, 1 / np.where(ok, d, 1), 0), ok


def _const_baseline(train):
    vals = [_truth(s, "stereo") for s in train]
    return float(np.concatenate([t[o] for t, o in vals]).mean())


def test_depth_cnn_compiles_its_step_once_and_fits_its_training_set(fitted):
    _, info = fitted["depth_cnn"]
    loss, mae = info.metrics["loss"], info.metrics["mae"]
    assert info.metrics["compiles"] == 1 and loss.shape == mae.shape == (CNN_CFG.steps,)
    assert np.all(np.isfinite(loss))
    # The plain (beta = 0) NLL drops by more than a nat per pixel, the minibatch MAE halves.
    assert loss[-20:].mean() < loss[:20].mean() - 1.0
    assert mae[-20:].mean() < 0.5 * mae[:20].mean()


def test_patch_regressor_fit_reports_honest_residuals(fitted):
    _, info = fitted["patch_regression"]
    assert info.num_frames == 24 and 0 < info.metrics["num_cells"] <= PR_CFG.max_train_cells
    # Out-of-fold residuals (a model that never saw the frame) are larger than in-sample ones.
    assert info.metrics["oof_mae"] > info.metrics["train_mae"] > 0


def test_learned_estimators_beat_a_constant_on_held_out_frames(forests, fitted):
    train, test = forests
    const = _const_baseline(train)
    for name in ("depth_cnn", "patch_regression"):
        est, info = fitted[name]
        assert info.num_frames == 24 and info.metrics["sources"]["stereo"] == 24
        out = est.run(test, progress=False)
        for kind in ("stereo", "exact"):
            gt, ok = _truth(test, kind)
            m = ok & (out.idepth > 0)
            assert m.sum() > 0.9 * ok.sum(), (name, "coverage")
            mae = np.abs(out.idepth - gt)[m].mean()
            const_mae = np.abs(const - gt)[m].mean()
            assert mae < 0.8 * const_mae, (name, kind, mae, const_mae)


def test_variance_ranks_the_error_on_held_out_frames(forests, fitted):
    """Per-pixel Spearman(variance, |error|) > 0 against the held-out stereo depth (the
    project's ground truth and the estimators' supervision) and against the exact depth."""
    _, test = forests
    for kind in ("stereo", "exact"):
        gt, ok = _truth(test, kind)
        for name in ("depth_cnn", "patch_regression"):
            est, _ = fitted[name]
            out = est.run(test, progress=False)
            m = ok & (out.idepth > 0)
            rho = spearmanr(out.idepth_var[m], np.abs(out.idepth - gt)[m])[0]
            assert rho > 0.05, (name, kind, rho)


def test_output_contract_at_another_image_size(forests, fitted):
    _, test = forests
    frames = np.stack([test.rgb(i) for i in range(3)])
    small = jax.image.resize(jnp.asarray(frames), (3, 72, 96, 3), "linear", antialias=True)
    seq = InMemorySequence(
        name="small",
        K=test.K * np.array([[96 / 160], [72 / 120], [1.0]]),
        image_size=(96, 72),
        fps=test.fps,
        timestamps=test.timestamps[:3],
        poses=test.poses[:3],
        frames=np.clip(np.asarray(small), 0, 1),
    )
    for name in ("depth_cnn", "patch_regression"):
        est, _ = fitted[name]
        out = est.run(seq, progress=False)
        assert isinstance(out, PerceptionOutput)
        assert out.idepth.shape == out.idepth_var.shape == (3, 72, 96)
        assert out.idepth.dtype == out.idepth_var.dtype == np.float32
        assert np.all(out.idepth_var[out.idepth == 0] == 0)
        v = out.idepth > 0
        assert v.mean() > 0.9 and np.all(out.idepth_var[v] > 0)
        assert np.all(out.idepth[v] >= 1 / 50 - 1e-6) and np.all(out.idepth[v] <= 1 / 0.3 + 1e-6)
        assert 0 < out.seconds_per_frame < 1.0


def test_save_load_round_trip_and_mismatch_errors(forests, fitted, tmp_path):
    _, test = forests
    for name in ("depth_cnn", "patch_regression"):
        est, _ = fitted[name]
        path = tmp_path / name
        est.save(path)
        assert json.loads((path / "config.json").read_text())["name"] == name
        again = make_perception(name, config=est.config).load(path)
        a, b = est.run(test, progress=False), again.run(test, progress=False)
        # msgpack keeps the float32 parameters bit for bit; the same programs run: exact.
        np.testing.assert_array_equal(a.idepth, b.idepth)
        np.testing.assert_array_equal(a.idepth_var, b.idepth_var)
        c = load_perception(path).run(test, progress=False)
        np.testing.assert_array_equal(a.idepth, c.idepth)
        # A different config: named file and field.
        other = dataclasses.replace(est.config, seed=est.config.seed + 1)
        with pytest.raises(PerceptionFileError, match=r"config\.json.*seed"):
            make_perception(name, config=other).load(path)
        # Corrupt parameters: the parameter file is named.
        (path / "params.msgpack").write_bytes(b"\x00not msgpack")
        with pytest.raises(PerceptionFileError, match=r"params\.msgpack"):
            make_perception(name, config=est.config).load(path)
        with pytest.raises(PerceptionFileError, match="does not exist"):
            make_perception(name, config=est.config).load(tmp_path / "nowhere")


def test_shape_mismatch_in_a_parameter_file_is_named(fitted, tmp_path):
    est, _ = fitted["patch_regression"]
    from introspect_jax.perception.files import save_params

    bad = dict(est.params, coef=np.zeros(3, np.float32))
    save_params(tmp_path, est.name, est.config, bad)
    with pytest.raises(PerceptionFileError, match=r"params\.msgpack.*coef.*shape"):
        PatchRegressionPerception(est.config).load(tmp_path)


def test_run_or_save_before_fit_raises(forests, tmp_path):
    _, test = forests
    for name in ("depth_cnn", "patch_regression"):
        est = make_perception(name)
        assert isinstance(est, Perception) and not est.fitted
        with pytest.raises(NotFittedError, match="fit"):
            est.run(test, progress=False)
        with pytest.raises(NotFittedError, match="fit"):
            est.save(tmp_path / name)


def test_registry():
    assert isinstance(make_perception("vo"), VOPerception)
    assert make_perception("depth_cnn", config=CNN_CFG).config == CNN_CFG
    with pytest.raises(ValueError, match="unknown perception"):
        make_perception("lidar")
    with pytest.raises(ValueError, match="stride"):
        PatchRegressionConfig(internal_size=(47, 36))
    with pytest.raises(ValueError, match="supervision"):
        DepthCNNConfig(supervision="lidar")


@pytest.mark.slow
def test_vo_perception_matches_run_vo(forests):
    from introspect_jax.vo import VOConfig, run_vo

    _, test = forests
    seq = InMemorySequence(
        name="vo8",
        K=test.K,
        image_size=test.image_size,
        fps=test.fps,
        timestamps=test.timestamps[:6],
        poses=test.poses[:6],
        frames=np.stack([test.rgb(i) for i in range(6)]),
        stereo_depths=np.stack([test.stereo_depth(i) for i in range(6)]),
    )
    cfg = VOConfig(progress=False)
    ref = run_vo(seq, config=cfg)
    out = VOPerception(cfg).run(seq, progress=False)
    assert out.idepth.shape == (6, 120, 160) and out.idepth.dtype == np.float32
    # VOPerception calls run_vo with the same config on the same frames: exact.
    np.testing.assert_array_equal(out.idepth, ref.idepth)
    np.testing.assert_array_equal(out.idepth_var, np.where(ref.idepth > 0, ref.idepth_var, 0))
    assert (out.idepth > 0).mean() > 0.05 and out.seconds_per_frame > 0
