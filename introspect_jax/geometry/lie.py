"""SO(3) and SE(3) Lie groups, taken from jaxlie, plus 4x4-matrix helpers used by the VO.

The groups themselves are jaxlie's pytree dataclasses (``jaxlie.SO3``, ``jaxlie.SE3``):

* ``SO3`` is parameterised by a unit quaternion ``wxyz`` (4,); its tangent is the rotation
  vector ``(wx, wy, wz)`` in radians.
* ``SE3`` is parameterised by ``wxyz_xyz`` (7,); its tangent is the twist
  ``(vx, vy, vz, wx, wy, wz)`` (translation part first), the order used everywhere in this
  project (shared/DESIGN.md).

jaxlie's ``exp``/``log`` use Taylor branches behind the "safe where" shim, so values and
gradients are finite at theta = 0 and theta = pi (tests/test_geometry.py checks both in float64).
We use jaxlie rather than our own groups: it is well kept, fast under ``jit``/``vmap`` and passes
the same tests we would write for ours.

The VO keeps poses as plain float32 (4, 4) matrices ``T_a_b`` (maps points of frame b into
frame a), because they are what users print, store (TUM files) and pass between modules; the
helpers below convert at the boundary. Matmuls use ``precision="highest"`` (TF32 off on GPUs).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike
from jaxlie import SE3, SO3

__all__ = [
    "SE3",
    "SO3",
    "adjoint",
    "apply",
    "compose",
    "exp",
    "hat",
    "inverse",
    "log",
    "rotation_angle",
]

_HI = jax.lax.Precision.HIGHEST


def _check_T(T: jax.Array, name: str) -> None:
    if T.shape[-2:] != (4, 4):
        raise ValueError(f"{name}: expected a (..., 4, 4) pose matrix, got shape {T.shape}")


def hat(w: ArrayLike) -> jax.Array:
    """Skew-symmetric matrix of a 3-vector: ``hat(w) @ p == cross(w, p)``.

    Args:
      w: (..., 3) vector.

    Returns:
      (..., 3, 3) matrix, same dtype as ``w``.
    """
    w = jnp.asarray(w)
    z = jnp.zeros_like(w[..., 0])
    return jnp.stack(
        [
            jnp.stack([z, -w[..., 2], w[..., 1]], -1),
            jnp.stack([w[..., 2], z, -w[..., 0]], -1),
            jnp.stack([-w[..., 1], w[..., 0], z], -1),
        ],
        -2,
    )


def _batched(fn, x: jax.Array, event_ndim: int) -> jax.Array:
    """Applies a single-example function over the leading batch dims of ``x`` with ``vmap``
    (jaxlie's batched code relies on implicit rank promotion, which this project forbids)."""
    batch = x.shape[: x.ndim - event_ndim]
    flat = x.reshape((-1,) + x.shape[x.ndim - event_ndim :])
    out = jax.vmap(fn)(flat)
    return out.reshape(batch + out.shape[1:])


def exp(twist: ArrayLike) -> jax.Array:
    """SE(3) exponential of a twist, as a matrix.

    Args:
      twist: (..., 6) ``(vx, vy, vz, wx, wy, wz)``; translation in metres, rotation in radians.

    Returns:
      (..., 4, 4) homogeneous transform, same dtype as ``twist``.
    """
    twist = jnp.asarray(twist)
    if twist.shape[-1:] != (6,):
        raise ValueError(f"twist: expected (..., 6), got shape {twist.shape}")
    return _batched(lambda x: SE3.exp(x).as_matrix(), twist, 1)


def log(T: ArrayLike) -> jax.Array:
    """SE(3) logarithm of a pose matrix.

    Args:
      T: (..., 4, 4) homogeneous transform with a proper rotation.

    Returns:
      (..., 6) twist ``(vx, vy, vz, wx, wy, wz)``.
    """
    T = jnp.asarray(T)
    _check_T(T, "T")
    return _batched(lambda m: SE3.from_matrix(m).log(), T, 2)


def compose(T_a_b: ArrayLike, T_b_c: ArrayLike) -> jax.Array:
    """``T_a_c = T_a_b @ T_b_c`` for (..., 4, 4) pose matrices (highest matmul precision)."""
    T_a_b, T_b_c = jnp.asarray(T_a_b), jnp.asarray(T_b_c)
    _check_T(T_a_b, "T_a_b")
    _check_T(T_b_c, "T_b_c")
    return jnp.matmul(T_a_b, T_b_c, precision=_HI)


def inverse(T_a_b: ArrayLike) -> jax.Array:
    """``T_b_a`` from ``T_a_b`` (..., 4, 4), using ``R^T`` rather than a general inverse."""
    T_a_b = jnp.asarray(T_a_b)
    _check_T(T_a_b, "T_a_b")
    R = T_a_b[..., :3, :3]
    t = T_a_b[..., :3, 3]
    Rt = jnp.swapaxes(R, -1, -2)
    ti = -jnp.einsum("...ij,...j->...i", Rt, t, precision=_HI)
    top = jnp.concatenate([Rt, ti[..., None]], -1)
    bottom = jnp.broadcast_to(jnp.array([0, 0, 0, 1], T_a_b.dtype), top.shape[:-2] + (1, 4))
    return jnp.concatenate([top, bottom], -2)


def apply(T_a_b: ArrayLike, p_b: ArrayLike) -> jax.Array:
    """Maps points: ``p_a = R p_b + t``.

    Args:
      T_a_b: (4, 4) pose (or (..., 4, 4) broadcasting against the points' batch dims).
      p_b: (..., 3) points in frame b, metres.

    Returns:
      (..., 3) points in frame a, metres.
    """
    T_a_b, p_b = jnp.asarray(T_a_b), jnp.asarray(p_b)
    _check_T(T_a_b, "T_a_b")
    if p_b.shape[-1:] != (3,):
        raise ValueError(f"p_b: expected (..., 3) points, got shape {p_b.shape}")
    R = T_a_b[..., :3, :3]
    t = T_a_b[..., :3, 3]
    out = jnp.einsum("...ij,...j->...i", R, p_b, precision=_HI)
    t = t.reshape((1,) * max(out.ndim - t.ndim, 0) + t.shape)
    return out + t


def adjoint(T_a_b: ArrayLike) -> jax.Array:
    """Adjoint of SE(3): ``log(T exp(xi) T^-1) = Ad(T) xi`` for twists ``(v, w)``.

    Args:
      T_a_b: (..., 4, 4).

    Returns:
      (..., 6, 6) ``[[R, hat(t) R], [0, R]]``.
    """
    T_a_b = jnp.asarray(T_a_b)
    _check_T(T_a_b, "T_a_b")
    R = T_a_b[..., :3, :3]
    t = T_a_b[..., :3, 3]
    tR = jnp.matmul(hat(t), R, precision=_HI)
    top = jnp.concatenate([R, tR], -1)
    bottom = jnp.concatenate([jnp.zeros_like(R), R], -1)
    return jnp.concatenate([top, bottom], -2)


def rotation_angle(T: ArrayLike) -> jax.Array:
    """Rotation angle in radians of (..., 4, 4) poses or (..., 3, 3) rotations, in [0, pi].

    Computed as the norm of jaxlie's ``SO3.log`` with a safe norm, so gradients stay finite at
    0 and pi (``arccos((tr R - 1) / 2)`` has an infinite slope at both).
    """
    T = jnp.asarray(T)
    R = T[..., :3, :3]
    w = _batched(lambda m: SO3.from_matrix(m).log(), R, 2)
    n2 = jnp.sum(w * w, -1)
    pos = n2 > 0
    # Safe norm: the gradient at theta = 0 is 0 instead of NaN.
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, n2, 1.0)), 0.0)
