"""Camera effects that produce the paper's failure modes; each one a pure function.

Data contract: ``radiance`` is linear scene radiance float32 (H, W, 3) from the renderer; the
*signal* is ``gain * radiance`` (linear, 1.0 = sensor saturation); a *display* image is
float32 (H, W, 3) in [0, 1] after clipping and the gamma curve (:func:`to_display`).

The chain applied by :func:`camera_image` (any step can be switched off in
:class:`EffectsConfig`): veiling glare of the sun (:func:`lens_glare`) -> vignetting (lens
fall-off) -> exposure gain (from the lagging
auto-exposure, :func:`auto_exposure_gains`) -> motion blur over the shutter time
(:func:`motion_blur`) -> sensor noise (:func:`sensor_noise`) -> clip + gamma. With every effect
off it is exactly ``to_display(fixed_gain * radiance)``, the clean render.

Images wider than the camera's (the simulator's stereo extension,
:func:`introspect_jax.world.simulate.extension_camera`): the same lens over a wider sensor. The
two effects that depend on the whole frame take the camera's values instead of the image's own:
the glare veil (``veil=``, :func:`glare_veil` of the camera's radiance) and the vignetting's
normalisation (``corner2=``, :func:`vignetting_corner2` of the camera's size and K), so the extra
columns continue the camera image's fall-off and veil. Gain, motion blur (by K) and noise are
per pixel anyway.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from introspect_jax.configs import Config
from introspect_jax.image import rgb_to_grey

_HI = jax.lax.Precision.HIGHEST


@dataclasses.dataclass(frozen=True)
class EffectsConfig(Config):
    """Camera effect switches and parameters (defaults: a small global-shutter MAV camera)."""

    RANGES: ClassVar[dict[str, str]] = {
        "ae_target": "(0, 1)",
        "ae_rate": "[0, 1]",
        "ae_min_gain": "> 0",
        "ae_max_gain": "> 0",
        "ae_meter_cap": "> 0",
        "fixed_gain": "> 0",
        "shutter_s": ">= 0",
        "blur_samples": ">= 1",
        "read_noise": ">= 0",
        "shot_noise": ">= 0",
        "glare_strength": ">= 0",
        "glare_threshold": "> 0",
        "vignetting_strength": "[0, 1]",
        "gamma": "> 0",
    }

    # Auto-exposure that follows brightness changes with a lag (over/under-exposure).
    auto_exposure: bool = True
    # Metered brightness (centre-weighted mean linear luminance) the AE drives towards.
    ae_target: float = 0.2
    # Fraction of the log-exposure error corrected per frame (0 < rate <= 1; 1 = no lag).
    ae_rate: float = 0.08
    # Gain limits of the AE.
    ae_min_gain: float = 0.05
    ae_max_gain: float = 8.0
    # Metering clips luminance here (a saturated sensor cannot see how bright the sun is).
    ae_meter_cap: float = 4.0
    # Gain used when auto-exposure is off (and the renderer's "clean" image).
    fixed_gain: float = 1.0
    # Motion blur from the camera's motion while the shutter is open.
    motion_blur: bool = True
    # Shutter (exposure) time, seconds.
    shutter_s: float = 0.02
    # Samples along each pixel's trail during the shutter time.
    blur_samples: int = 9
    # Sensor noise: Gaussian with variance shot_noise * signal + read_noise^2.
    noise: bool = True
    # Read-noise standard deviation, in units of the saturation level.
    read_noise: float = 0.004
    # Shot-noise variance per unit of signal (1 / full-well in those units).
    shot_noise: float = 0.0008
    # Veiling glare: light of very bright sources in view (the sun disk: radiance above
    # glare_threshold) scattered by the lens as a uniform veil (washed-out frames facing the sun).
    lens_glare: bool = True
    glare_strength: float = 0.5
    glare_threshold: float = 4.0
    # Vignetting: multiplicative fall-off 1 - strength * rho^2, rho = 1 at the image corner.
    vignetting: bool = True
    vignetting_strength: float = 0.35
    # Display gamma (sRGB-like tone curve applied to the clipped signal).
    gamma: float = 2.2

    def __post_init__(self):
        if not 0.0 < self.ae_rate <= 1.0:
            raise ValueError(f"EffectsConfig.ae_rate must be in (0, 1], got {self.ae_rate}")
        if not 0.0 < self.ae_min_gain <= self.ae_max_gain:
            raise ValueError("EffectsConfig: need 0 < ae_min_gain <= ae_max_gain")
        if self.blur_samples < 1:
            raise ValueError("EffectsConfig.blur_samples must be >= 1")
        if not 0.0 <= self.vignetting_strength < 1.0:
            raise ValueError("EffectsConfig.vignetting_strength must be in [0, 1)")

    @classmethod
    def off(cls, **overrides) -> EffectsConfig:
        """Every effect off: the clean render (``to_display(fixed_gain * radiance)``)."""
        kw = dict(
            auto_exposure=False, motion_blur=False, noise=False, vignetting=False, lens_glare=False
        )
        kw.update(overrides)
        return cls(**kw)


def luminance(rgb: jax.Array) -> jax.Array:
    """Rec. 709 luminance of linear RGB (..., 3) -> (...)."""
    return 0.2126 * rgb[..., 0] + 0.7152 * rgb[..., 1] + 0.0722 * rgb[..., 2]


def to_display(signal: jax.Array, gamma: float = 2.2) -> jax.Array:
    """Clips a linear signal (..., 3) to [0, 1] (saturation) and applies the ``1/gamma`` curve."""
    return jnp.clip(signal, 0.0, 1.0) ** (1.0 / gamma)


def glare_veil(radiance: jax.Array, strength: float, threshold: float) -> jax.Array:
    """The veil float32 (3,) :func:`lens_glare` adds to an image (H, W, 3):
    ``strength * mean(max(radiance - threshold, 0))`` per channel."""
    return strength * jnp.mean(jnp.maximum(radiance - threshold, 0.0), axis=(0, 1))


def lens_glare(radiance: jax.Array, strength: float, threshold: float, *, veil=None) -> jax.Array:
    """Adds a uniform veil ``strength * mean(max(radiance - threshold, 0))`` (per channel) to an
    image (H, W, 3): the light of sources brighter than ``threshold`` (the sun disk) that the
    lens scatters over the whole frame. Zero when no such source is in view.

    ``veil``: (3,) the veil to add instead of the image's own (the camera's, for an image wider
    than the camera's; see the module doc)."""
    if veil is None:
        veil = glare_veil(radiance, strength, threshold)
    return radiance + jnp.asarray(veil, radiance.dtype)[None, None, :]


