"""Stereo ground-truth depth like the paper's: OpenCV semi-global matching on a rectified pair.

Host-side (OpenCV), never inside jit. Inputs are rectified display images of the left and right
camera (right camera at ``+baseline`` along the left camera's x axis, same K).
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import cv2
import numpy as np

from introspect_jax.configs import Config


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


def _matcher(cfg: StereoConfig, width: int):
    nd = cfg.num_disparities or 16 * max(2, round(width / 80))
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


def sgbm_disparity(left: np.ndarray, right: np.ndarray, cfg: StereoConfig | None = None):
    """Left-view disparity float32 (H, W) in pixels (invalid: < 0) of a rectified pair.

    Args:
      left, right: (H, W) or (H, W, 3), uint8 or float in [0, 1] (RGB).
      cfg: matcher parameters.
    """
    cfg = cfg or StereoConfig()
    lu, ru = _to_u8(left, "left"), _to_u8(right, "right")
    if lu.shape != ru.shape:
        raise ValueError(f"sgbm: left {lu.shape} and right {ru.shape} differ in shape")
    disp = _matcher(cfg, lu.shape[1]).compute(lu, ru)
    return disp.astype(np.float32) / 16.0


def sgbm_depth(left, right, fx: float, baseline: float, cfg: StereoConfig | None = None):
    """Depth float32 (H, W) metres from a rectified pair: ``fx * baseline / disparity``, 0 where
    the match is invalid or the disparity is below ``cfg.min_disparity_px``.

    Args:
      left, right: as in :func:`sgbm_disparity`.
      fx: focal length, pixels. baseline: metres (> 0).
    """
    cfg = cfg or StereoConfig()
    if not baseline > 0:
        raise ValueError(f"sgbm_depth: baseline must be > 0, got {baseline}")
    disp = sgbm_disparity(left, right, cfg)
    ok = disp >= cfg.min_disparity_px
    return np.where(ok, fx * baseline / np.where(ok, disp, 1.0), 0.0).astype(np.float32)
