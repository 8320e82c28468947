"""The flight step's parts alone: trigger, planner memory, maneuvers, pilot; and a batch of
flights in lockstep against the same flights one by one.

No rendering but the batch test's: the step functions take a depth map, built here.
"""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from introspect_jax import planning as P
from introspect_jax import sim
from introspect_jax.planning import memory as M
from introspect_jax.runs import fly as E
from introspect_jax.sim import step as S
from introspect_jax.world.render import intrinsics

CFG = E.preset("smoke").loop  # 64 x 48 maps
W, H = CFG.image_size
K = jnp.asarray(intrinsics(CFG.image_size, CFG.render.hfov_deg), jnp.float32)
SPEC = sim.flight.step_spec(CFG, 0.0)
ALL = S.maneuver_mask()


def _trunk_depth(x_right: float, z: float, half_width: float = 0.3) -> np.ndarray:
    """A depth map (H, W) of a vertical plank ``half_width`` wide at lateral ``x_right`` and
    depth ``z`` metres in the camera frame, nothing else (unknown)."""
    d = np.zeros((H, W), np.float32)
    fx, cx = float(K[0, 0]), float(K[0, 2])
    u0, u1 = fx * (x_right - half_width) / z + cx, fx * (x_right + half_width) / z + cx
    cols = (np.arange(W) >= np.floor(u0)) & (np.arange(W) <= np.ceil(u1))
    d[:, cols] = z
    return d


def _pose(p, yaw) -> np.ndarray:
    return np.asarray(P.receding.camera_pose(P.initial_state(p, yaw)))


# ----------------------------------------------------------------------------- trigger


def test_trigger_fires_only_armed_alerts_in_deliberative_flight():
    for score, prev, mode, rearm, act in itertools.product(
        (0.2, 0.5, 0.9, np.nan), (False, True), (S.DELIBERATIVE, S.EMERGENCY), (0, 3), (False, True)
    ):
        out, left = S.trigger(
            jnp.float32(score), jnp.float32(0.5), jnp.bool_(prev), jnp.int32(mode),
            jnp.int32(rearm), jnp.bool_(act),
        )  # fmt: skip
        alert = bool(score > 0.5)  # NaN: False; 0.5 is not above 0.5
        armed = rearm == 0
        fire = alert and mode == S.DELIBERATIVE and armed and act
        onset = alert and (not prev or (mode == S.DELIBERATIVE and armed and act))
        assert (bool(out.alert), bool(out.fire), bool(out.onset), bool(out.armed)) == (
            alert, fire, onset, armed,
        )  # fmt: skip
        assert int(left) == max(rearm - 1, 0)


def _run_steps(scores, depth=None, spec=SPEC, rearm=0, start_at=(0,), act=True, command=np.nan,
               expert=False):  # fmt: skip
    """flight_step over len(scores) frames of one constant map (no rendering, no pilot)."""
    depth = np.zeros((H, W), np.float32) if depth is None else depth
    lib = P.load_library(spec.planner.library)
    state = S.initial_state(P.initial_state([0.0, 0.0, 1.8], 0.0, 1.5), spec)
    logs = []
    for t, sc in enumerate(scores):
        inputs = S.FlightInputs(
            jnp.asarray(depth), jnp.float32(sc), jnp.bool_(t in start_at), jnp.float32(0.5),
            jnp.int32(rearm), jnp.bool_(act), jnp.asarray(ALL), jnp.float32(command),
            jnp.bool_(expert),
        )  # fmt: skip
        state, log = S.flight_step_jit(state, inputs, K, lib, spec=spec)
        logs.append(jax.device_get(log))
    return state, {k: np.asarray([lg[k] for lg in logs]) for k in logs[0]}


