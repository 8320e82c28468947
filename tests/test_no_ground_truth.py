"""Ground truth reaches a system under test at its start only (shared/DESIGN.md, issue 17).

The pose source sensor's error statistics against its declared model (many seeds, tolerances
from the model's own variance), then every perception code path run on a sequence whose depth,
stereo depth and poses are out of reach after the start: the VO (which loses tracking on
blanked frames and recovers by its own means), the two learned estimators (fitted on another
sequence first: fitting reads stereo, that is training) and the VO in a closed loop.
"""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from introspect_jax.data.pose_source import (
    PoseSource,
    PoseSourceConfig,
    pose_source,
    rotation_angle,
    so3_exp,
)
from introspect_jax.image import rgb_to_grey

# ---------------------------------------------------------------------------------------------
# The pose source sensor.


def _path(n_move=40, n_hover=20, step=0.15, turn_deg=2.0, sub=1):
    """A trajectory: ``n_move`` steps forward while yawing, then ``n_hover`` frames on the spot
    turning; ``sub`` > 1 samples the same path ``sub`` times more densely. Returns the poses
    (float64 (N, 4, 4)) and the distance travelled up to each frame (N,)."""
    poses, dist = [], []
    p, yaw, D = np.zeros(3), 0.0, 0.0
    for k in range(n_move * sub + n_hover * sub + 1):
        T = np.eye(4)
        T[:3, :3] = Rotation.from_euler("z", yaw).as_matrix()
        T[:3, 3] = p
        poses.append(T)
        dist.append(D)
        if k < n_move * sub:
            d = step / sub
            p = p + d * np.array([np.cos(yaw), np.sin(yaw), 0.1])
            D += d * np.sqrt(1.01)
        yaw += np.deg2rad(turn_deg) / sub
    return np.stack(poses), np.asarray(dist)


def test_so3_exp_and_angle_match_scipy():
    rng = np.random.default_rng(0)
    for w in [*rng.normal(size=(5, 3)), np.array([1e-10, -2e-10, 0.0]), np.array([0, 0, 3.1])]:
        R = Rotation.from_rotvec(w).as_matrix()
        # float64 Rodrigues against scipy's quaternion route: a few ulps.
        np.testing.assert_allclose(so3_exp(w), R, atol=1e-12)
        assert rotation_angle(R) == pytest.approx(np.linalg.norm(w), abs=1e-12)


def test_pose_source_is_a_deterministic_rigid_sensor():
    T, _ = _path()
    cfg = PoseSourceConfig()
    a, b = pose_source(T, cfg, seed=3), pose_source(T, cfg, seed=3)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, pose_source(T, cfg, seed=4))
    assert not np.array_equal(a, pose_source(T, cfg.replace(seed=1), seed=3))
    assert a.shape == T.shape and a.dtype == np.float64
    R = a[:, :3, :3]
    # Products of float64 rotations: orthonormal to ~1e-15.
    np.testing.assert_allclose(
        R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-12
    )
    np.testing.assert_array_equal(a[:, 3], np.broadcast_to([0, 0, 0, 1.0], (len(T), 4)))
    # The stream and the batch function are one process.
    src = PoseSource(cfg, seed=3)
    np.testing.assert_array_equal(np.stack([src.read(t) for t in T]), a)
    # Without error the readings are the truth.
    np.testing.assert_allclose(pose_source(T, PoseSourceConfig.perfect()), T, atol=1e-12)
    # Frames without ground truth read NaN; the others go on.
    Tn = T.copy()
    Tn[5] = np.nan
    out = pose_source(Tn, cfg)
    assert np.isnan(out[5]).all() and np.isfinite(np.delete(out, 5, 0)).all()
    with pytest.raises(ValueError, match=r"\(N, 4, 4\)"):
        pose_source(T[:, :3], cfg)
    with pytest.raises(ValueError, match="translation_drift"):
        PoseSourceConfig(translation_drift=-0.1)