def vignetting_corner2(height: int, width: int, K: jax.Array) -> jax.Array:
    """Squared distance float32 (pixels^2) from the principal point to the farthest corner of an
    (H, W) image: where :func:`vignetting_map` has rho = 1."""
    K = jnp.asarray(K, jnp.float32)
    cx, cy = K[0, 2], K[1, 2]
    return jnp.maximum(cx, width - 1 - cx) ** 2 + jnp.maximum(cy, height - 1 - cy) ** 2


def vignetting_map(
    height: int, width: int, K: jax.Array, strength: float, *, corner2=None
) -> jax.Array:
    """Fall-off factor float32 (H, W): ``1 - strength * rho^2``, rho = distance from the
    principal point over the distance to the farthest image corner (1 at that corner).

    ``corner2``: that squared distance (pixels^2) of the camera's image, for an image wider than
    the camera's (:func:`vignetting_corner2`); None: this image's own. The factor is clipped at 0
    (rho can pass 1 in such an image)."""
    K = jnp.asarray(K, jnp.float32)
    v, u = jnp.meshgrid(
        jnp.arange(height, dtype=jnp.float32), jnp.arange(width, dtype=jnp.float32), indexing="ij"
    )
    cx, cy = K[0, 2], K[1, 2]
    own = corner2 is None
    corner2 = vignetting_corner2(height, width, K) if own else jnp.asarray(corner2, jnp.float32)
    rho2 = ((u - cx) ** 2 + (v - cy) ** 2) / corner2
    fall = 1.0 - strength * rho2
    return fall if own else jnp.maximum(fall, 0.0)


