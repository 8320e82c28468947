"""Sequence formats on disk: ours, TUM RGB-D and KITTI odometry, all read as a lazy
:class:`~introspect_jax.data.sequence.Sequence` (poses ``T_w_c``, K, frames on demand).

Our format (written by :func:`write_sequence` / :class:`SequenceWriter`)::

    <name>/
      rgb/000000.png            8-bit RGB, left (reference) camera
      right/000000.png          8-bit RGB, right camera (+baseline along x)      [optional]
      depth/000000.png          uint16 exact depth, metres * depth_factor (5000)  [optional]
      stereo_depth/000000.png   uint16 stereo (SGBM) depth, same factor         [optional]
      surface/000000.png        uint8 surface class per pixel                    [optional]
      rgb.txt, depth.txt        TUM-style "timestamp path" lists
      groundtruth.txt           TUM: "timestamp tx ty tz qx qy qz qw" (T_w_c), one line a frame
      calibration.json          {"K": 3x3, "image_size": [w, h], "baseline": m or null,
                                 "fps": f, "depth_factor": 5000, "num_frames": N}
      meta.json                 generator parameters, seed, per-frame flags; written last

Depth PNGs keep TUM's factor 5000 (0.2 mm steps), so depths beyond 65535 / 5000 = 13.1 m and
invalid depths are stored as 0. Readers raise ``FileNotFoundError`` / ``ValueError`` naming the
file (and line) for a missing file, a truncated or undecodable PNG, or a malformed line.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import numpy as np

from introspect_jax.data.sequence import rgb_to_grey

DEPTH_FACTOR = 5000.0
_PNG_SIG = b"\x89PNG\r\n\x1a\n"
_PNG_END = b"IEND\xaeB`\x82"

# Published intrinsics of the TUM RGB-D colour cameras (fx, fy, cx, cy); "ros" = their default.
TUM_INTRINSICS = {
    "freiburg1": (517.3, 516.5, 318.6, 255.3),
    "freiburg2": (520.9, 521.0, 325.1, 249.7),
    "freiburg3": (535.4, 539.2, 320.1, 247.6),
    "ros": (525.0, 525.0, 319.5, 239.5),
}


# ----------------------------------------------------------------------------- small helpers


def _need(path: Path) -> Path:
    if not path.is_file():
        raise FileNotFoundError(f"{path}: file not found")
    return path


def read_png(path, *, unchanged: bool = False) -> np.ndarray:
    """Reads a PNG (8-bit colour as RGB, 8/16-bit grey as is) and checks it is complete.

    Raises:
      FileNotFoundError naming the file; ValueError naming it when the PNG is truncated
      (no ``IEND`` chunk) or cannot be decoded.
    """
    path = _need(Path(path))
    data = path.read_bytes()
    if not data.startswith(_PNG_SIG):
        raise ValueError(f"{path}: not a PNG file (bad signature)")
    if _PNG_END not in data[-64:]:
        raise ValueError(f"{path}: truncated PNG (no IEND chunk; {len(data)} bytes)")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f"{path}: corrupt PNG (OpenCV could not decode it)")
    if img.ndim == 3 and not unchanged:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB if img.shape[2] == 4 else cv2.COLOR_BGR2RGB)
    return img


def write_png(path, img: np.ndarray) -> None:
    """Writes uint8 RGB (H, W, 3), uint8 (H, W) or uint16 (H, W) as PNG (creates folders)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    img = np.asarray(img)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    if not cv2.imwrite(str(path), img):
        raise OSError(f"{path}: could not write PNG")


def rgb_u8(rgb: np.ndarray, what: str = "rgb") -> np.ndarray:
    """float [0, 1] or uint8 RGB (H, W, 3) -> uint8."""
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[-1] != 3:
        raise ValueError(f"{what}: expected (H, W, 3), got shape {rgb.shape}")
    if rgb.dtype == np.uint8:
        return rgb
    if not np.all(np.isfinite(rgb)):
        raise ValueError(f"{what}: contains non-finite values")
    return np.round(np.clip(rgb, 0.0, 1.0) * 255.0).astype(np.uint8)


