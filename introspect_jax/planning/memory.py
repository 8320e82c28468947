"""The planner's memory: a bounded local point cloud in the world frame (paper §IV-C).

The paper's planner keeps "a local point cloud, updated with each depth map and the MAV's pose";
a planner that sees only the current frame's map forgets a trunk as soon as it leaves the 66°
field of view, and most of the library's 5 m paths leave it. :class:`Cloud` is that memory,
a fixed-size pytree so that it lives inside jitted (and vmapped) flight steps:

* **points**: a ring buffer of ``capacity`` world-frame obstacle points (z up, metres). Each
  frame's map is reduced to one point per pixel block (:func:`~introspect_jax.planning.
  collision.depth_to_obstacles`, the same reduction the planner applies to a single map),
  moved into the world by the vehicle's pose, and the points farther than ``voxel_m`` from
  every kept point are appended (the oldest are overwritten when the buffer is full). A point
  farther than ``radius_m`` from the vehicle is dropped: the memory is local.
* **carving**: a kept point in front of the camera whose pixel block of the new map has a
  known depth clearly beyond it is dropped: the map sees through it (a wrong point of an
  earlier map, a VO error, is removed as soon as the space is seen again; measured on
  validation flights, such points near the vehicle made every path collide and the planner
  flew straight into a trunk).
* **views**: the camera poses of the last ``views`` maps (one every ``view_every`` frames),
  which say what space the memory has *seen*: a world point is seen when it lies in front of
  one of those cameras, inside its image and within ``max_range`` of it.

Unknown space (seen by no remembered view) is a choice, ``unknown``: ``"free"`` (a path into it
costs nothing more) or ``"occupied"`` (a path sample in unseen space counts as a collision for
the planner). The maneuver choice always treats unseen space as occupied
(:func:`~introspect_jax.planning.control.choose_emergency_cloud`). The default is the one the
measurement in ``docs/flight.md`` supports.

Everything here is pure and jittable; ``cloud_update`` is one call per frame.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar, NamedTuple

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

from introspect_jax.configs import Config
from introspect_jax.planning.collision import CollisionConfig, depth_to_obstacles

UNKNOWN_MODES = ("free", "occupied")


@dataclasses.dataclass(frozen=True)
class MemoryConfig(Config):
    """The planner's local point cloud (module docstring)."""

    RANGES: ClassVar[dict[str, str]] = {
        "capacity": ">= 1",
        "radius_m": "> 0",
        "voxel_m": ">= 0",
        "views": ">= 1",
        "view_every": ">= 1",
        "carve_m": ">= 0",
        "carve_rel": ">= 0",
    }

    # False: the planner sees the current frame's map only (the previous behaviour).
    enabled: bool = True
    # Points kept (a ring buffer: the oldest are overwritten).
    capacity: int = 4096
    # Points farther than this from the vehicle are dropped, metres (the library reaches 5 m).
    radius_m: float = 8.0
    # A new point within voxel_m of a kept one is not added, metres.
    voxel_m: float = 0.15
    # Remembered camera views (the seen volume) and the frames between two of them.
    views: int = 16
    view_every: int = 4
    # Unseen space for the planner's paths: "free" or "occupied" (module docstring).
    unknown: str = "occupied"
    # Free-space carving: a kept point that the current map sees through (its pixel block has
    # a known depth farther by carve_m + carve_rel * that depth) is dropped.
    carve: bool = True
    carve_m: float = 0.3
    carve_rel: float = 0.1

    def __post_init__(self):
        if self.unknown not in UNKNOWN_MODES:
            raise ValueError(
                f"MemoryConfig.unknown must be one of {UNKNOWN_MODES}, got {self.unknown!r}"
            )


class Cloud(NamedTuple):
    """The memory (module docstring).

    points float32 (C, 3) world metres; valid bool (C,); head int32 () the next slot;
    views float32 (V, 4, 4) ``T_w_c`` of the remembered maps; view_valid bool (V,);
    view_head int32 (); frames int32 () maps taken since the memory was cleared.
    """

    points: jax.Array
    valid: jax.Array
    head: jax.Array
    views: jax.Array
    view_valid: jax.Array
    view_head: jax.Array
    frames: jax.Array


def empty_cloud(cfg: MemoryConfig = MemoryConfig()) -> Cloud:
    """A memory with nothing in it."""
    return Cloud(
        points=jnp.zeros((cfg.capacity, 3), jnp.float32),
        valid=jnp.zeros((cfg.capacity,), bool),
        head=jnp.int32(0),
        views=jnp.tile(jnp.eye(4, dtype=jnp.float32), (cfg.views, 1, 1)),
        view_valid=jnp.zeros((cfg.views,), bool),
        view_head=jnp.int32(0),
        frames=jnp.int32(0),
    )


def _nearest_sq(q: jax.Array, points: jax.Array, valid: jax.Array) -> jax.Array:
    """Squared distance (N,) from each of q (N, 3) to the nearest valid point (inf: none)."""
    d2 = sum((q[:, None, k] - points[None, :, k]) ** 2 for k in range(3))
    return jnp.where(valid[None, :], d2, jnp.inf).min(-1)


