"""Surface classes, the season palette and per-pixel shading of the forest renderer, in JAX.

:func:`_shade` takes one image strip's rays ``o + t d`` (``o`` the camera centre in the world
frame, z up, metres; ``d`` (P, 3) world-frame directions with unit OpenCV camera z, so ``t`` is
the camera z-depth) and the strip's candidate trees and bushes, finds the nearest hit (ground
plane ``z = 0`` here, trunks / crowns / bushes by :mod:`introspect_jax.world.intersect`), then
textures and lights it. Outputs, flat per pixel: ``radiance`` linear float32 (HDR, >= 0, the sun
disk far above 1), ``depth`` float32 metres (0 for sky), ``surface`` int32 class, ``instance``
int32 (tree or bush index into the :class:`~introspect_jax.world.forest.Forest`, -1 otherwise),
``normal`` world-frame unit normal (0 for sky), ``sun`` direct-sun visibility in [0, 1].

Surface classes: :data:`SKY` 0, :data:`GROUND` 1, :data:`TRUNK` 2, :data:`CROWN` 3, :data:`BUSH` 4.

Textures are multi-octave value noise (:mod:`introspect_jax.world.noise`) in surface coordinates
(ground in world (x, y), bark in (arc length around the trunk, height along it), leaves in
(azimuth, height) on the ellipsoid), periodic around trunks and crowns (no seam), with octaves
faded out below two pixels per cell (no aliasing shimmer at a distance). Light: a sun
(Lambertian, shadows cast by trunks and, soft, by crowns), a hemispheric sky term dimmed under
crowns, a sky gradient with a sun disk and glow, and distance haze. Colours are linear RGB
(:class:`Palette`, per season).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from introspect_jax.world.forest import ForestConfig
from introspect_jax.world.intersect import (
    _HI,
    _INF,
    _cylinder_hits,
    _ellipsoid_hits,
    _nearest,
    _orthonormal,
    _shadow_transmittance,
)
from introspect_jax.world.noise import fbm

SKY, GROUND, TRUNK, CROWN, BUSH = 0, 1, 2, 3, 4
SURFACE_NAMES = ("sky", "ground", "trunk", "crown", "bush")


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


def _shade(scene, d, o, fx, ti, t_ok, bi, b_ok, si, s_ok, cfg):
    """Intersects, textures and lights rays ``o + t d`` (d: (P, 3), unit camera z) against the
    selected trees ``ti`` (K,) and bushes ``bi`` (Kb,), shadowed by trees ``si`` (Ks,)
    (``*_ok``: real candidates); flat outputs
    of :func:`~introspect_jax.world.render.render_view`.

    ``scene`` is a :class:`~introspect_jax.world.render.Scene`, ``cfg`` a
    :class:`~introspect_jax.world.render.RenderConfig` (not annotated: this module sits below
    :mod:`~introspect_jax.world.render` and does not import it)."""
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
