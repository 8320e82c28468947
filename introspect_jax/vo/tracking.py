"""Direct image alignment on SE(3) (LSD-SLAM's tracker), coarse to fine, batched by ``vmap``.

``align`` estimates ``T_cur_ref`` (maps reference-frame points into the current frame) from a
reference grey image with (semi-dense) inverse depth and a current grey image, by
Levenberg-Marquardt on the photometric error of high-gradient reference pixels, Huber IRLS
weights on the variance-normalised residual, over an image pyramid. Every level runs a fixed
number of iterations (``lax.fori_loop``), so the function is a fixed-shape program that
``jit``s once and ``vmap``s over pairs (``align_batch``).

Data contract: images float32 (H, W) in [0, 1], H and W divisible by ``2 ** (num_levels - 1)``;
inverse depth float32 (H, W), 1/m, 0 (or NaN) where unknown; variance (H, W), 1/m^2; ``K``
(3, 3) pixels; poses float32 (4, 4).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike
from jaxlie import SE3

from introspect_jax.configs import Config
from introspect_jax.geometry.camera import scale_intrinsics
from introspect_jax.vo import photometric as ph

_HI = jax.lax.Precision.HIGHEST


@dataclasses.dataclass(frozen=True)
class AlignConfig(Config):
    """Settings of :func:`align` (defaults follow LSD-SLAM, see shared/ANCHORS.md)."""

    # Pyramid levels (2x2 averaging); level 0 is full resolution.
    num_levels: int = 4
    # LM iterations per level, finest level first (run coarse to fine).
    iterations: tuple[int, ...] = (4, 6, 10, 20)
    # Point selection: the strongest-gradient pixel of every block x block cell, with the block
    # size per level chosen so that about this many cells cover the level (DSO uses ~2000).
    # 12000 (2x2 cells at 320x240) measured: forest-pair rotation errors 0.022-0.027 deg
    # against 0.034-0.057 with 1500-6000 (benchmarks/vo.py), at about 2.5x the time.
    points_per_level: int = 12000
    # Pyramid level on which the tracking-quality test is evaluated over all semi-dense pixels
    # (LSD-SLAM tests at its level 1 as well).
    quality_level: int = 1
    # Minimum gradient magnitude of a used pixel, intensity units per pixel (LSD: 5 / 255).
    min_grad: float = 5.0 / 255.0
    # Photometric noise sigma_I, intensity units (LSD: 4 grey levels of 255).
    sigma_i: float = 4.0 / 255.0
    # Huber threshold on the variance-normalised residual (LSD-SLAM uses 3; 1.5 measured lower
    # errors on every benchmark pair, e.g. forest rotation 0.044 -> 0.038 deg at 1500 points).
    huber: float = 1.5
    # LM damping: initial lambda, factor on success, on failure, first nonzero value.
    lm_lambda0: float = 0.0
    lm_success: float = 0.5
    lm_fail: float = 2.0
    lm_lambda_min_fail: float = 0.2
    # LSD-SLAM "good pixel" test: r^2 < max_diff_constant + max_diff_grad_mult * |grad|^2.
    max_diff_constant: float = (50.0 / 255.0) ** 2
    max_diff_grad_mult: float = 0.2
    # Tracking-lost test: good / (good + bad) and good / image area (LSD: 0.5 and 0.04).
    min_good_ratio: float = 0.5
    min_good_area: float = 0.04
    # Fewer selected points than this on the finest level means "not converged".
    min_points: int = 50
    # Scale of the inverse-depth variance in the per-pixel weight (LSD-SLAM's var_weight).
    var_weight: float = 1.0
    # Inverse-depth variance assumed when ``idepth_var_ref`` is None, 1/m^2.
    default_idepth_var: float = 0.0

    def __post_init__(self):
        if not 0 <= self.quality_level < self.num_levels:
            raise ValueError(f"AlignConfig.quality_level must be in [0, {self.num_levels})")
        if len(self.iterations) != self.num_levels:
            raise ValueError(
                f"AlignConfig.iterations needs one entry per level ({self.num_levels}), "
                f"got {self.iterations}"
            )
        if self.points_per_level < 1:
            raise ValueError("AlignConfig.points_per_level must be >= 1")

    def block_size(self, height: int, width: int) -> int:
        """Selection block size of a (height, width) level: ~points_per_level cells."""
        return max(1, int(round(float(np.sqrt(height * width / self.points_per_level)))))


class AlignResult(NamedTuple):
    """Result of :func:`align` (a pytree; batched along a leading axis by ``align_batch``).

    Attributes:
      T_cur_ref: float32 (4, 4), maps reference-frame points into the current frame.
      cost: float32 (), mean Huber cost of the variance-normalised residual (finest level).
      good_ratio: float32 (), LSD-SLAM good / (good + bad) over the semi-dense reference pixels
        that land inside the current image (1 = all consistent).
      good_area: float32 (), good pixels / image area (LSD-SLAM's point-usage test).
      usage: float32 (), fraction of usable reference pixels that land inside the current image.
      converged: bool (), the tracking-lost test passed (enough points, ``good_ratio`` and
        ``good_area`` above their thresholds, finite pose).
      iterations: int32 (), number of accepted LM steps over all levels.
      num_points: int32 (), selected reference points on the finest level.
    """

    T_cur_ref: jax.Array
    cost: jax.Array
    good_ratio: jax.Array
    good_area: jax.Array
    usage: jax.Array
    converged: jax.Array
    iterations: jax.Array
    num_points: jax.Array


def _check_inputs(image_ref, idepth_ref, image_cur, K, idepth_var_ref, T_init, num_levels):
    if image_ref.ndim != 2:
        raise ValueError(f"image_ref: expected a grey (H, W) image, got shape {image_ref.shape}")
    H, W = image_ref.shape
    for name, x in (("idepth_ref", idepth_ref), ("image_cur", image_cur)):
        if x.shape != (H, W):
            raise ValueError(f"{name}: expected shape {(H, W)} like image_ref, got {x.shape}")
    if idepth_var_ref is not None and idepth_var_ref.shape != (H, W):
        raise ValueError(f"idepth_var_ref: expected shape {(H, W)}, got {idepth_var_ref.shape}")
    if K.shape != (3, 3):
        raise ValueError(f"K: expected (3, 3) intrinsics, got shape {K.shape}")
    if T_init is not None and T_init.shape != (4, 4):
        raise ValueError(f"T_init: expected a (4, 4) pose, got shape {T_init.shape}")
    m = 2 ** (num_levels - 1)
    if H % m or W % m:
        raise ValueError(
            f"image size {W}x{H} must be divisible by 2**(num_levels-1) = {m}; "
            "crop the images or lower AlignConfig.num_levels"
        )
    for name, x in (("image_ref", image_ref), ("image_cur", image_cur), ("K", K)):
        if not isinstance(x, jax.core.Tracer) and not bool(np.all(np.isfinite(np.asarray(x)))):
            raise ValueError(f"{name}: contains NaN or inf")


def _to_se3(T: jax.Array) -> jax.Array:
    """Projects a (4, 4) matrix to the nearest proper rigid transform (unit quaternion), so
    that rounding in composed poses never accumulates into a scale or shear."""
    return SE3.from_matrix(T).normalize().as_matrix().astype(T.dtype)


def _solve(H, g, lam):
    """Damped step ``(H + lam diag(H)) xi = -g``; zero where the system is singular."""
    Hd = (
        H
        + lam * jnp.diag(jnp.diag(H))
        + (1e-9 * (jnp.trace(H) + 1e-20)) * jnp.eye(6, dtype=H.dtype)
    )
    xi = jnp.linalg.solve(Hd, -g)
    return jnp.where(jnp.all(jnp.isfinite(xi)), xi, jnp.zeros_like(xi))


def _align_level(T, pts, cur_stack, K_l, iters, cfg: AlignConfig):
    """Fixed-count LM on one pyramid level; returns (T, accepted steps)."""
    ev = lambda T: ph.residuals(T, pts, cur_stack, K_l, sigma_i=cfg.sigma_i, huber=cfg.huber)

    def stats(res):
        n = jnp.sum(res.valid)
        H, g = ph.normal_equations(res)
        return H, g, jnp.sum(res.cost) / jnp.maximum(n, 1), n

    H, g, cost, n = stats(ev(T))

    def body(_, s):
        T, H, g, cost, n, lam, acc = s
        xi = _solve(H, g, lam)
        T_new = jnp.matmul(SE3.exp(xi).as_matrix().astype(T.dtype), T, precision=_HI)
        H2, g2, cost2, n2 = stats(ev(T_new))
        ok = (cost2 < cost) & (n2 >= 6) & jnp.all(jnp.isfinite(T_new)) & jnp.any(xi != 0)
        lam_ok = lam * cfg.lm_success
        lam_bad = jnp.where(lam == 0, cfg.lm_lambda_min_fail, lam * cfg.lm_fail)
        pick = lambda a, b: jnp.where(ok, a, b)
        return (
            pick(T_new, T),
            pick(H2, H),
            pick(g2, g),
            pick(cost2, cost),
            pick(n2, n),
            pick(lam_ok, lam_bad),
            acc + ok.astype(jnp.int32),
        )

    lam0 = jnp.asarray(cfg.lm_lambda0, jnp.float32)
    s = (T, H, g, cost, n, lam0, jnp.int32(0))
    s = jax.lax.fori_loop(0, iters, body, s)
    return s[0], s[6]


def _align(image_ref, idepth_ref, image_cur, K, idepth_var_ref, T_init, cfg: AlignConfig):
    f32 = jnp.float32
    image_ref = jnp.asarray(image_ref, f32)
    image_cur = jnp.asarray(image_cur, f32)
    K = jnp.asarray(K, f32)
    d = jnp.asarray(idepth_ref, f32)
    known = jnp.isfinite(d) & (d > 0)
    if idepth_var_ref is None:
        var = jnp.full_like(d, cfg.default_idepth_var)
    else:
        var = jnp.asarray(idepth_var_ref, f32)
        known = known & jnp.isfinite(var) & (var >= 0)
    d = jnp.where(known, d, 0.0)
    var = jnp.where(known, var * cfg.var_weight, 0.0)
    T = jnp.eye(4, dtype=f32) if T_init is None else _to_se3(jnp.asarray(T_init, f32))

    L = cfg.num_levels
    ref_pyr = ph.image_pyramid(image_ref, L)
    cur_pyr = ph.image_pyramid(image_cur, L)
    dep_pyr = ph.idepth_pyramid(d, var, L)
    accepted = jnp.int32(0)
    num_points = jnp.int32(0)
    for lvl in reversed(range(L)):
        K_l = scale_intrinsics(K, lvl)
        d_l, v_l = dep_pyr[lvl]
        pts = ph.select_points(
            ref_pyr[lvl], d_l, v_l, K_l, block=cfg.block_size(*d_l.shape), min_grad=cfg.min_grad
        )
        cur_stack = jnp.concatenate([cur_pyr[lvl][..., None], ph.image_gradients(cur_pyr[lvl])], -1)
        T, acc = _align_level(T, pts, cur_stack, K_l, cfg.iterations[lvl], cfg)
        accepted = accepted + acc
        if lvl == 0:
            num_points = jnp.sum(pts.mask).astype(jnp.int32)
            sel_pts, sel_stack = pts, cur_stack
        if lvl == cfg.quality_level:
            q_stack = cur_stack

    # Quality on all semi-dense pixels of one level (LSD-SLAM's good/bad counts).
    q = cfg.quality_level
    K_q = scale_intrinsics(K, q)
    dense = ph.dense_points(ref_pyr[q], *dep_pyr[q], K_q, min_grad=cfg.min_grad)
    res = ph.residuals(T, dense, q_stack, K_q, sigma_i=cfg.sigma_i, huber=cfg.huber)
    good = res.valid & (res.r**2 < cfg.max_diff_constant + cfg.max_diff_grad_mult * res.grad2)
    n_good = jnp.sum(good)
    n_valid = jnp.sum(res.valid)
    n_cand = jnp.sum(dense.mask)
    good_ratio = n_good / jnp.maximum(n_valid, 1)
    good_area = n_good / float(ref_pyr[q].size)
    usage = n_valid / jnp.maximum(n_cand, 1)
    res_sel = ph.residuals(T, sel_pts, sel_stack, K, sigma_i=cfg.sigma_i, huber=cfg.huber)
    cost = jnp.sum(res_sel.cost) / jnp.maximum(jnp.sum(res_sel.valid), 1)
    finite = jnp.all(jnp.isfinite(T))
    converged = (
        finite
        & (num_points >= cfg.min_points)
        & (n_valid > 0)
        & (good_ratio >= cfg.min_good_ratio)
        & (good_area >= cfg.min_good_area)
    )
    T = jnp.where(finite, _to_se3(T), jnp.eye(4, dtype=f32))
    return AlignResult(
        T_cur_ref=T,
        cost=cost.astype(f32),
        good_ratio=good_ratio.astype(f32),
        good_area=jnp.asarray(good_area, f32),
        usage=usage.astype(f32),
        converged=converged,
        iterations=accepted,
        num_points=num_points,
    )


_align_jit = jax.jit(_align, static_argnames=("cfg",))


def align(
    image_ref: ArrayLike,
    idepth_ref: ArrayLike,
    image_cur: ArrayLike,
    K: ArrayLike,
    *,
    idepth_var_ref: ArrayLike | None = None,
    T_init: ArrayLike | None = None,
    config: AlignConfig | None = None,
) -> AlignResult:
    """Direct SE(3) alignment of ``image_cur`` to a reference image with inverse depth.

    Args:
      image_ref: float32 (H, W) grey reference image in [0, 1].
      idepth_ref: float32 (H, W) inverse depth of the reference, 1/m; 0 or NaN where unknown.
      image_cur: float32 (H, W) grey current image in [0, 1].
      K: (3, 3) intrinsics, pixels.
      idepth_var_ref: optional float32 (H, W) inverse-depth variance, 1/m^2 (LSD-SLAM weights
        each pixel by ``1 / (sigma_I^2 + var (dr/dd)^2)``); None uses
        ``config.default_idepth_var``.
      T_init: optional (4, 4) initial ``T_cur_ref`` (identity when None).
      config: :class:`AlignConfig` (defaults when None).

    Returns:
      :class:`AlignResult`. On degenerate input (no textured pixel with depth) the pose stays
      at ``T_init``, ``converged`` is False and every field is finite.

    Works eagerly (dispatching to a cached ``jit``), inside ``jit`` and under ``vmap``.
    """
    cfg = config or AlignConfig()
    image_ref, idepth_ref, image_cur, K = map(jnp.asarray, (image_ref, idepth_ref, image_cur, K))
    var = None if idepth_var_ref is None else jnp.asarray(idepth_var_ref)
    T0 = None if T_init is None else jnp.asarray(T_init)
    _check_inputs(image_ref, idepth_ref, image_cur, K, var, T0, cfg.num_levels)
    return _align_jit(image_ref, idepth_ref, image_cur, K, var, T0, cfg)


def align_batch(
    images_ref: ArrayLike,
    idepths_ref: ArrayLike,
    images_cur: ArrayLike,
    K: ArrayLike,
    *,
    idepth_vars_ref: ArrayLike | None = None,
    T_init: ArrayLike | None = None,
    config: AlignConfig | None = None,
) -> AlignResult:
    """``vmap`` of :func:`align` over a batch of pairs.

    Args:
      images_ref, idepths_ref, images_cur: float32 (B, H, W).
      K: (3, 3) shared intrinsics or (B, 3, 3).
      idepth_vars_ref: optional (B, H, W).
      T_init: optional (B, 4, 4).
      config: :class:`AlignConfig`.

    Returns:
      :class:`AlignResult` with a leading batch axis B on every field.
    """
    cfg = config or AlignConfig()
    images_ref, idepths_ref, images_cur, K = map(
        jnp.asarray, (images_ref, idepths_ref, images_cur, K)
    )
    if images_ref.ndim != 3:
        raise ValueError(f"images_ref: expected (B, H, W), got shape {images_ref.shape}")
    k_axis = 0 if K.ndim == 3 else None
    var = None if idepth_vars_ref is None else jnp.asarray(idepth_vars_ref)
    T0 = None if T_init is None else jnp.asarray(T_init)
    return _align_batch_jit(images_ref, idepths_ref, images_cur, K, var, T0, cfg, k_axis)


def _align_batch(images_ref, idepths_ref, images_cur, K, var, T0, cfg, k_axis):
    fn = lambda a, b, c, k, v, t: align(a, b, c, k, idepth_var_ref=v, T_init=t, config=cfg)
    axes = (0, 0, 0, k_axis, None if var is None else 0, None if T0 is None else 0)
    return jax.vmap(fn, in_axes=axes)(images_ref, idepths_ref, images_cur, K, var, T0)


_align_batch_jit = jax.jit(_align_batch, static_argnames=("cfg", "k_axis"))
