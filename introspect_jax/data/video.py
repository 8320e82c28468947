"""Video files: decoding with OpenCV to RGB/grey frames, listing, writing (host side only).

Decoded frames follow the project's contract: RGB float32 (T, H, W, 3) in [0, 1], grey
float32 (T, H, W) in [0, 1] (BT.601 luma, OpenCV's ``COLOR_BGR2GRAY``), or uint8 0..255 with
``as_uint8=True`` (cheaper to send between processes). A file that cannot be opened or decoded
raises :class:`VideoError` naming the file. Used by the flow extractor and the UCF-101 / HMDB-51
readers; nothing here imports JAX, so decoding worker processes start quickly.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Iterable
from pathlib import Path

import cv2
import numpy as np

VIDEO_EXTENSIONS = (".avi", ".mp4", ".mkv", ".mov", ".webm", ".mpg", ".mpeg", ".m4v", ".wmv")


class VideoError(RuntimeError):
    """A video file is missing, unreadable or holds no decodable frame (the message names it)."""


@dataclasses.dataclass(frozen=True)
class VideoInfo:
    """What the container says about a video (the frame count may be an estimate)."""

    path: str
    frames: int  # frame count from the container header (some codecs give an estimate)
    fps: float  # frames per second (0 when unknown)
    width: int  # pixels
    height: int  # pixels


def _open(path: str | os.PathLike) -> cv2.VideoCapture:
    path = Path(path)
    if not path.is_file():
        raise VideoError(f"video {path} does not exist")
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        cap.release()
        raise VideoError(f"video {path} cannot be opened (not a video, or an unsupported codec)")
    return cap


def video_info(path: str | os.PathLike) -> VideoInfo:
    """Header information of a video file; raises :class:`VideoError` if it cannot be opened."""
    cap = _open(path)
    try:
        return VideoInfo(
            path=str(path),
            frames=int(cap.get(cv2.CAP_PROP_FRAME_COUNT)),
            fps=float(cap.get(cv2.CAP_PROP_FPS)),
            width=int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)),
            height=int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)),
        )
    finally:
        cap.release()


def read_video(
    path: str | os.PathLike,
    *,
    grey: bool = False,
    as_uint8: bool = False,
    max_frames: int | None = None,
    size: tuple[int, int] | None = None,
) -> np.ndarray:
    """Decodes a whole video (or its first ``max_frames`` frames).

    Args:
      path: the video file.
      grey: return BT.601 luma instead of RGB.
      as_uint8: return uint8 0..255 instead of float32 in [0, 1].
      max_frames: decode at most this many frames (None = all).
      size: (width, height) to resize every frame to (``INTER_AREA``), or None.

    Returns:
      (T, H, W, 3) RGB, or (T, H, W) grey; float32 in [0, 1] or uint8.

    Raises:
      VideoError: the file is missing, cannot be opened, or yields no frame.
    """
    cap = _open(path)
    frames = []
    try:
        while max_frames is None or len(frames) < max_frames:
            ok, bgr = cap.read()
            if not ok or bgr is None:
                break
            if size is not None and (bgr.shape[1], bgr.shape[0]) != tuple(size):
                bgr = cv2.resize(bgr, tuple(int(s) for s in size), interpolation=cv2.INTER_AREA)
            code = cv2.COLOR_BGR2GRAY if grey else cv2.COLOR_BGR2RGB
            frames.append(cv2.cvtColor(bgr, code))
    except cv2.error as e:
        raise VideoError(f"video {path}: decoding failed at frame {len(frames)}: {e}") from e
    finally:
        cap.release()
    if not frames:
        raise VideoError(f"video {path} yields no decodable frame (corrupt or empty)")
    shapes = {f.shape for f in frames}
    if len(shapes) > 1:
        raise VideoError(f"video {path}: frame sizes change within the file: {sorted(shapes)}")
    out = np.stack(frames)
    return out if as_uint8 else out.astype(np.float32) / np.float32(255.0)


def write_video(
    path: str | os.PathLike, frames: np.ndarray, *, fps: float = 25.0, fourcc: str = "MJPG"
) -> Path:
    """Writes frames to a video file (MJPG in .avi works with the base OpenCV wheel).

    Args:
      path: output file.
      frames: (T, H, W, 3) RGB or (T, H, W) grey, float32 in [0, 1] or uint8.
      fps: frames per second.
      fourcc: four-character codec code.
    """
    frames = np.asarray(frames)
    if frames.ndim not in (3, 4) or (frames.ndim == 4 and frames.shape[-1] != 3):
        raise ValueError(f"write_video {path}: frames must be (T, H, W[, 3]), got {frames.shape}")
    if frames.dtype != np.uint8:
        frames = np.clip(np.rint(frames.astype(np.float32) * 255.0), 0, 255).astype(np.uint8)
    h, w = frames.shape[1:3]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), float(fps), (w, h))
    if not writer.isOpened():
        raise VideoError(f"cannot open video {path} for writing with codec {fourcc!r}")
    try:
        for f in frames:
            bgr = cv2.cvtColor(f, cv2.COLOR_GRAY2BGR) if f.ndim == 2 else f[..., ::-1]
            writer.write(np.ascontiguousarray(bgr))
    finally:
        writer.release()
    return Path(path)


def list_videos(
    root: str | os.PathLike, extensions: Iterable[str] = VIDEO_EXTENSIONS
) -> list[Path]:
    """All video files under ``root`` (recursively), sorted; matched by extension, any case."""
    root = Path(root)
    if not root.is_dir():
        raise VideoError(f"video folder {root} does not exist or is not a folder")
    exts = {e.lower() for e in extensions}
    return sorted(p for p in root.rglob("*") if p.is_file() and p.suffix.lower() in exts)
