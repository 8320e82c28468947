"""EuRoC MAV / ASL stereo sequences (read by :class:`EurocSequence`)::

    <root>/                         (``root`` may also be the ``mav0`` folder itself)
      mav0/
        cam0/data.csv               "#timestamp [ns],filename" then "<ns>,<ns>.png" lines
        cam0/data/<ns>.png          8-bit grey, left camera, raw (distorted, unrectified)
        cam0/sensor.yaml            %YAML:1.0: intrinsics [fu, fv, cu, cv], resolution [w, h],
                                    distortion_model radial-tangential,
                                    distortion_coefficients [k1, k2, p1, p2], rate_hz,
                                    T_BS {rows: 4, cols: 4, data: 16 numbers row-major}
        cam1/...                    the same for the right camera
        state_groundtruth_estimate0/data.csv   [optional] "<ns>, p_RS_R x y z, q_RS w x y z, ..."
        body.yaml, imu0/, leica0/, ...          (not read)

Timestamps are nanoseconds in the CSVs and float64 seconds in the sequence. A cam0 frame is
paired with the nearest cam1 frame (by timestamp); a cam0 frame without a cam1 partner within
``max_dt`` seconds is dropped from the sequence (``num_dropped``, ``dropped_timestamps``).
CSV lines may end in CRLF, ``#`` lines are comments (the header), columns after the second
(or, for the ground truth, the eighth) are ignored; a malformed line raises ``ValueError``
naming ``file:line``.

``sensor.yaml`` is read with OpenCV's ``cv2.FileStorage`` (it understands the ``%YAML:1.0``
header; OpenCV is a dependency already, PyYAML is not). A missing key, a list of the wrong
length, a non-number, a non-finite value, a distortion model other than
``radial-tangential`` or a ``T_BS`` that is not a rigid transform raises ``ValueError`` naming
the file and the key.

The pair is rectified with OpenCV when the sequence is opened: ``T_c1_c0 = inv(T_BS1) T_BS0``,
``cv2.stereoRectify`` (``CALIB_ZERO_DISPARITY``, ``alpha=0``), and per frame
``cv2.initUndistortRectifyMap`` maps + ``cv2.remap`` (bilinear). ``K`` is the rectified left
projection's 3x3 (``P1[:, :3]``), ``baseline = |P2[0, 3]| / P2[0, 0]`` metres, ``image_size``
the raw (= rectified) size. ``rgb(i)`` is the rectified left grey in three channels,
``grey(i)`` the rectified left grey, ``right(i)`` / ``right_grey(i)`` the rectified right,
``rectified_pair(i)`` both as uint8; ``stereo_depth(i)`` runs
:func:`introspect_jax.data.stereo.sgbm_depth` on the rectified pair (as KITTI does);
``depth(i)`` is None.

Poses are of the rectified left camera: ``T_w_c = T_w_B(t) T_BS0 T_cam0_rect`` with
``T_cam0_rect = [R1^T | 0]`` (``R1`` from ``stereoRectify`` maps unrectified cam0 coordinates
to rectified ones), ``T_w_B`` from ``state_groundtruth_estimate0/data.csv`` (quaternion order
w, x, y, z) interpolated at the frame times (linear + slerp, NaN outside the ground truth or
across gaps over 0.1 s). Without that file the poses are NaN, or with
``require_groundtruth=True`` a ``FileNotFoundError`` names it.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from introspect_jax.data.formats.common import (
    _LazyBase,
    _need,
    check_frame_size,
    check_K,
    quat_to_rot,
    read_png,
)
from introspect_jax.data.formats.tum import _slerp_poses

GT_MAX_GAP = 0.1  # seconds: no pose interpolated across a larger gap in the ground truth
_GT_CSV = ("state_groundtruth_estimate0", "data.csv")


# ----------------------------------------------------------------------------- CSV files


def _csv_rows(path: Path, min_cols: int, what: str):
    """(line number, stripped fields) of the non-empty, non-``#`` lines of a CSV file."""
    with open(_need(path), newline=None) as f:  # universal newlines: CRLF works
        for n, line in enumerate(f, 1):
            s = line.strip()
            if not s or s.startswith("#"):
                continue
            parts = [p.strip() for p in s.split(",")]
            if len(parts) < min_cols:
                raise ValueError(
                    f"{path}:{n}: expected at least {min_cols} comma-separated columns "
                    f"({what}), got {len(parts)}: {s!r}"
                )
            yield n, parts


