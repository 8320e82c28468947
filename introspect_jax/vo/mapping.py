"""Semi-dense inverse-depth mapping (LSD-SLAM's depth filter) as fixed-shape JAX.

The map lives on a keyframe: per pixel an inverse depth ``idepth`` (1/m), its variance ``var``
(1/m^2), a ``valid`` flag and a validity counter. Only pixels with enough image gradient carry
an estimate (semi-dense). Every non-keyframe refines it (:func:`observe`): for each keyframe
pixel the epipolar line in the current frame is searched over the inverse-depth interval
``d +- search_sigmas * sigma`` (or the whole range for a new pixel), the best SSD match of a
5-sample pattern along the line is refined to sub-sample precision, turned into an inverse
depth with an observation variance from the geometric and photometric disparity errors
(Engel et al. 2013), and fused by a 1-D Kalman update. :func:`propagate` carries the map to a
new keyframe (project, keep the nearest, inflate the variance); :func:`regularise` removes
isolated estimates, smooths compatible neighbours and fills small holes.

Everything is a pure function of arrays of static shape (H, W), so it ``jit``s once and
``vmap``s. Images float32 (H, W) in [0, 1]; ``K`` (3, 3); poses float32 (4, 4).
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar, NamedTuple

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

from introspect_jax.configs import Config
from introspect_jax.geometry.depth import safe_inverse
from introspect_jax.geometry.sampling import bilinear_sample
from introspect_jax.vo.photometric import image_gradients

_HI = jax.lax.Precision.HIGHEST


@dataclasses.dataclass(frozen=True)
class MappingConfig(Config):
    """Settings of the depth filter (defaults after LSD-SLAM, converted to [0, 1] intensities)."""

    RANGES: ClassVar[dict[str, str]] = {
        "min_grad": ">= 0",
        "idepth_min": "> 0",
        "idepth_max": "> 0",
        "num_samples": ">= 2",
        "search_sigmas": "> 0",
        "min_search_px": ">= 0",
        "max_ssd": "> 0",
        "max_ssd_ratio": "> 0",
        "sigma_i": "> 0",
        "geo_sigma_px": ">= 0",
        "min_epl_angle": ">= 0",
        "min_epl_grad2": ">= 0",
        "min_new_line_px": ">= 0",
        "max_var": "> 0",
        "outlier_chi2": "> 0",
        "var_inc": ">= 1",
        "propagate_var_mul": ">= 1",
        "propagate_var_add": ">= 0",
        "validity_gain": ">= 0",
        "validity_loss": ">= 0",
        "validity_max": "> 0",
        "min_neighbours": ">= 0",
        "fill_min": ">= 0",
        "init_sigma_rel": "> 0",
        "random_idepth": "> 0",
        "random_var": "> 0",
    }

    # Minimum gradient magnitude of a pixel that carries an estimate, intensity / pixel.
    min_grad: float = 5.0 / 255.0
    # Search range of inverse depth for pixels without an estimate, 1/m (0.5 m .. 100 m).
    idepth_min: float = 0.01
    idepth_max: float = 2.0
    # Samples along the epipolar interval (twice: the whole interval, then between the
    # neighbours of the best sample), and the interval half-width in sigmas.
    num_samples: int = 16
    search_sigmas: float = 2.0
    # The search covers at least this many pixels along the line.
    min_search_px: float = 3.0
    # Maximum SSD of the 5-sample pattern (LSD: 1300 grey levels^2 of 255).
    max_ssd: float = 1300.0 / 255.0**2
    # The best SSD must be below this fraction of the best SSD away from it (uniqueness).
    max_ssd_ratio: float = 0.7
    # Photometric noise sigma_I (intensity units) and geometric line error (pixels).
    sigma_i: float = 4.0 / 255.0
    geo_sigma_px: float = 0.5
    # Minimum |cos| between image gradient and epipolar line, minimum squared gradient along
    # the line (sum over the pattern), minimum epipolar line length for a new pixel (pixels).
    min_epl_angle: float = 0.3
    min_epl_grad2: float = 4.0 * (2.0 / 255.0) ** 2
    min_new_line_px: float = 1.0
    # Observations with a variance above max_var are not used; variances are capped there.
    max_var: float = 0.02
    # Outlier gate of the Kalman update (chi^2 on diff^2 / (var + var_obs)).
    outlier_chi2: float = 9.0
    # Variance growth per observation (LSD: 1.01) and on propagation (multiplier, additive).
    var_inc: float = 1.01
    propagate_var_mul: float = 1.2
    propagate_var_add: float = 1e-5
    # Validity counter: gain per fused observation, loss per outlier, cap; removed below 0.
    validity_gain: float = 1.0
    validity_loss: float = 2.0
    validity_max: float = 20.0
    # Regularisation: a valid pixel needs this many valid 5x5 neighbours to survive; holes with
    # at least fill_min valid neighbours are filled; smoothing uses compatible neighbours.
    min_neighbours: int = 3
    fill_min: int = 10
    smooth: bool = True
    # Initialisation: relative sigma of a given depth; random inverse depth range and variance.
    init_sigma_rel: float = 0.1
    random_idepth: tuple[float, float] = (0.1, 0.6)
    random_var: float = 0.02


class DepthMap(NamedTuple):
    """Semi-dense inverse-depth map of one keyframe (a pytree of (H, W) arrays).

    Attributes:
      image: float32 (H, W) keyframe grey image.
      idepth: float32 (H, W) inverse depth, 1/m (0 where not valid).
      var: float32 (H, W) inverse-depth variance, 1/m^2 (0 where not valid).
      valid: bool (H, W).
      validity: float32 (H, W) counter of consistent observations.
    """

    image: jax.Array
    idepth: jax.Array
    var: jax.Array
    valid: jax.Array
    validity: jax.Array


def gradient_mask(image: jax.Array, min_grad: float) -> jax.Array:
    """(H, W) bool, gradient magnitude above ``min_grad`` and off the 2-pixel border."""
    g = image_gradients(image)
    mag2 = jnp.sum(g * g, -1)
    H, W = image.shape
    r = jnp.arange(H)[:, None]
    c = jnp.arange(W)[None, :]
    inside = (r >= 2) & (r < H - 2) & (c >= 2) & (c < W - 2)
    return (mag2 > min_grad**2) & inside


def init_from_depth(image: ArrayLike, depth: ArrayLike, config: MappingConfig | None = None):
    """Map from a known depth (e.g. the first stereo frame, which fixes the metric scale).

    Args:
      image: float32 (H, W) keyframe grey image.
      depth: float32 (H, W) metres, 0 or NaN where unknown.

    Returns:
      :class:`DepthMap` with estimates on high-gradient pixels with a depth; variance
      ``(init_sigma_rel * idepth)^2``.
    """
    cfg = config or MappingConfig()
    image = jnp.asarray(image, jnp.float32)
    depth = jnp.asarray(depth, jnp.float32)
    if image.ndim != 2 or depth.shape != image.shape:
        raise ValueError(
            f"image/depth: expected two (H, W) arrays, got {image.shape}, {depth.shape}"
        )
    ok = jnp.isfinite(depth) & (depth > 0) & gradient_mask(image, cfg.min_grad)
    d = safe_inverse(depth, ok)
    var = jnp.where(ok, jnp.minimum((cfg.init_sigma_rel * d) ** 2, cfg.max_var), 0.0)
    return DepthMap(image, d, var, ok, jnp.where(ok, cfg.validity_max / 2, 0.0))


def init_random(image: ArrayLike, key: jax.Array, config: MappingConfig | None = None):
    """Map with uniform random inverse depth in ``config.random_idepth`` on high-gradient
    pixels, variance ``config.random_var`` (LSD-SLAM's monocular start; scale is arbitrary).
    """
    cfg = config or MappingConfig()
    image = jnp.asarray(image, jnp.float32)
    ok = gradient_mask(image, cfg.min_grad)
    lo, hi = cfg.random_idepth
    d = jax.random.uniform(key, image.shape, jnp.float32, lo, hi)
    return DepthMap(
        image, jnp.where(ok, d, 0.0), jnp.where(ok, cfg.random_var, 0.0), ok, jnp.zeros_like(d)
    )


class StereoObservation(NamedTuple):
    """Per-pixel result of the epipolar search, (H, W) arrays."""

    idepth: jax.Array  # observed inverse depth, 1/m
    var: jax.Array  # observation variance, 1/m^2
    ok: jax.Array  # bool, a usable match


def _rays(K, H, W):
    v, u = jnp.meshgrid(
        jnp.arange(H, dtype=jnp.float32), jnp.arange(W, dtype=jnp.float32), indexing="ij"
    )
    x = (u - K[0, 2]) / K[0, 0]
    y = (v - K[1, 2]) / K[1, 1]
    return jnp.stack([x, y, jnp.ones_like(x)], -1), jnp.stack([u, v], -1)


def _proj(K, R, t, x, d):
    """Pixel of the keyframe ray ``x`` (..., 3) at inverse depth ``d`` (...) in the other frame."""
    x = jnp.broadcast_to(x, d.shape + (3,))
    q = (
        jnp.einsum("ij,...j->...i", R, x, precision=_HI)
        + t.reshape((1,) * d.ndim + (3,)) * d[..., None]
    )
    ok = q[..., 2] > 1e-6
    z = jnp.where(ok, q[..., 2], 1.0)
    uv = jnp.stack([K[0, 0] * q[..., 0] / z + K[0, 2], K[1, 1] * q[..., 1] / z + K[1, 2]], -1)
    return uv, ok


# Capacities (fractions of the image's pixels) of the compacted epipolar search: the search
# runs on the candidate pixels only (gradient, line and pattern tests, which do not need the
# search), gathered into the smallest of these buffers that holds them all (lax.switch), so
# its cost follows the semi-dense map's size (22-46 % of the pixels on the built-in forest at
# 160x120) and no candidate is ever dropped; the last tier is the whole image. Each tier is
# compiled (and under vmap every tier runs), hence two: a third at 0.25 made winter keyframes
# 1.5x faster again but the VO's compilation longer.
SEARCH_TIERS = (0.5, 1.0)


def stereo_search(
    dmap: DepthMap, image_cur: jax.Array, T_cur_kf: jax.Array, K: jax.Array, cfg: MappingConfig
) -> StereoObservation:
    """Epipolar line search of every keyframe pixel in the current image.

    For pixel ``p`` with ray ``x`` the candidate positions are ``pi(K (R x + t d_s))`` for
    ``num_samples`` inverse depths ``d_s`` spread over the search interval, then as many again
    between the neighbours of the best one (coarse to fine along the line). The reference
    pattern is 5 keyframe samples at ``p + k e`` (``e`` the unit epipolar direction in the
    keyframe, ``k = -2..2``), the current pattern the same points carried into the current
    frame at each ``d_s``. The best SSD is refined by a parabola; the observation variance is
    ``alpha^2 (sigma_geo^2 + sigma_photo^2 + sigma_sampling^2)`` with ``alpha`` the inverse
    depth per pixel along the line.

    Only candidates are searched: pixels passing the tests that do not need the search (the
    gradient mask, a defined epipolar line, the reference pattern inside the keyframe, the
    epipolar angle and the gradient along the line); the others can never be ``ok``. They are
    compacted into a buffer of :data:`SEARCH_TIERS` size, searched, and scattered back: the
    result is the per-pixel search's.
    """
    H, W = dmap.image.shape
    R = T_cur_kf[:3, :3]
    t = T_cur_kf[:3, 3]
    x, uv0 = _rays(K, H, W)
    sigma = jnp.sqrt(jnp.maximum(dmap.var, 0.0))
    valid = dmap.valid
    centre = jnp.where(valid, dmap.idepth, 0.5 * (cfg.idepth_min + cfg.idepth_max))
    lo = jnp.where(valid, dmap.idepth - cfg.search_sigmas * sigma, cfg.idepth_min)
    hi = jnp.where(valid, dmap.idepth + cfg.search_sigmas * sigma, cfg.idepth_max)
    # Widen to at least min_search_px pixels along the line.
    eps = 1e-3 * jnp.maximum(centre, 1e-3)
    pa, _ = _proj(K, R, t, x, centre - eps)
    pb, _ = _proj(K, R, t, x, centre + eps)
    px_per_d = jnp.linalg.norm(pb - pa, axis=-1) / (2 * eps)
    half = jnp.maximum(0.5 * (hi - lo), 0.5 * cfg.min_search_px / jnp.maximum(px_per_d, 1e-6))
    mid = 0.5 * (lo + hi)
    lo = jnp.clip(mid - half, cfg.idepth_min, cfg.idepth_max)
    hi = jnp.clip(mid + half, cfg.idepth_min, cfg.idepth_max)
    # Epipolar direction in the keyframe through p: towards/away from the epipole of the
    # current camera centre c = -R^T t, (c_z (u - cx) - fx c_x, c_z (v - cy) - fy c_y).
    c = -jnp.einsum("ji,j->i", R, t, precision=_HI)
    ex = c[2] * (uv0[..., 0] - K[0, 2]) - K[0, 0] * c[0]
    ey = c[2] * (uv0[..., 1] - K[1, 2]) - K[1, 1] * c[1]
    en = jnp.sqrt(ex * ex + ey * ey)
    line_ok = en > 1e-9
    e = jnp.stack([ex, ey], -1) / jnp.where(line_ok, en, 1.0)[..., None]
    ks = jnp.arange(-2, 3, dtype=jnp.float32)
    ref_uv = uv0[:, :, None, :] + ks[None, None, :, None] * e[:, :, None, :]  # (H, W, 5, 2)
    ref_vals, ref_in = bilinear_sample(dmap.image, ref_uv)
    ref_in = jnp.all(ref_in, -1)
    # The pattern offsets carried into the current frame (at the centre inverse depth).
    y_ref = ref_uv - K[:2, 2][None, None, None, :]
    x_pat = jnp.stack(
        [y_ref[..., 0] / K[0, 0], y_ref[..., 1] / K[1, 1], jnp.ones(y_ref.shape[:-1])], -1
    )
    cur_pat0, _ = _proj(
        K, R, t, x_pat, jnp.broadcast_to(centre[..., None], centre.shape + ks.shape)
    )
    off = cur_pat0 - cur_pat0[:, :, 2:3, :]  # (H, W, 5, 2) pattern offsets in the current image
    # Disparity errors (Engel et al. 2013, eqs. 6-8): the geometric and photometric terms.
    g = image_gradients(dmap.image)
    g2 = jnp.sum(g * g, -1)
    gl = g[..., 0] * e[..., 0] + g[..., 1] * e[..., 1]
    cos2 = gl * gl / jnp.maximum(g2, 1e-12)
    geo = cfg.geo_sigma_px**2 / jnp.maximum(cos2, 1e-6)
    grad_along = jnp.sum(jnp.diff(ref_vals, axis=-1) ** 2, -1)
    photo = 4.0 * cfg.sigma_i**2 / jnp.maximum(grad_along, 1e-12)
    cand = (
        gradient_mask(dmap.image, cfg.min_grad)
        & line_ok
        & ref_in
        & (cos2 >= cfg.min_epl_angle**2)
        & (grad_along >= cfg.min_epl_grad2)
    )
    flat = lambda a: a.reshape((H * W,) + a.shape[2:])
    per_pixel = tuple(map(flat, (x, lo, hi, off, ref_vals, geo + photo, valid)))
    search = lambda *a: _line_search(image_cur, K, R, t, cfg, *a)
    cand_f = cand.reshape(-1)
    count = jnp.sum(cand_f)
    caps = sorted({max(1, min(H * W, int(round(f * H * W)))) for f in SEARCH_TIERS} | {H * W})

    def tier(cap):
        def run(_):
            (idx,) = jnp.nonzero(cand_f, size=cap, fill_value=0)
            d_obs, var_obs, ok = search(*(a[idx] for a in per_pixel))
            ok = ok & (jnp.arange(cap) < count)  # the buffer's unused tail
            at = jnp.where(ok, idx, H * W)  # out of bounds: dropped
            put = lambda v: jnp.zeros((H * W,), v.dtype).at[at].set(v, mode="drop")
            return put(d_obs), put(var_obs), put(ok)

        return run

    which = jnp.sum(count > jnp.asarray(caps[:-1], count.dtype))
    d_obs, var_obs, ok = jax.lax.switch(which, [tier(c) for c in caps], None)
    shape = lambda a: a.reshape(H, W)
    return StereoObservation(shape(d_obs), shape(var_obs), shape(ok) & cand)


def _line_search(image_cur, K, R, t, cfg: MappingConfig, x, lo, hi, off, ref_vals, err, valid):
    """The two-stage search of :func:`stereo_search` on P pixels: rays ``x`` (P, 3), interval
    ``lo``, ``hi`` (P,), pattern offsets ``off`` (P, 5, 2) and values ``ref_vals`` (P, 5),
    the geometric + photometric error ``err`` (P,) in px^2, ``valid`` (P,) a prior estimate;
    returns ``(d_obs, var_obs, ok)`` (P,) (``ok`` without the candidate tests)."""
    S = cfg.num_samples

    def ssd_at(ds):
        """SSD (P, S) of the pattern at inverse depths ds (P, S); inf where outside."""
        uv_s, front = _proj(K, R, t, x[:, None, :], ds)  # (P, S, 2)
        cur_uv = uv_s[:, :, None, :] + off[:, None, :, :]  # (P, S, 5, 2)
        cur_vals, cur_in = bilinear_sample(image_cur, cur_uv)
        ssd = jnp.sum((cur_vals - ref_vals[:, None, :]) ** 2, -1)
        return jnp.where(jnp.all(cur_in, -1) & front, ssd, jnp.inf), uv_s

    take = lambda a, i: jnp.take_along_axis(a, i[..., None], -1)[..., 0]
    s = jnp.linspace(0.0, 1.0, S, dtype=jnp.float32)
    # Stage 1: S samples over the whole interval.
    ds1 = lo[:, None] + (hi - lo)[:, None] * s[None, :]  # (P, S)
    ssd1, uv1 = ssd_at(ds1)
    best1 = jnp.argmin(ssd1, -1)
    interior1 = (best1 > 0) & (best1 < S - 1)
    # Second best away from the minimum (|s - best| > 2), for the uniqueness test.
    far = jnp.abs(jnp.arange(S)[None, :] - best1[:, None]) > 2
    second = jnp.min(jnp.where(far, ssd1, jnp.inf), -1)
    line_len = jnp.linalg.norm(uv1[:, -1] - uv1[:, 0], axis=-1)
    # Stage 2: S samples between the neighbours of the stage-1 minimum.
    lo = take(ds1, jnp.clip(best1 - 1, 0, S - 1))
    hi = take(ds1, jnp.clip(best1 + 1, 0, S - 1))
    ds = lo[:, None] + (hi - lo)[:, None] * s[None, :]
    ssd, uv_s = ssd_at(ds)
    best = jnp.argmin(ssd, -1)
    e0 = take(ssd, best)
    em = take(ssd, jnp.clip(best - 1, 0, S - 1))
    ep = take(ssd, jnp.clip(best + 1, 0, S - 1))
    interior = (best > 0) & (best < S - 1)
    curv = em - 2 * e0 + ep
    sub = interior & jnp.isfinite(em) & jnp.isfinite(ep) & (curv > 0)
    delta = jnp.where(sub, jnp.clip(0.5 * (em - ep) / jnp.where(sub, curv, 1.0), -0.5, 0.5), 0.0)
    step_d = (hi - lo) / (S - 1)
    d_obs = take(ds, best) + delta * step_d
    # Pixel step along the line at the match.
    at = lambda i: jnp.take_along_axis(uv_s, i[:, None, None], 1)[:, 0]
    uvb, uvn, uvp = at(best), at(jnp.clip(best + 1, 0, S - 1)), at(jnp.clip(best - 1, 0, S - 1))
    n_steps = jnp.where(interior, 2.0, 1.0)
    step_px = (
        jnp.linalg.norm(jnp.where(interior[:, None], uvn - uvp, uvn - uvb + uvb - uvp), axis=-1)
        / n_steps
    )
    step_px = jnp.maximum(step_px, 1e-6)
    alpha = step_d / step_px
    samp = jnp.where(sub, 0.05, 0.5) * step_px**2
    var_obs = alpha**2 * (err + samp)
    ok = (
        jnp.isfinite(e0)
        & (e0 < cfg.max_ssd)
        & (e0 <= cfg.max_ssd_ratio * second)
        & (var_obs < cfg.max_var)
        & (d_obs > 0)
        & (valid | ((line_len >= cfg.min_new_line_px) & interior1))
        & jnp.isfinite(d_obs)
        & jnp.isfinite(var_obs)
    )
    return jnp.where(ok, d_obs, 0.0), jnp.where(ok, var_obs, 0.0), ok


def fuse(dmap: DepthMap, obs: StereoObservation, cfg: MappingConfig) -> DepthMap:
    """Kalman fusion of observations; creates estimates where none existed; gates outliers."""
    var_prior = dmap.var * cfg.var_inc
    diff2 = (obs.idepth - dmap.idepth) ** 2
    inlier = diff2 <= cfg.outlier_chi2 * (var_prior + obs.var)
    upd = dmap.valid & obs.ok & inlier
    out = dmap.valid & obs.ok & ~inlier
    new = ~dmap.valid & obs.ok
    s = jnp.where(upd, var_prior + obs.var, 1.0)
    d_upd = (obs.var * dmap.idepth + var_prior * obs.idepth) / s
    v_upd = var_prior * obs.var / s
    idepth = jnp.where(upd, d_upd, jnp.where(new, obs.idepth, dmap.idepth))
    var = jnp.where(upd, v_upd, jnp.where(new, obs.var, dmap.var))
    validity = dmap.validity + jnp.where(upd, cfg.validity_gain, 0.0)
    validity = jnp.where(out, validity - cfg.validity_loss, validity)
    validity = jnp.where(new, cfg.validity_gain, jnp.minimum(validity, cfg.validity_max))
    valid = (dmap.valid | new) & (validity >= 0)
    var = jnp.minimum(var, cfg.max_var)
    return DepthMap(
        dmap.image,
        jnp.where(valid, idepth, 0.0),
        jnp.where(valid, var, 0.0),
        valid,
        jnp.where(valid, validity, 0.0),
    )


def _neighbours(x: jax.Array, r: int = 2) -> jax.Array:
    """(H, W, (2r+1)^2 - 1) stack of the 5x5 neighbours (zero padding), centre excluded."""
    H, W = x.shape
    p = jnp.pad(x, r)
    out = [
        p[r + dy : r + dy + H, r + dx : r + dx + W]
        for dy in range(-r, r + 1)
        for dx in range(-r, r + 1)
        if (dy, dx) != (0, 0)
    ]
    return jnp.stack(out, -1)


def regularise(dmap: DepthMap, cfg: MappingConfig) -> DepthMap:
    """Outlier removal, light smoothing and hole filling over 5x5 neighbourhoods.

    * a valid pixel with fewer than ``min_neighbours`` valid neighbours is removed;
    * with ``smooth``, a valid pixel becomes the inverse-variance weighted mean of itself and
      the neighbours compatible with it (``diff^2 < var + var_n``); its variance is kept;
    * an invalid high-gradient pixel with at least ``fill_min`` valid neighbours gets their
      inverse-variance weighted mean and mean variance.
    """
    v = dmap.valid
    nv = _neighbours(v.astype(jnp.float32)) > 0
    nd = _neighbours(dmap.idepth)
    nvar = _neighbours(dmap.var)
    count = jnp.sum(nv, -1)
    keep = v & (count >= cfg.min_neighbours)
    iw = jnp.where(nv, 1.0 / jnp.maximum(nvar, 1e-12), 0.0)
    idepth = dmap.idepth
    if cfg.smooth:
        comp = nv & ((nd - idepth[..., None]) ** 2 < nvar + dmap.var[..., None])
        wc = jnp.where(comp, iw, 0.0)
        w0 = jnp.where(v, 1.0 / jnp.maximum(dmap.var, 1e-12), 0.0)
        sm = (w0 * idepth + jnp.sum(wc * nd, -1)) / jnp.maximum(w0 + jnp.sum(wc, -1), 1e-20)
        idepth = jnp.where(keep, sm, idepth)
    fill = ~v & (count >= cfg.fill_min) & gradient_mask(dmap.image, cfg.min_grad)
    fd = jnp.sum(iw * nd, -1) / jnp.maximum(jnp.sum(iw, -1), 1e-20)
    fv = jnp.sum(jnp.where(nv, nvar, 0.0), -1) / jnp.maximum(count, 1)
    valid = keep | fill
    return DepthMap(
        dmap.image,
        jnp.where(keep, idepth, jnp.where(fill, fd, 0.0)),
        jnp.where(keep, dmap.var, jnp.where(fill, fv, 0.0)),
        valid,
        jnp.where(keep, dmap.validity, jnp.where(fill, 0.0, 0.0)),
    )


def observe(
    dmap: DepthMap,
    image_cur: ArrayLike,
    T_cur_kf: ArrayLike,
    K: ArrayLike,
    config: MappingConfig | None = None,
) -> DepthMap:
    """One filter update of the keyframe map with a tracked current frame.

    Args:
      dmap: the keyframe's :class:`DepthMap`.
      image_cur: float32 (H, W) current grey image.
      T_cur_kf: float32 (4, 4) pose of the keyframe in the current frame (from tracking).
      K: (3, 3) intrinsics.

    Returns:
      The updated map (stereo search, Kalman fusion, regularisation).
    """
    cfg = config or MappingConfig()
    image_cur = jnp.asarray(image_cur, jnp.float32)
    T_cur_kf = jnp.asarray(T_cur_kf, jnp.float32)
    K = jnp.asarray(K, jnp.float32)
    obs = stereo_search(dmap, image_cur, T_cur_kf, K, cfg)
    return regularise(fuse(dmap, obs, cfg), cfg)


def project_map(
    dmap: DepthMap,
    T_new_kf: ArrayLike,
    K: ArrayLike,
    image_new: ArrayLike | None = None,
    *,
    config: MappingConfig | None = None,
    inflate: bool = False,
) -> DepthMap:
    """Carries the map into another frame: project each estimate, keep the nearest per pixel.

    Args:
      dmap: the keyframe's map.
      T_new_kf: (4, 4) pose of the keyframe in the new frame.
      K: (3, 3).
      image_new: optional (H, W) grey image of the new frame; when given, estimates whose
        intensity disagrees (LSD's good-pixel test) are dropped and it becomes the map image.
      inflate: multiply/add the propagation variance noise (used for a new keyframe).

    Returns:
      :class:`DepthMap` in the new frame; variance transported as ``var (d_new / d)^4``.
    """
    cfg = config or MappingConfig()
    T = jnp.asarray(T_new_kf, jnp.float32)
    K = jnp.asarray(K, jnp.float32)
    H, W = dmap.image.shape
    x, uv0 = _rays(K, H, W)
    d = jnp.where(dmap.valid, dmap.idepth, 1.0)
    q = jnp.einsum("ij,hwj->hwi", T[:3, :3], x, precision=_HI) + T[None, None, :3, 3] * d[..., None]
    front = q[..., 2] > 1e-6
    z = jnp.where(front, q[..., 2], 1.0)
    d_new = d / z  # 1 / Z_new = d / q_z
    u = K[0, 0] * q[..., 0] / z + K[0, 2]
    v = K[1, 1] * q[..., 1] / z + K[1, 2]
    ui = jnp.round(u)
    vi = jnp.round(v)
    ok = dmap.valid & front & (ui >= 0) & (ui <= W - 1) & (vi >= 0) & (vi <= H - 1)
    if image_new is not None:
        image_new = jnp.asarray(image_new, jnp.float32)
        uv = jnp.stack([u, v], -1)
        Iv, _ = bilinear_sample(image_new, uv)
        gxy, _ = bilinear_sample(image_gradients(image_new), uv)
        r2 = (Iv - dmap.image) ** 2
        ok = ok & (r2 < (50.0 / 255.0) ** 2 + 0.2 * jnp.sum(gxy * gxy, -1))
        image_out = image_new
    else:
        image_out = dmap.image
    idx = jnp.where(ok, vi.astype(jnp.int32) * W + ui.astype(jnp.int32), H * W).reshape(-1)
    dn = jnp.where(ok, d_new, -jnp.inf).reshape(-1)
    buf = jnp.full((H * W + 1,), -jnp.inf, jnp.float32).at[idx].max(dn)
    win = ok.reshape(-1) & (dn >= buf[idx])
    idx_w = jnp.where(win, idx, H * W)
    var_new = dmap.var * (d_new / d) ** 4
    if inflate:
        var_new = var_new * cfg.propagate_var_mul + cfg.propagate_var_add
    var_new = jnp.minimum(var_new, cfg.max_var).reshape(-1)

    def scatter(val, fill):
        return jnp.full((H * W + 1,), fill, val.dtype).at[idx_w].set(val)[: H * W].reshape(H, W)

    valid = scatter(win, False)
    return DepthMap(
        image_out,
        jnp.where(valid, scatter(d_new.reshape(-1), 0.0), 0.0),
        jnp.where(valid, scatter(var_new, 0.0), 0.0),
        valid,
        jnp.where(valid, scatter(dmap.validity.reshape(-1), 0.0), 0.0),
    )


def propagate(
    dmap: DepthMap,
    image_new: ArrayLike,
    T_new_kf: ArrayLike,
    K: ArrayLike,
    config: MappingConfig | None = None,
) -> DepthMap:
    """The map of a new keyframe: :func:`project_map` with the photometric check and variance
    inflation, restricted to high-gradient pixels of the new image, then :func:`regularise`.
    """
    cfg = config or MappingConfig()
    m = project_map(dmap, T_new_kf, K, image_new, config=cfg, inflate=True)
    keep = m.valid & gradient_mask(m.image, cfg.min_grad)
    m = DepthMap(
        m.image,
        jnp.where(keep, m.idepth, 0.0),
        jnp.where(keep, m.var, 0.0),
        keep,
        jnp.where(keep, m.validity, 0.0),
    )
    return regularise(m, cfg)
