"""What the learned estimators share: the base class (fit or load, then ``run`` in batches with
one jitted inference function), gathering training frames with their supervision depth,
area-downsampling a depth map with invalid pixels to inverse depth, and resizing images on the
device."""

from __future__ import annotations

import abc
import functools
import time
from collections.abc import Iterable, Iterator
from typing import Any

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from introspect_jax.configs import Config
from introspect_jax.data.sequence import Sequence
from introspect_jax.geometry.depth import safe_inverse
from introspect_jax.parallel import pad_batch
from introspect_jax.perception.files import load_params, save_params
from introspect_jax.perception.interface import NotFittedError, PerceptionOutput


class LearnedPerception(abc.ABC):
    """What the learned estimators share: parameters fitted (``fit``) or loaded (``load``),
    then ``run`` over sequences in batches with one jitted inference function.

    A subclass sets ``name``, ``infer`` (the module-level jitted ``infer(params, rgb, *, cfg,
    size) -> (idepth, var)``, a staticmethod), and defines ``fit`` and ``_abstract_params``
    (the parameter tree's shapes, the restore target of ``load``).
    """

    name: str
    infer: Any

    def __init__(self, config: Config):
        self.config = config
        self.params = None
        self._device_params = None

    @property
    def fitted(self) -> bool:
        return self.params is not None

    def _set_params(self, params) -> None:
        self.params = params
        self._device_params = None

    def _check_fitted(self):
        if self.params is None:
            raise NotFittedError(f"{self.name}: call fit(train_sequences) or load(path) before run")

    @abc.abstractmethod
    def _abstract_params(self):
        """The parameter tree's shapes (``jax.ShapeDtypeStruct`` leaves): ``load``'s target."""

    def infer_fn(self, size: tuple[int, int]):
        """``rgb float32 (B, H, W, 3) -> (idepth (B, H, W), var (B, H, W))``, jitted.

        ``size`` is the sequence's (width, height); outputs are masked (see ``mask_output``).
        The jitted function is shared by every estimator of an equal config (a reloaded model
        does not recompile).
        """
        self._check_fitted()
        if self._device_params is None:
            self._device_params = jax.device_put(self.params)
        return functools.partial(
            type(self).infer, self._device_params, cfg=self.config, size=tuple(size)
        )

    def run(self, sequence: Sequence, *, progress: bool = True) -> PerceptionOutput:
        """Predicts inverse depth and variance for every frame of ``sequence``.

        Returns:
          :class:`PerceptionOutput` at the sequence's image size.
        """
        fn = self.infer_fn(tuple(sequence.image_size))
        return run_batched(
            fn, sequence, batch=self.config.infer_batch, progress=progress, desc=self.name
        )

    def save(self, path) -> str:
        """Writes ``path/params.msgpack`` and ``path/config.json``; returns the folder."""
        self._check_fitted()
        return save_params(path, self.name, self.config, self.params)

    def load(self, path):
        """Loads parameters saved with the same config (else a ``PerceptionFileError``)."""
        self._set_params(load_params(path, self.name, self.config, self._abstract_params()))
        return self


# ---------------------------------------------------------------------------------------------
# Training data.


def supervision_depth(sequence: Sequence, i: int, supervision: str) -> tuple[np.ndarray, str]:
    """The depth a learned estimator is trained on for frame ``i``.

    ``supervision="stereo"`` takes ``sequence.stereo_depth(i)`` (SGBM, what a real robot has) and
    falls back to ``sequence.depth(i)`` when the sequence has no stereo (None); ``"exact"`` takes
    ``sequence.depth(i)``. Returns ``(depth float32 (H, W) metres 0 invalid, source)``.
    """
    if supervision not in ("stereo", "exact"):
        raise ValueError(f"supervision must be 'stereo' or 'exact', got {supervision!r}")
    d, src = None, supervision
    if supervision == "stereo":
        d = sequence.stereo_depth(i)
    if d is None:
        d, src = sequence.depth(i), "exact"
    if d is None:
        raise ValueError(f"{sequence.name}: frame {i} has neither stereo nor exact depth")
    return np.asarray(d, np.float32), src


def downsample_idepth(
    depth: np.ndarray,
    size: tuple[int, int],
    *,
    min_depth: float,
    max_depth: float,
    min_valid_fraction: float = 0.5,
) -> tuple[np.ndarray, np.ndarray]:
    """Area-averages the inverse of a depth map with holes to ``size``.

    Args:
      depth: float32 (H, W) metres, 0 (or non-finite) invalid; depths outside
        [min_depth, max_depth] are treated as invalid too.
      size: (width, height) of the output.
      min_valid_fraction: an output pixel is valid when at least this fraction of its area
        is valid.

    Returns:
      ``(idepth float32 (h, w) 1/m -- mean over the valid part of the area, 0 invalid;
      valid bool (h, w))``.
    """
    depth = np.asarray(depth, np.float32)
    if depth.ndim != 2:
        raise ValueError(f"depth: expected (H, W), got {depth.shape}")
    ok = np.isfinite(depth) & (depth >= min_depth) & (depth <= max_depth)
    inv = safe_inverse(depth, ok).astype(np.float32)
    okf = ok.astype(np.float32)
    w, h = size
    if (depth.shape[1], depth.shape[0]) != (w, h):
        inv = cv2.resize(inv, (w, h), interpolation=cv2.INTER_AREA)
        okf = cv2.resize(okf, (w, h), interpolation=cv2.INTER_AREA)
    valid = okf >= max(min_valid_fraction, 1e-6)
    idepth = np.where(valid, inv / np.maximum(okf, 1e-6), 0.0).astype(np.float32)
    return idepth, valid


