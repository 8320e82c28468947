"""Depth and inverse depth: one safe reciprocal for both directions, NumPy or JAX.

Depth is in metres and inverse depth in 1/m, with 0 wherever a value is unknown (shared
DESIGN.md). :func:`safe_inverse` maps one to the other: ``1 / x`` where ``x`` is finite and
positive (or where ``valid`` says), 0 elsewhere, without a division by zero anywhere, so its
gradient is finite too.
"""

from __future__ import annotations


def safe_inverse(x, valid=None):
    """``1 / x`` where valid, else 0: depth (m) <-> inverse depth (1/m).

    Args:
      x: float array (...), NumPy or JAX (traceable).
      valid: bool (...), where to invert; default ``isfinite(x) & (x > 0)``.
    Returns:
      An array like ``x`` (NumPy in, NumPy out; JAX in, JAX out).
    """
    import jax

    if isinstance(x, jax.Array) or isinstance(valid, jax.Array):
        import jax.numpy as xp
    else:
        import numpy as xp
    if valid is None:
        valid = xp.isfinite(x) & (x > 0)
    return xp.where(valid, 1.0 / xp.where(valid, x, 1.0), 0.0)