def _ns(path: Path, n: int, field: str) -> int:
    try:
        t = int(field)
    except ValueError:
        raise ValueError(f"{path}:{n}: bad timestamp {field!r} (integer nanoseconds)") from None
    if t < 0:
        raise ValueError(f"{path}:{n}: negative timestamp {t}")
    return t


def read_euroc_camera_csv(path) -> tuple[np.ndarray, list[str]]:
    """``camN/data.csv`` -> (timestamps int64 ns (N,), file names), in file order."""
    path = Path(path)
    ts, names = [], []
    for n, parts in _csv_rows(path, 2, "timestamp [ns], filename"):
        ts.append(_ns(path, n, parts[0]))
        if not parts[1]:
            raise ValueError(f"{path}:{n}: empty file name")
        names.append(parts[1])
    ts = np.asarray(ts, np.int64)
    if len(ts) > 1 and np.any(np.diff(ts) <= 0):
        k = int(np.argmax(np.diff(ts) <= 0)) + 1
        raise ValueError(f"{path}: timestamps not strictly increasing (data row {k + 1})")
    return ts, names


def read_euroc_groundtruth(path) -> tuple[np.ndarray, np.ndarray]:
    """``state_groundtruth_estimate0/data.csv`` -> (times float64 s (N,), T_w_B (N, 4, 4)).

    Columns: timestamp ns, p_RS_R x y z (metres), q_RS w x y z, then any (velocities, biases:
    ignored). Rows are sorted by time."""
    t, T = _read_groundtruth_ns(path)
    return t * 1e-9, T


def _read_groundtruth_ns(path) -> tuple[np.ndarray, np.ndarray]:
    path = Path(path)
    ts, T = [], []
    for n, parts in _csv_rows(path, 8, "timestamp, p x y z, q w x y z"):
        t = _ns(path, n, parts[0])
        try:
            v = np.array([float(p) for p in parts[1:8]])
        except ValueError:
            raise ValueError(f"{path}:{n}: not a number in columns 2-8: {parts[1:8]}") from None
        if not np.all(np.isfinite(v)):
            raise ValueError(f"{path}:{n}: non-finite value in columns 2-8: {parts[1:8]}")
        qn = np.linalg.norm(v[3:])
        if not 0.5 < qn < 1.5:
            raise ValueError(f"{path}:{n}: quaternion norm {qn:.3g} is not close to 1")
        M = np.eye(4)
        w, x, y, z = v[3:]
        M[:3, :3] = quat_to_rot(np.array([x, y, z, w]))  # EuRoC: w x y z; ours: x y z w
        M[:3, 3] = v[:3]
        ts.append(t)
        T.append(M)
    ts = np.asarray(ts, np.int64)
    T = np.asarray(T, np.float64).reshape(-1, 4, 4)
    order = np.argsort(ts, kind="stable")
    return ts[order], T[order]


# ----------------------------------------------------------------------------- sensor.yaml


def _yaml_numbers(path: Path, node, key: str, count: int | None = None) -> np.ndarray:
    if node.isNone():
        raise ValueError(f"{path}: missing key {key!r}")
    if not node.isSeq():
        raise ValueError(f"{path}: key {key!r} must be a list of numbers")
    vals = []
    for i in range(node.size()):
        e = node.at(i)
        if e.type() not in (cv2.FILE_NODE_INT, cv2.FILE_NODE_REAL):
            raise ValueError(f"{path}: key {key!r}: element {i} is not a number")
        vals.append(e.real())
    vals = np.asarray(vals, np.float64)
    if count is not None and len(vals) != count:
        raise ValueError(f"{path}: key {key!r} must have {count} numbers, got {len(vals)}")
    if not np.all(np.isfinite(vals)):
        raise ValueError(f"{path}: key {key!r} has non-finite values: {vals.tolist()}")
    return vals


