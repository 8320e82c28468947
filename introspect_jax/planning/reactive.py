"""Reactive control from one image: visual features over a window grid and a ridge regressor.

The perception-and-policy half of Ross et al., "Learning Monocular Reactive UAV Control in
Cluttered Natural Environments" (ICRA 2013): each frame is described by hand-made features of
a grid of image windows, and a linear (ridge) regressor maps them to a lateral command. The
data collection (DAgger, a pilot's corrections) belongs to the caller.

Data contract:

* ``grey``: float32 (H, W) in [0, 1] (uint8 0..255 and RGB (H, W, 3) are accepted and made
  grey by :func:`introspect_jax.image.rgb_to_grey`, BT.601), any size: it is area-resized
  (:func:`introspect_jax.image.resize_area`, OpenCV ``INTER_AREA``) to ``cfg.size`` first.
* ``flow``: float32 (Hf, Wf, 2), pixels, (dx, dy), from the previous frame to this one (e.g.
  ``introspect_jax.flow.tvl1(previous, current)`` or OpenCV DIS), any size: it is area-resized
  to ``cfg.size`` and its components multiplied by ``w / Wf`` and ``h / Hf``, so the flow
  features are in pixels of the feature image. With the ``"flow"`` group disabled it is not
  read (``None`` is fine).

Below, ``I`` is the grey image at the feature size ``(w, h) = cfg.size``, pixel ``(x, y)`` =
(column, row), x right, y down. Every border is replicated (scipy's ``mode="nearest"``).

**Windows.** ``grid = (rows, cols)`` tiles the image into ``rows x cols`` windows of
``(h / rows) x (w / cols)`` pixels *without overlap* (the sizes must divide), numbered row by
row from the top left. Filters (gradients, smoothing, Laws' masks) run on the whole image, so a
window's pixels near its border see their neighbours; the per-window statistics use the
window's own pixels only.

**Gradients** (shared by the Radon and structure-tensor groups): central differences
``Ix = (I(x+1, y) - I(x-1, y)) / 2``, ``Iy = (I(x, y+1) - I(x, y-1)) / 2``, grey/px;
``g = sqrt(Ix^2 + Iy^2)``.

**Radon** (``2 * radon_angles`` per window). The Radon transform of ``g`` over the window at
the angles ``theta_a = a pi / A``, ``a = 0..A-1`` (``A = radon_angles``), by pixel-driven
linear binning. With pixel coordinates relative to the window centre,
``xc = x - (ww - 1) / 2``, ``yc = y - (hw - 1) / 2``, each pixel projects onto the normal
``(cos theta, sin theta)`` at ``t = xc cos theta + yc sin theta`` and spreads ``g`` over the
integer offsets ``s_k = k - ceil(r)`` (``r`` the window's half diagonal) with the triangle
weights ``max(0, 1 - |t - s_k|)`` (sum 1 per pixel):

    R(theta, s_k) = sum_p g(p) max(0, 1 - |t_p(theta) - s_k|)     (grey/px * px)
    L(theta, s_k) = the same sum with g = 1                        (the chord length, px)

``theta = 0`` integrates along image columns: a vertical edge (a tree trunk) is a peak of
``R(0, .)``. Normalised to line means, with ``L_min = min(hw, ww) / 2`` so that the short
chords in the window's corners do not dominate, per angle:

    radon_max(theta)  = max_k R(theta, s_k) / max(L(theta, s_k), L_min)
    radon_mean(theta) = mean over {k : L(theta, s_k) >= L_min} of R(theta, s_k) / L(theta, s_k)

both in grey/px: the mean gradient along the strongest line at that angle, and along all the
full chords (the window's edge density). Computed as one matrix product with a constant
(A * K, hw * ww) triangle-weight matrix (:func:`radon_matrix`).

**Structure tensor** (``orientation_bins + 2`` per window). Per pixel
``J = G_sigma * [[Ix^2, Ix Iy], [Ix Iy, Iy^2]]`` (``G_sigma`` a separable Gaussian of
``sigma`` px truncated at ``int(3 sigma + 0.5)`` px, normalised: scipy's ``gaussian_filter``
with ``truncate=3``), its eigenvalues ``lam1,2 = (Jxx + Jyy) / 2 +- c / 2`` with
``c = lam1 - lam2 = sqrt((Jxx - Jyy)^2 + 4 Jxy^2)`` and the dominant gradient orientation
``phi = atan2(2 Jxy, Jxx - Jyy) / 2 mod pi`` (the direction of lam1's eigenvector, measured
from +x towards +y; a vertical edge has ``phi = 0``, the same angle as its Radon peak). Per
window, a histogram of ``phi`` weighted by ``c`` over ``B = orientation_bins`` bins centred at
``k pi / B``, with circular linear (triangle) binning ``w_k(phi) = max(0, 1 - d_k)``,
``d_k`` the circular distance between ``phi B / pi`` and ``k`` (modulo ``B``), normalised to
sum to 1 (an orientation distribution, contrast-free):

    hist_k = sum_p c_p w_k(phi_p) / (sum_p c_p + N * 1e-12)

then ``sqrt(mean_p lam1)`` and ``sqrt(mean_p lam2)`` (grey/px: the square root brings the
squared gradients back to the units of the other groups).

**Laws' texture energy** (9 per window). From ``L5 = [1, 4, 6, 4, 1]``, ``E5 = [-1, -2, 0, 2,
1]``, ``S5 = [-1, 0, 2, 0, -1]``, ``R5 = [1, -4, 6, -4, 1]``, the 16 masks ``M_ab = a b^T``
(``a`` down the rows, ``b`` along the columns) are correlated with the image after removing a
``laws_mean`` x ``laws_mean`` box mean, ``F_ab = M_ab (x) (I - box * I)`` (:func:`laws_filter`).
Per window, the texture energy ``E_ab = mean_p |F_ab| / (|a|_1 |b|_1)`` (grey: the mean
absolute response in units of the mean-removed image), combined into Laws' 9 rotation
invariant measures, L5L5 left out: ``E5E5, S5S5, R5R5`` and ``(E_ab + E_ba) / 2`` for
``L5E5, L5S5, L5R5, E5S5, E5R5, S5R5`` (:data:`LAWS_MEASURES`).

**Optical flow** (5 per window). With ``m = |flow|`` (pixels of the feature image): ``min m``,
``max m``, ``mean m``, ``std m`` (the population standard deviation: in pixels, like the others;
the variance is its square) and ``mean dx`` (signed: positive when the scene moves right in the
image).

**Layout and scales.** ``frame_features`` returns float32 (D,): the windows in order, each the
enabled groups in :data:`GROUPS` order (names by :func:`feature_names`), no constant feature
(the regressor has its own bias). Every feature is a first-order quantity of the image: grey/px
(Radon, eigenvalues), a fraction in [0, 1] (orientation histogram), grey (Laws) or px of the
feature image (flow), so that at the default 160x120 they lie within [0, 1] but for the flow
(a few px); :func:`fit_ridge` standardises them anyway.

**Regressor.** :func:`fit_ridge` solves, in float64 NumPy on the host (an SVD of the
standardised training features: exact for any N, D, and one SVD serves every lambda in
:func:`choose_lambda`), ``min_w,b ||y - Z w - b||^2 + lam ||w||^2`` with
``Z = (X - mean) / scale`` (the training mean and standard deviation, 1 for a constant feature),
the bias not penalised: scikit-learn's ``Ridge(alpha=lam)`` on ``Z``. The fitted
:class:`RidgeModel` is a float32 pytree; :func:`predict` and :func:`lateral_command` are
jittable.

**Command.** :func:`lateral_command` is the regressor's output clipped to
``[-max_lateral, max_lateral]``, m/s, a velocity along the body x axis. The body frame is the
camera frame (``introspect_jax.planning.control``: x right, y down, z forward;
``body_to_world`` and the emergency directions use it), so **positive = right**; in the world
frame the velocity is ``control.camera_rotation(yaw) @ (v, 0, 0)``.

Everything but :func:`fit_ridge`, :func:`choose_lambda` and the cached host-side constants is
pure and jittable (``cfg`` static), and :func:`features_batch` is :func:`frame_features`
vmapped over a leading batch axis.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Sequence
from typing import ClassVar, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from introspect_jax.configs import Config
from introspect_jax.flow.tv_l1 import to_grey
from introspect_jax.image import resize_area

GROUPS = ("radon", "structure", "laws", "flow")
LAWS_VECTORS = {
    "L5": (1.0, 4.0, 6.0, 4.0, 1.0),
    "E5": (-1.0, -2.0, 0.0, 2.0, 1.0),
    "S5": (-1.0, 0.0, 2.0, 0.0, -1.0),
    "R5": (1.0, -4.0, 6.0, -4.0, 1.0),
}
_LAWS_NAMES = tuple(LAWS_VECTORS)
# Laws' 9 rotation-invariant measures (L5L5 left out): (a, b) averages E_ab and E_ba.
LAWS_MEASURES = (
    ("E5", "E5"),
    ("S5", "S5"),
    ("R5", "R5"),
    ("L5", "E5"),
    ("L5", "S5"),
    ("L5", "R5"),
    ("E5", "S5"),
    ("E5", "R5"),
    ("S5", "R5"),
)
FLOW_STATS = ("min", "max", "mean", "std", "mean_dx")
_HIST_EPS = 1e-12  # (grey/px)^2 per pixel: keeps a flat window's histogram at 0, not 0/0
_SVD_CUTOFF = 1e-15  # singular values at or below are dropped (scikit-learn's svd solver)
_HIGHEST = jax.lax.Precision.HIGHEST


@dataclasses.dataclass(frozen=True)
class ReactiveFeatureConfig(Config):
    """The per-frame features (module docstring).

    At the defaults, D = 15 windows x (32 + 10 + 9 + 5) = 840 features.
    """

    RANGES: ClassVar[dict[str, str]] = {
        "size": ">= 1",
        "grid": ">= 1",
        "radon_angles": ">= 1",
        "orientation_bins": ">= 2",
        "sigma": "> 0",
        "laws_mean": ">= 1",
    }

    # The image size the features are computed at, (width, height) pixels (OpenCV order);
    # frames and flow are area-resized to it. Must be divisible by the grid.
    size: tuple[int, int] = (160, 120)
    # The windows, (rows, cols): vertical x horizontal, tiling the image without overlap.
    grid: tuple[int, int] = (3, 5)
    # The feature groups computed, a subset of GROUPS (the output keeps GROUPS order).
    groups: tuple[str, ...] = GROUPS
    # Radon angles over [0, pi), a pi / radon_angles apart (16: 0 and 90 degrees included).
    radon_angles: int = 16
    # Structure-tensor orientation bins over [0, pi), centred at k pi / bins.
    orientation_bins: int = 8
    # Integration scale of the structure tensor (Gaussian standard deviation), pixels.
    sigma: float = 1.5
    # Side of the box mean removed before Laws' masks, pixels, odd (Laws' 15).
    laws_mean: int = 15

    def __post_init__(self):
        bad = [g for g in self.groups if g not in GROUPS]
        if bad or not self.groups or len(set(self.groups)) != len(self.groups):
            raise ValueError(
                f"ReactiveFeatureConfig.groups must be distinct names from {GROUPS}, "
                f"got {self.groups!r}"
            )
        if len(self.size) != 2 or len(self.grid) != 2:
            raise ValueError(
                f"ReactiveFeatureConfig.size and .grid are pairs, got {self.size}, {self.grid}"
            )
        (w, h), (rows, cols) = self.size, self.grid
        if h % rows or w % cols:
            raise ValueError(
                f"ReactiveFeatureConfig.grid {self.grid} (rows, cols) must divide size "
                f"{self.size} (width, height): windows are equal and do not overlap"
            )
        if self.laws_mean % 2 == 0:
            raise ValueError(f"ReactiveFeatureConfig.laws_mean must be odd, got {self.laws_mean}")

    @property
    def window(self) -> tuple[int, int]:
        """A window's (height, width), pixels of the feature image."""
        return self.size[1] // self.grid[0], self.size[0] // self.grid[1]

    def group_dims(self) -> dict[str, int]:
        """Features per window of each enabled group, in :data:`GROUPS` order."""
        dims = {
            "radon": 2 * self.radon_angles,
            "structure": self.orientation_bins + 2,
            "laws": len(LAWS_MEASURES),
            "flow": len(FLOW_STATS),
        }
        return {g: dims[g] for g in GROUPS if g in self.groups}


