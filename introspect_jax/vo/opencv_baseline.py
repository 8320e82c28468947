"""OpenCV 5 ``cv2.Odometry`` (RGB = direct photometric alignment) as the peer baseline of
:func:`introspect_jax.vo.align`. Host-side only.

API (checked by introspection on OpenCV 5.1): ``cv2.OdometrySettings`` with a float32 camera
matrix, ``cv2.Odometry(cv2.OdometryType_RGB, settings, cv2.OdometryAlgoType_COMMON)``,
frames ``cv2.OdometryFrame(image=uint8 grey, depth=float32 metres)``, ``prepareFrames``, then
``compute(src, dst) -> (ok, Rt)`` where ``Rt`` maps source-frame points into the destination
frame, i.e. our ``T_cur_ref`` with src = reference.
"""

from __future__ import annotations

import cv2
import numpy as np


def make_odometry(
    K: np.ndarray,
    *,
    max_depth: float = 50.0,
    max_translation: float = 1.0,
    max_rotation_deg: float = 30.0,
    max_depth_diff: float | None = None,
    iter_counts=None,
):
    """A configured ``cv2.Odometry`` (RGB). The default per-pair limits of OpenCV (0.15 m,
    15 degrees) are raised so that large test motions are not refused outright.
    ``max_depth_diff`` (metres; None keeps OpenCV's 0.07) is the largest difference between a
    warped source depth and the destination depth at which a pixel still counts as matched:
    0.5 lets it converge on motions (and depth errors) larger than 7 cm."""
    s = cv2.OdometrySettings()
    s.setCameraMatrix(np.asarray(K, np.float32))
    s.setMaxDepth(float(max_depth))
    s.setMaxTranslation(float(max_translation))
    s.setMaxRotation(float(max_rotation_deg))
    if max_depth_diff is not None:
        s.setMaxDepthDiff(float(max_depth_diff))
    if iter_counts is not None:
        s.setIterCounts(np.asarray(iter_counts, np.int32).reshape(-1, 1))
    return cv2.Odometry(cv2.OdometryType_RGB, s, cv2.OdometryAlgoType_COMMON)


def _u8(img: np.ndarray) -> np.ndarray:
    return np.clip(np.asarray(img, np.float32) * 255.0 + 0.5, 0, 255).astype(np.uint8)


def opencv_align(odometry, image_ref, depth_ref, image_cur, depth_cur=None):
    """Runs ``cv2.Odometry`` on one pair.

    Args:
      odometry: from :func:`make_odometry`.
      image_ref, image_cur: float32 (H, W) grey in [0, 1] (converted to uint8).
      depth_ref: float32 (H, W) metres (0 = unknown).
      depth_cur: float32 (H, W) metres. OpenCV's RGB odometry also masks the destination frame
        by its depth (measured here: with an all-zero ``depth_cur`` it returns ok = False), so
        the benchmark gives it the exact current depth, which our ``align`` does not get; None
        uses ``depth_ref`` as a stand-in.

    Returns:
      ``(ok, T_cur_ref float64 (4, 4))``.
    """
    depth_ref = np.asarray(depth_ref, np.float32)
    depth_cur = depth_ref if depth_cur is None else np.asarray(depth_cur, np.float32)
    src = cv2.OdometryFrame(image=_u8(image_ref), depth=depth_ref)
    dst = cv2.OdometryFrame(image=_u8(image_cur), depth=depth_cur)
    odometry.prepareFrames(src, dst)
    ok, Rt = odometry.compute(src, dst)
    return bool(ok), np.asarray(Rt, np.float64)