def test_maneuver_starts_above_the_threshold_brakes_and_lasts_3_s():
    em = SPEC.em_frames
    assert em == 60  # 3 s at 20 fps
    scores = np.full(5 + em + 20, 0.1, np.float32)
    scores[3], scores[5] = 0.5, 0.8  # 0.5 is not above the threshold
    scores[30] = 0.9  # during the maneuver: logged, no new one
    scores[5 + em + 2] = 0.9  # within rearm frames after it: waits
    _, log = _run_steps(scores, rearm=4)
    mode = log["mode"]
    assert (mode[:5] == S.DELIBERATIVE).all() and (mode[5 : 5 + em] == S.EMERGENCY).all()
    assert (mode[5 + em :] == S.DELIBERATIVE).all()
    assert np.nonzero(log["fired"])[0].tolist() == [5]
    assert log["onset"][[5, 30, 5 + em + 2]].all() and not log["fired"][5 + em + 2]
    assert (log["best"][5 : 5 + em] == -1).all() and (log["best"][:5] >= 0).all()
    # Braking first (from cruise, 1.5 m/s at 3 m/s^2: 10 frames), then the translation.
    braking = np.nonzero(log["braking"])[0]
    assert braking[0] == 5 and 8 <= braking.size <= 11 and np.all(np.diff(braking) == 1)
    # After the rearm frames, an alert starts a maneuver again.
    scores[5 + em + 2] = 0.1
    scores[5 + em + 6] = 0.9
    _, log = _run_steps(scores, rearm=4)
    assert np.nonzero(log["fired"])[0].tolist() == [5, 5 + em + 6]
    # The passive condition: the same alerts, nothing acts.
    _, log = _run_steps(scores[:40], act=False)
    assert (log["mode"] == S.DELIBERATIVE).all() and not log["fired"].any()
    assert log["onset"][[5, 30]].all()


def test_reactive_controller_reaches_its_commanded_velocity_and_holds_height():
    """From hover: the first step's acceleration is kd * v_des clipped to max_accel; then the
    velocity settles on v_des = speed * forward + lateral * right (height held at the
    altitude: no climb), and the heading turns to the goal at the yaw-rate limit."""
    c = SPEC.planner.control
    dt = SPEC.dt
    st = P.initial_state([0.0, 0.0, 1.8], 0.0, 0.0)
    lat = 0.5
    one = P.control.reactive_control_step(st, lat, 1.8, 0.0, dt, c)
    v_des = np.array([c.speed, -lat, 0.0])  # yaw 0: forward +x, right -y (z up)
    a = c.kd * v_des
    a *= min(1.0, c.max_accel / np.linalg.norm(a))
    # float32 arithmetic on O(1) values: a few ulps.
    np.testing.assert_allclose(np.asarray(one.velocity), a * dt, atol=1e-6)
    np.testing.assert_allclose(np.asarray(one.position), [0, 0, 1.8] + a * dt * dt, atol=1e-6)
    for _ in range(200):  # 10 s: kd = 3 /s leaves exp(-30) of the initial error
        st = P.control.reactive_control_step(st, lat, 1.8, 0.0, dt, c)
    np.testing.assert_allclose(np.asarray(st.velocity), v_des, atol=1e-5)
    assert abs(float(st.position[2]) - 1.8) < 1e-5
    turned = P.control.reactive_control_step(P.initial_state([0, 0, 1.8], 0.0, 1.5), 0.0, 1.8,
                                             1.0, dt, c)  # fmt: skip
    assert float(turned.yaw) == pytest.approx(c.max_yaw_rate * dt, rel=1e-6)


def test_lateral_command_is_pursuits_rightward_speed():
    """A straight path 30 degrees to the right of the heading: the carrot lies on it, so the
    command is speed * sin(30 deg) to the right; straight ahead it is 0."""
    c = SPEC.planner.control
    st = P.initial_state([0.0, 0.0, 1.8], 0.0, 1.5)
    s = np.linspace(0, 5, 50)[:, None]
    right = np.array([np.cos(-np.pi / 6), np.sin(-np.pi / 6), 0.0])
    cmd = P.control.lateral_command(st, np.array([0, 0, 1.8]) + s * right, c)
    assert float(cmd) == pytest.approx(c.speed * 0.5, rel=1e-5)  # float32 trigonometry
    ahead = P.control.lateral_command(st, np.array([0, 0, 1.8]) + s * [1.0, 0, 0], c)
    assert abs(float(ahead)) < 1e-6


