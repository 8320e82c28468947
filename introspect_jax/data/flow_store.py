"""Flow extraction: a folder of videos (or sequences) in, a resumable flow store out.

``extract_flow_store(source, out_dir, config)`` decodes videos in worker processes (OpenCV,
no JAX in the workers), computes the flow of consecutive frames in fixed-size device batches
(:func:`introspect_jax.flow.compute.compute_flow`), and writes every video into its own folder
of the flow store (:mod:`introspect_jax.flow.codec`): ``<out>/<relative path without
extension>/flow_x_00001.jpg ...`` and a completion marker written last.

Resume: a video whose folder holds a valid marker made from the same input with the same
settings is skipped; a folder without one (the run was killed while writing it) is emptied and
redone. The marker records the input's identity (a video: its size and a SHA-256 of its first
and last 16 KiB; a sequence: :func:`~introspect_jax.data.sequence.sequence_identity`) and the
extraction settings; a folder made from other data under the same name, or with other settings
(``workers`` and ``batch_size`` aside, which do not change the flow), is reported in one line and
redone, never reused. A video that cannot be decoded (or has fewer
than 2 frames) is reported by name and the others go on; the failures are printed at the end
and written to ``<out>/failures.json`` (an empty list when none).

Several processes (every process calls it with the same arguments, the store on a filesystem
they share): the videos still to do are split between them
(:func:`introspect_jax.parallel.process_share`), each process writes only its own video
folders, and the report (done / skipped / failed) is gathered, so every process returns the
report of the whole store and process 0 writes ``failures.json``. The store is the one a single
process writes, file for file; resume works the same.
"""

from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import hashlib
import json
import multiprocessing
import os
import sys
import time
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path
from typing import ClassVar

import numpy as np
from tqdm.auto import tqdm

from introspect_jax.configs import Config
from introspect_jax.data.sequence import InMemorySequence, Sequence, sequence_identity
from introspect_jax.data.video import VIDEO_EXTENSIONS, VideoError, list_videos, read_video
from introspect_jax.flow import codec
from introspect_jax.flow.compute import METHODS, compute_flow
from introspect_jax.flow.tv_l1 import TVL1Config
from introspect_jax.image import resize_area

FAILURES_FILE = "failures.json"


@dataclasses.dataclass(frozen=True)
class ExtractConfig(Config):
    """What the extractor computes and how it stores it."""

    RANGES: ClassVar[dict[str, str]] = {
        "bound": "> 0",
        "quality": "[0, 100]",
        "batch_size": ">= 1",
        "workers": ">= 0",
        "max_frames": ">= 2",
        "size": ">= 1",
    }

    # Flow method: "tvl1" (ours, JAX), "dis" or "farneback" (OpenCV).
    method: str = "tvl1"
    # TV-L1 parameters (method "tvl1"). The pipelines keep the scheme every stored dataset,
    # trained network and figure of record was made with (``TVL1Config.ipol()``), not the
    # library's newer default, which is faster and more accurate on Middlebury (issue 20).
    tvl1: TVL1Config = dataclasses.field(default_factory=TVL1Config.ipol)
    # Clipping bound of the uint8 encoding, pixels.
    bound: float = codec.DEFAULT_BOUND
    # Flow image format: "jpg" (dense_flow's) or "png" (lossless).
    fmt: str = "jpg"
    # JPEG quality 0..100.
    quality: int = 95
    # Pairs per device call (fixed, so the TV-L1 compiles once per frame size).
    batch_size: int = 8
    # Decoding processes (0 = decode in the main process).
    workers: int = 2
    # Use at most this many frames of each video (None = all).
    max_frames: int | None = None
    # Resize frames to (width, height) before the flow (None = keep the video's size).
    size: tuple[int, int] | None = None

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"ExtractConfig.method must be one of {METHODS}, got {self.method!r}")
        if self.fmt not in codec.FORMATS:
            raise ValueError(f"ExtractConfig.fmt must be one of {codec.FORMATS}, got {self.fmt!r}")
        if self.batch_size < 1 or self.workers < 0:
            raise ValueError("ExtractConfig: batch_size must be >= 1 and workers >= 0")


