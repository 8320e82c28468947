"""TUM RGB-D sequences (read by :class:`TumSequence`)::

    <name>/                     e.g. rgbd_dataset_freiburg1_xyz
      rgb/<timestamp>.png       8-bit RGB colour frames
      depth/<timestamp>.png     uint16 depth, metres * 5000
      rgb.txt, depth.txt        "timestamp filename" lists (depth.txt optional)
      groundtruth.txt           "timestamp tx ty tz qx qy qz qw" (T_w_c), own clock  [optional]

Depth is associated to colour by nearest timestamp and poses are interpolated at the colour
timestamps; ``K`` defaults to the published intrinsics of the freiburg camera in the name.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from introspect_jax.data.formats.common import (
    DEPTH_FACTOR,
    _LazyBase,
    _read_list,
    quat_to_rot,
    read_depth_png,
    read_png,
    read_tum_trajectory,
    rot_to_quat,
)

# Published intrinsics of the TUM RGB-D colour cameras (fx, fy, cx, cy); "ros" = their default.
TUM_INTRINSICS = {
    "freiburg1": (517.3, 516.5, 318.6, 255.3),
    "freiburg2": (520.9, 521.0, 325.1, 249.7),
    "freiburg3": (535.4, 539.2, 320.1, 247.6),
    "ros": (525.0, 525.0, 319.5, 239.5),
}


def _slerp_poses(t_q: np.ndarray, t: np.ndarray, T: np.ndarray, max_gap: float) -> np.ndarray:
    """Poses at times t_q interpolated between the samples (t, T) (linear translation, slerp
    rotation); NaN where the bracketing samples are missing or more than max_gap apart."""
    out = np.full((len(t_q), 4, 4), np.nan)
    if len(t) == 0:
        return out
    q = rot_to_quat(T[:, :3, :3])
    hi = np.searchsorted(t, t_q)
    for k, (tq, h) in enumerate(zip(t_q, hi, strict=True)):
        if h < len(t) and abs(t[h] - tq) < 1e-9:
            out[k] = T[h]
            continue
        if h == 0 or h >= len(t) or t[h] - t[h - 1] > max_gap:
            continue
        lo = h - 1
        a = (tq - t[lo]) / (t[h] - t[lo])
        q0, q1 = q[lo], q[h]
        if np.dot(q0, q1) < 0:
            q1 = -q1
        dot = np.clip(np.dot(q0, q1), -1.0, 1.0)
        th = np.arccos(dot)
        if th < 1e-8:
            qi = q0
        else:
            qi = (np.sin((1 - a) * th) * q0 + np.sin(a * th) * q1) / np.sin(th)
        M = np.eye(4)
        M[:3, :3] = quat_to_rot(qi)
        M[:3, 3] = (1 - a) * T[lo, :3, 3] + a * T[h, :3, 3]
        out[k] = M
    return out


class TumSequence(_LazyBase):
    """A TUM RGB-D sequence folder (``rgb.txt``, ``depth.txt``, ``groundtruth.txt``).

    Depth frames are associated to colour frames by nearest timestamp within ``max_dt``
    seconds (None where none is); poses are interpolated at the colour timestamps (NaN where the
    ground truth has a gap over ``max_gap``). ``K`` defaults to the published intrinsics of the
    freiburg camera named in the folder name (ROS defaults otherwise). ``fps`` is the median
    frame rate. Monocular: ``baseline`` is None and there is no stereo depth.
    """

    def __init__(
        self,
        root,
        *,
        K=None,
        max_dt: float = 0.02,
        max_gap: float = 0.1,
        depth_factor: float = DEPTH_FACTOR,
    ):
        self.root = Path(root)
        if not self.root.is_dir():
            raise FileNotFoundError(f"{self.root}: TUM sequence folder not found")
        self.name = self.root.name
        self.depth_factor = depth_factor
        self.timestamps, self._rgb = _read_list(self.root / "rgb.txt")
        if (self.root / "depth.txt").is_file():
            dts, dnames = _read_list(self.root / "depth.txt")
        else:
            dts, dnames = np.zeros(0), []
        self._depth: list[str | None] = []
        for t in self.timestamps:
            if len(dts):
                j = int(np.argmin(np.abs(dts - t)))
                self._depth.append(dnames[j] if abs(dts[j] - t) <= max_dt else None)
            else:
                self._depth.append(None)
        gpath = self.root / "groundtruth.txt"
        if gpath.is_file():
            gt_t, gt_T = read_tum_trajectory(gpath)
            order = np.argsort(gt_t)
            self.poses = _slerp_poses(self.timestamps, gt_t[order], gt_T[order], max_gap)
        else:
            self.poses = np.full((len(self.timestamps), 4, 4), np.nan)
        if K is None:
            cam = next(
                (c for c in ("freiburg1", "freiburg2", "freiburg3") if c in self.name), "ros"
            )
            fx, fy, cx, cy = TUM_INTRINSICS[cam]
            K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]
        self.K = np.asarray(K, np.float64)
        dt = np.diff(self.timestamps)
        self.fps = float(1.0 / np.median(dt)) if len(dt) and np.median(dt) > 0 else 30.0
        self.baseline = None
        self.image_size = (640, 480)
        if len(self.timestamps):
            h, w = self.rgb(0).shape[:2]
            self.image_size = (w, h)

    def rgb(self, i: int) -> np.ndarray:
        img = read_png(self.root / self._rgb[self._check(i)])
        if img.ndim == 2:
            img = np.repeat(img[..., None], 3, -1)
        return img.astype(np.float32) / 255.0

    def depth(self, i: int) -> np.ndarray | None:
        name = self._depth[self._check(i)]
        return None if name is None else read_depth_png(self.root / name, self.depth_factor)

    def stereo_depth(self, i: int) -> None:
        return None
