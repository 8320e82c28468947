"""Procedural 2-D value noise in JAX: the renderer's surface textures.

Contract: pure, stateless functions of float32 / int32 arrays of one shape (no PRNG keys: the
pattern is a fixed integer hash of the lattice cell and a ``salt``, so a surface point always
gets the same texture, bit for bit). Coordinates are *lattice* coordinates (one cell per unit);
:func:`fbm` also takes the first octave's cell size and the pixel footprint on the surface in
metres, to fade out octaves that would alias. Values are float32 in [0, 1]. Periodicity in ``u``
(an integer number of cells) lets textures wrap around trunks and crowns without a seam; the
surface parametrisations themselves live in :mod:`introspect_jax.world.shading`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def _hash(ix: jax.Array, iy: jax.Array, salt: jax.Array) -> jax.Array:
    """Integer lattice hash -> float32 in [0, 1); int32 inputs of one shape."""
    u32 = lambda x: jax.lax.bitcast_convert_type(x.astype(jnp.int32), jnp.uint32)
    h = u32(ix) * jnp.uint32(0x27D4EB2D) ^ u32(iy) * jnp.uint32(0x165667B1)
    h = h ^ u32(salt) * jnp.uint32(0x9E3779B9)
    h = h ^ (h >> 15)
    h = h * jnp.uint32(0x2C1B3C6D)
    h = h ^ (h >> 12)
    h = h * jnp.uint32(0x297A2D39)
    h = h ^ (h >> 15)
    return (h >> 8).astype(jnp.float32) * jnp.float32(1.0 / (1 << 24))


def value_noise(u: jax.Array, v: jax.Array, period: jax.Array, salt: jax.Array) -> jax.Array:
    """2-D value noise in [0, 1] with C1 interpolation, periodic in ``u`` with ``period`` cells.

    Args:
      u, v: float32 (...) lattice coordinates (one cell per unit).
      period: int32 (...) period of the lattice in u (a huge value for non-periodic use).
      salt: int32 (...) decorrelates surfaces.
    """
    fu, fv = jnp.floor(u), jnp.floor(v)
    tu, tv = u - fu, v - fv
    per = period.astype(jnp.float32)
    fu0 = fu - per * jnp.floor(fu / per)  # float modulo: far cheaper than int32 division
    fu1 = jnp.where(fu0 + 1.0 >= per, 0.0, fu0 + 1.0)
    iu0, iu1, iv = fu0.astype(jnp.int32), fu1.astype(jnp.int32), fv.astype(jnp.int32)
    su, sv = tu * tu * (3.0 - 2.0 * tu), tv * tv * (3.0 - 2.0 * tv)
    a = _hash(iu0, iv, salt) * (1.0 - su) + _hash(iu1, iv, salt) * su
    b = _hash(iu0, iv + 1, salt) * (1.0 - su) + _hash(iu1, iv + 1, salt) * su
    return a * (1.0 - sv) + b * sv


def fbm(u, v, period, salt, cell_m, footprint_m, octaves: int) -> jax.Array:
    """Sum of ``octaves`` value-noise octaves (halving cells, amplitude x 0.62), in [0, 1].

    Octaves whose cell (``cell_m / 2**o`` metres) is below two pixel footprints fade to their
    mean, so distant texture does not alias.

    Args:
      u, v: float32 (...) coordinates in cells of the first octave.
      period: int32 (...) u period of the first octave in cells.
      salt: int32 (...).
      cell_m: float32 (...) size of a first-octave cell in metres.
      footprint_m: float32 (...) size of a pixel on the surface, metres.
      octaves: number of octaves (static).
    """
    total = jnp.zeros_like(u)
    norm = 0.0
    for o in range(octaves):
        scale = float(2**o)
        amp = 0.62**o
        cell = cell_m / scale
        fade = jnp.clip(cell / footprint_m - 2.0, 0.0, 1.0)
        n = value_noise(u * scale, v * scale, period * (2**o), salt + 7919 * o)
        total = total + amp * (0.5 + fade * (n - 0.5))
        norm += amp
    return total / norm