def feature_dim(cfg: ReactiveFeatureConfig = ReactiveFeatureConfig()) -> int:
    """D, the length of :func:`frame_features`' vector."""
    return cfg.grid[0] * cfg.grid[1] * sum(cfg.group_dims().values())


def feature_names(cfg: ReactiveFeatureConfig = ReactiveFeatureConfig()) -> tuple[str, ...]:
    """The D names, in layout order: ``"w{row},{col}/group/what"``."""
    per: list[str] = []
    if "radon" in cfg.groups:
        deg = [f"{180.0 * a / cfg.radon_angles:g}" for a in range(cfg.radon_angles)]
        per += [f"radon/max@{d}" for d in deg] + [f"radon/mean@{d}" for d in deg]
    if "structure" in cfg.groups:
        deg = [f"{180.0 * k / cfg.orientation_bins:g}" for k in range(cfg.orientation_bins)]
        per += [f"structure/hist@{d}" for d in deg] + ["structure/sqrt_lam1", "structure/sqrt_lam2"]
    if "laws" in cfg.groups:
        per += [f"laws/{a}{b}" for a, b in LAWS_MEASURES]
    if "flow" in cfg.groups:
        per += [f"flow/{s}" for s in FLOW_STATS]
    rows, cols = cfg.grid
    return tuple(f"w{r},{c}/{p}" for r in range(rows) for c in range(cols) for p in per)


