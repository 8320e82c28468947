"""Semi-dense inverse-depth filter: epipolar stereo against exact depth, the Kalman update
against its closed form, propagation against a NumPy loop, regularisation, jit/vmap."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from introspect_jax.vo import mapping as mp
from introspect_jax.vo import synthetic as syn

SIZE = (160, 120)


@pytest.fixture(scope="module")
def views():
    scene = syn.default_scene(0)
    K = syn.default_K(*SIZE)
    poses = [syn.se3_matrix([0, 0.004 * i, 0], [0.03 * i, 0.0, 0.04 * i]) for i in range(6)]
    out = [syn.render(scene, T, K, SIZE) for T in poses]
    return dict(
        K=K.astype(np.float32), poses=poses, images=[o[0] for o in out], depths=[o[1] for o in out]
    )


def _rel(m, depth):
    v = np.asarray(m.valid) & (depth > 0)
    return np.abs(np.asarray(m.idepth)[v] * depth[v] - 1), v


def _T(views, i, j=0):
    return jnp.asarray((np.linalg.inv(views["poses"][i]) @ views["poses"][j]).astype(np.float32))


def test_init_from_depth_and_random(views):
    img, dep = views["images"][0], views["depths"][0]
    cfg = mp.MappingConfig()
    m = mp.init_from_depth(img, dep, cfg)
    grad = np.asarray(mp.gradient_mask(jnp.asarray(img), cfg.min_grad))
    v = np.asarray(m.valid)
    np.testing.assert_array_equal(v, grad & (dep > 0))  # the same gradient_mask: exact
    # float32 1 / d (half an ulp) and (0.1 / d)^2 (~3 roundings): relative, <= 4e-7.
    np.testing.assert_allclose(np.asarray(m.idepth)[v], 1 / dep[v], rtol=1e-6)
    np.testing.assert_allclose(
        np.asarray(m.var)[v], np.minimum((0.1 / dep[v]) ** 2, cfg.max_var), rtol=1e-5
    )
    r = mp.init_random(img, jax.random.PRNGKey(0), cfg)
    d = np.asarray(r.idepth)[np.asarray(r.valid)]
    assert d.min() >= cfg.random_idepth[0] and d.max() <= cfg.random_idepth[1] and d.std() > 0.1
    np.testing.assert_array_equal(np.asarray(r.valid), grad)
    with pytest.raises(ValueError, match="image/depth"):
        mp.init_from_depth(img, dep[:10])


def test_stereo_search_from_scratch_matches_exact_depth(views):
    """Pixels without an estimate search the whole inverse-depth range."""
    cfg = mp.MappingConfig()
    img = views["images"][0]
    empty = mp.DepthMap(
        jnp.asarray(img),
        *(jnp.zeros(img.shape),) * 2,
        jnp.zeros(img.shape, bool),
        jnp.zeros(img.shape),
    )
    obs = jax.jit(mp.stereo_search, static_argnums=4)(
        empty, jnp.asarray(views["images"][3]), _T(views, 3), jnp.asarray(views["K"]), cfg
    )
    dep = views["depths"][0]
    ok = np.asarray(obs.ok) & (dep > 0)
    assert ok.mean() > 0.2
    rel = np.abs(np.asarray(obs.idepth)[ok] * dep[ok] - 1)
    # Stereo accuracy, not rounding: 51% matched, median error 4.2%, 97% inside 3 sigma here.
    assert np.median(rel) < 0.1, np.median(rel)
    # The variance is an honest (if conservative) error bar: most errors inside 3 sigma.
    z = (np.asarray(obs.idepth)[ok] - 1 / dep[ok]) / np.sqrt(np.asarray(obs.var)[ok])
    assert np.mean(np.abs(z) < 3) > 0.85


def test_fuse_is_the_kalman_update():
    cfg = mp.MappingConfig(var_inc=1.0)
    shape = (1, 4)
    img = jnp.zeros(shape)
    prior = mp.DepthMap(
        img,
        jnp.array([[0.5, 0.5, 0.0, 0.5]]),
        jnp.array([[0.01, 0.01, 0.0, 0.01]]),
        jnp.array([[True, True, False, True]]),
        jnp.array([[3.0, 0.5, 0.0, 3.0]]),
    )
    obs = mp.StereoObservation(
        jnp.array([[0.6, 2.0, 0.3, 0.0]]),
        jnp.array([[0.01, 0.001, 0.004, 0.0]]),
        jnp.array([[True, True, True, False]]),
    )
    out = mp.fuse(prior, obs, cfg)
    # pixel 0: the closed form; 1: outlier (diff^2 = 2.25 > 9 * 0.011) -> counter 0.5 - 2 < 0,
    # removed; 2: created from the observation; 3: no observation, unchanged.
    # float32 inputs (<= eps/2 off) through ~4 operations: <= ~5e-7 relative.
    np.testing.assert_allclose(out.idepth[0, 0], (0.01 * 0.5 + 0.01 * 0.6) / 0.02, rtol=1e-6)
    np.testing.assert_allclose(out.var[0, 0], 0.01 * 0.01 / 0.02, rtol=1e-6)
    assert not bool(out.valid[0, 1]) and float(out.idepth[0, 1]) == 0
    # approx: float32(0.3), float32(0.01) are ~1e-8 relative off; 0.5 is copied, exact.
    assert bool(out.valid[0, 2]) and float(out.idepth[0, 2]) == pytest.approx(0.3)
    assert float(out.idepth[0, 3]) == 0.5 and float(out.var[0, 3]) == pytest.approx(0.01)
    assert float(out.validity[0, 0]) == 4.0


def test_observe_converges_from_noisy_depth_jit_and_vmap(views):
    cfg = mp.MappingConfig()
    dep = views["depths"][0]
    noisy = dep * np.exp(0.25 * np.random.default_rng(0).standard_normal(dep.shape)).astype(
        np.float32
    )
    m = mp.init_from_depth(views["images"][0], noisy, cfg.replace(init_sigma_rel=0.3))
    e0 = np.median(_rel(m, dep)[0])
    step = jax.jit(mp.observe, static_argnums=4)
    K = jnp.asarray(views["K"])
    for i in range(1, 6):
        m = step(m, jnp.asarray(views["images"][i]), _T(views, i), K, cfg)
    e1, v = _rel(m, dep)
    # Filter accuracy against the true depth, not rounding.
    assert e0 > 0.15 and np.median(e1) < 0.03 and v.mean() > 0.5, (e0, np.median(e1))
    assert np.all(np.isfinite(np.asarray(m.var))) and np.all(np.asarray(m.var) <= cfg.max_var)
    # vmap over two maps == two single calls.
    m0 = mp.init_from_depth(views["images"][0], noisy, cfg)
    pair = jax.tree.map(lambda a: jnp.stack([a, a]), m0)
    imgs = jnp.stack([jnp.asarray(views["images"][1]), jnp.asarray(views["images"][2])])
    Ts = jnp.stack([_T(views, 1), _T(views, 2)])
    vm = jax.jit(jax.vmap(lambda mm, im, T: mp.observe(mm, im, T, K, cfg)))(pair, imgs, Ts)
    # vmap and the single jit are different XLA programs (K a constant in one), so they round
    # apart. The epipolar search picks the best of discrete samples: where two samples' costs
    # tie within rounding the pick flips, moving that pixel by up to ~5% of its inverse depth
    # (1-ulp changes of T and K: <= 0.6% of the pixels move by > 1e-5, none of them invalid).
    # Elsewhere the difference is a few ulp through the subpixel fit: within 1e-4.
    for k in range(2):
        single = step(m0, imgs[k], Ts[k], K, cfg)
        diff = np.abs(np.asarray(vm.idepth[k]) - np.asarray(single.idepth))
        assert np.mean(diff <= 1e-4) > 0.99, (np.mean(diff <= 1e-4), diff.max())
        assert np.mean(np.asarray(vm.valid[k]) == np.asarray(single.valid)) > 0.999


def _project_loop(idepth, var, valid, T, K):
    """NumPy reference of project_map (nearest pixel, nearest point wins, var * (d'/d)^4)."""
    H, W = idepth.shape
    out_d = np.zeros((H, W))
    out_v = np.zeros((H, W))
    for r in range(H):
        for c in range(W):
            if not valid[r, c]:
                continue
            d = idepth[r, c]
            p = np.array([(c - K[0, 2]) / K[0, 0], (r - K[1, 2]) / K[1, 1], 1.0]) / d
            q = T[:3, :3] @ p + T[:3, 3]
            if q[2] <= 1e-6:
                continue
            u = int(np.round(K[0, 0] * q[0] / q[2] + K[0, 2]))
            v = int(np.round(K[1, 1] * q[1] / q[2] + K[1, 2]))
            if 0 <= u < W and 0 <= v < H and 1 / q[2] > out_d[v, u]:
                out_d[v, u] = 1 / q[2]
                out_v[v, u] = var[r, c] * (1 / q[2] / d) ** 4
    return out_d, out_v


def test_project_map_matches_numpy_loop():
    rng = np.random.default_rng(1)
    H, W = 12, 16
    K = syn.default_K(W, H).astype(np.float32)
    idepth = rng.uniform(0.2, 1.0, (H, W)).astype(np.float32)
    var = rng.uniform(1e-4, 1e-3, (H, W)).astype(np.float32)
    valid = rng.random((H, W)) > 0.3
    T = syn.se3_matrix([0.02, -0.05, 0.01], [0.3, 0.1, 0.4]).astype(np.float32)
    m = mp.DepthMap(
        jnp.zeros((H, W)),
        jnp.asarray(np.where(valid, idepth, 0)),
        jnp.asarray(np.where(valid, var, 0)),
        jnp.asarray(valid),
        jnp.ones((H, W)),
    )
    out = mp.project_map(m, jnp.asarray(T), jnp.asarray(K))
    ref_d, ref_v = _project_loop(idepth, var, valid, T.astype(np.float64), K.astype(np.float64))
    # float32 pixel coordinates are ~1e-5 px from float64 ones; here every projection lies
    # >= 2e-3 px from a rounding boundary and z-buffer rivals differ by >= 0.036 in inverse
    # depth, so the same pixels win: exact. Values: float32 transforms of entries ~1, a few
    # eps relative (~1e-6), x4 in var * (d'/d)^4.
    np.testing.assert_array_equal(np.asarray(out.valid), ref_d > 0)
    np.testing.assert_allclose(np.asarray(out.idepth), ref_d, rtol=1e-4)
    np.testing.assert_allclose(np.asarray(out.var), ref_v, rtol=1e-3)


def test_propagate_to_new_keyframe(views):
    cfg = mp.MappingConfig()
    m = mp.init_from_depth(views["images"][0], views["depths"][0], cfg)
    new = mp.propagate(
        m, jnp.asarray(views["images"][4]), _T(views, 4), jnp.asarray(views["K"]), cfg
    )
    rel, v = _rel(new, views["depths"][4])
    # Accuracy of the propagated (exact) depth, nearest-pixel splatting: not rounding.
    assert v.mean() > 0.5 and np.median(rel) < 0.01
    assert np.all(np.asarray(new.image) == views["images"][4])
    # Variance inflated on propagation.
    assert np.median(np.asarray(new.var)[v] * views["depths"][4][v] ** 2) > 1.15 * 0.1**2


def test_regularise_removes_isolated_and_fills_holes():
    cfg = mp.MappingConfig(smooth=True)
    H, W = 20, 20
    img = jnp.asarray(np.random.default_rng(2).random((H, W)), jnp.float32)  # all high gradient
    valid = np.zeros((H, W), bool)
    valid[3, 3] = True  # isolated
    valid[8:15, 8:15] = True
    valid[11, 11] = False  # hole
    d = np.where(valid, 0.5, 0.0).astype(np.float32)
    d[9, 9] = 0.8  # outlier among compatible neighbours: not smoothed into them
    m = mp.DepthMap(
        img,
        jnp.asarray(d),
        jnp.asarray(np.where(valid, 1e-4, 0.0), jnp.float32),
        jnp.asarray(valid),
        jnp.ones((H, W)),
    )
    out = mp.regularise(m, cfg)
    assert not bool(out.valid[3, 3])
    # The hole: the mean of its 5x5 neighbours, one the 0.8 outlier: (23 x 0.5 + 0.8) / 24 =
    # 0.5125, inside abs 0.02 (not a rounding bound).
    # Kept pixels: float32 means of equal values, or the value itself: a few ulp (1e-6).
    assert bool(out.valid[11, 11]) and float(out.idepth[11, 11]) == pytest.approx(0.5, abs=0.02)
    assert float(out.idepth[10, 10]) == pytest.approx(0.5, abs=1e-6)
    assert float(out.idepth[9, 9]) == pytest.approx(0.8, abs=1e-6)


def test_compacted_search_equals_the_whole_image_search(views, monkeypatch):
    """The search runs on the candidate pixels gathered into the smallest tier that holds them
    (SEARCH_TIERS, here a quarter, half and all of the pixels); the whole-image buffer is the
    reference. Tier 0 on a map whose image has texture on a fifth of the image, a larger one
    on the full one; the same results, and under vmap (where lax.switch runs every tier)."""
    cfg = mp.MappingConfig()
    img0, dep0, img1 = views["images"][0], views["depths"][0], views["images"][1]
    W = SIZE[0]
    flat = img0.copy()
    flat[:, W // 5 :] = 0.5  # no gradient right of the first fifth: few candidates
    T = _T(views, 1)
    K = jnp.asarray(views["K"])
    maps = [mp.init_from_depth(flat, dep0, cfg), mp.init_from_depth(img0, dep0, cfg)]

    def search(dmap):
        return mp.stereo_search(dmap, jnp.asarray(img1), T, K, cfg)

    monkeypatch.setattr(mp, "SEARCH_TIERS", (0.25, 0.5, 1.0))
    cand = [float(np.mean(np.asarray(mp.gradient_mask(m.image, cfg.min_grad)))) for m in maps]
    assert cand[0] < mp.SEARCH_TIERS[0] < cand[1]  # the two maps take different tiers
    got = [jax.jit(search)(m) for m in maps]
    batched = jax.jit(jax.vmap(search))(jax.tree.map(lambda *a: jnp.stack(a), *maps))
    monkeypatch.setattr(mp, "SEARCH_TIERS", (1.0,))
    want = [jax.jit(search)(m) for m in maps]
    for k, (a, b) in enumerate(zip(got, want, strict=True)):
        assert int(b.ok.sum()) > 100
        # The same elementwise float32 program on gathered pixels: equal up to the fusion's
        # rounding (~1 ulp), which can flip a threshold test only on a rare pixel.
        assert np.mean(np.asarray(a.ok) == np.asarray(b.ok)) > 0.999
        both = np.asarray(a.ok & b.ok)
        np.testing.assert_allclose(
            np.asarray(a.idepth)[both], np.asarray(b.idepth)[both], rtol=1e-5
        )
        np.testing.assert_allclose(np.asarray(a.var)[both], np.asarray(b.var)[both], rtol=1e-4)
        for name in ("idepth", "var", "ok"):
            np.testing.assert_array_equal(getattr(batched, name)[k], getattr(a, name))
