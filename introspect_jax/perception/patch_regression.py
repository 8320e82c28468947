"""Perception system 3: non-linear depth regression on local patch features, with a
residual-variance model (random Fourier features + closed-form ridge regression).

Data contract: frames RGB float32 (H, W, 3) in [0, 1]; output inverse depth 1/m and its
variance 1/m^2 at (H, W), 0 where invalid.

Working resolution: frames are resized (bilinear, antialiased, on the device) to
``internal_size`` (80x60 by default); depth is regressed on a grid of cells of ``stride`` x
``stride`` internal pixels (40x30 cells by default) and the cell maps are upsampled bilinearly
to the sequence's size.

Features (:func:`patch_features`, F = 2 (14 + B) + 1 = 45 for B = 8 orientation bins), for each
cell (i, j), centred at internal pixel ``(r, c) = (stride i + stride // 2, stride j + stride //
2)`` (for an even window the window's centre is the cell's centre). Per-pixel maps: R, G, B, grey
``I`` (BT.601), ``I^2``, gradient magnitude ``|g|`` (central differences, edges replicated) and a
magnitude-weighted orientation histogram of B unsigned bins over [0, pi) with linear (soft)
binning. Each map is box-averaged over a ``k x k`` window (the in-image part; window rows
``r - k // 2 .. r - k // 2 + k - 1``) for each ``k`` in ``windows`` (two scales, 4 and 12 by
default). Per scale: the pooled grey at the 3x3 offsets ``(dr, dc) * k``, dr, dc in {-1, 0, 1}
(clamped to the image) -- the *patch intensities* (9); pooled R, G, B (3); the local standard
deviation ``sqrt(E[I^2] - E[I]^2)`` (1); pooled ``|g|`` (1); the pooled histogram divided by the
pooled ``|g|`` (B, an orientation distribution). Last: the cell's normalised row ``y = 2 (r_c /
(h - 1)) - 1`` in [-1, 1], with ``r_c = stride i + (stride - 1) / 2`` the cell's centre row.

Model: features are standardised (training mean and std), mapped through D random Fourier
features ``z(x) = sqrt(2 / D) cos(x W / l + b)``, ``W ~ N(0, 1)``, ``b ~ U[0, 2 pi)``, which
approximate the RBF kernel ``exp(-|x - x'|^2 / (2 l^2))`` (Rahimi & Recht 2007), with
``l = lengthscale * sqrt(F)``; the design row is ``[z(x), x (if include_linear), 1]``. The
inverse depth is a ridge regression on it, solved in closed form from the accumulated normal
equations, ``(sum_i w_i phi_i phi_i^T + alpha I) beta = sum_i w_i phi_i y_i`` with ``alpha =
ridge * sum_i w_i`` (:func:`ridge_solve`, ``jnp.linalg.solve``).

Variance: a second ridge on the same design fitted to ``log(r^2 + eps^2)`` of **out-of-fold**
residuals r (the training frames are split into two contiguous halves; each half's residuals come
from the mean fitted on the other half, so they are honest test errors, not in-sample ones).
For Gaussian residuals ``E[log r^2] = log sigma^2 + psi(1/2) + log 2 = log sigma^2 - 1.2704``,
so the predicted variance is ``exp(phi beta_v + 1.2704)``.

Supervision and valid mask: as for the depth CNN -- stereo depth (exact depth where a sequence
has none, or with ``supervision="exact"``), area-averaged in inverse depth onto the cells, valid
when at least ``min_valid_fraction`` of a cell has depth in [min_depth, max_depth]; at most
``max_train_cells`` valid cells (a random subset) are used. Predictions are valid where the
predicted depth lies in [min_depth, max_depth] (0.3-50 m by default).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from introspect_jax.configs import Config
from introspect_jax.data.sequence import Sequence
from introspect_jax.image import rgb_to_grey
from introspect_jax.perception.interface import FitInfo
from introspect_jax.perception.learned import (
    LearnedPerception,
    gather_training_frames,
    mask_output,
    resize_images,
    upsample_maps,
)

_HI = jax.lax.Precision.HIGHEST
# -(psi(1/2) + log 2): E[log chi^2_1] = -1.2704, so log sigma^2 = E[log r^2] + 1.2704.
LOG_CHI2_1_OFFSET = 1.2703628454614782


@dataclasses.dataclass(frozen=True)
class PatchRegressionConfig(Config):
    """Settings of :class:`PatchRegressionPerception` (CPU-sized default: fit ~10 s)."""

    RANGES: ClassVar[dict[str, str]] = {
        "internal_size": ">= 8",
        "stride": ">= 1",
        "windows": ">= 1",
        "orientation_bins": ">= 1",
        "num_fourier": ">= 0",
        "lengthscale": "> 0",
        "ridge": "> 0",
        "var_ridge": "> 0",
        "residual_eps": "> 0",
        "max_train_cells": ">= 1",
        "chunk": ">= 1",
        "min_depth": "> 0",
        "max_depth": "> 0",
        "min_valid_fraction": "[0, 1]",
        "infer_batch": ">= 1",
    }

    internal_size: tuple[int, int] = (80, 60)  # (width, height) features are computed at
    stride: int = 2  # cell side in internal pixels (the output grid is internal_size / stride)
    windows: tuple[int, ...] = (4, 12)  # box-pooling window sides of the scales, internal px
    orientation_bins: int = 8  # unsigned gradient orientation bins over [0, pi)
    num_fourier: int = 512  # D random Fourier features
    lengthscale: float = 0.5  # RBF lengthscale l in units of sqrt(F) standardised units
    include_linear: bool = True  # append the standardised features themselves to the design
    ridge: float = 1e-3  # alpha per unit sample weight, mean model
    var_ridge: float = 1e-3  # alpha per unit sample weight, log-variance model
    residual_eps: float = 1e-3  # 1/m, floor inside log(r^2 + eps^2)
    max_train_cells: int = 150_000  # random subset of valid training cells
    chunk: int = 8192  # design rows per accumulation step
    supervision: str = "stereo"  # "stereo" (exact depth where a sequence has none) or "exact"
    min_depth: float = 0.3  # metres; valid range of targets and of predictions
    max_depth: float = 50.0  # metres
    min_valid_fraction: float = 0.5  # of a cell's area, for a valid target
    infer_batch: int = 8  # frames per jitted inference call
    seed: int = 0  # Fourier features and the cell subset

    def __post_init__(self):
        # Sequences given as lists (JSON, keyword calls) become tuples: hashable, comparable.
        object.__setattr__(self, "internal_size", tuple(int(v) for v in self.internal_size))
        object.__setattr__(self, "windows", tuple(int(v) for v in self.windows))
        w, h = self.internal_size
        if w % self.stride or h % self.stride:
            raise ValueError(
                f"PatchRegressionConfig: internal_size {self.internal_size} must be a multiple "
                f"of stride {self.stride}"
            )
        if self.supervision not in ("stereo", "exact"):
            raise ValueError(
                f"PatchRegressionConfig.supervision must be 'stereo' or 'exact', "
                f"got {self.supervision!r}"
            )
        if not self.windows or any(k < 1 for k in self.windows):
            raise ValueError("PatchRegressionConfig.windows: need positive window sides")
        if not 0 < self.min_depth < self.max_depth:
            raise ValueError("PatchRegressionConfig: need 0 < min_depth < max_depth")

    @property
    def grid_size(self) -> tuple[int, int]:
        """(width, height) of the output cell grid."""
        w, h = self.internal_size
        return w // self.stride, h // self.stride

    @property
    def num_features(self) -> int:
        """F, the patch feature dimension."""
        return len(self.windows) * (14 + self.orientation_bins) + 1


# ---------------------------------------------------------------------------------------------
# Features.


def _box_mean(x: jax.Array, k: int) -> jax.Array:
    """Mean over the in-image part of a k x k window; rows r - k//2 .. r - k//2 + k - 1.

    Args:
      x: float32 (h, w, C).

    Returns:
      float32 (h, w, C).
    """
    h, w = x.shape[:2]
    lo, hi = k // 2, k - 1 - k // 2
    pad = ((lo, hi), (lo, hi), (0, 0))
    s = jax.lax.reduce_window(x, 0.0, jax.lax.add, (k, k, 1), (1, 1, 1), pad)
    # In-image pixel counts, separable and static (host-side, so XLA has nothing to fold).
    count = lambda m: np.minimum(np.arange(m) + hi, m - 1) - np.maximum(np.arange(m) - lo, 0) + 1
    n = (count(h)[:, None] * count(w)[None, :]).astype(np.float32)
    return s / n[:, :, None]


def pixel_maps(rgb: jax.Array, *, bins: int) -> jax.Array:
    """Per-pixel maps the features pool: R, G, B, I, I^2, |g|, B orientation-histogram bins.

    Args:
      rgb: float32 (h, w, 3) in [0, 1].
      bins: number of unsigned orientation bins over [0, pi).

    Returns:
      float32 (h, w, 6 + bins).
    """
    grey = rgb_to_grey(jnp.asarray(rgb))
    p = jnp.pad(grey, 1, mode="edge")
    gx = 0.5 * (p[1:-1, 2:] - p[1:-1, :-2])
    gy = 0.5 * (p[2:, 1:-1] - p[:-2, 1:-1])
    mag = jnp.sqrt(gx * gx + gy * gy)
    theta = jnp.mod(jnp.arctan2(gy, gx), jnp.pi)
    u = theta / jnp.pi * bins - 0.5
    lo = jnp.floor(u)
    frac = u - lo
    lo_i = jnp.mod(lo.astype(jnp.int32), bins)
    hi_i = jnp.mod(lo_i + 1, bins)
    hist = mag[..., None] * (
        (1.0 - frac)[..., None] * jax.nn.one_hot(lo_i, bins)
        + frac[..., None] * jax.nn.one_hot(hi_i, bins)
    )
    return jnp.concatenate(
        [rgb, grey[..., None], (grey * grey)[..., None], mag[..., None], hist], -1
    )


def patch_features(
    rgb: jax.Array, *, stride: int, windows: tuple[int, ...], bins: int
) -> jax.Array:
    """Patch features of one image at its cell grid (see the module docstring for the list).

    Args:
      rgb: float32 (h, w, 3) in [0, 1], h and w multiples of ``stride``.
      stride: cell side, pixels.
      windows: box window sides of the scales, pixels.
      bins: orientation bins.

    Returns:
      float32 (h // stride, w // stride, len(windows) * (14 + bins) + 1).
    """
    if rgb.ndim != 3 or rgb.shape[-1] != 3:
        raise ValueError(f"patch_features: expected (h, w, 3) RGB, got {rgb.shape}")
    h, w, _ = rgb.shape
    gh, gw = h // stride, w // stride
    maps = pixel_maps(rgb.astype(jnp.float32), bins=bins)
    rows = stride * jnp.arange(gh) + stride // 2
    cols = stride * jnp.arange(gw) + stride // 2
    feats = []
    for k in windows:
        pm = _box_mean(maps, k)
        at = lambda r, c, pm=pm: pm[r[:, None], c[None, :]]  # noqa: E731 - (gh, gw, C)
        centre = at(rows, cols)
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                r = jnp.clip(rows + dr * k, 0, h - 1)
                c = jnp.clip(cols + dc * k, 0, w - 1)
                feats.append(at(r, c)[..., 3:4])
        std = jnp.sqrt(jnp.maximum(centre[..., 4] - centre[..., 3] ** 2, 0.0))
        mag = centre[..., 5]
        feats += [centre[..., 0:3], std[..., None], mag[..., None]]
        feats.append(centre[..., 6:] / jnp.maximum(mag, 1e-6)[..., None])
    yc = (stride * jnp.arange(gh) + (stride - 1) / 2.0) / max(h - 1, 1) * 2.0 - 1.0
    feats.append(jnp.broadcast_to(yc[:, None, None], (gh, gw, 1)).astype(jnp.float32))
    return jnp.concatenate(feats, -1)


# ---------------------------------------------------------------------------------------------
# Random Fourier features and ridge regression.


def _lead(v: jax.Array, ndim: int) -> jax.Array:
    """A (K,) vector reshaped to broadcast over the last axis of an ndim array."""
    return v.reshape((1,) * (ndim - 1) + v.shape)


def rff_params(key: jax.Array, num_inputs: int, num_features: int, lengthscale: float):
    """``(omega float32 (F, D) = N(0, 1) / lengthscale, phase float32 (D,) in [0, 2 pi))``."""
    k1, k2 = jax.random.split(key)
    omega = jax.random.normal(k1, (num_inputs, num_features), jnp.float32) / lengthscale
    phase = jax.random.uniform(k2, (num_features,), jnp.float32, 0.0, 2.0 * jnp.pi)
    return omega, phase


def random_fourier_features(x: jax.Array, omega: jax.Array, phase: jax.Array) -> jax.Array:
    """``sqrt(2 / D) cos(x omega + phase)``: ``z(x) . z(x') ~ exp(-|x - x'|^2 / (2 l^2))``.

    Args:
      x: float32 (..., F).
      omega: float32 (F, D) from :func:`rff_params` (its lengthscale l).
      phase: float32 (D,).

    Returns:
      float32 (..., D).
    """
    d = omega.shape[1]
    proj = jnp.matmul(x, omega, precision=_HI)
    return math.sqrt(2.0 / d) * jnp.cos(proj + _lead(phase, proj.ndim))


def design(x_std: jax.Array, omega: jax.Array, phase: jax.Array, include_linear: bool) -> jax.Array:
    """Design rows ``[z(x), x (if include_linear), 1]`` of standardised features (..., F)."""
    parts = [random_fourier_features(x_std, omega, phase)]
    if include_linear:
        parts.append(x_std)
    parts.append(jnp.ones(x_std.shape[:-1] + (1,), x_std.dtype))
    return jnp.concatenate(parts, -1)


def ridge_solve(gram: jax.Array, rhs: jax.Array, alpha: jax.Array | float) -> jax.Array:
    """Solves ``(gram + alpha I) beta = rhs`` (``jnp.linalg.solve``).

    Args:
      gram: float32 (P, P) ``sum_i w_i phi_i phi_i^T``.
      rhs: float32 (P,) ``sum_i w_i phi_i y_i``.
      alpha: ridge penalty (sklearn's ``Ridge(alpha)`` with ``fit_intercept=False``).

    Returns:
      float32 (P,) coefficients.
    """
    p = gram.shape[0]
    return jnp.linalg.solve(gram + alpha * jnp.eye(p, dtype=gram.dtype), rhs)


def _chunks(a: jax.Array, chunk: int, fill=0.0) -> jax.Array:
    n = a.shape[0]
    m = -(-n // chunk) * chunk
    a = jnp.concatenate([a, jnp.full((m - n,) + a.shape[1:], fill, a.dtype)], 0)
    return a.reshape((m // chunk, chunk) + a.shape[1:])


def normal_equations(
    x_std: jax.Array,
    y: jax.Array,
    w: jax.Array,
    omega: jax.Array,
    phase: jax.Array,
    *,
    include_linear: bool,
    chunk: int,
) -> tuple[jax.Array, jax.Array]:
    """Accumulates weighted normal equations for K weightings of the rows, in chunks of rows.

    Args:
      x_std: float32 (n, F) standardised features.
      y: float32 (n,) targets.
      w: float32 (n, K) sample weights, one column per weighting (0 drops a row).

    Returns:
      ``(gram float32 (K, P, P) = sum_i w_ik phi_i phi_i^T, rhs float32 (K, P) =
      sum_i w_ik phi_i y_i)``, P = D (+ F) + 1.
    """

    def body(carry, rows):
        xs, ys, ws = rows
        phi = design(xs, omega, phase, include_linear)
        g = jnp.einsum("np,nk,nq->kpq", phi, ws, phi, precision=_HI)
        r = jnp.einsum("np,nk->kp", phi, ws * ys[:, None], precision=_HI)
        return (carry[0] + g, carry[1] + r), None

    p = omega.shape[1] + (x_std.shape[1] if include_linear else 0) + 1
    k = w.shape[1]
    init = (jnp.zeros((k, p, p), jnp.float32), jnp.zeros((k, p), jnp.float32))
    rows = (_chunks(x_std, chunk), _chunks(y, chunk), _chunks(w, chunk))
    return jax.lax.scan(body, init, rows)[0]


def fit_regressor(
    x: jax.Array,
    y: jax.Array,
    fold: jax.Array,
    key: jax.Array,
    *,
    num_fourier: int,
    lengthscale: float,
    include_linear: bool,
    ridge: float,
    var_ridge: float,
    residual_eps: float,
    chunk: int,
) -> tuple[dict[str, jax.Array], dict[str, jax.Array]]:
    """Fits the mean and log-variance ridge models (pure; jit with the keywords static).

    Two passes over the rows: the normal equations of both halves, then (per chunk) the
    out-of-fold residuals and the right-hand side of the log-variance model.

    Args:
      x: float32 (n, F) raw patch features of the valid training cells.
      y: float32 (n,) their target inverse depth, 1/m.
      fold: int32 (n,) 0 or 1, the cross-fitting half of each row.
      key: PRNG key for the Fourier features.

    Returns:
      ``(params, metrics)``: params ``feat_mean``, ``feat_std`` (F,), ``omega`` (F, D),
      ``phase`` (D,), ``coef``, ``var_coef`` (P,); metrics ``train_mae`` (in-sample) and
      ``oof_mae`` (out-of-fold), 1/m.
    """
    n, f = x.shape
    mu = jnp.mean(x, 0)
    sd = jnp.maximum(jnp.std(x, 0), 1e-6)
    xs = (x - mu[None]) / sd[None]
    omega, phase = rff_params(key, f, num_fourier, lengthscale * math.sqrt(f))
    w0 = (fold == 0).astype(jnp.float32)
    w = jnp.stack([w0, 1.0 - w0], 1)
    gram, rhs = normal_equations(xs, y, w, omega, phase, include_linear=include_linear, chunk=chunk)
    cnt = jnp.sum(w, 0)
    g_all, n_all = gram[0] + gram[1], cnt[0] + cnt[1]
    coef = ridge_solve(g_all, rhs[0] + rhs[1], ridge * n_all)
    coef0 = ridge_solve(gram[0], rhs[0], ridge * jnp.maximum(cnt[0], 1.0))
    coef1 = ridge_solve(gram[1], rhs[1], ridge * jnp.maximum(cnt[1], 1.0))
    # With one half empty there is no other-half model: use in-sample residuals.
    both = (cnt[0] > 0) & (cnt[1] > 0)
    coefs = jnp.stack([coef, coef0, coef1], 1)  # (P, 3)

    def body(carry, rows):
        xc, yc, fc, vc = rows
        phi = design(xc, omega, phase, include_linear)
        pr = jnp.matmul(phi, coefs, precision=_HI)  # (chunk, 3)
        r_in = yc - pr[:, 0]
        r_oof = yc - jnp.where(fc == 0, pr[:, 2], pr[:, 1])
        r = jnp.where(both, r_oof, r_in)
        t = jnp.log(r * r + residual_eps**2)
        d = jnp.matmul(phi.T, vc * t, precision=_HI)
        sums = jnp.stack([jnp.sum(vc * jnp.abs(r_in)), jnp.sum(vc * jnp.abs(r))])
        return (carry[0] + d, carry[1] + sums), None

    rows = (
        _chunks(xs, chunk),
        _chunks(y, chunk),
        _chunks(fold, chunk),
        _chunks(jnp.ones((n,)), chunk),
    )
    init = (jnp.zeros_like(coef), jnp.zeros((2,), jnp.float32))
    d, sums = jax.lax.scan(body, init, rows)[0]
    var_coef = ridge_solve(g_all, d, var_ridge * n_all)
    params = {
        "feat_mean": mu,
        "feat_std": sd,
        "omega": omega,
        "phase": phase,
        "coef": coef,
        "var_coef": var_coef,
    }
    metrics = {"train_mae": sums[0] / n, "oof_mae": sums[1] / n}
    return params, metrics


_fit_jit = jax.jit(
    fit_regressor,
    static_argnames=(
        "num_fourier",
        "lengthscale",
        "include_linear",
        "ridge",
        "var_ridge",
        "residual_eps",
        "chunk",
    ),
)


def predict_cells(
    params: dict[str, jax.Array], feats: jax.Array, *, include_linear: bool
) -> tuple[jax.Array, jax.Array]:
    """Inverse depth and variance of cells from their raw patch features.

    Args:
      params: from :func:`fit_regressor`.
      feats: float32 (..., F).

    Returns:
      ``(idepth float32 (...,) 1/m, var float32 (...,) 1/m^2)``.
    """
    xs = (feats - _lead(params["feat_mean"], feats.ndim)) / _lead(params["feat_std"], feats.ndim)
    phi = design(xs, params["omega"], params["phase"], include_linear)
    mean = jnp.matmul(phi, params["coef"], precision=_HI)
    log_var = jnp.matmul(phi, params["var_coef"], precision=_HI) + LOG_CHI2_1_OFFSET
    return mean, jnp.exp(jnp.clip(log_var, -30.0, 10.0))


# ---------------------------------------------------------------------------------------------
# The estimator.


@functools.partial(jax.jit, static_argnames="cfg")
def batch_features(rgb: jax.Array, *, cfg: PatchRegressionConfig) -> jax.Array:
    """Patch features of a batch of frames.

    Args:
      rgb: float32 (N, H, W, 3) in [0, 1], any size (resized to ``cfg.internal_size``).
      cfg: :class:`PatchRegressionConfig` (static).

    Returns:
      float32 (N, gh, gw, F) at the cell grid ``cfg.grid_size``.
    """
    small = resize_images(jnp.asarray(rgb, jnp.float32), cfg.internal_size)
    fn = lambda im: patch_features(  # noqa: E731
        im, stride=cfg.stride, windows=tuple(cfg.windows), bins=cfg.orientation_bins
    )
    return jax.vmap(fn)(small)


@functools.partial(jax.jit, static_argnames=("cfg", "size"))
def infer(params, rgb: jax.Array, *, cfg: PatchRegressionConfig, size: tuple[int, int]):
    """Masked inverse depth and variance of a batch of frames.

    Args:
      params: from :func:`fit_regressor`.
      rgb: float32 (B, H, W, 3) in [0, 1].
      cfg: :class:`PatchRegressionConfig` (static).
      size: output (width, height).

    Returns:
      ``(idepth float32 (B, height, width) 1/m, var float32 (B, height, width) 1/m^2)``, 0
      outside [min_depth, max_depth].
    """
    mean, var = predict_cells(
        params, batch_features(rgb, cfg=cfg), include_linear=cfg.include_linear
    )
    mean, var = upsample_maps(mean, size), upsample_maps(var, size)
    return mask_output(mean, var, min_depth=cfg.min_depth, max_depth=cfg.max_depth)


class PatchRegressionPerception(LearnedPerception):
    """The patch-feature RFF ridge regressor as a :class:`~introspect_jax.perception.interface.Perception`.

    ``fit(train_sequences)`` (or ``load(path)``) first, then ``run(sequence)``.
    """

    name = "patch_regression"
    infer = staticmethod(infer)

    def __init__(self, config: PatchRegressionConfig | None = None):
        super().__init__(config if config is not None else PatchRegressionConfig())

    def features(self, rgb: jax.Array) -> jax.Array:
        """Patch features of a batch: float32 (N, H, W, 3) -> (N, gh, gw, F) (resized first)."""
        return batch_features(rgb, cfg=self.config)

    def _abstract_params(self):
        cfg = self.config
        f, d = cfg.num_features, cfg.num_fourier
        p = d + (f if cfg.include_linear else 0) + 1
        s = lambda *shape: jax.ShapeDtypeStruct(shape, jnp.float32)  # noqa: E731
        return {
            "feat_mean": s(f),
            "feat_std": s(f),
            "omega": s(f, d),
            "phase": s(d),
            "coef": s(p),
            "var_coef": s(p),
        }

    def fit(self, train_sequences, *, progress: bool = True) -> FitInfo:
        """Fits the regressor on every frame of ``train_sequences`` (one image size).

        Args:
          train_sequences: a :class:`Sequence` or an iterable of them.
          progress: unused (the fit is two passes of a few seconds); kept for the interface.

        Returns:
          :class:`FitInfo` with ``metrics`` ``train_mae``, ``oof_mae`` (1/m, on the training
          cells; out-of-fold for the second), ``num_cells``, ``sources``.
        """
        del progress
        cfg = self.config
        t0 = time.perf_counter()
        if isinstance(train_sequences, Sequence):
            train_sequences = [train_sequences]
        rgb, target, valid, sources = gather_training_frames(
            train_sequences,
            target_size=cfg.grid_size,
            supervision=cfg.supervision,
            min_depth=cfg.min_depth,
            max_depth=cfg.max_depth,
            min_valid_fraction=cfg.min_valid_fraction,
        )
        m = len(rgb)
        bs = 32
        feats = np.concatenate(
            [np.asarray(self.features(jnp.asarray(rgb[s : s + bs]))) for s in range(0, m, bs)], 0
        )
        fr, ii, jj = np.nonzero(valid)
        rng = np.random.default_rng(cfg.seed)
        if len(fr) > cfg.max_train_cells:
            pick = np.sort(rng.choice(len(fr), cfg.max_train_cells, replace=False))
            fr, ii, jj = fr[pick], ii[pick], jj[pick]
        x = feats[fr, ii, jj]
        y = target[fr, ii, jj]
        fold = (fr >= m / 2).astype(np.int32) if m > 1 else np.zeros(len(fr), np.int32)
        params, metrics = _fit_jit(
            jnp.asarray(x),
            jnp.asarray(y),
            jnp.asarray(fold),
            jax.random.key(cfg.seed, impl="rbg"),  # threefry compiles slowly on XLA:CPU
            num_fourier=cfg.num_fourier,
            lengthscale=cfg.lengthscale,
            include_linear=cfg.include_linear,
            ridge=cfg.ridge,
            var_ridge=cfg.var_ridge,
            residual_eps=cfg.residual_eps,
            chunk=cfg.chunk,
        )
        params = jax.device_get(params)
        if not all(np.all(np.isfinite(v)) for v in params.values()):
            raise FloatingPointError("patch_regression fit: non-finite coefficients")
        self._set_params(params)
        return FitInfo(
            seconds=time.perf_counter() - t0,
            num_frames=m,
            num_pixels=int(valid.sum()),
            metrics={
                **{k: float(v) for k, v in metrics.items()},
                "num_cells": len(fr),
                "sources": sources,
            },
        )


__all__ = [
    "PatchRegressionConfig",
    "PatchRegressionPerception",
    "batch_features",
    "infer",
    "design",
    "fit_regressor",
    "normal_equations",
    "patch_features",
    "pixel_maps",
    "predict_cells",
    "random_fourier_features",
    "rff_params",
    "ridge_solve",
]
