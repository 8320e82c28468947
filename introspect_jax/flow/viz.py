"""Flow pictures: the usual colour coding (hue = direction, brightness = magnitude), host side."""

from __future__ import annotations

import cv2
import numpy as np


def flow_to_rgb(flow: np.ndarray, max_magnitude: float | None = None) -> np.ndarray:
    """float32 (H, W, 2) pixels -> uint8 (H, W, 3) RGB.

    Hue is the direction (0 deg = +x = red, then through yellow and green as the angle grows
    towards +y, image-down), saturation 1, value the magnitude divided by ``max_magnitude``
    (None = the largest magnitude in ``flow``), clipped to 1. Zero flow is black.
    """
    flow = np.asarray(flow, np.float32)
    if flow.ndim != 3 or flow.shape[-1] != 2:
        raise ValueError(f"flow_to_rgb: flow must be (H, W, 2), got {flow.shape}")
    mag, ang = cv2.cartToPolar(flow[..., 0], flow[..., 1], angleInDegrees=True)
    top = float(mag.max()) if max_magnitude is None else float(max_magnitude)
    hsv = np.zeros((*flow.shape[:2], 3), np.uint8)
    hsv[..., 0] = np.round(ang / 2).astype(np.uint8) % 180
    hsv[..., 1] = 255
    hsv[..., 2] = np.round(np.clip(mag / max(top, 1e-9), 0, 1) * 255).astype(np.uint8)
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
