"""Planning: library selection, collision labels on known geometry, targets, control, flight."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from introspect_jax import planning as P
from introspect_jax.introspection import targets
from introspect_jax.planning import library as L


def _intrinsics(w, h, hfov):
    f = 0.5 * w / np.tan(0.5 * np.deg2rad(hfov))
    return np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])


def test_library_is_78_distinct_with_straight_first():
    paths, idx = P.trajectory_library()
    cands, controls = P.candidate_paths()
    assert cands.shape == (2401, 26, 3) and paths.shape == (78, 26, 3)
    assert len(set(idx.tolist())) == 78
    # The straight path's controls are the grid's exact 0, so its x, y stay exactly 0.
    np.testing.assert_array_equal(controls[idx[0]], 0.0)
    np.testing.assert_allclose(paths[0][:, :2], 0.0, atol=1e-12)
    # Every path has arc length 5 m and starts at the origin heading +z.
    seg = np.linalg.norm(np.diff(cands, axis=1), axis=-1).sum(-1)
    # float64 sums of 25 straight 0.2 m steps: ~1e-15.
    np.testing.assert_allclose(seg, 5.0, rtol=1e-9)
    # Geometry, not rounding: the first step already turns, by <= 0.040 in x (largest control).
    np.testing.assert_allclose(cands[:, 1] / 0.2, [[0, 0, 1]] * 2401, atol=0.05)
    # Deterministic and cached.
    assert P.trajectory_library()[0] is paths


def test_max_dispersion_matches_brute_force():
    cfg = L.LibraryConfig(values_per_control=3, samples=11, num_selected=12)
    cands, controls = P.candidate_paths(cfg)
    start = int(np.argmin(np.abs(controls).sum(-1)))
    got = P.max_dispersion(cands, 12, start)
    # Brute force: at each step, each candidate's min mean distance to the chosen set.
    chosen = [start]
    for _ in range(11):
        best, best_d = None, -1.0
        for i in range(len(cands)):
            if i in chosen:
                continue
            d = min(
                np.mean([np.linalg.norm(cands[i][k] - cands[j][k]) for k in range(11)])
                for j in chosen
            )
            # Differences ~1e-16 (another summation order) count as ties, which go to the
            # lowest index as np.argmax's; mirror-image candidates tie bit for bit.
            if d > best_d + 1e-12:
                best, best_d = i, d
        chosen.append(best)
    assert got.tolist() == chosen


def test_wall_blocks_exactly_the_trajectories_that_reach_it():
    w, h, z0 = 320, 240, 4.0
    K = _intrinsics(w, h, 120.0)
    depth = np.full((h, w), z0, np.float32)
    paths, _ = P.trajectory_library()
    cfg = P.CollisionConfig(block=2, max_range=20.0, min_support=1)
    got = np.asarray(P.label_depth(depth, K, paths, cfg=cfg))
    reach = z0 - paths[..., 2].max(-1)  # distance from each path to the plane z = z0
    r = cfg.vehicle_radius + cfg.margin
    # Paths within 3 cm of the radius may go either way (2x2 blocks of pixels, not rounding);
    # here the nearest is 0.10 m off it.
    sure = np.abs(reach - r) > 0.03
    np.testing.assert_array_equal(got[sure], (reach < r)[sure])
    assert got.any() and (~got).any()
    # Free space (sky: no depth) gives no collision; all-unknown as occupied blocks all.
    free = np.zeros((h, w), np.float32)
    assert not np.asarray(P.label_depth(free, K, paths, cfg=cfg)).any()
    occ = P.CollisionConfig(block=8, unknown="occupied", unknown_depth=2.0)
    assert np.asarray(P.label_depth(free, K, paths, cfg=occ)).all()


def test_pole_blocks_paths_passing_near_it_against_numpy_reference():
    w, h = 160, 120
    K = _intrinsics(w, h, 90.0)
    # A thin vertical pole at x = 0.6, z = 2.5 (camera frame), radius 0.1: render its depth.
    u = np.arange(w)
    x_ray = (u - K[0, 2]) / K[0, 0]
    cx, cz, rad = 0.6, 2.5, 0.1
    # Ray (x_ray t, ., t) hits the circle (x - cx)^2 + (z - cz)^2 = rad^2.
    a = x_ray**2 + 1
    b = -2 * (x_ray * cx + cz)
    c = cx**2 + cz**2 - rad**2
    disc = b**2 - 4 * a * c
    t = np.where(disc >= 0, (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a), 0.0)
    depth = np.repeat(t[None, :], h, 0).astype(np.float32)
    paths, _ = P.trajectory_library()
    cfg = P.CollisionConfig(block=1, min_support=1)
    got = np.asarray(P.label_depth(depth, K, paths, cfg=cfg))
    # Numpy reference: every pixel's point, brute-force distances.
    vv, uu = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    pts = np.stack([(uu - K[0, 2]) / K[0, 0] * depth, (vv - K[1, 2]) / K[1, 1] * depth, depth], -1)
    pts = pts[depth > 0]
    d = np.linalg.norm(paths[:, :, None, :] - pts[None, None], axis=-1).min(axis=(1, 2))
    # float32 distances are ~3e-7 m from these float64 ones, and every path's distance is
    # >= 0.043 m from the threshold: the labels agree exactly (also under jit and vmap).
    np.testing.assert_array_equal(got, d < cfg.vehicle_radius + cfg.margin)
    assert got[0]  # the straight path passes 0.5 m from the pole's surface: too close
    # jit, vmap and the point-cloud entry agree.
    batch = np.asarray(P.label_depth_batch(np.stack([depth, depth * 0]), K, paths, cfg=cfg))
    np.testing.assert_array_equal(batch[0], got)
    assert not batch[1].any()
    valid = np.ones(len(pts), bool)
    np.testing.assert_array_equal(np.asarray(P.label_points(pts, valid, paths, cfg=cfg)), got)


def test_best_trajectory_avoids_obstacle_and_follows_goal():
    lib = P.load_library()
    K = _intrinsics(160, 120, 90.0)
    free = np.zeros((120, 160), np.float32)
    state = P.initial_state([0, 0, 1.5], 0.0, 1.5)
    res = P.plan(free, K, state, lib)
    assert int(res["best"]) == 0  # straight to the goal when nothing is in the way
    wall = free.copy()
    wall[:, 74:86] = 3.0  # a pole straight ahead, 3 m away
    res = P.plan(wall, K, state, lib)
    assert not bool(res["collides"][res["best"]])
    assert bool(res["collides"][0])


def test_targets():
    a = np.array([[True, False, True, True], [False, False, False, False]])
    b = np.array([[True, True, True, False], [False, False, False, False]])
    np.testing.assert_allclose(targets.trajectory_agreement(a, b), [0.5, 1.0])  # exact fractions
    est = np.array([[0.5, 0.0], [0.25, 0.1]], np.float32)
    ds = np.array([[2.0, 4.0], [2.0, 0.0]], np.float32)
    err, n = targets.idepth_error(est, ds)
    assert int(n) == 2
    np.testing.assert_allclose(float(err), (0.0 + 0.25) / 2)  # binary fractions: exact
    err, n = targets.idepth_error(np.zeros((2, 2)), ds)
    assert np.isnan(float(err)) and int(n) == 0
    np.testing.assert_array_equal(targets.failure(np.array([0.2, 0.7]), 0.5), [0, 1])
    with pytest.raises(ValueError, match="label shapes"):
        targets.trajectory_agreement(a, b[:, :3])


def test_controller_tracks_a_curved_trajectory():
    paths, _ = P.trajectory_library()
    lib_c = paths[5]  # a curved one
    state = P.initial_state([0, 0, 1.5], 0.3, 1.5)
    from introspect_jax.planning.control import body_to_world, camera_rotation

    path_w = np.asarray(body_to_world(jnp.asarray(lib_c, jnp.float32), state))
    # Densify and extend the path so the carrot never runs out.
    fine = np.concatenate(
        [np.linspace(path_w[i], path_w[i + 1], 10, endpoint=False) for i in range(len(path_w) - 1)]
    )
    step = jax.jit(lambda s, p: P.control_step(s, p, 0.05))
    errs = []
    for _ in range(50):  # 2.5 s: most of the 5 m
        state, info = step(state, fine)
        errs.append(float(info["cross_track"]))
    assert max(errs) < 0.1, max(errs)  # the stated tracking error: 10 cm
    # The camera model is the world's (same T_w_c convention).
    from introspect_jax.world.flight import camera_pose

    np.testing.assert_allclose(  # float32 cos/sin of 0.7 vs float64: ~1e-7
        np.asarray(camera_rotation(jnp.float32(0.7))),
        camera_pose(np.zeros(3), 0.7)[:3, :3],
        atol=1e-6,
    )


def test_emergency_maneuvers():
    paths = P.emergency_paths()
    # float64 construction: z is exactly 0; end points 1.5 m away up to ~1e-16.
    assert paths.shape[0] == 8 and np.allclose(paths[..., 2], 0.0)  # in the image plane
    np.testing.assert_allclose(np.linalg.norm(paths[:, -1], axis=-1), 1.5)  # 0.5 m/s * 3 s
    none = np.zeros((1, 3), np.float32)
    assert P.EMERGENCY_NAMES[int(P.choose_emergency(none, np.zeros(1, bool), 1.5))] == "up"
    # At the ceiling, up is out; obstacle on the left: go right (or down-right).
    pts = np.array([[-1.0, 0.0, 0.3], [-1.0, 1.0, 0.3], [-1.0, -1.0, 0.3]], np.float32)
    name = P.EMERGENCY_NAMES[int(P.choose_emergency(pts, np.ones(3, bool), 3.4))]
    assert name in ("right", "down_right")
    # Restricted to some directions: the same rule among them.
    only = ("up", "left", "down")
    name = P.EMERGENCY_NAMES[int(P.choose_emergency(pts, np.ones(3, bool), 3.4, allowed=only))]
    assert name == "down"  # up ends above the ceiling, left runs into the points
    with pytest.raises(ValueError, match="allowed"):
        P.choose_emergency(pts, np.ones(3, bool), 1.5, allowed=("sideways",))


def test_altitude_hold_adds_to_the_planner_and_is_the_planner_without_it():
    lib = P.load_library()
    K = np.array([[50.0, 0.0, 32.0], [0.0, 50.0, 24.0], [0.0, 0.0, 1.0]], np.float32)
    depth = np.zeros((48, 64), np.float32)
    depth[20:30, 28:36] = 3.0  # an obstacle ahead
    high = P.initial_state([0.0, 0.0, 2.6], 0.0, 1.5)
    ref = P.plan(depth, K, high, lib)
    for same in (
        P.plan(depth, K, high, lib, 1.8),  # w_hold = 0 by default
        P.plan(depth, K, high, lib, None, cfg=P.PlannerConfig(w_hold=0.5)),
    ):
        # Without a hold term plan() skips it (Python branch): the same program, exact.
        np.testing.assert_array_equal(np.asarray(ref["cost"]), np.asarray(same["cost"]))
    held = P.plan(depth, K, high, lib, 1.8, cfg=P.PlannerConfig(w_hold=0.5))
    assert float(ref["path_w"][-1, 2]) > 2.6  # without the hold it climbs over the obstacle
    assert float(held["path_w"][-1, 2]) < 2.0  # with it, it heads down towards 1.8 m
    assert not bool(held["collides"][held["best"]])


@pytest.mark.slow
def test_closed_loop_forest_flight_100m_without_collision():
    from introspect_jax import world
    from introspect_jax.world.forest import point_segment_distance

    fcfg = world.ForestConfig.preset("high_density")
    forest = world.generate_forest(fcfg, np.random.default_rng(0), center=(60, 0), half_size=70)
    forest, _, _ = world.clear_around_path(forest, np.array([[0.0, 0.0, 1.5]]), 2.0)
    rcfg = world.RenderConfig(hfov_deg=100.0, shadows=False, octaves=1)
    size = (96, 72)
    K = world.intrinsics(size, rcfg.hfov_deg)

    def depth_fn(T):
        return world.render_poses(forest, fcfg, T, K, size, cfg=rcfg, batch=1)["depth"]

    tb, ta = forest.trunk_base.astype(np.float64), forest.trunk_axis.astype(np.float64)
    th = forest.trunk_height.astype(np.float64)

    def dist_fn(p):
        d = (point_segment_distance(p[None], tb, ta, th)[0] - forest.trunk_radius).min()
        if forest.num_bushes:  # conservative: distance to the bush's bounding sphere
            db = np.linalg.norm(forest.bush_center - p[None], axis=-1) - forest.bush_axes.max(-1)
            d = min(d, db.min())
        return min(d, p[2])

    state = P.initial_state([0.0, 0.0, 1.5], 0.0, 1.5)
    log = P.fly(depth_fn, dist_fn, state, K, num_frames=1400)
    assert not log.collided, (log.clearance.min(), len(log.position))
    assert log.distance >= 100.0
    speed = np.linalg.norm(np.diff(log.position, axis=0), axis=-1) * 20.0
    assert abs(np.median(speed) - 1.5) < 0.1  # the controller's speed tracking, not rounding


def test_labels_from_exact_and_stereo_depth_agree_on_clean_frames_not_on_corrupted():
    from introspect_jax import world

    seq = world.simulate_sequence(
        seed=3, num_frames=8, image_size=(160, 120), effects=world.EffectsConfig.off()
    )
    lib = P.load_library()
    rng = np.random.default_rng(0)
    clean, bad = [], []
    for i in range(0, len(seq), 2):
        exact, stereo = seq.depth(i), seq.stereo_depth(i)
        ref = np.asarray(P.label_depth(stereo, seq.K, lib.paths))
        if ref.all() or not ref.any():
            continue  # a frame where every (or no) trajectory collides tells nothing
        ours = P.label_depth(exact, seq.K, lib.paths)
        clean.append(float(targets.trajectory_agreement(ours, ref)))
        # A perception whose depth is off by a log-normal factor (sigma 0.7) per 8 x 8 block
        # (coherent surfaces of wrong depth: what the support test cannot remove).
        factor = np.kron(np.exp(rng.normal(0.0, 0.7, (15, 20))), np.ones((8, 8)))
        corrupted = (exact * factor).astype(np.float32)
        wrong = P.label_depth(corrupted, seq.K, lib.paths)
        bad.append(float(targets.trajectory_agreement(wrong, ref)))
    assert len(clean) >= 2
    assert np.mean(clean) > 0.8, clean
    assert np.mean(bad) < 0.5, bad
    assert min(clean) > max(bad)


def _supported_nearest(depth, b, k, rel):
    """Numpy reference of the obstacle depth per block: the nearest depth with at least k of
    the block's valid depths in [d, d (1 + rel)] (inf when none)."""
    h, w = depth.shape[0] // b, depth.shape[1] // b
    out = np.full((h, w), np.inf)
    for r in range(h):
        for c in range(w):
            v = depth[r * b : (r + 1) * b, c * b : (c + 1) * b].ravel()
            v = v[v > 0]
            for d in np.sort(v):
                if np.sum((v >= d) & (v <= d * (1 + rel))) >= k:
                    out[r, c] = d
                    break
    return out


