"""Collision labels and costs of the trajectory library against a depth map or point cloud.

Everything is in the planner's body frame = the camera frame (x right, y down, z forward,
metres). A trajectory *collides* when any of its samples comes within ``vehicle_radius +
margin`` of an obstacle point. Obstacles come from a depth map (the perception's or stereo's)
reduced to one point per ``block x block`` pixel block: the *nearest supported* valid depth of the
block, unprojected through the block centre. A depth is supported when at least ``min_support``
of the block's valid pixels (itself included) lie within ``support_rel`` of it, farther side
(``d <= d' <= d (1 + support_rel)``): one stray near pixel does not make an obstacle, a surface
seen by a few pixels does (``min_support=1`` is the plain nearest depth). Blocks with no
supported depth are *unknown*:
ignored when ``unknown="free"`` (the default: a semi-dense map says nothing about them), or an
obstacle at ``unknown_depth`` metres when ``unknown="occupied"``. Points beyond ``max_range`` are
ignored (the library's horizon is 5 m).

Costs (lower is better) per trajectory: ``w_collision`` if it collides; ``w_clearance *
exp(-clearance / clearance_scale)``; ``w_goal * (1 - cos angle(end point, goal direction))``;
``w_smooth * smoothness`` (mean squared turn per sample, precomputed). ``best`` is the argmin.

All functions are jitted and work for one depth map; the ``*_batch`` variants are their vmaps.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from introspect_jax.configs import Config


@dataclasses.dataclass(frozen=True)
class CollisionConfig(Config):
    """Collision checking and trajectory costs."""

    RANGES: ClassVar[dict[str, str]] = {
        "vehicle_radius": "> 0",
        "margin": ">= 0",
        "block": ">= 1",
        "min_support": ">= 1",
        "support_rel": ">= 0",
        "max_range": "> 0",
        "unknown_depth": "> 0",
        "w_collision": ">= 0",
        "w_clearance": ">= 0",
        "clearance_scale": "> 0",
        "w_goal": ">= 0",
        "w_smooth": ">= 0",
    }

    vehicle_radius: float = 0.35  # radius of the sphere around the MAV, metres
    margin: float = 0.25  # safety margin added to the radius, metres
    block: int = 8  # depth map reduced to the nearest depth per block x block pixels
    # A block's obstacle depth is its nearest depth that min_support of its valid pixels (itself
    # included) confirm within support_rel (relative, farther side); 1 = the plain nearest.
    # 12 and 0.1: on 8 tuning flights (seeds 901-904, calm and with events, 160x120) the VO's
    # labels disagree with exact depth's on 0.14 of the paths (plain nearest: 0.67) while exact
    # depth's own labels change on 0.2 % (docs/planning.md).
    min_support: int = 12
    support_rel: float = 0.1
    max_range: float = 8.0  # obstacle points farther than this (z) are ignored, metres
    unknown: str = "free"  # blocks without depth: "free" or "occupied"
    unknown_depth: float = 3.0  # depth of the virtual obstacle of an unknown block, metres
    w_collision: float = 100.0  # cost of a colliding trajectory
    w_clearance: float = 2.0  # cost of passing close to obstacles
    clearance_scale: float = 0.75  # metres
    w_goal: float = 1.0  # cost of ending away from the goal direction
    w_smooth: float = 0.5  # cost of turning

    def __post_init__(self):
        if self.min_support > self.block * self.block:
            raise ValueError(
                f"CollisionConfig.min_support ({self.min_support}) exceeds the pixels of a "
                f"block ({self.block} x {self.block}): no depth could be supported"
            )


def depth_to_obstacles(
    depth: ArrayLike, K: ArrayLike, cfg: CollisionConfig = CollisionConfig()
) -> tuple[jax.Array, jax.Array]:
    """Obstacle points of a depth map: the nearest valid depth of each pixel block.

    Args:
      depth: float32 (H, W) metres, 0 (or non-finite) where unknown.
      K: float (3, 3) intrinsics of that depth map.
    Returns:
      ``(points, valid)``: float32 (P, 3) camera-frame points with P = (H // b) * (W // b),
      and bool (P,) whether the block gave an obstacle (known depth, or unknown and
      ``cfg.unknown == "occupied"``) within ``max_range``.
    """
    depth = jnp.asarray(depth, jnp.float32)
    K = jnp.asarray(K, jnp.float32)
    if depth.ndim != 2:
        raise ValueError(f"depth must be (H, W), got shape {depth.shape}")
    b = cfg.block
    h, w = depth.shape[0] // b, depth.shape[1] // b
    d = depth[: h * b, : w * b]
    d = jnp.where(jnp.isfinite(d) & (d > 0), d, jnp.inf)
    d = d.reshape(h, b, w, b)
    if cfg.min_support <= 1:
        dmin = d.min(axis=(1, 3))
    else:  # the nearest depth with min_support valid pixels in [d, d (1 + support_rel)]
        ds = jnp.sort(d.transpose(0, 2, 1, 3).reshape(h, w, b * b), axis=-1)
        # Sorted: depth j has min_support pixels in [d_j, d_j (1 + rel)] iff the one
        # min_support - 1 places after it lies there.
        k = cfg.min_support - 1
        ok = (ds[..., k:] <= ds[..., : b * b - k] * (1.0 + cfg.support_rel)) & jnp.isfinite(
            ds[..., k:]
        )
        dmin = jnp.min(jnp.where(ok, ds[..., : b * b - k], jnp.inf), -1)
    known = jnp.isfinite(dmin)
    if cfg.unknown == "occupied":
        z = jnp.where(known, dmin, cfg.unknown_depth)
        valid = jnp.ones_like(known)
    elif cfg.unknown == "free":
        z = jnp.where(known, dmin, 0.0)
        valid = known
    else:
        raise ValueError(
            f"CollisionConfig.unknown must be 'free' or 'occupied', got {cfg.unknown!r}"
        )
    valid = valid & (z <= cfg.max_range)
    vs, us = jnp.meshgrid(
        jnp.arange(h, dtype=jnp.float32) * b + (b - 1) / 2,
        jnp.arange(w, dtype=jnp.float32) * b + (b - 1) / 2,
        indexing="ij",
    )
    x = (us - K[0, 2]) / K[0, 0] * z
    y = (vs - K[1, 2]) / K[1, 1] * z
    pts = jnp.stack([x, y, z], -1).reshape(-1, 3)
    return pts, valid.reshape(-1)


def clearance(paths: ArrayLike, points: ArrayLike, valid: ArrayLike) -> jax.Array:
    """Per-trajectory distance to the nearest valid obstacle point.

    Args:
      paths: float (T, S, 3) body-frame samples.
      points: float (P, 3) obstacle points; valid: bool (P,).
    Returns:
      float32 (T,) metres (``inf`` when no point is valid).
    """
    paths = jnp.asarray(paths, jnp.float32)
    points = jnp.asarray(points, jnp.float32)
    t, s, _ = paths.shape
    q = paths.reshape(-1, 3)
    # Written out per coordinate (no matmul) so that XLA fuses the differences, squares and
    # the min-reduction into one loop: nothing of size (T * S, P) is materialised, and the
    # result is exact (no |q|^2 + |p|^2 - 2 q.p cancellation).
    d2 = sum((q[:, None, k] - points[None, :, k]) ** 2 for k in range(3))
    d2 = jnp.where(jnp.asarray(valid)[None, :], d2, jnp.inf)
    return jnp.sqrt(jnp.maximum(d2.min(-1), 0.0)).reshape(t, s).min(-1)


def collision_labels(
    paths: ArrayLike, points: ArrayLike, valid: ArrayLike, cfg: CollisionConfig = CollisionConfig()
) -> tuple[jax.Array, jax.Array]:
    """``(collides bool (T,), clearance float32 (T,))`` of the paths against the points."""
    c = clearance(paths, points, valid)
    return c < cfg.vehicle_radius + cfg.margin, c


def smoothness(paths: np.ndarray) -> np.ndarray:
    """Mean squared turning angle between consecutive segments, (T, S, 3) -> (T,), rad^2."""
    seg = np.diff(np.asarray(paths, np.float64), axis=1)
    seg /= np.linalg.norm(seg, axis=-1, keepdims=True)
    cos = np.clip(np.sum(seg[:, 1:] * seg[:, :-1], -1), -1.0, 1.0)
    return np.mean(np.arccos(cos) ** 2, -1) * 1e2


@functools.partial(jax.jit, static_argnames=("cfg",))
def evaluate_depth(
    depth: ArrayLike,
    K: ArrayLike,
    paths: ArrayLike,
    goal_c: ArrayLike,
    smooth: ArrayLike,
    extra_cost: ArrayLike | None = None,
    *,
    cfg: CollisionConfig = CollisionConfig(),
) -> dict[str, jax.Array]:
    """Labels and costs of the library against one depth map, and the best trajectory.

    Args:
      depth: float32 (H, W) metres, 0 where unknown.
      K: (3, 3) intrinsics.
      paths: float (T, S, 3) body-frame library (``trajectory_library``).
      goal_c: float (3,) goal direction in the camera frame (need not be unit).
      smooth: float (T,) per-path smoothness (``smoothness(paths)``).
      extra_cost: optional float (T,) added to the cost (e.g. altitude limits).
    Returns:
      dict with ``collides`` bool (T,), ``clearance`` float32 (T,) m, ``cost`` float32 (T,),
      ``best`` int32 (), the index of the lowest cost.
    """
    pts, valid = depth_to_obstacles(depth, K, cfg)
    return evaluate_points(pts, valid, paths, goal_c, smooth, extra_cost, cfg=cfg)


@functools.partial(jax.jit, static_argnames=("cfg",))
def evaluate_points(
    points: ArrayLike,
    valid: ArrayLike,
    paths: ArrayLike,
    goal_c: ArrayLike,
    smooth: ArrayLike,
    extra_cost: ArrayLike | None = None,
    unseen: ArrayLike | None = None,
    *,
    cfg: CollisionConfig = CollisionConfig(),
) -> dict[str, jax.Array]:
    """:func:`evaluate_depth` against camera-frame obstacle points (P, 3) with mask (P,) (the
    planner's memory, :mod:`introspect_jax.planning.memory`), and optionally bool (T, S)
    ``unseen`` path samples, which count as a collision (unknown space occupied)."""
    collides, clear = collision_labels(paths, points, valid, cfg)
    if unseen is not None:
        collides = collides | jnp.any(jnp.asarray(unseen, bool), axis=-1)
    paths = jnp.asarray(paths, jnp.float32)
    end = paths[:, -1]
    g = jnp.asarray(goal_c, jnp.float32)
    g = g / jnp.maximum(jnp.linalg.norm(g), 1e-9)
    cos = (end @ g) / jnp.maximum(jnp.linalg.norm(end, axis=-1), 1e-9)
    cost = (
        cfg.w_collision * collides.astype(jnp.float32)
        + cfg.w_clearance * jnp.exp(-jnp.minimum(clear, 1e6) / cfg.clearance_scale)
        + cfg.w_goal * (1.0 - cos)
        + cfg.w_smooth * jnp.asarray(smooth, jnp.float32)
    )
    if extra_cost is not None:
        cost = cost + jnp.asarray(extra_cost, jnp.float32)
    return {
        "collides": collides,
        "clearance": clear,
        "cost": cost,
        "best": jnp.argmin(cost).astype(jnp.int32),
    }


@functools.partial(jax.jit, static_argnames=("cfg",))
def label_depth(
    depth: ArrayLike, K: ArrayLike, paths: ArrayLike, *, cfg: CollisionConfig = CollisionConfig()
) -> jax.Array:
    """Collision labels bool (T,) of the library against one depth map (H, W)."""
    pts, valid = depth_to_obstacles(depth, K, cfg)
    return collision_labels(paths, pts, valid, cfg)[0]


@functools.partial(jax.jit, static_argnames=("cfg",))
def label_depth_batch(
    depths: ArrayLike, K: ArrayLike, paths: ArrayLike, *, cfg: CollisionConfig = CollisionConfig()
) -> jax.Array:
    """Collision labels bool (N, T) for a batch of depth maps (N, H, W) with one ``K``."""
    return jax.vmap(lambda d: label_depth(d, K, paths, cfg=cfg))(depths)


@functools.partial(jax.jit, static_argnames=("cfg",))
def label_points(
    points: ArrayLike,
    valid: ArrayLike,
    paths: ArrayLike,
    *,
    cfg: CollisionConfig = CollisionConfig(),
) -> jax.Array:
    """Collision labels bool (T,) against a camera-frame point cloud (P, 3) with mask (P,).

    Use this for the VO's local map (``introspect_jax.vo`` point cloud); points beyond
    ``cfg.max_range`` are ignored.
    """
    points = jnp.asarray(points, jnp.float32)
    valid = jnp.asarray(valid, bool) & (points[:, 2] > 0) & (points[:, 2] <= cfg.max_range)
    return collision_labels(paths, points, valid, cfg)[0]
