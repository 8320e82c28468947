"""Analytic ray casting of the forest in JAX: radiance, exact z-depth, surface class and instance.

Geometry: the ground plane ``z = 0``, trunks as capped cylinders (foot on the ground, leaning
axis, flat top), crowns and bushes as axis-aligned ellipsoids. The image is cut into vertical
strips; every pixel's ray is intersected in closed form with the ground and with its strip's
``max_trees`` trees and ``max_bushes`` bushes: the nearest ones whose angular extent overlaps the
strip (a fixed-size ``lax.top_k`` selection, so the cost does not grow with the forest's size),
one candidate at a time with a running minimum (``lax.scan``); the nearest hit wins. Shadows are
cast by the strip's ``max_shadow_trees`` nearest trees whose shadow crosses it.

Conventions: pixel ``(u, v)`` (column, row) has its centre at integer coordinates (OpenCV); the
ray through it is ``R_w_c K^-1 (u, v, 1)``, so the ray parameter of a hit *is* its camera z-depth.
Depth is float32 metres, 0 for sky. Radiance is linear (HDR, float32 >= 0, the sun disk far above
1); :func:`introspect_jax.world.effects.to_display` turns it into an image in [0, 1].

Surface classes: :data:`SKY` 0, :data:`GROUND` 1, :data:`TRUNK` 2, :data:`CROWN` 3, :data:`BUSH` 4.
Instance: tree index (trunk, crown) or bush index (bush) into the :class:`Forest`; -1 otherwise.

Textures are multi-octave value noise in surface coordinates (ground in world (x, y), bark in
(arc length around the trunk, height along it), leaves in (azimuth, height) on the ellipsoid),
periodic around trunks and crowns (no seam), with octaves faded out below two pixels per cell
(no aliasing shimmer at a distance). Light: a sun (Lambertian, shadows cast by trunks and, soft,
by crowns), a hemispheric sky term dimmed under crowns, a sky gradient with a sun disk and
glow, and distance haze.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from introspect_jax.configs import Config
from introspect_jax.world.forest import Forest, ForestConfig

SKY, GROUND, TRUNK, CROWN, BUSH = 0, 1, 2, 3, 4
SURFACE_NAMES = ("sky", "ground", "trunk", "crown", "bush")
_HI = jax.lax.Precision.HIGHEST
_INF = np.float32(np.inf)  # NumPy: no JAX work at import (jax.distributed comes first)


@dataclasses.dataclass(frozen=True)
class RenderConfig(Config):
    """Renderer and camera-rig parameters."""

    # Trees (trunk + crown) intersected per image strip: the nearest of those seen through the
    # strip (or whose shadow is), by horizontal distance.
    max_trees: int = 16
    # Bushes intersected per image strip.
    max_bushes: int = 6
    # Target width of the image strips that select their own trees, pixels.
    strip_px: int = 40
    # Cast shadows of trunks (hard) and crowns (soft, by chord length through the crown).
    shadows: bool = True
    # Shadow casters per strip: the nearest trees whose shadow crosses the strip.
    max_shadow_trees: int = 8
    # Octaves of the detail noise (the patch noise uses 3).
    octaves: int = 4
    # Horizontal field of view used by :func:`intrinsics`, degrees.
    hfov_deg: float = 66.0
    # Stereo baseline (right camera at +x of the left one), metres (Bumblebee: 12 cm).
    baseline_m: float = 0.12
    # Angular radius of the sun disk, degrees.
    sun_disk_deg: float = 1.5
    # Extinction of sunlight inside crowns, 1/m (transmittance exp(-k * chord)).
    crown_extinction: float = 0.9

    def __post_init__(self):
        if self.max_trees < 1 or self.max_bushes < 1:
            raise ValueError("RenderConfig: max_trees and max_bushes must be >= 1")
        if not 1.0 < self.hfov_deg < 179.0:
            raise ValueError(f"RenderConfig.hfov_deg must be in (1, 179), got {self.hfov_deg}")


def intrinsics(image_size: tuple[int, int], hfov_deg: float) -> np.ndarray:
    """Pinhole ``K`` float64 (3, 3) for ``image_size`` (width, height) and a horizontal FOV.

    Square pixels; principal point at the image centre ``((W - 1) / 2, (H - 1) / 2)``.
    """
    w, h = int(image_size[0]), int(image_size[1])
    f = 0.5 * w / np.tan(0.5 * np.deg2rad(hfov_deg))
    return np.array([[f, 0.0, (w - 1) / 2.0], [0.0, f, (h - 1) / 2.0], [0.0, 0.0, 1.0]])


class Palette(NamedTuple):
    """Season-dependent colours (linear RGB albedo / radiance) and light, float32 arrays."""

    ground: jax.Array  # (3, 3) three ground albedos mixed by large-scale noise
    ground_detail: jax.Array  # () amplitude of fine ground texture (snow: small)
    bark: jax.Array  # (2, 3)
    leaf: jax.Array  # (2, 3)
    bush: jax.Array  # (2, 3)
    snow: jax.Array  # (3,) snow albedo
    snow_on_crowns: jax.Array  # () 0 or 1
    sky_zenith: jax.Array  # (3,) radiance
    sky_horizon: jax.Array  # (3,) radiance
    sun: jax.Array  # () sun irradiance
    ambient: jax.Array  # () sky irradiance
    fog_distance: jax.Array  # () metres


def palette(cfg: ForestConfig) -> Palette:
    """The :class:`Palette` of a forest config (summer leaf litter / winter snow)."""
    f = lambda x: jnp.asarray(np.asarray(x, np.float32))
    if cfg.season == "summer":
        ground = [[0.16, 0.11, 0.07], [0.34, 0.25, 0.13], [0.13, 0.20, 0.07]]
        detail, snow_crowns = 0.9, 0.0
        leaf = [[0.05, 0.13, 0.03], [0.16, 0.30, 0.07]]
        bush = [[0.06, 0.15, 0.04], [0.20, 0.30, 0.08]]
        bark = [[0.12, 0.09, 0.07], [0.30, 0.26, 0.21]]
        zenith, horizon = [0.22, 0.40, 0.85], [0.70, 0.80, 0.95]
    else:
        ground = [[0.80, 0.82, 0.88], [0.74, 0.77, 0.84], [0.70, 0.72, 0.78]]
        detail, snow_crowns = 0.07, 1.0
        leaf = [[0.03, 0.08, 0.04], [0.08, 0.16, 0.08]]
        bush = [[0.10, 0.10, 0.08], [0.22, 0.20, 0.16]]
        bark = [[0.09, 0.07, 0.06], [0.24, 0.21, 0.18]]
        zenith, horizon = [0.45, 0.52, 0.68], [0.80, 0.83, 0.88]
    return Palette(
        ground=f(ground),
        ground_detail=f(detail),
        bark=f(bark),
        leaf=f(leaf),
        bush=f(bush),
        snow=f([0.85, 0.87, 0.92]),
        snow_on_crowns=f(snow_crowns),
        sky_zenith=f(zenith),
        sky_horizon=f(horizon),
        sun=f(cfg.sun_intensity),
        ambient=f(cfg.ambient),
        fog_distance=f(cfg.fog_distance),
    )


class Scene(NamedTuple):
    """A forest on the device, padded to a fixed bucket size (so few shapes are compiled).

    Arrays as in :class:`Forest` (jnp float32), plus ``tree_alive`` / ``bush_alive`` (bool) that
    mark the real rows, ``tree_bound`` (T,) horizontal bounding radius (metres), ``shadow_tip``
    (T, 2) the far end of the tree's shadow on the ground, ``sun_dir`` (3,) and the
    :class:`Palette`.
    """

    trunk_base: jax.Array
    trunk_axis: jax.Array
    trunk_radius: jax.Array
    trunk_height: jax.Array
    crown_center: jax.Array
    crown_axes: jax.Array
    tree_tint: jax.Array
    tree_alive: jax.Array
    tree_bound: jax.Array
    shadow_tip: jax.Array
    bush_center: jax.Array
    bush_axes: jax.Array
    bush_tint: jax.Array
    bush_alive: jax.Array
    sun_dir: jax.Array
    palette: Palette


def _bucket(n: int, minimum: int) -> int:
    return max(minimum, 1 << max(0, int(np.ceil(np.log2(max(n, 1))))))


def make_scene(forest: Forest, forest_cfg: ForestConfig, render_cfg: RenderConfig) -> Scene:
    """Pads ``forest`` to power-of-two sizes (at least the per-view counts) and puts it on device."""
    nt = _bucket(forest.num_trees, render_cfg.max_trees)
    nb = _bucket(forest.num_bushes, render_cfg.max_bushes)

    def pad(a, n, fill=0.0):
        a = np.asarray(a, np.float32)
        out = np.full((n,) + a.shape[1:], fill, np.float32)
        out[: a.shape[0]] = a
        return jnp.asarray(out)

    far = 1.0e4  # padding rows sit far away; they are also masked by *_alive
    sun = np.asarray(forest.sun_dir, np.float64)
    top = forest.crown_center[:, 2] + forest.crown_axes[:, 2]
    reach = top / max(sun[2], 0.05)  # horizontal length of the shadow of the crown top
    tip = forest.crown_center[:, :2] - (sun[:2] * reach[:, None]).reshape(-1, 2)
    # Horizontal reach of a tree around its foot: crown radius + lean offset (crown, trunk top).
    top_xy = forest.trunk_base[:, :2] + forest.trunk_axis[:, :2] * forest.trunk_height[:, None]
    lean = np.maximum(
        np.linalg.norm(forest.crown_center[:, :2] - forest.trunk_base[:, :2], axis=-1),
        np.linalg.norm(top_xy - forest.trunk_base[:, :2], axis=-1),
    )
    bound = np.max(forest.crown_axes[:, :2], axis=-1, initial=0.0) + lean + forest.trunk_radius
    axis = np.zeros((nt, 3), np.float32)
    axis[:, 2] = 1.0
    axis[: forest.num_trees] = forest.trunk_axis
    return Scene(
        trunk_base=pad(forest.trunk_base, nt, far),
        trunk_axis=jnp.asarray(axis),
        trunk_radius=pad(forest.trunk_radius, nt, 0.1),
        trunk_height=pad(forest.trunk_height, nt, 1.0),
        crown_center=pad(forest.crown_center, nt, far),
        crown_axes=pad(forest.crown_axes, nt, 1.0),
        tree_tint=pad(forest.tree_tint, nt, 1.0),
        tree_alive=jnp.asarray(np.arange(nt) < forest.num_trees),
        tree_bound=pad(bound, nt, 1.0),
        shadow_tip=pad(tip, nt, far),
        bush_center=pad(forest.bush_center, nb, far),
        bush_axes=pad(forest.bush_axes, nb, 1.0),
        bush_tint=pad(forest.bush_tint, nb, 1.0),
        bush_alive=jnp.asarray(np.arange(nb) < forest.num_bushes),
        sun_dir=jnp.asarray(forest.sun_dir, jnp.float32),
        palette=palette(forest_cfg),
    )


# ----------------------------------------------------------------------------- noise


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


# ----------------------------------------------------------------------------- geometry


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


def _shadow_transmittance(p, s, scene_sel, cfg: RenderConfig):
    """Sunlight reaching points p (P, 3) along unit s past K casters, one caster at a time."""

    def body(vis, x):
        prm = [q[None] for q in x]
        return vis * _shadow_one(p, s, prm, cfg)[:, 0], None

    vis, _ = jax.lax.scan(body, jnp.ones(p.shape[:1], jnp.float32), scene_sel)
    return vis


def _shadow_one(p, s, scene_sel, cfg: RenderConfig):
    """Transmittance (P, K) of sunlight from points p (P, 3) (camera-relative) along unit s
    past K casters: a trunk blocks it, a crown dims it by its chord length."""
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


def _select(score, alive, k):
    """Indices (k,) of the k smallest finite scores, and whether each is a real candidate."""
    score = jnp.where(alive, score, _INF)
    neg, idx = jax.lax.top_k(-score, k)
    return idx, jnp.isfinite(neg)


def _shade(scene: Scene, d, o, fx, ti, t_ok, bi, b_ok, si, s_ok, cfg: RenderConfig):
    """Intersects, textures and lights rays ``o + t d`` (d: (P, 3), unit camera z) against the
    selected trees ``ti`` (K,) and bushes ``bi`` (Kb,), shadowed by trees ``si`` (Ks,)
    (``*_ok``: real candidates); flat outputs
    of :func:`render_view`."""
    pal = scene.palette
    s = scene.sun_dir
    b_rel = scene.trunk_base[ti] - o[None, :]
    axis, radius, theight = scene.trunk_axis[ti], scene.trunk_radius[ti], scene.trunk_height[ti]
    c_rel, caxes = scene.crown_center[ti] - o[None, :], scene.crown_axes[ti]
    t_alive = t_ok
    bc_rel, baxes, b_alive = scene.bush_center[bi] - o[None, :], scene.bush_axes[bi], b_ok

    # --- primary intersections
    dz = d[:, 2]
    t_ground = jnp.where((dz < 0.0) & (o[2] > 0.0), -o[2] / jnp.where(dz < 0.0, dz, -1.0), _INF)
    n_pix = d.shape[0]
    tt, j_tr = _nearest(
        lambda b, a, r, h: _cylinder_hits(d, b, a, r, h),
        (b_rel, axis, radius, theight),
        t_alive,
        n_pix,
    )
    tc, j_cr = _nearest(lambda c, e: _ellipsoid_hits(d, c, e), (c_rel, caxes), t_alive, n_pix)
    tb, j_bu = _nearest(lambda c, e: _ellipsoid_hits(d, c, e), (bc_rel, baxes), b_alive, n_pix)
    t_all = jnp.stack([t_ground, tt, tc, tb], -1)
    cls = jnp.argmin(t_all, -1)
    t = jnp.min(t_all, -1)
    hit = jnp.isfinite(t)
    surface = jnp.where(hit, cls + 1, SKY).astype(jnp.int32)
    t0 = jnp.where(hit, t, 0.0)
    p = t0[:, None] * d  # camera-relative hit points

    # --- the hit object's parameters: one row gather from a table of all candidates
    # rows: K trunks, K crowns, Kb bushes; columns: centre (3), axis or semi-axes (3),
    # radius, height, e1 (3), e2 (3), tint (3), global index.
    kt, kb = axis.shape[0], baxes.shape[0]
    e1, e2 = _orthonormal(axis)
    one = lambda n, v: jnp.full((n, 1), v, jnp.float32)
    z3 = lambda n: jnp.zeros((n, 3), jnp.float32)
    fid = lambda i: i.astype(jnp.float32)[:, None]
    table = jnp.concatenate(
        [
            jnp.concatenate(
                [
                    b_rel,
                    axis,
                    radius[:, None],
                    theight[:, None],
                    e1,
                    e2,
                    scene.tree_tint[ti],
                    fid(ti),
                ],
                -1,
            ),
            jnp.concatenate(
                [
                    c_rel,
                    caxes,
                    one(kt, 0.0),
                    one(kt, 0.0),
                    z3(kt),
                    z3(kt),
                    scene.tree_tint[ti][:, ::-1],
                    fid(ti),
                ],
                -1,
            ),
            jnp.concatenate(
                [
                    bc_rel,
                    baxes,
                    one(kb, 0.0),
                    one(kb, 0.0),
                    z3(kb),
                    z3(kb),
                    scene.bush_tint[bi],
                    fid(bi),
                ],
                -1,
            ),
        ],
        0,
    )
    row = jnp.where(cls == 1, j_tr, jnp.where(cls == 2, kt + j_cr, 2 * kt + j_bu))
    # One-hot matmul instead of a gather: XLA's batched CPU gather is far slower (exact: the
    # one-hot row picks a single table entry).
    onehot = row[:, None] == jnp.arange(table.shape[0], dtype=row.dtype)[None, :]
    obj = jnp.matmul(onehot.astype(jnp.float32), table, precision=_HI)  # (P, 18)
    o_c, o_a, o_r, o_h = obj[:, 0:3], obj[:, 3:6], obj[:, 6], obj[:, 7]
    o_e1, o_e2, tint, o_id = obj[:, 8:11], obj[:, 11:14], obj[:, 14:17], obj[:, 17]
    is_tr = cls == 1
    is_ell = (cls == 2) | (cls == 3)
    q = p - o_c
    # trunk: axial coordinate, radial vector, side or cap normal
    s_ax = jnp.sum(q * o_a, -1)
    radial = q - s_ax[:, None] * o_a
    on_cap = s_ax >= o_h - 1e-4
    unit = lambda x: x / jnp.maximum(jnp.linalg.norm(x, axis=-1, keepdims=True), 1e-9)
    n_tr = jnp.where(on_cap[:, None], o_a, unit(radial))
    # ellipsoid: gradient normal
    safe_ax = jnp.where(is_ell[:, None], o_a, 1.0)
    n_el = unit(q / (safe_ax * safe_ax))
    n_gr = jnp.broadcast_to(jnp.array([0.0, 0.0, 1.0], jnp.float32), p.shape)
    normal = jnp.where(is_tr[:, None], n_tr, jnp.where(is_ell[:, None], n_el, n_gr))
    # angle around the object (bark: around the axis; leaves: azimuth about the centre)
    ay = jnp.where(is_tr, jnp.sum(radial * o_e2, -1), q[:, 1])
    ax_ = jnp.where(is_tr, jnp.sum(radial * o_e1, -1), q[:, 0])
    ang = jnp.arctan2(ay, ax_)
    rh = jnp.where(is_tr, o_r, jnp.sqrt(safe_ax[:, 0] * safe_ax[:, 1]))
    instance = jnp.where(hit & (cls >= 1), o_id.astype(jnp.int32), -1).astype(jnp.int32)
    c2 = cls[:, None]
    sel = lambda g, tr, cr, bu: jnp.where(
        c2 == 0, g, jnp.where(c2 == 1, tr, jnp.where(c2 == 2, cr, bu))
    )  # per-class choice of (P, 3) colours

    pw = p + o[None, :]  # world coordinates of the hit
    two_pi = 2.0 * np.pi
    # First-octave cell sizes (metres) per class.
    cell_gr, cell_tr, cell_le = 0.6, 0.25, 0.3
    cell_obj = jnp.where(is_tr, cell_tr, cell_le)
    per = jnp.maximum(jnp.round(two_pi * rh / cell_obj), 1.0)
    u = jnp.where(cls == 0, pw[:, 0] / cell_gr, ang / two_pi * per)
    v = jnp.where(
        cls == 0, pw[:, 1] / cell_gr, jnp.where(is_tr, s_ax / (4.0 * cell_tr), q[:, 2] / cell_le)
    )
    period = jnp.where(cls == 0, float(1 << 22), per).astype(jnp.int32)
    cell = jnp.where(cls == 0, cell_gr, cell_obj)
    salt = (instance * 5 + cls).astype(jnp.int32)
    ray_len = t0 * jnp.sqrt(jnp.sum(d * d, -1))
    cos_v = jnp.abs(jnp.sum(normal * d, -1)) / jnp.maximum(jnp.sqrt(jnp.sum(d * d, -1)), 1e-9)
    footprint = ray_len / fx / jnp.maximum(cos_v, 0.15) + 1e-6
    detail = fbm(u, v, period, salt, cell, footprint, cfg.octaves)
    patch = fbm(
        u * 0.125, v * 0.125, jnp.maximum(period // 8, 1), salt + 3, cell * 8.0, footprint, 3
    )

    # --- albedo (fbm values crowd around 0.5: stretch their contrast)
    detail = jnp.clip((detail - 0.5) * 3.0 + 0.5, 0.0, 1.0)
    row = lambda x: x[None, :]
    w_patch = jnp.clip((patch - 0.35) * 3.0, 0.0, 1.0)[:, None]
    w_moss = jnp.clip((0.45 - patch) * 4.0, 0.0, 1.0)[:, None]
    g_col = row(pal.ground[0]) * (1.0 - w_patch) + row(pal.ground[1]) * w_patch
    g_col = g_col * (1.0 - w_moss) + row(pal.ground[2]) * w_moss
    g_col = g_col * (1.0 + pal.ground_detail * (detail[:, None] - 0.5) * 1.6)
    bark_mix = jnp.clip((detail - 0.3) * 2.5, 0.0, 1.0)[:, None]
    tr_col = row(pal.bark[0]) * (1.0 - bark_mix) + row(pal.bark[1]) * bark_mix
    tr_col = tr_col * tint
    leaf_mix = detail[:, None]
    gaps = jnp.clip(0.35 + 1.3 * detail, 0.2, 1.3)[:, None]
    cr_col = (row(pal.leaf[0]) * (1.0 - leaf_mix) + row(pal.leaf[1]) * leaf_mix) * gaps
    cr_col = cr_col * tint
    snow_w = jnp.clip((normal[:, 2] + 0.5 * (patch - 0.5) - 0.35) * 6.0, 0.0, 1.0)[:, None]
    snow_w = snow_w * pal.snow_on_crowns
    cr_col = cr_col * (1.0 - snow_w) + row(pal.snow) * snow_w
    bu_col = (row(pal.bush[0]) * (1.0 - leaf_mix) + row(pal.bush[1]) * leaf_mix) * gaps
    bu_col = bu_col * tint
    albedo = sel(g_col, tr_col, cr_col, bu_col)

    # --- light
    if cfg.shadows:
        p_off = p + 0.02 * normal
        casters = (
            scene.trunk_base[si] - o[None, :],
            scene.trunk_axis[si],
            scene.trunk_radius[si],
            scene.trunk_height[si],
            scene.crown_center[si] - o[None, :],
            scene.crown_axes[si],
            s_ok,
        )
        sun_vis = _shadow_transmittance(p_off, s, casters, cfg)
    else:
        sun_vis = jnp.ones_like(t0)
    ndots = jnp.sum(normal * s[None, :], -1)
    wrap = jnp.where((cls == 2) | (cls == 3), 0.35, 0.0)  # foliage scatters light round the edge
    lambert = jnp.clip((ndots + wrap) / (1.0 + wrap), 0.0, 1.0)
    if cfg.shadows:
        # Sky occlusion: how much of the zenith the crowns above hide (the forest floor under a
        # canopy gets far less sky light than open ground).
        up = jnp.array([0.0, 0.0, 1.0], jnp.float32)
        overhead = (b_rel, axis, radius, theight, c_rel, caxes, t_alive)
        sky_vis = 0.3 + 0.7 * _shadow_transmittance(p + 0.02 * normal, up, overhead, cfg)
    else:
        sky_vis = jnp.ones_like(t0)
    sky_light = pal.ambient * (0.6 + 0.4 * normal[:, 2]) * sky_vis
    surf = albedo * (sky_light + pal.sun * lambert * sun_vis)[:, None]

    dn = d / jnp.sqrt(jnp.sum(d * d, -1, keepdims=True))
    elev = jnp.clip(dn[:, 2], 0.0, 1.0) ** 0.6
    sky = pal.sky_horizon[None, :] * (1.0 - elev[:, None]) + pal.sky_zenith[None, :] * elev[:, None]
    cos_sun = jnp.sum(dn * s[None, :], -1)
    # Sun glow: a bright aureole (about 10 degrees) and a wide forward-scattering halo.
    glow = 6.0 * jnp.exp((cos_sun - 1.0) / 0.015) + 0.6 * jnp.exp((cos_sun - 1.0) / 0.15)
    sky_glow = sky * (1.0 + glow[:, None])
    disk = (cos_sun > np.cos(np.deg2rad(cfg.sun_disk_deg))).astype(jnp.float32) * 200.0
    fog = jnp.exp(-ray_len / pal.fog_distance)[:, None]
    haze = pal.sky_horizon[None, :] * (1.0 + 0.5 * glow[:, None])
    lit = surf * fog + haze * (1.0 - fog)
    radiance = jnp.where(hit[:, None], lit, sky_glow + disk[:, None])

    return {
        "radiance": radiance,
        "depth": t0,
        "surface": surface,
        "instance": jnp.where(hit, instance, -1),
        "normal": jnp.where(hit[:, None], normal, 0.0),
        "sun": jnp.where(hit, sun_vis, 1.0),
    }


def _strip_count(width: int, strip_px: int) -> int:
    """Number of vertical strips: the divisor of ``width`` nearest to ``width / strip_px``."""
    target = max(1, round(width / max(strip_px, 1)))
    divisors = [k for k in range(1, width + 1) if width % k == 0]
    return min(divisors, key=lambda k: (abs(k - target), k))


def _angle(v, fwd, left):
    """Signed horizontal angle (...,) of vectors v (..., 2) from ``fwd`` towards ``left``."""
    return jnp.arctan2(jnp.sum(v * left, -1), jnp.sum(v * fwd, -1))


def _strip_select(scene: Scene, d, o, fwd, cfg: RenderConfig):
    """Trees and bushes that may be seen (or shadow the ground) through one image strip.

    The strip's rays span horizontal angles [lo, hi] around the forward direction; a tree is a
    candidate when its angular extent (trunk foot, or the segment from the foot to its shadow's
    tip, widened by its crown radius) overlaps that span. Candidates are ranked by horizontal
    distance and the nearest ``max_trees`` kept (``max_bushes`` bushes).
    """
    left = jnp.stack([-fwd[1], fwd[0]])
    dh = d[:, :2]
    az = _angle(dh, fwd[None, :], left[None, :])
    steep = jnp.any(jnp.sqrt(jnp.sum(dh * dh, -1)) < 0.2 * jnp.sqrt(jnp.sum(d * d, -1)))
    lo, hi = jnp.min(az), jnp.max(az)
    everything = steep | (hi - lo > 0.9 * np.pi)

    def extent(xy_a, xy_b, bound):
        va = xy_a - o[None, :2]
        vb = xy_b - o[None, :2]
        da = jnp.sqrt(jnp.sum(va * va, -1)) + 1e-6
        db = jnp.sqrt(jnp.sum(vb * vb, -1)) + 1e-6
        ta, tb = _angle(va, fwd[None, :], left[None, :]), _angle(vb, fwd[None, :], left[None, :])
        m = jnp.arcsin(jnp.clip(bound / jnp.minimum(da, db), 0.0, 1.0))
        a0, a1 = jnp.minimum(ta, tb) - m, jnp.maximum(ta, tb) + m
        wraps = (jnp.abs(ta - tb) > np.pi) | (jnp.minimum(da, db) <= bound)
        seen = (a1 >= lo) & (a0 <= hi) | wraps | everything
        return jnp.where(seen, jnp.minimum(da, db), _INF)

    base = scene.trunk_base[:, :2]
    ti, t_ok = _select(extent(base, base, scene.tree_bound), scene.tree_alive, cfg.max_trees)
    # Shadow casters: trees whose shadow (foot to the shadow of the crown top) crosses the strip.
    si, s_ok = _select(
        extent(base, scene.shadow_tip, scene.tree_bound), scene.tree_alive, cfg.max_shadow_trees
    )
    bxy = scene.bush_center[:, :2]
    bscore = extent(bxy, bxy, scene.bush_axes[:, 0])
    bi, b_ok = _select(bscore, scene.bush_alive, cfg.max_bushes)
    return ti, t_ok, bi, b_ok, si, s_ok


def render_view(
    scene: Scene, T_w_c: jax.Array, K: jax.Array, *, height: int, width: int, cfg: RenderConfig
) -> dict[str, jax.Array]:
    """Renders one view of ``scene``.

    The image is cut into vertical strips (about ``cfg.strip_px`` wide); each strip intersects
    only its own nearest ``max_trees`` trees and ``max_bushes`` bushes (:func:`_strip_select`),
    so the cost per pixel stays fixed however large or dense the forest is.

    Args:
      scene: :class:`Scene` from :func:`make_scene`.
      T_w_c: float (4, 4) camera-to-world pose (camera x right, y down, z forward).
      K: float (3, 3) intrinsics, pixels.
      height, width: image size in pixels (static).
      cfg: :class:`RenderConfig` (static).

    Returns:
      dict with ``radiance`` float32 (H, W, 3) linear, ``depth`` float32 (H, W) metres (camera z,
      0 for sky), ``surface`` int32 (H, W) class, ``instance`` int32 (H, W) (-1 for sky/ground),
      ``normal`` float32 (H, W, 3) world-frame unit normal (0 for sky), ``sun`` float32 (H, W)
      direct-sun visibility in [0, 1].
    """
    T_w_c = jnp.asarray(T_w_c, jnp.float32)
    K = jnp.asarray(K, jnp.float32)
    R, o = T_w_c[:3, :3], T_w_c[:3, 3]
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    n_s = _strip_count(width, cfg.strip_px)
    ws = width // n_s
    vv, uu = jnp.meshgrid(
        jnp.arange(height, dtype=jnp.float32), jnp.arange(width, dtype=jnp.float32), indexing="ij"
    )
    d_c = jnp.stack([(uu - cx) / fx, (vv - cy) / fy, jnp.ones_like(uu)], -1)  # (H, W, 3)
    d = _dot(d_c.reshape(-1, 3), R.T).reshape(height, n_s, ws, 3)  # world-frame rays
    d = jnp.transpose(d, (1, 0, 2, 3)).reshape(n_s, height * ws, 3)  # (strips, pixels, 3)

    fwd = R[:2, 2]
    fwd_n = jnp.linalg.norm(fwd)
    fwd = jnp.where(fwd_n > 1e-3, fwd / jnp.maximum(fwd_n, 1e-6), jnp.array([1.0, 0.0]))
    sel = jax.vmap(lambda ds: _strip_select(scene, ds, o, fwd, cfg))(d)
    out = jax.vmap(lambda ds, *x: _shade(scene, ds, o, fx, *x, cfg))(d, *sel)

    def unstrip(x):
        x = x.reshape((n_s, height, ws) + x.shape[2:])
        return jnp.moveaxis(x, 0, 1).reshape((height, width) + x.shape[3:])

    return {k: unstrip(v) for k, v in out.items()}


@functools.lru_cache(maxsize=32)
def view_renderer(height: int, width: int, cfg: RenderConfig):
    """``f(scene, T_w_c (B, 4, 4), K (3, 3)) -> dict of (B, ...)``: :func:`render_view` vmapped
    over poses and jitted once per (image size, config)."""
    single = functools.partial(render_view, height=height, width=width, cfg=cfg)
    return jax.jit(jax.vmap(single, in_axes=(None, 0, None)))


def stereo_poses(T_w_c: np.ndarray, baseline: float) -> np.ndarray:
    """Right-camera poses ``T_w_cr = T_w_c @ T_c_cr`` with the right camera at ``+baseline`` x.

    Args:
      T_w_c: float (..., 4, 4) left-camera poses.
      baseline: metres.

    Returns:
      float64 (..., 4, 4).
    """
    T_c_cr = np.eye(4)
    T_c_cr[0, 3] = baseline
    return np.asarray(T_w_c, np.float64) @ T_c_cr


def render_poses(
    forest: Forest,
    forest_cfg: ForestConfig,
    T_w_c: np.ndarray,
    K: np.ndarray,
    image_size: tuple[int, int],
    *,
    cfg: RenderConfig | None = None,
    batch: int = 8,
) -> dict[str, np.ndarray]:
    """Renders poses ``T_w_c`` (N, 4, 4) (or one (4, 4)) in batches; host numpy outputs.

    Returns the dict of :func:`render_view` with a leading N axis (none for a single pose).
    """
    cfg = cfg or RenderConfig()
    T = np.asarray(T_w_c, np.float64)
    single = T.ndim == 2
    T = T.reshape(-1, 4, 4)
    if not np.all(np.isfinite(T)):
        raise ValueError("render: T_w_c contains non-finite values")
    w, h = int(image_size[0]), int(image_size[1])
    fn = view_renderer(h, w, cfg)
    scene = make_scene(forest, forest_cfg, cfg)
    Kj = jnp.asarray(K, jnp.float32)
    outs = []
    for i in range(0, T.shape[0], batch):
        chunk = T[i : i + batch]
        n = chunk.shape[0]
        if n < batch:  # pad to a fixed batch: one compilation
            chunk = np.concatenate([chunk, np.repeat(chunk[-1:], batch - n, 0)], 0)
        res = fn(scene, jnp.asarray(chunk, jnp.float32), Kj)
        outs.append({k: np.asarray(v)[:n] for k, v in res.items()})
    out = {k: np.concatenate([o[k] for o in outs], 0) for k in outs[0]}
    return {k: v[0] for k, v in out.items()} if single else out
