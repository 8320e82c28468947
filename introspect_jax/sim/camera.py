"""The flight camera: the forest rendered at the vehicle's *actual* pose, one frame at a time.

A closed loop cannot use a pre-planned flight (:mod:`introspect_jax.world.simulate` renders
those in batches): the pose of frame t+1 depends on what the planner made of frame t. So
:class:`FlightCamera` renders one view per call (the jitted, vmapped renderer with a batch of 1,
compiled once per image size) and applies the same camera effects as the simulated dataset the
introspection model was trained on, with the same per-frame state:

* the lagging auto-exposure carries its gain from frame to frame (frame t is taken with the gain
  set after frame t-1; the first frame starts converged), as
  :func:`~introspect_jax.world.effects.auto_exposure_gains` does over a sequence;
* motion blur uses the vehicle's velocity and yaw rate at the frame, in the camera frame;
* sensor noise draws from ``fold_in(fold_in(key(0), seed), 2 * index)`` for the left view and
  ``2 * index + 1`` for the right one (the dataset's scheme), so a flight is deterministic;
* images are quantised to 8 bits, as the dataset's PNGs are.

The right view (at ``+baseline`` along the camera's x axis, same gain) is only rendered when the
stereo depth is needed: when the VO starts (the flight's first frame, a pilot reset). Stereo depth is
:func:`~introspect_jax.data.stereo.sgbm_depth` on the 8-bit pair widened to the left as the
dataset's labels are (:func:`~introspect_jax.world.simulate.iter_simulation`): the right view's
D = :func:`~introspect_jax.data.stereo.num_disparities` columns left of its frame and the left
view's :data:`~introspect_jax.data.stereo.LEFT_CONTEXT_PX` are rendered with
:func:`~introspect_jax.world.render.extension_intrinsics`, given the camera effects by
:func:`~introspect_jax.world.simulate.extension_camera` (``pad_left=D``), so no column is blind.

Conventions: world z up (metres), ``T_w_c`` camera to world, camera x right, y down, z forward;
images float32 (H, W, 3) in [0, 1]; depth float32 (H, W) metres, 0 for sky.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from introspect_jax.data.stereo import LEFT_CONTEXT_PX, StereoConfig, num_disparities, sgbm_depth
from introspect_jax.image import rgb_to_grey
from introspect_jax.world.effects import (
    EffectsConfig,
    auto_exposure_gains,
    batched_camera,
    batched_meter,
    blur_samples_for,
    exposure_flags,
    to_display,
)
from introspect_jax.world.forest import Forest, ForestConfig
from introspect_jax.world.render import (
    RenderConfig,
    extension_intrinsics,
    intrinsics,
    make_scene,
    stereo_poses,
    view_renderer,
)
from introspect_jax.world.simulate import check_image_size, extension_camera


class Frame(NamedTuple):
    """One camera frame of a flight.

    Attributes:
      index: int, frame number in the flight (0-based).
      T_w_c: float64 (4, 4) the true camera pose (camera to world).
      rgb: float32 (H, W, 3) the camera image in [0, 1] (effects on, 8-bit levels).
      grey: float32 (H, W) its BT.601 luma in [0, 1] (the VO's input).
      depth: float32 (H, W) exact z-depth, metres, 0 for sky (the "exact" perception's map).
      gain: float, the exposure gain the frame was taken with.
      omega_c: float64 (3,) camera angular velocity, rad/s, camera frame.
      vel_c: float64 (3,) camera velocity, m/s, camera frame.
      overexposed: float, fraction of pixels with luma > 0.98.
      underexposed: float, fraction of pixels with luma < 0.1.
    """

    index: int
    T_w_c: np.ndarray
    rgb: np.ndarray
    grey: np.ndarray
    depth: np.ndarray
    gain: float
    omega_c: np.ndarray
    vel_c: np.ndarray
    overexposed: float
    underexposed: float


@functools.lru_cache(maxsize=8)
def _exposure_start(cfg: EffectsConfig):
    """Jitted ``brightness (1,) -> (gains (1,), next gain)`` of a converged auto-exposure."""
    return jax.jit(lambda b: auto_exposure_gains(b, cfg))


@functools.lru_cache(maxsize=8)
def _exposure_next(cfg: EffectsConfig):
    """Jitted ``(brightness (1,), gain) -> (gains (1,), next gain)``: one auto-exposure step."""
    return jax.jit(lambda b, g: auto_exposure_gains(b, cfg, initial_gain=g))


class FlightCamera:
    """Renders frames of ``forest`` at given poses with the camera effects (module docstring).

    Args:
      forest: the :class:`~introspect_jax.world.forest.Forest`.
      forest_cfg: its config (the palette and light).
      image_size: (width, height) pixels.
      render: :class:`RenderConfig` (its ``hfov_deg`` sets ``K``, ``baseline_m`` the stereo rig).
      effects: :class:`EffectsConfig`; ``EffectsConfig.off()`` gives clean renders.
      stereo: :class:`StereoConfig` of the SGBM stereo depth.
      seed: the noise stream.
    """

    def __init__(
        self,
        forest: Forest,
        forest_cfg: ForestConfig,
        image_size,
        *,
        render: RenderConfig | None = None,
        effects: EffectsConfig | None = None,
        stereo: StereoConfig | None = None,
        seed: int = 0,
    ):
        self.image_size = check_image_size(image_size, (32, 24), " (the VO's pyramid)")
        self.render_cfg = render or RenderConfig()
        self.effects = effects or EffectsConfig()
        self.stereo_cfg = stereo or StereoConfig()
        w, h = self.image_size
        self.K = intrinsics(self.image_size, self.render_cfg.hfov_deg)
        self._K = jnp.asarray(self.K, jnp.float32)
        self._render = view_renderer(h, w, self.render_cfg)
        self._camera = batched_camera(self.effects)
        self._meter = batched_meter(self.effects)
        self._scene = make_scene(forest, forest_cfg, self.render_cfg)
        self._key = jax.random.fold_in(jax.random.key(0), int(seed))
        self._gain: jax.Array | None = None  # auto-exposure carry: the next frame's gain
        self._last: dict | None = None  # the last left view (for the right view)

    def _view(self, T_w_c: np.ndarray):
        out = self._render(self._scene, jnp.asarray(T_w_c[None], jnp.float32), self._K)
        return out["radiance"], out["depth"]

    def _display(self, rad, dep, gain, omega_c, vel_c, key_index: int) -> np.ndarray:
        n = blur_samples_for(omega_c, vel_c, self.K, self.effects)
        key = jax.random.fold_in(self._key, key_index)[None]
        disp = self._camera(
            rad,
            dep,
            self._K,
            jnp.reshape(gain, (1,)),
            jnp.asarray(omega_c, jnp.float32)[None],
            jnp.asarray(vel_c, jnp.float32)[None],
            key,
            jnp.int32(n),
        )
        return np.asarray(jnp.round(disp[0] * 255.0)).astype(np.uint8)

    def capture(self, index: int, T_w_c, omega_c, vel_c) -> Frame:
        """The frame ``index`` taken at pose ``T_w_c`` (4, 4) while moving with ``omega_c`` (3,)
        rad/s and ``vel_c`` (3,) m/s (camera frame); advances the auto-exposure."""
        T = np.asarray(T_w_c, np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError(f"FlightCamera.capture: T_w_c must be a finite (4, 4), got {T!r}")
        omega_c = np.asarray(omega_c, np.float64).reshape(3)
        vel_c = np.asarray(vel_c, np.float64).reshape(3)
        rad, dep = self._view(T)
        bright = self._meter(rad, self._K)
        if self._gain is None:
            gains, self._gain = _exposure_start(self.effects)(bright)
        else:
            gains, self._gain = _exposure_next(self.effects)(bright, self._gain)
        gain = gains[0]
        u8 = self._display(rad, dep, gain, omega_c, vel_c, 2 * int(index))
        self._last = {
            "index": int(index),
            "gain": gain,
            "radiance": rad,
            "depth": dep,
        }
        rgb = u8.astype(np.float32) / 255.0
        over, under = exposure_flags(rgb[None])
        return Frame(
            index=int(index),
            T_w_c=T,
            rgb=rgb,
            grey=rgb_to_grey(rgb),
            depth=np.asarray(dep[0], np.float32),
            gain=float(gain),
            omega_c=omega_c,
            vel_c=vel_c,
            overexposed=float(over[0]),
            underexposed=float(under[0]),
        )

    def _check_last(self, frame: Frame, name: str) -> None:
        if self._last is None or self._last["index"] != frame.index:
            raise ValueError(
                f"FlightCamera.{name}: frame {frame.index} is not the last captured frame"
            )

    def _right(self, frame: Frame):
        """The right view of ``frame``: (radiance, depth, vel_c, uint8 (H, W, 3) image)."""
        b = self.render_cfg.baseline_m
        rad, dep = self._view(stereo_poses(frame.T_w_c, b))
        vel_r = frame.vel_c + np.cross(frame.omega_c, np.array([b, 0.0, 0.0]))
        u8 = self._display(rad, dep, self._last["gain"], frame.omega_c, vel_r, 2 * frame.index + 1)
        return rad, dep, vel_r, u8

    def right_view(self, frame: Frame) -> np.ndarray:
        """The right camera's uint8 (H, W, 3) image of ``frame`` (same gain, its own noise)."""
        self._check_last(frame, "right_view")
        return self._right(frame)[3]

    def _extension(self, T_w_c, rad, dep, omega_c, vel_c, key_index: int, cols: int):
        """uint8 (H, cols, 3): the ``cols`` columns left of a view's frame (radiance ``rad``,
        depth ``dep``, both (1, H, W[, 3])) as the camera takes them (the dataset's chain,
        :func:`~introspect_jax.world.simulate.iter_simulation`): clean when
        ``StereoConfig.use_clean_images``, else through
        :func:`~introspect_jax.world.simulate.extension_camera` with the view's gain, motion,
        blur samples and noise key."""
        w, h = self.image_size
        K_ext = jnp.asarray(extension_intrinsics(self.K, cols), jnp.float32)
        ext = view_renderer(h, cols, self.render_cfg)(
            self._scene, jnp.asarray(np.asarray(T_w_c)[None], jnp.float32), K_ext
        )
        if self.stereo_cfg.use_clean_images:
            img = to_display(ext["radiance"][0] * self.effects.fixed_gain, self.effects.gamma)
        else:
            # Blur trails cross the seam up to D / 2 px, as in the dataset.
            margin = min(w, max(1, num_disparities(self.stereo_cfg, w) // 2))
            n = blur_samples_for(omega_c, vel_c, self.K, self.effects)
            img = extension_camera(self.effects, margin)(
                ext["radiance"],
                ext["depth"],
                rad,
                dep,
                K_ext,
                jnp.reshape(self._last["gain"], (1,)),
                jnp.asarray(omega_c, jnp.float32)[None],
                jnp.asarray(vel_c, jnp.float32)[None],
                jax.random.fold_in(self._key, key_index)[None],
                jnp.int32(n),
            )[0]
        return np.asarray(jnp.round(img * 255.0)).astype(np.uint8)

    def stereo_depth(self, frame: Frame) -> np.ndarray:
        """SGBM depth float32 (H, W) metres (0 invalid) of ``frame`` and its right view (of the
        clean pair instead when ``StereoConfig.use_clean_images``, as the dataset writer), both
        widened to the left so that every column has its full disparity range (module doc)."""
        self._check_last(frame, "stereo_depth")
        b = self.render_cfg.baseline_m
        w = self.image_size[0]
        d_px = num_disparities(self.stereo_cfg, w)
        rad_r, dep_r, vel_r, right = self._right(frame)
        rad_l, dep_l = self._last["radiance"], self._last["depth"]
        if self.stereo_cfg.use_clean_images:
            clean = lambda r: np.asarray(
                jnp.round(to_display(r[0] * self.effects.fixed_gain, self.effects.gamma) * 255.0)
            ).astype(np.uint8)
            left, right = clean(rad_l), clean(rad_r)
        else:
            left = np.round(frame.rgb * 255.0).astype(np.uint8)
        i2 = 2 * frame.index
        ext_l = self._extension(
            frame.T_w_c, rad_l, dep_l, frame.omega_c, frame.vel_c, i2, min(LEFT_CONTEXT_PX, d_px)
        )
        ext_r = self._extension(
            stereo_poses(frame.T_w_c, b), rad_r, dep_r, frame.omega_c, vel_r, i2 + 1, d_px
        )
        return sgbm_depth(
            np.concatenate([ext_l, left], axis=1),
            np.concatenate([ext_r, right], axis=1),
            float(self.K[0, 0]),
            b,
            self.stereo_cfg,
            pad_left=d_px,
        )
