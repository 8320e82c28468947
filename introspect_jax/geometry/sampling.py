"""Bilinear image sampling with validity masks, and 2x2 image pyramids.

Images are float32 (H, W) or (H, W, C); pixel ``(u, v)`` has its centre at integer
coordinates (``u`` column, ``v`` row), like OpenCV's ``remap`` with ``INTER_LINEAR``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

__all__ = ["bilinear_sample", "downsample2"]


def bilinear_sample(
    image: ArrayLike, uv: ArrayLike, *, border: float = 0.0
) -> tuple[jax.Array, jax.Array]:
    """Samples ``image`` at sub-pixel positions.

    Args:
      image: (H, W) or (H, W, C) float image.
      uv: (..., 2) pixel coordinates ``(u, v)``.
      border: margin in pixels: a sample is valid when ``border <= u <= W - 1 - border`` and
        likewise for ``v`` (and ``uv`` is finite).

    Returns:
      values: (...,) or (..., C) interpolated values (0 where invalid, never NaN).
      valid: (...,) bool mask.
    """
    image, uv = jnp.asarray(image), jnp.asarray(uv)
    if image.ndim not in (2, 3):
        raise ValueError(f"image: expected (H, W) or (H, W, C), got shape {image.shape}")
    if uv.shape[-1:] != (2,):
        raise ValueError(f"uv: expected (..., 2) pixels, got shape {uv.shape}")
    H, W = image.shape[:2]
    u, v = uv[..., 0], uv[..., 1]
    valid = (
        jnp.isfinite(u)
        & jnp.isfinite(v)
        & (u >= border)
        & (u <= W - 1 - border)
        & (v >= border)
        & (v <= H - 1 - border)
    )
    u = jnp.where(valid, u, 0.0)
    v = jnp.where(valid, v, 0.0)
    u0 = jnp.clip(jnp.floor(u), 0, max(W - 2, 0))
    v0 = jnp.clip(jnp.floor(v), 0, max(H - 2, 0))
    fu = u - u0
    fv = v - v0
    i0 = v0.astype(jnp.int32)
    j0 = u0.astype(jnp.int32)
    i1 = jnp.minimum(i0 + 1, H - 1)
    j1 = jnp.minimum(j0 + 1, W - 1)
    flat = image.reshape((H * W,) + image.shape[2:])

    def g(i, j):
        return flat[i * W + j]

    if image.ndim == 3:
        fu = fu[..., None]
        fv = fv[..., None]
    top = g(i0, j0) * (1.0 - fu) + g(i0, j1) * fu
    bot = g(i1, j0) * (1.0 - fu) + g(i1, j1) * fu
    out = top * (1.0 - fv) + bot * fv
    mask = valid[..., None] if image.ndim == 3 else valid
    return jnp.where(mask, out, 0.0), valid


def downsample2(image: ArrayLike) -> jax.Array:
    """Halves an image by 2x2 block averaging (the pyramid of :func:`scale_intrinsics`).

    Args:
      image: (H, W) or (H, W, C) with even H and W.

    Returns:
      (H / 2, W / 2) or (H / 2, W / 2, C), same dtype.
    """
    image = jnp.asarray(image)
    H, W = image.shape[:2]
    if H % 2 or W % 2:
        raise ValueError(f"downsample2: image size must be even, got {H}x{W}")
    x = image.reshape((H // 2, 2, W // 2, 2) + image.shape[2:])
    return x.mean(axis=(1, 3))
