"""Perception systems behind one interface: per-frame inverse depth with a variance.

``vo`` (the direct monocular VO), ``depth_cnn`` (a learned encoder-decoder depth CNN) and
``patch_regression`` (random-Fourier-feature ridge regression on local patch features) -- the
three depth estimators of the paper's system-agnostic experiment (§V-B, Fig. 5). Build one with
:func:`make_perception`; the learned ones are ``fit`` on training sequences (stereo depth as
supervision) and ``save``/``load`` their parameters.

Modules: ``interface`` (the protocol and its output), ``vo`` (the VO adapter), ``learned`` (the
learned estimators' base: training frames, batched inference), ``files`` (parameter files),
``registry`` (systems by name), ``depth_cnn`` and ``patch_regression``.
"""

from introspect_jax.perception.depth_cnn import DepthCNNConfig, DepthCNNPerception
from introspect_jax.perception.interface import (
    FitInfo,
    NotFittedError,
    Perception,
    PerceptionFileError,
    PerceptionOutput,
)
from introspect_jax.perception.patch_regression import (
    PatchRegressionConfig,
    PatchRegressionPerception,
)
from introspect_jax.perception.registry import PERCEPTIONS, load_perception, make_perception
from introspect_jax.perception.vo import VOPerception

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
