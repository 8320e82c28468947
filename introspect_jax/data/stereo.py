"""Stereo ground-truth depth like the paper's: OpenCV semi-global matching on a rectified pair.

Host-side (OpenCV), never inside jit. Inputs are rectified display images of the left and right
camera (right camera at ``+baseline`` along the left camera's x axis, same K).

The blind band and how to avoid it: SGBM searches disparities ``0 .. D - 1``
(:func:`num_disparities`, D of the camera's width W) and leaves the leftmost D columns of the
left view unmatched (their match would lie left of the right image). A pair of real cameras
(EuRoC, KITTI, TUM) keeps that band: 0 there. A renderer can do better: with ``pad_left=D`` the
pair carries D more columns to the left of the camera's W (the right view rendered wider, with
its principal point shifted by D), SGBM runs on the widened pair and the result is cropped back
to the camera's W columns, so every camera column gets its full disparity range. The left view
needs only :data:`LEFT_CONTEXT_PX` columns of its own extension (the rest is never read).
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import cv2
import numpy as np

from introspect_jax.configs import Config

# Columns left of the first matched column that OpenCV's SGBM reads in the left view: its cost
# uses the 3-tap x-derivative prefilter at the neighbouring column (Birchfield-Tomasi), which
# reads one more. With these two columns real, the rest of a left extension changes nothing
# (tests/test_stereo_band.py checks it against the installed OpenCV).
LEFT_CONTEXT_PX = 2


@dataclasses.dataclass(frozen=True)
class StereoConfig(Config):
    """``cv2.StereoSGBM`` parameters (P1/P2 follow OpenCV's recommendation for 3 channels)."""

    RANGES: ClassVar[dict[str, str]] = {
        "num_disparities": ">= 16",
        "block_size": ">= 1",
        "uniqueness_ratio": ">= 0",
        "speckle_window": ">= 0",
        "speckle_range": ">= 0",
        "min_disparity_px": ">= 0",
    }

    # Disparity search range, pixels (multiple of 16); None: 16 * max(2, round(width / 80)).
    num_disparities: int | None = None
    # Matching block size (odd), pixels.
    block_size: int = 5
    # Uniqueness margin, percent.
    uniqueness_ratio: int = 10
    # Speckle filter: largest region size treated as noise, and its disparity variation.
    speckle_window: int = 100
    speckle_range: int = 2
    # Left-right consistency tolerance, pixels (-1 disables the check).
    disp12_max_diff: int = 1
    # "sgbm" (5 directions), "sgbm_3way" (faster), "hh" (8 directions, full DP).
    mode: str = "sgbm_3way"
    # Disparities below this (pixels) are treated as invalid (depth 0).
    min_disparity_px: float = 0.5
    # Match on the clean (effect-free) pair instead of the camera images.
    use_clean_images: bool = False

    def __post_init__(self):
        if self.num_disparities is not None and (
            self.num_disparities <= 0 or self.num_disparities % 16
        ):
            raise ValueError("StereoConfig.num_disparities must be a positive multiple of 16")
        if self.block_size < 1 or self.block_size % 2 == 0:
            raise ValueError("StereoConfig.block_size must be odd and >= 1")
        if self.mode not in ("sgbm", "sgbm_3way", "hh"):
            raise ValueError(f"StereoConfig.mode {self.mode!r} not in ('sgbm', 'sgbm_3way', 'hh')")


def num_disparities(cfg: StereoConfig, width: int) -> int:
    """The disparity range D (pixels) searched for a camera ``width`` pixels wide:
    ``cfg.num_disparities``, or ``16 * max(2, round(width / 80))``. SGBM leaves the leftmost D
    columns unmatched; it is the ``pad_left`` of :func:`sgbm_disparity` that removes that band."""
    return int(cfg.num_disparities or 16 * max(2, round(int(width) / 80)))


def _matcher(cfg: StereoConfig, width: int):
    nd = num_disparities(cfg, width)
    bs = cfg.block_size
    mode = {
        "sgbm": cv2.STEREO_SGBM_MODE_SGBM,
        "sgbm_3way": cv2.STEREO_SGBM_MODE_SGBM_3WAY,
        "hh": cv2.STEREO_SGBM_MODE_HH,
    }[cfg.mode]
    return cv2.StereoSGBM_create(
        minDisparity=0,
        numDisparities=nd,
        blockSize=bs,
        P1=8 * 3 * bs * bs,
        P2=32 * 3 * bs * bs,
        disp12MaxDiff=cfg.disp12_max_diff,
        uniquenessRatio=cfg.uniqueness_ratio,
        speckleWindowSize=cfg.speckle_window,
        speckleRange=cfg.speckle_range,
        mode=mode,
    )


def _to_u8(img: np.ndarray, name: str) -> np.ndarray:
    img = np.asarray(img)
    if img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[-1] not in (1, 3)):
        raise ValueError(f"sgbm: {name} must be (H, W) or (H, W, 3), got shape {img.shape}")
    if img.dtype == np.uint8:
        return img
    if not np.all(np.isfinite(img)):
        raise ValueError(f"sgbm: {name} contains non-finite values")
    return np.round(np.clip(img, 0.0, 1.0) * 255.0).astype(np.uint8)


