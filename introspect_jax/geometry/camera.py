"""Pinhole camera: projection, back-projection and intrinsics of image pyramids.

Conventions (shared/DESIGN.md): camera frame x right, y down, z forward (OpenCV); ``K`` is the
3x3 pinhole matrix ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` in pixels; pixel ``(u, v)`` has
its centre at integer coordinates, ``u`` the column and ``v`` the row (OpenCV's ``remap``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

__all__ = ["pixel_grid", "project", "scale_intrinsics", "unproject"]


def _check_K(K: jax.Array) -> None:
    if K.shape[-2:] != (3, 3):
        raise ValueError(f"K: expected (3, 3) intrinsics, got shape {K.shape}")


def project(
    K: ArrayLike, p_c: ArrayLike, *, min_depth: float = 1e-6
) -> tuple[jax.Array, jax.Array]:
    """Projects camera-frame points to pixels.

    Args:
      K: (3, 3) intrinsics, pixels.
      p_c: (..., 3) points in the camera frame, metres.
      min_depth: points with ``z <= min_depth`` are behind the camera; their pixel is computed
        with ``z`` clamped (finite, never NaN) and flagged invalid.

    Returns:
      uv: (..., 2) pixel coordinates ``(u, v)``.
      in_front: (...,) bool, ``z > min_depth``.
    """
    K, p_c = jnp.asarray(K), jnp.asarray(p_c)
    _check_K(K)
    if p_c.shape[-1:] != (3,):
        raise ValueError(f"p_c: expected (..., 3) points, got shape {p_c.shape}")
    z = p_c[..., 2]
    in_front = z > min_depth
    zs = jnp.where(in_front, z, 1.0)
    u = K[0, 0] * p_c[..., 0] / zs + K[0, 1] * p_c[..., 1] / zs + K[0, 2]
    v = K[1, 1] * p_c[..., 1] / zs + K[1, 2]
    return jnp.stack([u, v], -1), in_front


def unproject(K: ArrayLike, uv: ArrayLike, depth: ArrayLike) -> jax.Array:
    """Back-projects pixels with a depth (z, metres) to camera-frame points.

    Args:
      K: (3, 3) intrinsics.
      uv: (..., 2) pixel coordinates.
      depth: (...,) z coordinate in metres (not the ray length).

    Returns:
      (..., 3) points in the camera frame, metres.
    """
    K, uv, depth = jnp.asarray(K), jnp.asarray(uv), jnp.asarray(depth)
    _check_K(K)
    if uv.shape[-1:] != (2,):
        raise ValueError(f"uv: expected (..., 2) pixels, got shape {uv.shape}")
    y = (uv[..., 1] - K[1, 2]) / K[1, 1]
    x = (uv[..., 0] - K[0, 2] - K[0, 1] * y) / K[0, 0]
    return jnp.stack([x * depth, y * depth, depth], -1)


def pixel_grid(height: int, width: int, dtype=jnp.float32) -> jax.Array:
    """(H, W, 2) pixel coordinates ``(u, v)`` of an image, ``grid[v, u] == (u, v)``."""
    u = jnp.arange(width, dtype=dtype)
    v = jnp.arange(height, dtype=dtype)
    uu, vv = jnp.meshgrid(u, v, indexing="xy")
    return jnp.stack([uu, vv], -1)


def scale_intrinsics(K: ArrayLike, level: int) -> jax.Array:
    """Intrinsics of pyramid level ``level`` made by repeated 2x2 block averaging.

    A coarse pixel ``i`` covers fine pixels ``2i`` and ``2i + 1``, so its centre lies at fine
    coordinate ``2i + 0.5``: ``f' = f / 2`` and ``c' = (c - 0.5) / 2`` per level.

    Args:
      K: (3, 3) intrinsics of level 0, pixels.
      level: pyramid level, 0 = full resolution.

    Returns:
      (3, 3) intrinsics of that level.
    """
    K = jnp.asarray(K)
    _check_K(K)
    if level < 0:
        raise ValueError(f"level must be >= 0, got {level}")
    s = 0.5**level
    offset = 0.5 * (1.0 - s)  # c' = s * c - (1 - s) / 2 after `level` halvings
    scale = jnp.array([[s, s, s], [0.0, s, s], [0.0, 0.0, 1.0]], K.dtype)
    shift = jnp.array([[0.0, 0.0, -offset], [0.0, 0.0, -offset], [0.0, 0.0, 0.0]], K.dtype)
    return K * scale + shift
