"""Helpers shared by the sequence formats: PNG read/write (complete-file check), 16-bit depth
PNGs, quaternion <-> rotation, TUM trajectories and line parsers, and the lazy base class.

Depth PNGs keep TUM's factor 5000 (0.2 mm steps): uint16 ``round(depth * 5000)``, so depths
beyond 65535 / 5000 = 13.1 m and invalid depths are stored as 0. TUM trajectory files hold one
``timestamp tx ty tz qx qy qz qw`` line a pose (``T_w_c``; ``#`` lines are comments). Readers raise
``FileNotFoundError`` / ``ValueError`` naming the file (and line) for a missing file, a truncated
or undecodable PNG, or a malformed line; :func:`check_K` (intrinsics: finite, positive focal
lengths, last row ``0 0 1``) and :func:`check_frame_size` (a frame of another size than the
sequence's ``image_size``) raise ``ValueError`` naming the file as well.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from introspect_jax.image import rgb_to_grey

DEPTH_FACTOR = 5000.0
_PNG_SIG = b"\x89PNG\r\n\x1a\n"
_PNG_END = b"IEND\xaeB`\x82"


# ----------------------------------------------------------------------------- small helpers


def _need(path: Path) -> Path:
    if not path.is_file():
        raise FileNotFoundError(f"{path}: file not found")
    return path


def check_K(K, where) -> np.ndarray:
    """Checks pinhole intrinsics and returns them as float64 (3, 3).

    Args:
      K: (3, 3) intrinsics, pixels: ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]``.
      where: what to name in the error (the file K came from).
    Raises:
      ValueError naming ``where``: not 3x3, a non-finite entry, ``fx`` or ``fy`` <= 0, or a
      last row other than ``0 0 1``.
    """
    try:
        K = np.asarray(K, np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: K is not a 3x3 matrix of numbers: {K!r}") from None
    if K.shape != (3, 3):
        raise ValueError(f"{where}: K must be 3x3, got shape {K.shape}")
    if not np.all(np.isfinite(K)):
        raise ValueError(f"{where}: K has non-finite entries: {K.tolist()}")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(
            f"{where}: K has a non-positive focal length (fx={K[0, 0]:g}, fy={K[1, 1]:g} px)"
        )
    if not np.array_equal(K[2], [0.0, 0.0, 1.0]):
        raise ValueError(f"{where}: K's last row must be [0, 0, 1], got {K[2].tolist()}")
    return K


def check_frame_size(img: np.ndarray, path, image_size: tuple[int, int], source: str) -> np.ndarray:
    """Returns ``img`` (H, W, ...) when it is ``image_size`` = (width, height) pixels.

    Raises:
      ValueError naming the PNG ``path``, its size and ``image_size`` (and ``source``, where
      that size comes from).
    """
    h, w = img.shape[:2]
    if (w, h) != tuple(image_size):
        raise ValueError(
            f"{path}: frame is {w}x{h} px but the sequence's image size is "
            f"{image_size[0]}x{image_size[1]} px ({source})"
        )
    return img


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
