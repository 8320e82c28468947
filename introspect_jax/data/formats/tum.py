"""TUM RGB-D sequences (read by :class:`TumSequence`)::

    <name>/                     e.g. rgbd_dataset_freiburg1_xyz
      rgb/<timestamp>.png       8-bit RGB colour frames
      depth/<timestamp>.png     uint16 depth, metres * 5000
      rgb.txt, depth.txt        "timestamp filename" lists (depth.txt optional)
      groundtruth.txt           "timestamp tx ty tz qx qy qz qw" (T_w_c), own clock

Depth is associated to colour by nearest timestamp and poses are interpolated at the colour
timestamps.

Intrinsics are never guessed: ``K`` is, in this order, the ``K=`` argument, the
``intrinsics=`` argument (a camera name of :data:`TUM_INTRINSICS` or ``(fx, fy, cx, cy)``),
the ``K`` of a ``calibration.json`` in the folder (our format, which also writes ``rgb.txt``),
or the published intrinsics of the freiburg1/2/3 camera named in the folder name. A folder
with none of these raises ``ValueError`` saying how to pass them (TUM's "ros" default 525 px
is ``intrinsics="ros"``); a folder holding our format's ``meta.json`` but no
``calibration.json`` raises ``FileNotFoundError`` naming the lost ``calibration.json``.

Loud failures (``ValueError`` / ``FileNotFoundError`` naming the file): an empty ``rgb.txt`` or
``depth.txt``; a ``depth.txt`` none of whose frames lies within ``max_dt`` of any colour frame
(the message gives the time offsets); a missing ``groundtruth.txt`` (a
:class:`~introspect_jax.data.sequence.Sequence` carries ground-truth poses; pass
``require_groundtruth=False`` to open a folder without one, poses then all NaN); a
``groundtruth.txt`` that covers no colour frame (every pose would be NaN, also with
``require_groundtruth=False``); a frame whose size differs from the first colour frame's
(raised when it is read). Single frames without depth or outside the ground truth are normal
in TUM: their depth is None, their pose NaN.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from introspect_jax.data.formats.common import (
    DEPTH_FACTOR,
    _LazyBase,
    _read_list,
    check_frame_size,
    check_K,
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


def _intrinsics_K(intrinsics, where: str) -> np.ndarray:
    """``intrinsics`` (a :data:`TUM_INTRINSICS` name or ``(fx, fy, cx, cy)``) -> K (3, 3)."""
    if isinstance(intrinsics, str):
        if intrinsics not in TUM_INTRINSICS:
            raise ValueError(
                f"{where}: unknown intrinsics {intrinsics!r}; known: {', '.join(TUM_INTRINSICS)}"
            )
        intrinsics = TUM_INTRINSICS[intrinsics]
    try:
        fx, fy, cx, cy = (float(v) for v in intrinsics)
    except (TypeError, ValueError):
        raise ValueError(
            f"{where}: intrinsics must be a camera name or (fx, fy, cx, cy), got {intrinsics!r}"
        ) from None
    return check_K([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], f"{where}: intrinsics")


class TumSequence(_LazyBase):
    """A TUM RGB-D sequence folder (``rgb.txt``, ``depth.txt``, ``groundtruth.txt``).

    Depth frames are associated to colour frames by nearest timestamp within ``max_dt``
    seconds (None where none is); poses are interpolated at the colour timestamps (NaN where the
    ground truth has a gap over ``max_gap``). ``fps`` is the median frame rate, ``image_size``
    that of the first colour frame. Monocular: ``baseline`` is None and there is no stereo
    depth. See the module doc for where ``K`` comes from and what raises.

    Args:
      root: the sequence folder.
      K: float64 (3, 3) intrinsics, pixels; overrides everything else.
      intrinsics: a :data:`TUM_INTRINSICS` camera name ("freiburg1", "freiburg2", "freiburg3",
        "ros") or ``(fx, fy, cx, cy)`` in pixels; used when ``K`` is None.
      require_groundtruth: raise ``FileNotFoundError`` when ``groundtruth.txt`` is missing
        (default); False opens such a folder with all poses NaN.
      max_dt: seconds, the widest colour-depth timestamp difference associated.
      max_gap: seconds, the widest ground-truth gap interpolated over.
      depth_factor: depth PNG units a metre (TUM's 5000).
    """

    def __init__(
        self,
        root,
        *,
        K=None,
        intrinsics=None,
        require_groundtruth: bool = True,
        max_dt: float = 0.02,
        max_gap: float = 0.1,
        depth_factor: float = DEPTH_FACTOR,
    ):
        self.root = Path(root)
        if not self.root.is_dir():
            raise FileNotFoundError(f"{self.root}: TUM sequence folder not found")
        self.name = self.root.name
        self.depth_factor = depth_factor
        self.K = self._find_K(K, intrinsics)
        rpath = self.root / "rgb.txt"
        self.timestamps, self._rgb = _read_list(rpath)
        if not len(self.timestamps):
            raise ValueError(f"{rpath}: lists no frames")
        self._depth: list[str | None] = [None] * len(self.timestamps)
        dpath = self.root / "depth.txt"
        if dpath.is_file():
            self._associate(dpath, max_dt)
        gpath = self.root / "groundtruth.txt"
        if gpath.is_file():
            self.poses = self._ground_truth(gpath, max_gap)
        elif require_groundtruth:
            raise FileNotFoundError(
                f"{gpath}: file not found; a sequence needs ground-truth poses (pass "
                "require_groundtruth=False to open it with NaN poses)"
            )
        else:
            self.poses = np.full((len(self.timestamps), 4, 4), np.nan)
        dt = np.diff(self.timestamps)
        self.fps = float(1.0 / np.median(dt)) if len(dt) and np.median(dt) > 0 else 30.0
        self.baseline = None
        first = read_png(self.root / self._rgb[0])
        self.image_size = (first.shape[1], first.shape[0])

    def _find_K(self, K, intrinsics) -> np.ndarray:
        where = f"TumSequence({self.root})"
        if K is not None and intrinsics is not None:
            raise ValueError(f"{where}: pass K= or intrinsics=, not both")
        if K is not None:
            return check_K(K, f"{where}: K=")
        if intrinsics is not None:
            return _intrinsics_K(intrinsics, where)
        cpath = self.root / "calibration.json"
        if cpath.is_file():
            try:
                calib = json.loads(cpath.read_text())
            except json.JSONDecodeError as e:
                raise ValueError(f"{cpath}:{e.lineno}: invalid JSON ({e.msg})") from None
            if not isinstance(calib, dict) or "K" not in calib:
                raise ValueError(f"{cpath}: missing key 'K'")
            return check_K(calib["K"], cpath)
        if (self.root / "meta.json").is_file():
            raise FileNotFoundError(
                f"{cpath}: file not found; {self.root} holds meta.json, so it is a sequence in "
                "our format whose calibration was lost, not a TUM one (pass K= to read it anyway)"
            )
        low = self.name.lower()
        cam = next((c for c in ("freiburg1", "freiburg2", "freiburg3") if c in low), None)
        if cam is None:
            raise ValueError(
                f"{self.root}: no intrinsics for this TUM folder: its name holds no "
                "freiburg1/freiburg2/freiburg3 and it has no calibration.json; pass "
                "intrinsics='freiburg1' (or 'freiburg2', 'freiburg3', 'ros' = TUM's default "
                "525, 525, 319.5, 239.5), intrinsics=(fx, fy, cx, cy) or K= (3x3, pixels)"
            )
        return _intrinsics_K(cam, where)

    def _associate(self, dpath: Path, max_dt: float) -> None:
        dts, dnames = _read_list(dpath)
        if not len(dts):
            raise ValueError(f"{dpath}: lists no frames (remove it for a sequence without depth)")
        order = np.argsort(dts, kind="stable")
        right = np.searchsorted(dts[order], self.timestamps)  # 0 .. len(dts)
        a = order[np.maximum(right - 1, 0)]
        b = order[np.minimum(right, len(dts) - 1)]
        nearer_b = np.abs(dts[b] - self.timestamps) < np.abs(dts[a] - self.timestamps)
        nearest = np.where(nearer_b, b, a)  # the nearest depth frame (the earlier on a tie)
        off = dts[nearest] - self.timestamps  # depth - colour, seconds
        ok = np.abs(off) <= max_dt
        if not ok.any():
            raise ValueError(
                f"{dpath}: no depth frame lies within max_dt={max_dt:g} s of any of the "
                f"{len(self.timestamps)} rgb.txt frames: the nearest depth is "
                f"{np.min(np.abs(off)):.3f} s away (depth - rgb offsets {off.min():+.3f} .. "
                f"{off.max():+.3f} s, median {np.median(off):+.3f} s); are the clocks offset? "
                "(max_dt= widens the window)"
            )
        self._depth = [dnames[j] if k else None for j, k in zip(nearest, ok, strict=True)]

    def _ground_truth(self, gpath: Path, max_gap: float) -> np.ndarray:
        gt_t, gt_T = read_tum_trajectory(gpath)
        if not len(gt_t):
            raise ValueError(f"{gpath}: holds no poses")
        order = np.argsort(gt_t)
        gt_t, gt_T = gt_t[order], gt_T[order]
        poses = _slerp_poses(self.timestamps, gt_t, gt_T, max_gap)
        if np.isnan(poses).all():
            raise ValueError(
                f"{gpath}: no rgb.txt frame lies within the ground truth (poses "
                f"{gt_t[0]:.3f} .. {gt_t[-1]:.3f} s, frames {self.timestamps.min():.3f} .. "
                f"{self.timestamps.max():.3f} s, gaps over max_gap={max_gap:g} s not bridged)"
            )
        return poses

    def rgb(self, i: int) -> np.ndarray:
        path = self.root / self._rgb[self._check(i)]
        img = check_frame_size(read_png(path), path, self.image_size, "the first rgb.txt frame")
        if img.ndim == 2:
            img = np.repeat(img[..., None], 3, -1)
        return img.astype(np.float32) / 255.0

    def depth(self, i: int) -> np.ndarray | None:
        name = self._depth[self._check(i)]
        if name is None:
            return None
        path = self.root / name
        d = read_depth_png(path, self.depth_factor)
        return check_frame_size(d, path, self.image_size, "the first rgb.txt frame")

    def stereo_depth(self, i: int) -> None:
        return None