def read_euroc_sensor(path) -> dict:
    """A camera's ``sensor.yaml`` -> {"K" (3, 3), "distortion" (4,) [k1, k2, p1, p2],
    "resolution" (w, h), "T_BS" (4, 4) sensor-to-body, "rate_hz"}.

    Raises:
      FileNotFoundError naming the file; ValueError naming the file and key (missing key, wrong
      length, non-number, non-finite, unsupported camera or distortion model, non-rigid T_BS).
    """
    path = _need(Path(path))
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
        ok = fs.isOpened()
    except (cv2.error, SystemError) as e:
        raise ValueError(f"{path}: not a readable sensor.yaml (OpenCV FileStorage: {e})") from None
    if not ok:
        raise ValueError(f"{path}: not a readable sensor.yaml (OpenCV FileStorage)")
    try:
        fu, fv, cu, cv = _yaml_numbers(path, fs.getNode("intrinsics"), "intrinsics", 4)
        K = check_K([[fu, 0.0, cu], [0.0, fv, cv], [0.0, 0.0, 1.0]], f"{path}: intrinsics")
        for key, want in (("camera_model", "pinhole"), ("distortion_model", "radial-tangential")):
            node = fs.getNode(key)
            if key == "camera_model" and node.isNone():
                continue  # optional; pinhole when absent
            if node.isNone():
                raise ValueError(f"{path}: missing key {key!r}")
            if not node.isString() or node.string().strip() != want:
                got = node.string() if node.isString() else "(not a string)"
                raise ValueError(f"{path}: key {key!r} must be {want!r}, got {got!r}")
        dist = _yaml_numbers(
            path, fs.getNode("distortion_coefficients"), "distortion_coefficients", 4
        )
        res = _yaml_numbers(path, fs.getNode("resolution"), "resolution", 2)
        if np.any(res <= 0) or np.any(res != np.round(res)):
            raise ValueError(f"{path}: key 'resolution' must be two positive integers, got {res}")
        rate = _scalar(path, fs.getNode("rate_hz"), "rate_hz")
        if not rate > 0:
            raise ValueError(f"{path}: key 'rate_hz' must be > 0, got {rate}")
        tnode = fs.getNode("T_BS")
        if tnode.isNone():
            raise ValueError(f"{path}: missing key 'T_BS'")
        if not tnode.isMap():
            raise ValueError(f"{path}: key 'T_BS' must be a map with rows, cols and data")
        for k in ("rows", "cols"):
            v = _scalar(path, tnode.getNode(k), f"T_BS.{k}")
            if v != 4:
                raise ValueError(f"{path}: key 'T_BS.{k}' must be 4, got {v:g}")
        T_BS = _yaml_numbers(path, tnode.getNode("data"), "T_BS.data", 16).reshape(4, 4)
    finally:
        fs.release()
    R = T_BS[:3, :3]
    if not np.allclose(T_BS[3], [0, 0, 0, 1]) or not np.allclose(R.T @ R, np.eye(3), atol=1e-3):
        raise ValueError(f"{path}: key 'T_BS' is not a rigid transform (rotation + translation)")
    if np.linalg.det(R) < 0:
        raise ValueError(f"{path}: key 'T_BS' has a reflection (det < 0), not a rotation")
    return {
        "K": K,
        "distortion": dist,
        "resolution": (int(res[0]), int(res[1])),
        "T_BS": T_BS,
        "rate_hz": float(rate),
    }