def _seen_through(points_w, pts_c, ok, shape, K, T, col: CollisionConfig, cfg: MemoryConfig):
    """bool (C,): memory points in front of the camera whose pixel block of the current map has
    a known depth farther than the point by more than ``carve_m + carve_rel * depth`` (the
    map sees through them: the space is free)."""
    b = col.block
    h, w = shape[0] // b, shape[1] // b
    q = (points_w - T[None, :3, 3]) @ T[:3, :3]
    z = q[:, 2]
    zs = jnp.maximum(z, 1e-6)
    u = K[0, 0] * q[:, 0] / zs + K[0, 2]
    v = K[1, 1] * q[:, 1] / zs + K[1, 2]
    bu, bv = jnp.floor(u / b).astype(jnp.int32), jnp.floor(v / b).astype(jnp.int32)
    inside = (z > 0) & (bu >= 0) & (bu < w) & (bv >= 0) & (bv < h)
    k = jnp.clip(bv, 0, h - 1) * w + jnp.clip(bu, 0, w - 1)
    dk = pts_c[k, 2]
    return inside & ok[k] & (z < dk - cfg.carve_m - cfg.carve_rel * dk)


def cloud_update(
    cloud: Cloud,
    depth: ArrayLike,
    K: ArrayLike,
    T_w_c: ArrayLike,
    *,
    cfg: MemoryConfig = MemoryConfig(),
    collision: CollisionConfig = CollisionConfig(),
) -> Cloud:
    """Adds one map to the memory.

    Args:
      cloud: the :class:`Cloud`.
      depth: float32 (H, W) metres, 0 where unknown, the map of the camera at ``T_w_c``.
      K: (3, 3) intrinsics of the map.
      T_w_c: float (4, 4) the camera's pose (world from camera).
      cfg: the memory; collision: the block reduction (``unknown`` is ignored here: only
        measured depth enters the memory).

    Returns:
      The new :class:`Cloud`.
    """
    T = jnp.asarray(T_w_c, jnp.float32)
    K = jnp.asarray(K, jnp.float32)
    depth = jnp.asarray(depth, jnp.float32)
    col = collision.replace(unknown="free")
    pts_c, ok = depth_to_obstacles(depth, K, col)
    pts_w = pts_c @ T[:3, :3].T + T[None, :3, 3]
    # Drop what is out of reach of the vehicle, then the new points already represented.
    pos = T[:3, 3]
    near = jnp.sum((cloud.points - pos[None]) ** 2, -1) <= cfg.radius_m**2
    valid = cloud.valid & near
    if cfg.carve:
        valid = valid & ~_seen_through(cloud.points, pts_c, ok, depth.shape, K, T, col, cfg)
    if cfg.voxel_m > 0:
        ok = ok & (_nearest_sq(pts_w, cloud.points, valid) > cfg.voxel_m**2)
    ok = ok & (jnp.sum((pts_w - pos[None]) ** 2, -1) <= cfg.radius_m**2)
    c = cfg.capacity
    slot = jnp.where(ok, (cloud.head + jnp.cumsum(ok) - 1) % c, c)  # c: out of range, dropped
    points = cloud.points.at[slot].set(pts_w, mode="drop")
    valid = valid.at[slot].set(True, mode="drop")
    head = (cloud.head + jnp.sum(ok).astype(jnp.int32)) % c
    # The view of this map, every view_every maps (the first one always).
    take = cloud.frames % cfg.view_every == 0
    vslot = jnp.where(take, cloud.view_head, cfg.views)
    views = cloud.views.at[vslot].set(T, mode="drop")
    view_valid = cloud.view_valid.at[vslot].set(True, mode="drop")
    view_head = jnp.where(take, (cloud.view_head + 1) % cfg.views, cloud.view_head)
    return Cloud(points, valid, head, views, view_valid, view_head, cloud.frames + 1)


def cloud_in_camera(cloud: Cloud, T_w_c: ArrayLike) -> tuple[jax.Array, jax.Array]:
    """The memory's points in the camera frame at ``T_w_c``: ``(points float32 (C, 3), valid
    bool (C,))``."""
    T = jnp.asarray(T_w_c, jnp.float32)
    R, t = T[:3, :3], T[:3, 3]
    return (cloud.points - t[None]) @ R, cloud.valid


def seen(
    cloud: Cloud, points_w: ArrayLike, K: ArrayLike, image_size: tuple[int, int], max_range: float
) -> jax.Array:
    """Whether world points (..., 3) lie in the space a remembered view saw: in front of its
    camera, projecting inside its ``image_size`` (width, height) image, within ``max_range``
    metres (depth along its optical axis). bool (...,)."""
    p = jnp.asarray(points_w, jnp.float32)
    K = jnp.asarray(K, jnp.float32)
    w, h = image_size
    R = cloud.views[:, :3, :3]
    t = cloud.views[:, :3, 3]
    lead = (1,) * (p.ndim - 1)
    # (..., V, 3): the points in each view's camera frame.
    q = jnp.einsum("vji,...vj->...vi", R, p[..., None, :] - t.reshape(lead + t.shape))
    z = q[..., 2]
    zs = jnp.maximum(z, 1e-6)
    u = K[0, 0] * q[..., 0] / zs + K[0, 2]
    v = K[1, 1] * q[..., 1] / zs + K[1, 2]
    inside = (z > 0) & (z <= max_range) & (u >= -0.5) & (u <= w - 0.5) & (v >= -0.5)
    inside = inside & (v <= h - 0.5) & cloud.view_valid.reshape(lead + (-1,))
    return jnp.any(inside, axis=-1)
