"""Image conventions that training and inference share, one function each, NumPy and JAX.

* :func:`rgb_to_grey`: BT.601 luma, ``0.299 R + 0.587 G + 0.114 B``, float32 in [0, 1]; the
  grey image of the VO, the flow and every feature computed on grey.
* :func:`resize_area`: OpenCV's ``INTER_AREA`` resize, the one the network's inputs are made
  with (frames, flow-store levels, grey frames at flow size). NumPy arrays go through
  ``cv2.resize`` itself; JAX arrays (traceable, inside a jitted step such as the online
  introspector's) through the same operator written as two weight matrices, built on the host
  from the sizes alone with OpenCV's own rules: area coverage when no axis is enlarged, else its
  two-tap "area mode" interpolation. The two agree to float32 rounding (tested against
  ``cv2.resize``), so training and online scoring see the same network inputs.

Images: float (H, W) or (H, W, C), NHWC without the batch axis; sizes are ``(width, height)``
as in OpenCV.
"""

from __future__ import annotations

import functools
import math

import numpy as np

LUMA = (0.299, 0.587, 0.114)  # BT.601 weights of R, G, B


def _is_jax(x) -> bool:
    import jax

    return isinstance(x, jax.Array)


def rgb_to_grey(rgb):
    """float RGB (..., 3) in [0, 1] -> float32 grey (...) in [0, 1] (BT.601 luma).

    NumPy in, NumPy out; a JAX array (or tracer) in, a JAX array out.
    """
    if _is_jax(rgb):
        import jax.numpy as jnp

        x = rgb.astype(jnp.float32)
        return x[..., 0] * LUMA[0] + x[..., 1] * LUMA[1] + x[..., 2] * LUMA[2]
    x = np.asarray(rgb, np.float32)
    return (x[..., 0] * LUMA[0] + x[..., 1] * LUMA[1] + x[..., 2] * LUMA[2]).astype(np.float32)


# ---------------------------------------------------------------------------------------------
# INTER_AREA.


def _area_weights(src: int, dst: int) -> np.ndarray:
    """(dst, src) area-coverage weights of one axis (OpenCV ``computeResizeAreaTab``)."""
    scale = src / dst
    w = np.zeros((dst, src), np.float64)
    for dx in range(dst):
        fsx1 = dx * scale
        fsx2 = fsx1 + scale
        cell = min(scale, src - fsx1)
        sx1, sx2 = math.ceil(fsx1), math.floor(fsx2)
        sx2 = min(sx2, src - 1)
        sx1 = min(sx1, sx2)
        if sx1 - fsx1 > 1e-3:
            w[dx, sx1 - 1] += (sx1 - fsx1) / cell
        for sx in range(sx1, sx2):
            w[dx, sx] += 1.0 / cell
        if fsx2 - sx2 > 1e-3:
            w[dx, sx2] += min(min(fsx2 - sx2, 1.0), cell) / cell
    return w


def _area_mode_linear_weights(src: int, dst: int) -> np.ndarray:
    """(dst, src) two-tap weights of one axis in OpenCV's INTER_AREA "area mode" (used when
    the other rules do not apply, i.e. when some axis is enlarged)."""
    scale, inv = src / dst, dst / src
    w = np.zeros((dst, src), np.float64)
    for dx in range(dst):
        sx = math.floor(dx * scale)
        fx = np.float32((dx + 1) - (sx + 1) * inv)
        fx = np.float32(0.0) if fx <= 0 else fx - np.float32(math.floor(fx))
        if sx < 0:
            fx, sx = np.float32(0.0), 0
        if sx >= src - 1:
            fx, sx = np.float32(0.0), src - 1
        w[dx, sx] += 1.0 - fx
        if fx:
            w[dx, sx + 1] += fx
    return w


@functools.lru_cache(maxsize=64)
def area_matrices(src_size: tuple[int, int], dst_size: tuple[int, int]):
    """``(Wy (dst_h, src_h), Wx (dst_w, src_w))`` float32 such that ``Wy @ img @ Wx.T`` is
    ``cv2.resize(img, dst_size, interpolation=cv2.INTER_AREA)`` (sizes ``(width, height)``)."""
    (sw, sh), (dw, dh) = tuple(map(int, src_size)), tuple(map(int, dst_size))
    if min(sw, sh, dw, dh) < 1:
        raise ValueError(f"resize_area: sizes must be >= 1, got {src_size} -> {dst_size}")
    fn = _area_weights if (sw >= dw and sh >= dh) else _area_mode_linear_weights
    return fn(sh, dh).astype(np.float32), fn(sw, dw).astype(np.float32)


def resize_area(img, size: tuple[int, int]):
    """OpenCV ``INTER_AREA`` resize of (H, W) or (H, W, C) to ``size = (width, height)``.

    NumPy (any dtype cv2 takes; uint8 stays uint8, rounded as OpenCV does; any C, four
    channels at a time) goes through ``cv2.resize``; a JAX array goes through
    :func:`area_matrices` (float32 out, traceable). The output keeps the input's rank.
    """
    w, h = int(size[0]), int(size[1])
    if _is_jax(img):
        import jax
        import jax.numpy as jnp

        H, W = img.shape[:2]
        if (W, H) == (w, h):
            return img.astype(jnp.float32)
        wy, wx = area_matrices((W, H), (w, h))
        hi = jax.lax.Precision.HIGHEST
        x = img.astype(jnp.float32)
        if x.ndim == 2:
            return jnp.einsum("yh,hw,xw->yx", wy, x, wx, precision=hi)
        return jnp.einsum("yh,hwc,xw->yxc", wy, x, wx, precision=hi)
    import cv2

    img = np.asarray(img)
    if img.ndim == 2:
        return cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
    parts = []
    for c in range(0, img.shape[-1], 4):
        r = cv2.resize(
            np.ascontiguousarray(img[..., c : c + 4]), (w, h), interpolation=cv2.INTER_AREA
        )
        parts.append(r if r.ndim == 3 else r[..., None])
    return np.concatenate(parts, axis=-1)