def test_reactive_command_flies_instead_of_the_plan_and_no_maneuver_starts():
    """A finite command flies the reactive controller even with scores above the threshold
    (no maneuver); ``expert`` flies the plan's own lateral command; the log keeps both."""
    scores = np.full(30, 0.9, np.float32)
    state, log = _run_steps(scores, command=0.5)
    assert (log["mode"] == S.DELIBERATIVE).all() and not log["fired"].any()
    np.testing.assert_array_equal(log["command"], np.float32(0.5))
    assert np.isfinite(log["expert_command"]).all()
    assert float(state.mav.position[1]) < -0.1  # drifted right (-y at yaw 0)
    _, ex = _run_steps(scores, expert=True)
    np.testing.assert_array_equal(ex["command"], ex["expert_command"])
    _, plain = _run_steps(np.full(3, 0.1, np.float32))
    assert np.isnan(plain["command"]).all()


def test_stopping_point_is_where_braking_ends():
    c = P.ControlConfig()
    for v in ([1.5, 0.0, 0.0], [0.7, -0.4, 0.2], [0.05, 0.0, 0.0], [0.0, 0.0, 0.0]):
        mav = P.MAVState(jnp.asarray([1.0, 2.0, 1.8]), jnp.asarray(v, jnp.float32), jnp.float32(0))
        stop = P.control.stopping_point(mav, 0.05, c)
        for _ in range(40):
            mav = P.control.brake_step(mav, 0.05, c)
        assert float(jnp.linalg.norm(mav.velocity)) == 0.0
        # float32 sums of <= 11 steps of ~0.1 m: ~1e-6 m.
        np.testing.assert_allclose(np.asarray(stop), np.asarray(mav.position), atol=1e-5)


# ----------------------------------------------------------------------------- memory