@pytest.mark.parametrize("sub", [1, 3])
def test_pose_source_drift_follows_its_declared_model(sub):
    """Over M seeds the relative error between frame pairs D metres apart has the model's
    variance: position difference N(0, (s_t^2 D + 2 n_t^2) I3), relative rotation angle^2 with
    mean 3 (s_r^2 D + 2 n_r^2); the same at 3x the frame rate (drift per distance, not per
    frame); hovering adds noise only."""
    cfg = PoseSourceConfig(
        translation_drift=0.05, rotation_drift_deg=1.0, noise_std_m=0.01, noise_std_deg=0.2
    )
    T, dist = _path(sub=sub)
    n_move = 40 * sub
    pairs = [(0, 10 * sub), (0, n_move), (10 * sub, 30 * sub), (n_move, len(T) - 1)]
    M = 400
    pos2 = np.zeros((M, len(pairs)))
    ang2 = np.zeros((M, len(pairs)))
    for s in range(M):
        P = pose_source(T, cfg, seed=s)
        for k, (i, j) in enumerate(pairs):
            e = (P[j, :3, 3] - P[i, :3, 3]) - (T[j, :3, 3] - T[i, :3, 3])
            pos2[s, k] = e @ e
            R_rel = P[i, :3, :3].T @ P[j, :3, :3]
            R_true = T[i, :3, :3].T @ T[j, :3, :3]
            ang2[s, k] = rotation_angle(R_true.T @ R_rel) ** 2
    for k, (i, j) in enumerate(pairs):
        D = dist[j] - dist[i]
        var_t = cfg.translation_drift**2 * D + 2 * cfg.noise_std_m**2
        var_r = np.deg2rad(cfg.rotation_drift_deg) ** 2 * D + 2 * np.deg2rad(cfg.noise_std_deg) ** 2
        # |e|^2 / var ~ chi^2_3 (mean 3, variance 6): the mean of M has std sqrt(6 / M) * var;
        # 4 of those (p ~ 6e-5 per check). The rotation's chi^2 is first order in the angles
        # (here <= 5 deg: relative corrections ~1e-3, far inside the tolerance).
        tol = 4 * np.sqrt(6 / M)
        assert pos2[:, k].mean() / var_t == pytest.approx(3.0, abs=tol), (i, j, D)
        assert ang2[:, k].mean() / var_r == pytest.approx(3.0, abs=tol), (i, j, D)
    # Hovering (the last pair travels 0 m): the noise floor only, far below a moving pair's.
    assert dist[len(T) - 1] - dist[n_move] == 0.0
    assert pos2[:, 3].mean() < 0.2 * pos2[:, 1].mean()


# ---------------------------------------------------------------------------------------------
# No perception code path reads ground truth after its start.


class GroundTruthRead(AssertionError):
    """A system under test read ground truth outside its start."""


class _Poses:
    """The true poses, readable at ``start_frames`` and, otherwise, only while ``open``
    (set by the test while the declared pose source sensor runs)."""

    def __init__(self, poses, start_frames):
        self._p, self._start, self.open = np.asarray(poses, np.float64), start_frames, False

    def __len__(self):
        return len(self._p)

    def _check(self, what):
        if not self.open:
            raise GroundTruthRead(f"poses{what} read outside the pose source")

    def __getitem__(self, i):
        if not (isinstance(i, int | np.integer) and i in self._start):
            self._check(f"[{i!r}]")
        return self._p[i]

    def __array__(self, dtype=None, copy=None):
        self._check("")
        return self._p if dtype is None else self._p.astype(dtype)


class NoGroundTruth:
    """A :class:`~introspect_jax.data.sequence.Sequence` proxy whose depth, stereo depth and
    poses raise :class:`GroundTruthRead` except at ``start_frames`` (poses: also inside the
    pose source). Frames in ``saturated`` are all white (over-exposure: nothing to track or
    map), frames in ``dark`` at 0.3 times their brightness (an exposure change the direct
    alignment has no model for): tracking is lost on both, at the first dark frame and at the
    first normal one after them."""

    def __init__(self, seq, *, start_frames=(0,), saturated=(), dark=()):
        self._seq, self._start = seq, tuple(start_frames)
        self._saturated, self._dark = set(saturated), set(dark)
        for k in ("name", "K", "image_size", "fps", "timestamps", "baseline"):
            setattr(self, k, getattr(seq, k))
        self.poses = _Poses(seq.poses, self._start)

    def __len__(self):
        return len(self._seq)

    def rgb(self, i):
        x = self._seq.rgb(i)
        if i in self._saturated:
            return np.ones_like(x)
        if i in self._dark:
            return (0.3 * x).astype(np.float32)
        return x

    def grey(self, i):
        return rgb_to_grey(self.rgb(i))

    def depth(self, i):
        if i not in self._start:
            raise GroundTruthRead(f"depth({i})")
        return self._seq.depth(i)

    def stereo_depth(self, i):
        if i not in self._start:
            raise GroundTruthRead(f"stereo_depth({i})")
        return self._seq.stereo_depth(i)


SIZE = (96, 72)
SATURATED, DARK = range(6, 9), range(9, 16)