def vignette(radiance: jax.Array, K: jax.Array, strength: float, *, corner2=None) -> jax.Array:
    """Applies :func:`vignetting_map` (``corner2`` as there) to an image (H, W, 3)."""
    h, w = radiance.shape[0], radiance.shape[1]
    return radiance * vignetting_map(h, w, K, strength, corner2=corner2)[..., None]


def meter(radiance: jax.Array, cap: float) -> jax.Array:
    """Centre-weighted mean luminance of a linear image (H, W, 3), clipped at ``cap``; scalar.

    The weight is a Gaussian of half the image diagonal (sigma), like a camera's metering.
    """
    h, w = radiance.shape[0], radiance.shape[1]
    v, u = jnp.meshgrid(jnp.linspace(-1.0, 1.0, h), jnp.linspace(-1.0, 1.0, w), indexing="ij")
    wgt = jnp.exp(-(u * u + v * v) / (2.0 * 0.5**2))
    lum = jnp.minimum(luminance(radiance), cap)
    return jnp.sum(wgt * lum) / jnp.sum(wgt)


def auto_exposure_gains(brightness: jax.Array, cfg: EffectsConfig, initial_gain=None):
    """Gains of a lagging auto-exposure for a run of frames.

    Frame t is taken with gain ``g_t``; after it the camera measures ``g_t * b_t`` and moves its
    log gain a fraction ``ae_rate`` of the way to the target:
    ``g_{t+1} = clip(g_t * (target / (g_t b_t)) ** rate, min_gain, max_gain)``.
    So a sudden brightness change is over- or under-exposed first and recovers geometrically.

    Args:
      brightness: float (N,) metered brightness per frame (:func:`meter`), > 0.
      cfg: the effects config; with ``auto_exposure`` off every gain is ``fixed_gain``.
      initial_gain: gain of frame 0; None starts converged (``target / b_0``, clipped).

    Returns:
      (gains float32 (N,), next_gain float32 scalar: the gain of the frame after the last).
    """
    b = jnp.maximum(jnp.asarray(brightness, jnp.float32), 1e-6)
    if not cfg.auto_exposure:
        g = jnp.full_like(b, cfg.fixed_gain)
        return g, jnp.float32(cfg.fixed_gain)
    lo, hi = cfg.ae_min_gain, cfg.ae_max_gain
    g0 = jnp.clip(cfg.ae_target / b[0], lo, hi) if initial_gain is None else initial_gain
    return _auto_exposure_scan(b, jnp.asarray(g0, jnp.float32), cfg)


@functools.partial(jax.jit, static_argnames=("cfg",))
def _auto_exposure_scan(b: jax.Array, g0: jax.Array, cfg: EffectsConfig):
    """The gain recursion of :func:`auto_exposure_gains`, jitted once per config and length (an
    eager ``lax.scan`` of a fresh closure compiles again on every call)."""
    lo, hi = cfg.ae_min_gain, cfg.ae_max_gain

    def step(g, bt):
        nxt = jnp.clip(g * (cfg.ae_target / (g * bt)) ** cfg.ae_rate, lo, hi)
        return nxt, g

    nxt, gains = jax.lax.scan(step, g0, b)
    return gains, nxt


def _rodrigues(w: jax.Array) -> jax.Array:
    """Rotation matrix (3, 3) of a rotation vector w (3,) (exact, safe at 0)."""
    th2 = jnp.sum(w * w)
    th = jnp.sqrt(jnp.maximum(th2, 1e-30))
    small = th2 < 1e-8
    a = jnp.where(small, 1.0 - th2 / 6.0, jnp.sin(th) / th)
    b = jnp.where(small, 0.5 - th2 / 24.0, (1.0 - jnp.cos(th)) / jnp.maximum(th2, 1e-30))
    W = jnp.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    return jnp.eye(3) + a * W + b * jnp.matmul(W, W, precision=_HI)


