"""Perception systems behind one interface: per-frame inverse depth with a variance.

``vo`` (the direct monocular VO), ``depth_cnn`` (a learned encoder-decoder depth CNN) and
``patch_regression`` (random-Fourier-feature ridge regression on local patch features) -- the
three depth estimators of the paper's system-agnostic experiment (§V-B, Fig. 5). Build one with
:func:`make_perception`; the learned ones are ``fit`` on training sequences (stereo depth as
supervision) and ``save``/``load`` their parameters.
"""

from introspect_jax.perception.base import (
    PERCEPTIONS,
    FitInfo,
    NotFittedError,
    Perception,
    PerceptionFileError,
    PerceptionOutput,
    VOPerception,
    load_perception,
    make_perception,
)
from introspect_jax.perception.depth_cnn import DepthCNNConfig, DepthCNNPerception
from introspect_jax.perception.patch_regression import (
    PatchRegressionConfig,
    PatchRegressionPerception,
)

__all__ = [
    "PERCEPTIONS",
    "DepthCNNConfig",
    "DepthCNNPerception",
    "FitInfo",
    "NotFittedError",
    "PatchRegressionConfig",
    "PatchRegressionPerception",
    "Perception",
    "PerceptionFileError",
    "PerceptionOutput",
    "VOPerception",
    "load_perception",
    "make_perception",
]