def depth_to_png(depth: np.ndarray, factor: float = DEPTH_FACTOR, what: str = "depth"):
    """float metres (H, W) -> uint16 ``round(depth * factor)``; invalid (<= 0) and out-of-range
    depths become 0."""
    d = np.asarray(depth, np.float64)
    if d.ndim != 2:
        raise ValueError(f"{what}: expected (H, W), got shape {d.shape}")
    if np.isnan(d).any():
        raise ValueError(f"{what}: contains NaN")
    q = np.round(d * factor)
    return np.where((q > 0) & (q <= 65535), q, 0).astype(np.uint16)


def read_depth_png(path, factor: float = DEPTH_FACTOR) -> np.ndarray:
    """uint16 depth PNG -> float32 metres (H, W), 0 = invalid."""
    img = read_png(path, unchanged=True)
    if img.dtype != np.uint16 or img.ndim != 2:
        raise ValueError(
            f"{path}: expected a 16-bit single-channel depth PNG, got {img.dtype} {img.shape}"
        )
    return (img.astype(np.float32) / np.float32(factor)).astype(np.float32)


def quat_to_rot(q: np.ndarray) -> np.ndarray:
    """Unit quaternions (..., 4) as (qx, qy, qz, qw) -> rotation matrices (..., 3, 3)."""
    q = np.asarray(q, np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    R = np.stack(
        [
            1 - 2 * (y * y + z * z),
            2 * (x * y - z * w),
            2 * (x * z + y * w),
            2 * (x * y + z * w),
            1 - 2 * (x * x + z * z),
            2 * (y * z - x * w),
            2 * (x * z - y * w),
            2 * (y * z + x * w),
            1 - 2 * (x * x + y * y),
        ],
        -1,
    )
    return R.reshape(q.shape[:-1] + (3, 3))


def rot_to_quat(R: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) -> unit quaternions (..., 4) (qx, qy, qz, qw), qw >= 0."""
    R = np.asarray(R, np.float64)
    m = R.reshape(-1, 3, 3)
    out = np.empty((m.shape[0], 4))
    for i, r in enumerate(m):
        tr = np.trace(r)
        if tr > 0:
            s = 2.0 * np.sqrt(tr + 1.0)
            out[i] = [
                (r[2, 1] - r[1, 2]) / s,
                (r[0, 2] - r[2, 0]) / s,
                (r[1, 0] - r[0, 1]) / s,
                s / 4,
            ]
        else:
            k = int(np.argmax(np.diag(r)))
            a, b = (k + 1) % 3, (k + 2) % 3
            s = 2.0 * np.sqrt(1.0 + r[k, k] - r[a, a] - r[b, b])
            q = np.empty(4)
            q[k] = s / 4
            q[a] = (r[a, k] + r[k, a]) / s
            q[b] = (r[b, k] + r[k, b]) / s
            q[3] = (r[b, a] - r[a, b]) / s
            out[i] = q
    out *= np.where(out[:, 3:4] < 0, -1.0, 1.0)
    return (out / np.linalg.norm(out, axis=-1, keepdims=True)).reshape(R.shape[:-2] + (4,))


def _numbers(path: Path, lineno: int, line: str, count: int, what: str) -> np.ndarray:
    parts = line.split()
    if len(parts) != count:
        raise ValueError(
            f"{path}:{lineno}: expected {count} numbers ({what}), got {len(parts)}: "
            f"{line.strip()!r}"
        )
    try:
        vals = np.array([float(p) for p in parts])
    except ValueError:
        raise ValueError(f"{path}:{lineno}: not a number in {line.strip()!r} ({what})") from None
    if not np.all(np.isfinite(vals)):
        raise ValueError(f"{path}:{lineno}: non-finite value in {line.strip()!r}")
    return vals


def _lines(path: Path):
    """(line number, text) of the non-empty, non-comment lines of a text file."""
    with open(_need(path)) as f:
        for n, line in enumerate(f, 1):
            if line.strip() and not line.lstrip().startswith("#"):
                yield n, line


def read_tum_trajectory(path) -> tuple[np.ndarray, np.ndarray]:
    """Reads ``timestamp tx ty tz qx qy qz qw`` lines -> (timestamps (N,), T_w_c (N, 4, 4))."""
    path = Path(path)
    ts, T = [], []
    for n, line in _lines(path):
        v = _numbers(path, n, line, 8, "timestamp tx ty tz qx qy qz qw")
        qn = np.linalg.norm(v[4:])
        if not 0.5 < qn < 1.5:
            raise ValueError(f"{path}:{n}: quaternion norm {qn:.3g} is not close to 1")
        M = np.eye(4)
        M[:3, :3] = quat_to_rot(v[4:])
        M[:3, 3] = v[1:4]
        ts.append(v[0])
        T.append(M)
    return np.asarray(ts, np.float64), np.asarray(T, np.float64).reshape(-1, 4, 4)


def write_tum_trajectory(path, timestamps: np.ndarray, T_w_c: np.ndarray) -> None:
    """Writes poses (N, 4, 4) as TUM ``timestamp tx ty tz qx qy qz qw`` lines."""
    T = np.asarray(T_w_c, np.float64).reshape(-1, 4, 4)
    q = rot_to_quat(T[:, :3, :3])
    with open(path, "w") as f:
        f.write("# timestamp tx ty tz qx qy qz qw  (T_w_c)\n")
        for t, M, qq in zip(np.asarray(timestamps, np.float64), T, q, strict=True):
            vals = [*M[:3, 3], *qq]
            f.write(f"{t:.6f} " + " ".join(f"{x:.9f}" for x in vals) + "\n")


def _read_list(path: Path) -> tuple[np.ndarray, list[str]]:
    """TUM ``timestamp filename`` list."""
    ts, names = [], []
    for n, line in _lines(path):
        parts = line.split()
        if len(parts) != 2:
            raise ValueError(f"{path}:{n}: expected 'timestamp filename', got {line.strip()!r}")
        try:
            ts.append(float(parts[0]))
        except ValueError:
            raise ValueError(f"{path}:{n}: bad timestamp {parts[0]!r}") from None
        names.append(parts[1])
    return np.asarray(ts, np.float64), names


class _LazyBase:
    """Shared frame-index checks and grey conversion."""

    name: str

    def __len__(self) -> int:
        return len(self.timestamps)

    def _check(self, i: int) -> int:
        if not -len(self) <= i < len(self):
            raise IndexError(f"{self.name}: frame {i} out of range (0..{len(self) - 1})")
        return int(i) % len(self)

    def grey(self, i: int) -> np.ndarray:
        return rgb_to_grey(self.rgb(i))


# ----------------------------------------------------------------------------- our format


class SequenceWriter:
    """Writes one sequence in our format frame by frame; :meth:`close` writes the text files,
    ``calibration.json`` and finally ``meta.json`` (its presence marks the sequence complete)."""

    def __init__(self, root, *, K, image_size, baseline, fps, depth_factor=DEPTH_FACTOR):
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        meta = self.root / "meta.json"
        if meta.exists():
            meta.unlink()  # rewriting: the sequence is incomplete until close()
        self.K = np.asarray(K, np.float64)
        if self.K.shape != (3, 3):
            raise ValueError(f"SequenceWriter: K must be (3, 3), got {self.K.shape}")
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.baseline, self.fps, self.factor = baseline, float(fps), float(depth_factor)
        self.count = 0
        self.has = set()

    def add(self, i: int, rgb, *, depth=None, stereo_depth=None, right=None, surface=None):
        """Writes frame ``i`` (frames must come in order 0, 1, 2, ...)."""
        if i != self.count:
            raise ValueError(
                f"SequenceWriter({self.root}): frame {i} out of order, expected {self.count}"
            )
        w, h = self.image_size
        name = f"{i:06d}.png"
        img = rgb_u8(rgb, f"frame {i} rgb")
        if img.shape[:2] != (h, w):
            raise ValueError(f"frame {i}: rgb shape {img.shape} does not match image_size {(w, h)}")
        write_png(self.root / "rgb" / name, img)
        self.has.add("rgb")
        if right is not None:
            write_png(self.root / "right" / name, rgb_u8(right, f"frame {i} right"))
            self.has.add("right")
        if depth is not None:
            write_png(
                self.root / "depth" / name, depth_to_png(depth, self.factor, f"frame {i} depth")
            )
            self.has.add("depth")
        if stereo_depth is not None:
            png = depth_to_png(stereo_depth, self.factor, f"frame {i} stereo_depth")
            write_png(self.root / "stereo_depth" / name, png)
            self.has.add("stereo_depth")
        if surface is not None:
            write_png(self.root / "surface" / name, np.asarray(surface, np.uint8))
            self.has.add("surface")
        self.count += 1

    def close(self, timestamps, poses, meta: dict | None = None) -> None:
        """Writes the lists, ``groundtruth.txt``, ``calibration.json`` and ``meta.json``."""
        ts = np.asarray(timestamps, np.float64)
        if ts.shape != (self.count,):
            raise ValueError(
                f"SequenceWriter({self.root}): {self.count} frames but {ts.shape} timestamps"
            )
        with open(self.root / "rgb.txt", "w") as f:
            f.write("# timestamp filename\n")
            f.writelines(f"{t:.6f} rgb/{i:06d}.png\n" for i, t in enumerate(ts))
        if "depth" in self.has:
            with open(self.root / "depth.txt", "w") as f:
                f.write("# timestamp filename\n")
                f.writelines(f"{t:.6f} depth/{i:06d}.png\n" for i, t in enumerate(ts))
        write_tum_trajectory(self.root / "groundtruth.txt", ts, poses)
        calib = {
            "K": self.K.tolist(),
            "image_size": list(self.image_size),
            "baseline": None if self.baseline is None else float(self.baseline),
            "fps": self.fps,
            "depth_factor": self.factor,
            "num_frames": self.count,
            "streams": sorted(self.has),
        }
        (self.root / "calibration.json").write_text(json.dumps(calib, indent=2))
        tmp = self.root / "meta.json.tmp"
        tmp.write_text(json.dumps(meta or {}, indent=1))
        os.replace(tmp, self.root / "meta.json")


def write_sequence(seq, root, *, depth_factor: float = DEPTH_FACTOR) -> Path:
    """Writes any :class:`Sequence` (with optional ``right``/``surface`` methods and ``meta``)
    in our format into folder ``root``; returns it."""
    root = Path(root)
    wr = SequenceWriter(
        root,
        K=seq.K,
        image_size=seq.image_size,
        baseline=seq.baseline,
        fps=seq.fps,
        depth_factor=depth_factor,
    )
    right = getattr(seq, "right", None) if getattr(seq, "right_frames", 1) is not None else None
    surface = getattr(seq, "surface", None) if getattr(seq, "surfaces", 1) is not None else None
    for i in range(len(seq)):
        wr.add(
            i,
            seq.rgb(i),
            depth=seq.depth(i),
            stereo_depth=seq.stereo_depth(i),
            right=right(i) if right else None,
            surface=surface(i) if surface else None,
        )
    wr.close(seq.timestamps, seq.poses, dict(getattr(seq, "meta", {}) or {}))
    return root


def is_complete(root) -> bool:
    """True when ``root`` holds a sequence whose writer finished (``meta.json`` present and the
    frame count in ``calibration.json`` matches the rgb folder)."""
    root = Path(root)
    try:
        calib = json.loads((root / "calibration.json").read_text())
        n = int(calib["num_frames"])
    except (OSError, ValueError, KeyError):
        return False
    return (root / "meta.json").is_file() and len(list((root / "rgb").glob("*.png"))) == n


class OurSequence(_LazyBase):
    """A sequence in our format (see module doc); frames load lazily.

    Attributes as in :class:`~introspect_jax.data.sequence.Sequence`, plus ``meta`` (dict),
    ``depth_factor``, and :meth:`right`, :meth:`surface` when those streams exist.
    """

    def __init__(self, root):
        self.root = Path(root)
        if not self.root.is_dir():
            raise FileNotFoundError(f"{self.root}: sequence folder not found")
        self.name = self.root.name
        cpath = _need(self.root / "calibration.json")
        try:
            calib = json.loads(cpath.read_text())
        except json.JSONDecodeError as e:
            raise ValueError(f"{cpath}:{e.lineno}: invalid JSON ({e.msg})") from None
        for key in ("K", "image_size", "baseline", "fps"):
            if key not in calib:
                raise ValueError(f"{cpath}: missing key {key!r}")
        self.K = np.asarray(calib["K"], np.float64)
        if self.K.shape != (3, 3):
            raise ValueError(f"{cpath}: K must be 3x3, got shape {self.K.shape}")
        self.image_size = (int(calib["image_size"][0]), int(calib["image_size"][1]))
        self.baseline = None if calib["baseline"] is None else float(calib["baseline"])
        self.fps = float(calib["fps"])
        self.depth_factor = float(calib.get("depth_factor", DEPTH_FACTOR))
        gt = self.root / "groundtruth.txt"
        self.timestamps, self.poses = read_tum_trajectory(gt)
        n = calib.get("num_frames")
        if n is not None and int(n) != len(self.timestamps):
            raise ValueError(
                f"{gt}: {len(self.timestamps)} poses but calibration.json says {n} frames"
            )
        mpath = self.root / "meta.json"
        self.meta = json.loads(mpath.read_text()) if mpath.is_file() else {}
        self._streams = {
            s for s in ("right", "depth", "stereo_depth", "surface") if (self.root / s).is_dir()
        }

    def _file(self, stream: str, i: int) -> Path:
        return self.root / stream / f"{self._check(i):06d}.png"

    def rgb(self, i: int) -> np.ndarray:
        return read_png(self._file("rgb", i)).astype(np.float32) / 255.0

    def right(self, i: int) -> np.ndarray | None:
        if "right" not in self._streams:
            return None
        return read_png(self._file("right", i)).astype(np.float32) / 255.0

    def depth(self, i: int) -> np.ndarray | None:
        if "depth" not in self._streams:
            return None
        return read_depth_png(self._file("depth", i), self.depth_factor)

    def stereo_depth(self, i: int) -> np.ndarray | None:
        if "stereo_depth" not in self._streams:
            return None
        return read_depth_png(self._file("stereo_depth", i), self.depth_factor)

    def surface(self, i: int) -> np.ndarray | None:
        if "surface" not in self._streams:
            return None
        return read_png(self._file("surface", i), unchanged=True)


def read_sequence(root) -> OurSequence:
    """Opens a sequence in our format (lazy)."""
    return OurSequence(root)


# ----------------------------------------------------------------------------- TUM RGB-D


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


# ----------------------------------------------------------------------------- KITTI odometry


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
    ``<root>/poses/NN.txt`` (optional: sequences 11-21 have none, poses are NaN).

    ``color=False`` reads the grey pair (image_0 left, image_1 right; ``rgb`` repeats grey in
    three channels), ``color=True`` the colour pair (image_2, image_3). ``K`` and the baseline
    come from the rectified projection matrices; poses are of the chosen left camera
    (``T_w_c2 = T_w_c0 T_c0_c2`` for colour). :meth:`stereo_depth` runs
    :func:`introspect_jax.world.stereo.sgbm_depth` on the pair (the paper's kind of ground
    truth); :meth:`depth` is None (KITTI odometry has no dense depth).
    """

    def __init__(self, root, sequence: str | int = "00", *, color: bool = False, stereo=None):
        self.root = Path(root)
        seq = f"{int(sequence):02d}" if str(sequence).isdigit() else str(sequence)
        self.name = f"kitti_{seq}"
        self.dir = self.root / "sequences" / seq
        if not self.dir.is_dir():
            raise FileNotFoundError(f"{self.dir}: KITTI sequence folder not found")
        calib = read_kitti_calib(self.dir / "calib.txt")
        left, right = ("P2", "P3") if color else ("P0", "P1")
        self._cams = ("image_2", "image_3") if color else ("image_0", "image_1")
        P_l, P_r = calib[left], calib[right]
        self.K = P_l[:, :3].copy()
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
        else:
            self.poses = np.full((len(self.timestamps), 4, 4), np.nan)
        dt = np.diff(self.timestamps)
        self.fps = float(1.0 / np.median(dt)) if len(dt) and np.median(dt) > 0 else 10.0
        self.color = color
        self._stereo_cfg = stereo
        self.image_size = (0, 0)
        if len(self.timestamps):
            h, w = self._read(0, 0).shape[:2]
            self.image_size = (w, h)

    def _read(self, cam: int, i: int) -> np.ndarray:
        return read_png(self.dir / self._cams[cam] / f"{self._check(i):06d}.png")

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
        from introspect_jax.world.stereo import sgbm_depth

        return sgbm_depth(
            self._read(0, i), self._read(1, i), float(self.K[0, 0]), self.baseline, self._stereo_cfg
        )


def open_sequence(path, **kwargs):
    """Opens ``path`` as our format (``calibration.json``), TUM (``rgb.txt``) or KITTI
    (``sequences/``; pass ``sequence=``)."""
    path = Path(path)
    if (path / "calibration.json").is_file():
        return OurSequence(path)
    if (path / "rgb.txt").is_file():
        return TumSequence(path, **kwargs)
    if (path / "sequences").is_dir():
        return KittiSequence(path, **kwargs)
    raise FileNotFoundError(
        f"{path}: no calibration.json, rgb.txt or sequences/ found; not a known sequence format"
    )
