"""Analytic ray casting of the forest in JAX: radiance, exact z-depth, surface class and instance.

Geometry: the ground plane ``z = 0``, trunks as capped cylinders (foot on the ground, leaning
axis, flat top), crowns and bushes as axis-aligned ellipsoids. The image is cut into vertical
strips; every pixel's ray is intersected in closed form with the ground and with its strip's
``max_trees`` trees and ``max_bushes`` bushes: the nearest ones whose angular extent overlaps the
strip (a fixed-size ``lax.top_k`` selection, so the cost does not grow with the forest's size),
one candidate at a time with a running minimum (``lax.scan``); the nearest hit wins. Shadows are
cast by the strip's ``max_shadow_trees`` nearest trees whose shadow crosses it.

This module is the renderer: :class:`RenderConfig`, :func:`intrinsics`, the device-side
:class:`Scene` (:func:`make_scene`), the per-strip candidate selection, :func:`render_view` /
:func:`view_renderer` / :func:`render_poses` and the stereo rig (:func:`stereo_poses`,
:func:`extension_intrinsics` for the columns stereo matching needs left of the frame). Below it,
imported one way: :mod:`introspect_jax.world.shading` (surface classes, palette, texturing and
lighting of the nearest hit), :mod:`introspect_jax.world.intersect` (ray-primitive intersection,
nearest hits, shadow transmittance) and :mod:`introspect_jax.world.noise` (value noise).

Conventions: pixel ``(u, v)`` (column, row) has its centre at integer coordinates (OpenCV); the
ray through it is ``R_w_c K^-1 (u, v, 1)``, so the ray parameter of a hit *is* its camera z-depth.
Depth is float32 metres, 0 for sky. Radiance is linear (HDR, float32 >= 0, the sun disk far above
1); :func:`introspect_jax.world.effects.to_display` turns it into an image in [0, 1].

Surface classes: :data:`SKY` 0, :data:`GROUND` 1, :data:`TRUNK` 2, :data:`CROWN` 3, :data:`BUSH` 4
(with :data:`SURFACE_NAMES`, defined in :mod:`introspect_jax.world.shading`, re-exported here).
Instance: tree index (trunk, crown) or bush index (bush) into the :class:`Forest`; -1 otherwise.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import ClassVar, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from introspect_jax.configs import Config
from introspect_jax.parallel import NO_LIBRARY_FUSIONS, pad_batch
from introspect_jax.world.forest import Forest, ForestConfig
from introspect_jax.world.intersect import _INF, _dot
from introspect_jax.world.shading import (
    BUSH,
    CROWN,
    GROUND,
    SKY,
    SURFACE_NAMES,
    TRUNK,
    Palette,
    _shade,
    palette,
)

__all__ = [
    "BUSH",
    "CROWN",
    "GROUND",
    "SKY",
    "SURFACE_NAMES",
    "TRUNK",
    "Palette",
    "RenderConfig",
    "Scene",
    "extension_intrinsics",
    "intrinsics",
    "make_scene",
    "palette",
    "render_poses",
    "render_view",
    "stereo_poses",
    "view_renderer",
]


@dataclasses.dataclass(frozen=True)
class RenderConfig(Config):
    """Renderer and camera-rig parameters."""

    RANGES: ClassVar[dict[str, str]] = {
        "max_trees": ">= 0",
        "max_bushes": ">= 0",
        "strip_px": ">= 1",
        "max_shadow_trees": ">= 0",
        "octaves": ">= 1",
        "hfov_deg": "(0, 180)",
        "baseline_m": "> 0",
        "sun_disk_deg": "> 0",
        "crown_extinction": ">= 0",
    }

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


# Smallest padded row count of a scene's trees and of its bushes. Every built-in forest preset
# at its default area (73-307 trees, 84-282 bushes) fits it, so a run over the presets compiles
# each renderer once per image size instead of once per power-of-two bucket (about 2.3 s per
# renderer and bucket at 160x120, three renderers per stereo sequence); the padding rows only
# enter the per-strip candidate selection (a few flops per row and strip, no pixel work).
SCENE_MIN_ROWS = 512


def _bucket(n: int, minimum: int) -> int:
    return max(minimum, 1 << max(0, int(np.ceil(np.log2(max(n, 1))))))


def make_scene(forest: Forest, forest_cfg: ForestConfig, render_cfg: RenderConfig) -> Scene:
    """Pads ``forest`` to power-of-two sizes (at least :data:`SCENE_MIN_ROWS` and the per-view
    counts) and puts it on device."""
    nt = _bucket(forest.num_trees, max(render_cfg.max_trees, SCENE_MIN_ROWS))
    nb = _bucket(forest.num_bushes, max(render_cfg.max_bushes, SCENE_MIN_ROWS))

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


# ----------------------------------------------------------------------------- strip selection


def _select(score, alive, k):
    """Indices (k,) of the k smallest finite scores, and whether each is a real candidate."""
    score = jnp.where(alive, score, _INF)
    neg, idx = jax.lax.top_k(-score, k)
    return idx, jnp.isfinite(neg)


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
def view_renderer(height: int, width: int, cfg: RenderConfig, *, library_fusions: bool = True):
    """``f(scene, T_w_c (B, 4, 4), K (3, 3)) -> dict of (B, ...)``: :func:`render_view` vmapped
    over poses and jitted once per (image size, config).

    ``library_fusions=False`` compiles the renderer with XLA:CPU's YNNPACK fusions off (its own
    loop emitters for every op, ``parallel.NO_LIBRARY_FUSIONS``). JAX 0.10 on CPU otherwise runs
    the many small reductions over 3-vectors (rays against axes, normals against the sun) as
    YNNPACK kernels, about 60 % of a frame: off, a 320x240 frame at batch 1 takes 27 ms instead
    of 47 on the project's CPU (no gain at batch 8 or for stereo pairs; benchmarks/render.py
    prints both). The images differ in their last bits (YNNPACK's sums of products are fused
    multiply-adds, XLA's own are not): at 320x240 98 % of the depths are bit-identical and all
    within 2e-4 relative, a few pixels in a million change surface at a silhouette, and texture
    or shadow values jump where a hit point crosses a noise cell or a shadow edge. Every
    pipeline (datasets, flights) keeps the default (True), the program its figures of record
    were rendered with: a closed-loop flight is chaotic in such bits (measured in
    docs/results.md, rendering). Other backends ignore the option.
    """
    single = functools.partial(render_view, height=height, width=width, cfg=cfg)
    options = None
    if not library_fusions and jax.default_backend() == "cpu":
        options = dict(NO_LIBRARY_FUSIONS)
    return jax.jit(jax.vmap(single, in_axes=(None, 0, None)), compiler_options=options)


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


def extension_intrinsics(K: np.ndarray, pad: int) -> np.ndarray:
    """``K`` float64 (3, 3) of the camera's image widened by ``pad`` columns on its left (same
    lens, a wider sensor): the principal point moves ``pad`` pixels right, so column ``pad + u``
    of the widened image is the camera's column ``u`` and its columns ``0 .. pad - 1`` see the
    scene just left of the frame. Rendering only those ``pad`` columns with it (width ``pad``)
    gives the extension alone (the stereo rig's matching extension,
    :func:`introspect_jax.world.simulate.iter_simulation`).

    Args:
      K: (3, 3) the camera's intrinsics, pixels. pad: columns added on the left (>= 0).
    """
    if int(pad) < 0:
        raise ValueError(f"extension_intrinsics: pad must be >= 0, got {pad}")
    K = np.array(K, np.float64)
    K[0, 2] += int(pad)
    return K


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
        chunk = pad_batch(chunk, batch)  # a fixed batch: one compilation
        res = fn(scene, jnp.asarray(chunk, jnp.float32), Kj)
        outs.append({k: np.asarray(v)[:n] for k, v in res.items()})
    out = {k: np.concatenate([o[k] for o in outs], 0) for k in outs[0]}
    return {k: v[0] for k, v in out.items()} if single else out