@pytest.fixture(scope="module")
def sequences():
    from introspect_jax import world

    calm = world.FlightConfig(events=())  # the failures are made below, frame by frame
    test = world.simulate_sequence(
        seed=0, num_frames=22, image_size=SIZE, forest="summer", flight=calm
    )
    train = world.simulate_sequence(
        seed=1, num_frames=6, image_size=SIZE, forest="summer", flight=calm
    )
    return test, train


@pytest.fixture()
def sensor_gate(monkeypatch):
    """Opens the proxy's poses only inside the pose source the VO declares."""
    import introspect_jax.vo.pipeline as pipeline

    calls = []

    def gated(true_poses, *args, **kwargs):
        calls.append(1)
        true_poses.open = True
        try:
            return pose_source(true_poses, *args, **kwargs)
        finally:
            true_poses.open = False

    monkeypatch.setattr(pipeline, "pose_source", gated)
    return calls


def test_proxy_catches_a_read(sequences):
    proxy = NoGroundTruth(sequences[0])
    assert proxy.stereo_depth(0) is not None and proxy.poses[0].shape == (4, 4)
    for read in (lambda: proxy.stereo_depth(1), lambda: proxy.depth(3)):
        with pytest.raises(GroundTruthRead):
            read()
    with pytest.raises(GroundTruthRead):
        np.asarray(proxy.poses)
    with pytest.raises(GroundTruthRead):
        proxy.poses[2]


def _check_losses(lost, restart, converged, *, recovers=True):
    """Lost on the saturated frames (no restart there: nothing to map), at the first dark
    frame and at the first normal one after them; restarts on lost frames only, and (with
    ``recovers``) tracking converging again after the last one."""
    sat = list(SATURATED)
    assert lost[sat].all() and lost[DARK[0]] and lost[DARK[-1] + 1] and not lost[0]
    assert not restart[sat].any()
    restarts = np.flatnonzero(restart)
    assert len(restarts) >= 2 and lost[restarts].all()
    assert restarts.min() >= DARK[0] and restarts.max() > DARK[-1]
    assert converged[restarts.max() + 1 :].any() or not recovers
    return restarts


@pytest.mark.parametrize("restart_map", ["propagate", "empty"])
def test_vo_recovers_from_a_loss_without_ground_truth(sequences, sensor_gate, restart_map):
    from introspect_jax.perception.vo import VOPerception
    from introspect_jax.vo import VOConfig

    seq = sequences[0]
    proxy = NoGroundTruth(seq, saturated=SATURATED, dark=DARK)
    cfg = VOConfig(progress=False, recovery_frames=2, restart_map=restart_map)
    vo = VOPerception(cfg)
    out = vo.run(proxy, progress=False)
    r = vo.last_run
    assert sensor_gate == [1]  # the poses reached the VO through the sensor, once
    n = len(seq)
    assert out.idepth.shape == (n, SIZE[1], SIZE[0]) and np.isfinite(out.idepth).all()
    np.testing.assert_array_equal(r.lost[1:], ~r.converged[1:])
    restarts = _check_losses(r.lost, r.restart, r.converged)
    assert r.keyframe[restarts].all()
    if restart_map == "empty":  # the old code put the frame's stereo depth here
        assert (r.idepth[restarts[0]] == 0).all()
    # The VO's own epipolar stereo, with the pose source's motion, rebuilt a map (whatever
    # its quality) that tracking converged on.
    back = (np.arange(n) > restarts.max()) & r.converged
    assert (r.idepth[back] > 0).mean() > 0.01
    # While lost the pose follows the pose source: each lost frame's motion since the frame
    # before is the sensor's reading's (float32 through the jitted step: ~1e-7 relative on
    # poses within a few metres of the keyframe, well inside 1e-5). The absolute error is no
    # test: a dark frame's tracking may converge on a wrong pose (a real failure), and where
    # depends on the last bits of the map.
    readings = pose_source(seq.poses, cfg.pose_source)
    rel = lambda T, i: np.linalg.inv(T[i - 1]) @ T[i]
    lost = np.flatnonzero(r.lost)
    assert len(lost) >= len(SATURATED)
    for i in lost:
        np.testing.assert_allclose(rel(r.T_w_c, i), rel(readings, i), atol=1e-5, err_msg=str(i))


