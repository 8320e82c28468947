"""Train the two-stack AlexNet as a classifier: the loss, the metrics, and a whole run.

``classification_fns(model)`` gives the pieces the loop needs for any model whose ``apply``
takes ``(frame, flow)`` and returns ``(logits, intermediates)``: softmax cross-entropy with
accuracy as the loss function, and the eval metrics. ``run(cfg, workdir)`` runs the
whole job on the built-in synthetic motion data (``introspect_jax.data.synthetic_motion``),
optionally starting the spatial stack from ImageNet weights on disk.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Iterator
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np
import optax

from introspect_jax import parallel
from introspect_jax.artifacts import ensure_writable_dir
from introspect_jax.configs import Config, check_preset
from introspect_jax.data import synthetic_motion
from introspect_jax.models.alexnet import TwoStackAlexNet, TwoStackConfig, two_stack_preset
from introspect_jax.models.weights import load_spatial_stack, with_pretrained_stacks
from introspect_jax.train.loop import LastEval, LoopConfig, train_loop
from introspect_jax.train.optim import OptimConfig, make_optimizer
from introspect_jax.train.state import TrainState
from introspect_jax.train.steps import make_eval_step


@dataclasses.dataclass(frozen=True)
class TwoStackTrainConfig(Config):
    """A two-stack classification run on the built-in motion data."""

    RANGES: ClassVar[dict[str, str]] = {"eval_batches": ">= 1"}

    model: TwoStackConfig = TwoStackConfig(num_classes=synthetic_motion.NUM_CLASSES)
    optim: OptimConfig = OptimConfig()
    loop: LoopConfig = LoopConfig()
    eval_batches: int = 4  # batches of held-out synthetic data per evaluation
    spatial_weights: str = ""  # optional ImageNet weight file for the spatial conv1-5
    spatial_weights_layout: str = "caffe"  # its layout: "caffe" or "torchvision"


Config = TwoStackTrainConfig


def preset(name: str) -> TwoStackTrainConfig:
    """``smoke`` (seconds), ``demo`` (a few minutes on a laptop CPU), ``paper`` (GPU)."""
    check_preset(name)
    model = two_stack_preset(name, num_classes=synthetic_motion.NUM_CLASSES)
    if name == "smoke":
        loop = LoopConfig(
            total_steps=6, batch_size=4, log_every=2, eval_every=3, checkpoint_every=3
        )
        optim = OptimConfig(learning_rate=0.01, schedule="constant")
        return TwoStackTrainConfig(model, optim, loop, eval_batches=1)
    if name == "demo":
        loop = LoopConfig(
            total_steps=150, batch_size=16, log_every=10, eval_every=50, checkpoint_every=50
        )
        optim = OptimConfig(
            name="adam",
            learning_rate=3e-4,
            weight_decay=0.0,
            schedule="cosine",
            warmup_steps=10,
            total_steps=150,
        )
        return TwoStackTrainConfig(model, optim, loop, eval_batches=4)
    loop = LoopConfig(
        total_steps=20_000, batch_size=256, log_every=50, eval_every=1000, checkpoint_every=1000
    )
    optim = OptimConfig(learning_rate=0.01, decay_every=8000)
    return TwoStackTrainConfig(model, optim, loop, eval_batches=20)


def classification_fns(model: TwoStackAlexNet):
    """``(loss_fn, metrics_fn)`` for softmax classification of ``batch["label"]``."""

    def forward(params, batch, key, train):
        rngs = {"dropout": key} if train else {}
        logits, _ = model.apply(
            {"params": params}, batch["frame"], batch["flow"], train=train, rngs=rngs
        )
        return logits

    def stats(logits, labels):
        loss = optax.softmax_cross_entropy_with_integer_labels(logits, labels).mean()
        acc = jnp.mean((jnp.argmax(logits, -1) == labels).astype(jnp.float32))
        return loss, acc

    def loss_fn(params, batch, key, *, train):
        loss, acc = stats(forward(params, batch, key, train), batch["label"])
        return loss, {"accuracy": acc}

    def metrics_fn(params, batch):
        loss, acc = stats(forward(params, batch, None, False), batch["label"])
        return {"loss": loss, "accuracy": acc}

    return loss_fn, metrics_fn


def make_init_fn(cfg: TwoStackTrainConfig):
    """``key -> params`` of the run's model, with the spatial stack from ImageNet if asked."""
    model = TwoStackAlexNet(cfg.model)
    s, L = cfg.model.image_size, cfg.model.flow_length
    pretrained = (
        load_spatial_stack(cfg.spatial_weights, cfg.spatial_weights_layout, cfg.model)
        if cfg.spatial_weights
        else None
    )

    def init_fn(key):
        frame = jnp.zeros((1, s, s, 3), jnp.float32)
        flow = jnp.zeros((1, s, s, 2 * L), jnp.float32)
        return with_pretrained_stacks(model.init(key, frame, flow)["params"], spatial=pretrained)

    return model, init_fn


def run(
    cfg: TwoStackTrainConfig, workdir: str | os.PathLike, *, progress: bool = True
) -> tuple[TrainState, dict[str, float]]:
    """Trains (or resumes) the two-stack classifier; returns the state and final eval metrics."""
    ensure_writable_dir(workdir)
    parallel.local_batch_size(cfg.loop.batch_size)
    model, init_fn = make_init_fn(cfg)
    loss_fn, metrics_fn = classification_fns(model)
    optimizer = make_optimizer(cfg.optim)
    s, L, bs = cfg.model.image_size, cfg.model.flow_length, cfg.loop.batch_size
    seed = cfg.loop.seed

    def batches(start: int) -> Iterator[dict]:
        rows = parallel.batch_rows(bs)  # this process's rows of each global batch
        step = start
        while True:
            batch = synthetic_motion.batch_for_step(seed, step, batch_size=bs, size=s, length=L)
            yield batch if len(rows) == bs else jax.tree.map(lambda x: x[rows], batch)
            step += 1

    eval_step = make_eval_step(metrics_fn)

    def evaluate(state: TrainState) -> dict[str, float]:
        # Held-out batches (another seed), made on the fly: the same ones at every evaluation.
        ms = [
            jax.device_get(
                eval_step(
                    state,
                    synthetic_motion.batch_for_step(
                        seed + 10_000, i, batch_size=bs, size=s, length=L
                    ),
                )
            )
            for i in range(cfg.eval_batches)
        ]
        return {k: float(np.mean([m[k] for m in ms])) for k in ms[0]}

    eval_fn = LastEval(evaluate)
    state = train_loop(
        workdir=workdir,
        loop=cfg.loop,
        init_fn=init_fn,
        loss_fn=loss_fn,
        optimizer=optimizer,
        batches=batches,
        eval_fn=eval_fn,
        config=cfg,
        progress=progress,
        desc="two-stack",
    )
    return state, eval_fn.final(state)
