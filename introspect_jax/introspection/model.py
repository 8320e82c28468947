"""The introspection model: two-stack AlexNet -> fc8 -> (failure classes, hinge regressors).

One :class:`~introspect_jax.models.alexnet.TwoStackAlexNet` serves every perception system
of a run: its softmax head has ``num_bins`` failure classes **per system** (one dense layer
with ``systems x bins`` outputs, the same as a head per system), and each system has its own
linear hinge regressor on the shared fc8 features. Trained for one system it is the paper's
model; trained for three it is the multi-task version of it (one network, three scores).

Failure classes (the "documented binning of y"): with f = 1 - y the fraction of library
trajectories the perception labels wrongly, and per system increasing edges e_1 < ... <
e_{K-1}, class k holds ``e_k <= f < e_{k+1}`` (class 0: ``f < e_1``, the last: ``f >= e_{K-1}``).
By default (``IntrospectionConfig.bin_edges`` empty) the edges are the training frames'
quantiles of f per system (K = 3: terciles), so the classes are balanced whatever the system's
failure level: "better than usual", "usual", "worse than usual" for that perception.

Inputs (:func:`prepare_inputs`): the uint8 frame becomes float with the normalisation of the
spatial weights (``"caffe"``: BGR x 255 minus the ImageNet mean; ``"torchvision"``: RGB minus
mean over std; ``"unit"``: RGB - 0.5 when training from scratch); the uint8 flow stack is
dequantised (bound 20 px) and its vectors scaled to the S x S image; its mean displacement is
kept (``flow_mean="keep"``, the default: the global motion carries the camera's rotation, the
paper's Fig. 7 cue) or each channel's mean subtracted (``"subtract"``, as in the temporal
stack's action pretraining).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax

from introspect_jax.flow.codec import DEFAULT_BOUND, from_levels
from introspect_jax.flow.stacking import subtract_mean_displacement
from introspect_jax.models import regressor as hinge
from introspect_jax.models.alexnet import TwoStackAlexNet

_CAFFE_MEAN_BGR = np.array([104.0, 117.0, 123.0], np.float32)
_TORCH_MEAN = np.array([0.485, 0.456, 0.406], np.float32)
_TORCH_STD = np.array([0.229, 0.224, 0.225], np.float32)
NORMALISATIONS = ("unit", "caffe", "torchvision")


def failure_bins(failure: jax.Array, edges) -> jax.Array:
    """int32 class of each failure value: the number of edges <= f.

    Args:
      failure: float (..., S) with per-system edges (S, K-1), or any shape with edges (K-1,).
    """
    f = jnp.asarray(failure, jnp.float32)[..., None]
    e = jnp.asarray(edges, jnp.float32)
    e = e.reshape((1,) * (f.ndim - e.ndim) + e.shape)
    return jnp.sum(f >= e, axis=-1).astype(jnp.int32)


def quantile_edges(failure: np.ndarray, num_classes: int) -> np.ndarray:
    """Per-system class edges (S, K-1): the quantiles k/K of the training failures (N, S),
    made strictly increasing (ties, e.g. many frames with f = 0, are split by 1e-6)."""
    q = np.quantile(
        np.asarray(failure, np.float64), np.arange(1, num_classes) / num_classes, axis=0
    ).T
    q = q + 1e-6 * np.arange(num_classes - 1)
    return np.maximum.accumulate(q, axis=-1)


def prepare_inputs(
    frame: jax.Array,
    flow: jax.Array,
    flow_scale: tuple[float, float],
    normalisation: str = "unit",
    bound: float = DEFAULT_BOUND,
    flow_mean: str = "keep",
) -> tuple[jax.Array, jax.Array]:
    """uint8 frames (N, S, S, 3) and flow stacks (N, S, S, 2L) -> the network's float inputs
    (``flow_mean``: ``"keep"`` or ``"subtract"`` each channel's mean displacement)."""
    x = jnp.asarray(frame, jnp.float32) / 255.0
    per_channel = lambda v: jnp.asarray(v).reshape((1,) * (x.ndim - 1) + (-1,))
    if normalisation == "caffe":
        x = x[..., ::-1] * 255.0 - per_channel(_CAFFE_MEAN_BGR)
    elif normalisation == "torchvision":
        x = (x - per_channel(_TORCH_MEAN)) / per_channel(_TORCH_STD)
    elif normalisation == "unit":
        x = x - 0.5
    else:
        raise ValueError(f"normalisation must be one of {NORMALISATIONS}, got {normalisation!r}")
    f = from_levels(jnp.asarray(flow), bound)
    scale = jnp.tile(jnp.asarray(flow_scale, jnp.float32), f.shape[-1] // 2)
    f = f * scale.reshape((1,) * (f.ndim - 1) + (-1,))
    if flow_mean == "subtract":
        return x, subtract_mean_displacement(f)
    if flow_mean != "keep":
        raise ValueError(f"flow_mean must be 'keep' or 'subtract', got {flow_mean!r}")
    return x, f


def init_regressors(systems: Sequence[str], dim: int) -> dict[str, dict[str, jax.Array]]:
    """Zero hinge regressors ``{system: {"w": (d,), "b": ()}}`` for joint training."""
    return {
        s: {"w": jnp.zeros((dim,), jnp.float32), "b": jnp.zeros((), jnp.float32)} for s in systems
    }


def make_forward(
    model: TwoStackAlexNet,
    num_systems: int,
    num_bins: int,
    flow_scale,
    normalisation,
    bound: float = DEFAULT_BOUND,
    flow_mean: str = "keep",
):
    """``forward(net_params, batch, key, train) -> (logits (N, systems, bins), fc8 (N, d))``;
    ``bound`` is the flow store's quantisation bound (``IntrospectionDataConfig.extract.bound``),
    ``flow_mean`` as in :func:`prepare_inputs` (``IntrospectionConfig.flow_mean``)."""

    def forward(net_params, batch, key, train):
        x, f = prepare_inputs(
            batch["frame"], batch["flow"], flow_scale, normalisation, bound, flow_mean
        )
        rngs = {"dropout": key} if train else {}
        logits, inter = model.apply({"params": net_params}, x, f, train=train, rngs=rngs)
        return logits.reshape((-1, num_systems, num_bins)), inter["fc8"]

    return forward


def make_loss_fn(
    forward,
    systems: Sequence[str],
    edges,
    *,
    joint: bool,
    C: float,
    epsilon: float,
    hinge_weight: float,
):
    """The introspection loss for :func:`~introspect_jax.train.steps.make_train_step`.

    ``params`` is ``{"net": ..., "regressors": {system: {"w", "b"}}}`` (regressors only when
    ``joint``); ``edges`` (S, K-1) the classes' edges. The loss is the mean over systems of the softmax cross-entropy on the failure
    classes, plus, when ``joint``, ``hinge_weight`` x the mean hinge (epsilon-insensitive)
    loss of each system's regressor on fc8 (gradients flow into the network through fc8).
    """
    systems = tuple(systems)

    def loss_fn(params, batch, key, *, train):
        logits, fc8 = forward(params["net"], batch, key, train)
        f = batch["failure"]  # (N, systems)
        bins = failure_bins(f, edges)
        ce = optax.softmax_cross_entropy_with_integer_labels(logits, bins)  # (N, systems)
        acc = (jnp.argmax(logits, -1) == bins).astype(jnp.float32)
        loss = ce.mean()
        metrics = {"accuracy": acc.mean(), "softmax_loss": loss}
        for k, s in enumerate(systems):
            metrics[f"{s}/accuracy"] = acc[:, k].mean()
        if joint:
            hl = []
            for k, s in enumerate(systems):
                h = hinge.hinge_loss(params["regressors"][s], fc8, f[:, k], C=C, epsilon=epsilon)
                metrics[f"{s}/hinge"] = h
                hl.append(h)
            loss = loss + hinge_weight * jnp.mean(jnp.stack(hl))
        return loss, metrics

    return loss_fn


def softmax_failure(logits: jax.Array, edges) -> jax.Array:
    """Expected failure (N, S) under the softmax over classes (N, S, K), each class at the
    centre of its interval (edges (S, K-1); the outer ends at 0 and 1)."""
    e = np.asarray(edges, np.float64)
    e = np.concatenate([np.zeros((len(e), 1)), e, np.ones((len(e), 1))], axis=1)
    centres = jnp.asarray((e[:, :-1] + e[:, 1:]) / 2, jnp.float32)  # (S, K)
    return jnp.sum(jax.nn.softmax(logits, -1) * centres[None], axis=-1)


def scores(regressors: Mapping[str, Any], fc8: jax.Array, systems: Sequence[str]) -> jax.Array:
    """float32 (N, systems) failure scores in [0, 1] of each system's regressor on fc8."""
    return jnp.stack([hinge.predict(regressors[s], fc8) for s in systems], axis=-1)
