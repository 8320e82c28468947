"""KITTI odometry sequences (read by :class:`KittiSequence`)::

    <root>/
      sequences/NN/
        image_0/000000.png      8-bit grey, left camera     image_1/  grey, right camera
        image_2/000000.png      8-bit RGB, left camera      image_3/  RGB, right camera
        calib.txt               "Pn: 12 numbers" rectified 3x4 projection matrices P0..P3
        times.txt               one timestamp (seconds) a line
      poses/NN.txt              12 numbers a line, 3x4 row-major T_w_c0   [00-10 only]

``K`` and the stereo baseline come from the projection matrices; stereo depth is computed on
demand (SGBM, :func:`introspect_jax.data.stereo.sgbm_depth`).

A :class:`~introspect_jax.data.sequence.Sequence` carries ground-truth poses, so a missing
``poses/NN.txt`` raises ``FileNotFoundError`` naming it; ``require_groundtruth=False`` opens
such a sequence (the test sequences 11-21) with all poses NaN. ``K`` is checked when opened
(finite, positive focal length: ``ValueError`` naming ``calib.txt``), and a frame whose size
differs from the first left frame's raises ``ValueError`` naming the PNG when it is read.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from introspect_jax.data.formats.common import (
    _LazyBase,
    _lines,
    _numbers,
    check_frame_size,
    check_K,
    read_png,
)
from introspect_jax.image import rgb_to_grey


def read_kitti_calib(path) -> dict[str, np.ndarray]:
    """``calib.txt`` -> {"P0": (3, 4), ...} (lines ``Pn: 12 numbers``; other keys kept)."""
    path = Path(path)
    out = {}
    for n, line in _lines(path):
        if ":" not in line:
            raise ValueError(f"{path}:{n}: expected 'KEY: numbers', got {line.strip()!r}")
        key, rest = line.split(":", 1)
        vals = _numbers(path, n, rest, 12, f"3x4 projection matrix {key.strip()}")
        out[key.strip()] = vals.reshape(3, 4)
    for k in ("P0", "P1", "P2", "P3"):
        if k not in out:
            raise ValueError(f"{path}: missing projection matrix {k}")
    return out


def read_kitti_poses(path) -> np.ndarray:
    """``poses/NN.txt`` (12 numbers a line, 3x4 row-major camera-0-to-world) -> (N, 4, 4)."""
    path = Path(path)
    T = []
    for n, line in _lines(path):
        M = np.eye(4)
        M[:3, :] = _numbers(path, n, line, 12, "3x4 pose, row-major").reshape(3, 4)
        T.append(M)
    return np.asarray(T, np.float64).reshape(-1, 4, 4)


class KittiSequence(_LazyBase):
    """A KITTI odometry sequence: ``<root>/sequences/NN/{image_0..3, calib.txt, times.txt}`` and
    ``<root>/poses/NN.txt`` (required unless ``require_groundtruth=False``: sequences 11-21
    have none, their poses are then NaN).

    ``color=False`` reads the grey pair (image_0 left, image_1 right; ``rgb`` repeats grey in
    three channels), ``color=True`` the colour pair (image_2, image_3). ``K`` and the baseline
    come from the rectified projection matrices; poses are of the chosen left camera
    (``T_w_c2 = T_w_c0 T_c0_c2`` for colour). :meth:`stereo_depth` runs
    :func:`introspect_jax.data.stereo.sgbm_depth` on the pair (the paper's kind of ground
    truth); :meth:`depth` is None (KITTI odometry has no dense depth).
    """

    def __init__(
        self,
        root,
        sequence: str | int = "00",
        *,
        color: bool = False,
        stereo=None,
        require_groundtruth: bool = True,
    ):
        self.root = Path(root)
        seq = f"{int(sequence):02d}" if str(sequence).isdigit() else str(sequence)
        self.name = f"kitti_{seq}"
        self.dir = self.root / "sequences" / seq
        if not self.dir.is_dir():
            raise FileNotFoundError(f"{self.dir}: KITTI sequence folder not found")
        cpath = self.dir / "calib.txt"
        calib = read_kitti_calib(cpath)
        left, right = ("P2", "P3") if color else ("P0", "P1")
        self._cams = ("image_2", "image_3") if color else ("image_0", "image_1")
        P_l, P_r = calib[left], calib[right]
        self.K = check_K(P_l[:, :3], f"{cpath}: {left}")
        fx = self.K[0, 0]
        self.baseline = float((P_l[0, 3] - P_r[0, 3]) / fx)
        tpath = self.dir / "times.txt"
        ts = [_numbers(tpath, n, line, 1, "timestamp")[0] for n, line in _lines(tpath)]
        self.timestamps = np.asarray(ts, np.float64)
        ppath = self.root / "poses" / f"{seq}.txt"
        if ppath.is_file():
            T0 = read_kitti_poses(ppath)
            if len(T0) != len(self.timestamps):
                raise ValueError(
                    f"{ppath}: {len(T0)} poses but {tpath} has {len(self.timestamps)} timestamps"
                )
            t_l = np.linalg.solve(self.K, P_l[:, 3])  # P = K [I | t]: X_cam = X_cam0 + t
            T_c0_c = np.eye(4)
            T_c0_c[:3, 3] = -t_l
            self.poses = T0 @ T_c0_c
        elif require_groundtruth:
            raise FileNotFoundError(
                f"{ppath}: file not found (KITTI has poses for sequences 00-10 only); pass "
                "require_groundtruth=False to open it with NaN poses"
            )
        else:
            self.poses = np.full((len(self.timestamps), 4, 4), np.nan)
        dt = np.diff(self.timestamps)
        self.fps = float(1.0 / np.median(dt)) if len(dt) and np.median(dt) > 0 else 10.0
        self.color = color
        self._stereo_cfg = stereo
        self.image_size = None
        if len(self.timestamps):
            h, w = self._read(0, 0).shape[:2]
            self.image_size = (w, h)
        else:
            self.image_size = (0, 0)

    def _read(self, cam: int, i: int) -> np.ndarray:
        path = self.dir / self._cams[cam] / f"{self._check(i):06d}.png"
        img = read_png(path)
        if self.image_size is None:  # the first left frame, which sets the size
            return img
        return check_frame_size(img, path, self.image_size, f"the first {self._cams[0]} frame")

    def _as_rgb(self, img: np.ndarray) -> np.ndarray:
        if img.ndim == 2:
            img = np.repeat(img[..., None], 3, -1)
        return img.astype(np.float32) / 255.0

    def rgb(self, i: int) -> np.ndarray:
        return self._as_rgb(self._read(0, i))

    def right(self, i: int) -> np.ndarray:
        return self._as_rgb(self._read(1, i))

    def grey(self, i: int) -> np.ndarray:
        img = self._read(0, i)
        if img.ndim == 3:
            return rgb_to_grey(img.astype(np.float32) / 255.0)
        return img.astype(np.float32) / 255.0

    def depth(self, i: int) -> None:
        return None

    def stereo_depth(self, i: int) -> np.ndarray:
        from introspect_jax.data.stereo import sgbm_depth

        return sgbm_depth(
            self._read(0, i), self._read(1, i), float(self.K[0, 0]), self.baseline, self._stereo_cfg
        )
