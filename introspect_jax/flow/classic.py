"""OpenCV's optical flow (base wheel): DIS and Farneback, host side, NumPy in and out.

Frames are grey uint8 (H, W) as OpenCV wants them (float [0, 1] frames are converted by
:func:`to_uint8_grey`). Flows come out float32 (H, W, 2), pixels, (dx, dy), frame0 -> frame1.
"""

from __future__ import annotations

import cv2
import numpy as np

DIS_PRESETS = {
    "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
    "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
    "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
}

# Farneback parameters used here (OpenCV's sample values, the usual choice for 320x240 video):
# pyramid scale 0.5, 3 levels, window 15, 3 iterations, poly_n 5, poly_sigma 1.2.
FARNEBACK_PARAMS = dict(
    pyr_scale=0.5, levels=3, winsize=15, iterations=3, poly_n=5, poly_sigma=1.2, flags=0
)


def to_uint8_grey(frame: np.ndarray, name: str = "frame") -> np.ndarray:
    """(H, W) grey or (H, W, 3) RGB, float in [0, 1] or uint8 -> uint8 (H, W) grey (BT.601)."""
    frame = np.asarray(frame)
    if frame.ndim == 3 and frame.shape[-1] == 3:
        if frame.dtype != np.uint8:
            frame = np.clip(np.rint(frame.astype(np.float32) * 255.0), 0, 255).astype(np.uint8)
        return cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY)
    if frame.ndim != 2:
        raise ValueError(f"{name}: expected (H, W) grey or (H, W, 3) RGB, got {frame.shape}")
    if frame.dtype == np.uint8:
        return frame
    return np.clip(np.rint(frame.astype(np.float32) * 255.0), 0, 255).astype(np.uint8)


def dis_flow(frame0: np.ndarray, frame1: np.ndarray, *, preset: str = "medium") -> np.ndarray:
    """OpenCV DIS flow (Kroeger et al. 2016) -> float32 (H, W, 2) pixels, (dx, dy)."""
    if preset not in DIS_PRESETS:
        raise ValueError(f"dis_flow: preset must be one of {sorted(DIS_PRESETS)}, got {preset!r}")
    dis = cv2.DISOpticalFlow_create(DIS_PRESETS[preset])
    f0, f1 = to_uint8_grey(frame0, "frame0"), to_uint8_grey(frame1, "frame1")
    if f0.shape != f1.shape:
        raise ValueError(f"dis_flow: frame0 {f0.shape} and frame1 {f1.shape} differ in shape")
    return dis.calc(f0, f1, None).astype(np.float32)


def farneback_flow(frame0: np.ndarray, frame1: np.ndarray) -> np.ndarray:
    """OpenCV Farneback flow (:data:`FARNEBACK_PARAMS`) -> float32 (H, W, 2), pixels."""
    f0, f1 = to_uint8_grey(frame0, "frame0"), to_uint8_grey(frame1, "frame1")
    if f0.shape != f1.shape:
        raise ValueError(f"farneback_flow: frame0 {f0.shape} and frame1 {f1.shape} differ")
    return cv2.calcOpticalFlowFarneback(f0, f1, None, **FARNEBACK_PARAMS).astype(np.float32)
