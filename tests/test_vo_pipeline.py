"""Whole-sequence VO: trajectory and semi-dense depth on rendered sequences, the tracking-quality
signal under fast yaw and over-exposure, the planner's local map, the metrics."""

import dataclasses

import numpy as np
import pytest

from introspect_jax.vo import VOConfig, local_map, run_vo
from introspect_jax.vo import synthetic as syn
from introspect_jax.vo.metrics import ate, idepth_error, pose_error, umeyama


def test_umeyama_and_ate_recover_a_similarity():
    rng = np.random.default_rng(0)
    p = rng.normal(size=(30, 3))
    R = syn.se3_matrix([0.3, -0.2, 0.5], [0, 0, 0])[:3, :3]
    q = 2.5 * p @ R.T + np.array([1.0, -2.0, 0.5])
    s, R_est, t = umeyama(p, q)
    # float64 SVD of exact data: ~1e-15, far inside approx's 1e-6 and allclose's 1e-5.
    assert s == pytest.approx(2.5) and np.allclose(R_est, R) and np.allclose(t, [1.0, -2.0, 0.5])
    T_gt = np.tile(np.eye(4), (30, 1, 1))
    T_gt[:, :3, 3] = q
    T_est = np.tile(np.eye(4), (30, 1, 1))
    T_est[:, :3, 3] = p
    assert ate(T_est, T_gt) == pytest.approx(0.0, abs=1e-9)  # float64 residuals ~1e-15
    assert ate(T_est, T_gt, align="se3") > 0.5
    assert pose_error(T_gt[0], T_gt[0]) == (0.0, 0.0)  # a pose against itself: exactly 0
    e, frac = idepth_error(np.array([[0.5, 0.0], [0.25, 1.0]]), np.array([[2.0, 1.0], [2.0, 0.0]]))
    assert e == pytest.approx(0.25) and frac == pytest.approx(0.75)  # exact binary values
    with pytest.raises(ValueError, match="align"):
        ate(T_est, T_gt, align="bogus")


def test_pose_error_is_the_rotation_angle_to_float32_rounding():
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(5)
    for deg in (1e-4, 1e-3, 0.01, 0.1, 3.0, 90.0, 179.0):
        axis = rng.standard_normal(3)
        delta = np.eye(4)
        delta[:3, :3] = Rotation.from_rotvec(
            np.radians(deg) * axis / np.linalg.norm(axis)
        ).as_matrix()
        delta[:3, 3] = rng.standard_normal(3)
        T_true = np.eye(4)
        T_true[:3, :3] = Rotation.random(random_state=int(rng.integers(1000))).as_matrix()
        T_true[:3, 3] = rng.standard_normal(3)
        rot, tr = pose_error(T_true @ delta, T_true)
        want = np.degrees(Rotation.from_matrix(delta[:3, :3]).magnitude())  # scipy: quaternion
        # float64 throughout: ~1e-13 deg of rounding (atan2 is well conditioned everywhere).
        assert rot == pytest.approx(want, abs=1e-9) and tr == pytest.approx(
            np.linalg.norm(delta[:3, 3]), rel=1e-9
        )
        # A float32 pose: R is orthonormal to ~1e-7 only, which moves the angle by ~1e-7 rad
        # (6e-6 deg); arccos of the trace alone turned that into up to ~0.02 deg.
        rot32, _ = pose_error((T_true @ delta).astype(np.float32), T_true)
        assert rot32 == pytest.approx(want, abs=5e-5), (deg, rot32)


def test_local_map_backprojects_with_variance():
    K = syn.default_K(16, 12)
    idepth = np.zeros((12, 16), np.float32)
    idepth[5, 7] = 0.25
    idepth[2, 3] = 0.5
    idepth[0, 0] = 0.01  # beyond max_depth
    var = np.full((12, 16), 1e-4, np.float32)
    var[2, 3] = 1.0  # too uncertain
    lm = local_map(idepth, var, K, max_depth=50.0, max_rel_std=0.5)
    pts, dvar = lm.compact()
    assert pts.shape == (1, 3)
    # float32 unprojection and var / d^4: a few roundings, relative (no cancellation): ~5e-7.
    np.testing.assert_allclose(
        pts[0], [4 * (7 - K[0, 2]) / K[0, 0], 4 * (5 - K[1, 2]) / K[1, 1], 4.0], rtol=1e-5
    )
    np.testing.assert_allclose(dvar[0], 1e-4 / 0.25**4, rtol=1e-5)
    assert lm.points_c.shape == (192, 3) and lm.valid.shape == (192,)


@pytest.fixture(scope="module")
def plane_run():
    seq = syn.make_sequence(num_frames=24, size=(160, 120), fast_yaw=(17, 22))
    return seq, run_vo(seq, config=VOConfig(init="exact", progress=False))


def test_run_vo_on_planes(plane_run):
    seq, r = plane_run
    n = len(seq)
    assert r.T_w_c.shape == (n, 4, 4) and r.idepth.shape == (n, 120, 160)
    segs = np.array(seq.meta["segments"])
    assert r.converged[segs == "cruise"].all()
    assert ate(r.T_w_c[:17], seq.poses[:17]) < 0.03  # good conditions, before the fast yaw
    assert np.all(np.isfinite(r.T_w_c))
    assert r.keyframe[0] and r.keyframe.sum() >= 2
    err, frac = idepth_error(r.idepth, np.stack([seq.depth(i) for i in range(n)]))
    assert err < 0.05 and frac > 0.3
    assert np.all(np.isfinite(r.idepth)) and np.all(r.idepth_var >= 0)
    # The quality signal drops while the camera yaws fast (less overlap, fewer good pixels).
    cruise = r.good_area[1:17]
    assert r.good_area[segs == "fast_yaw"].min() < 0.75 * np.median(cruise)


def test_run_vo_bad_input():
    seq = syn.make_sequence(num_frames=2, size=(64, 48))
    no_depth = dataclasses.replace(seq, depths=None, stereo_depths=None)
    with pytest.raises(ValueError, match="depth"):
        run_vo(no_depth, config=VOConfig(progress=False))
    with pytest.raises(ValueError, match="init"):
        VOConfig(init="lidar")


@pytest.mark.slow
def test_forest_sequence_tracking_and_failure_modes():
    from introspect_jax import world
    from introspect_jax.world.flight import FlightConfig

    flight = FlightConfig(events=("fast_yaw",), lead_in_s=1.5, cruise_s=(1.0, 1.0))
    seq = world.simulate_sequence(
        seed=1,
        num_frames=56,
        image_size=(160, 120),
        effects=world.EffectsConfig.off(),
        flight=flight,
    )
    segs = np.array(seq.meta["segments"])
    over = (10, 16)
    r = run_vo(syn.OverexposedSequence(seq, *over, gain=6.0), config=VOConfig(progress=False))
    cruise = np.ones(len(seq), bool)
    cruise[0] = False
    cruise[over[0] : over[1] + 2] = False
    cruise &= segs == "cruise"
    first_yaw = int(np.argmax(segs == "fast_yaw"))
    good = cruise & (np.arange(len(seq)) < first_yaw)
    # Good conditions: tracking holds and the trajectory is accurate.
    assert r.converged[good].all()
    assert ate(r.T_w_c[:first_yaw], seq.poses[:first_yaw]) < 0.1
    # Failure modes: the quality signal drops where they are.
    base = np.median(r.good_area[good])
    assert r.good_area[over[0] : over[1]].mean() < 0.5 * base
    assert r.good_area[segs == "fast_yaw"].min() < 0.5 * base