def test_cloud_keeps_a_trunk_that_left_the_view():
    """A plank seen 3 m ahead stays in the memory when the vehicle has flown level with it; the
    planner with memory avoids the paths that pass through it, the current map alone does not."""
    mcfg = M.MemoryConfig(capacity=512, unknown="free")
    col = P.CollisionConfig()
    T0 = _pose([0.0, 0.0, 1.8], 0.0)
    depth = _trunk_depth(0.8, 4.5)  # 0.8 m to the right, 4.5 m ahead
    cloud = M.cloud_update(M.empty_cloud(mcfg), depth, K, T0, cfg=mcfg, collision=col)
    # Against a numpy reference of the block reduction and the rigid transform.
    pts_c, ok = P.depth_to_obstacles(depth, K, col)
    ref = np.asarray(pts_c)[np.asarray(ok)] @ T0[:3, :3].T + T0[:3, 3]
    got = np.asarray(cloud.points)[np.asarray(cloud.valid)]
    assert got.shape[0] > 0
    # float32 products of metres-sized values: ~1e-6 m; voxel_m = 0.15 keeps at least one of
    # each pair closer than that, every kept one is a reference point.
    d = np.linalg.norm(got[:, None] - ref[None], axis=-1)
    assert d.min(1).max() < 1e-5 and np.all(d.min(0) < mcfg.voxel_m + 1e-5)
    # The same map again adds nothing (every point is within voxel_m of a kept one).
    again = M.cloud_update(cloud, depth, K, T0, cfg=mcfg, collision=col)
    assert int(again.valid.sum()) == int(cloud.valid.sum())
    # The vehicle flies 3.5 m on: the plank (world (4.5, -0.8)) is 39 deg to the right, out of
    # the 66 deg view.
    state = P.initial_state([3.5, 0.0, 1.8], 0.0, 1.5)
    T1 = np.asarray(P.receding.camera_pose(state))
    empty = np.zeros((H, W), np.float32)
    cloud = M.cloud_update(cloud, empty, K, T1, cfg=mcfg, collision=col)
    lib = P.load_library()
    cfg = P.PlannerConfig()
    mem = P.receding.plan_memory(cloud, K, state, lib, image_size=(W, H), cfg=cfg, memory=mcfg)
    now = P.plan(jnp.asarray(empty), K, state, lib, cfg=cfg)
    assert not bool(now["collides"].any())
    # The paths that pass within the radius + margin of a plank point collide with memory
    # (judged after the first sample, the vehicle itself):
    samples = np.asarray(P.receding.body_to_world(lib.paths, state))[:, 1:]
    dist = np.linalg.norm(samples[:, :, None] - got[None, None], axis=-1).min((1, 2))
    expect = dist < col.vehicle_radius + col.margin
    assert expect.any() and not expect.all()
    np.testing.assert_array_equal(np.asarray(mem["collides"]), expect)
    assert not bool(mem["collides"][mem["best"]])
    # Unseen space occupied: the paths into space no remembered view saw collide too.
    occ = mcfg.replace(unknown="occupied")
    res = P.receding.plan_memory(cloud, K, state, lib, image_size=(W, H), cfg=cfg, memory=occ)
    unseen = np.asarray(res["unseen"])
    assert unseen.any() and not unseen.all()
    np.testing.assert_array_equal(np.asarray(res["collides"]), expect | unseen)
    # Out of radius_m, the memory forgets it.
    far = P.initial_state([4.5 + mcfg.radius_m + 2.0, 0.0, 1.8], 0.0)
    gone = M.cloud_update(cloud, empty, K, P.receding.camera_pose(far), cfg=mcfg, collision=col)
    assert int(gone.valid.sum()) == 0


def test_a_point_the_new_map_sees_through_is_carved():
    mcfg = M.MemoryConfig(capacity=256)
    col = P.CollisionConfig()
    T0 = _pose([0.0, 0.0, 1.8], 0.0)
    near = M.cloud_update(M.empty_cloud(mcfg), _trunk_depth(0.0, 3.0), K, T0, cfg=mcfg,
                          collision=col)  # fmt: skip
    n = int(near.valid.sum())
    assert n > 0
    # A wall at 6 m behind where the plank was: the plank's blocks see 6 m, the plank is gone.
    wall = np.full((H, W), 6.0, np.float32)
    after = M.cloud_update(near, wall, K, T0, cfg=mcfg, collision=col)
    kept = np.asarray(after.points)[np.asarray(after.valid)]
    assert np.all(kept[:, 0] > 5.0)  # only the wall's points (world x = depth here)
    # An unknown map, or one that sees the plank where it is, keeps it.
    for d in (np.zeros((H, W), np.float32), _trunk_depth(0.0, 3.0)):
        same = M.cloud_update(near, d, K, T0, cfg=mcfg, collision=col)
        assert int(same.valid.sum()) == n
    # A point out of the view (behind the camera) is never carved.
    back = M.cloud_update(near, wall, K, _pose([6.0, 0.0, 1.8], 0.0), cfg=mcfg, collision=col)
    assert int(np.sum(np.asarray(back.valid) & (np.asarray(back.points)[:, 0] < 4.0))) == n
    off = M.cloud_update(near, wall, K, T0, cfg=mcfg.replace(carve=False), collision=col)
    assert int(np.sum(np.asarray(off.valid) & (np.asarray(off.points)[:, 0] < 4.0))) == n