def gather_training_frames(
    sequences: Iterable[Sequence],
    *,
    target_size: tuple[int, int],
    supervision: str,
    min_depth: float,
    max_depth: float,
    min_valid_fraction: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, int]]:
    """All frames of ``sequences`` with their supervision inverse depth at ``target_size``.

    Returns:
      ``(rgb float32 (M, H, W, 3) in [0, 1] at the sequences' size, idepth float32 (M, h, w)
      1/m, valid bool (M, h, w), sources {"stereo": n, "exact": n})``; all sequences must share
      one image size.
    """
    rgb, idepth, valid = [], [], []
    sources = {"stereo": 0, "exact": 0}
    shape = None
    for seq in sequences:
        for i in range(len(seq)):
            img = np.asarray(seq.rgb(i), np.float32)
            if img.ndim != 3 or img.shape[-1] != 3:
                raise ValueError(f"{seq.name}: frame {i} is {img.shape}, expected (H, W, 3)")
            if shape is None:
                shape = img.shape
            elif img.shape != shape:
                raise ValueError(
                    f"{seq.name}: frame {i} is {img.shape}, other training frames {shape}; "
                    "train on sequences of one image size"
                )
            d, src = supervision_depth(seq, i, supervision)
            if d.shape != img.shape[:2]:
                raise ValueError(f"{seq.name}: depth {i} is {d.shape}, frame {img.shape[:2]}")
            sources[src] += 1
            t, v = downsample_idepth(
                d,
                target_size,
                min_depth=min_depth,
                max_depth=max_depth,
                min_valid_fraction=min_valid_fraction,
            )
            rgb.append(img)
            idepth.append(t)
            valid.append(v)
    if not rgb:
        raise ValueError("fit: no training frames")
    valid_a = np.stack(valid)
    if not valid_a.any():
        raise ValueError("fit: the training frames have no valid supervision depth")
    return np.stack(rgb), np.stack(idepth), valid_a, sources


# ---------------------------------------------------------------------------------------------
# Images on the device, batched inference.


def resize_images(images: jax.Array, size: tuple[int, int]) -> jax.Array:
    """Resizes a batch of images to ``size`` (bilinear, antialiased when shrinking).

    Args:
      images: float32 (N, H, W, C).
      size: (width, height).

    Returns:
      float32 (N, height, width, C).
    """
    n, h0, w0, c = images.shape
    w, h = size
    if (w0, h0) == (w, h):
        return images
    return jax.image.resize(images, (n, h, w, c), method="linear", antialias=True)


def upsample_maps(maps: jax.Array, size: tuple[int, int]) -> jax.Array:
    """Bilinear resize of (N, h, w) maps to (N, height, width), ``size`` = (width, height)."""
    n, h0, w0 = maps.shape
    w, h = size
    if (w0, h0) == (w, h):
        return maps
    return jax.image.resize(maps, (n, h, w), method="linear", antialias=True)


def iter_frame_batches(sequence: Sequence, batch: int) -> Iterator[tuple[int, int, np.ndarray]]:
    """Yields ``(start, count, rgb float32 (batch, H, W, 3))``, the last batch padded with
    its last frame (:func:`introspect_jax.parallel.pad_batch`)."""
    n = len(sequence)
    for s in range(0, n, batch):
        k = min(batch, n - s)
        frames = [np.asarray(sequence.rgb(i), np.float32) for i in range(s, s + k)]
        arr = pad_batch(np.stack(frames), batch)
        yield s, k, arr


def run_batched(
    fn, sequence: Sequence, *, batch: int, progress: bool, desc: str
) -> PerceptionOutput:
    """Runs ``fn(rgb (B, H, W, 3)) -> (idepth (B, H, W), var (B, H, W))`` over a sequence.

    ``fn`` is jitted by the caller; it is compiled on a zero batch before the clock starts, and
    only its calls (with the host-to-device copy and ``block_until_ready``) are timed.
    """
    from tqdm.auto import tqdm

    n = len(sequence)
    if n == 0:
        raise ValueError(f"{getattr(sequence, 'name', 'sequence')}: has no frames")
    w, h = sequence.image_size
    jax.block_until_ready(fn(jnp.zeros((batch, h, w, 3), jnp.float32)))
    idepth = np.zeros((n, h, w), np.float32)
    var = np.zeros((n, h, w), np.float32)
    seconds = 0.0
    it = iter_frame_batches(sequence, batch)
    if progress:
        it = tqdm(it, total=-(-n // batch), desc=f"{desc} {sequence.name}", leave=False)
    for s, k, arr in it:
        if arr.shape[1:3] != (h, w):
            raise ValueError(
                f"{sequence.name}: frames are {arr.shape[1:3]}, image_size says {(h, w)}"
            )
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(jnp.asarray(arr)))
        seconds += time.perf_counter() - t0
        idepth[s : s + k] = np.asarray(out[0])[:k]
        var[s : s + k] = np.asarray(out[1])[:k]
    return PerceptionOutput(idepth, var, seconds / n)


def mask_output(
    idepth: jax.Array, var: jax.Array, *, min_depth: float, max_depth: float
) -> tuple[jax.Array, jax.Array]:
    """Zeroes pixels whose depth is outside [min_depth, max_depth] (or non-finite).

    Args:
      idepth: float32 (..., H, W) predicted inverse depth, 1/m.
      var: float32 (..., H, W) its variance, 1/m^2.

    Returns:
      ``(idepth, var)`` with 0 where invalid.
    """
    ok = (
        jnp.isfinite(idepth)
        & jnp.isfinite(var)
        & (idepth >= 1.0 / max_depth)
        & (idepth <= 1.0 / min_depth)
    )
    return jnp.where(ok, idepth, 0.0), jnp.where(ok, jnp.maximum(var, 0.0), 0.0)
