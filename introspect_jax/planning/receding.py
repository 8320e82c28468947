"""Receding-horizon planning and flight: replan from the newest map every frame, track with PD.

``plan(depth, K, state)`` labels the 78 library trajectories against the depth map, adds an
altitude-limit cost (and, given a target ``altitude``, an altitude-hold cost), picks the best, and returns it in the world frame. ``fly(...)`` closes the
loop: at every frame (``dt = 1 / fps``) the caller's ``depth_fn(T_w_c)`` gives the newest depth
map (exact rendered depth, stereo, or a perception system's), the planner picks a trajectory and
one control step flies it. The caller's ``distance_fn(position)`` (the true clearance to the
world's obstacles) tells whether the vehicle collided.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import ClassVar, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import tqdm

from introspect_jax.configs import Config
from introspect_jax.planning.collision import (
    CollisionConfig,
    evaluate_depth,
    evaluate_points,
    smoothness,
)
from introspect_jax.planning.control import (
    ControlConfig,
    MAVState,
    body_to_world,
    camera_rotation,
    control_step,
)
from introspect_jax.planning.library import LibraryConfig, trajectory_library
from introspect_jax.planning.memory import Cloud, MemoryConfig, cloud_in_camera, seen


@dataclasses.dataclass(frozen=True)
class PlannerConfig(Config):
    """The planner: library, collision checking, control, goal and altitude limits."""

    RANGES: ClassVar[dict[str, str]] = {"w_altitude": ">= 0", "w_hold": ">= 0"}

    library: LibraryConfig = LibraryConfig()
    collision: CollisionConfig = CollisionConfig()
    control: ControlConfig = ControlConfig()
    goal_yaw: float = 0.0  # goal direction in the world, radians (0 = +x)
    w_altitude: float = 50.0  # cost of a path leaving [min_altitude, max_altitude]
    # Altitude hold: cost per metre of a path's mean height error to the ``altitude`` given to
    # ``plan`` (0 or no altitude: none). Without it the height drifts after every climb.
    w_hold: float = 0.0


class Library(NamedTuple):
    """Device copies of the library: paths float32 (T, S, 3) body frame, smoothness (T,)."""

    paths: jax.Array
    smooth: jax.Array


def load_library(cfg: LibraryConfig = LibraryConfig()) -> Library:
    paths, _ = trajectory_library(cfg)
    return Library(jnp.asarray(paths, jnp.float32), jnp.asarray(smoothness(paths), jnp.float32))


@functools.partial(jax.jit, static_argnames=("cfg",))
def plan(
    depth, K, state: MAVState, lib: Library, altitude=None, *, cfg: PlannerConfig = PlannerConfig()
):
    """Picks the best library trajectory for one depth map at the vehicle's state.

    Args:
      depth: float32 (H, W) metres, 0 where unknown, from the camera at ``state``.
      K: (3, 3) intrinsics.
      state: the :class:`MAVState` (world frame).
      lib: the :class:`Library`.
      altitude: target height (metres) of the altitude-hold cost ``cfg.w_hold * mean |z -
        altitude|`` over each path's samples; None: no such cost.
    Returns:
      dict: ``collides`` bool (T,), ``clearance`` (T,), ``cost`` (T,), ``best`` int32,
      ``path_w`` float32 (S, 3) the chosen trajectory in the world frame.
    """
    goal_c, extra = _path_terms(state, lib, altitude, cfg)
    res = evaluate_depth(depth, K, lib.paths, goal_c, lib.smooth, extra, cfg=cfg.collision)
    res["path_w"] = body_to_world(lib.paths[res["best"]], state)
    return res


def _path_terms(state: MAVState, lib: Library, altitude, cfg: PlannerConfig):
    """The goal direction in the camera frame (3,) and the altitude costs (T,) of the paths."""
    R = camera_rotation(state.yaw)
    goal_w = jnp.stack([jnp.cos(cfg.goal_yaw), jnp.sin(cfg.goal_yaw), 0.0])
    goal_c = R.T @ goal_w
    alt = state.position[2] - lib.paths[..., 1]  # camera y is down
    c = cfg.control
    out_of_range = jnp.any((alt < c.min_altitude) | (alt > c.max_altitude), axis=-1)
    extra = cfg.w_altitude * out_of_range.astype(jnp.float32)
    if altitude is not None and cfg.w_hold:
        extra = extra + cfg.w_hold * jnp.mean(jnp.abs(alt - altitude), axis=-1)
    return goal_c, extra


def camera_pose(state: MAVState) -> jax.Array:
    """``T_w_c`` float32 (4, 4) of the level forward camera at the vehicle's state."""
    T = jnp.eye(4, dtype=jnp.float32)
    T = T.at[:3, :3].set(camera_rotation(state.yaw).astype(jnp.float32))
    return T.at[:3, 3].set(jnp.asarray(state.position, jnp.float32))


