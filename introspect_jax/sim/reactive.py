"""The reactive arm of the flight experiment: Ross et al. (2013)'s image-only policy in the loop.

A :class:`ReactivePolicy` is what :func:`~introspect_jax.sim.flight.fly_flights` asks of the
``"reactive"`` condition at every frame: the lateral command of the ridge regressor
(:mod:`introspect_jax.planning.reactive`) on the features of the current camera frame and the
optical flow from the previous one, and whether the *expert* flies this frame instead (DAgger's
mixing, probability ``beta``; the expert is the planner on exact depth, whose command the
flight step computes and logs at every frame as the label, ``expert_command``). The flow is
OpenCV's DIS (``"ultrafast"`` preset) between the two frames' 8-bit grey images at the feature
size: a few milliseconds where our TV-L1 costs tens (benchmarks/flow.py); at a (re)start there
is no previous frame and the flow is zero.

The policy never reads the map nor any ground truth: with ``labelled=True`` the loop feeds the
planner exact depth for the expert's labels (DAgger's data flights, and the validation flights
whose labels choose the ridge penalty); the labels do not reach the command.

A policy (:func:`save_policy` / :func:`load_policy`) is the project's artifact pair in one
folder: ``policy.msgpack`` (the :class:`~introspect_jax.planning.reactive.RidgeModel` arrays)
and ``policy.json`` (the feature config, ``max_lateral``, and what the trainer records).
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from introspect_jax.artifacts import (
    ArtifactError,
    MissingArtifactError,
    load_artifact,
    save_artifact,
)
from introspect_jax.flow.classic import dis_flow, to_uint8_grey
from introspect_jax.image import resize_area
from introspect_jax.planning import reactive as R

POLICY_FILE, POLICY_META = "policy.msgpack", "policy.json"
_WRITER = "python experiments/dagger.py writes it"


_features_jit = jax.jit(R.features_batch, static_argnames=("cfg",))


class ReactivePolicy:
    """The image-only policy of one flight (module docstring).

    Args:
      model: the fitted :class:`~introspect_jax.planning.reactive.RidgeModel`; None: no policy
        yet (DAgger's round 0, ``beta`` 1: the expert flies every frame; the command is NaN).
      features: the :class:`~introspect_jax.planning.reactive.ReactiveFeatureConfig`.
      max_lateral: the command's bound, m/s.
      beta: the probability that the expert flies a frame (DAgger's mixing).
      seed: the mixing's random stream.
      labelled: the loop gives the planner exact depth, so that the flight step's
        ``expert_command`` is the expert's label of every visited state.
    """

    def __init__(self, model: R.RidgeModel | None, features: R.ReactiveFeatureConfig, *,
                 max_lateral: float = 1.5, beta: float = 0.0, seed: int = 0,
                 labelled: bool = False):  # fmt: skip
        if not 0.0 <= beta <= 1.0:
            raise ValueError(f"ReactivePolicy: beta must be in [0, 1], got {beta}")
        if model is None and beta < 1.0:
            raise ValueError("ReactivePolicy: without a model only the expert flies (beta=1)")
        if model is not None and model.w.shape[-1] != R.feature_dim(features):
            raise ValueError(
                f"ReactivePolicy: the model has {model.w.shape[-1]} weights, the features "
                f"{R.feature_dim(features)}"
            )
        self.model, self.features = model, features
        self.max_lateral, self.beta, self.labelled = float(max_lateral), float(beta), labelled
        self._rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x52]))
        self._prev: np.ndarray | None = None
        self.last_features: np.ndarray | None = None
        self.last_expert = False

    def reset(self) -> None:
        """A (re)start: no previous frame (the next flow is zero)."""
        self._prev = None

    def _grey(self, frame) -> np.ndarray:
        """The frame's 8-bit grey image at the feature size (the flow's and the features')."""
        g = np.asarray(resize_area(np.asarray(frame.grey, np.float32), self.features.size))
        return to_uint8_grey(g, "frame.grey")

    def command(self, frame) -> float:
        """The lateral command for ``frame`` (a :class:`~introspect_jax.sim.camera.Frame`),
        m/s, positive right (NaN without a model); keeps the frame's features in
        ``last_features`` (float32 (D,))."""
        g = self._grey(frame)
        if self._prev is None or "flow" not in self.features.groups:
            flow = np.zeros((*g.shape, 2), np.float32)
        else:
            flow = dis_flow(self._prev, g, preset="ultrafast")
        self._prev = g
        x = _features_jit((g[None] / np.float32(255.0)), flow[None], cfg=self.features)[0]
        self.last_features = np.asarray(x)
        if self.model is None:
            return float("nan")
        return float(R.lateral_command(self.model, x, self.max_lateral))

    def expert(self, t: int) -> bool:
        """Whether the expert flies frame ``t`` (one draw per frame, in order; kept in
        ``last_expert``)."""
        self.last_expert = bool(self._rng.random() < self.beta)
        return self.last_expert


def save_policy(folder, model: R.RidgeModel, features: R.ReactiveFeatureConfig, *,
                max_lateral: float, **meta) -> Path:  # fmt: skip
    """Writes ``policy.msgpack`` and ``policy.json`` into ``folder`` (the project's artifact
    pair, :func:`~introspect_jax.artifacts.save_artifact`); returns the weight file."""
    tree = {k: np.asarray(v, np.float32) for k, v in model._asdict().items()}
    info = {"features": features.to_dict(), "max_lateral": float(max_lateral), **meta}
    return save_artifact(folder, tree, info, params_file=POLICY_FILE, meta_file=POLICY_META)


def load_policy(folder, **kwargs) -> ReactivePolicy:
    """The :class:`ReactivePolicy` of a policy folder (``kwargs``: ``beta``, ``seed``,
    ``labelled``). Raises :class:`~introspect_jax.artifacts.ArtifactError` naming the file
    when it is missing, corrupt or does not fit its feature config."""
    tree, info, pfile = load_artifact(
        folder, params_file=POLICY_FILE, meta_file=POLICY_META, written_by=_WRITER
    )
    try:
        features = R.ReactiveFeatureConfig.from_dict(info["features"])
        max_lateral = float(info["max_lateral"])
    except (ValueError, KeyError, TypeError) as e:
        raise ArtifactError(
            f"{Path(pfile).parent / POLICY_META}: not a policy's settings ({e})"
        ) from e
    try:
        model = R.RidgeModel(*(np.asarray(tree[k], np.float32) for k in R.RidgeModel._fields))
    except (KeyError, TypeError, ValueError) as e:
        raise ArtifactError(f"{pfile}: not a reactive policy's weights ({e})") from e
    d = R.feature_dim(features)
    if model.w.shape != (d,) or model.mean.shape != (d,) or model.scale.shape != (d,):
        raise ArtifactError(f"{pfile}: weights of shape {model.w.shape}, its features need ({d},)")
    if not all(np.isfinite(a).all() for a in model):
        raise ArtifactError(f"{pfile}: non-finite weights")
    model = R.RidgeModel(*(jnp.asarray(a) for a in model))
    return ReactivePolicy(model, features, max_lateral=max_lateral, **kwargs)


def policy_id(folder) -> str:
    """The sha1 of a policy folder's weight file (the policy's identity in flight records)."""
    f = Path(folder) / POLICY_FILE
    if not f.is_file():
        raise MissingArtifactError(f"{f} does not exist ({_WRITER})")
    return hashlib.sha1(f.read_bytes()).hexdigest()
