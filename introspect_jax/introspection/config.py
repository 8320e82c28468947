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
FLOW_MEANS = ("keep", "subtract")
REGRESSOR_FITS = ("validation", "train")
NETWORKS = ("shared", "per_system")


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
        "failure_event": "[0, 1)",
        "calibration_folds": ">= 2",
        "bootstrap": ">= 0",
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
    # Horizontal flips of frame and flow stack in training. Off by default: the target is not
    # mirror-symmetric (the camera banks into turns, the sun and the trajectory set are not).
    flip: bool = False
    # The flow stack's mean displacement: "keep" (the global motion, the paper's rotation cue
    # of Fig. 7, reaches the network) or "subtract" (per channel, as in action pretraining).
    flow_mean: str = "keep"
    # "two_stage": softmax network, then hinge regressors on frozen fc8; "joint": one step.
    mode: str = "two_stage"
    # "shared": one network for every system (one softmax head and regressor per system, the
    # multi-task version); "per_system": one network per system (the paper's), trained in
    # <workdir>/networks/<system> with its own checkpoints and online introspector.
    networks: str = "shared"
    # Hinge regressor: C (scikit-learn's: it multiplies the hinge *sum* over the training
    # frames, so scale it as 1 / frames; C x frames ~ 1.5 worked best on the demo data,
    # measured against 1.0 and joint training), epsilon (of the failure score), and the
    # weight of its loss in joint mode.
    C: float = 0.003
    epsilon: float = 0.02
    hinge_weight: float = 1.0
    # Two-stage regressors: fitted on the validation frames' fc8 (out of the network's
    # training sample; "validation") or on the training frames' (the paper's order, in-sample
    # features; "train"). C is chosen among C_times_frames / (fitting frames) on validation
    # (out-of-fold gain on the task error, folds by sequence).
    regressor_fit: str = "validation"
    C_times_frames: tuple[float, ...] = (0.5, 1.5, 5.0)
    # The score is calibrated on validation sequences (isotonic, out-of-fold raw values by
    # calibration_folds sequence folds) to the probability of the failure event
    # "task failure 1 - y > failure_event", so threshold 0.5 reads "more likely than not".
    failure_event: float = 0.2
    calibration_folds: int = 3
    # Reporting: bootstrap resamples of the test sequences for the 95 % intervals, and the
    # rejection rates at which gains are reported besides the whole curve.
    bootstrap: int = 1000
    rejection_rates: tuple[float, ...] = (0.1, 0.2, 0.3)
    # Training seeds of the eval protocol: empty = one run with loop.seed; else one run per
    # seed (its network(s), regressors and calibration; loop.seed = the seed) in
    # <workdir>/seed_<k> over one data cache, and the figures are the mean over the seeds,
    # with intervals by a bootstrap over the test sequences of that mean
    # (runs.introspection.run_seeds).
    seeds: tuple[int, ...] = ()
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
        if self.flow_mean not in FLOW_MEANS:
            raise ValueError(f"flow_mean must be one of {FLOW_MEANS}, got {self.flow_mean!r}")
        if self.networks not in NETWORKS:
            raise ValueError(f"networks must be one of {NETWORKS}, got {self.networks!r}")
        if self.regressor_fit not in REGRESSOR_FITS:
            raise ValueError(
                f"regressor_fit must be one of {REGRESSOR_FITS}, got {self.regressor_fit!r}"
            )
        if not self.C_times_frames or min(self.C_times_frames) <= 0:
            raise ValueError(f"C_times_frames must be positive values, got {self.C_times_frames}")
        if any(not 0 < r < 1 for r in self.rejection_rates):
            raise ValueError(f"rejection_rates must lie in (0, 1), got {self.rejection_rates}")
        if len(set(self.seeds)) != len(self.seeds) or any(k < 0 for k in self.seeds):
            raise ValueError(f"seeds must be distinct values >= 0, got {self.seeds}")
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
