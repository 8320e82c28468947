"""Closed-form ray-primitive intersection for the forest renderer, in JAX.

Frame: world axes (z up, ground plane z = 0, metres), translated so that the ray origin (the
camera centre ``o``) is 0: primitive positions are passed camera-relative (``world - o``). Rays
are ``t d`` with ``d`` (P, 3) world-frame directions, not normalised; with the renderer's
``d = R_w_c K^-1 (u, v, 1)`` (unit OpenCV camera z) the ray parameter ``t`` is the hit's camera
z-depth in metres. A miss is ``inf`` (float32).

Primitives: capped cylinders (trunks: foot ``b`` buried in the ground, unit axis ``a``, radius,
height; side and top cap tested) and axis-aligned ellipsoids (crowns, bushes: centre and
semi-axes). :func:`_nearest` finds the nearest of K candidates one at a time (``lax.scan``, no
(P, K) arrays); :func:`_shadow_transmittance` gives the fraction in [0, 1] of light reaching
points along a unit direction ``s`` (the sun): 0 behind a trunk, ``exp(-k * chord)`` through a
crown.

Module constants are NumPy / Python (no JAX work at import: ``jax.distributed`` comes first).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

_HI = jax.lax.Precision.HIGHEST
_INF = np.float32(np.inf)  # NumPy: no JAX work at import (jax.distributed comes first)


def _dot(a, b):
    """``a @ b`` for a (P, 3) and b (3, K) written as three exact float32 multiply-adds.

    With an inner dimension of 3 a BLAS call only adds memory traffic; the elementwise form
    fuses with the surrounding intersection arithmetic (and is exact, like ``HIGHEST``).
    """
    if a.shape[-1] != 3 or b.shape[0] != 3:
        return jnp.matmul(a, b, precision=_HI)
    return a[:, 0:1] * b[0:1, :] + a[:, 1:2] * b[1:2, :] + a[:, 2:3] * b[2:3, :]


def _ellipsoid_hits(d, c_rel, axes):
    """Near-root ray parameters of rays ``t d`` (origin 0) with K ellipsoids; (P, K), inf = miss."""
    inv2 = 1.0 / (axes * axes)  # (K, 3)
    a = _dot(d * d, inv2.T)  # (P, K)
    b = -_dot(d, (c_rel * inv2).T)  # d . o' / e with o' = -c/e
    c = jnp.sum(c_rel * c_rel * inv2, axis=-1) - 1.0  # (K,)
    disc = b * b - a * c[None, :]
    ok = (disc > 0.0) & (b < 0.0) & (c[None, :] > 0.0)
    t = c[None, :] / (-b + jnp.sqrt(jnp.maximum(disc, 0.0)))
    return jnp.where(ok, t, _INF)


def _cylinder_hits(d, b_rel, axis, radius, height):
    """Ray parameters of rays ``t d`` (origin 0) with K capped cylinders; (P, K), inf = miss.

    The cylinder is ``{b + s a + r n : 0 <= s <= h, |n| <= 1, n . a = 0}``; its foot is buried in
    the ground, so only the side and the top cap are tested.
    """
    w = -b_rel  # ray origin relative to the cylinder foot, (K, 3)
    dd = _dot(d, axis.T)  # (P, K)
    wa = jnp.sum(w * axis, -1)[None, :]  # (1, K)
    dw = _dot(d, w.T)  # (P, K)
    dn2 = jnp.sum(d * d, -1, keepdims=True)  # (P, 1)
    ww = jnp.sum(w * w, -1)[None, :]
    r2 = (radius * radius)[None, :]
    h = height[None, :]
    a = dn2 - dd * dd
    b = dw - dd * wa
    c = ww - wa * wa - r2
    disc = b * b - a * c
    side_ok = (disc > 0.0) & (b < 0.0) & (c > 0.0)
    t_side = c / (-b + jnp.sqrt(jnp.maximum(disc, 0.0)))
    s = wa + t_side * dd
    side_ok = side_ok & (s >= 0.0) & (s <= h)
    # Top cap: the plane s = h, within the radius.
    safe_dd = jnp.where(jnp.abs(dd) > 1e-12, dd, 1e-12)
    t_cap = (h - wa) / safe_dd
    mm = ww - 2.0 * h * wa + h * h  # |w - h a|^2
    q2 = mm + 2.0 * t_cap * (dw - h * dd) + t_cap * t_cap * dn2
    cap_ok = (t_cap > 0.0) & (q2 < r2) & (wa > h)  # seen from above the cap only
    return jnp.minimum(jnp.where(side_ok, t_side, _INF), jnp.where(cap_ok, t_cap, _INF))


def _nearest(hit_fn, params, alive, n_pix: int):
    """Nearest hit over K candidates, one candidate at a time (``lax.scan`` with a running
    minimum: no (P, K) arrays). ``hit_fn(*params_k[None])`` gives (P, 1) ray parameters.

    Returns (t float32 (P,), inf = miss; index int32 (P,) of the candidate hit)."""

    def body(carry, x):
        tmin, imin = carry
        k, prm, ok = x
        t = jnp.where(ok, hit_fn(*[q[None] for q in prm])[:, 0], _INF)
        better = t < tmin
        return (jnp.where(better, t, tmin), jnp.where(better, k, imin)), None

    init = (jnp.full((n_pix,), _INF), jnp.zeros((n_pix,), jnp.int32))
    k = jnp.arange(alive.shape[0], dtype=jnp.int32)
    (tmin, imin), _ = jax.lax.scan(body, init, (k, params, alive))
    return tmin, imin


def _shadow_transmittance(p, s, scene_sel, cfg):
    """Sunlight reaching points p (P, 3) along unit s past K casters, one caster at a time.

    ``cfg``: the :class:`~introspect_jax.world.render.RenderConfig` (its ``crown_extinction``)."""

    def body(vis, x):
        prm = [q[None] for q in x]
        return vis * _shadow_one(p, s, prm, cfg)[:, 0], None

    vis, _ = jax.lax.scan(body, jnp.ones(p.shape[:1], jnp.float32), scene_sel)
    return vis


def _shadow_one(p, s, scene_sel, cfg):
    """Transmittance (P, K) of sunlight from points p (P, 3) (camera-relative) along unit s
    past K casters: a trunk blocks it, a crown dims it by its chord length (``cfg``: the
    :class:`~introspect_jax.world.render.RenderConfig`)."""
    b, a, r, h, c, e, alive = scene_sel
    # Trunks (hard): any hit of the segment ray p + t s, t > 0.
    dd = jnp.sum(a * s[None, :], -1)[None, :]  # (1, K)
    pa = _dot(p, a.T)  # (P, K)
    wa = pa - jnp.sum(b * a, -1)[None, :]
    ws = jnp.sum(p * s[None, :], -1, keepdims=True) - jnp.sum(b * s[None, :], -1)[None, :]
    ww = jnp.sum(p * p, -1, keepdims=True) - 2.0 * _dot(p, b.T) + jnp.sum(b * b, -1)[None, :]
    aa = 1.0 - dd * dd
    bb = ws - dd * wa
    cc = ww - wa * wa - (r * r)[None, :]
    disc = bb * bb - aa * cc
    t = cc / (-bb + jnp.sqrt(jnp.maximum(disc, 0.0)))
    sh = wa + t * dd
    hit = (disc > 0.0) & (bb < 0.0) & (cc > 0.0) & (sh >= 0.0) & (sh <= h[None, :])
    hit = hit & alive[None, :]
    # Crowns (soft): transmittance exp(-k * length of the sun ray inside the ellipsoid).
    inv2 = 1.0 / (e * e)
    ae = jnp.sum(s[None, :] * s[None, :] * inv2, -1)[None, :]  # (1, K)
    be = _dot(p, (s[None, :] * inv2).T) - jnp.sum(s[None, :] * c * inv2, -1)[None, :]
    ce = _dot(p * p, inv2.T) - 2.0 * _dot(p, (c * inv2).T) + jnp.sum(c * c * inv2, -1)[None, :]
    ce = ce - 1.0
    disc = be * be - ae * ce
    sq = jnp.sqrt(jnp.maximum(disc, 0.0))
    t1, t2 = (-be - sq) / ae, (-be + sq) / ae
    chord = jnp.where(
        (disc > 0.0) & alive[None, :], jnp.maximum(t2 - jnp.maximum(t1, 0.0), 0.0), 0.0
    )
    return jnp.where(hit, 0.0, jnp.exp(-cfg.crown_extinction * chord))


def _orthonormal(a):
    """Two unit vectors (K, 3) perpendicular to unit a (K, 3), a near +z."""
    y = jnp.broadcast_to(jnp.array([0.0, 1.0, 0.0], jnp.float32), a.shape)
    e1 = jnp.cross(y, a)
    e1 = e1 / jnp.linalg.norm(e1, axis=-1, keepdims=True)
    return e1, jnp.cross(a, e1)