@dataclasses.dataclass
class ExtractReport:
    """The outcome of one run: keys of videos done now, skipped (already complete), failed."""

    out_dir: Path
    done: list[str] = dataclasses.field(default_factory=list)
    skipped: list[str] = dataclasses.field(default_factory=list)
    failed: dict[str, str] = dataclasses.field(default_factory=dict)  # key -> error message
    seconds: float = 0.0

    def summary(self) -> str:
        lines = [
            f"flow store {self.out_dir}: {len(self.done)} done, {len(self.skipped)} already "
            f"complete, {len(self.failed)} failed ({self.seconds:.1f} s)"
        ]
        for key, err in sorted(self.failed.items()):
            lines.append(f"  FAILED {key}: {err}")
        return "\n".join(lines)


@dataclasses.dataclass(frozen=True)
class _Source:
    key: str  # relative output folder, posix style
    path: Path | None = None  # a video file
    seq: Sequence | None = None  # or an in-memory / on-disk sequence

    def identity(self) -> str:
        return sequence_identity(self.seq) if self.seq is not None else video_identity(self.path)


def video_identity(path: str | os.PathLike, chunk: int = 1 << 14) -> str:
    """A video file's identity: SHA-256 (16 hex digits) of its size and its first and last
    ``chunk`` bytes (16 KiB: the container header and index; content, not name or time: a copy
    keeps it, a re-encode changes it).
    A missing file gives ``"missing"`` (its decoding then fails and is reported)."""
    try:
        size = os.path.getsize(path)
        with open(path, "rb") as f:
            head = f.read(chunk)
            f.seek(max(0, size - chunk))
            tail = f.read(chunk)
    except OSError:
        return "missing"
    return hashlib.sha256(str(size).encode() + b";" + head + b";" + tail).hexdigest()[:16]


# Settings that change how the flow is computed, not what it is.
_NOT_CONTENT = ("workers", "batch_size")


def _content_settings(settings: Mapping) -> dict:
    """The settings that change the flow (JSON-normalised)."""
    d = json.loads(json.dumps(dict(settings)))
    return {k: v for k, v in d.items() if k not in _NOT_CONTENT}


def _stale(folder: Path, source_id: str, config: ExtractConfig) -> str | None:
    """None when ``folder`` holds the flow of the input ``source_id`` made with ``config``;
    else why not ("" for a folder that is simply missing or unfinished)."""
    try:
        meta = codec.read_marker(folder)
    except codec.FlowStoreError:
        return ""
    if meta.get("source_id") != source_id:
        return f"made from other data (identity {meta.get('source_id')} -> {source_id})"
    old = meta.get("config") or {}
    try:  # through the config class: a dict from an older version reads as it was meant
        old = ExtractConfig.from_dict(old).to_dict()
    except (TypeError, ValueError):
        pass  # compared as written: it differs
    old = _content_settings(old)
    new = _content_settings(config.to_dict())
    if old != new:
        keys = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))
        return f"made with other settings ({', '.join(keys)})"
    return None


def _sources(
    source: str | os.PathLike | Mapping[str, str | os.PathLike] | Iterable[Sequence],
) -> list[_Source]:
    if isinstance(source, Mapping):
        return [_Source(str(k), path=Path(p)) for k, p in sorted(source.items())]
    if isinstance(source, str | os.PathLike):
        root = Path(source)
        if root.is_file():
            if root.suffix.lower() not in VIDEO_EXTENSIONS:
                raise VideoError(f"{root} is not a video file (extensions {VIDEO_EXTENSIONS})")
            return [_Source(root.stem, path=root)]
        videos = list_videos(root)
        return [_Source(p.relative_to(root).with_suffix("").as_posix(), path=p) for p in videos]
    out = []
    for seq in source:
        if not isinstance(seq, Sequence):
            raise TypeError(f"extract_flow_store: expected Sequence objects, got {type(seq)}")
        out.append(_Source(str(seq.name), seq=seq))
    keys = [s.key for s in out]
    if len(set(keys)) != len(keys):
        raise ValueError(f"extract_flow_store: sequence names must be unique, got {keys}")
    return out


def _decode_video(path: str, max_frames: int | None, size: tuple[int, int] | None) -> np.ndarray:
    """A video -> uint8 grey (T, H, W). Workers run ``read_video`` itself (data/video.py), so
    that a spawned worker imports OpenCV and NumPy only, not JAX."""
    return read_video(path, grey=True, as_uint8=True, max_frames=max_frames, size=size)


