"""The configuration of an introspection model and its training run (paper §III).

It lives here, below the run module, because the online introspector reads it back from the
run's ``introspector.json`` (:mod:`introspect_jax.introspection.online`).
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

from introspect_jax.configs import Config
from introspect_jax.introspection.dataset import IntrospectionDataConfig
from introspect_jax.models.alexnet import TwoStackConfig
from introspect_jax.train.loop import LoopConfig
from introspect_jax.train.optim import OptimConfig
from introspect_jax.world.dataset import DatasetConfig

MODES = ("two_stage", "joint")


@dataclasses.dataclass(frozen=True)
class IntrospectionConfig(Config):
    """A whole introspection run. ``model.num_classes`` is set to systems x bins."""

    RANGES: ClassVar[dict[str, str]] = {
        "failure_classes": ">= 2",
        "C": "> 0",
        "epsilon": ">= 0",
        "hinge_weight": ">= 0",
        "threshold": "[0, 1]",
        "efr_points": ">= 2",
        "workers": ">= 0",
        "prefetch": ">= 0",
        "eval_batch": ">= 1",
    }

    data: IntrospectionDataConfig = IntrospectionDataConfig()
    model: TwoStackConfig = TwoStackConfig()
    optim: OptimConfig = OptimConfig()
    loop: LoopConfig = LoopConfig()
    # The built-in forest dataset (used when no sequences are given).
    forest: DatasetConfig = DatasetConfig()
    # Failure classes of the softmax (see introspection.model): K classes per system, with
    # edges on f = 1 - y per system; empty = the training frames' quantiles (set at the start).
    failure_classes: int = 3
    bin_edges: tuple[tuple[float, ...], ...] = ()
    # Horizontal flips of frame and flow stack in training (a mirrored forest is as hard).
    flip: bool = True
    # "two_stage": softmax network, then hinge regressors on frozen fc8; "joint": one step.
    mode: str = "two_stage"
    # Hinge regressor: C (scikit-learn's: it multiplies the hinge *sum* over the training
    # frames, so scale it as 1 / frames; C x frames ~ 1.5 worked best on the demo data,
    # measured against 1.0 and joint training), epsilon (of the failure score), and the
    # weight of its loss in joint mode.
    C: float = 0.003
    epsilon: float = 0.02
    hinge_weight: float = 1.0
    # Alert threshold on the score (the paper's 0.5).
    threshold: float = 0.5
    # Normalisation of the frame for the spatial stack ("unit", "caffe", "torchvision"); set
    # from the ImageNet weights' layout when they are given.
    normalisation: str = "unit"
    # EFR curve points.
    efr_points: int = 101
    # Host loading: grain workers and batches they prefetch; frames per evaluation batch.
    workers: int = 2
    prefetch: int = 2
    eval_batch: int = 32

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self.mode!r}")
        if self.failure_classes < 2:
            raise ValueError("failure_classes must be >= 2")
        for e in self.bin_edges:
            if len(e) != self.failure_classes - 1 or list(e) != sorted(e):
                raise ValueError(
                    f"bin_edges: each system needs {self.failure_classes - 1} increasing edges, "
                    f"got {self.bin_edges}"
                )

    @property
    def num_bins(self) -> int:
        return self.failure_classes