def sgbm_disparity(
    left: np.ndarray, right: np.ndarray, cfg: StereoConfig | None = None, *, pad_left: int = 0
):
    """Left-view disparity float32 (H, W) in pixels (invalid: < 0) of a rectified pair.

    Args:
      left, right: (H, W) or (H, W, 3), uint8 or float in [0, 1] (RGB). With ``pad_left``,
        ``right`` is (H, W + pad_left[, 3]): the camera's W columns with ``pad_left`` more of
        the same scene to their left; ``left`` is (H, W + k[, 3]), 0 <= k <= pad_left, the
        camera's columns with k of its own extension, widened to ``pad_left`` by repeating its
        first column. SGBM never matches those columns and reads only the last
        :data:`LEFT_CONTEXT_PX` of them, so k = 2 gives what a full extension gives; with k = 0
        the first camera columns' disparities differ slightly (by 1/16 px, mostly).
      cfg: matcher parameters; the disparity range is that of the camera width W.
      pad_left: 0 (a real pair: the leftmost D columns come back invalid), or exactly
        D = :func:`num_disparities` ``(cfg, W)``, the range searched (every column is matched).

    Returns:
      float32 (H, W): the camera's columns only (the extension cropped off).
    """
    cfg = cfg or StereoConfig()
    lu, ru = _to_u8(left, "left"), _to_u8(right, "right")
    pad = int(pad_left)
    width = ru.shape[1] - pad
    if pad < 0 or width < 1:
        raise ValueError(f"sgbm: pad_left {pad} must be >= 0 and less than right's width")
    if pad:
        nd = num_disparities(cfg, width)
        if pad != nd:
            raise ValueError(
                f"sgbm: pad_left must be 0 or the disparity range searched for the camera's "
                f"width {width}, {nd}; got {pad}"
            )
        k = lu.shape[1] - width
        if 0 <= k < pad and lu.shape[0] == ru.shape[0]:
            lu = np.concatenate([np.repeat(lu[:, :1], pad - k, axis=1), lu], axis=1)
    if lu.shape != ru.shape:
        extra = f" (right carries pad_left={pad} extra columns, left 0 to {pad})" if pad else ""
        raise ValueError(f"sgbm: left {lu.shape} and right {ru.shape} differ in shape{extra}")
    disp = _matcher(cfg, width).compute(lu, ru)
    return disp[:, pad:].astype(np.float32) / 16.0


def sgbm_depth(
    left,
    right,
    fx: float,
    baseline: float,
    cfg: StereoConfig | None = None,
    *,
    pad_left: int = 0,
):
    """Depth float32 (H, W) metres from a rectified pair: ``fx * baseline / disparity``, 0 where
    the match is invalid or the disparity is below ``cfg.min_disparity_px``.

    Args:
      left, right, pad_left: as in :func:`sgbm_disparity` (W is the camera's width; with
        ``pad_left`` the pair is widened to the left and the depth cropped back to W columns).
      fx: focal length, pixels. baseline: metres (> 0).
    """
    cfg = cfg or StereoConfig()
    if not baseline > 0:
        raise ValueError(f"sgbm_depth: baseline must be > 0, got {baseline}")
    disp = sgbm_disparity(left, right, cfg, pad_left=pad_left)
    ok = disp >= cfg.min_disparity_px
    return np.where(ok, fx * baseline / np.where(ok, disp, 1.0), 0.0).astype(np.float32)