def bilinear(img: jax.Array, x: jax.Array, y: jax.Array) -> jax.Array:
    """Samples img (H, W, C) at float pixel coordinates x, y (H', W') bilinearly, clamping at
    the border (``mode="nearest"``); one gather of all channels per corner."""
    h, w = img.shape[0], img.shape[1]
    x = jnp.clip(x, 0.0, w - 1.0)
    y = jnp.clip(y, 0.0, h - 1.0)
    x0 = jnp.minimum(jnp.floor(x), w - 2.0)
    y0 = jnp.minimum(jnp.floor(y), h - 2.0)
    fx, fy = (x - x0)[..., None], (y - y0)[..., None]
    i0 = y0.astype(jnp.int32) * w + x0.astype(jnp.int32)
    flat = img.reshape(h * w, img.shape[-1])
    g = lambda idx: jnp.take(flat, idx, axis=0)
    top = g(i0) * (1.0 - fx) + g(i0 + 1) * fx
    bot = g(i0 + w) * (1.0 - fx) + g(i0 + w + 1) * fx
    return top * (1.0 - fy) + bot * fy


def motion_blur(
    signal: jax.Array,
    depth: jax.Array,
    K: jax.Array,
    omega_c: jax.Array,
    vel_c: jax.Array,
    shutter_s: float,
    samples: int,
) -> jax.Array:
    """Averages each pixel along its image trail while the shutter is open.

    A static point ``X`` (camera frame at mid-exposure) is seen at time s in
    ``[-shutter/2, shutter/2]`` at ``exp(-s [omega]x) (X - s v)`` (camera angular velocity
    ``omega_c``, velocity ``vel_c``, both in the camera frame); the pixel's value is the mean of
    the image bilinearly sampled at the projections of those points. Sky (depth 0) moves by
    rotation only. The blur length is about ``f * |omega| * shutter`` pixels for a rotation.

    Args:
      signal: float32 (H, W, C) linear image.
      depth: float32 (H, W) metres, 0 = infinitely far.
      K: (3, 3) intrinsics.
      omega_c: (3,) rad/s. vel_c: (3,) m/s.
      shutter_s: seconds. samples: number of time samples (an int, or a traced int32: the
        simulator picks it per chunk from the expected blur length).

    Returns:
      float32 (H, W, C).
    """
    if isinstance(samples, int) and (samples <= 1 or shutter_s <= 0.0):
        return signal
    K = jnp.asarray(K, jnp.float32)
    h, w = depth.shape
    v, u = jnp.meshgrid(
        jnp.arange(h, dtype=jnp.float32), jnp.arange(w, dtype=jnp.float32), indexing="ij"
    )
    ray = jnp.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], jnp.ones_like(u)], -1)
    finite = depth > 0.0
    X = ray * jnp.where(finite, depth, 1.0)[..., None]
    omega_c = jnp.asarray(omega_c, jnp.float32)
    vel_c = jnp.asarray(vel_c, jnp.float32)
    n = jnp.maximum(jnp.asarray(samples, jnp.int32), 1)

    def body(i, acc):
        s = ((i.astype(jnp.float32) + 0.5) / n.astype(jnp.float32) - 0.5) * shutter_s
        R = _rodrigues(-s * omega_c)
        moved = X - jnp.where(finite, 1.0, 0.0)[..., None] * (s * vel_c)[None, None, :]
        Xs = jnp.einsum("ij,hwj->hwi", R, moved, precision=_HI)
        z = jnp.maximum(Xs[..., 2], 1e-6)
        us = K[0, 0] * Xs[..., 0] / z + K[0, 2]
        vs = K[1, 1] * Xs[..., 1] / z + K[1, 2]
        ok = Xs[..., 2] > 1e-6
        us, vs = jnp.where(ok, us, u), jnp.where(ok, vs, v)
        return acc + bilinear(signal, us, vs)

    acc = jax.lax.fori_loop(0, n, body, jnp.zeros_like(signal))
    return acc / n.astype(jnp.float32)


def sensor_noise(signal: jax.Array, key: jax.Array, read_noise: float, shot_noise: float):
    """Adds Gaussian sensor noise of variance ``shot_noise * max(signal, 0) + read_noise^2``.

    Args:
      signal: float32 (...) linear signal (1 = saturation).
      key: a jax PRNG key.
    """
    std = jnp.sqrt(shot_noise * jnp.maximum(signal, 0.0) + read_noise**2)
    return signal + std * jax.random.normal(key, signal.shape, signal.dtype)


