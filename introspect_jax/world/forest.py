"""Procedural forest: trunks (with lean), canopies, low vegetation, placed by a seeded Poisson process.

World frame (used by the whole ``world`` package): **z up**, ground plane ``z = 0``, x and y
horizontal (x east, y north), metres. Camera poses are ``T_w_c`` (TUM convention) with the
OpenCV camera frame (x right, y down, z forward).

A :class:`Forest` is a NamedTuple of float32 / int32 numpy arrays (a pytree), one row per tree
or bush; the renderer (:mod:`introspect_jax.world.render`) pads it and moves it to the device.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar, NamedTuple

import numpy as np

from introspect_jax.configs import Config

SEASONS = ("summer", "winter")
FOREST_PRESETS = ("low_density", "high_density", "summer", "winter")


@dataclasses.dataclass(frozen=True)
class ForestConfig(Config):
    """The world: tree placement, tree shapes, season (palette) and light.

    Presets (:meth:`preset`): ``low_density`` (1 tree per 12x12 m², summer), ``high_density``
    (1 per 6x6 m², summer), ``summer`` (1 per 8x8 m²) and ``winter`` (1 per 8x8 m², snow ground
    with little texture, snow-capped conifers, low sun).
    """

    RANGES: ClassVar[dict[str, str]] = {
        "density": ">= 0",
        "trunk_radius": "> 0",
        "trunk_height": "> 0",
        "max_lean_deg": "[0, 90)",
        "min_gap": ">= 0",
        "crown_base": ">= 0",
        "crown_radius": "> 0",
        "crown_aspect": "> 0",
        "bush_density": ">= 0",
        "bush_radius": "> 0",
        "sun_elevation_deg": "[-90, 90]",
        "sun_elevation_range": "[-90, 90]",
        "sun_intensity": ">= 0",
        "ambient": ">= 0",
        "fog_distance": "> 0",
    }

    # Trees per square metre of the Poisson process (before the hard-core spacing rule).
    density: float = 1.0 / 64.0
    # "summer" (leaf-litter ground, broadleaf crowns) or "winter" (snow, conifers).
    season: str = "summer"
    # Trunk radius range, metres (uniform).
    trunk_radius: tuple[float, float] = (0.1, 0.3)
    # Trunk height range (the trunk runs up into the crown), metres.
    trunk_height: tuple[float, float] = (8.0, 14.0)
    # Largest trunk lean from the vertical, degrees (uniform in [0, max], random direction).
    max_lean_deg: float = 8.0
    # Minimum free gap between two trunks at the ground, metres (hard-core Poisson thinning).
    min_gap: float = 0.5
    # Height of the crown's lowest point above the ground, metres (range).
    crown_base: tuple[float, float] = (4.0, 6.0)
    # Horizontal crown radius, metres (range); crowns are ellipsoids.
    crown_radius: tuple[float, float] = (1.5, 3.0)
    # Crown vertical semi-axis over horizontal radius (range); conifers are tall and narrow.
    crown_aspect: tuple[float, float] = (1.0, 1.6)
    # Low vegetation (bushes, ellipsoids resting on the ground) per square metre.
    bush_density: float = 1.0 / 40.0
    # Bush horizontal radius range, metres.
    bush_radius: tuple[float, float] = (0.25, 0.7)
    # Sun elevation above the horizon, degrees; None draws one from ``sun_elevation_range``
    # with the seed (varied light: a low sun shines into the camera and casts long shadows).
    sun_elevation_deg: float | None = None
    sun_elevation_range: tuple[float, float] = (15.0, 50.0)
    # Sun azimuth, degrees counter-clockwise from +x; None draws one from the seed.
    sun_azimuth_deg: float | None = None
    # Irradiance of direct sun on a surface facing it (linear radiance units).
    sun_intensity: float = 2.8
    # Sky (ambient) irradiance, linear units.
    ambient: float = 0.5
    # Distance at which fog (atmospheric haze) hides 63 % of a surface's colour, metres.
    fog_distance: float = 150.0

    def __post_init__(self):
        if self.season not in SEASONS:
            raise ValueError(f"ForestConfig.season: {self.season!r} not in {SEASONS}")
        if not self.density > 0:
            raise ValueError(f"ForestConfig.density must be > 0, got {self.density}")
        for name in ("trunk_radius", "trunk_height", "crown_base", "crown_radius", "bush_radius"):
            lo, hi = getattr(self, name)
            if not 0 <= lo <= hi:
                raise ValueError(f"ForestConfig.{name}: need 0 <= lo <= hi, got {(lo, hi)}")

    @classmethod
    def preset(cls, name: str, **overrides) -> ForestConfig:
        """One of :data:`FOREST_PRESETS`, with field ``overrides``."""
        if name not in FOREST_PRESETS:
            raise ValueError(f"unknown forest preset {name!r}; choose one of {FOREST_PRESETS}")
        base = {
            "low_density": dict(density=1.0 / 144.0),
            "high_density": dict(density=1.0 / 36.0),
            "summer": dict(density=1.0 / 64.0),
            "winter": dict(
                density=1.0 / 64.0,
                season="winter",
                crown_base=(3.0, 5.0),
                crown_radius=(1.2, 2.2),
                crown_aspect=(2.0, 3.0),
                bush_density=1.0 / 120.0,
                sun_elevation_range=(10.0, 25.0),
                sun_intensity=1.6,
                ambient=0.55,
                fog_distance=90.0,
            ),
        }[name]
        base.update(overrides)
        return cls(**base)


def resolve_forest_config(forest: ForestConfig | str | None) -> ForestConfig:
    """A :class:`ForestConfig` from a config, a preset name, or None (the ``summer`` preset)."""
    if forest is None:
        return ForestConfig.preset("summer")
    if isinstance(forest, str):
        return ForestConfig.preset(forest)
    if not isinstance(forest, ForestConfig):
        raise TypeError(f"forest: expected ForestConfig, preset name or None, got {forest!r}")
    return forest


class Forest(NamedTuple):
    """Geometry and per-object appearance of a forest; T trees, B bushes (numpy arrays).

    Attributes:
      trunk_base: float32 (T, 3) trunk foot on the ground (z = 0), metres, world frame.
      trunk_axis: float32 (T, 3) unit trunk direction (up, with lean).
      trunk_radius: float32 (T,) metres.
      trunk_height: float32 (T,) trunk length along its axis, metres (top cap there).
      crown_center: float32 (T, 3) crown ellipsoid centre, metres.
      crown_axes: float32 (T, 3) crown semi-axes (x, y, z), metres (axis aligned).
      bush_center: float32 (B, 3) metres.
      bush_axes: float32 (B, 3) semi-axes, metres.
      tree_tint: float32 (T, 3) per-tree colour multipliers (bark, leaves) around 1.
      bush_tint: float32 (B, 3) per-bush colour multipliers.
      sun_dir: float32 (3,) unit vector towards the sun, world frame.
    """

    trunk_base: np.ndarray
    trunk_axis: np.ndarray
    trunk_radius: np.ndarray
    trunk_height: np.ndarray
    crown_center: np.ndarray
    crown_axes: np.ndarray
    bush_center: np.ndarray
    bush_axes: np.ndarray
    tree_tint: np.ndarray
    bush_tint: np.ndarray
    sun_dir: np.ndarray

    @property
    def num_trees(self) -> int:
        return int(self.trunk_radius.shape[0])

    @property
    def num_bushes(self) -> int:
        return int(self.bush_center.shape[0])

    def select_trees(self, keep: np.ndarray) -> Forest:
        """The forest with only the trees where ``keep`` (bool (T,)) is True."""
        keep = np.asarray(keep, bool)
        return self._replace(
            trunk_base=self.trunk_base[keep],
            trunk_axis=self.trunk_axis[keep],
            trunk_radius=self.trunk_radius[keep],
            trunk_height=self.trunk_height[keep],
            crown_center=self.crown_center[keep],
            crown_axes=self.crown_axes[keep],
            tree_tint=self.tree_tint[keep],
        )

    def select_bushes(self, keep: np.ndarray) -> Forest:
        """The forest with only the bushes where ``keep`` (bool (B,)) is True."""
        keep = np.asarray(keep, bool)
        return self._replace(
            bush_center=self.bush_center[keep],
            bush_axes=self.bush_axes[keep],
            bush_tint=self.bush_tint[keep],
        )


def sun_direction(elevation_deg: float, azimuth_deg: float) -> np.ndarray:
    """Unit vector towards the sun, float32 (3,), world frame (z up)."""
    el, az = np.deg2rad(elevation_deg), np.deg2rad(azimuth_deg)
    return np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], np.float32)


def _hard_core(xy: np.ndarray, radius: np.ndarray, gap: float) -> np.ndarray:
    """Keeps points in order, dropping any closer than r_i + r_j + gap to a kept one (grid hash)."""
    cell = 2.0 * float(radius.max(initial=0.0)) + gap + 1e-6
    grid: dict[tuple[int, int], list[int]] = {}
    keep = np.zeros(len(xy), bool)
    for i, (x, y) in enumerate(xy):
        cx, cy = int(np.floor(x / cell)), int(np.floor(y / cell))
        ok = True
        for gx in (cx - 1, cx, cx + 1):
            for gy in (cy - 1, cy, cy + 1):
                for j in grid.get((gx, gy), ()):
                    if np.hypot(x - xy[j, 0], y - xy[j, 1]) < radius[i] + radius[j] + gap:
                        ok = False
                        break
                if not ok:
                    break
            if not ok:
                break
        if ok:
            keep[i] = True
            grid.setdefault((cx, cy), []).append(i)
    return keep


def _poisson_points(rng: np.random.Generator, density: float, cx: float, cy: float, half: float):
    """A homogeneous Poisson process of ``density`` per m² in the square ``(cx, cy) ± half``.

    Returns float64 (n, 2) points (x, y); the count, then all x, then all y are drawn from ``rng``.
    """
    n = int(rng.poisson(density * (2.0 * half) ** 2))
    x = rng.uniform(cx - half, cx + half, n)
    y = rng.uniform(cy - half, cy + half, n)
    return np.stack([x, y], axis=-1).reshape(n, 2)


def generate_forest(
    cfg: ForestConfig, rng: np.random.Generator, *, center=(0.0, 0.0), half_size: float = 60.0
) -> Forest:
    """Samples a forest in the square ``center ± half_size`` (metres).

    Tree feet are a homogeneous Poisson process of intensity ``cfg.density`` thinned so that
    trunks keep ``cfg.min_gap`` apart; bushes are an independent Poisson process.

    Args:
      cfg: the forest parameters.
      rng: numpy Generator (the only source of randomness: same state, same forest).
      center: (x, y) of the square's centre, metres.
      half_size: half the side of the square, metres.

    Returns:
      A :class:`Forest`.
    """
    if not half_size > 0:
        raise ValueError(f"generate_forest: half_size must be > 0, got {half_size}")
    cx, cy = float(center[0]), float(center[1])
    xy = _poisson_points(rng, cfg.density, cx, cy, half_size)
    n = xy.shape[0]
    radius = rng.uniform(*cfg.trunk_radius, n)
    height = rng.uniform(*cfg.trunk_height, n)
    lean = np.deg2rad(rng.uniform(0.0, cfg.max_lean_deg, n))
    lean_dir = rng.uniform(0.0, 2.0 * np.pi, n)
    crown_base = rng.uniform(*cfg.crown_base, n)
    crown_r = rng.uniform(*cfg.crown_radius, n)
    crown_aspect = rng.uniform(*cfg.crown_aspect, n)
    crown_squash = rng.uniform(0.85, 1.15, n)
    tint = rng.uniform(0.8, 1.2, (n, 3)) * rng.uniform(0.85, 1.15, (n, 1))
    keep = _hard_core(xy, radius, cfg.min_gap)

    axis = np.stack(
        [np.sin(lean) * np.cos(lean_dir), np.sin(lean) * np.sin(lean_dir), np.cos(lean)], axis=-1
    ).reshape(n, 3)
    base = np.concatenate([xy, np.zeros((n, 1))], axis=-1)
    crown_axes = np.stack(
        [crown_r * crown_squash, crown_r / crown_squash, crown_r * crown_aspect], -1
    )
    crown_axes = crown_axes.reshape(n, 3)
    # The crown sits on the (leaning) trunk: its centre is where the axis reaches that height.
    crown_z = crown_base + crown_axes[:, 2]
    crown_center = base + axis * (crown_z / np.maximum(axis[:, 2], 1e-3))[:, None]
    # The trunk ends inside the crown, never above it.
    height = np.minimum(height, (crown_z + 0.6 * crown_axes[:, 2]) / np.maximum(axis[:, 2], 1e-3))

    bxy = _poisson_points(rng, cfg.bush_density, cx, cy, half_size)
    nb = bxy.shape[0]
    br = rng.uniform(*cfg.bush_radius, nb)
    bh = br * rng.uniform(0.5, 0.9, nb)
    bush_axes = np.stack([br * rng.uniform(0.8, 1.2, nb), br, bh], -1).reshape(nb, 3)
    # Sunk a little into the ground so a bush meets it without a gap.
    bush_center = np.concatenate([bxy, (0.6 * bh)[:, None]], -1).reshape(nb, 3)
    bush_tint = rng.uniform(0.75, 1.25, (nb, 3)) * rng.uniform(0.8, 1.2, (nb, 1))
    # Bushes are not allowed inside trunks.
    if n and nb:
        d = np.hypot(bxy[:, None, 0] - xy[None, keep, 0], bxy[:, None, 1] - xy[None, keep, 1])
        bkeep = (d > br[:, None] + radius[None, keep] + 0.1).all(axis=1)
    else:
        bkeep = np.ones(nb, bool)

    az = cfg.sun_azimuth_deg if cfg.sun_azimuth_deg is not None else rng.uniform(0.0, 360.0)
    el = cfg.sun_elevation_deg
    el = el if el is not None else rng.uniform(*cfg.sun_elevation_range)
    f32 = lambda a: np.ascontiguousarray(a, np.float32)
    return Forest(
        trunk_base=f32(base[keep]),
        trunk_axis=f32(axis[keep]),
        trunk_radius=f32(radius[keep]),
        trunk_height=f32(height[keep]),
        crown_center=f32(crown_center[keep]),
        crown_axes=f32(crown_axes[keep]),
        bush_center=f32(bush_center[bkeep]),
        bush_axes=f32(bush_axes[bkeep]),
        tree_tint=f32(tint[keep]),
        bush_tint=f32(bush_tint[bkeep]),
        sun_dir=sun_direction(el, az),
    )


def point_segment_distance(p: np.ndarray, a: np.ndarray, u: np.ndarray, length: np.ndarray):
    """Distances from points to segments ``a + s u``, s in [0, length]; numpy, metres.

    Args:
      p: (N, 3) points. a: (M, 3) segment starts. u: (M, 3) unit directions. length: (M,).

    Returns:
      float64 (N, M) distances.
    """
    w = p[:, None, :] - a[None, :, :]
    s = np.clip(np.einsum("nmk,mk->nm", w, u), 0.0, length[None, :])
    q = w - s[..., None] * u[None, :, :]
    return np.linalg.norm(q, axis=-1)


def clear_around_path(forest: Forest, points: np.ndarray, clearance, *, bushes: bool = True):
    """Removes the trees and bushes that come within ``clearance`` of any path point.

    A tree is removed when a point is closer than ``radius + clearance`` to its trunk segment or
    lies inside its crown ellipsoid grown by ``clearance``; a bush likewise.

    Args:
      forest: the forest.
      points: float (N, 3) positions, metres, world frame.
      clearance: float or (N,) per-point clearance, metres.
      bushes: also clear bushes.

    Returns:
      (forest, removed_trees, removed_bushes).
    """
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    clr = np.broadcast_to(np.asarray(clearance, np.float64), (pts.shape[0],))
    t_keep = np.ones(forest.num_trees, bool)
    b_keep = np.ones(forest.num_bushes, bool)
    for start in range(0, pts.shape[0], 256):
        p, c = pts[start : start + 256], clr[start : start + 256, None]
        if forest.num_trees:
            dist = point_segment_distance(
                p,
                forest.trunk_base.astype(np.float64),
                forest.trunk_axis.astype(np.float64),
                forest.trunk_height.astype(np.float64),
            )
            t_keep &= ~(dist < forest.trunk_radius[None, :] + c).any(0)
            ax = forest.crown_axes[None].astype(np.float64) + c[..., None]
            q = (p[:, None, :] - forest.crown_center[None]) / ax
            t_keep &= ~((q**2).sum(-1) < 1.0).any(0)
        if bushes and forest.num_bushes:
            ax = forest.bush_axes[None].astype(np.float64) + c[..., None]
            q = (p[:, None, :] - forest.bush_center[None]) / ax
            b_keep &= ~((q**2).sum(-1) < 1.0).any(0)
    out = forest.select_trees(t_keep).select_bushes(b_keep)
    return out, int((~t_keep).sum()), int((~b_keep).sum())


def add_trees(
    forest: Forest,
    trunks,
    *,
    height: float = 10.0,
    crown_base: float = 6.0,
    crown_radius: float = 2.0,
    crown_aspect: float = 1.2,
) -> Forest:
    """The forest with vertical trees appended (the flights' close-pass trunks).

    Args:
      forest: the forest.
      trunks: float (K, 3) rows ``(x, y, radius)``, metres: trunk foot and trunk radius.
      height: trunk length, metres. crown_base, crown_radius, crown_aspect: the crown, a
        round ellipsoid (horizontal radius ``crown_radius``, vertical ``crown_aspect`` times
        that) whose lowest point is ``crown_base`` above the ground.

    Returns:
      A :class:`Forest` with K more trees (neutral tint), last.
    """
    t = np.asarray(trunks, np.float64).reshape(-1, 3)
    k = t.shape[0]
    if k == 0:
        return forest
    f32 = lambda a: np.ascontiguousarray(a, np.float32)
    semi = np.array([crown_radius, crown_radius, crown_radius * crown_aspect])
    base = np.concatenate([t[:, :2], np.zeros((k, 1))], -1)
    crown = base + np.array([0.0, 0.0, crown_base + semi[2]])
    cat = lambda a, b: f32(np.concatenate([a, b], 0))
    return forest._replace(
        trunk_base=cat(forest.trunk_base, base),
        trunk_axis=cat(forest.trunk_axis, np.tile([0.0, 0.0, 1.0], (k, 1))),
        trunk_radius=cat(forest.trunk_radius, t[:, 2]),
        trunk_height=cat(forest.trunk_height, np.full(k, height)),
        crown_center=cat(forest.crown_center, crown),
        crown_axes=cat(forest.crown_axes, np.tile(semi, (k, 1))),
        tree_tint=cat(forest.tree_tint, np.ones((k, 3))),
    )
