"""Duality-based TV-L1 optical flow in JAX: jittable, vmappable, coarse to fine.

The algorithm of Zach, Pock and Bischof ("A duality based approach for realtime TV-L1 optical
flow", DAGM 2007) as written out by Sánchez, Meinhardt-Llopis and Facciolo ("TV-L1 Optical Flow
Estimation", IPOL 2013), with the median filtering of the flow between warps that OpenCV's
``DualTVL1OpticalFlow`` adds. Per scale, coarse to fine, and per warp:

1. warp ``I1`` and its centred gradient with the current flow ``u0`` (bilinear, border clamped)
   and linearise the residual ``rho(u) = I1(x + u0) + grad I1 . (u - u0) - I0``;
2. iterate (at most ``iterations`` times, or until the mean squared change of ``u`` is below
   ``epsilon**2`` px^2): the thresholding step ``v = TH(u)`` that solves the point-wise data
   term, the primal step ``u = v + theta div p`` and the dual step with its projection
   ``p = (p + tau/theta grad u) / (1 + tau/theta |grad u|)``;
3. 3x3 median filter of ``u`` (a min/max sorting network, not ``jnp.median``).

Units: the parameters have OpenCV's names and OpenCV's scale. Frames come in as float grey in
[0, 1] and are multiplied by 255 inside, so ``lambda_`` weighs residuals in grey levels 0..255
exactly as OpenCV's ``lambda`` does (scikit-image's ``attachment`` on [0, 1] images equals
``255 * lambda_``: its default 15 is ``lambda_ = 0.059``). ``epsilon`` is in pixels.

Everything runs a bounded number of iterations inside ``lax.while_loop``; under ``vmap`` the
loop runs until the slowest pair of the batch has converged and the others keep their values,
so batched and single results agree.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import ClassVar

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

from introspect_jax.configs import Config
from introspect_jax.flow.warp import pixel_coordinates, sample_clamped
from introspect_jax.image import rgb_to_grey

_GRAD_IS_ZERO = 1e-10  # |grad I1|^2 below this (grey levels^2) counts as no gradient (IPOL)


@dataclasses.dataclass(frozen=True)
class TVL1Config(Config):
    """TV-L1 parameters, named and scaled as OpenCV's ``DualTVL1OpticalFlow``.

    The defaults were chosen by measurement on 320x240 pairs (docs/flow.md, benchmarks/flow.py):
    OpenCV's own defaults (scale step 0.8, 10 x 30 iterations per warp) are slow and, at
    320x240, fail on large motions; a halving pyramid with fewer, converged iterations is both
    faster and more accurate there.
    """

    RANGES: ClassVar[dict[str, str]] = {
        "tau": "> 0",
        "lambda_": "> 0",
        "theta": "> 0",
        "nscales": ">= 1",
        "warps": ">= 1",
        "epsilon": ">= 0",
        "iterations": ">= 1",
        "scale_step": "(0, 1)",
        "min_size": ">= 2",
    }

    # Time step of the dual update; the scheme is stable for tau <= 0.25.
    tau: float = 0.25
    # Weight of the data term, for grey levels in 0..255 (OpenCV's scale). Smaller = smoother.
    lambda_: float = 0.15
    # Tightness of the coupling between u and the auxiliary field v.
    theta: float = 0.3
    # Largest number of pyramid levels (fewer if the coarsest would be below ``min_size``).
    nscales: int = 5
    # Warps (re-linearisations of the data term) per scale.
    warps: int = 5
    # Stop a warp's iterations once the mean squared change of u is below epsilon^2 (px^2);
    # 0 runs exactly ``iterations`` iterations.
    epsilon: float = 0.01
    # Largest number of primal-dual iterations per warp.
    iterations: int = 10
    # Size ratio between neighbouring pyramid levels, in (0, 1).
    scale_step: float = 0.5
    # 3x3 median filter of the flow after every warp (OpenCV: medianFiltering).
    median_filtering: bool = True
    # Smaller side of the coarsest level, pixels, at least this.
    min_size: int = 8

    def __post_init__(self):
        if not 0.0 < self.scale_step < 1.0:
            raise ValueError(f"TVL1Config.scale_step must be in (0, 1), got {self.scale_step}")
        for name in ("tau", "lambda_", "theta"):
            if not getattr(self, name) > 0:
                raise ValueError(f"TVL1Config.{name} must be > 0, got {getattr(self, name)}")
        for name in ("nscales", "warps", "iterations", "min_size"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"TVL1Config.{name} must be >= 1, got {getattr(self, name)}")
        if self.epsilon < 0:
            raise ValueError(f"TVL1Config.epsilon must be >= 0, got {self.epsilon}")


def to_grey(image: ArrayLike, name: str = "image") -> jax.Array:
    """(H, W) grey or (H, W, 3) RGB (float in [0, 1], or uint8) -> float32 (H, W) in [0, 1].

    RGB is converted by :func:`introspect_jax.image.rgb_to_grey` (BT.601 luma), traceably.
    """
    image = jnp.asarray(image)
    if image.dtype == jnp.uint8:
        image = image.astype(jnp.float32) / 255.0
    image = image.astype(jnp.float32)
    if image.ndim == 3 and image.shape[-1] == 3:
        image = rgb_to_grey(image)
    elif image.ndim == 3 and image.shape[-1] == 1:
        image = image[..., 0]
    if image.ndim != 2:
        raise ValueError(f"{name}: expected (H, W) grey or (H, W, 3) RGB, got {image.shape}")
    return image


# ---------------------------------------------------------------------------------------------
# Finite differences (IPOL's conventions: forward gradient zero on the last row / column, and
# the divergence is its negative adjoint).


def _forward_gradient(u: jax.Array) -> tuple[jax.Array, jax.Array]:
    zc = jnp.zeros_like(u[:, :1])
    zr = jnp.zeros_like(u[:1, :])
    ux = jnp.concatenate([u[:, 1:] - u[:, :-1], zc], axis=1)
    uy = jnp.concatenate([u[1:, :] - u[:-1, :], zr], axis=0)
    return ux, uy


def _divergence(px: jax.Array, py: jax.Array) -> jax.Array:
    zc = jnp.zeros_like(px[:, :1])
    zr = jnp.zeros_like(py[:1, :])
    pxm = jnp.concatenate([px[:, :-1], zc], axis=1)  # the last column of p never enters
    pym = jnp.concatenate([py[:-1, :], zr], axis=0)
    dx = pxm - jnp.concatenate([zc, pxm[:, :-1]], axis=1)
    dy = pym - jnp.concatenate([zr, pym[:-1, :]], axis=0)
    return dx + dy


def _centred_gradient(image: jax.Array) -> tuple[jax.Array, jax.Array]:
    p = jnp.pad(image, 1, mode="edge")
    gx = 0.5 * (p[1:-1, 2:] - p[1:-1, :-2])
    gy = 0.5 * (p[2:, 1:-1] - p[:-2, 1:-1])
    return gx, gy


def median3x3(u: ArrayLike) -> jax.Array:
    """3x3 median filter with the border replicated, by a min/max sorting network.

    Each column triple is sorted once (3 compare-exchanges); the median of the nine values is
    then ``med3(max3(lows), med3(mids), min3(highs))`` over the three columns, an exact identity
    for the median of a 3x3 window. Equals ``scipy.ndimage.median_filter(u, 3, mode="nearest")``.

    Args:
      u: float (H, W), or (H, W, C) filtered per channel.

    Returns:
      float, the shape and dtype of ``u``.
    """
    u = jnp.asarray(u)
    if u.ndim not in (2, 3):
        raise ValueError(f"median3x3: expected (H, W) or (H, W, C), got {u.shape}")
    p = jnp.pad(u, [(1, 1), (1, 1)] + [(0, 0)] * (u.ndim - 2), mode="edge")
    a, b, c = p[:-2, :], p[1:-1, :], p[2:, :]  # (H, W + 2): rows above, at, below
    lo, hi = jnp.minimum(a, b), jnp.maximum(a, b)
    mid = jnp.minimum(hi, c)
    hi = jnp.maximum(hi, c)
    lo, mid = jnp.minimum(lo, mid), jnp.maximum(lo, mid)

    def cols(v):
        return v[:, :-2], v[:, 1:-1], v[:, 2:]

    l0, l1, l2 = cols(lo)
    m0, m1, m2 = cols(mid)
    h0, h1, h2 = cols(hi)
    max_lo = jnp.maximum(jnp.maximum(l0, l1), l2)
    min_hi = jnp.minimum(jnp.minimum(h0, h1), h2)
    med_mid = jnp.maximum(jnp.minimum(m0, m1), jnp.minimum(jnp.maximum(m0, m1), m2))
    return jnp.maximum(
        jnp.minimum(max_lo, med_mid), jnp.minimum(jnp.maximum(max_lo, med_mid), min_hi)
    )


# ---------------------------------------------------------------------------------------------
# The solver.


def pyramid_shapes(height: int, width: int, config: TVL1Config) -> list[tuple[int, int]]:
    """Level shapes, finest first: ``round(size * scale_step**s)``, smaller side >= min_size."""
    shapes = [(height, width)]
    for s in range(1, config.nscales):
        h = int(round(height * config.scale_step**s))
        w = int(round(width * config.scale_step**s))
        if min(h, w) < config.min_size or (h, w) == shapes[-1]:
            break
        shapes.append((h, w))
    return shapes


def _resize(image: jax.Array, shape: tuple[int, int]) -> jax.Array:
    # Linear with antialiasing: a triangle filter as wide as the step, then sampling.
    return jax.image.resize(image, shape, method="linear", antialias=True)


def _solve_warp(i0, i1, i1x, i1y, u, p, config: TVL1Config):
    """One warp: linearise at ``u`` and run the primal-dual iterations."""
    h, w = i0.shape
    xs, ys = pixel_coordinates(h, w)
    xw, yw = xs + u[..., 0], ys + u[..., 1]
    sampled = sample_clamped(jnp.stack([i1, i1x, i1y], axis=-1), xw, yw)
    # Points warped out of the image have no data: there the data term is switched off and
    # the flow follows from its neighbours through the TV term alone.
    inside = (xw >= 0) & (xw <= w - 1.0) & (yw >= 0) & (yw <= h - 1.0)
    i1w = sampled[..., 0]
    gx = jnp.where(inside, sampled[..., 1], 0.0)
    gy = jnp.where(inside, sampled[..., 2], 0.0)
    grad2 = gx * gx + gy * gy
    rho_c = jnp.where(inside, i1w - gx * u[..., 0] - gy * u[..., 1] - i0, 0.0)
    l_t = config.lambda_ * config.theta
    lt_grad2 = l_t * grad2
    inv_grad2 = jnp.where(grad2 > _GRAD_IS_ZERO, 1.0 / jnp.maximum(grad2, _GRAD_IS_ZERO), 0.0)
    taut = config.tau / config.theta
    theta = config.theta
    eps2 = float(config.epsilon) ** 2

    def body(state):
        n, _, u1, u2, p11, p12, p21, p22 = state
        rho = rho_c + gx * u1 + gy * u2
        coef = jnp.where(rho < -lt_grad2, l_t, jnp.where(rho > lt_grad2, -l_t, -rho * inv_grad2))
        v1 = u1 + coef * gx
        v2 = u2 + coef * gy
        n1 = v1 + theta * _divergence(p11, p12)
        n2 = v2 + theta * _divergence(p21, p22)
        err = jnp.mean((n1 - u1) ** 2 + (n2 - u2) ** 2)
        u1x, u1y = _forward_gradient(n1)
        u2x, u2y = _forward_gradient(n2)
        ng1 = 1.0 + taut * jnp.sqrt(u1x * u1x + u1y * u1y)
        ng2 = 1.0 + taut * jnp.sqrt(u2x * u2x + u2y * u2y)
        p11 = (p11 + taut * u1x) / ng1
        p12 = (p12 + taut * u1y) / ng1
        p21 = (p21 + taut * u2x) / ng2
        p22 = (p22 + taut * u2y) / ng2
        return n + 1, err, n1, n2, p11, p12, p21, p22

    def cond(state):
        return (state[0] < config.iterations) & (state[1] > eps2)

    state = (jnp.int32(0), jnp.float32(jnp.inf), u[..., 0], u[..., 1], *p)
    state = jax.lax.while_loop(cond, body, state)
    u = jnp.stack([state[2], state[3]], axis=-1)
    return u, tuple(state[4:])


@functools.partial(jax.jit, static_argnames=("config",))
def _solve_level(i0, i1, i1x, i1y, u, p, config: TVL1Config):
    """All warps of one level, each followed by the 3x3 median (a loop, not unrolled).

    Jitted on its own so that eager calls of :func:`tvl1` compile it once per level shape
    (under an outer ``jit`` or ``vmap`` it is inlined).
    """

    def one_warp(_, carry):
        u, p = _solve_warp(i0, i1, i1x, i1y, carry[0], carry[1], config)
        if config.median_filtering:
            u = median3x3(u)
        return u, p

    return jax.lax.fori_loop(0, config.warps, one_warp, (u, p))


def tvl1(frame0: ArrayLike, frame1: ArrayLike, *, config: TVL1Config | None = None) -> jax.Array:
    """Dense optical flow from ``frame0`` to ``frame1`` by duality-based TV-L1.

    Jittable with ``config`` static (``jax.jit(tvl1, static_argnames="config")``) and
    vmappable (:func:`tvl1_batch`).

    Args:
      frame0: float32 (H, W) grey in [0, 1], or (H, W, 3) RGB (converted to BT.601 luma);
        uint8 is accepted and scaled by 1/255.
      frame1: same shape as ``frame0``.
      config: the solver parameters; ``TVL1Config()`` if None.

    Returns:
      flow: float32 (H, W, 2), pixels, (dx, dy), such that
      ``frame1[y + dy, x + dx] ~ frame0[y, x]``.

    Raises:
      ValueError: on shapes that differ or are not images, and (for concrete inputs) on
        non-finite values.
    """
    config = TVL1Config() if config is None else config
    i0 = to_grey(frame0, "tvl1: frame0")
    i1 = to_grey(frame1, "tvl1: frame1")
    if i0.shape != i1.shape:
        raise ValueError(f"tvl1: frame0 {i0.shape} and frame1 {i1.shape} differ in shape")
    if min(i0.shape) < 2:
        raise ValueError(f"tvl1: frames must be at least 2x2 pixels, got {i0.shape}")
    for name, im in (("frame0", i0), ("frame1", i1)):
        if not isinstance(im, jax.core.Tracer) and not bool(jnp.all(jnp.isfinite(im))):
            raise ValueError(f"tvl1: {name} holds NaN or infinite values")
    i0 = i0 * 255.0
    i1 = i1 * 255.0

    shapes = pyramid_shapes(*i0.shape, config)
    pyr0, pyr1 = [i0], [i1]
    for shape in shapes[1:]:
        pyr0.append(_resize(pyr0[-1], shape))
        pyr1.append(_resize(pyr1[-1], shape))

    u = jnp.zeros((*shapes[-1], 2), jnp.float32)
    for level in range(len(shapes) - 1, -1, -1):
        l0, l1 = pyr0[level], pyr1[level]
        if u.shape[:2] != l0.shape:
            (hc, wc), (hf, wf) = u.shape[:2], l0.shape
            u = _resize(u, (hf, wf, 2))
            u = u * jnp.array([[[wf / wc, hf / hc]]], jnp.float32)
        l1x, l1y = _centred_gradient(l1)
        zeros = jnp.zeros(l0.shape, jnp.float32)
        p = (zeros, zeros, zeros, zeros)
        u, p = _solve_level(l0, l1, l1x, l1y, u, p, config)
    return u.astype(jnp.float32)


def tvl1_batch(
    frames0: ArrayLike, frames1: ArrayLike, *, config: TVL1Config | None = None
) -> jax.Array:
    """:func:`tvl1` vmapped over pairs: (B, H, W[, 3]) x 2 -> float32 (B, H, W, 2), pixels."""
    frames0 = jnp.asarray(frames0)
    frames1 = jnp.asarray(frames1)
    if frames0.shape != frames1.shape or frames0.ndim not in (3, 4):
        raise ValueError(
            f"tvl1_batch: expected two (B, H, W) or (B, H, W, 3) batches of equal shape, got "
            f"{frames0.shape} and {frames1.shape}"
        )
    return jax.vmap(functools.partial(tvl1, config=config))(frames0, frames1)