def camera_image(
    radiance,
    depth,
    K,
    gain,
    omega_c,
    vel_c,
    key,
    cfg: EffectsConfig,
    samples=None,
    *,
    veil=None,
    corner2=None,
):
    """The camera's display image float32 (H, W, 3) in [0, 1] of one frame (see module doc).

    Args:
      radiance: float32 (H, W, 3) linear (:func:`~introspect_jax.world.render.render_view`).
      depth: float32 (H, W) metres (for motion blur).
      K: (3, 3) intrinsics.
      gain: scalar exposure gain of this frame (:func:`auto_exposure_gains`).
      omega_c, vel_c: (3,) camera angular (rad/s) and linear (m/s) velocity, camera frame.
      key: PRNG key of this frame's noise.
      cfg: :class:`EffectsConfig` (static).
      samples: blur samples (int or traced int32); None = ``cfg.blur_samples``.
      veil, corner2: for an image wider than the camera's, the camera's glare veil (3,)
        (:func:`glare_veil`) and vignetting normaliser (:func:`vignetting_corner2`); None: the
        image's own (the camera's image itself).
    """
    x = (
        lens_glare(radiance, cfg.glare_strength, cfg.glare_threshold, veil=veil)
        if cfg.lens_glare
        else radiance
    )
    x = vignette(x, K, cfg.vignetting_strength, corner2=corner2) if cfg.vignetting else x
    x = x * gain
    if cfg.motion_blur:
        n = cfg.blur_samples if samples is None else jnp.minimum(samples, cfg.blur_samples)
        x = motion_blur(x, depth, K, omega_c, vel_c, cfg.shutter_s, n)
    if cfg.noise:
        x = sensor_noise(x, key, cfg.read_noise, cfg.shot_noise)
    return to_display(x, cfg.gamma)


@functools.lru_cache(maxsize=16)
def batched_camera(cfg: EffectsConfig):
    """:func:`camera_image` vmapped over frames (radiance, depth, gain, omega, vel, key), jitted;
    a last argument ``samples`` (int32 scalar, shared by the batch) sets the blur samples."""
    fn = lambda r, d, K, g, w, v, k, n: camera_image(r, d, K, g, w, v, k, cfg, n)
    return jax.jit(jax.vmap(fn, in_axes=(0, 0, None, 0, 0, 0, 0, None)))


def blur_samples_for(omega_c, vel_c, K, cfg: EffectsConfig, near_m: float = 2.0) -> int:
    """Blur samples enough for the longest trail (pixels) of a set of frames: about one per
    pixel of ``f * (|omega| + |v| / near_m) * shutter``, between 1 and ``cfg.blur_samples``."""
    f = float(np.asarray(K)[0, 0])
    w = np.linalg.norm(np.asarray(omega_c).reshape(-1, 3), axis=-1)
    v = np.linalg.norm(np.asarray(vel_c).reshape(-1, 3), axis=-1)
    length = f * (w + v / near_m) * cfg.shutter_s
    return int(np.clip(np.ceil(length.max(initial=0.0)) + 1, 1, cfg.blur_samples))


@functools.lru_cache(maxsize=16)
def batched_meter(cfg: EffectsConfig):
    """Metered brightness (B,) of radiance (B, H, W, 3) after vignetting, jitted."""

    def fn(r, K):
        x = lens_glare(r, cfg.glare_strength, cfg.glare_threshold) if cfg.lens_glare else r
        x = vignette(x, K, cfg.vignetting_strength) if cfg.vignetting else x
        return meter(x, cfg.ae_meter_cap)

    return jax.jit(jax.vmap(fn, in_axes=(0, None)))


def exposure_flags(display: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Fractions (B,) of over-exposed (luma > 0.98) and under-exposed (luma < 0.1) pixels of
    display images (B, H, W, 3) in [0, 1]."""
    y = rgb_to_grey(np.asarray(display, np.float32))
    return (y > 0.98).mean(axis=(-1, -2)), (y < 0.1).mean(axis=(-1, -2))
