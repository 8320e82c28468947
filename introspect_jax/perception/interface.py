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
"""

from __future__ import annotations

from typing import Any, NamedTuple, Protocol, runtime_checkable

import numpy as np

from introspect_jax.artifacts import ArtifactError
from introspect_jax.data.sequence import Sequence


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


class PerceptionFileError(ArtifactError):
    """A parameter or config file is missing, unreadable or does not match the estimator."""
