"""Our sequence format (written by :func:`write_sequence` / :class:`SequenceWriter`, read by
:func:`read_sequence` / :class:`OurSequence`)::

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

Depth PNGs use factor ``depth_factor`` (TUM's 5000; see :mod:`.common`). ``meta.json`` is
written last, so its presence (with the frame count matching) marks the sequence complete
(:func:`is_complete`).

:class:`OurSequence` checks when it opens a folder: ``calibration.json`` is valid JSON with the
keys above, ``K`` finite with positive focal lengths and last row ``0 0 1``
(:func:`~.common.check_K`), ``image_size`` two positive integers, and every pose line of
``groundtruth.txt`` finite (one pose a frame, as many as ``num_frames``); otherwise
``ValueError`` naming the file (and line). A frame (rgb, right, depth, stereo_depth, surface)
whose PNG is not ``image_size`` raises ``ValueError`` naming the PNG and both sizes when it is
read. A folder holding ``meta.json`` but no ``calibration.json`` is ours with its calibration
lost: :func:`~introspect_jax.data.formats.open_sequence` raises ``FileNotFoundError`` naming
``calibration.json`` (it does not open it as TUM, whose ``rgb.txt`` ours also writes).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from introspect_jax.data.formats.common import (
    DEPTH_FACTOR,
    _LazyBase,
    _need,
    check_frame_size,
    check_K,
    depth_to_png,
    read_depth_png,
    read_png,
    read_tum_trajectory,
    rgb_u8,
    write_png,
    write_tum_trajectory,
)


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
        if not isinstance(calib, dict):
            raise ValueError(f"{cpath}: expected a JSON object, got {type(calib).__name__}")
        for key in ("K", "image_size", "baseline", "fps"):
            if key not in calib:
                raise ValueError(f"{cpath}: missing key {key!r}")
        self.K = check_K(calib["K"], cpath)
        size = calib["image_size"]
        ok = isinstance(size, list) and len(size) == 2
        ok = ok and all(
            isinstance(v, int | float) and v > 0 and float(v).is_integer() for v in size
        )
        if not ok:
            raise ValueError(f"{cpath}: image_size must be [width, height] > 0, got {size!r}")
        self.image_size = (int(size[0]), int(size[1]))
        try:
            self.baseline = None if calib["baseline"] is None else float(calib["baseline"])
            self.fps = float(calib["fps"])
            self.depth_factor = float(calib.get("depth_factor", DEPTH_FACTOR))
        except (TypeError, ValueError):
            raise ValueError(f"{cpath}: baseline, fps and depth_factor must be numbers") from None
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

    def _png(self, stream: str, i: int, *, depth: bool = False, unchanged: bool = False):
        path = self._file(stream, i)
        img = (
            read_depth_png(path, self.depth_factor)
            if depth
            else read_png(path, unchanged=unchanged)
        )
        return check_frame_size(img, path, self.image_size, "calibration.json")

    def rgb(self, i: int) -> np.ndarray:
        return self._png("rgb", i).astype(np.float32) / 255.0

    def right(self, i: int) -> np.ndarray | None:
        if "right" not in self._streams:
            return None
        return self._png("right", i).astype(np.float32) / 255.0

    def depth(self, i: int) -> np.ndarray | None:
        if "depth" not in self._streams:
            return None
        return self._png("depth", i, depth=True)

    def stereo_depth(self, i: int) -> np.ndarray | None:
        if "stereo_depth" not in self._streams:
            return None
        return self._png("stereo_depth", i, depth=True)

    def surface(self, i: int) -> np.ndarray | None:
        if "surface" not in self._streams:
            return None
        return self._png("surface", i, unchanged=True)


def read_sequence(root) -> OurSequence:
    """Opens a sequence in our format (lazy)."""
    return OurSequence(root)