@pytest.mark.parametrize("k,rel", [(1, 0.1), (3, 0.1), (12, 0.1), (12, 0.3)])
def test_obstacle_depth_is_the_nearest_supported_depth_against_numpy(k, rel):
    rng = np.random.default_rng(k)
    w, h = 48, 32
    K = _intrinsics(w, h, 40.0)
    # Surfaces at a few depths, holes, and lone near outliers.
    depth = np.repeat(np.repeat(rng.uniform(1.0, 6.0, (4, 6)), 8, 0), 8, 1)
    depth = depth * np.exp(rng.normal(0, 0.03, depth.shape))
    depth[rng.random(depth.shape) < 0.4] = 0.0
    depth[rng.random(depth.shape) < 0.02] = 0.3
    depth = depth.astype(np.float32)
    cfg = P.CollisionConfig(block=8, min_support=k, support_rel=rel, max_range=20.0)
    pts, valid = P.depth_to_obstacles(depth, K, cfg)
    ref = _supported_nearest(depth, 8, k, rel)
    z = np.asarray(pts)[:, 2].reshape(ref.shape)
    np.testing.assert_array_equal(np.asarray(valid).reshape(ref.shape), np.isfinite(ref))
    # The same float32 value is selected (sorting is exact); only the product d (1 + rel)
    # could round differently, on values this test does not produce within 1 ulp.
    np.testing.assert_array_equal(z[np.isfinite(ref)], ref[np.isfinite(ref)].astype(np.float32))


def test_a_lone_near_outlier_blocks_nothing_with_the_default_support():
    w, h = 160, 120
    K = _intrinsics(w, h, 123.0)
    depth = np.zeros((h, w), np.float32)
    paths, _ = P.trajectory_library()
    depth[60, 80] = 1.0  # one pixel 1 m ahead, on the straight path
    default = P.CollisionConfig()
    assert not np.asarray(P.label_depth(depth, K, paths, cfg=default)).any()
    nearest = P.CollisionConfig(min_support=1)
    assert np.asarray(P.label_depth(depth, K, paths, cfg=nearest))[0]
    # A surface (an 8 x 8 patch) at the same place blocks with the default.
    depth[56:64, 80:88] = 1.0
    assert np.asarray(P.label_depth(depth, K, paths, cfg=default))[0]


def test_min_support_above_the_block_is_refused():
    with pytest.raises(ValueError, match="min_support"):
        P.CollisionConfig(block=2, min_support=5)
