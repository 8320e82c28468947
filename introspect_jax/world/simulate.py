"""Simulated sequences: forest + flight + stereo rendering + camera effects + SGBM depth.

:func:`simulate_sequence` is the entry point other parts of the project use (VO and flow tests,
the dataset writer). :func:`iter_simulation` streams the same frames chunk by chunk (the dataset
writer uses it so that long sequences never sit in memory whole).

Stereo ground truth without a blind band: SGBM leaves the leftmost D columns (D the disparity
range, :func:`~introspect_jax.data.stereo.num_disparities` of the camera width) unmatched. The
simulator also renders the right camera's D columns just left of its frame, and the left
camera's :data:`~introspect_jax.data.stereo.LEFT_CONTEXT_PX` (the only ones SGBM reads there):
narrow renders with :func:`~introspect_jax.world.render.extension_intrinsics`, with the camera
effects a wider sensor behind the same lens would give them (:func:`extension_camera`). SGBM
matches [extension | camera frame] of both views (``sgbm_depth(..., pad_left=D)``), cropped
back to W columns. The stored frames (``rgb``, ``right``, the exact depths, surfaces) are
bit-identical to those without stereo: the extensions are only seen by the matcher. Real data
(EuRoC, TUM, KITTI) cannot be re-rendered and keeps its band.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Iterator
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from introspect_jax.data.sequence import InMemorySequence
from introspect_jax.data.stereo import (
    LEFT_CONTEXT_PX,
    StereoConfig,
    num_disparities,
    sgbm_depth,
)
from introspect_jax.world.effects import (
    EffectsConfig,
    auto_exposure_gains,
    batched_camera,
    batched_meter,
    blur_samples_for,
    camera_image,
    exposure_flags,
    glare_veil,
    to_display,
    vignetting_corner2,
)
from introspect_jax.world.flight import Flight, FlightConfig, generate_flight
from introspect_jax.world.forest import (
    Forest,
    ForestConfig,
    add_trees,
    clear_around_path,
    generate_forest,
    point_segment_distance,
    resolve_forest_config,
)
from introspect_jax.world.render import (
    RenderConfig,
    extension_intrinsics,
    intrinsics,
    make_scene,
    stereo_poses,
    view_renderer,
)

GENERATOR = "introspect_jax.world"


@dataclasses.dataclass
class SimulatedSequence(InMemorySequence):
    """An :class:`InMemorySequence` with the simulator's extra outputs.

    Extra attributes: ``right_frames`` float32 (N, H, W, 3) right camera images (after effects),
    ``surfaces`` uint8 (N, H, W) surface classes of the left view
    (:data:`~introspect_jax.world.render.SURFACE_NAMES`), ``forest`` the :class:`Forest` that
    was rendered (after clearing around the flight).
    """

    right_frames: np.ndarray | None = None
    surfaces: np.ndarray | None = None
    forest: Forest | None = None

    def right(self, i: int) -> np.ndarray:
        """Right camera frame i, float32 (H, W, 3) in [0, 1]."""
        return np.asarray(self.right_frames[self._check(i)], np.float32)

    def surface(self, i: int) -> np.ndarray:
        """Surface classes of frame i, uint8 (H, W)."""
        return np.asarray(self.surfaces[self._check(i)])


@dataclasses.dataclass
class Plan:
    """Everything decided before rendering: configs, the (cleared) forest, the flight, K."""

    seed: int
    image_size: tuple[int, int]
    forest_cfg: ForestConfig
    effects: EffectsConfig
    flight_cfg: FlightConfig
    render_cfg: RenderConfig
    stereo_cfg: StereoConfig | None
    forest: Forest
    flight: Flight
    K: np.ndarray
    removed: tuple[int, int]

    def meta(self) -> dict[str, Any]:
        """JSON-serialisable generator parameters (per-frame lists are added by the caller)."""
        return {
            "generator": GENERATOR,
            "seed": self.seed,
            "image_size": list(self.image_size),
            "forest": self.forest_cfg.to_dict(),
            "effects": self.effects.to_dict(),
            "flight": self.flight_cfg.to_dict(),
            "render": self.render_cfg.to_dict(),
            "stereo": None if self.stereo_cfg is None else self.stereo_cfg.to_dict(),
            "num_trees": self.forest.num_trees,
            "num_bushes": self.forest.num_bushes,
            "removed_trees": self.removed[0],
            "removed_bushes": self.removed[1],
            "sun_dir": [float(x) for x in self.forest.sun_dir],
        }


def check_image_size(image_size, minimum=(16, 16), why: str = "") -> tuple[int, int]:
    """``image_size`` as ``(width, height)`` ints, at least ``minimum`` (a ValueError naming
    the argument otherwise; ``why`` says what needs the minimum)."""
    try:
        w, h = (int(x) for x in image_size)
    except (TypeError, ValueError):
        raise ValueError(f"image_size must be (width, height), got {image_size!r}") from None
    if w < minimum[0] or h < minimum[1]:
        raise ValueError(
            f"image_size must be at least {minimum[0]}x{minimum[1]}{why}, got {(w, h)}"
        )
    return w, h


def plan_sequence(
    *,
    seed: int,
    num_frames: int,
    image_size=(320, 240),
    forest: ForestConfig | str | None = None,
    effects: EffectsConfig | None = None,
    flight: FlightConfig | None = None,
    render: RenderConfig | None = None,
    stereo: StereoConfig | bool | None = True,
) -> Plan:
    """Draws the forest and the flight of a sequence (no rendering); arguments as in
    :func:`simulate_sequence`."""
    if int(num_frames) < 1:
        raise ValueError(f"num_frames must be >= 1, got {num_frames}")
    size = check_image_size(image_size)
    fcfg = resolve_forest_config(forest)
    ecfg = effects if effects is not None else EffectsConfig()
    flcfg = flight if flight is not None else FlightConfig()
    rcfg = render if render is not None else RenderConfig()
    if stereo is True:
        scfg = StereoConfig()
    elif stereo is False or stereo is None:
        scfg = None
    else:
        scfg = stereo
    ss = np.random.SeedSequence(int(seed))
    r_forest, r_flight = (np.random.default_rng(s) for s in ss.spawn(2))
    reach = flcfg.speed_mps * num_frames / flcfg.fps
    world = generate_forest(fcfg, r_forest, half_size=reach + 45.0)
    fl = generate_flight(world, flcfg, int(num_frames), r_flight)
    world = add_trees(world, fl.close_trunks if fl.close_trunks is not None else ())
    world, rt, rb = clear_around_path(world, fl.T_w_c[:, :3, 3], fl.clear_radius)
    return Plan(
        seed=int(seed),
        image_size=size,
        forest_cfg=fcfg,
        effects=ecfg,
        flight_cfg=flcfg,
        render_cfg=rcfg,
        stereo_cfg=scfg,
        forest=world,
        flight=fl,
        K=intrinsics(size, rcfg.hfov_deg),
        removed=(rt, rb),
    )


@functools.lru_cache(maxsize=16)
def extension_camera(cfg: EffectsConfig, margin: int):
    """Camera images of the P columns left of a camera's frame (the stereo extension), as the
    camera would take them with a wider sensor behind the same lens; jitted, vmapped.

    ``f(ext_radiance (B, H, P, 3), ext_depth (B, H, P), radiance (B, H, W, 3), depth (B, H, W),
    K_ext (3, 3), gain (B,), omega_c (B, 3), vel_c (B, 3), keys (B,), samples) -> (B, H, P, 3)``
    display float32 in [0, 1]. ``ext_*`` is the render of the P extension columns with
    ``K_ext = extension_intrinsics(K, P)``, ``radiance`` / ``depth`` the camera's own render.

    The chain is :func:`~introspect_jax.world.effects.camera_image` on the extension followed by
    the camera's first ``margin`` columns (so blur trails cross the seam), with the camera's
    glare veil and vignetting normalisation (the lens's fall-off continues past the frame's
    edge), the camera's gain, motion and blur samples, and a noise draw of its own (``keys`` are
    the camera images' keys; the extension uses each folded with 1). Trails longer than
    ``margin`` pixels into the frame are clamped there.
    """
    margin = int(margin)

    def one(ext_rad, ext_dep, rad, dep, K_ext, gain, omega_c, vel_c, key, samples):
        h, w = rad.shape[0], rad.shape[1]
        K_cam = K_ext.at[0, 2].add(-ext_rad.shape[1])
        veil = glare_veil(rad, cfg.glare_strength, cfg.glare_threshold) if cfg.lens_glare else None
        key = jax.random.fold_in(key, 1)  # not the camera image's noise
        out = camera_image(
            jnp.concatenate([ext_rad, rad[:, :margin]], 1),
            jnp.concatenate([ext_dep, dep[:, :margin]], 1),
            K_ext,
            gain,
            omega_c,
            vel_c,
            key,
            cfg,
            samples,
            veil=veil,
            corner2=vignetting_corner2(h, w, K_cam),
        )
        return out[:, : ext_rad.shape[1]]

    return jax.jit(jax.vmap(one, in_axes=(0, 0, 0, 0, None, 0, 0, 0, 0, None)))


def iter_simulation(plan: Plan, *, batch: int = 8) -> Iterator[dict[str, np.ndarray]]:
    """Renders ``plan`` in chunks of ``batch`` frames; yields one dict per chunk.

    Keys: ``index`` int (b,), ``rgb`` / ``right`` uint8 (b, H, W, 3) camera images,
    ``depth`` float32 (b, H, W) exact left depth, ``right_depth`` exact right depth,
    ``stereo_depth`` float32 (b, H, W) (zeros when stereo is off), ``surface`` uint8 (b, H, W),
    ``gain``, ``brightness``, ``over``, ``under`` float32 (b,).

    ``stereo_depth`` is SGBM on ``rgb`` and ``right`` widened by the right camera's extension
    (module doc), so every column has its full disparity range; the other keys do not depend on
    whether stereo is on.
    """
    w, h = plan.image_size
    rcfg, ecfg, scfg = plan.render_cfg, plan.effects, plan.stereo_cfg
    render_fn = view_renderer(h, w, rcfg)
    camera_fn = batched_camera(ecfg)
    meter_fn = batched_meter(ecfg)
    scene = make_scene(plan.forest, plan.forest_cfg, rcfg)
    K = jnp.asarray(plan.K, jnp.float32)
    if scfg is not None:
        # Columns rendered left of each view's frame for SGBM only: the right view's full
        # disparity range, the left view's few columns the matcher reads there.
        ext_cols = (min(LEFT_CONTEXT_PX, num_disparities(scfg, w)), num_disparities(scfg, w))
        ext_fns = {
            c: (
                view_renderer(h, c, rcfg),
                jnp.asarray(extension_intrinsics(plan.K, c), jnp.float32),
            )
            for c in set(ext_cols)
        }
        # Blur trails cross the seam up to D / 2 = W / 10 px (16 at 160 px: 6.5 rad/s of yaw).
        ext_camera_fn = extension_camera(ecfg, min(w, max(1, ext_cols[1] // 2)))
        clean = lambda r: to_display(r * ecfg.fixed_gain, ecfg.gamma)
    to_u8 = lambda x: np.asarray(jnp.round(x * 255.0)).astype(np.uint8)
    T_l = plan.flight.T_w_c
    T_r = stereo_poses(T_l, rcfg.baseline_m)
    omega, vel = plan.flight.omega_c, plan.flight.vel_c
    vel_r = vel + np.cross(omega, np.array([rcfg.baseline_m, 0.0, 0.0]))
    n = T_l.shape[0]
    scale = plan.flight.radiance_scale
    scale = np.ones(n) if scale is None else np.asarray(scale, np.float64)
    key = jax.random.fold_in(jax.random.key(0), plan.seed)
    gain_carry = None
    for start in range(0, n, batch):
        idx = np.arange(start, min(start + batch, n))
        pad = np.concatenate([idx, np.full(batch - len(idx), idx[-1])])
        poses = np.concatenate([T_l[pad], T_r[pad]], 0)
        out = render_fn(scene, jnp.asarray(poses, jnp.float32), K)
        rad, dep = out["radiance"], out["depth"]
        # Exposure events: the scene radiance times the flight's per-frame factor.
        lit = np.concatenate([scale[pad], scale[pad]]).astype(np.float32)
        rad = rad * jnp.asarray(lit)[:, None, None, None]
        bright = np.asarray(meter_fn(rad[:batch], K))[: len(idx)]
        gains, gain_carry = auto_exposure_gains(
            jnp.asarray(np.concatenate([bright, np.full(batch - len(idx), bright[-1])])),
            ecfg,
            initial_gain=gain_carry,
        )
        if len(idx) < batch:  # the carry must come from the last real frame
            gains_np = np.asarray(gains)
            gain_carry = jnp.asarray(gains_np[len(idx)])
        keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(
            jnp.asarray(np.concatenate([pad * 2, pad * 2 + 1]))
        )
        g2 = jnp.concatenate([gains, gains])
        w2 = jnp.asarray(np.concatenate([omega[pad], omega[pad]]), jnp.float32)
        v2 = jnp.asarray(np.concatenate([vel[pad], vel_r[pad]]), jnp.float32)
        nblur = blur_samples_for(omega[idx], vel[idx], plan.K, ecfg)
        disp = camera_fn(rad, dep, K, g2, w2, v2, keys, jnp.int32(nblur))
        u8 = to_u8(disp)
        m = len(idx)
        left, right = u8[:m], u8[batch : batch + m]
        if scfg is not None:
            widened = []
            for view, cols in enumerate(ext_cols):  # 0 left, 1 right: (m, H, cols + W, 3) uint8
                fn, K_ext = ext_fns[cols]
                sl = slice(view * batch, (view + 1) * batch)
                ext = fn(scene, jnp.asarray((T_l, T_r)[view][pad], jnp.float32), K_ext)
                ext = dict(
                    ext, radiance=ext["radiance"] * jnp.asarray(lit[sl])[:, None, None, None]
                )
                if scfg.use_clean_images:
                    ext_img, cam = to_u8(clean(ext["radiance"])[:m]), to_u8(clean(rad[sl])[:m])
                else:
                    ext_img = ext_camera_fn(
                        ext["radiance"],
                        ext["depth"],
                        rad[sl],
                        dep[sl],
                        K_ext,
                        gains,
                        w2[sl],
                        v2[sl],
                        keys[sl],
                        jnp.int32(nblur),
                    )
                    ext_img, cam = to_u8(ext_img[:m]), u8[sl][:m]
                widened.append(np.concatenate([ext_img, cam], axis=2))
            fx, b, d_px = float(plan.K[0, 0]), rcfg.baseline_m, ext_cols[1]
            sd = np.stack(
                [
                    sgbm_depth(a, r, fx, b, scfg, pad_left=d_px)
                    for a, r in zip(*widened, strict=True)
                ]
            )
        else:
            sd = np.zeros((m, h, w), np.float32)
        over, under = exposure_flags(left.astype(np.float32) / 255.0)
        dep = np.asarray(dep)
        yield {
            "index": idx,
            "rgb": left,
            "right": right,
            "depth": dep[:m],
            "right_depth": dep[batch : batch + m],
            "stereo_depth": sd,
            "surface": np.asarray(out["surface"][:m]).astype(np.uint8),
            "gain": np.asarray(gains)[:m].astype(np.float32),
            "brightness": bright.astype(np.float32),
            "over": over.astype(np.float32),
            "under": under.astype(np.float32),
        }


def per_frame_meta(plan: Plan, gains, brightness, over, under) -> dict[str, list]:
    """Per-frame lists for ``meta``: segment labels, exposure, motion (JSON-serialisable).

    ``segments`` are the flight's mode labels (:data:`~introspect_jax.world.flight.SEGMENT_LABELS`),
    ``radiance_scale`` the scene radiance factor (``exposure`` events), ``close_obstacle_m`` the
    distance from the camera centre to the nearest trunk surface (1000 without trees).
    """
    fl, ecfg = plan.flight, plan.effects
    fx = float(plan.K[0, 0])
    ang = np.linalg.norm(fl.omega_c, axis=-1)
    blur = (
        fx * np.linalg.norm(fl.omega_c[:, :2], axis=-1) * ecfg.shutter_s
        if ecfg.motion_blur
        else 0 * ang
    )
    sun_c = np.einsum("nji,j->ni", fl.T_w_c[:, :3, :3], plan.forest.sun_dir.astype(np.float64))
    w, h = plan.image_size
    with np.errstate(divide="ignore", invalid="ignore"):
        us = fx * sun_c[:, 0] / sun_c[:, 2] + plan.K[0, 2]
        vs = plan.K[1, 1] * sun_c[:, 1] / sun_c[:, 2] + plan.K[1, 2]
    sun_in_view = (sun_c[:, 2] > 0) & (us >= 0) & (us < w) & (vs >= 0) & (vs < h)
    f = lambda a: [round(float(x), 6) for x in a]
    n = fl.T_w_c.shape[0]
    scale = np.ones(n) if fl.radiance_scale is None else np.asarray(fl.radiance_scale)
    # Nearest trunk surface to the camera centre (from the forest's geometry), metres.
    near = np.full(n, 1e3)
    t = plan.forest
    if t.num_trees:
        p = fl.T_w_c[:, :3, 3]
        for i in range(0, n, 256):
            d = point_segment_distance(
                p[i : i + 256],
                t.trunk_base.astype(np.float64),
                t.trunk_axis.astype(np.float64),
                t.trunk_height.astype(np.float64),
            )
            near[i : i + 256] = (d - t.trunk_radius[None].astype(np.float64)).min(1)
    return {
        "segments": list(fl.labels),
        "exposure_gain": f(gains),
        "brightness": f(brightness),
        "overexposed_fraction": f(over),
        "underexposed_fraction": f(under),
        "angular_speed_dps": f(np.rad2deg(ang)),
        "speed_mps": f(np.linalg.norm(fl.vel_c, axis=-1)),
        "blur_px": f(blur),
        "sun_in_view": [bool(x) for x in sun_in_view],
        "radiance_scale": f(scale),
        "close_obstacle_m": f(near),
    }


def simulate_sequence(
    *,
    seed: int,
    num_frames: int,
    image_size=(320, 240),
    forest: ForestConfig | str | None = "summer",
    effects: EffectsConfig | None = None,
    flight: FlightConfig | None = None,
    render: RenderConfig | None = None,
    stereo: StereoConfig | bool | None = True,
    name: str | None = None,
    batch: int = 8,
) -> SimulatedSequence:
    """Simulates a stereo MAV flight through a procedural forest.

    Args:
      seed: everything (forest, flight, noise) follows from it; same seed, same bits.
      num_frames: N frames at ``flight.fps``.
      image_size: (width, height) pixels.
      forest: a :class:`ForestConfig` or a preset name (``low_density``, ``high_density``,
        ``summer``, ``winter``); None = ``summer``.
      effects: :class:`EffectsConfig`; None = defaults (all effects on);
        ``EffectsConfig.off()`` gives the clean render.
      flight: :class:`FlightConfig`; None = defaults (1.5 m/s, 20 fps, all failure segments).
      render: :class:`RenderConfig` (trees per view, FOV, baseline); None = defaults.
      stereo: :class:`StereoConfig`, True (defaults) or False/None (no SGBM; stereo_depths 0).
      name: sequence name; None = ``forest_<season>_s<seed>``.
      batch: frames rendered per device call.

    Returns:
      A :class:`SimulatedSequence`: ``frames`` float32 (N, H, W, 3) camera images in [0, 1]
      (8-bit quantised), ``depths`` float32 (N, H, W) exact z-depth (0 = sky), ``stereo_depths``
      float32 (N, H, W) SGBM depth (0 = invalid), ``poses`` float64 (N, 4, 4) ``T_w_c``, ``K``,
      ``baseline`` (m), ``fps``, ``timestamps`` (s), ``right_frames``, ``surfaces``, and
      ``meta`` with the generator parameters and per-frame lists (``segments``,
      ``exposure_gain``, ``overexposed_fraction``, ...; see :func:`per_frame_meta`).
    """
    plan = plan_sequence(
        seed=seed,
        num_frames=num_frames,
        image_size=image_size,
        forest=forest,
        effects=effects,
        flight=flight,
        render=render,
        stereo=stereo,
    )
    chunks = list(iter_simulation(plan, batch=batch))
    cat = lambda k: np.concatenate([c[k] for c in chunks], 0)
    meta = plan.meta()
    meta.update(per_frame_meta(plan, cat("gain"), cat("brightness"), cat("over"), cat("under")))
    n = len(plan.flight.labels)
    return SimulatedSequence(
        name=name or f"forest_{plan.forest_cfg.season}_s{plan.seed}",
        K=plan.K.copy(),
        image_size=plan.image_size,
        fps=float(plan.flight_cfg.fps),
        timestamps=np.arange(n, dtype=np.float64) / plan.flight_cfg.fps,
        poses=plan.flight.T_w_c.copy(),
        baseline=float(plan.render_cfg.baseline_m),
        frames=cat("rgb").astype(np.float32) / 255.0,
        depths=cat("depth"),
        stereo_depths=cat("stereo_depth") if plan.stereo_cfg is not None else None,
        meta=meta,
        right_frames=cat("right").astype(np.float32) / 255.0,
        surfaces=cat("surface"),
        forest=plan.forest,
    )