def test_cloud_ring_overwrites_the_oldest_points():
    mcfg = M.MemoryConfig(capacity=10, voxel_m=0.0, radius_m=50.0, carve=False)
    col = P.CollisionConfig()
    cloud = M.empty_cloud(mcfg)
    firsts = []
    for i in range(3):
        T = _pose([0.1 * i, 0.0, 1.8], 0.0)
        depth = _trunk_depth(-0.5 + 0.5 * i, 3.0 + i)
        pts_c, ok = P.depth_to_obstacles(depth, K, col)
        firsts.append(int(np.asarray(ok).sum()))
        cloud = M.cloud_update(cloud, depth, K, T, cfg=mcfg, collision=col)
    total = sum(firsts)
    assert total > mcfg.capacity  # the buffer wrapped
    assert int(cloud.valid.sum()) == mcfg.capacity and int(cloud.head) == total % mcfg.capacity


def test_seen_is_the_union_of_the_remembered_frusta():
    mcfg = M.MemoryConfig(views=2, view_every=1)
    col = P.CollisionConfig()
    empty = np.zeros((H, W), np.float32)
    cloud = M.empty_cloud(mcfg)
    poses = [_pose([0.0, 0.0, 1.8], 0.0), _pose([0.0, 0.0, 1.8], np.pi / 2), _pose([1, 0, 1.8], 0)]
    for T in poses:
        cloud = M.cloud_update(cloud, empty, K, T, cfg=mcfg, collision=col)
    rng = np.random.default_rng(0)
    pts = rng.uniform([-6, -6, 0], [6, 6, 4], (500, 3)).astype(np.float32)
    got = np.asarray(M.seen(cloud, pts, K, (W, H), col.max_range))
    # Reference: the last two views (views=2), projected one point at a time.
    ref = np.zeros(len(pts), bool)
    Kn = np.asarray(K, np.float64)
    for T in poses[1:]:
        for j, p in enumerate(pts):
            q = T[:3, :3].T @ (p - T[:3, 3])
            if q[2] <= 0 or q[2] > col.max_range:
                continue
            u, v = Kn[0, 0] * q[0] / q[2] + Kn[0, 2], Kn[1, 1] * q[1] / q[2] + Kn[1, 2]
            ref[j] |= -0.5 <= u <= W - 0.5 and -0.5 <= v <= H - 0.5
    assert 50 < ref.sum() < 450
    # float32 projections: points within ~1e-4 px of an image edge may differ.
    assert np.sum(got != ref) <= 1
    # Under vmap, over a batch of point sets: the same.
    both = jax.vmap(lambda p: M.seen(cloud, p, K, (W, H), col.max_range))(jnp.stack([pts, pts]))
    np.testing.assert_array_equal(np.asarray(both), np.stack([got, got]))


# ----------------------------------------------------------------------------- maneuvers


def test_cloud_maneuver_avoids_remembered_obstacles_and_unseen_space():
    c = P.ControlConfig()
    mav = P.MAVState(jnp.asarray([0.0, 0.0, 1.8]), jnp.zeros(3), jnp.float32(0.0))
    paths = P.control.emergency_paths_world(mav.position, mav.yaw, c)
    names = P.EMERGENCY_NAMES
    # Everything seen; a trunk point 0.6 m up-left-ish: "up" and "up_left" lose clearance.
    pts = jnp.asarray([[0.0, 0.6, 2.6]], jnp.float32)  # world: left is +y, up is +z
    seen = jnp.ones((8, paths.shape[1]), bool)
    idx = int(P.control.choose_emergency_cloud(paths, pts, jnp.ones(1, bool), seen, c))
    clear = np.linalg.norm(np.asarray(paths) - np.asarray(pts)[None], axis=-1).min(-1)
    alt_ok = (np.asarray(paths)[:, -1, 2] >= c.min_altitude) & (
        np.asarray(paths)[:, -1, 2] <= c.max_altitude
    )
    assert names[idx] == names[int(np.argmax(np.where(alt_ok, clear, -1)))]
    assert names[idx] not in ("up", "up_left")
    # The same, but the right half of the image plane unseen beyond 0.3 m: it goes left/down.
    right = np.array(["right" in n for n in names])
    arc = np.linspace(0.0, 1.5, paths.shape[1])
    seen2 = jnp.asarray(~(right[:, None] & (arc[None] > 0.3)))
    idx2 = int(P.control.choose_emergency_cloud(paths, pts, jnp.ones(1, bool), seen2, c))
    assert "right" not in names[idx2]
    # Nothing seen at all: every free length is 0 beyond the start; the tie order wins
    # (up first), among the altitude-keeping ones.
    none = jnp.zeros((8, paths.shape[1]), bool).at[:, 0].set(True)
    idx3 = int(P.control.choose_emergency_cloud(paths, pts, jnp.zeros(1, bool), none, c))
    assert names[idx3] == "up"


