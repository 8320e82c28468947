"""Sample images of the simulated world for the documentation (all made by this code).

``python experiments/make_forest.py --samples docs/images`` writes:

- ``world_summer.png`` / ``world_winter.png``: camera frames (all effects on) of a summer and a
  winter flight, left and right camera side by side;
- ``world_depth.png``: the summer frame, its exact depth and its SGBM stereo depth (same colour
  scale, black = invalid; the simulator's widened pair, so no blind band on the left);
- ``world_overexposed.png``: the lagging auto-exposure: a camera adapted to a dark close-up of a
  shaded trunk turns to the sunlit forest; the first frames after the turn are over-exposed,
  then the gain recovers.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from introspect_jax.data.formats import write_png
from introspect_jax.image import rgb_to_grey
from introspect_jax.world.effects import EffectsConfig, auto_exposure_gains, camera_image, meter
from introspect_jax.world.flight import camera_pose
from introspect_jax.world.forest import ForestConfig, generate_forest
from introspect_jax.world.render import RenderConfig, intrinsics, render_poses
from introspect_jax.world.simulate import simulate_sequence


def colour_depth(depth: np.ndarray, max_m: float = 15.0) -> np.ndarray:
    """uint8 RGB (H, W, 3) visualisation of depth (metres): viridis up to ``max_m``, 0 black."""
    d = np.clip(np.asarray(depth, np.float32) / max_m, 0.0, 1.0)
    img = cv2.applyColorMap(np.round(255 * (1.0 - d)).astype(np.uint8), cv2.COLORMAP_VIRIDIS)
    img = img[..., ::-1].copy()
    img[np.asarray(depth) <= 0] = 0
    return img


def _u8(x):
    return np.round(np.clip(np.asarray(x), 0, 1) * 255).astype(np.uint8)


def _label(img: np.ndarray, text: str) -> np.ndarray:
    img = img.copy()
    cv2.putText(img, text, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(img, text, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    return img


def exposure_demo(
    size=(320, 240), frames_dark: int = 12, frames_turn: int = 6, frames_after: int = 30
):
    """Display frames (N, H, W, 3), gains (N,) and over-exposed fractions (N,) of a camera that
    looks at a shaded trunk close up, then turns to the sunlit forest (real AE, see module)."""
    fcfg = ForestConfig.preset("summer", sun_azimuth_deg=0.0, sun_elevation_deg=35.0)
    forest = generate_forest(fcfg, np.random.default_rng(21), half_size=40.0)
    # A tree just in front of the camera, between it and the sun (its shaded side faces us).
    i = int(np.argmin(np.hypot(forest.trunk_base[:, 0] - 1.0, forest.trunk_base[:, 1])))
    base = forest.trunk_base.copy()
    base[i] = [1.0, 0.0, 0.0]
    ax = forest.trunk_axis.copy()
    ax[i] = [0.0, 0.0, 1.0]
    rad = forest.trunk_radius.copy()
    rad[i] = 0.45
    crown = forest.crown_center.copy()
    crown[i] = [1.0, 0.0, 6.0]
    forest = forest._replace(trunk_base=base, trunk_axis=ax, trunk_radius=rad, crown_center=crown)
    yaw = np.r_[
        np.zeros(frames_dark), np.linspace(0.0, np.pi, frames_turn), np.full(frames_after, np.pi)
    ]
    T = np.stack([camera_pose([0.0, 0.0, 1.6], y, 0.0, 0.0, np.deg2rad(-10.0)) for y in yaw])
    K = intrinsics(size, 66.0)
    out = render_poses(forest, fcfg, T, K, size, cfg=RenderConfig())
    cfg = EffectsConfig(motion_blur=False)
    Kj = jnp.asarray(K, jnp.float32)
    bright = jnp.stack([meter(jnp.asarray(r), cfg.ae_meter_cap) for r in out["radiance"]])
    gains, _ = auto_exposure_gains(bright, cfg)
    imgs = [
        np.asarray(
            camera_image(
                jnp.asarray(r),
                jnp.asarray(d),
                Kj,
                g,
                jnp.zeros(3),
                jnp.zeros(3),
                jax.random.key(k),
                cfg,
            )
        )
        for k, (r, d, g) in enumerate(zip(out["radiance"], out["depth"], gains, strict=True))
    ]
    imgs = np.stack(imgs)
    y = rgb_to_grey(imgs)
    return imgs, np.asarray(gains), (y > 0.98).mean(axis=(1, 2))


def write_sample_images(out_dir, size=(320, 240)) -> list[Path]:
    """Writes the PNGs listed in the module doc into ``out_dir``; returns their paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    summer = simulate_sequence(seed=3, num_frames=24, image_size=size, forest="summer")
    winter = simulate_sequence(seed=4, num_frames=24, image_size=size, forest="winter")
    k = 20
    for name, seq in (("summer", summer), ("winter", winter)):
        img = np.concatenate(
            [_label(_u8(seq.rgb(k)), f"{name}: left"), _label(_u8(seq.right(k)), "right (+12 cm)")],
            1,
        )
        paths.append(out / f"world_{name}.png")
        write_png(paths[-1], img)
    img = np.concatenate(
        [
            _label(_u8(summer.rgb(k)), "camera"),
            _label(colour_depth(summer.depth(k)), "exact depth (0-15 m)"),
            _label(colour_depth(summer.stereo_depth(k)), "SGBM stereo depth"),
        ],
        1,
    )
    paths.append(out / "world_depth.png")
    write_png(paths[-1], img)
    imgs, gains, over = exposure_demo((256, 192))  # smaller: three panels stay < 300 KB
    first = int(np.argmax(over))
    picks = [
        (0, "adapted to the shade"),
        (first, f"turned: {100 * over[first]:.0f}% saturated"),
        (len(imgs) - 1, f"AE recovered (gain {gains[-1]:.2f})"),
    ]
    img = np.concatenate([_label(_u8(imgs[i]), t) for i, t in picks], 1)
    paths.append(out / "world_overexposed.png")
    write_png(paths[-1], img)
    return paths
