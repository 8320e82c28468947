"""Introspection targets: how well the perception served the task on each frame (paper §IV-D).

* :func:`trajectory_agreement` is the paper's y_i: the fraction of the library's trajectories
  whose collision label from the perception's map equals the label from stereo depth (1 =
  perfect, the planner would decide as with ground truth).
* :func:`missed_obstacles` is the safety side of the same labels: the share of the
  trajectories the perception calls free that the ground truth says collide.
* :func:`idepth_error` is the continuous alternative the error-vs-failure-rate evaluation uses:
  the mean absolute inverse-depth error against stereo depth on the pixels the perception
  estimated (1/m).
* :func:`failure` is the 0-1 failure: 1 where a per-frame score crosses a threshold.

The failure *score* the introspection model learns to predict is ``1 - y`` (higher = more
likely to fail), see ``introspect_jax.introspection``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

from introspect_jax.geometry.depth import safe_inverse


def trajectory_agreement(labels_perception: ArrayLike, labels_stereo: ArrayLike) -> jax.Array:
    """y_i: fraction of trajectories with the same collision label, (..., T) x (..., T) -> (...)."""
    a = jnp.asarray(labels_perception, bool)
    b = jnp.asarray(labels_stereo, bool)
    if a.shape != b.shape:
        raise ValueError(f"label shapes differ: {a.shape} vs {b.shape}")
    return jnp.mean((a == b).astype(jnp.float32), axis=-1)


def missed_obstacles(labels_perception: ArrayLike, labels_truth: ArrayLike) -> jax.Array:
    """Share of the trajectories labelled free by the perception that collide by the ground
    truth, (..., T) x (..., T) -> float32 (...) in [0, 1]; 0 where the perception calls none
    free (it would stop: no obstacle missed)."""
    a = jnp.asarray(labels_perception, bool)
    b = jnp.asarray(labels_truth, bool)
    if a.shape != b.shape:
        raise ValueError(f"label shapes differ: {a.shape} vs {b.shape}")
    free = ~a
    missed = jnp.sum((free & b).astype(jnp.float32), -1)
    return missed / jnp.maximum(jnp.sum(free.astype(jnp.float32), -1), 1.0)


def idepth_error(
    idepth_est: ArrayLike, depth_stereo: ArrayLike, *, min_pixels: int = 1
) -> tuple[jax.Array, jax.Array]:
    """Mean |1/d_est - 1/d_stereo| on pixels with both an estimate and stereo depth.

    Args:
      idepth_est: float (..., H, W) estimated inverse depth, 1/m, 0 where not estimated.
      depth_stereo: float (..., H, W) stereo depth, metres, 0 where invalid.
      min_pixels: frames with fewer common pixels get ``nan``.
    Returns:
      ``(error, count)``: float32 (...) in 1/m (``nan`` for too few pixels), int32 (...) pixels.
    """
    est = jnp.asarray(idepth_est, jnp.float32)
    ds = jnp.asarray(depth_stereo, jnp.float32)
    ok = (est > 0) & jnp.isfinite(est) & (ds > 0) & jnp.isfinite(ds)
    ref = safe_inverse(ds, ok)
    err = jnp.where(ok, jnp.abs(est - ref), 0.0)
    n = ok.sum(axis=(-2, -1))
    mean = err.sum(axis=(-2, -1)) / jnp.maximum(n, 1)
    return jnp.where(n >= min_pixels, mean, jnp.nan), n.astype(jnp.int32)


def failure(score: ArrayLike, threshold: float, *, higher_is_worse: bool = True) -> jax.Array:
    """The 0-1 failure: int32 (...) 1 where ``score > threshold`` (or ``<`` if not worse)."""
    s = jnp.asarray(score)
    f = s > threshold if higher_is_worse else s < threshold
    return f.astype(jnp.int32)