def _scalar(path: Path, node, key: str) -> float:
    if node.isNone():
        raise ValueError(f"{path}: missing key {key!r}")
    if node.type() not in (cv2.FILE_NODE_INT, cv2.FILE_NODE_REAL):
        raise ValueError(f"{path}: key {key!r} must be a number")
    v = float(node.real())
    if not np.isfinite(v):
        raise ValueError(f"{path}: key {key!r} is not finite: {v}")
    return v


# ----------------------------------------------------------------------------- the sequence


def _mav0(root: Path) -> Path:
    if (root / "mav0").is_dir():
        return root / "mav0"
    if root.name == "mav0" and (root / "cam0").is_dir():
        return root
    raise FileNotFoundError(f"{root / 'mav0'}: EuRoC mav0 folder not found")


def match_stereo(t0: np.ndarray, t1: np.ndarray, max_dt_ns: int) -> np.ndarray:
    """For each cam0 time (int ns, sorted) the index of the nearest cam1 time within
    ``max_dt_ns`` (each cam1 frame used once), or -1."""
    out = np.full(len(t0), -1, np.int64)
    if len(t1) == 0:
        return out
    hi = np.searchsorted(t1, t0)
    used = set()
    for k, (t, h) in enumerate(zip(t0, hi, strict=True)):
        cands = [j for j in (h - 1, h) if 0 <= j < len(t1)]
        j = min(cands, key=lambda j: abs(int(t1[j]) - int(t)))
        if abs(int(t1[j]) - int(t)) <= max_dt_ns and j not in used:
            out[k] = j
            used.add(j)
    return out


