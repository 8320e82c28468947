"""Optimisers and learning-rate schedules from a config (optax)."""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import jax
import optax

from introspect_jax.configs import Config


@dataclasses.dataclass(frozen=True)
class OptimConfig(Config):
    """Optimiser and schedule."""

    RANGES: ClassVar[dict[str, str]] = {
        "learning_rate": "> 0",
        "momentum": "[0, 1)",
        "weight_decay": ">= 0",
        "warmup_steps": ">= 0",
        "decay_every": ">= 1",
        "decay_factor": "(0, 1]",
        "total_steps": ">= 1",
        "grad_clip_norm": ">= 0",
    }

    name: str = "sgd"  # "sgd" (with momentum), "adam" or "adamw"
    learning_rate: float = 0.01  # peak learning rate
    momentum: float = 0.9  # SGD momentum (0 = plain SGD)
    nesterov: bool = False  # Nesterov momentum for SGD
    weight_decay: float = 5e-4  # L2 decay on kernels (not biases); decoupled for adamw
    schedule: str = "step"  # "constant", "step" or "cosine"
    warmup_steps: int = 0  # linear warm-up from 0 to learning_rate
    decay_every: int = 10_000  # step schedule: multiply by decay_factor every this many steps
    decay_factor: float = 0.1  # step schedule factor
    total_steps: int = 100_000  # cosine schedule length (warm-up included)
    grad_clip_norm: float = 0.0  # clip the global gradient norm to this (0 = off)


def make_schedule(cfg: OptimConfig) -> optax.Schedule:
    """The learning-rate schedule of ``cfg`` as a function of the step."""
    lr = cfg.learning_rate
    if cfg.schedule == "constant":
        main = optax.constant_schedule(lr)
    elif cfg.schedule == "step":
        if cfg.decay_every <= 0:
            raise ValueError(f"optim.decay_every must be positive, got {cfg.decay_every}")
        main = optax.exponential_decay(
            lr, transition_steps=cfg.decay_every, decay_rate=cfg.decay_factor, staircase=True
        )
    elif cfg.schedule == "cosine":
        main = optax.cosine_decay_schedule(lr, max(1, cfg.total_steps - cfg.warmup_steps))
    else:
        raise ValueError(f"unknown schedule {cfg.schedule!r}; use constant, step or cosine")
    if cfg.warmup_steps > 0:
        warm = optax.linear_schedule(0.0, lr, cfg.warmup_steps)
        return optax.join_schedules([warm, main], [cfg.warmup_steps])
    return main


def _kernel_mask(params):
    """True for weight matrices / conv kernels (ndim > 1), False for biases."""
    return jax.tree_util.tree_map(lambda p: p.ndim > 1, params)


def make_optimizer(cfg: OptimConfig) -> optax.GradientTransformation:
    """SGD with momentum and L2 weight decay, Adam, or AdamW, with ``cfg``'s schedule."""
    sched = make_schedule(cfg)
    parts = []
    if cfg.grad_clip_norm > 0:
        parts.append(optax.clip_by_global_norm(cfg.grad_clip_norm))
    if cfg.name == "sgd":
        if cfg.weight_decay:
            parts.append(optax.add_decayed_weights(cfg.weight_decay, mask=_kernel_mask))
        parts.append(optax.sgd(sched, momentum=cfg.momentum or None, nesterov=cfg.nesterov))
    elif cfg.name == "adam":
        if cfg.weight_decay:
            parts.append(optax.add_decayed_weights(cfg.weight_decay, mask=_kernel_mask))
        parts.append(optax.adam(sched))
    elif cfg.name == "adamw":
        parts.append(optax.adamw(sched, weight_decay=cfg.weight_decay, mask=_kernel_mask))
    else:
        raise ValueError(f"unknown optimizer {cfg.name!r}; use sgd, adam or adamw")
    return optax.chain(*parts)
