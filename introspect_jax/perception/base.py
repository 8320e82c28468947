"""The perception interface: a depth estimator that turns a sequence into per-frame inverse
depth with a variance (paper §V-B, the *system-agnostic* experiment: the same introspection
model is trained against three different perception systems).

Data contract (shared/DESIGN.md): ``idepth`` float32 (N, H, W) in 1/m, 0 where the estimator
gives no depth; ``idepth_var`` float32 (N, H, W) in 1/m^2, 0 wherever ``idepth`` is 0. N, H, W
are the sequence's frame count and image size, whatever resolution an estimator works at
internally. ``seconds_per_frame`` is the estimator's measured wall time per frame: for the learned
estimators the jitted inference only (frames are read from the sequence before the clock starts,
compilation is done on a warm-up batch outside the clock); for the VO the whole of ``run_vo``
(its frame reads are in-memory for simulated data, and the first call at an image size includes
the compilation of its step -- run it twice to time it warm).

This module also holds what the learned estimators share: gathering training frames with their
supervision depth, area-downsampling a depth map with invalid pixels to inverse depth, resizing
images on the device, and the parameter files (flax msgpack + JSON config beside).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import time
from collections.abc import Iterable, Iterator
from typing import Any, NamedTuple, Protocol, runtime_checkable

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from introspect_jax.configs import Config
from introspect_jax.data.sequence import Sequence

PARAMS_FILE = "params.msgpack"
CONFIG_FILE = "config.json"


class PerceptionOutput(NamedTuple):
    """Per-frame depth of one perception system over a sequence (N frames, H x W images).

    Attributes:
      idepth: float32 (N, H, W) inverse depth, 1/m, 0 where invalid.
      idepth_var: float32 (N, H, W) its variance, 1/m^2, 0 where ``idepth`` is 0.
      seconds_per_frame: measured wall time of the estimator per frame, seconds.
    """

    idepth: np.ndarray
    idepth_var: np.ndarray
    seconds_per_frame: float


class FitInfo(NamedTuple):
    """What a learned estimator's ``fit`` reports.

    Attributes:
      seconds: wall time of the fit (data preparation, compilation and optimisation), s.
      num_frames: training frames used.
      num_pixels: supervised (valid) target pixels at the estimator's working resolution.
      metrics: name -> value; ``loss`` float32 (steps,) per-step training loss for the CNN,
        ``train_mae``/``oof_mae`` (1/m) for the patch regressor, and so on.
    """

    seconds: float
    num_frames: int
    num_pixels: int
    metrics: dict[str, Any]


@runtime_checkable
class Perception(Protocol):
    """A depth estimator behind one interface (VO, depth CNN, patch regression)."""

    name: str

    def run(self, sequence: Sequence, *, progress: bool = True) -> PerceptionOutput:
        """Estimates inverse depth and its variance for every frame of ``sequence``."""
        ...


class NotFittedError(RuntimeError):
    """``run``/``save`` of a learned estimator before ``fit`` or ``load``."""


class PerceptionFileError(ValueError):
    """A parameter or config file is missing, unreadable or does not match the estimator."""


class LearnedPerception:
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

    def _abstract_params(self):
        raise NotImplementedError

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
# The VO behind the interface.


class VOPerception:
    """The direct monocular VO (:func:`introspect_jax.vo.pipeline.run_vo`) as a :class:`Perception`.

    Its inverse depth and variance are the VO's semi-dense map in each frame, unchanged.
    """

    name = "vo"

    def __init__(self, config=None):
        from introspect_jax.vo.pipeline import VOConfig

        self.config = config if config is not None else VOConfig()

    def run(self, sequence: Sequence, *, progress: bool = True) -> PerceptionOutput:
        """Runs the VO over ``sequence``; ``progress`` overrides ``config.progress``.

        Returns:
          :class:`PerceptionOutput`; ``seconds_per_frame`` is ``run_vo``'s wall time / N
          (including its step's compilation on the first call at an image size).
        """
        from introspect_jax.vo.pipeline import run_vo

        cfg = dataclasses.replace(self.config, progress=progress)
        t0 = time.perf_counter()
        res = run_vo(sequence, config=cfg)
        seconds = time.perf_counter() - t0
        idepth = np.asarray(res.idepth, np.float32)
        var = np.where(idepth > 0, np.asarray(res.idepth_var, np.float32), 0.0)
        return PerceptionOutput(idepth, var.astype(np.float32), seconds / max(len(sequence), 1))


# ---------------------------------------------------------------------------------------------
# Registry.


def make_perception(name: str, **kwargs) -> Perception:
    """Builds a perception system by name.

    Args:
      name: ``"vo"`` (:class:`VOPerception`), ``"depth_cnn"``
        (:class:`~introspect_jax.perception.depth_cnn.DepthCNNPerception`) or
        ``"patch_regression"``
        (:class:`~introspect_jax.perception.patch_regression.PatchRegressionPerception`).
      **kwargs: passed to the class (``config=...``).

    Returns:
      The estimator; the learned ones need ``fit`` (or ``load``) before ``run``.
    """
    if name == "vo":
        return VOPerception(**kwargs)
    if name == "depth_cnn":
        from introspect_jax.perception.depth_cnn import DepthCNNPerception

        return DepthCNNPerception(**kwargs)
    if name == "patch_regression":
        from introspect_jax.perception.patch_regression import PatchRegressionPerception

        return PatchRegressionPerception(**kwargs)
    raise ValueError(f"unknown perception {name!r}; choose one of {PERCEPTIONS}")


PERCEPTIONS = ("vo", "depth_cnn", "patch_regression")


def load_perception(path: str | os.PathLike):
    """Builds a learned estimator from a folder written by its ``save`` (config from JSON).

    Args:
      path: the folder holding ``params.msgpack`` and ``config.json``.

    Returns:
      The fitted estimator.
    """
    cfg_file = os.path.join(os.fspath(path), CONFIG_FILE)
    meta = _read_json(cfg_file)
    name = meta.get("name")
    if name not in ("depth_cnn", "patch_regression"):
        raise PerceptionFileError(f"{cfg_file}: 'name' is {name!r}, not a learned perception")
    cls = type(make_perception(name).config)
    try:
        cfg = cls.from_dict(meta.get("config", {}))
    except (ValueError, TypeError) as e:
        raise PerceptionFileError(f"{cfg_file}: bad config ({e})") from e
    return make_perception(name, config=cfg).load(path)


# ---------------------------------------------------------------------------------------------
# Parameter files.


def _read_json(path: str) -> dict:
    if not os.path.isfile(path):
        raise PerceptionFileError(f"{path} does not exist")
    try:
        with open(path, encoding="utf-8") as f:
            data = json.load(f)
    except (OSError, json.JSONDecodeError) as e:
        raise PerceptionFileError(f"{path}: unreadable ({e})") from e
    if not isinstance(data, dict):
        raise PerceptionFileError(f"{path}: expected a JSON object")
    return data


def save_params(path: str | os.PathLike, name: str, config: Config, params: Any) -> str:
    """Writes ``params`` (flax msgpack) and ``{"name", "config"}`` (JSON) into folder ``path``.

    Both files are written to temporary names first and then renamed. Returns the folder.
    """
    from flax import serialization

    directory = os.fspath(path)
    os.makedirs(directory, exist_ok=True)
    blob = serialization.msgpack_serialize(jax.tree.map(np.asarray, params))
    meta = json.dumps({"name": name, "config": config.to_dict()}, indent=2, sort_keys=True)
    for fname, data, mode in ((PARAMS_FILE, blob, "wb"), (CONFIG_FILE, meta, "w")):
        tmp = os.path.join(directory, fname + ".tmp")
        with open(tmp, mode) as f:
            f.write(data)
        os.replace(tmp, os.path.join(directory, fname))
    return directory


def load_params(path: str | os.PathLike, name: str, config: Config, target: Any) -> Any:
    """Reads :func:`save_params`'s files and checks them against the estimator.

    Args:
      path: the folder.
      name: the estimator's registry name (must equal the file's).
      config: the estimator's config (must equal the file's, field by field).
      target: a parameter tree (arrays or ``jax.ShapeDtypeStruct``) of the expected structure,
        shapes and dtypes.

    Returns:
      The parameter tree (NumPy arrays) in ``target``'s structure.

    Raises:
      PerceptionFileError: a missing/unreadable file, or a name, config, structure, shape or
        dtype mismatch; the message names the file and the difference.
    """
    from flax import serialization

    directory = os.fspath(path)
    cfg_file = os.path.join(directory, CONFIG_FILE)
    par_file = os.path.join(directory, PARAMS_FILE)
    meta = _read_json(cfg_file)
    if meta.get("name") != name:
        raise PerceptionFileError(f"{cfg_file}: saved by {meta.get('name')!r}, not {name!r}")
    saved, want = meta.get("config", {}), json.loads(config.to_json())
    diff = sorted(k for k in set(saved) | set(want) if saved.get(k) != want.get(k))
    if diff:
        detail = ", ".join(f"{k}: file {saved.get(k)!r} vs {want.get(k)!r}" for k in diff)
        raise PerceptionFileError(f"{cfg_file}: config does not match the estimator ({detail})")
    if not os.path.isfile(par_file):
        raise PerceptionFileError(f"{par_file} does not exist")
    try:
        with open(par_file, "rb") as f:
            raw = serialization.msgpack_restore(f.read())
        params = serialization.from_state_dict(target, raw)
    except Exception as e:  # noqa: BLE001 - any decoding or structure error
        raise PerceptionFileError(f"{par_file}: unreadable or wrong structure ({e})") from e
    flat_t = jax.tree_util.tree_flatten_with_path(target)[0]
    flat_p = jax.tree.leaves(params)
    for (kp, t), p in zip(flat_t, flat_p, strict=True):
        p = np.asarray(p)
        if tuple(p.shape) != tuple(t.shape) or p.dtype != np.dtype(t.dtype):
            raise PerceptionFileError(
                f"{par_file}: {jax.tree_util.keystr(kp)} has shape {p.shape} {p.dtype}, "
                f"expected {tuple(t.shape)} {np.dtype(t.dtype)}"
            )
    return jax.tree.map(np.asarray, params)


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
    inv = np.where(ok, 1.0 / np.where(ok, depth, 1.0), 0.0).astype(np.float32)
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
    """Yields ``(start, count, rgb float32 (batch, H, W, 3))``, the last batch zero-padded."""
    n = len(sequence)
    for s in range(0, n, batch):
        k = min(batch, n - s)
        frames = [np.asarray(sequence.rgb(i), np.float32) for i in range(s, s + k)]
        arr = np.stack(frames)
        if k < batch:
            arr = np.concatenate([arr, np.zeros((batch - k, *arr.shape[1:]), np.float32)], 0)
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