class EurocSequence(_LazyBase):
    """A EuRoC MAV / ASL stereo sequence, rectified (see the module doc for the layout).

    Args:
      root: the folder holding ``mav0/``, or the ``mav0`` folder itself.
      require_groundtruth: raise ``FileNotFoundError`` naming
        ``mav0/state_groundtruth_estimate0/data.csv`` when it is absent (else NaN poses).
      max_dt: seconds; a cam0 frame without a cam1 frame this close is dropped.
      stereo: a :class:`introspect_jax.data.stereo.StereoConfig` for :meth:`stereo_depth`.

    Attributes (besides the ``Sequence`` ones): ``num_dropped`` and ``dropped_timestamps``
    (seconds) of the cam0 frames without a partner; ``right_timestamps`` (seconds);
    ``calib`` {"cam0", "cam1": :func:`read_euroc_sensor` dicts}; ``R1``, ``R2``, ``P1``,
    ``P2``, ``Q`` from ``cv2.stereoRectify``; ``T_cam0_rect`` (4, 4).
    """

    def __init__(
        self, root, *, require_groundtruth: bool = False, max_dt: float = 0.005, stereo=None
    ):
        self.root = Path(root)
        self.dir = _mav0(self.root)
        self.name = self.dir.parent.name if self.dir.name == "mav0" else self.dir.name
        cams = [self.dir / "cam0", self.dir / "cam1"]
        self.calib = {c.name: read_euroc_sensor(c / "sensor.yaml") for c in cams}
        c0, c1 = self.calib["cam0"], self.calib["cam1"]
        if c0["resolution"] != c1["resolution"]:
            raise ValueError(
                f"{cams[1] / 'sensor.yaml'}: key 'resolution' {list(c1['resolution'])} differs "
                f"from cam0's {list(c0['resolution'])}"
            )
        w, h = c0["resolution"]
        self.image_size = (w, h)
        self.fps = c0["rate_hz"]

        # timestamps and stereo matching
        t0, n0 = read_euroc_camera_csv(cams[0] / "data.csv")
        t1, n1 = read_euroc_camera_csv(cams[1] / "data.csv")
        if not max_dt >= 0:
            raise ValueError(f"max_dt must be >= 0 seconds, got {max_dt}")
        j = match_stereo(t0, t1, int(round(max_dt * 1e9)))
        keep = j >= 0
        self.dropped_timestamps = t0[~keep] * 1e-9
        self.num_dropped = int((~keep).sum())
        self._files = [
            (cams[0] / "data" / n0[k], cams[1] / "data" / n1[j[k]]) for k in np.flatnonzero(keep)
        ]
        self.timestamps = t0[keep] * 1e-9
        self.right_timestamps = t1[j[keep]] * 1e-9

        # rectification
        T_c1_c0 = np.linalg.inv(c1["T_BS"]) @ c0["T_BS"]
        R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(
            c0["K"],
            c0["distortion"],
            c1["K"],
            c1["distortion"],
            (w, h),
            T_c1_c0[:3, :3],
            T_c1_c0[:3, 3].reshape(3, 1),
            flags=cv2.CALIB_ZERO_DISPARITY,
            alpha=0,
        )
        self.R1, self.R2, self.P1, self.P2, self.Q = R1, R2, P1, P2, Q
        self.K = check_K(P1[:, :3], f"{cams[0] / 'sensor.yaml'}: rectified left projection")
        self.baseline = float(abs(P2[0, 3]) / P2[0, 0])
        if not self.baseline > 0:
            raise ValueError(f"{cams[1] / 'sensor.yaml'}: T_BS gives a zero stereo baseline")
        self._maps = [
            cv2.initUndistortRectifyMap(c["K"], c["distortion"], R, P, (w, h), cv2.CV_32FC1)
            for c, R, P in ((c0, R1, P1), (c1, R2, P2))
        ]
        self.T_cam0_rect = np.eye(4)
        self.T_cam0_rect[:3, :3] = R1.T

        # ground truth
        gpath = self.dir.joinpath(*_GT_CSV)
        if gpath.is_file():
            tg, T_w_B = _read_groundtruth_ns(gpath)
            # interpolate on times relative to the first frame: float64 seconds since 1970
            # resolve only ~0.2 us, which would shift interpolated positions by microns
            t_ref = int(t0[0]) if len(t0) else 0
            t_q = (t0[keep] - t_ref) * 1e-9
            T_w_B = _slerp_poses(t_q, (tg - t_ref) * 1e-9, T_w_B, GT_MAX_GAP)
            self.poses = T_w_B @ c0["T_BS"] @ self.T_cam0_rect
        elif require_groundtruth:
            raise FileNotFoundError(
                f"{gpath}: file not found (no ground truth); pass require_groundtruth=False to "
                "open the sequence with NaN poses"
            )
        else:
            self.poses = np.full((len(self.timestamps), 4, 4), np.nan)
        self._stereo_cfg = stereo

    def _raw(self, cam: int, i: int) -> np.ndarray:
        path = self._files[self._check(i)][cam]
        img = read_png(path)
        if img.ndim == 3:  # a colour PNG: use its luma
            img = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
        if img.dtype != np.uint8:
            raise ValueError(f"{path}: expected an 8-bit grey PNG, got {img.dtype}")
        return check_frame_size(img, path, self.image_size, "resolution in sensor.yaml")

    def _rect(self, cam: int, i: int) -> np.ndarray:
        mx, my = self._maps[cam]
        return cv2.remap(self._raw(cam, i), mx, my, cv2.INTER_LINEAR)

    def rectified_pair(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Rectified (left, right) grey uint8 (H, W) of frame i."""
        return self._rect(0, i), self._rect(1, i)

    def grey(self, i: int) -> np.ndarray:
        return self._rect(0, i).astype(np.float32) / 255.0

    def rgb(self, i: int) -> np.ndarray:
        return np.repeat(self.grey(i)[..., None], 3, -1)

    def right_grey(self, i: int) -> np.ndarray:
        return self._rect(1, i).astype(np.float32) / 255.0

    def right(self, i: int) -> np.ndarray:
        return np.repeat(self.right_grey(i)[..., None], 3, -1)

    def depth(self, i: int) -> None:
        return None

    def stereo_depth(self, i: int) -> np.ndarray:
        from introspect_jax.data.stereo import sgbm_depth

        left, right = self.rectified_pair(i)
        return sgbm_depth(left, right, float(self.K[0, 0]), self.baseline, self._stereo_cfg)