@functools.partial(jax.jit, static_argnames=("cfg", "memory", "image_size"))
def plan_memory(
    cloud: Cloud,
    K,
    state: MAVState,
    lib: Library,
    altitude=None,
    *,
    image_size: tuple[int, int],
    cfg: PlannerConfig = PlannerConfig(),
    memory: MemoryConfig = MemoryConfig(),
):
    """:func:`plan` against the planner's memory (:mod:`introspect_jax.planning.memory`, the
    current map already added) instead of one depth map.

    The memory's points within ``collision.max_range`` of the vehicle are the obstacles (beside
    and behind the camera too), tested on each path's samples after the first (the vehicle
    itself, shared by all paths); with ``memory.unknown == "occupied"`` a path whose samples
    leave the space of the remembered views collides.
    ``image_size`` (width, height) is the maps' size. Returns :func:`plan`'s dict, with
    ``unseen`` bool (T,): the paths that enter unseen space.
    """
    goal_c, extra = _path_terms(state, lib, altitude, cfg)
    pts, valid = cloud_in_camera(cloud, camera_pose(state))
    valid = valid & (jnp.sum(pts**2, -1) <= cfg.collision.max_range**2)
    samples_w = body_to_world(lib.paths, state)
    # Every path starts at the vehicle: its first sample says nothing about which path to take
    # (a point within the margin of the vehicle would make all of them collide), so collisions,
    # clearance and unseen space are judged on the samples after it.
    unseen = ~seen(cloud, samples_w[:, 1:], K, image_size, cfg.collision.max_range)
    res = evaluate_points(
        pts,
        valid,
        lib.paths[:, 1:],
        goal_c,
        lib.smooth,
        extra,
        unseen if memory.unknown == "occupied" else None,
        cfg=cfg.collision,
    )
    res["path_w"] = samples_w[res["best"]]
    res["unseen"] = jnp.any(unseen, axis=-1)
    return res


class FlightLog(NamedTuple):
    """Per frame: position (N, 3), yaw (N,), chosen index (N,), clearance to the world (N,) m,
    cross-track error (N,) m; ``collided`` (bool) and ``distance`` flown (m)."""

    position: np.ndarray
    yaw: np.ndarray
    best: np.ndarray
    clearance: np.ndarray
    cross_track: np.ndarray
    collided: bool
    distance: float


def fly(
    depth_fn: Callable[[np.ndarray], np.ndarray],
    distance_fn: Callable[[np.ndarray], float],
    state: MAVState,
    K: np.ndarray,
    *,
    num_frames: int,
    fps: float = 20.0,
    cfg: PlannerConfig = PlannerConfig(),
    stop_on_collision: bool = True,
    progress: bool = False,
) -> FlightLog:
    """Receding-horizon flight for ``num_frames`` frames.

    Args:
      depth_fn: ``T_w_c (4, 4) -> depth (H, W)`` metres, the map the planner sees.
      distance_fn: ``position (3,) -> clearance`` to the true obstacles, metres (< vehicle
        radius means a collision).
      state: the initial :class:`MAVState`.
      K: the depth map's intrinsics.
    """
    lib = load_library(cfg.library)
    step = jax.jit(functools.partial(control_step, dt=1.0 / fps, cfg=cfg.control))
    Kj = jnp.asarray(K, jnp.float32)
    rows = []
    collided = False
    for _ in tqdm.trange(num_frames, desc="fly", disable=not progress):
        T = np.eye(4)
        T[:3, :3] = np.asarray(camera_rotation(state.yaw))
        T[:3, 3] = np.asarray(state.position)
        depth = depth_fn(T)
        res = plan(jnp.asarray(depth, jnp.float32), Kj, state, lib, cfg=cfg)
        state, info = step(state, res["path_w"])
        pos = np.asarray(state.position, np.float64)
        clear = float(distance_fn(pos))
        rows.append((pos, float(state.yaw), int(res["best"]), clear, float(info["cross_track"])))
        if clear < cfg.collision.vehicle_radius:
            collided = True
            if stop_on_collision:
                break
    pos = np.stack([r[0] for r in rows])
    dist = float(np.sum(np.linalg.norm(np.diff(pos, axis=0), axis=-1))) if len(pos) > 1 else 0.0
    return FlightLog(
        position=pos,
        yaw=np.array([r[1] for r in rows]),
        best=np.array([r[2] for r in rows]),
        clearance=np.array([r[3] for r in rows]),
        cross_track=np.array([r[4] for r in rows]),
        collided=collided,
        distance=dist,
    )
