"""The flow store: uint8 flow images (dense_flow layout), ``.flo`` files, per-video cache folders.

Quantisation (the convention of dense_flow and the two-stream re-implementations): each flow
component is clipped to ``[-bound, bound]`` pixels (default 20) and mapped linearly to 0..255,
``q = round((f + bound) * 255 / (2 bound))``; the reader maps back with
``f = q * 2 bound / 255 - bound``. One grey level is ``2 bound / 255`` px (0.157 px at bound 20),
so a PNG round trip is within half a level of the clipped flow and a JPEG one within a few
levels (JPEG is lossy; quality 95 by default, as dense_flow's ``imwrite``). Zero flow is stored
as 128 and reads back as +0.078 px at bound 20.

Layout of one video's folder (1-based flow index ``i``, flow i from frame i-1 to frame i)::

    <root>/<video key>/flow_x_00001.jpg   dx of flow 1 (or .png)
    <root>/<video key>/flow_y_00001.jpg   dy of flow 1
    ...
    <root>/<video key>/.complete.json     completion marker, written last (atomically)

The marker holds the number of flows, their size, bound, format and the method, so a reader
checks a folder is complete before trusting it, and an extractor that was killed mid-video
finds no marker and redoes that video.

``.flo`` (Middlebury): little-endian float32 ``202021.25``, int32 width, int32 height, then
(H, W, 2) float32 row-major, (dx, dy); the same format as OpenCV's ``readOpticalFlow``.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import cv2
import numpy as np

DEFAULT_BOUND = 20.0
FORMATS = ("jpg", "png")
MARKER = ".complete.json"
FLO_MAGIC = 202021.25


class FlowStoreError(RuntimeError):
    """A flow file or folder is missing, corrupt or incomplete (the message names it)."""


def quantisation_step(bound: float = DEFAULT_BOUND) -> float:
    """One grey level of the uint8 encoding, pixels: ``2 bound / 255``."""
    return 2.0 * float(bound) / 255.0


def _is_jax(x) -> bool:
    import jax

    return isinstance(x, jax.Array)


def to_levels(flow, bound: float = DEFAULT_BOUND):
    """float flow (..., 2) pixels -> the uint8 encoding's levels 0..255, still as float32:
    clip to +-bound, map to 0..255, round half to even. NumPy or JAX (traceable) in and out.

    The one definition of the quantisation: :func:`quantise` is this as uint8, the online
    introspector stacks these levels as the flow store holds them.
    """
    if _is_jax(flow):
        import jax.numpy as jnp

        q = (jnp.clip(flow, -bound, bound) + bound) * (255.0 / (2.0 * bound))
        return jnp.clip(jnp.round(q), 0.0, 255.0)
    q = (np.clip(np.asarray(flow, np.float32), -bound, bound) + bound) * (255.0 / (2.0 * bound))
    return np.clip(np.rint(q), 0, 255)


def from_levels(q, bound: float = DEFAULT_BOUND):
    """Levels (uint8, or float on the 0..255 scale) -> float32 flow in pixels:
    ``q * 2 bound / 255 - bound``. NumPy or JAX (traceable) in and out; the inverse of
    :func:`to_levels` up to its rounding (half a level, :func:`quantisation_step` / 2)."""
    if _is_jax(q):
        import jax.numpy as jnp

        return jnp.asarray(q, jnp.float32) * (2.0 * bound / 255.0) - bound
    return (np.asarray(q, np.float32) * (2.0 * bound / 255.0) - bound).astype(np.float32)


def quantise(flow: np.ndarray, bound: float = DEFAULT_BOUND) -> np.ndarray:
    """float flow (..., 2) pixels -> uint8 (..., 2): :func:`to_levels` as uint8, with the
    input checked (a finite flow, a positive bound)."""
    if bound <= 0:
        raise ValueError(f"quantise: bound must be > 0, got {bound}")
    flow = np.asarray(flow, np.float32)
    if not np.all(np.isfinite(flow)):
        raise ValueError("quantise: flow holds NaN or infinite values")
    return to_levels(flow, bound).astype(np.uint8)


def dequantise(q, bound: float = DEFAULT_BOUND):
    """uint8 (...) -> float32 (...) pixels: :func:`from_levels` (NumPy or JAX)."""
    return from_levels(q, bound)


def flow_image_names(index: int, fmt: str = "jpg") -> tuple[str, str]:
    """dense_flow file names of flow ``index`` (1-based): ``flow_x_00001.jpg``, ``flow_y_...``."""
    _check_format(fmt)
    if index < 1:
        raise ValueError(f"flow indices are 1-based, got {index}")
    return f"flow_x_{index:05d}.{fmt}", f"flow_y_{index:05d}.{fmt}"


def _check_format(fmt: str) -> None:
    if fmt not in FORMATS:
        raise ValueError(f"flow image format must be one of {FORMATS}, got {fmt!r}")


def write_flow_images(
    folder: str | os.PathLike,
    index: int,
    flow: np.ndarray,
    *,
    bound: float = DEFAULT_BOUND,
    fmt: str = "jpg",
    quality: int = 95,
) -> tuple[Path, Path]:
    """Writes flow ``index`` (1-based) as two uint8 images in ``folder``.

    Args:
      folder: the video's folder (created if missing).
      index: 1-based flow index.
      flow: float32 (H, W, 2), pixels, (dx, dy).
      bound: clipping bound, pixels.
      fmt: "jpg" or "png".
      quality: JPEG quality 0..100 (ignored for PNG).

    Returns:
      The two paths written (x, y).
    """
    flow = np.asarray(flow)
    if flow.ndim != 3 or flow.shape[-1] != 2:
        raise ValueError(f"write_flow_images: flow must be (H, W, 2), got {flow.shape}")
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    q = quantise(flow, bound)
    params = [cv2.IMWRITE_JPEG_QUALITY, int(quality)] if fmt == "jpg" else []
    paths = tuple(folder / n for n in flow_image_names(index, fmt))
    for c, path in enumerate(paths):
        if not cv2.imwrite(str(path), np.ascontiguousarray(q[..., c]), params):
            raise FlowStoreError(f"could not write flow image {path}")
    return paths  # type: ignore[return-value]


def read_flow_image_pair(
    x_path: str | os.PathLike, y_path: str | os.PathLike, *, bound: float = DEFAULT_BOUND
) -> np.ndarray:
    """Reads a (flow_x, flow_y) image pair back to float32 (H, W, 2) pixels."""
    comps = []
    for path in (Path(x_path), Path(y_path)):
        if not path.is_file():
            raise FlowStoreError(f"flow image {path} does not exist")
        img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise FlowStoreError(f"flow image {path} is not a readable image (corrupt?)")
        comps.append(img)
    if comps[0].shape != comps[1].shape:
        raise FlowStoreError(
            f"flow images {x_path} {comps[0].shape} and {y_path} {comps[1].shape} differ in size"
        )
    return dequantise(np.stack(comps, axis=-1), bound)


def read_flow_images(
    folder: str | os.PathLike, index: int, *, bound: float = DEFAULT_BOUND, fmt: str = "jpg"
) -> np.ndarray:
    """Reads flow ``index`` (1-based) of ``folder`` back to float32 (H, W, 2) pixels."""
    folder = Path(folder)
    nx, ny = flow_image_names(index, fmt)
    return read_flow_image_pair(folder / nx, folder / ny, bound=bound)


def read_quantised_stack(
    folder: str | os.PathLike, indices: Iterable[int], *, fmt: str = "jpg"
) -> np.ndarray:
    """The stored uint8 images of flows ``indices`` (1-based), interleaved as a flow stack.

    The data pipeline's reader: no dequantisation (4x less to move; :func:`dequantise` or the
    device does it), no checks beyond readability, sizes agreeing.

    Returns:
      uint8 (H, W, 2L): channels ``x_1, y_1, x_2, y_2, ...`` for L = len(indices).
    """
    folder = Path(folder)
    chans = []
    for index in indices:
        for name in flow_image_names(int(index), fmt):
            path = folder / name
            img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
            if img is None:
                raise FlowStoreError(f"flow image {path} is missing or not a readable image")
            if chans and img.shape != chans[0].shape:
                raise FlowStoreError(f"flow image {path} is {img.shape}, not {chans[0].shape}")
            chans.append(img)
    if not chans:
        raise ValueError("read_quantised_stack: no indices")
    return np.stack(chans, axis=-1)


def flip_quantised(q: np.ndarray) -> np.ndarray:
    """Mirror of a uint8 (H, W, 2L) stack, x-flow negated (exact: ``255 - q`` on even channels)."""
    out = q[:, ::-1].copy()
    out[..., 0::2] = 255 - out[..., 0::2]
    return out


# ---------------------------------------------------------------------------------------------
# .flo


def write_flo(path: str | os.PathLike, flow: np.ndarray) -> None:
    """Writes float32 (H, W, 2) pixel flow as a Middlebury ``.flo`` file."""
    flow = np.asarray(flow, np.float32)
    if flow.ndim != 3 or flow.shape[-1] != 2:
        raise ValueError(f"write_flo {path}: flow must be (H, W, 2), got {flow.shape}")
    h, w = flow.shape[:2]
    with open(path, "wb") as f:
        np.array([FLO_MAGIC], "<f4").tofile(f)
        np.array([w, h], "<i4").tofile(f)
        np.ascontiguousarray(flow, "<f4").tofile(f)


def read_flo(path: str | os.PathLike) -> np.ndarray:
    """Reads a Middlebury ``.flo`` file to float32 (H, W, 2), pixels, (dx, dy)."""
    path = Path(path)
    if not path.is_file():
        raise FlowStoreError(f".flo file {path} does not exist")
    raw = path.read_bytes()
    if len(raw) < 12:
        raise FlowStoreError(f".flo file {path}: {len(raw)} bytes, too short for a header")
    magic = np.frombuffer(raw[:4], "<f4")[0]
    if magic != np.float32(FLO_MAGIC):
        raise FlowStoreError(f".flo file {path}: bad magic {magic!r} (expected {FLO_MAGIC})")
    w, h = (int(v) for v in np.frombuffer(raw[4:12], "<i4"))
    if w <= 0 or h <= 0 or w > 100_000 or h > 100_000:
        raise FlowStoreError(f".flo file {path}: implausible size {w}x{h}")
    need = 12 + 8 * w * h
    if len(raw) != need:
        raise FlowStoreError(
            f".flo file {path}: {len(raw)} bytes, expected {need} for {w}x{h} (truncated?)"
        )
    return np.frombuffer(raw[12:], "<f4").reshape(h, w, 2).astype(np.float32)


# ---------------------------------------------------------------------------------------------
# Per-video cache folders.


def is_complete(folder: str | os.PathLike) -> bool:
    """True when ``folder`` holds a readable completion marker."""
    try:
        read_marker(folder)
    except FlowStoreError:
        return False
    return True


def read_marker(folder: str | os.PathLike) -> dict[str, Any]:
    """The completion marker of a video folder (raises :class:`FlowStoreError` if absent/bad)."""
    path = Path(folder) / MARKER
    if not path.is_file():
        raise FlowStoreError(f"flow folder {folder} is incomplete: no {MARKER}")
    try:
        meta = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise FlowStoreError(f"flow folder marker {path} is unreadable: {e}") from e
    for key in ("num_flows", "height", "width", "bound", "format"):
        if key not in meta:
            raise FlowStoreError(f"flow folder marker {path} lacks {key!r}")
    return meta


def begin_video(folder: str | os.PathLike) -> Path:
    """Prepares a video folder for writing: a half-written one (no marker) is emptied."""
    folder = Path(folder)
    if folder.exists():
        shutil.rmtree(folder)
    folder.mkdir(parents=True)
    return folder


def mark_complete(
    folder: str | os.PathLike,
    *,
    num_flows: int,
    height: int,
    width: int,
    bound: float,
    fmt: str,
    **extra: Any,
) -> Path:
    """Writes the completion marker (last, atomically: temp file then rename)."""
    folder = Path(folder)
    meta = dict(
        num_flows=int(num_flows),
        height=int(height),
        width=int(width),
        bound=float(bound),
        format=fmt,
        **extra,
    )
    for i in (1, int(num_flows)):
        for name in flow_image_names(i, fmt) if num_flows else ():
            if not (folder / name).is_file():
                raise FlowStoreError(f"mark_complete {folder}: {name} was not written")
    tmp = folder / (MARKER + ".tmp")
    tmp.write_text(json.dumps(meta, indent=1, sort_keys=True))
    os.replace(tmp, folder / MARKER)
    return folder / MARKER


def read_video_flows(folder: str | os.PathLike) -> np.ndarray:
    """All flows of a complete video folder: float32 (N, H, W, 2), pixels, (dx, dy)."""
    meta = read_marker(folder)
    flows = [
        read_flow_images(folder, i, bound=meta["bound"], fmt=meta["format"])
        for i in range(1, meta["num_flows"] + 1)
    ]
    for i, f in enumerate(flows, 1):
        if f.shape[:2] != (meta["height"], meta["width"]):
            raise FlowStoreError(
                f"flow folder {folder}: flow {i} is {f.shape[:2]}, marker says "
                f"{(meta['height'], meta['width'])}"
            )
    if not flows:
        return np.zeros((0, meta["height"], meta["width"], 2), np.float32)
    return np.stack(flows)