# ---------------------------------------------------------------------------------------------
# Filters on the whole image (edge replicated).


def _shift_sum(x: jax.Array, taps: Sequence[float], axis: int) -> jax.Array:
    """Correlation of ``x`` along ``axis`` with ``taps`` (odd length), border replicated."""
    r = len(taps) // 2
    pad = [(0, 0)] * x.ndim
    pad[axis] = (r, r)
    p = jnp.pad(x, pad, mode="edge")
    n = x.shape[axis]
    out = None
    for i, t in enumerate(taps):
        if t == 0.0:
            continue
        term = t * jax.lax.slice_in_dim(p, i, i + n, axis=axis)
        out = term if out is None else out + term
    return out if out is not None else jnp.zeros_like(x)


def gradients(grey: ArrayLike) -> tuple[jax.Array, jax.Array]:
    """Central differences ``(Ix, Iy)`` float32 (H, W), grey/px, border replicated."""
    g = jnp.asarray(grey, jnp.float32)
    return _shift_sum(g, (-0.5, 0.0, 0.5), 1), _shift_sum(g, (-0.5, 0.0, 0.5), 0)


def gaussian_taps(sigma: float) -> tuple[float, ...]:
    """The normalised Gaussian of ``sigma`` px, radius ``int(3 sigma + 0.5)`` (scipy's)."""
    r = int(3.0 * float(sigma) + 0.5)
    x = np.arange(-r, r + 1, dtype=np.float64)
    k = np.exp(-0.5 * x * x / float(sigma) ** 2)
    return tuple((k / k.sum()).tolist())


