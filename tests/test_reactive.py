"""Reactive features and ridge policy: every feature group against a NumPy/scipy reference
(eager, jit, vmap), the filters against scipy.ndimage and eigvalsh, ridge against sklearn.

Tolerances are worst-case float32 rounding bounds (u = 2^-24, the unit roundoff), derived
beside each one; the references run in float64 on the same float32 inputs.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.ndimage as ndi
from sklearn.linear_model import Ridge

from introspect_jax.image import resize_area, rgb_to_grey
from introspect_jax.planning import reactive as R

U = float(np.finfo(np.float32).eps) / 2  # float32 unit roundoff, 2^-24
H, W = 24, 32
# One small config for every feature test (one compilation per shape): 2 x 2 windows of
# 12 x 16 pixels, 8 Radon angles (0 and 90 degrees on the grid), 6 orientation bins.
CFG = R.ReactiveFeatureConfig(
    size=(W, H), grid=(2, 2), radon_angles=8, orientation_bins=6, sigma=1.0, laws_mean=5
)
HW, WW = CFG.window
NPIX = HW * WW
KAPPA = 2 * (2 * int(3 * CFG.sigma + 0.5) + 1) + 5  # J's rounding factor, see _structure_ref

features_jit = jax.jit(R.frame_features, static_argnames="cfg")
batch_jit = jax.jit(R.features_batch, static_argnames="cfg")


def _frames():
    """Three frames and flows: random, a vertical bar, a horizontal bar (float32)."""
    rng = np.random.default_rng(0)
    rand = rng.random((H, W)).astype(np.float32)
    vbar = np.zeros((H, W), np.float32)
    vbar[:, 6:10] = 1.0
    hbar = np.zeros((H, W), np.float32)
    hbar[5:9, :] = 1.0
    flows = rng.normal(0.0, 2.0, (3, H, W, 2)).astype(np.float32)
    return np.stack([rand, vbar, hbar]), flows


# ---------------------------------------------------------------------------------------------
# The NumPy reference, written from the module docstring's formulas, loops where it matters.


def _windows(a):
    r, c = CFG.grid
    return [a[i * HW : (i + 1) * HW, j * WW : (j + 1) * WW] for i in range(r) for j in range(c)]


def _radon_loop(img, n_angles):
    """Pixel-driven linear Radon transform by splatting, pixel by pixel: (R, L), float64."""
    h, w = img.shape
    k0 = int(np.ceil(np.hypot((w - 1) / 2, (h - 1) / 2)))
    R_ = np.zeros((n_angles, 2 * k0 + 1))
    L_ = np.zeros_like(R_)
    for a in range(n_angles):
        th = a * np.pi / n_angles
        for y in range(h):
            for x in range(w):
                t = (x - (w - 1) / 2) * np.cos(th) + (y - (h - 1) / 2) * np.sin(th)
                f = int(np.floor(t))
                frac = t - f
                for k, wt in ((f, 1 - frac), (f + 1, frac)):
                    R_[a, k + k0] += wt * img[y, x]
                    L_[a, k + k0] += wt
    return R_, L_


def _grad(g):
    ix = ndi.correlate1d(g, [-0.5, 0.0, 0.5], axis=1, mode="nearest")
    iy = ndi.correlate1d(g, [-0.5, 0.0, 0.5], axis=0, mode="nearest")
    return ix, iy


def _radon_ref(g):
    ix, iy = _grad(g)
    mag = np.hypot(ix, iy)
    vals, tols = [], []
    for win in _windows(mag):
        R_, L_ = _radon_loop(win, CFG.radon_angles)
        lmin = 0.5 * min(HW, WW)
        full = L_ >= lmin
        rmax = (R_ / np.maximum(L_, lmin)).max(-1)
        rmean = np.array([(R_[a][full[a]] / L_[a][full[a]]).mean() for a in range(len(R_))])
        v = np.concatenate([rmax, rmean])
        vals.append(v)
        # g = sqrt(Ix^2 + Iy^2): <= 4u relative (differences of exact float32 values, squares,
        # sum, sqrt); R is a dot product of NPIX non-negative terms with float32-rounded
        # weights: <= (NPIX + 1) u relative whatever the summation order; the scale 1/L
        # (rounded) adds u, the mean over K offsets K u. All terms are >= 0, so the bound is
        # relative to each value.
        tols.append((NPIX + R_.shape[1] + 8) * U * v)
    return vals, tols


def _structure_ref(g):
    ix, iy = _grad(g)
    Jr = np.stack(
        [
            ndi.gaussian_filter(p, CFG.sigma, mode="nearest", truncate=3.0)
            for p in (ix * ix, ix * iy, iy * iy)
        ],
        -1,
    )
    M = np.stack([Jr[..., 0], Jr[..., 1], Jr[..., 1], Jr[..., 2]], -1).reshape(H, W, 2, 2)
    evals, evecs = np.linalg.eigh(M)  # per pixel, ascending
    lam2, lam1 = np.maximum(evals[..., 0], 0.0), evals[..., 1]
    v = evecs[..., :, 1]  # lam1's eigenvector (x, y)
    phi = np.mod(np.arctan2(v[..., 1], v[..., 0]), np.pi)
    c = lam1 - lam2
    tr = Jr[..., 0] + Jr[..., 2]
    B = CFG.orientation_bins
    vals, tols = [], []
    for cw, pw, l1w, l2w, trw in zip(
        _windows(c), _windows(phi), _windows(lam1), _windows(lam2), _windows(tr), strict=True
    ):
        hist = np.zeros(B)
        for cc, pp in zip(cw.ravel(), pw.ravel(), strict=True):
            u = pp * B / np.pi
            f = int(np.floor(u))
            frac = u - f
            hist[f % B] += cc * (1 - frac)
            hist[(f + 1) % B] += cc * frac
        T = cw.sum()
        hist /= T + NPIX * 1e-12
        m1, m2 = l1w.mean(), l2w.mean()
        vals.append(np.concatenate([hist, [np.sqrt(m1), np.sqrt(m2)]]))
        # J: products of gradients <= 3u relative, Gaussian taps rounded (u) and two passes of
        # 2r + 1 terms: |dJ| <= KAPPA u tr(J) per pixel (|Jxy| <= tr / 2). The eigen-analysis
        # moves c and lam by <= 3 KAPPA u tr (Lipschitz) + 16u tr (closed form), and phi by
        # <= |d(Jxx - Jyy, 2Jxy)| / (2c), so c w_k(phi) moves by <= (1 + B / 2pi) 3 KAPPA u tr;
        # window sums of NPIX terms add NPIX u. hist = N / T: both parts' errors over T.
        s = (3 * KAPPA + 16 + NPIX) * U * trw.sum()
        tol_h = (B + 2) * s / max(T, 1e-300) if T > 0 else 0.0
        # sqrt of a mean moved by <= D: |sqrt(a) - sqrt(b)| <= sqrt(b + D) - sqrt(b - D).
        D = (3 * KAPPA + 16 + NPIX) * U * trw.mean()
        tsq = [np.sqrt(m + D) - np.sqrt(max(m - D, 0.0)) for m in (m1, m2)]
        tols.append(np.concatenate([np.full(B, tol_h), tsq]))
    return vals, tols, Jr


def _laws_ref(g):
    x = g - ndi.uniform_filter(g, CFG.laws_mean, mode="nearest")
    vec = {k: np.array(v) for k, v in R.LAWS_VECTORS.items()}
    E = {}
    for a, va in vec.items():
        for b, vb in vec.items():
            F = ndi.correlate(x, np.outer(va, vb), mode="nearest")
            F = np.abs(F) / (np.abs(va).sum() * np.abs(vb).sum())
            E[a, b] = [w.mean() for w in _windows(F)]
    vals = []
    for i in range(len(_windows(g))):
        vals.append(
            np.array(
                [
                    E[a, b][i] if a == b else 0.5 * (E[a, b][i] + E[b, a][i])
                    for a, b in R.LAWS_MEASURES
                ]
            )
        )
    # Box mean: taps 1/k rounded (u), two passes of k terms: <= (2k + 2) u (|I| <= 1); the
    # subtraction u; the mask passes (integer taps) 2 x 4 roundings relative to the sum of
    # absolute terms, <= |a|_1 |b|_1 max|x| (max|x| <= 1): after the 1/L1 scale (u) an
    # absolute (2k + 13) u per pixel. The window mean of n non-negative terms, (n + 1) u
    # relative, the pair mean u.
    tol_px = (2 * CFG.laws_mean + 13) * U
    return vals, [tol_px + (NPIX + 3) * U * v for v in vals]


def _flow_ref(flow):
    m = np.hypot(flow[..., 0], flow[..., 1])
    n = NPIX
    vals, tols = [], []
    for mw, dxw in zip(_windows(m), _windows(flow[..., 0]), strict=True):
        mu, var = mw.mean(), mw.var()
        sd = np.sqrt(var)
        vals.append(np.array([mw.min(), mw.max(), mu, sd, dxw.mean()]))
        # |m| = sqrt(dx^2 + dy^2): <= 4u relative (exact float32 inputs; the scale w / Wf is 1
        # here). A mean of n terms: (n + 1) u of the sum of their absolute values (any order),
        # the division u. The two-pass variance: the squares' mean (n + 3) u var, plus the
        # deviations' errors (<= 4u m_i + dmu) through 2 |m_i - mu| (mean <= sd): then the
        # sqrt bound of _structure_ref.
        dmu = (n + 6) * U * mu
        dvar = (n + 3) * U * var + 2 * sd * (dmu + 4 * U * np.sqrt(mu * mu + var))
        tols.append(
            np.array(
                [
                    4 * U * mw.min(),
                    4 * U * mw.max(),
                    dmu,
                    np.sqrt(var + dvar) - np.sqrt(max(var - dvar, 0.0)),
                    (n + 2) * U * np.abs(dxw).mean(),
                ]
            )
        )
    return vals, tols


def reference(grey, flow):
    """float64 (D,) features and (D,) tolerances of one frame at CFG (grey at CFG.size)."""
    g = np.asarray(grey, np.float64)
    f = np.asarray(flow, np.float64)
    groups = [_radon_ref(g), _structure_ref(g)[:2], _laws_ref(g), _flow_ref(f)]
    vals = np.concatenate([np.concatenate([grp[0][w] for grp in groups]) for w in range(4)])
    tols = np.concatenate([np.concatenate([grp[1][w] for grp in groups]) for w in range(4)])
    return vals, tols


@pytest.fixture(scope="module")
def frames_and_refs():
    grey, flow = _frames()
    refs = [reference(g, f) for g, f in zip(grey, flow, strict=True)]
    return grey, flow, refs


def _assert_close(got, want, tol, what, cfg=CFG):
    got = np.asarray(got, np.float64)
    err = np.abs(got - want)
    bad = err > tol + 1e-30
    if bad.any():
        names = np.array(R.feature_names(cfg))
        i = np.flatnonzero(bad)[:5]
        raise AssertionError(f"{what}: {names[i]} got {got[i]} want {want[i]} tol {tol[i]}")


# ---------------------------------------------------------------------------------------------
# Config, layout.


def test_config_layout_and_checks():
    d = R.ReactiveFeatureConfig()
    assert R.feature_dim(d) == 15 * (32 + 10 + 9 + 5) == len(R.feature_names(d)) == 840
    assert R.feature_dim(CFG) == 4 * (16 + 8 + 9 + 5) == len(R.feature_names(CFG))
    assert R.feature_names(CFG)[0] == "w0,0/radon/max@0"
    assert R.feature_names(CFG)[-1] == "w1,1/flow/mean_dx"
    only = CFG.replace(groups=("laws", "radon"))  # output in GROUPS order whatever the order
    assert R.feature_names(only)[:16] == R.feature_names(CFG)[:16]
    assert R.ReactiveFeatureConfig.from_json(CFG.to_json()) == CFG
    with pytest.raises(ValueError, match="grid"):
        R.ReactiveFeatureConfig(size=(160, 120), grid=(7, 5))
    with pytest.raises(ValueError, match="laws_mean"):
        R.ReactiveFeatureConfig(laws_mean=4)
    with pytest.raises(ValueError, match="groups"):
        R.ReactiveFeatureConfig(groups=("radon", "hog"))
    with pytest.raises(ValueError, match="sigma"):
        R.ReactiveFeatureConfig(sigma=0.0)


# ---------------------------------------------------------------------------------------------
# The filters against independent implementations.


def test_radon_against_splatting_loop():
    img = np.random.default_rng(1).random((HW, WW)).astype(np.float32)
    got = np.asarray(R.radon(img, 8))
    want, L_ = _radon_loop(img.astype(np.float64), 8)
    assert got.shape == want.shape
    # A dot product of NPIX non-negative terms with float32-rounded weights: (NPIX + 1) u
    # relative to each value, whatever the order.
    np.testing.assert_allclose(got, want, rtol=(NPIX + 1) * U, atol=0)
    _, L = R.radon_matrix(HW, WW, 8)
    np.testing.assert_allclose(L, L_, rtol=1e-12)  # float64 both: the same sums, reordered
    np.testing.assert_allclose(L.sum(-1), NPIX, rtol=1e-12)  # each pixel's weights sum to 1


def test_structure_tensor_against_scipy_and_eigvalsh():
    g = np.random.default_rng(2).random((H, W)).astype(np.float32)
    J = np.asarray(R.structure_tensor(g, CFG.sigma), np.float64)
    _, _, Jr = _structure_ref(g.astype(np.float64))
    tr = (Jr[..., 0] + Jr[..., 2])[..., None]
    # See _structure_ref: |dJ| <= KAPPA u tr(J) per pixel.
    assert np.all(np.abs(J - Jr) <= KAPPA * U * tr)
    lam1, lam2, phi = (np.asarray(a, np.float64) for a in R.tensor_eigen(J.astype(np.float32)))
    M = np.stack([J[..., 0], J[..., 1], J[..., 1], J[..., 2]], -1).reshape(H, W, 2, 2)
    ev = np.linalg.eigvalsh(M)  # per pixel, of the same (float32) tensor
    # The closed form rounds ~8 times on values <= tr: 16u tr.
    trj = J[..., 0] + J[..., 2]
    assert np.all(np.abs(lam1 - ev[..., 1]) <= 16 * U * trj)
    assert np.all(np.abs(lam2 - np.maximum(ev[..., 0], 0.0)) <= 16 * U * trj)
    # phi is lam1's eigenvector direction: with v = (cos phi, sin phi), |M v - lam1 v| =
    # c |sin dphi|, and c dphi <= (rounding of (Jxx - Jyy, 2 Jxy): 2u tr) + c (atan2, the
    # halving and the float32 phi: <= 4 pi u) <= 15u tr; with lam1's 16u tr: 64u tr is 2x.
    v = np.stack([np.cos(phi), np.sin(phi)], -1)
    res = np.einsum("hwij,hwj->hwi", M, v) - ev[..., 1:] * v
    assert np.all(np.linalg.norm(res, axis=-1) <= 64 * U * trj)


def test_laws_filter_against_scipy_correlate():
    g = np.random.default_rng(3).random((H, W)).astype(np.float32)
    got = np.asarray(R.laws_filter(g, 5), np.float64)
    x = g.astype(np.float64) - ndi.uniform_filter(g.astype(np.float64), 5, mode="nearest")
    vecs = [np.array(v) for v in R.LAWS_VECTORS.values()]
    assert got.shape == (H, W, 4, 4)
    for i, a in enumerate(vecs):
        for j, b in enumerate(vecs):
            want = ndi.correlate(x, np.outer(a, b), mode="nearest")
            # As in _laws_ref, before the 1/L1 scale: (2k + 2 + 1 + 8) u |a|_1 |b|_1.
            tol = (2 * 5 + 11) * U * np.abs(a).sum() * np.abs(b).sum()
            np.testing.assert_allclose(got[..., i, j], want, rtol=0, atol=tol)


# ---------------------------------------------------------------------------------------------
# Whole features: eager, jit, vmap against the reference.


@pytest.mark.parametrize("mode", ["eager", "jit", "vmap"])
def test_features_match_reference(frames_and_refs, mode):
    grey, flow, refs = frames_and_refs
    if mode == "eager":
        got = [R.frame_features(g, f, CFG) for g, f in zip(grey, flow, strict=True)]
    elif mode == "jit":
        got = [features_jit(g, f, cfg=CFG) for g, f in zip(grey, flow, strict=True)]
    else:
        got = batch_jit(grey, flow, cfg=CFG)
    for k, (g_, (want, tol)) in enumerate(zip(got, refs, strict=True)):
        assert g_.shape == (R.feature_dim(CFG),) and g_.dtype == jnp.float32
        _assert_close(g_, want, tol, f"{mode} frame {k}")


def test_batch_equals_frames_one_by_one(frames_and_refs):
    grey, flow, refs = frames_and_refs
    batch = np.asarray(batch_jit(grey, flow, cfg=CFG))
    for k, (_, tol) in enumerate(refs):
        one = np.asarray(features_jit(grey[k], flow[k], cfg=CFG))
        # Each is within tol of the exact value (test above), so within 2 tol of each other.
        assert np.all(np.abs(batch[k] - one) <= 2 * tol + 1e-30)
    assert np.abs(batch).max() > 0


def test_bars_peak_at_their_angle(frames_and_refs):
    grey, flow, _ = frames_and_refs
    A, B = CFG.radon_angles, CFG.orientation_bins
    per = R.feature_dim(CFG) // 4
    for k, angle in ((1, 0), (2, A // 2)):  # vertical bar: theta 0; horizontal: 90 degrees
        x = np.asarray(features_jit(grey[k], flow[k], cfg=CFG)).reshape(4, per)
        w = 0 if k == 1 else 1  # a window the bar crosses
        rmax, hist = x[w, :A], x[w, 2 * A : 2 * A + B]
        assert int(np.argmax(rmax)) == angle
        # A step of 1 by central differences: two columns of 0.5, split evenly between two
        # offsets (even window width) or on one (odd): a line mean of 0.5 along the edge.
        np.testing.assert_allclose(rmax[angle], 0.5, rtol=1e-5)
        assert int(np.argmax(hist)) == angle * B // A
        assert hist[angle * B // A] > 0.99  # a straight edge: all the structure in one bin


def test_resizing_and_flow_scaling():
    """A 48 x 64 frame and flow give the features of their area-resized (and halved) versions."""
    rng = np.random.default_rng(4)
    big = rng.random((2 * H, 2 * W, 3)).astype(np.float32)  # RGB, made grey inside
    bflow = rng.normal(0.0, 3.0, (2 * H, 2 * W, 2)).astype(np.float32)
    small = np.asarray(resize_area(rgb_to_grey(jnp.asarray(big)), (W, H)))
    sflow = 0.5 * np.asarray(resize_area(jnp.asarray(bflow), (W, H)))
    want, tol = reference(small, sflow)
    _assert_close(R.frame_features(big, bflow, CFG), want, tol, "resized")


def test_flow_group_off_does_not_read_flow(frames_and_refs):
    grey, _, refs = frames_and_refs
    cfg = CFG.replace(groups=("radon", "structure", "laws"))
    per_all, per = R.feature_dim(CFG) // 4, R.feature_dim(cfg) // 4
    keep = np.concatenate([np.arange(w * per_all, w * per_all + per) for w in range(4)])
    got = R.frame_features(grey[0], None, cfg)
    _assert_close(got, refs[0][0][keep], refs[0][1][keep], "no flow", cfg)
    nan_flow = np.full((3, H, W, 2), np.nan, np.float32)  # not read: no error, no NaN
    batch = np.asarray(batch_jit(grey, nan_flow, cfg=cfg))
    for k, (want, tol) in enumerate(refs):
        _assert_close(batch[k], want[keep], tol[keep], f"no flow, batch frame {k}", cfg)


def test_bad_input_names_the_argument(frames_and_refs):
    grey, flow, _ = frames_and_refs
    with pytest.raises(ValueError, match="grey"):
        R.frame_features(np.zeros((H, W, 2), np.float32), flow[0], CFG)
    with pytest.raises(ValueError, match="grey"):
        features_jit(np.zeros((H, W, 2), np.float32), flow[0], cfg=CFG)  # a shape: under jit too
    bad = grey[0].copy()
    bad[3, 4] = np.nan
    with pytest.raises(ValueError, match="grey: contains NaN"):
        R.frame_features(bad, flow[0], CFG)
    bad_flow = flow[0].copy()
    bad_flow[1, 1, 0] = np.inf
    with pytest.raises(ValueError, match="flow: contains NaN"):
        R.frame_features(grey[0], bad_flow, CFG)
    with pytest.raises(ValueError, match="flow"):
        R.frame_features(grey[0], flow[0, ..., :1], CFG)
    with pytest.raises(ValueError, match="flow"):
        R.frame_features(grey[0], None, CFG)
    batch = grey.copy()
    batch[1, 0, 0] = np.nan
    with pytest.raises(ValueError, match=r"grey: contains NaN or inf \(frame 1\)"):
        R.features_batch(batch, flow, CFG)
    with pytest.raises(ValueError, match="grey"):
        R.features_batch(grey[0], flow, CFG)
    with pytest.raises(ValueError, match="grey: shape .* one RGB frame"):
        R.features_batch(np.zeros((H, W, 3), np.float32), flow, CFG)
    with pytest.raises(ValueError, match="flow"):
        R.features_batch(grey, flow[:2], CFG)


# ---------------------------------------------------------------------------------------------
# Ridge regression and the command.


def _data(n, d, seed, noise=0.5):
    rng = np.random.default_rng(seed)
    X = (rng.normal(size=(n, d)) * rng.uniform(0.1, 5.0, d) + rng.normal(0, 3, d)).astype(
        np.float32
    )
    w = rng.normal(0.0, 0.5, d)
    y = (X - X.mean(0)) / X.std(0) @ w + 0.7 + noise * rng.normal(size=n)
    return X, y


def _standardised(X, ref_X):
    mu, sd = ref_X.mean(0), ref_X.std(0)
    return (X.astype(np.float64) - mu) / np.where(sd > 0, sd, 1.0)


@pytest.mark.parametrize(("n", "d", "lam"), [(80, 12, 0.0), (80, 12, 3.0), (20, 40, 1.0)])
def test_ridge_matches_sklearn(n, d, lam):
    X, y = _data(n, d, seed=n + d)
    Xv, _ = _data(15, d, seed=99)
    model = R.fit_ridge(X, y, lam)
    X64 = X.astype(np.float64)
    np.testing.assert_allclose(model.mean, X64.mean(0), rtol=U)  # a float32 cast: u relative
    np.testing.assert_allclose(model.scale, X64.std(0), rtol=U)
    ref = Ridge(alpha=lam, solver="svd").fit(_standardised(X, X64), y)
    # float64 solves of well-conditioned systems agree to ~1e-13; the float32 cast of the
    # result rounds each weight by u relative: 2u of the largest covers both.
    np.testing.assert_allclose(model.w, ref.coef_, rtol=0, atol=2 * U * np.abs(ref.coef_).max())
    np.testing.assert_allclose(model.b, ref.intercept_, rtol=2 * U)
    got = np.asarray(jax.jit(R.predict)(model, Xv), np.float64)
    Zv = _standardised(Xv, X64)
    want = ref.predict(Zv)
    # float32 predict: x - mean and the division round z by <= 3u (|x| + |mean|) / scale (mean
    # and scale rounded too); a D-term dot product adds (D + 1) u sum |z w|, the bias u |b|.
    w64, mu = np.asarray(ref.coef_), X64.mean(0)
    tol = U * (
        3 * (np.abs(Xv) + np.abs(mu)) / X64.std(0) @ np.abs(w64)
        + (d + 3) * np.abs(Zv) @ np.abs(w64)
        + 2 * abs(ref.intercept_)
    )
    assert np.all(np.abs(got - want) <= tol)


def test_ridge_constant_feature_and_bad_input():
    X, y = _data(30, 5, seed=5)
    X[:, 2] = 4.0
    model = R.fit_ridge(X, y, 1.0)
    assert float(model.scale[2]) == 1.0 and float(model.w[2]) == 0.0
    with pytest.raises(ValueError, match="X"):
        R.fit_ridge(X[0], y, 1.0)
    with pytest.raises(ValueError, match="y"):
        R.fit_ridge(X, y[:-1], 1.0)
    X[0, 0] = np.nan
    with pytest.raises(ValueError, match="X: contains NaN"):
        R.fit_ridge(X, y, 1.0)
    with pytest.raises(ValueError, match="lam"):
        R.fit_ridge(X[1:], y[1:], -1.0)
    with pytest.raises(ValueError, match="X"):
        R.predict(model, np.zeros((3, 4), np.float32))


def test_choose_lambda_picks_least_validation_error():
    # Train and validation from one distribution: 30 features, 40 training samples, noisy
    # targets, so that too little and too much shrinkage both lose.
    rng = np.random.default_rng(7)
    d, scale, offset = 30, rng.uniform(0.1, 5.0, 30), rng.normal(0, 3, 30)
    w_true = rng.normal(0.0, 0.3, d)

    def draw(n):
        Z = rng.normal(size=(n, d))
        return (Z * scale + offset).astype(np.float32), Z @ w_true + 0.7 + 1.5 * rng.normal(size=n)

    (X, y), (Xv, yv) = draw(40), draw(200)
    lams = [1e-3, 1e-1, 1.0, 10.0, 100.0, 1e4]
    lam, errors = R.choose_lambda(X, y, Xv, yv, lams)
    Z, Zv = _standardised(X, X.astype(np.float64)), _standardised(Xv, X.astype(np.float64))
    ref = np.array(
        [np.mean((Ridge(alpha=a, solver="svd").fit(Z, y).predict(Zv) - yv) ** 2) for a in lams]
    )
    # float64 both (SVD vs sklearn's SVD), condition number of Z < 1e3: ~1e-13 relative.
    assert np.linalg.cond(Z) < 1e3
    np.testing.assert_allclose(errors, ref, rtol=1e-9)
    best = int(np.argmin(ref))
    assert lam == lams[best]
    assert 0 < best < len(lams) - 1  # an interior choice: the test can tell lambdas apart
    gap = np.sort(ref)[1] - ref[best]
    assert gap > 1e-6 * ref[best]
    # The chosen error is fit_ridge's model's, evaluated in float32 (~1e-6 relative).
    mse = float(np.mean((np.asarray(R.predict(R.fit_ridge(X, y, lam), Xv)) - yv) ** 2))
    np.testing.assert_allclose(mse, errors[best], rtol=1e-4)


def test_lateral_command_clips_and_is_positive_right():
    d = 3
    model = R.RidgeModel(
        mean=jnp.zeros(d), scale=jnp.ones(d), w=jnp.array([1.0, -2.0, 0.5]), b=jnp.float32(0.1)
    )
    feats = np.array([[0.2, 0.0, 0.0], [5.0, 0.0, 0.0], [0.0, 5.0, 0.0]], np.float32)
    cmd = np.asarray(jax.jit(R.lateral_command)(model, feats, 1.0))
    # 0.2 + 0.1 = 0.3 (float32), then the clips at +-1 m/s exactly.
    np.testing.assert_allclose(cmd, [0.3, 1.0, -1.0], rtol=4 * U)
    assert float(R.lateral_command(model, feats[0], 1.0)) == pytest.approx(0.3, rel=4 * U)
    with pytest.raises(ValueError, match="max_lateral"):
        R.lateral_command(model, feats, -1.0)