def _sequence_frames(src: _Source, config: ExtractConfig) -> np.ndarray:

    n = len(src.seq) if config.max_frames is None else min(len(src.seq), config.max_frames)
    frames = []
    for i in range(n):
        g = np.asarray(src.seq.grey(i), np.float32)
        if config.size is not None:
            g = resize_area(g, tuple(config.size))
        frames.append(g)
    return np.stack(frames) if frames else np.zeros((0, 1, 1), np.float32)


def _decoded(
    sources: list[_Source], config: ExtractConfig
) -> Iterator[tuple[_Source, np.ndarray | None, BaseException | None]]:
    """Yields (source, frames, error) in order; videos decode ahead in worker processes."""
    if config.workers == 0:
        for src in sources:
            try:
                if src.seq is not None:
                    yield src, _sequence_frames(src, config), None
                else:
                    yield src, _decode_video(str(src.path), config.max_frames, config.size), None
            except Exception as e:  # noqa: BLE001 - reported per video
                yield src, None, e
        return
    # Spawned (not forked) workers: forking a process that runs JAX threads is unsafe.
    ctx = multiprocessing.get_context("spawn")
    pool = cf.ProcessPoolExecutor(max_workers=config.workers, mp_context=ctx)
    ahead = config.workers + 1
    futures: dict[int, cf.Future] = {}

    def submit(i: int):
        src = sources[i]
        if src.path is not None:
            futures[i] = pool.submit(
                read_video,
                str(src.path),
                grey=True,
                as_uint8=True,
                max_frames=config.max_frames,
                size=config.size,
            )

    try:
        for i in range(min(ahead, len(sources))):
            submit(i)
        for i, src in enumerate(sources):
            if i + ahead < len(sources):
                submit(i + ahead)
            try:
                if src.seq is not None:
                    yield src, _sequence_frames(src, config), None
                else:
                    yield src, futures.pop(i).result(), None
            except cf.process.BrokenProcessPool as e:
                # A decoder crashed the worker: report this video, restart the pool, resubmit.
                yield src, None, VideoError(f"video {src.path}: the decoder crashed ({e})")
                pool.shutdown(wait=False, cancel_futures=True)
                pool = cf.ProcessPoolExecutor(max_workers=config.workers, mp_context=ctx)
                for j in list(futures):
                    submit(j)
            except Exception as e:  # noqa: BLE001 - reported per video
                yield src, None, e
    finally:
        pool.shutdown(wait=False, cancel_futures=True)


def _write_video_flows(
    frames: np.ndarray, folder: Path, src: _Source, source_id: str, config: ExtractConfig
):
    if frames.ndim != 3 or len(frames) < 2:
        raise ValueError(f"{src.path or src.key}: needs at least 2 frames, got {len(frames)}")
    codec.begin_video(folder)
    b = config.batch_size
    n = len(frames) - 1
    for start in range(0, n, b):
        chunk = frames[start : start + b + 1]
        flows = compute_flow(chunk, method=config.method, config=config.tvl1, batch_size=b)
        for j, flow in enumerate(flows):
            codec.write_flow_images(
                folder,
                start + j + 1,
                flow,
                bound=config.bound,
                fmt=config.fmt,
                quality=config.quality,
            )
    codec.mark_complete(
        folder,
        num_flows=n,
        height=frames.shape[1],
        width=frames.shape[2],
        bound=config.bound,
        fmt=config.fmt,
        method=config.method,
        source=str(src.path) if src.path is not None else src.key,
        source_id=source_id,
        config=config.to_dict(),
    )