def test_vo_recovery_none_and_without_a_pose_source(sequences, sensor_gate):
    from introspect_jax.data.pose_source import PoseSourceConfig
    from introspect_jax.vo import VOConfig, run_vo

    proxy = NoGroundTruth(sequences[0], saturated=SATURATED, dark=DARK)
    r = run_vo(proxy, config=VOConfig(progress=False, recovery="none"))
    assert r.lost[list(SATURATED)].all() and r.lost[DARK[0]] and not r.restart.any()
    assert sensor_gate == [1]
    off = VOConfig(progress=False, recovery_frames=2, pose_source=PoseSourceConfig(enabled=False))
    r = run_vo(proxy, config=off)  # the poses are not read at all but frame 0's
    assert sensor_gate == [1] and r.lost[list(SATURATED)].all() and r.restart.any()


def test_learned_perceptions_read_no_ground_truth(sequences):
    from introspect_jax.perception import DepthCNNConfig, PatchRegressionConfig
    from introspect_jax.perception.registry import make_perception

    test, train = sequences
    configs = {
        "depth_cnn": DepthCNNConfig(internal_size=(48, 36), features=(4, 8, 8, 16), steps=10),
        "patch_regression": PatchRegressionConfig(internal_size=(48, 36), num_fourier=64),
    }
    proxy = NoGroundTruth(test, start_frames=(), saturated=SATURATED, dark=DARK)
    for name, cfg in configs.items():
        est = make_perception(name, config=cfg)
        est.fit([train], progress=False)  # training reads stereo depth: labels, not a run
        out = est.run(proxy, progress=False)
        assert out.idepth.shape == (len(test), SIZE[1], SIZE[0]), name
        assert np.isfinite(out.idepth).all() and (out.idepth > 0).any(), name


def test_incremental_vo_in_flight_reads_stereo_at_its_start_only(sequences):
    from introspect_jax.data.pose_source import PoseSourceConfig
    from introspect_jax.introspection.dataset import inverse_to_depth
    from introspect_jax.sim.camera import Frame
    from introspect_jax.sim.perception import IncrementalVO
    from introspect_jax.vo import VOConfig, run_vo

    seq = sequences[0]
    proxy = NoGroundTruth(seq, saturated=SATURATED, dark=DARK)

    class NoDepthFrame(Frame):
        @property
        def depth(self):
            raise GroundTruthRead(f"frame {self.index}: depth")

    def frame(i, cls=NoDepthFrame):
        rgb = proxy.rgb(i)
        z = np.zeros(3)
        return cls(i, seq.poses[i], rgb, rgb_to_grey(rgb), seq.depth(i), 1.0, z, z, 0.0, 0.0)

    calls = []

    def stereo_fn():
        calls.append(1)
        if len(calls) > 1:
            raise GroundTruthRead("stereo_fn after the start")
        return seq.stereo_depth(0)

    for ps in (PoseSourceConfig(), PoseSourceConfig(enabled=False)):
        calls.clear()
        cfg = VOConfig(progress=False, recovery_frames=2, pose_source=ps)
        vo = IncrementalVO(seq.K, cfg, seed=0)
        depth, info = vo.start(frame(0, Frame), stereo_fn)
        assert info["start"] and info["converged"] and not info["lost"] and len(calls) == 1
        infos = [vo.update(frame(i), stereo_fn)[1] for i in range(1, len(seq))]
        assert len(calls) == 1
        flags = {k: np.array([info[k]] + [f[k] for f in infos]) for k in info}
        assert not flags["start"][1:].any()
        # Without a pose source the constant-velocity guess need not bring tracking back
        # within the sequence's last 6 frames (it did or not by the last bits of the map).
        _check_losses(flags["lost"], flags["restart"], flags["converged"], recovers=ps.enabled)
    # Without a pose source the flight's VO is run_vo's (the very same tracker), frame by frame.
    vo = IncrementalVO(seq.K, cfg, seed=0)
    maps = [vo.start(frame(0, Frame), lambda: seq.stereo_depth(0))[0]]
    maps += [vo.update(frame(i), stereo_fn)[0] for i in range(1, len(seq))]
    ref = run_vo(proxy, config=cfg)
    np.testing.assert_array_equal(np.stack(maps), inverse_to_depth(ref.idepth))


def test_vo_config_declares_its_recovery_and_sensor():
    from introspect_jax.configs import ConfigError
    from introspect_jax.vo import VOConfig

    cfg = VOConfig(recovery="none", pose_source=PoseSourceConfig(noise_std_m=0.01))
    assert VOConfig.from_json(cfg.to_json()) == cfg
    assert "reinit_on_loss" not in cfg.to_dict()
    for bad in ({"recovery": "stereo"}, {"restart_map": "stereo"}, {"recovery_frames": 0}):
        with pytest.raises(ConfigError):
            VOConfig(**bad)