def structure_tensor(grey: ArrayLike, sigma: float) -> jax.Array:
    """``J = G_sigma * [Ix^2, Ix Iy, Iy^2]``: float32 (H, W, 3) (Jxx, Jxy, Jyy), (grey/px)^2."""
    ix, iy = gradients(grey)
    prod = jnp.stack([ix * ix, ix * iy, iy * iy], axis=-1)
    taps = gaussian_taps(sigma)
    return _shift_sum(_shift_sum(prod, taps, 0), taps, 1)


def _eigen(J: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """``(lam1, lam2, c = lam1 - lam2, phi in (-pi/2, pi/2])`` of (..., 3) tensors."""
    jxx, jxy, jyy = J[..., 0], J[..., 1], J[..., 2]
    d = jxx - jyy
    c = jnp.sqrt(d * d + 4.0 * jxy * jxy)
    tr = jxx + jyy
    return 0.5 * (tr + c), jnp.maximum(0.5 * (tr - c), 0.0), c, 0.5 * jnp.arctan2(2.0 * jxy, d)


def tensor_eigen(J: ArrayLike) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Closed-form eigen-analysis of (..., 3) tensors (Jxx, Jxy, Jyy).

    Returns:
      ``(lam1, lam2, phi)`` float32 (...): the eigenvalues, ``lam1 >= lam2``, (grey/px)^2 (lam2
      clipped at 0, which it is up to rounding), and lam1's eigenvector direction in [0, pi),
      radians from +x towards +y (0 where ``J`` is isotropic).
    """
    lam1, lam2, _, phi = _eigen(jnp.asarray(J, jnp.float32))
    return lam1, lam2, jnp.mod(phi, jnp.pi)


def box_mean(grey: ArrayLike, size: int) -> jax.Array:
    """``size`` x ``size`` box mean (``size`` odd), border replicated: float32 (H, W)."""
    taps = (1.0 / size,) * size
    g = jnp.asarray(grey, jnp.float32)
    return _shift_sum(_shift_sum(g, taps, 0), taps, 1)


def laws_filter(grey: ArrayLike, mean_size: int) -> jax.Array:
    """Laws' 16 masks on the mean-removed image: float32 (H, W, 4, 4), grey.

    ``out[..., i, j]`` is the correlation of ``I - box_mean(I, mean_size)`` with
    ``outer(a_i, b_j)`` (``a_i`` down the rows), the vectors in :data:`LAWS_VECTORS` order
    (L5, E5, S5, R5); not normalised.
    """
    g = jnp.asarray(grey, jnp.float32)
    x = g - box_mean(g, mean_size)
    vecs = list(LAWS_VECTORS.values())
    rows = jnp.stack([_shift_sum(x, v, 0) for v in vecs], axis=-1)  # (H, W, 4): a down rows
    out = [_shift_sum(rows, v, 1) for v in vecs]  # each (H, W, 4) over a, b fixed
    return jnp.stack(out, axis=-1)


# ---------------------------------------------------------------------------------------------
# The Radon transform of a window.


@functools.lru_cache(maxsize=16)
def radon_matrix(height: int, width: int, n_angles: int) -> tuple[np.ndarray, np.ndarray]:
    """The pixel-driven linear Radon transform of a (height, width) window (module docstring).

    Returns:
      ``(P, L)``: P float32 (A, K, height * width), the triangle weight of each pixel (row-major)
      on each offset ``s_k = k - ceil(r)``, ``K = 2 ceil(r) + 1``; L float64 (A, K), the chord
      lengths ``P.sum(-1)``, px.
    """
    theta = np.arange(n_angles, dtype=np.float64) * np.pi / n_angles
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float64)
    xc = (xs - (width - 1) / 2.0).ravel()
    yc = (ys - (height - 1) / 2.0).ravel()
    k0 = math.ceil(math.hypot((width - 1) / 2.0, (height - 1) / 2.0))
    s = np.arange(-k0, k0 + 1, dtype=np.float64)
    t = np.cos(theta)[:, None] * xc[None, :] + np.sin(theta)[:, None] * yc[None, :]
    P = np.maximum(0.0, 1.0 - np.abs(t[:, None, :] - s[None, :, None]))
    return P.astype(np.float32), P.sum(-1)


def radon(image: ArrayLike, n_angles: int) -> jax.Array:
    """The Radon transform ``R(theta_a, s_k)`` of an (h, w) image: float32 (A, K), the line
    integrals (image units x px) at ``theta_a = a pi / A`` (:func:`radon_matrix`)."""
    image = jnp.asarray(image, jnp.float32)
    P, _ = radon_matrix(*image.shape, n_angles)
    return jnp.einsum("akp,p->ak", P, image.reshape(-1), precision=_HIGHEST)


@functools.lru_cache(maxsize=16)
def _radon_summary_weights(height: int, width: int, n_angles: int):
    """(1 / max(L, L_min), the mean weights over full chords), both float32 (A, K)."""
    _, L = radon_matrix(height, width, n_angles)
    l_min = 0.5 * min(height, width)
    full = L >= l_min
    inv_cap = 1.0 / np.maximum(L, l_min)
    mean_w = np.where(full, 1.0 / np.maximum(L, 1e-30), 0.0) / full.sum(-1, keepdims=True)
    return inv_cap.astype(np.float32), mean_w.astype(np.float32)


# ---------------------------------------------------------------------------------------------
# Per-window features.


def _windows(x: jax.Array, grid: tuple[int, int]) -> jax.Array:
    """(h, w, ...) -> (rows * cols, hw * ww, ...): the windows row by row, pixels row-major."""
    rows, cols = grid
    h, w = x.shape[:2]
    hw, ww = h // rows, w // cols
    rest = x.shape[2:]
    x = x.reshape((rows, hw, cols, ww) + rest)
    x = jnp.moveaxis(x, 2, 1)
    return x.reshape((rows * cols, hw * ww) + rest)


def _radon_features(mag: jax.Array, cfg: ReactiveFeatureConfig) -> jax.Array:
    hw, ww = cfg.window
    P, _ = radon_matrix(hw, ww, cfg.radon_angles)
    inv_cap, mean_w = _radon_summary_weights(hw, ww, cfg.radon_angles)
    R = jnp.einsum("akp,np->nak", P, _windows(mag, cfg.grid), precision=_HIGHEST)
    rmax = jnp.max(R * inv_cap[None], axis=-1)
    rmean = jnp.sum(R * mean_w[None], axis=-1)
    return jnp.concatenate([rmax, rmean], axis=-1)


def _structure_features(grey: jax.Array, cfg: ReactiveFeatureConfig) -> jax.Array:
    lam1, lam2, c, phi = _eigen(structure_tensor(grey, cfg.sigma))
    B = cfg.orientation_bins
    # The circular distance between u = phi B / pi in (-B/2, B/2] and the bin k in [0, B):
    # |u - k| < 3B/2, so it is min(|u - k|, |B - |u - k||), no modulo needed.
    u = phi * (B / jnp.pi)
    k = jnp.arange(B, dtype=jnp.float32).reshape((1, 1, B))
    d = jnp.abs(u[..., None] - k)
    d = jnp.minimum(d, jnp.abs(B - d))
    weights = c[..., None] * jnp.maximum(0.0, 1.0 - d)  # (h, w, B)
    hw, ww = cfg.window
    n = hw * ww
    total = jnp.sum(_windows(c, cfg.grid), axis=1, keepdims=True)  # (nw, 1)
    hist = jnp.sum(_windows(weights, cfg.grid), axis=1) / (total + n * _HIST_EPS)
    m1 = jnp.sqrt(jnp.mean(_windows(lam1, cfg.grid), axis=1))
    m2 = jnp.sqrt(jnp.mean(_windows(lam2, cfg.grid), axis=1))
    return jnp.concatenate([hist, m1[:, None], m2[:, None]], axis=-1)


def _laws_features(grey: jax.Array, cfg: ReactiveFeatureConfig) -> jax.Array:
    F = jnp.abs(laws_filter(grey, cfg.laws_mean))
    l1 = np.array([np.abs(v).sum() for v in LAWS_VECTORS.values()], np.float32)
    F = F * (1.0 / np.outer(l1, l1)).astype(np.float32)[None, None]
    E = jnp.mean(_windows(F, cfg.grid), axis=1)  # (nw, 4, 4)
    idx = {n: i for i, n in enumerate(_LAWS_NAMES)}
    cols = []
    for a, b in LAWS_MEASURES:
        i, j = idx[a], idx[b]
        cols.append(E[:, i, j] if i == j else 0.5 * (E[:, i, j] + E[:, j, i]))
    return jnp.stack(cols, axis=-1)


def _flow_features(flow: jax.Array, cfg: ReactiveFeatureConfig) -> jax.Array:
    f = _windows(flow, cfg.grid)  # (nw, n, 2)
    m = jnp.sqrt(f[..., 0] ** 2 + f[..., 1] ** 2)
    mean = jnp.mean(m, axis=1)
    std = jnp.sqrt(jnp.mean((m - mean[:, None]) ** 2, axis=1))
    stats = [jnp.min(m, axis=1), jnp.max(m, axis=1), mean, std, jnp.mean(f[..., 0], axis=1)]
    return jnp.stack(stats, axis=-1)


# ---------------------------------------------------------------------------------------------
# Entry points.


def _concrete(x) -> bool:
    return x is not None and not isinstance(x, jax.core.Tracer)


def _check_finite(name: str, x, *, batched: bool = False) -> None:
    """On concrete arrays only (eager calls): NaN or inf is a ValueError naming ``name`` (and
    the first bad frame of a batch)."""
    if not _concrete(x):
        return
    a = np.asarray(x)
    if not np.issubdtype(a.dtype, np.floating) or np.all(np.isfinite(a)):
        return
    where = ""
    if batched and a.ndim >= 1:
        bad = ~np.isfinite(a.reshape(a.shape[0], -1)).all(-1)
        where = f" (frame {int(np.argmax(bad))})"
    raise ValueError(f"{name}: contains NaN or inf{where}")


def _prepare(grey, flow, cfg: ReactiveFeatureConfig) -> tuple[jax.Array, jax.Array | None]:
    """Shape checks (static) and resizing to the feature size."""
    g = to_grey(grey, "grey")
    w, h = cfg.size
    g = resize_area(g, (w, h))
    if "flow" not in cfg.groups:
        return g, None
    if flow is None:
        raise ValueError("flow: required (float32 (H, W, 2), pixels) while 'flow' is in groups")
    f = jnp.asarray(flow)
    if f.ndim != 3 or f.shape[-1] != 2:
        raise ValueError(f"flow: expected float32 (H, W, 2) pixels (dx, dy), got shape {f.shape}")
    hf, wf = f.shape[:2]
    f = resize_area(f.astype(jnp.float32), (w, h))
    f = f * jnp.array([w / wf, h / hf], jnp.float32).reshape(1, 1, 2)
    return g, f


def _features(grey: jax.Array, flow: jax.Array | None, cfg: ReactiveFeatureConfig) -> jax.Array:
    parts = []
    if "radon" in cfg.groups or "structure" in cfg.groups:
        ix, iy = gradients(grey)
    if "radon" in cfg.groups:
        parts.append(_radon_features(jnp.sqrt(ix * ix + iy * iy), cfg))
    if "structure" in cfg.groups:
        parts.append(_structure_features(grey, cfg))
    if "laws" in cfg.groups:
        parts.append(_laws_features(grey, cfg))
    if "flow" in cfg.groups:
        parts.append(_flow_features(flow, cfg))
    per_window = jnp.concatenate(parts, axis=-1)  # (nw, F)
    return per_window.reshape(-1).astype(jnp.float32)


def frame_features(
    grey: ArrayLike,
    flow: ArrayLike | None,
    cfg: ReactiveFeatureConfig = ReactiveFeatureConfig(),
) -> jax.Array:
    """One frame's features (module docstring): float32 (D,), ``D = feature_dim(cfg)``.

    Args:
      grey: float32 (H, W) in [0, 1] (or uint8, or RGB (H, W, 3)), any size.
      flow: float32 (Hf, Wf, 2), pixels, (dx, dy), previous frame to this one; not read (may be
        None) when ``"flow"`` is not in ``cfg.groups``.
      cfg: the features; static under ``jax.jit``.

    Raises:
      ValueError: naming ``grey`` or ``flow``: a wrong shape (also under jit), NaN or inf (eager
        calls only: traced values are not inspected).
    """
    _check_finite("grey", grey)
    if "flow" in cfg.groups:
        _check_finite("flow", flow)
    g, f = _prepare(grey, flow, cfg)
    return _features(g, f, cfg)


def features_batch(
    grey: ArrayLike,
    flow: ArrayLike | None,
    cfg: ReactiveFeatureConfig = ReactiveFeatureConfig(),
) -> jax.Array:
    """:func:`frame_features` vmapped over frames: grey (N, H, W[, 3]), flow (N, Hf, Wf, 2) or
    None -> float32 (N, D)."""
    use_flow = "flow" in cfg.groups
    _check_finite("grey", grey, batched=True)
    if use_flow:
        _check_finite("flow", flow, batched=True)
    g = jnp.asarray(grey)
    if g.ndim not in (3, 4):
        raise ValueError(f"grey: expected a batch (N, H, W) or (N, H, W, 3), got shape {g.shape}")
    if g.ndim == 3 and g.shape[-1] == 3:
        raise ValueError(
            f"grey: shape {g.shape} reads as one RGB frame, not a batch of grey frames 3 pixels "
            "wide; give (N, H, W, 3) (or use frame_features)"
        )
    if not use_flow:
        return jax.vmap(lambda x: _features(*_prepare(x, None, cfg), cfg))(g)
    if flow is None:
        raise ValueError("flow: required (N, H, W, 2) while 'flow' is in groups")
    f = jnp.asarray(flow)
    if f.ndim != 4 or f.shape[0] != g.shape[0]:
        raise ValueError(f"flow: expected ({g.shape[0]}, H, W, 2) like grey, got shape {f.shape}")
    return jax.vmap(lambda x, y: _features(*_prepare(x, y, cfg), cfg))(g, f)


# ---------------------------------------------------------------------------------------------
# Ridge regression and the command.


class RidgeModel(NamedTuple):
    """A fitted ridge regressor (a pytree): ``y = ((x - mean) / scale) . w + b``.

    mean, scale float32 (D,) the training features' mean and standard deviation (1 for a
    constant feature); w float32 (D,); b float32 () (the training targets' mean).
    """

    mean: jax.Array
    scale: jax.Array
    w: jax.Array
    b: jax.Array


def _check_xy(X, y, xname: str, yname: str) -> tuple[np.ndarray, np.ndarray]:
    X = np.asarray(X, np.float64)
    y = np.asarray(y, np.float64)
    if X.ndim != 2 or X.shape[0] < 1:
        raise ValueError(f"{xname}: expected features (N, D), got shape {X.shape}")
    if y.shape != (X.shape[0],):
        raise ValueError(f"{yname}: expected targets ({X.shape[0]},), got shape {y.shape}")
    for name, a in ((xname, X), (yname, y)):
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name}: contains NaN or inf")
    return X, y


def _standardise(X: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The training mean and scale (the standard deviation; 1 for a constant feature, whose
    column of ``Z`` is then exactly 0: its float64 mean can differ from the value by an ulp,
    which would leave it a tiny weight), and ``Z``, float64."""
    mean = X.mean(0)
    std = X.std(0)
    const = std <= 1e-10 * (np.abs(mean) + 1e-30)
    scale = np.where(const, 1.0, std)
    Z = np.where(const[None], 0.0, (X - mean) / scale)
    return mean, scale, Z


def _ridge_path(
    Z: np.ndarray, yc: np.ndarray, lams: Sequence[float], scale: np.ndarray
) -> list[np.ndarray]:
    """Ridge weights of centred ``Z``, ``yc`` for each lambda, from one SVD (float64); a
    constant feature's (zero column, ``scale`` 1) weight is exactly 0, not the SVD's ~1e-16."""
    const = ~np.any(Z != 0.0, axis=0) & (scale == 1.0)
    U, s, Vt = np.linalg.svd(Z, full_matrices=False)
    uty = U.T @ yc
    keep = s > _SVD_CUTOFF
    out = []
    for lam in lams:
        d = np.where(keep, s / np.where(keep, s * s + lam, 1.0), 0.0)
        out.append(np.where(const, 0.0, Vt.T @ (d * uty)))
    return out


def _check_lam(lam, name: str = "lam") -> float:
    lam = float(lam)
    if not (lam >= 0.0 and math.isfinite(lam)):
        raise ValueError(f"{name}: the ridge penalty must be finite and >= 0, got {lam}")
    return lam


def fit_ridge(X: ArrayLike, y: ArrayLike, lam: float) -> RidgeModel:
    """Fits ``min ||y - Z w - b||^2 + lam ||w||^2`` on standardised features (host, float64).

    Args:
      X: float (N, D) training features.
      y: float (N,) targets (e.g. the pilot's lateral command, m/s).
      lam: the penalty, >= 0, on the standardised scale (scikit-learn's ``alpha``); 0 gives the
        minimum-norm least-squares fit.

    Returns:
      The :class:`RidgeModel`, float32.
    """
    X, y = _check_xy(X, y, "X", "y")
    lam = _check_lam(lam)
    mean, scale, Z = _standardise(X)
    ym = y.mean()
    (w,) = _ridge_path(Z, y - ym, [lam], scale)
    f32 = lambda a: jnp.asarray(np.asarray(a, np.float32))
    return RidgeModel(f32(mean), f32(scale), f32(w), f32(ym))


def predict(model: RidgeModel, X: ArrayLike) -> jax.Array:
    """The regressor's output: X float (..., D) -> float32 (...) (the targets' unit)."""
    X = jnp.asarray(X, jnp.float32)
    d = model.w.shape[-1]
    if X.ndim < 1 or X.shape[-1] != d:
        raise ValueError(f"X: expected features (..., {d}), got shape {X.shape}")
    lead = (1,) * (X.ndim - 1)
    Z = (X - model.mean.reshape(lead + (d,))) / model.scale.reshape(lead + (d,))
    return jnp.einsum("...d,d->...", Z, model.w, precision=_HIGHEST) + model.b


def choose_lambda(
    X_train: ArrayLike,
    y_train: ArrayLike,
    X_val: ArrayLike,
    y_val: ArrayLike,
    lams: Sequence[float],
) -> tuple[float, np.ndarray]:
    """Picks the ridge penalty with the least validation mean squared error (host, float64).

    Each lambda's model is :func:`fit_ridge`'s (one SVD serves them all), evaluated in float64
    on ``X_val``.

    Returns:
      ``(lam, errors)``: the chosen lambda (ties: the first in ``lams``) and float64
      (len(lams),) the validation MSEs, targets' unit squared.
    """
    X, y = _check_xy(X_train, y_train, "X_train", "y_train")
    Xv, yv = _check_xy(X_val, y_val, "X_val", "y_val")
    if Xv.shape[1] != X.shape[1]:
        raise ValueError(f"X_val: expected {X.shape[1]} features like X_train, got {Xv.shape[1]}")
    lams = [_check_lam(v, "lams") for v in lams]
    if not lams:
        raise ValueError("lams: give at least one penalty")
    mean, scale, Z = _standardise(X)
    ym = y.mean()
    ws = _ridge_path(Z, y - ym, lams, scale)
    Zv = (Xv - mean) / scale
    errors = np.array([np.mean((Zv @ w + ym - yv) ** 2) for w in ws])
    return lams[int(np.argmin(errors))], errors


def lateral_command(model: RidgeModel, features: ArrayLike, max_lateral: float) -> jax.Array:
    """The policy's command: :func:`predict` clipped to ``[-max_lateral, max_lateral]``.

    Args:
      model: the fitted :class:`RidgeModel`.
      features: float32 (D,) or (N, D), :func:`frame_features` of the current frame(s).
      max_lateral: the largest lateral speed, m/s, >= 0.

    Returns:
      float32 () or (N,), m/s along the body (camera) x axis: **positive = right**.
    """
    if _concrete(max_lateral) and not float(max_lateral) >= 0.0:
        raise ValueError(f"max_lateral: must be >= 0 m/s, got {max_lateral}")
    return jnp.clip(predict(model, features), -max_lateral, max_lateral)