def extract_flow_store(
    source: str | os.PathLike | Mapping[str, str | os.PathLike] | Iterable[Sequence],
    out_dir: str | os.PathLike,
    config: ExtractConfig | None = None,
    *,
    progress: bool = True,
) -> ExtractReport:
    """Computes and stores the flow of every video (or sequence) of ``source``.

    Args:
      source: a folder of videos (searched recursively), one video file, a mapping
        ``{store key: video file}`` (e.g. the videos of a split list), or an iterable of
        :class:`~introspect_jax.data.sequence.Sequence` (grey frames of each).
      out_dir: root of the flow store; one folder per video (relative path, no extension).
      config: what to compute and how to store it.
      progress: show a tqdm progress bar.

    Returns:
      An :class:`ExtractReport` of the whole store (in every process of a multi-process run);
      failed videos are listed there, in ``<out>/failures.json``, and in the summary printed
      at the end. Failures do not stop the other videos.
    """
    from introspect_jax import parallel

    config = ExtractConfig() if config is None else config
    t0 = time.perf_counter()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    report = ExtractReport(out_dir=out_dir)
    sources = _sources(source)
    todo = []
    ids = {}
    for src in sources:
        ids[src.key] = src.identity()
        why = _stale(out_dir / src.key, ids[src.key], config)
        if why is None:
            report.skipped.append(src.key)
            continue
        if why and parallel.is_main_process():
            print(f"flow store {out_dir / src.key}: {why}; recomputing", file=sys.stderr)
        todo.append(src)
    parallel.barrier("flow store: scanned")  # every process splits the same list
    mine = parallel.process_share(todo)
    bar = tqdm(  # in several processes: process 0's share
        total=len(report.skipped) + len(mine),
        initial=len(report.skipped),
        unit="video",
        disable=not (progress and parallel.is_main_process()),
        desc="flow",
        file=sys.stderr,
    )
    failed: dict[str, str] = {}
    for src, frames, err in _decoded(mine, config):
        if err is None:
            try:
                _write_video_flows(frames, out_dir / src.key, src, ids[src.key], config)
            except Exception as e:  # noqa: BLE001 - reported per video
                err = e
        if err is not None:
            where = str(src.path or src.key)
            msg = str(err) if where in str(err) else f"{where}: {err}"
            failed[src.key] = f"{type(err).__name__}: {msg}"
            tqdm.write(f"FAILED {src.key}: {msg}", file=sys.stderr)
        bar.set_postfix(failed=len(failed))
        bar.update(1)
    bar.close()
    for part in parallel.gather_objects(failed):  # every process's failures (and a barrier)
        report.failed.update(part)
    report.done = [s.key for s in todo if s.key not in report.failed]
    report.seconds = time.perf_counter() - t0
    if parallel.is_main_process():
        failures = [{"video": k, "error": v} for k, v in sorted(report.failed.items())]
        (out_dir / FAILURES_FILE).write_text(json.dumps(failures, indent=1))
    return report


def demo_sequences(
    num: int = 3, frames: int = 6, size: tuple[int, int] = (160, 120), seed: int = 0
) -> list[InMemorySequence]:
    """Built-in clips for a no-argument run: a smooth random texture moving (shift + rotation).

    Args:
      num: number of clips.
      frames: frames per clip.
      size: (width, height), pixels.
      seed: NumPy seed.

    Returns:
      ``InMemorySequence`` objects named ``demo_000`` ..., RGB float32 in [0, 1].
    """
    import cv2

    rng = np.random.default_rng(seed)
    w, h = size
    out = []
    for k in range(num):
        base = rng.random((h // 8 + 4, w // 8 + 4)).astype(np.float32)
        tex = cv2.resize(base, (w * 2, h * 2), interpolation=cv2.INTER_CUBIC)
        tex += 0.3 * cv2.resize(rng.random((h // 2, w // 2)).astype(np.float32), (w * 2, h * 2))
        tex = (tex - tex.min()) / (tex.max() - tex.min())
        shift = rng.uniform(-3, 3, 2)
        angle = rng.uniform(-1.5, 1.5)
        clip = []
        for t in range(frames):
            m = cv2.getRotationMatrix2D((w, h), angle * t, 1.0)
            m[:, 2] += shift * t - np.array([w / 2, h / 2])
            img = cv2.warpAffine(
                tex, m, (w, h), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT
            )
            clip.append(np.repeat(np.clip(img, 0, 1)[..., None], 3, axis=-1))
        out.append(
            InMemorySequence(
                name=f"demo_{k:03d}",
                K=np.array([[w, 0, w / 2], [0, w, h / 2], [0, 0, 1]], np.float64),
                image_size=(w, h),
                fps=25.0,
                timestamps=np.arange(frames) / 25.0,
                poses=np.full((frames, 4, 4), np.nan),
                frames=np.stack(clip).astype(np.float32),
            )
        )
    return out
