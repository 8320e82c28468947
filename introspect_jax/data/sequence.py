"""The one interface every image sequence offers: ours on disk, TUM RGB-D, KITTI, in memory.

Conventions (shared/DESIGN.md): RGB frames float32 in [0, 1], (H, W, 3); depth float32 metres,
(H, W), 0 where invalid; poses ``T_w_c`` float64 (4, 4) mapping camera points into the world;
camera frame x right, y down, z forward; ``K`` float64 (3, 3) pinhole intrinsics of the left
(reference) camera. Frame access is lazy: readers load a frame when it is asked for.
"""

from __future__ import annotations

import dataclasses
import hashlib
from collections.abc import Callable
from typing import Protocol, runtime_checkable

import numpy as np

from introspect_jax.image import rgb_to_grey  # noqa: F401 - the shared convention, re-exported


@runtime_checkable
class Sequence(Protocol):
    """A camera sequence with ground-truth poses and (where known) depth.

    Attributes:
      name: a short name (folder name for sequences on disk).
      K: float64 (3, 3) intrinsics, pixels.
      image_size: (width, height) in pixels.
      fps: frames per second.
      timestamps: float64 (N,) seconds.
      poses: float64 (N, 4, 4) ``T_w_c``; NaN-filled where a frame has no ground truth.
      baseline: stereo baseline in metres, or None for a monocular sequence.
    """

    name: str
    K: np.ndarray
    image_size: tuple[int, int]
    fps: float
    timestamps: np.ndarray
    poses: np.ndarray
    baseline: float | None

    def __len__(self) -> int: ...

    def rgb(self, i: int) -> np.ndarray:
        """Frame i, float32 (H, W, 3) in [0, 1]."""
        ...

    def grey(self, i: int) -> np.ndarray:
        """Frame i as grey, float32 (H, W) in [0, 1] (ITU-R BT.601 luma)."""
        ...

    def depth(self, i: int) -> np.ndarray | None:
        """Exact (sensor or rendered) depth of frame i, float32 (H, W) metres, or None."""
        ...

    def stereo_depth(self, i: int) -> np.ndarray | None:
        """Depth from the stereo pair (the paper's ground truth), float32 (H, W), or None."""
        ...


@dataclasses.dataclass
class InMemorySequence:
    """A :class:`Sequence` whose frames are arrays in memory or produced by callables."""

    name: str
    K: np.ndarray
    image_size: tuple[int, int]
    fps: float
    timestamps: np.ndarray
    poses: np.ndarray
    baseline: float | None = None
    frames: np.ndarray | Callable[[int], np.ndarray] | None = None  # (N, H, W, 3) or i -> frame
    depths: np.ndarray | Callable[[int], np.ndarray] | None = None
    stereo_depths: np.ndarray | Callable[[int], np.ndarray] | None = None
    meta: dict = dataclasses.field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.timestamps)

    @staticmethod
    def _get(src, i: int):
        if src is None:
            return None
        return src(i) if callable(src) else src[i]

    def _check(self, i: int) -> int:
        if not -len(self) <= i < len(self):
            raise IndexError(f"{self.name}: frame {i} out of range (0..{len(self) - 1})")
        return i % len(self)

    def rgb(self, i: int) -> np.ndarray:
        return np.asarray(self._get(self.frames, self._check(i)), np.float32)

    def grey(self, i: int) -> np.ndarray:
        return rgb_to_grey(self.rgb(i))

    def depth(self, i: int) -> np.ndarray | None:
        d = self._get(self.depths, self._check(i))
        return None if d is None else np.asarray(d, np.float32)

    def stereo_depth(self, i: int) -> np.ndarray | None:
        d = self._get(self.stereo_depths, self._check(i))
        return None if d is None else np.asarray(d, np.float32)


class FirstFrames:
    """The first ``n`` frames of a sequence, as a :class:`Sequence` (a view: frames are read
    from it; ``timestamps`` and ``poses`` cut to ``n``; everything else is the sequence's)."""

    def __init__(self, sequence: Sequence, n: int):
        self._seq = sequence
        self._n = max(0, min(int(n), len(sequence)))

    def __len__(self) -> int:
        return self._n

    def __getattr__(self, name):
        return getattr(self._seq, name)

    @property
    def timestamps(self) -> np.ndarray:
        return np.asarray(self._seq.timestamps)[: self._n]

    @property
    def poses(self) -> np.ndarray:
        return np.asarray(self._seq.poses)[: self._n]

    def _check(self, i: int) -> int:
        if not -self._n <= i < self._n:
            raise IndexError(f"{self._seq.name}: frame {i} out of range (0..{self._n - 1})")
        return i % self._n

    def rgb(self, i: int) -> np.ndarray:
        return self._seq.rgb(self._check(i))

    def grey(self, i: int) -> np.ndarray:
        return self._seq.grey(self._check(i))

    def depth(self, i: int) -> np.ndarray | None:
        return self._seq.depth(self._check(i))

    def stereo_depth(self, i: int) -> np.ndarray | None:
        return self._seq.stereo_depth(self._check(i))


def sequence_identity(seq: Sequence) -> str:
    """A content hash of a sequence: what every cache made from it is keyed by.

    SHA-256 (first 16 hex digits) of the frame count, image size, ``K``, fps, baseline,
    timestamps and poses, and of the pixels of three frames (first, middle, last: colour,
    exact depth and stereo depth where present). Two sequences with the same name but other
    data (another seed, other camera effects or stereo settings, other poses) get different
    identities; the name itself is not part of it. Cost: three frames read.
    """
    h = hashlib.sha256()

    def add(tag: str, value) -> None:
        arr = np.ascontiguousarray(np.asarray(value))
        h.update(f"{tag}:{arr.dtype.str}:{arr.shape};".encode())
        h.update(arr.tobytes())

    n = len(seq)
    add("n", np.int64(n))
    add("size", np.asarray(seq.image_size, np.int64))
    add("K", np.asarray(seq.K, np.float64))
    add("fps", np.float64(seq.fps))
    add("baseline", np.float64(np.nan if seq.baseline is None else seq.baseline))
    add("t", np.asarray(seq.timestamps, np.float64))
    add("T", np.asarray(seq.poses, np.float64))
    for i in sorted({0, n // 2, n - 1}) if n else ():
        add(f"rgb{i}", np.asarray(seq.rgb(i), np.float32))
        for kind in ("depth", "stereo_depth"):
            d = getattr(seq, kind)(i)
            if d is not None:
                add(f"{kind}{i}", np.asarray(d, np.float32))
    return h.hexdigest()[:16]