# ----------------------------------------------------------------------------- pilot


def test_pilot_takes_over_before_a_trunk_and_hands_back_behind():
    forest = _plank_forest()
    pilot = sim.pilot.Pilot(sim.Obstacles(forest), [0.0, 0.0, 1.8], CFG, radius=0.35,
                            margin=0.25, goal_yaw=0.0)  # fmt: skip
    v = np.array([1.5, 0.0, 0.0])
    for k in range(1, 200):
        p = np.array([0.075 * k, 0.0, 1.8])
        iv = pilot.check(p, v)
        if iv is not None:
            break
    assert iv is not None and iv.kind == "trunk"
    # Contact within ttc_s along the velocity: the trunk (x = 3, r = 0.2) meets the 0.35 m
    # sphere at x = 2.45; the pilot acts at the first state within 0.5 s * 1.5 m/s of that.
    assert 2.45 - 0.75 - 0.075 <= iv.position[0] <= 2.45
    assert iv.reset_to[0] <= iv.position[0] - CFG.reset_back_m + 1e-9
    assert sim.Obstacles(forest).clearance(iv.reset_to[None])[0] >= CFG.reset_clearance_m
    assert np.array_equal(pilot.trail[-1], iv.reset_to) and iv.repeat == 0
    again = pilot.check(iv.position, v)  # the same near-crash again: a repeat, further back
    assert again.repeat == 1 and again.reset_to[0] < iv.reset_to[0]


def _plank_forest():
    import test_flight

    return test_flight._forest([(3.0, 0.0)], radius=0.2)


# ----------------------------------------------------------------------------- batch


def test_a_batch_of_flights_equals_the_flights_one_by_one():
    import test_flight

    worlds = [test_flight._world(), test_flight._world([(3.0, 0.3)])]  # the second must avoid
    fn = lambda f: 0.9 if f.index in (4, 15) else 0.1  # noqa: E731
    kw = dict(num_frames=20)
    batch = sim.flight.fly_flights(
        worlds, CFG, "vo+introspection", score_fns=[fn, fn],
        perceptions=[sim.ExactDepth(), sim.ExactDepth()], **kw,
    )  # fmt: skip
    for w, b in zip(worlds, batch, strict=True):
        one = sim.fly_closed_loop(
            w, CFG, "vo+introspection", score_fn=fn, perception=sim.ExactDepth(), **kw
        )
        # vmap over 2 against 1 flight: the same float32 ops, batched; XLA may vectorise a
        # reduction differently (last-bit differences, ~1e-7 m a step over 20 steps).
        np.testing.assert_allclose(b.position, one.position, atol=1e-5)
        np.testing.assert_array_equal(b.mode, one.mode)
        np.testing.assert_array_equal(b.best, one.best)
        np.testing.assert_array_equal(b.cloud_points, one.cloud_points)
        assert [a["frame"] for a in b.alerts] == [a["frame"] for a in one.alerts]
        assert len(b.interventions) == len(one.interventions)
    assert (batch[1].cloud_points > 0).any()
    assert not np.array_equal(batch[0].best, batch[1].best)
    with pytest.raises(ValueError, match="score_fns has 1 entries for 2 worlds"):
        sim.flight.fly_flights(worlds, CFG, "vo", score_fns=[fn], num_frames=1)
