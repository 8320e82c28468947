"""Whole-sequence direct monocular VO: track every frame against a keyframe, refine the
keyframe's semi-dense inverse depth, switch keyframes by distance and overlap (LSD-SLAM's
tracking + mapping threads, run one after the other per frame).

The per-frame work (alignment, keyframe decision, stereo update or propagation, depth of the
current frame) is one pure function :func:`vo_step`, jitted once; :class:`VOTracker` calls it
frame by frame and keeps the keyframe's world pose in float64 on the host, and
:func:`run_vo` is a loop over the tracker (with a tqdm bar).

Ground truth: only the *start* (the first frame, or a new start after a pilot's intervention
in a flight) may use a depth that is not the VO's own (``VOConfig.init="stereo"``: the first
frame's stereo depth fixes the metric scale, as the paper's initialisation does) and the true
pose (it anchors the trajectory). After the start the VO sees its grey frames and, when
``VOConfig.pose_source.enabled``, the readings of the pose source sensor
(:mod:`introspect_jax.data.pose_source`, a modelled downward camera + IMU with drift and
noise), of which it uses relative motions only. When tracking is lost it recovers by its own
means (``VOConfig.recovery``): the pose comes from the pose source's relative motion (or the
constant-velocity prediction), and after ``recovery_frames`` lost frames in a row it starts a
new keyframe at the current frame whose map it rebuilds by its own epipolar stereo, with those
poses, until tracking converges on it again (or on the keyframe before the loss: it
relocalises). Frames in between get whatever map the VO has (empty or poor: a failure, logged
in ``VOResult.lost``).
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar, Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from introspect_jax.configs import Config
from introspect_jax.data.pose_source import PoseSourceConfig, pose_source
from introspect_jax.data.sequence import Sequence
from introspect_jax.vo import mapping as mp
from introspect_jax.vo.tracking import AlignConfig, AlignResult, align

_HI = jax.lax.Precision.HIGHEST


@dataclasses.dataclass(frozen=True)
class VOConfig(Config):
    """Settings of :func:`run_vo`."""

    RANGES: ClassVar[dict[str, str]] = {
        "kf_distance": "> 0",
        "kf_min_overlap": "[0, 1]",
        "recovery_frames": ">= 1",
    }

    align: AlignConfig = AlignConfig()
    mapping: mp.MappingConfig = mp.MappingConfig()
    # How a start's keyframe depth is initialised (the first frame, or a flight's new start
    # after an intervention; the only depth the VO gets that is not its own): "stereo"
    # (sequence.stereo_depth(0), fixes the metric scale as in the paper), "exact"
    # (sequence.depth(0)) or "random" (LSD-SLAM's monocular start; scale arbitrary).
    init: str = "stereo"
    # New keyframe when the scale-free distance |t| * mean inverse depth exceeds kf_distance or
    # the overlap (fraction of keyframe pixels landing in the current frame) drops below
    # kf_min_overlap.
    kf_distance: float = 0.15
    kf_min_overlap: float = 0.7
    # When tracking is lost (not converged), take the recovery's pose (the pose source's
    # relative motion, else the constant-velocity prediction) instead of the aligned one; the
    # keyframe map is not updated (but while rebuilding after a restart).
    use_prediction_when_lost: bool = True
    # What the VO does when tracking is lost, by its own means only (no depth after a start):
    # "restart": after recovery_frames lost frames in a row, a new keyframe at the current
    #   frame (pose from the recovery), its map carried over from the old one (restart_map
    #   "propagate", with the recovery's pose and the photometric check) or empty ("empty"),
    #   then rebuilt by the depth filter's epipolar stereo with the recovery's poses until
    #   tracking converges on it; while still lost, again every recovery_frames frames. A
    #   restart needs a frame with texture (gradient pixels on at least align.min_good_area
    #   of the image, what tracking needs to pass its test): none on a saturated frame.
    # "none": keep the old keyframe map until tracking converges against it again.
    recovery: Literal["none", "restart"] = "restart"
    recovery_frames: int = 5
    restart_map: Literal["propagate", "empty"] = "propagate"
    # After a restart, each lost frame is also tracked against the last keyframe before the
    # loss (from the recovery's pose); if that converges the VO goes back to that keyframe
    # (LSD-SLAM relocalises against its keyframes; here that one). Costs a second alignment
    # on lost frames only.
    relocalise: bool = True
    # The pose source sensor (a modelled downward camera + IMU, as on the paper's MAV): its
    # relative motion is the pose while tracking is lost and the baseline of the rebuild
    # (metric scale kept). Disabled: the constant-velocity prediction stands in for it.
    pose_source: PoseSourceConfig = PoseSourceConfig()
    # Anchor the trajectory at the sequence's first ground-truth pose (else the identity).
    anchor_first_pose: bool = True
    seed: int = 0  # for "random" initialisation
    progress: bool = True  # tqdm bar

    def __post_init__(self):
        if self.init not in ("stereo", "exact", "random"):
            raise ValueError(
                f"VOConfig.init must be 'stereo', 'exact' or 'random', got {self.init!r}"
            )


class VOResult(NamedTuple):
    """Per-frame output of :func:`run_vo` (N frames, H x W images).

    Attributes:
      T_w_c: float64 (N, 4, 4) estimated camera poses (camera to world).
      idepth: float32 (N, H, W) inverse depth in each frame, 1/m, 0 where unknown.
      idepth_var: float32 (N, H, W) its variance, 1/m^2 (0 where unknown).
      good_ratio, good_area, usage, cost: float32 (N,) tracking quality (see AlignResult);
        frame 0 gets 1, 1, 1, 0.
      converged: bool (N,) tracking-lost test passed (frame 0: True).
      keyframe: bool (N,) the frame became a keyframe (frame 0 and every restart are).
      lost: bool (N,) the frame is in a recovery period: its tracking failed, its pose is the
        recovery's (pose source or constant velocity) and its map whatever the VO had then
        (the old keyframe's, a restart's, or one being rebuilt). ``~converged`` but frame 0.
      restart: bool (N,) a recovery restart: a new keyframe at this lost frame, its map
        carried over or empty (``VOConfig.restart_map``), never from depth.
    """

    T_w_c: np.ndarray
    idepth: np.ndarray
    idepth_var: np.ndarray
    good_ratio: np.ndarray
    good_area: np.ndarray
    usage: np.ndarray
    cost: np.ndarray
    converged: np.ndarray
    keyframe: np.ndarray
    lost: np.ndarray
    restart: np.ndarray


class StepOut(NamedTuple):
    dmap: mp.DepthMap  # the keyframe map after this frame (the new keyframe's if switched)
    T_cur_kf: jax.Array  # (4, 4) pose of the old keyframe in the current frame
    track: AlignResult
    is_keyframe: jax.Array  # bool ()
    idepth: jax.Array  # (H, W) in the current frame
    idepth_var: jax.Array


def vo_step(
    dmap: mp.DepthMap,
    image: jax.Array,
    T_init: jax.Array,
    K: jax.Array,
    cfg: VOConfig,
    T_lost: jax.Array | None = None,
    map_when_lost: jax.Array | bool = False,
):
    """One frame: track against the keyframe map, then update or replace the map.

    Args:
      dmap: the current keyframe's :class:`DepthMap`.
      image: float32 (H, W) grey frame.
      T_init: float32 (4, 4) predicted ``T_cur_kf`` (where the alignment starts).
      K: float32 (3, 3).
      cfg: :class:`VOConfig` (static).
      T_lost: float32 (4, 4) ``T_cur_kf`` to take when tracking is lost (with
        ``use_prediction_when_lost``); None: ``T_init``.
      map_when_lost: bool (): refine the map with the frame even when tracking is lost, at
        the lost pose (the rebuild after a recovery restart).

    Returns:
      :class:`StepOut`.
    """
    res = align(
        dmap.image, dmap.idepth, image, K, idepth_var_ref=dmap.var, T_init=T_init, config=cfg.align
    )
    ok = res.converged
    T = res.T_cur_ref
    if cfg.use_prediction_when_lost:
        T = jnp.where(ok, T, T_init if T_lost is None else T_lost)
    mean_idepth = jnp.sum(dmap.idepth) / jnp.maximum(jnp.sum(dmap.valid), 1)
    dist = jnp.linalg.norm(T[:3, 3]) * mean_idepth
    want_kf = ok & ((dist > cfg.kf_distance) | (res.usage < cfg.kf_min_overlap))

    def new_kf(_):
        return mp.propagate(dmap, image, T, K, cfg.mapping)

    def refine(_):
        upd = mp.observe(dmap, image, T, K, cfg.mapping)
        use = ok | jnp.asarray(map_when_lost, bool)
        return jax.tree.map(lambda a, b: jnp.where(use, a, b), upd, dmap)

    new_map = jax.lax.cond(want_kf, new_kf, refine, None)
    # Depth in the current frame: the new map itself, else the keyframe map projected.
    cur = mp.project_map(new_map, T, K, config=cfg.mapping)
    idepth = jnp.where(want_kf, new_map.idepth, cur.idepth)
    var = jnp.where(want_kf, new_map.var, cur.var)
    return StepOut(new_map, T, res, want_kf, idepth, var)


_vo_step_jit = jax.jit(vo_step, static_argnames=("cfg",))


def _orthonormal(T: np.ndarray) -> np.ndarray:
    """Nearest rigid transform (SVD projection of the rotation block), float64."""
    U, _, Vt = np.linalg.svd(T[:3, :3])
    R = U @ Vt
    if np.linalg.det(R) < 0:
        R = U @ np.diag([1.0, 1.0, -1.0]) @ Vt
    out = np.eye(4)
    out[:3, :3] = R
    out[:3, 3] = T[:3, 3]
    return out


def _se3_inv(T: np.ndarray) -> np.ndarray:
    R, t = T[:3, :3], T[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ t
    return out


class TrackedFrame(NamedTuple):
    """What :class:`VOTracker` reports for one frame (H x W images).

    Attributes:
      T_w_c: float64 (4, 4) estimated camera pose (camera to world).
      idepth, idepth_var: float32 (H, W) inverse depth in the frame (1/m, 0 unknown) and its
        variance (1/m^2).
      good_ratio, good_area, usage, cost: tracking quality (see AlignResult); a start reports
        1, 1, 1, 0.
      converged: tracking-lost test passed (True at a start).
      keyframe: the frame became a keyframe (a start and a restart are).
      lost: tracking failed: the pose is the recovery's (see :class:`VOResult`).
      restart: a recovery restart (a new keyframe here, its map carried over or empty).
    """

    T_w_c: np.ndarray
    idepth: np.ndarray
    idepth_var: np.ndarray
    good_ratio: float
    good_area: float
    usage: float
    cost: float
    converged: bool
    keyframe: bool
    lost: bool
    restart: bool


def _empty_map(image: np.ndarray) -> mp.DepthMap:
    """A keyframe map at ``image`` (H, W) with no estimate (a restart's, to be rebuilt)."""
    z = jnp.zeros(image.shape, jnp.float32)
    return mp.DepthMap(jnp.asarray(image, jnp.float32), z, z, jnp.zeros(image.shape, bool), z)


_propagate_jit = jax.jit(mp.propagate, static_argnames=("config",))


@jax.jit
def _texture_jit(image: jax.Array, min_grad: float) -> jax.Array:
    """Fraction of the (H, W) image's pixels that could carry an estimate (float32 ())."""
    return jnp.mean(mp.gradient_mask(image, min_grad))


class VOTracker:
    """The direct VO frame by frame: one jitted :func:`vo_step` per frame plus the host-side
    bookkeeping (keyframe pose in float64, constant-velocity prediction, the recovery from a
    tracking loss). :func:`run_vo` is a loop over it; a closed loop
    (:mod:`introspect_jax.sim.perception`) calls it as frames arrive.

    Only :meth:`start` takes a depth (its ``config.init``) and a pose (the anchor); after it,
    :meth:`track` gets the grey frame and, optionally, the pose source's reading: the system
    under test sees no ground truth after its start (module docstring).

    Args:
      K: float (3, 3) intrinsics.
      config: :class:`VOConfig` (``init`` says which depth :meth:`start` needs).
      name: what error messages call the image stream.
    """

    def __init__(self, K, config: VOConfig | None = None, *, name: str = "VO"):
        self.config = config or VOConfig()
        self.name = name
        K = np.asarray(K, np.float64)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)):
            raise ValueError(f"{name}: K must be a finite (3, 3) matrix, got {K!r}")
        self._K = jnp.asarray(K, jnp.float32)
        self._dmap: mp.DepthMap | None = None
        self._odom_prev: np.ndarray | None = None
        self._lost_run = 0  # lost frames in a row since the last converged frame or restart
        self._rebuilding = False  # the map is a restart's, not yet tracked against
        self._before_loss: tuple | None = None  # (map, T_w_kf) to relocalise against

    @property
    def depth_map(self) -> mp.DepthMap | None:
        """The current keyframe's :class:`~introspect_jax.vo.mapping.DepthMap`."""
        return self._dmap

    def _reading(self, odom) -> np.ndarray | None:
        """A pose source reading as float64 (4, 4), or None (none given, or not finite)."""
        if odom is None:
            return None
        P = np.asarray(odom, np.float64)
        if P.shape != (4, 4):
            raise ValueError(f"{self.name}: a pose source reading is (4, 4), got {P.shape}")
        return P if np.all(np.isfinite(P)) else None

    def start(self, image, *, depth=None, T_w_c=None, key=None, odom=None) -> TrackedFrame:
        """A start: a new keyframe at ``image`` (the first frame, or a flight's new start after
        an intervention). The only call that takes a depth and a pose.

        Args:
          image: float32 (H, W) grey frame.
          depth: float (H, W) metres (0 unknown) initialising the map; required unless
            ``config.init == "random"``.
          T_w_c: float (4, 4) pose anchoring the trajectory; None: the identity.
          key: PRNG key of the ``"random"`` initialisation; None: ``PRNGKey(config.seed)``.
          odom: float64 (4, 4) the pose source's reading at this frame, or None.
        """
        cfg = self.config
        image = np.asarray(image, np.float32)
        if image.ndim != 2:
            raise ValueError(f"{self.name}: expected an (H, W) grey frame, got {image.shape}")
        if cfg.init == "random":
            key = jax.random.PRNGKey(cfg.seed) if key is None else key
            self._dmap = mp.init_random(image, key, cfg.mapping)
        else:
            if depth is None:
                raise ValueError(f"{self.name}: VOConfig.init={cfg.init!r} needs the start's depth")
            self._dmap = mp.init_from_depth(image, depth, cfg.mapping)
        T = np.eye(4) if T_w_c is None else np.asarray(T_w_c, np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError(f"{self.name}: T_w_c must be a finite (4, 4) pose, got {T!r}")
        self._T_w_kf = T.copy()
        self._T_w_prev = T.copy()
        self._V = np.eye(4)  # constant-velocity motion T_c(i)_c(i-1)
        self._odom_prev = self._reading(odom)
        self._lost_run, self._rebuilding, self._before_loss = 0, False, None
        return TrackedFrame(
            T.copy(),
            np.asarray(self._dmap.idepth),
            np.asarray(self._dmap.var),
            1.0, 1.0, 1.0, 0.0, True, True, False, False,
        )  # fmt: skip

    def track(self, image, *, odom=None) -> TrackedFrame:
        """Tracks ``image`` against the keyframe map, then refines or replaces the map; when
        tracking is lost, recovers by the VO's own means (``config.recovery``; no depth).

        Args:
          image: float32 (H, W) grey frame, the keyframe's shape.
          odom: float64 (4, 4) the pose source's reading at this frame (a camera pose in the
            sensor's own, drifting world; only its motion since the previous frame's reading
            is used: the pose while tracking is lost), or None (then, and after a frame
            without one, the constant-velocity prediction stands in).
        """
        if self._dmap is None:
            raise RuntimeError(f"{self.name}: VOTracker.track before start")
        cfg = self.config
        img = np.asarray(image, np.float32)
        if img.shape != self._dmap.image.shape:
            raise ValueError(
                f"{self.name}: frame has shape {img.shape}, "
                f"expected {tuple(self._dmap.image.shape)}"
            )
        T_prev_kf = _se3_inv(self._T_w_prev) @ self._T_w_kf
        T_init = self._V @ T_prev_kf
        P = self._reading(odom)
        T_lost = T_init
        if P is not None and self._odom_prev is not None:
            T_lost = _orthonormal(_se3_inv(P) @ self._odom_prev) @ T_prev_kf
        self._odom_prev = P

        def step(dmap, T_a, T_b, rebuild):
            return _vo_step_jit(
                dmap,
                jnp.asarray(img),
                jnp.asarray(T_a, jnp.float32),
                self._K,
                cfg,
                jnp.asarray(T_b, jnp.float32),
                jnp.asarray(rebuild),
            )

        out = step(self._dmap, T_init, T_lost, self._rebuilding)
        T_w_kf = self._T_w_kf
        if not bool(out.track.converged) and self._before_loss is not None:
            # Relocalisation: the frame against the last keyframe before the loss, from the
            # recovery's pose; if that converges, the VO goes back to it.
            map_b, T_w_b = self._before_loss
            T_w_guess = T_w_kf @ _se3_inv(_orthonormal(np.asarray(out.T_cur_kf, np.float64)))
            T_b = _orthonormal(_se3_inv(T_w_guess) @ T_w_b)
            alt = step(map_b, T_b, T_b, False)
            if bool(alt.track.converged):
                out, T_w_kf = alt, T_w_b
        T_cur_kf = _orthonormal(np.asarray(out.T_cur_kf, np.float64))
        T_w_cur = T_w_kf @ _se3_inv(T_cur_kf)
        self._V = _orthonormal(_se3_inv(T_w_cur) @ self._T_w_prev)
        self._T_w_prev = T_w_cur
        keyframe = bool(out.is_keyframe)
        self._T_w_kf = T_w_cur if keyframe else T_w_kf
        self._dmap = out.dmap
        idepth, var = np.asarray(out.idepth), np.asarray(out.idepth_var)
        converged, restart = bool(out.track.converged), False
        if converged:
            self._lost_run, self._rebuilding, self._before_loss = 0, False, None
        else:
            self._lost_run += 1
            if (
                cfg.recovery == "restart"
                and self._lost_run >= cfg.recovery_frames
                and float(_texture_jit(jnp.asarray(img), cfg.mapping.min_grad))
                >= cfg.align.min_good_area
            ):
                # A new keyframe here, at the recovery's pose. Its map: the old one carried
                # over (with that pose and the photometric check), or none (restart_map
                # "empty"); a map being rebuilt since an earlier restart is always carried.
                # The depth filter rebuilds it from the next frames (vo_step, map_when_lost).
                if cfg.relocalise and not self._rebuilding:
                    self._before_loss = (self._dmap, self._T_w_kf)
                if cfg.restart_map == "propagate" or self._rebuilding:
                    self._dmap = _propagate_jit(
                        self._dmap,
                        jnp.asarray(img),
                        jnp.asarray(T_cur_kf, jnp.float32),
                        self._K,
                        config=cfg.mapping,
                    )
                else:
                    self._dmap = _empty_map(img)
                self._T_w_kf = T_w_cur
                self._lost_run, self._rebuilding = 0, True
                idepth, var = np.asarray(self._dmap.idepth), np.asarray(self._dmap.var)
                restart = keyframe = True
        tr = out.track
        return TrackedFrame(
            T_w_cur, idepth, var,
            float(tr.good_ratio), float(tr.good_area), float(tr.usage), float(tr.cost),
            converged, keyframe, not converged, restart,
        )  # fmt: skip


def run_vo(sequence: Sequence, *, config: VOConfig | None = None) -> VOResult:
    """Runs the direct VO over a sequence (a loop over :class:`VOTracker`).

    Args:
      sequence: any :class:`introspect_jax.data.sequence.Sequence`. Used: its grey frames and
        ``K``; frame 0's depth (``stereo_depth(0)`` for ``init="stereo"``, ``depth(0)`` for
        ``"exact"``; no other frame's depth is ever read); ``poses[0]`` anchors the trajectory
        (``anchor_first_pose``); with ``config.pose_source.enabled`` the poses feed the pose
        source sensor (:func:`introspect_jax.data.pose_source.pose_source`, drift and noise),
        whose readings are all the VO gets of them after the start.
      config: :class:`VOConfig`.

    Returns:
      :class:`VOResult` with one entry per frame.
    """
    cfg = config or VOConfig()
    n = len(sequence)
    name = getattr(sequence, "name", "sequence")
    if n == 0:
        raise ValueError(f"{name}: has no frames")
    tracker = VOTracker(sequence.K, cfg, name=name)
    T0 = None
    if cfg.anchor_first_pose:
        P0 = np.asarray(sequence.poses[0], np.float64)
        if P0.shape == (4, 4) and np.all(np.isfinite(P0)):
            T0 = P0
    odom = None
    if cfg.pose_source.enabled:  # the sensor is the only way the poses reach the VO
        odom = pose_source(sequence.poses, cfg.pose_source)
        if odom.shape != (n, 4, 4):
            raise ValueError(f"{name}: {n} frames but poses of shape {odom.shape}")
    depth0 = None
    if cfg.init == "stereo":
        depth0 = sequence.stereo_depth(0)
    elif cfg.init == "exact":
        depth0 = sequence.depth(0)
    if cfg.init != "random" and depth0 is None:
        raise ValueError(f"{name}: VOConfig.init={cfg.init!r} needs frame 0's depth")
    reading = (lambda i: None) if odom is None else (lambda i: odom[i])
    frames = [tracker.start(sequence.grey(0), depth=depth0, T_w_c=T0, odom=reading(0))]
    it = range(1, n)
    if cfg.progress:
        it = tqdm(it, desc=f"vo {getattr(sequence, 'name', '')}", leave=False)
    for i in it:
        img = sequence.grey(i)
        if img.shape != frames[0].idepth.shape:
            raise ValueError(
                f"{name}: frame {i} has shape {img.shape}, expected {frames[0].idepth.shape}"
            )
        frames.append(tracker.track(img, odom=reading(i)))
    col = lambda k, dt: np.asarray([getattr(f, k) for f in frames], dt)
    return VOResult(
        col("T_w_c", np.float64),
        col("idepth", np.float32),
        col("idepth_var", np.float32),
        col("good_ratio", np.float32),
        col("good_area", np.float32),
        col("usage", np.float32),
        col("cost", np.float32),
        col("converged", bool),
        col("keyframe", bool),
        col("lost", bool),
        col("restart", bool),
    )


class LocalMap(NamedTuple):
    """Point cloud of the semi-dense map in the current camera frame, fixed size H * W.

    Attributes:
      points_c: float32 (H * W, 3) points in the camera frame, metres (0 where not valid).
      depth_var: float32 (H * W,) variance of the depth z, m^2 (``var_d / d^4``).
      idepth_var: float32 (H * W,) inverse-depth variance, 1/m^2.
      valid: bool (H * W,).
    """

    points_c: jax.Array
    depth_var: jax.Array
    idepth_var: jax.Array
    valid: jax.Array

    def compact(self) -> tuple[np.ndarray, np.ndarray]:
        """Host-side ``(points (M, 3), depth_var (M,))`` of the valid points only."""
        v = np.asarray(self.valid)
        return np.asarray(self.points_c)[v], np.asarray(self.depth_var)[v]


def local_map(idepth, idepth_var, K, *, max_depth: float = 50.0, max_rel_std: float = 0.5):
    """The planner's local map: back-projected semi-dense inverse depth with variances.

    Args:
      idepth: float32 (H, W) inverse depth in the current frame, 1/m, 0 where unknown.
      idepth_var: float32 (H, W), 1/m^2.
      K: (3, 3) intrinsics.
      max_depth: points farther than this (metres) are dropped.
      max_rel_std: points with ``sigma_d / d`` above this are dropped (unreliable).

    Returns:
      :class:`LocalMap`.
    """
    from introspect_jax.geometry.camera import pixel_grid, unproject

    idepth = jnp.asarray(idepth, jnp.float32)
    idepth_var = jnp.asarray(idepth_var, jnp.float32)
    K = jnp.asarray(K, jnp.float32)
    if idepth.ndim != 2 or idepth_var.shape != idepth.shape:
        raise ValueError(
            f"idepth/idepth_var: expected two (H, W) arrays, got {idepth.shape}, {idepth_var.shape}"
        )
    H, W = idepth.shape
    ok = jnp.isfinite(idepth) & (idepth > 1.0 / max_depth) & jnp.isfinite(idepth_var)
    ok = ok & (jnp.sqrt(jnp.maximum(idepth_var, 0.0)) <= max_rel_std * idepth)
    d = jnp.where(ok, idepth, 1.0)
    p = unproject(K, pixel_grid(H, W), 1.0 / d)
    p = jnp.where(ok[..., None], p, 0.0)
    dvar = jnp.where(ok, idepth_var / d**4, 0.0)
    return LocalMap(
        p.reshape(-1, 3),
        dvar.reshape(-1),
        jnp.where(ok, idepth_var, 0.0).reshape(-1),
        ok.reshape(-1),
    )
