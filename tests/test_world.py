"""Tests of the simulated forest: exact depth, stereo geometry, effects, flights, determinism."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from introspect_jax.data.sequence import InMemorySequence, Sequence
from introspect_jax.data.stereo import StereoConfig, sgbm_depth
from introspect_jax.world import (
    EffectsConfig,
    FlightConfig,
    Forest,
    ForestConfig,
    RenderConfig,
    generate_flight,
    generate_forest,
    intrinsics,
    render_poses,
    render_view,
    simulate_sequence,
)
from introspect_jax.world import effects as fx
from introspect_jax.world.flight import SEGMENT_LABELS, camera_pose, camera_velocities, so3_log
from introspect_jax.world.forest import clear_around_path, point_segment_distance
from introspect_jax.world.render import (
    BUSH,
    CROWN,
    GROUND,
    SKY,
    TRUNK,
    make_scene,
    stereo_poses,
    view_renderer,
)

SIZE = (96, 72)
RCFG = RenderConfig(max_trees=8, max_bushes=4)


def _forest(trunks, crowns=None, bushes=None):
    """A hand-made forest: trunks = [(x, y, r, h, lean_x, lean_y)], crowns = [(c, axes)]."""
    n = len(trunks)
    base = np.array([[t[0], t[1], 0.0] for t in trunks], np.float32).reshape(n, 3)
    ax = np.array([[t[4], t[5], 1.0] for t in trunks], np.float64).reshape(n, 3)
    ax /= np.linalg.norm(ax, axis=-1, keepdims=True)
    crowns = crowns or [((t[0], t[1], 500.0), (0.1, 0.1, 0.1)) for t in trunks]
    bushes = bushes or []
    f32 = lambda a, s: np.asarray(a, np.float32).reshape(s)
    return Forest(
        trunk_base=base,
        trunk_axis=ax.astype(np.float32),
        trunk_radius=f32([t[2] for t in trunks], (n,)),
        trunk_height=f32([t[3] for t in trunks], (n,)),
        crown_center=f32([c[0] for c in crowns], (n, 3)),
        crown_axes=f32([c[1] for c in crowns], (n, 3)),
        bush_center=f32([b[0] for b in bushes], (len(bushes), 3)),
        bush_axes=f32([b[1] for b in bushes], (len(bushes), 3)),
        tree_tint=np.ones((n, 3), np.float32),
        bush_tint=np.ones((len(bushes), 3), np.float32),
        sun_dir=np.array([0.3, 0.2, 0.93], np.float32) / np.linalg.norm([0.3, 0.2, 0.93]),
    )


def _reference_depth(forest: Forest, T_w_c, K, size):
    """float64 numpy ray casting written independently: ground plane, capped cylinders
    (in each trunk's own frame), ellipsoids. Returns (z-depth, class)."""
    w, h = size
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    pix = np.stack([u, v, np.ones_like(u)], -1).reshape(-1, 3)
    d_c = pix @ np.linalg.inv(K).T
    R, o = T_w_c[:3, :3], T_w_c[:3, 3]
    d = d_c @ R.T
    best = np.full(len(d), np.inf)
    cls = np.zeros(len(d), int)
    t_g = np.where(d[:, 2] < 0, -o[2] / np.where(d[:, 2] < 0, d[:, 2], -1), np.inf)
    best, cls = np.minimum(best, t_g), np.where(t_g < best, GROUND, cls)
    for i in range(forest.num_trees):
        a = forest.trunk_axis[i].astype(np.float64)
        # local frame with z along the axis
        e1 = np.cross([0.0, 1.0, 0.0], a)
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(a, e1)
        M = np.stack([e1, e2, a])  # world -> local
        ol = M @ (o - forest.trunk_base[i])
        dl = d @ M.T
        r, hgt = float(forest.trunk_radius[i]), float(forest.trunk_height[i])
        A = dl[:, 0] ** 2 + dl[:, 1] ** 2
        B = 2 * (ol[0] * dl[:, 0] + ol[1] * dl[:, 1])
        C = ol[0] ** 2 + ol[1] ** 2 - r * r
        disc = B * B - 4 * A * C
        with np.errstate(invalid="ignore", divide="ignore"):
            t = (-B - np.sqrt(disc)) / (2 * A)
        z = ol[2] + t * dl[:, 2]
        ok = (disc > 0) & (t > 0) & (z >= 0) & (z <= hgt)
        t = np.where(ok, t, np.inf)
        with np.errstate(invalid="ignore", divide="ignore"):
            tc = (hgt - ol[2]) / dl[:, 2]
        q = ol[None, :2] + tc[:, None] * dl[:, :2]
        okc = (tc > 0) & ((q**2).sum(-1) < r * r) & (ol[2] > hgt)
        t = np.minimum(t, np.where(okc, tc, np.inf))
        cls = np.where(t < best, TRUNK, cls)
        best = np.minimum(best, t)
    for centers, axes, label in (
        (forest.crown_center, forest.crown_axes, CROWN),
        (forest.bush_center, forest.bush_axes, BUSH),
    ):
        for c, e in zip(centers.astype(np.float64), axes.astype(np.float64), strict=True):
            ol, dl = (o - c) / e, d / e
            A, B, C = (dl**2).sum(-1), 2 * (dl @ ol), (ol**2).sum() - 1
            disc = B * B - 4 * A * C
            with np.errstate(invalid="ignore"):
                t = (-B - np.sqrt(disc)) / (2 * A)
            t = np.where((disc > 0) & (t > 0), t, np.inf)
            cls = np.where(t < best, label, cls)
            best = np.minimum(best, t)
    depth = np.where(np.isfinite(best), best, 0.0)  # d_c has z = 1: t is the z-depth
    return depth.reshape(h, w), np.where(np.isfinite(best), cls, SKY).reshape(h, w)


def _look(position, yaw, pitch=0.0, roll=0.0):
    return camera_pose(np.asarray(position, float), yaw, pitch, roll)


@pytest.fixture(scope="module")
def analytic_scene():
    trunks = [
        (4.0, 0.3, 0.3, 2.5, 0.0, 0.0),
        (6.0, -1.5, 0.25, 6.0, 0.1, -0.05),
        (9.0, 2.0, 0.4, 8.0, -0.08, 0.0),
    ]
    crowns = [
        ((4.0, 0.3, 500.0), (0.1, 0.1, 0.1)),
        ((6.3, -1.65, 7.0), (1.5, 1.2, 2.0)),
        ((8.5, 2.0, 6.5), (2.0, 2.0, 1.5)),
    ]
    bushes = [((3.0, -1.0, 0.3), (0.5, 0.4, 0.4))]
    return _forest(trunks, crowns, bushes), ForestConfig()


POSES = [
    ((0.0, 0.0, 1.5), 0.0, 0.0, 0.0),
    ((0.5, 0.2, 3.2), 0.1, 0.25, 0.1),  # above the first trunk's top: the cap is seen
    ((1.0, -0.5, 1.8), -0.2, -0.1, -0.15),
]


@pytest.mark.parametrize("pose", POSES)
def test_depth_matches_analytic_intersections(analytic_scene, pose):
    forest, fcfg = analytic_scene
    T = _look(*pose)
    K = intrinsics(SIZE, 70.0)
    out = render_poses(forest, fcfg, T, K, SIZE, cfg=RCFG)
    ref_d, ref_c = _reference_depth(forest, T, K, SIZE)
    same = out["surface"] == ref_c
    assert same.mean() > 0.995  # only grazing pixels may differ in float32
    both = same & (ref_d > 0) & (ref_d < 60)
    assert both.sum() > 0.5 * ref_d.size
    # float32 vs float64 ray casting. Grazing hits on cylinders and ellipsoids are
    # ill-conditioned: the root's sqrt(discriminant) turns its float32 rounding (~eps B^2)
    # into up to sqrt(2 eps) ~ 3.5e-4 relative depth (9e-5 measured, a grazing bush pixel).
    # Ground hits within 60 m (ray height component >= 0.025) stay within ~1e-5.
    np.testing.assert_allclose(out["depth"][both], ref_d[both], rtol=1e-3, atol=1e-4)
    assert np.all(out["depth"][out["surface"] == SKY] == 0)
    assert set(np.unique(ref_c)) >= {GROUND, TRUNK}


def test_cap_is_visible_from_above(analytic_scene):
    forest, fcfg = analytic_scene
    T = _look((4.0, 0.3, 4.0), 0.0, np.pi / 2 - 0.01)  # straight down over the short trunk
    K = intrinsics(SIZE, 70.0)
    out = render_poses(forest, fcfg, T, K, SIZE, cfg=RCFG)
    c = out["surface"][SIZE[1] // 2, SIZE[0] // 2]
    assert c == TRUNK
    # Geometry: the centre pixel is 0.5 px off the optical axis, which is 0.01 rad off the
    # vertical, so its z-depth to the cap is 1.5 m within ~1.2e-4 relative (float32: ~1e-7).
    np.testing.assert_allclose(out["depth"][SIZE[1] // 2, SIZE[0] // 2], 4.0 - 2.5, rtol=1e-3)
    # The upright trunk's cap normal is its axis, exactly (0, 0, 1) up to float32 rounding.
    assert np.allclose(out["normal"][SIZE[1] // 2, SIZE[0] // 2], [0, 0, 1], atol=1e-6)


@pytest.fixture(scope="module")
def real_view():
    fcfg = ForestConfig.preset("high_density", sun_azimuth_deg=40.0)
    forest = generate_forest(fcfg, np.random.default_rng(3), half_size=40.0)
    fl = generate_flight(forest, FlightConfig(events=()), 30, np.random.default_rng(4))
    forest, _, _ = clear_around_path(forest, fl.T_w_c[:, :3, 3], 0.6)
    T = fl.T_w_c[10]
    K = intrinsics(SIZE, 66.0)
    out = render_poses(forest, fcfg, T, K, SIZE, cfg=RenderConfig())
    return forest, fcfg, T, K, out


def test_pixels_project_back_onto_the_surfaces_they_hit(real_view):
    forest, _, T, K, out = real_view
    w, h = SIZE
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    z = out["depth"].astype(np.float64)
    p_c = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], -1)
    p_w = p_c @ T[:3, :3].T + T[:3, 3]
    s, inst = out["surface"], out["instance"]
    g = s == GROUND
    assert g.sum() > 100
    # Ground rays near the horizon are ill-conditioned: their height component d_z (down to
    # -1.7e-5 here, depths to 1e5 m) is a float32 sum of terms ~1 that may round by ~2.4e-7,
    # so the renderer's depth o_z / |d_z| and this float64 reconstruction disagree in height
    # by up to ~2.4e-7 z; plus float32 rounding of nearby depths (~1e-6 m).
    err_g = np.abs(p_w[g][:, 2])
    assert np.all(err_g <= 1e-5 + 3e-7 * z[g]), (err_g.max(), z[g][np.argmax(err_g)])
    tr = np.nonzero(s == TRUNK)
    assert len(tr[0]) > 50
    for y, x in zip(*tr, strict=True):
        i = inst[y, x]
        dist = point_segment_distance(
            p_w[y, x][None],
            forest.trunk_base[i : i + 1].astype(float),
            forest.trunk_axis[i : i + 1].astype(float),
            forest.trunk_height[i : i + 1].astype(float),
        )[0, 0]
        # float32 depth (rounding ~eps z; <= 3.5e-4 z along the ray at grazing hits, which
        # moves the point along the surface, not off it): 2e-3 of the depth.
        assert abs(dist - forest.trunk_radius[i]) < 2e-3 * max(1.0, z[y, x])
    cr = s == CROWN
    assert cr.sum() > 50
    i = inst[cr]
    q = (p_w[cr] - forest.crown_center[i]) / forest.crown_axes[i]
    # As for trunks: float32 depths of points <~ 40 m away on crowns of axes >~ 1 m: ~1e-5.
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=2e-3)
    assert np.all(inst[(s == GROUND) | (s == SKY)] == -1)


def test_stereo_pair_is_consistent(real_view):
    forest, fcfg, T, K, out = real_view
    B = 0.12
    right = render_poses(forest, fcfg, stereo_poses(T, B), K, SIZE, cfg=RenderConfig())
    zl, zr = out["depth"], right["depth"]
    v, u = np.nonzero((zl > 0.5) & (zl < 30))
    ur = u - K[0, 0] * B / zl[v, u]  # f B / Z pixels to the left
    inside = (ur >= 0) & (ur <= SIZE[0] - 1)
    v, u, ur = v[inside], u[inside], ur[inside]
    # Compare with the right depth, linearly interpolated along the row.
    x0 = np.floor(ur).astype(int)
    x1 = np.minimum(x0 + 1, SIZE[0] - 1)
    a = ur - x0
    zr_i = (1 - a) * zr[v, x0] + a * zr[v, x1]
    rel = np.abs(zr_i - zl[v, u]) / zl[v, u]
    assert np.mean(rel < 0.02) > 0.9  # the rest: occlusions and depth edges
    assert np.median(rel) < 1e-3


@pytest.mark.slow
def test_render_eager_jit_and_vmap_agree(real_view):
    forest, fcfg, T, K, out = real_view
    cfg = RenderConfig()
    scene = make_scene(forest, fcfg, cfg)
    eager = render_view(
        scene,
        jnp.asarray(T, jnp.float32),
        jnp.asarray(K, jnp.float32),
        height=SIZE[1],
        width=SIZE[0],
        cfg=cfg,
    )
    # float32 under XLA fusion (FMA, reassociation) vs op by op: equal up to rounding, which
    # grazing ground rays near the horizon amplify.
    assert np.mean(np.asarray(eager["surface"]) == out["surface"]) > 0.998
    same = np.asarray(eager["surface"]) == out["surface"]
    # Depth on pixels of the same class: grazing trunk/crown hits <= sqrt(2 eps) ~ 3.5e-4
    # relative (see test_depth_matches_analytic_intersections); grazing ground rays, whose
    # height component d_z ~ o_z / z is a float32 sum of terms ~1 rounding by ~2.4e-7, up to
    # ~2.4e-7 z / o_z relative (o_z = 1.8 m): (1e-3 + 2e-7 z) relative.
    e_d, o_d = np.asarray(eager["depth"])[same], out["depth"][same]
    assert np.all(np.abs(e_d - o_d) <= (1e-3 + 2e-7 * o_d) * o_d), np.abs(e_d - o_d).max()
    assert np.median(np.abs(np.asarray(eager["depth"]) - out["depth"])) < 1e-5
    np.testing.assert_allclose(
        np.asarray(eager["radiance"])[same], out["radiance"][same], atol=2e-2
    )
    T2 = np.stack([T, stereo_poses(T, 0.5)])
    both = render_poses(forest, fcfg, T2, K, SIZE, cfg=cfg, batch=2)
    # A batch of 2 is another compiled program than the default (padded) batch of 8 that
    # rendered `out`: the same per-pixel arithmetic, maybe fused otherwise: bounds as above.
    same2 = both["surface"][0] == out["surface"]
    assert same2.mean() > 0.998
    b_d, o_d2 = both["depth"][0][same2], out["depth"][same2]
    assert np.all(np.abs(b_d - o_d2) <= (1e-3 + 2e-7 * o_d2) * o_d2), np.abs(b_d - o_d2).max()
    assert not np.allclose(both["depth"][1], out["depth"])


def test_renderer_without_library_fusions_agrees(real_view):
    # view_renderer(library_fusions=False): the same arithmetic through XLA's own emitters
    # instead of YNNPACK's (whose sums of products are fused multiply-adds): equal up to
    # rounding, so the bounds of the eager comparison above hold.
    forest, fcfg, T, K, out = real_view
    cfg = RenderConfig()
    scene = make_scene(forest, fcfg, cfg)
    fn = view_renderer(SIZE[1], SIZE[0], cfg, library_fusions=False)
    assert fn is not view_renderer(SIZE[1], SIZE[0], cfg)
    P = jnp.asarray(np.stack([T] * 8), jnp.float32)  # render_poses' padded batch of 8
    fast = {k: np.asarray(v)[0] for k, v in fn(scene, P, jnp.asarray(K, jnp.float32)).items()}
    same = fast["surface"] == out["surface"]
    assert same.mean() > 0.998
    f_d, o_d = fast["depth"][same], out["depth"][same]
    assert np.all(np.abs(f_d - o_d) <= (1e-3 + 2e-7 * o_d) * o_d), np.abs(f_d - o_d).max()
    assert np.median(np.abs(fast["depth"] - out["depth"])) < 1e-5
    np.testing.assert_allclose(fast["radiance"][same], out["radiance"][same], atol=2e-2)
    assert np.array_equal(fast["instance"][same], out["instance"][same])


def test_render_rejects_bad_pose(real_view):
    forest, fcfg, T, K, _ = real_view
    with pytest.raises(ValueError, match="non-finite"):
        render_poses(forest, fcfg, np.full((4, 4), np.nan), K, SIZE)


def test_forest_density_presets_and_textures():
    # Constants (approx: float rounding of 1/36 written another way).
    assert ForestConfig.preset("high_density").density == pytest.approx(1 / 36)
    assert ForestConfig.preset("low_density").density == pytest.approx(1 / 144)
    assert ForestConfig.preset("winter").season == "winter"
    with pytest.raises(ValueError, match="unknown forest preset"):
        ForestConfig.preset("jungle")
    cfg = ForestConfig.preset("low_density", min_gap=0.0, trunk_radius=(0.01, 0.01))
    f = generate_forest(cfg, np.random.default_rng(0), half_size=100.0)
    expect = cfg.density * 200.0**2
    assert abs(f.num_trees - expect) < 4 * np.sqrt(expect)  # 4 Poisson std (seeded)
    f2 = generate_forest(
        ForestConfig.preset("high_density"), np.random.default_rng(0), half_size=30
    )
    d = np.hypot(*(f2.trunk_base[:, None, :2] - f2.trunk_base[None, :, :2]).transpose(2, 0, 1))
    d[np.diag_indices_from(d)] = np.inf
    gap = d - f2.trunk_radius[:, None] - f2.trunk_radius[None, :]
    assert gap.min() >= 0.5 - 1e-4  # float32 positions ~30 m: ulp 2e-6
    # Winter snow has much less ground texture than summer leaf litter (clean renders).
    T = _look((0.0, 0.0, 1.5), 0.0, 0.5)  # looking down at the ground
    stds = {}
    for season in ("summer", "winter"):
        fc = ForestConfig.preset(season, sun_azimuth_deg=0.0)
        empty = _forest([(500.0, 500.0, 0.1, 1.0, 0.0, 0.0)])._replace(sun_dir=f.sun_dir)
        out = render_poses(empty, fc, T, intrinsics(SIZE, 66.0), SIZE, cfg=RCFG)
        img = np.asarray(fx.to_display(out["radiance"]))
        stds[season] = img.mean(-1)[out["surface"] == GROUND].std() / img.mean()
    assert stds["winter"] < 0.4 * stds["summer"]


# ----------------------------------------------------------------------------- effects


def test_auto_exposure_lags_and_saturates():
    cfg = EffectsConfig(ae_rate=0.2, ae_target=0.2)
    b = np.r_[np.full(10, 0.05), np.full(30, 0.8)]  # leaving shade: 16x brighter
    gains, nxt = fx.auto_exposure_gains(jnp.asarray(b), cfg)
    gains = np.asarray(gains)
    # Each float32 step rounds the gain by ~5 eps relative, and the update contracts gain
    # errors by (1 - rate) = 0.8: at most ~5 eps / rate = 25 eps (3e-6) from the exact gains.
    np.testing.assert_allclose(gains[:10], 0.2 / 0.05, rtol=1e-5)  # converged in the shade
    # Reference: log-gain error shrinks by (1 - rate) each frame after the jump.
    err = np.log(gains[10:] * 0.8 / 0.2)
    np.testing.assert_allclose(err[1:], err[:-1] * 0.8, rtol=1e-4, atol=1e-6)
    assert float(nxt) == pytest.approx(gains[-1] * (0.2 / (gains[-1] * 0.8)) ** 0.2, rel=1e-5)
    # The first bright frames are over-exposed (saturated), later ones are not.
    rad = jnp.full((8, 8, 3), 0.8)
    first = fx.to_display(rad * gains[10])
    late = fx.to_display(rad * gains[-1])
    assert np.all(np.asarray(first) == 1.0)
    assert np.all(np.asarray(late) < 0.99)
    off, _ = fx.auto_exposure_gains(jnp.asarray(b), EffectsConfig(auto_exposure=False))
    np.testing.assert_array_equal(np.asarray(off), 1.0)
    # jit and vmap agree with eager: other programs, each within ~3e-6 of the exact gains
    # (see above), so within 2 x 3e-6 of each other.
    g_jit = jax.jit(lambda x: fx.auto_exposure_gains(x, cfg)[0])(jnp.asarray(b))
    np.testing.assert_allclose(np.asarray(g_jit), gains, rtol=6e-6)
    g_vm = jax.vmap(lambda x: fx.auto_exposure_gains(x, cfg)[0])(jnp.stack([b, b]))
    np.testing.assert_allclose(np.asarray(g_vm)[1], gains, rtol=6e-6)


def _impulse(h=41, w=81):
    img = np.zeros((h, w, 3), np.float32)
    img[h // 2, w // 2] = 1.0
    return jnp.asarray(img)


def test_motion_blur_length_grows_with_angular_velocity():
    K = jnp.asarray(intrinsics((81, 41), 60.0), jnp.float32)
    img = _impulse()
    depth = jnp.full((41, 81), 5.0)
    T = 0.02
    lengths = []
    for w in (0.0, 1.0, 2.0, 4.0):
        out = np.asarray(
            fx.motion_blur(img, depth, K, jnp.array([0.0, w, 0.0]), jnp.zeros(3), T, 33)
        )
        # Energy (nearly) kept: the gathered trail's bilinear weights do not sum to exactly 1
        # where the flow varies over the image (not rounding; 0.1% measured).
        np.testing.assert_allclose(out.sum(), img.sum(), rtol=1e-2)
        cols = np.nonzero(out[20, :, 0] > 1e-4)[0]
        lengths.append(cols.max() - cols.min())
        # The trail is horizontal for a yaw rate (rotation about camera y).
        assert np.all(out[[0, 10, 30, 40]] < 1e-6)
    assert lengths[0] == 0 and lengths[1] < lengths[2] < lengths[3]
    f = float(K[0, 0])
    for w, n in zip((2.0, 4.0), lengths[2:], strict=True):
        assert abs(n - f * w * T) <= 2.0  # f * omega * shutter pixels (trail ends: +-1 px each)
    # Identity without motion, and jit/vmap equal eager.
    zero = fx.motion_blur(img, depth, K, jnp.zeros(3), jnp.zeros(3), T, 9)
    np.testing.assert_allclose(np.asarray(zero), np.asarray(img), atol=1e-6)  # 9 x v / 9: ulps
    args = (img, depth, K, jnp.array([0.3, 2.0, 0.1]), jnp.array([0.5, 0.0, 1.0]))
    ref = fx.motion_blur(*args, T, 9)
    jit = jax.jit(lambda *a: fx.motion_blur(*a, T, 9))(*args)
    vm = jax.vmap(lambda i: fx.motion_blur(i, *args[1:], T, 9))(jnp.stack([img, img]))
    # Other programs round the sample positions (x + flow at x <= 81: ulp 7.6e-6) apart by a
    # few 1e-6 px; the impulse's bilinear footprint has slope <= 1 per px: <~ 5e-6.
    np.testing.assert_allclose(np.asarray(jit), np.asarray(ref), atol=5e-6)
    np.testing.assert_allclose(np.asarray(vm)[1], np.asarray(ref), atol=5e-6)


def test_translation_blur_depends_on_depth():
    K = jnp.asarray(intrinsics((81, 41), 60.0), jnp.float32)
    img = _impulse()
    spread = []
    for z in (2.0, 8.0):
        out = np.asarray(
            fx.motion_blur(
                img, jnp.full((41, 81), z), K, jnp.zeros(3), jnp.array([4.0, 0.0, 0.0]), 0.05, 33
            )
        )
        cols = np.nonzero(out[20, :, 0] > 1e-4)[0]
        spread.append(cols.max() - cols.min())
    assert spread[0] > 2 * spread[1]


def test_sensor_noise_statistics():
    sig = jnp.full((200, 200, 3), 0.25)
    out = np.asarray(fx.sensor_noise(sig, jax.random.key(0), 0.01, 0.002))
    # Statistical (threefry: the same draws everywhere): the mean of 1.2e5 samples of std
    # 0.025 has std 7e-5 (1e-3 is 14 std); the std's relative std is 1 / sqrt(2N) = 2e-3.
    assert abs(out.mean() - 0.25) < 1e-3
    np.testing.assert_allclose(out.std(), np.sqrt(0.002 * 0.25 + 0.01**2), rtol=0.02)
    out2 = np.asarray(fx.sensor_noise(sig, jax.random.key(1), 0.01, 0.002))
    assert not np.allclose(out, out2)


def test_vignetting_falloff():
    K = jnp.asarray(intrinsics((64, 48), 60.0), jnp.float32)
    v = np.asarray(fx.vignetting_map(48, 64, K, 0.4))
    assert v.max() <= 1.0 and v[24, 32] > 0.999
    # float32 falloff of values <= 1: a few ulp; mirrored offsets from the centre are exact.
    np.testing.assert_allclose([v[0, 0], v[0, 63], v[47, 0], v[47, 63]], 0.6, atol=1e-5)
    np.testing.assert_allclose(v, v[::-1, ::-1], atol=1e-6)  # symmetric about the centre


def test_lens_glare_veils_only_with_a_bright_source():
    rng = np.random.default_rng(1)
    rad = jnp.asarray(rng.uniform(0, 1.0, (30, 40, 3)), jnp.float32)
    # Nothing above the threshold: the veil is exactly 0 and rad + 0 is rad.
    np.testing.assert_array_equal(np.asarray(fx.lens_glare(rad, 0.5, 4.0)), np.asarray(rad))
    sun = rad.at[10:13, 20:23].set(200.0)  # a sun disk of 9 pixels
    out = np.asarray(fx.lens_glare(sun, 0.5, 4.0))
    veil = 0.5 * 9 * (200.0 - 4.0) / (30 * 40)
    # A float32 mean of 9 exact excesses and 1191 zeros, a product and a sum: a few ulp.
    np.testing.assert_allclose(out[0, 0], np.asarray(sun)[0, 0] + veil, rtol=1e-5)
    # The veil lowers the contrast of the display image at the same exposure.
    img = np.asarray(fx.to_display(jnp.asarray(out) * 0.5))
    ref = np.asarray(fx.to_display(sun * 0.5))
    assert img[15:, :].std() < ref[15:, :].std()


def test_all_effects_off_is_the_clean_render():
    rng = np.random.default_rng(0)
    rad = jnp.asarray(rng.uniform(0, 1.5, (24, 32, 3)), jnp.float32)
    depth = jnp.asarray(rng.uniform(1, 9, (24, 32)), jnp.float32)
    K = jnp.asarray(intrinsics((32, 24), 60.0), jnp.float32)
    args = (rad, depth, K, 1.0, jnp.array([0.0, 3.0, 0.0]), jnp.ones(3), jax.random.key(0))
    off = fx.camera_image(*args, EffectsConfig.off())
    # Every effect off: rad * 1.0 (exact), then the same to_display ops, eagerly: exact.
    np.testing.assert_array_equal(np.asarray(off), np.asarray(fx.to_display(rad)))
    on = fx.camera_image(*args, EffectsConfig())
    assert not np.allclose(np.asarray(on), np.asarray(off))
    for name in ("motion_blur", "noise", "vignetting"):
        one = fx.camera_image(*args, EffectsConfig.off(**{name: True}))
        assert not np.allclose(np.asarray(one), np.asarray(off)), name


# ----------------------------------------------------------------------------- flights


def test_flight_is_smooth_collision_free_and_has_all_segments():
    fcfg = ForestConfig.preset("high_density")
    forest = generate_forest(fcfg, np.random.default_rng(1), half_size=110.0)
    cfg = FlightConfig()
    fl = generate_flight(forest, cfg, 1400, np.random.default_rng(2))
    labels = np.array(fl.labels)
    assert set(labels) <= set(SEGMENT_LABELS)
    # Every mode appears (a close pass whose trunk cannot be placed is flown as cruise).
    assert set(labels) >= set(SEGMENT_LABELS) - {"close_pass"}
    p = fl.T_w_c[:, :3, 3]
    speed = np.linalg.norm(np.diff(p, axis=0), axis=-1) * cfg.fps
    cruise = (labels[1:] == "cruise") & (labels[:-1] == "cruise")
    # Behaviour of the flight generator (not rounding), as the thresholds below.
    assert abs(np.median(speed[cruise]) - 1.5) < 0.1
    acc = np.linalg.norm(np.diff(p, 2, axis=0), axis=-1) * cfg.fps**2
    assert acc.max() < 12.0  # dynamically plausible (about 1 g at most)
    rot = labels == "pure_rotation"
    assert speed[rot[1:] & rot[:-1]].max() < 0.06  # no translation while turning on the spot
    w = np.rad2deg(np.linalg.norm(fl.omega_c, axis=-1))
    assert np.median(w[labels == "fast_yaw"]) > 60 and np.median(w[labels == "cruise"]) < 25
    assert p[labels == "climb", 2].max() > cfg.altitude_m + 1.2
    cleared, removed, _ = clear_around_path(forest, p, fl.clear_radius)
    assert removed < 0.05 * forest.num_trees + 30  # avoidance keeps the clearing small
    dist = point_segment_distance(
        p,
        cleared.trunk_base.astype(float),
        cleared.trunk_axis.astype(float),
        cleared.trunk_height.astype(float),
    )
    # 1e-6: float64 rounding of distances ~100 m (~1e-14) against the generator's own check.
    assert (dist - cleared.trunk_radius[None]).min() >= cfg.clearance_m - 1e-6
    og = labels == "open_ground"
    d_og = dist[og] - cleared.trunk_radius[None]
    assert d_og.min() >= cfg.open_ground_radius_m - 1e-6


def test_camera_velocities_match_known_motion():
    fps = 20.0
    t = np.arange(30) / fps
    T = np.stack([camera_pose([1.5 * ti, 0.0, 2.0], 0.8 * ti) for ti in t])
    omega, vel = camera_velocities(T, fps)
    # Constant rates: differences of float64 poses are exact up to rounding (~1e-15 / dt =
    # 2e-14); 1e-9 still shows a timing error of 1e-6 (1e-3 would hide a 0.1 % one).
    # yaw about world z = about camera -y for a level camera
    np.testing.assert_allclose(omega[5:-5], [[0.0, -0.8, 0.0]] * 20, atol=1e-9)
    speed = np.linalg.norm(vel, axis=-1)
    np.testing.assert_allclose(speed[1:-1], 1.5, rtol=1e-9)
    R = camera_pose([0, 0, 0], 0.3, 0.2, -0.1)[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(so3_log(np.eye(3)), 0.0, atol=1e-12)


# ----------------------------------------------------------------------------- sequences


@pytest.fixture(scope="module")
def small_seq():
    return simulate_sequence(seed=5, num_frames=12, image_size=SIZE, forest="summer")


def test_simulate_sequence_contract(small_seq):
    s = small_seq
    assert isinstance(s, InMemorySequence) and isinstance(s, Sequence)
    n, (w, h) = 12, SIZE
    assert len(s) == n and s.frames.shape == (n, h, w, 3) and s.frames.dtype == np.float32
    assert s.depths.shape == (n, h, w) and s.stereo_depths.shape == (n, h, w)
    assert s.poses.shape == (n, 4, 4) and s.K.shape == (3, 3)
    assert s.baseline == pytest.approx(0.12) and s.fps == 20.0
    np.testing.assert_allclose(s.timestamps, np.arange(n) / 20.0)  # the same formula: exact
    assert 0.0 <= s.frames.min() and s.frames.max() <= 1.0
    for key in ("segments", "exposure_gain", "overexposed_fraction", "blur_px", "sun_in_view"):
        assert len(s.meta[key]) == n, key
    assert s.meta["seed"] == 5 and s.meta["forest"]["season"] == "summer"
    assert set(s.meta["segments"]) <= {
        "cruise",
        "fast_yaw",
        "pure_rotation",
        "climb",
        "open_ground",
    }
    assert s.right(0).shape == (h, w, 3) and s.surface(0).shape == (h, w)
    import json

    json.dumps(s.meta)  # serialisable


def test_simulation_is_deterministic_by_seed(small_seq):
    again = simulate_sequence(seed=5, num_frames=12, image_size=SIZE, forest="summer")
    for a, b in (
        (small_seq.frames, again.frames),
        (small_seq.depths, again.depths),
        (small_seq.stereo_depths, again.stereo_depths),
        (small_seq.poses, again.poses),
        (small_seq.right_frames, again.right_frames),
    ):
        np.testing.assert_array_equal(a, b)  # the same seed and programs: bit-identical
    assert small_seq.meta == again.meta
    other = simulate_sequence(seed=6, num_frames=12, image_size=SIZE, forest="summer")
    assert not np.array_equal(other.frames, small_seq.frames)
    assert not np.array_equal(other.poses, small_seq.poses)


@pytest.mark.slow
def test_stereo_depth_close_to_exact_depth():
    s = simulate_sequence(
        seed=7,
        num_frames=3,
        image_size=(320, 240),
        forest="summer",
        effects=EffectsConfig.off(),
        flight=FlightConfig(events=()),
    )
    d, sd = s.depths, s.stereo_depths
    m = (sd > 0) & (d > 0.5) & (d < 8.0)
    assert m.mean() > 0.3
    rel = np.abs(sd[m] - d[m]) / d[m]
    assert np.median(rel) < 0.06
    # The SGBM wrapper against an exact disparity on a shifted random texture.
    rng = np.random.default_rng(0)
    tex = (rng.uniform(0, 1, (60, 140)) > 0.5).astype(np.float32)
    tex = np.repeat(np.repeat(tex, 2, 0), 2, 1)[:120]
    left, right = tex[:, :240], tex[:, 8:248]  # x_left - x_right = 8 px
    depth = sgbm_depth(left, right, 200.0, 0.1, StereoConfig(num_disparities=32))
    valid = depth[:, 40:] > 0
    assert valid.mean() > 0.8
    # SGBM, not rounding: an exact 8 px shift (1/16 px disparity steps); 2% is 0.16 px.
    np.testing.assert_allclose(np.median(depth[:, 40:][valid]), 200.0 * 0.1 / 8.0, rtol=0.02)


def test_simulate_rejects_bad_arguments():
    with pytest.raises(ValueError, match="num_frames"):
        simulate_sequence(seed=0, num_frames=0, image_size=SIZE)
    with pytest.raises(ValueError, match="image_size"):
        simulate_sequence(seed=0, num_frames=2, image_size=(8, 8))
    with pytest.raises(ValueError, match="unknown forest preset"):
        simulate_sequence(seed=0, num_frames=2, image_size=SIZE, forest="mars")
    with pytest.raises(ValueError, match="events"):
        FlightConfig(events=("loop",))


def test_make_forest_writes_splits_and_resumes(tmp_path):
    import importlib.util
    import json
    from pathlib import Path

    from introspect_jax.data.formats import read_sequence

    path = Path(__file__).resolve().parents[1] / "experiments" / "make_forest.py"
    spec = importlib.util.spec_from_file_location("make_forest", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = tmp_path / "ds"
    argv = [
        "--config",
        "smoke",
        "--workdir",
        str(out),
        "--set",
        "num_frames=3",
        "--no-progress",
    ]
    assert mod.main(argv) == 0
    train = (out / "train.txt").read_text().split()
    val = (out / "val.txt").read_text().split()
    test = (out / "test.txt").read_text().split()
    assert train == ["seq_0000_summer"] and val == ["seq_0001_winter", "seq_0002_high_density"]
    assert test == ["seq_0003_low_density"]
    seq = read_sequence(out / val[1])
    assert len(seq) == 3 and seq.meta["split"] == "val" and seq.meta["preset"] == "high_density"
    stamp = (out / train[0] / "rgb" / "000000.png").stat().st_mtime_ns
    (out / val[0] / "meta.json").unlink()  # as if killed before finishing
    assert mod.main(argv) == 0
    info = json.loads((out / "dataset.json").read_text())
    assert info["skipped"] == 3
    assert (out / train[0] / "rgb" / "000000.png").stat().st_mtime_ns == stamp
    assert (out / val[0] / "meta.json").is_file()
