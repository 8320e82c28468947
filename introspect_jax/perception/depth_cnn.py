"""Perception system 2: a learned monocular depth CNN with a per-pixel variance.

The network (:class:`introspect_jax.models.depth_cnn.DepthNet`) is an encoder-decoder with skip
connections (4 levels, 8-16-32-64 channels, FPN-style "add" decoder, image row as an extra input
channel) predicting inverse depth and its log variance per pixel. It works at an internal
resolution (``internal_size``, 80x60 by default): frames are resized on the device (bilinear,
antialiased), the outputs are upsampled bilinearly to the sequence's size, so one trained net
serves any image size of the same field of view.

Supervision: each training frame's **stereo depth** (``sequence.stereo_depth``, SGBM -- what a
real robot has, and the paper's ground truth); a sequence whose ``stereo_depth`` is None
falls back to its exact depth ``sequence.depth`` (``supervision="exact"`` uses exact depth
throughout). The target is the area average of 1/depth over the valid pixels of each
internal-resolution pixel, valid when at least ``min_valid_fraction`` of its area has a depth in
[min_depth, max_depth]; other pixels (sky, SGBM holes, the stereo border) carry no loss. Note
that the variance therefore learns how far *SGBM* scatters around the prediction; SGBM's own
bias (it reads far trees too near at 160x120) is invisible to it.

Loss: the heteroscedastic Gaussian NLL of the target inverse depth, beta-weighted (beta-NLL,
``beta=0.5``), or the Laplace NLL (``likelihood="laplace"``); see the model module.

Training: AdamW (warm-up + cosine), ``steps`` steps of ``batch_size`` frames drawn with
replacement from the whole training set held on the device, random horizontal flips and a
global gain (exposure) jitter; one jitted, donated train step
(:func:`introspect_jax.train.steps.make_train_step`), compiled once. Keys are RBG keys (XLA's
RngBitGenerator), whose initialisers XLA:CPU compiles ~6x faster than threefry's.

Output: ``idepth`` = the predicted mean, ``idepth_var`` = the predicted variance exp(log_var),
both upsampled to (H, W); valid where the predicted depth 1/idepth lies in
[min_depth, max_depth] (0.3-50 m by default), 0 elsewhere. Inference is batched
(``infer_batch`` frames, the last batch padded) and jitted.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from typing import ClassVar

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm.auto import tqdm

from introspect_jax.configs import Config
from introspect_jax.data.sequence import Sequence
from introspect_jax.models.depth_cnn import (
    DepthNet,
    make_loss_fn,
    make_optimizer,
    predict,
)
from introspect_jax.perception.interface import FitInfo
from introspect_jax.perception.learned import (
    LearnedPerception,
    gather_training_frames,
    mask_output,
    resize_images,
    upsample_maps,
)
from introspect_jax.train.state import TrainState
from introspect_jax.train.steps import make_train_step


def init_state(
    model: nn.Module, key: jax.Array, input_shape: tuple[int, ...], tx: optax.GradientTransformation
) -> TrainState:
    """Initialises the parameters for inputs of ``input_shape`` (N, h, w, 3) and the optimiser."""
    params = jax.jit(model.init)(key, jnp.zeros(input_shape, jnp.float32))["params"]
    return TrainState.create(params, tx)


@dataclasses.dataclass(frozen=True)
class DepthCNNConfig(Config):
    """Settings of :class:`DepthCNNPerception` (CPU-sized default: ~40 s fit on 300 frames)."""

    RANGES: ClassVar[dict[str, str]] = {
        "internal_size": ">= 8",
        "features": ">= 1",
        "init_idepth": "> 0",
        "steps": ">= 1",
        "batch_size": ">= 1",
        "learning_rate": "> 0",
        "weight_decay": ">= 0",
        "beta": "[0, 1]",
        "min_depth": "> 0",
        "max_depth": "> 0",
        "min_valid_fraction": "[0, 1]",
        "infer_batch": ">= 1",
    }

    internal_size: tuple[int, int] = (80, 60)  # (width, height) the net works at, pixels
    features: tuple[int, ...] = (8, 16, 32, 64)  # channels of the stem and each stride-2 level
    decoder: str = "add"  # "add": 1x1 projection, upsample, add the skip; "concat": U-Net concat
    coord_channel: bool = True  # the normalised image row as a 4th input channel
    init_idepth: float = 0.2  # 1/m, what the untrained net predicts
    init_log_var: float = -6.0  # log(1/m^2), the untrained net's log variance
    supervision: str = "stereo"  # "stereo" (exact depth where a sequence has none) or "exact"
    steps: int = 300  # optimiser steps
    batch_size: int = 16  # frames per step
    learning_rate: float = 3e-3  # peak AdamW learning rate
    weight_decay: float = 1e-4  # AdamW decoupled weight decay
    likelihood: str = "gaussian"  # "gaussian" or "laplace" NLL of the target inverse depth
    beta: float = 0.5  # beta-NLL exponent (0 = the plain NLL)
    augment: bool = True  # horizontal flips + global gain jitter
    min_depth: float = 0.3  # metres; valid range of targets and of predictions
    max_depth: float = 50.0  # metres
    min_valid_fraction: float = 0.5  # of an internal pixel's area, for a valid target
    infer_batch: int = 8  # frames per jitted inference call
    seed: int = 0  # initialisation and minibatch draws

    def __post_init__(self):
        # Sequences given as lists (JSON, keyword calls) become tuples: hashable, comparable.
        object.__setattr__(self, "internal_size", tuple(int(v) for v in self.internal_size))
        object.__setattr__(self, "features", tuple(int(v) for v in self.features))
        if self.supervision not in ("stereo", "exact"):
            raise ValueError(
                f"DepthCNNConfig.supervision must be 'stereo' or 'exact', got {self.supervision!r}"
            )
        if len(self.features) < 2:
            raise ValueError("DepthCNNConfig.features needs at least 2 levels")
        if not 0 < self.min_depth < self.max_depth:
            raise ValueError("DepthCNNConfig: need 0 < min_depth < max_depth")


_resize = jax.jit(resize_images, static_argnums=1)


def build_model(cfg: DepthCNNConfig) -> DepthNet:
    """The :class:`DepthNet` of a config."""
    return DepthNet(
        features=tuple(cfg.features),
        coord_channel=cfg.coord_channel,
        decoder=cfg.decoder,
        init_idepth=cfg.init_idepth,
        init_log_var=cfg.init_log_var,
    )


@functools.partial(jax.jit, static_argnames=("cfg", "size"))
def infer(params, rgb: jax.Array, *, cfg: DepthCNNConfig, size: tuple[int, int]):
    """Masked inverse depth and variance of a batch of frames.

    Args:
      params: the net's parameters.
      rgb: float32 (B, H, W, 3) in [0, 1], any size (resized to ``cfg.internal_size``).
      cfg: :class:`DepthCNNConfig` (static).
      size: output (width, height).

    Returns:
      ``(idepth float32 (B, height, width) 1/m, var float32 (B, height, width) 1/m^2)``, 0
      outside [min_depth, max_depth].
    """
    mean, var = predict(build_model(cfg), params, resize_images(rgb, cfg.internal_size))
    mean, var = upsample_maps(mean, size), upsample_maps(var, size)
    return mask_output(mean, var, min_depth=cfg.min_depth, max_depth=cfg.max_depth)


class DepthCNNPerception(LearnedPerception):
    """The depth CNN as a :class:`~introspect_jax.perception.interface.Perception`.

    ``fit(train_sequences)`` (or ``load(path)``) first, then ``run(sequence)``.
    """

    name = "depth_cnn"
    infer = staticmethod(infer)

    def __init__(self, config: DepthCNNConfig | None = None):
        super().__init__(config if config is not None else DepthCNNConfig())
        self.model = build_model(self.config)

    def _abstract_params(self):
        w, h = self.config.internal_size
        x = jax.ShapeDtypeStruct((1, h, w, 3), jnp.float32)
        init = lambda k, x: self.model.init(k, x)["params"]  # noqa: E731
        return jax.eval_shape(init, jax.random.key(0, impl="rbg"), x)

    def fit(self, train_sequences, *, progress: bool = True, log_every: int = 50) -> FitInfo:
        """Trains the net on every frame of ``train_sequences`` (one image size).

        Args:
          train_sequences: a :class:`Sequence` or an iterable of them.
          progress: tqdm bar over the steps.
          log_every: the loss is fetched (and checked finite) every this many steps.

        Returns:
          :class:`FitInfo` with ``metrics["loss"]``, ``["mae"]`` float32 (steps,) per-step
          training loss and minibatch MAE (1/m), ``["sources"]`` frame count per supervision.
        """
        cfg = self.config
        t0 = time.perf_counter()
        if isinstance(train_sequences, Sequence):
            train_sequences = [train_sequences]
        rgb, target, valid, sources = gather_training_frames(
            train_sequences,
            target_size=cfg.internal_size,
            supervision=cfg.supervision,
            min_depth=cfg.min_depth,
            max_depth=cfg.max_depth,
            min_valid_fraction=cfg.min_valid_fraction,
        )
        rgb_d = jnp.concatenate(
            [
                _resize(jnp.asarray(rgb[s : s + 64]), cfg.internal_size)
                for s in range(0, len(rgb), 64)
            ]
        )
        data = (rgb_d, jnp.asarray(target), jnp.asarray(valid))
        tx = make_optimizer(
            learning_rate=cfg.learning_rate, steps=cfg.steps, weight_decay=cfg.weight_decay
        )
        # RBG keys (XLA's RngBitGenerator): XLA:CPU compiles threefry initialisers ~6x slower.
        key = jax.random.key(cfg.seed, impl="rbg")
        k_init, k_train = jax.random.split(key)
        w, h = cfg.internal_size
        state = init_state(self.model, k_init, (1, h, w, 3), tx)
        loss_fn = make_loss_fn(
            self.model,
            batch_size=cfg.batch_size,
            beta=cfg.beta,
            augment=cfg.augment,
            likelihood=cfg.likelihood,
        )
        step_fn = make_train_step(loss_fn, tx)
        losses, maes = [], []
        it = range(cfg.steps)
        if progress:
            it = tqdm(it, desc="depth_cnn fit", leave=False)
        for i in it:
            state, m = step_fn(state, data, k_train)
            losses.append(m["loss"])
            maes.append(m["mae"])
            if (i + 1) % log_every == 0 or i + 1 == cfg.steps:
                loss = float(m["loss"])
                if not np.isfinite(loss) or not bool(m["finite"]):
                    raise FloatingPointError(f"depth_cnn fit: non-finite loss at step {i + 1}")
                if progress:
                    it.set_postfix(loss=f"{loss:.3f}", mae=f"{float(m['mae']):.4f}")
        self._set_params(jax.device_get(state.params))
        return FitInfo(
            seconds=time.perf_counter() - t0,
            num_frames=len(rgb),
            num_pixels=int(valid.sum()),
            metrics={
                "loss": np.asarray(jax.device_get(losses), np.float32),
                "mae": np.asarray(jax.device_get(maes), np.float32),
                "sources": sources,
                "compiles": step_fn._cache_size(),
            },
        )


__all__ = ["DepthCNNConfig", "DepthCNNPerception"]
