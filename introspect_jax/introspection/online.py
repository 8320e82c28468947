"""The online introspector: a failure score for every new camera frame, for a robot's loop.

``Introspector.load(run_dir)`` reads a run's ``introspector.msgpack`` / ``.json`` (written by
``train_introspection.py``). ``update(rgb)`` takes the newest frame and, in **one jitted call**,
computes the TV-L1 flow from the previous frame (at the run's ``flow_size``), pushes it into the
last-L flow buffer, builds the flow stack and the frame input exactly as in training, runs the
two-stack network and every system's hinge regressor, and returns the scores; ``alert`` is
``score > threshold`` (default 0.5, the paper's) for the chosen system.

Matching training: flows are quantised to the flow store's grey levels (uint8, +-20 px) before
they are stacked, and the first frames repeat the first flow (as the dataset's stacks do);
the frame is resized to S x S and rounded to 8-bit levels. Resizing uses
``jax.image.resize`` (linear, antialiased) where the training data used OpenCV's area filter;
the difference is a fraction of a grey level (tested). Before the first flow (frame 0) the
score is computed on a zero flow stack.

The state (previous grey frame, flow buffer, frame count) is a pytree kept by the object;
:meth:`Introspector.step_fn` exposes the pure jitted ``(state, rgb) -> (state, scores)`` for
use inside one's own loop.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from introspect_jax.flow.codec import DEFAULT_BOUND
from introspect_jax.flow.tv_l1 import tvl1
from introspect_jax.introspection import model as IM
from introspect_jax.models import regressor as hinge
from introspect_jax.models.alexnet import TwoStackAlexNet


class IntrospectorState(NamedTuple):
    """prev: float32 (h, w) grey at flow size; flows: float32 (L, h, w, 2) oldest first;
    count: int32 frames seen."""

    prev: jax.Array
    flows: jax.Array
    count: jax.Array


def _quantised(flow: jax.Array, bound: float) -> jax.Array:
    """The flow store's uint8 level of each component, as float (0..255)."""
    q = (jnp.clip(flow, -bound, bound) + bound) * (255.0 / (2.0 * bound))
    return jnp.clip(jnp.round(q), 0.0, 255.0)


class Introspector:
    """Streaming failure scores from a trained run (see the module docstring).

    Args:
      net_params: the two-stack network's parameters.
      regressors: ``{system: regressor}``.
      config: the run's :class:`~introspect_jax.introspection.train.IntrospectionConfig`.
      system: the system whose score raises ``alert`` (default: the run's first).
      threshold: alert threshold (default: the run's, 0.5).
    """

    def __init__(self, net_params, regressors, config, *, system=None, threshold=None):
        self.config = config
        self.systems = tuple(config.data.systems)
        self.system = system or self.systems[0]
        if self.system not in self.systems:
            raise ValueError(f"system {self.system!r} not in this run's {self.systems}")
        self.threshold = config.threshold if threshold is None else float(threshold)
        self.params = {"net": net_params, "regressors": dict(regressors)}
        model = TwoStackAlexNet(config.model)
        self._forward = IM.make_forward(
            model, len(self.systems), config.num_bins, config.data.flow_scale, config.normalisation
        )
        self._step = jax.jit(self._pure_step)
        self.state: IntrospectorState | None = None
        self.last_scores: np.ndarray | None = None

    @classmethod
    def load(cls, run_dir: str | os.PathLike, **kwargs) -> Introspector:
        """Loads ``introspector.msgpack`` / ``introspector.json`` from a run folder."""
        from flax import serialization

        from introspect_jax.introspection.train import (
            INTROSPECTOR_FILE,
            INTROSPECTOR_META,
            IntrospectionConfig,
        )

        run = Path(run_dir)
        pfile, mfile = run / INTROSPECTOR_FILE, run / INTROSPECTOR_META
        for f in (pfile, mfile):
            if not f.is_file():
                raise FileNotFoundError(f"{f} does not exist: train with train_introspection.py")
        try:
            cfg = IntrospectionConfig.from_json(mfile.read_text())
            blob = serialization.msgpack_restore(pfile.read_bytes())
        except Exception as e:  # noqa: BLE001 - any decoding error, named
            raise ValueError(f"introspector files in {run} are unreadable: {e}") from e
        regs = {s: hinge.from_state(v) for s, v in blob["regressors"].items()}
        missing = [s for s in cfg.data.systems if s not in regs]
        if missing:
            raise ValueError(f"{pfile}: no regressor for {missing}")
        return cls(blob["net"], regs, cfg, **kwargs)

    # -- the pure step ------------------------------------------------------------------------

    def initial_state(self) -> IntrospectorState:
        w, h = self.config.data.flow_size
        L = self.config.model.flow_length
        return IntrospectorState(
            jnp.zeros((h, w), jnp.float32),
            jnp.zeros((L, h, w, 2), jnp.float32),
            jnp.zeros((), jnp.int32),
        )

    def _pure_step(self, params, state: IntrospectorState, rgb: jax.Array):
        cfg = self.config
        w, h = cfg.data.flow_size
        S = cfg.model.image_size
        rgb = jnp.asarray(rgb, jnp.float32)
        grey_full = rgb @ jnp.asarray([0.299, 0.587, 0.114], jnp.float32)
        grey = jax.image.resize(grey_full, (h, w), "linear", antialias=True)
        flow = tvl1(state.prev, grey, config=cfg.data.extract.tvl1)
        level = _quantised(flow, DEFAULT_BOUND)
        flow_q = level * (2.0 * DEFAULT_BOUND / 255.0) - DEFAULT_BOUND
        pushed = jnp.concatenate([state.flows[1:], flow_q[None]], axis=0)
        first = jnp.broadcast_to(flow_q[None], state.flows.shape)
        flows = jnp.where(state.count == 1, first, jnp.where(state.count > 1, pushed, state.flows))
        new_state = IntrospectorState(grey, flows, state.count + 1)
        # Network inputs on the stored grey-level scale (prepare_inputs dequantises).
        q = (flows + DEFAULT_BOUND) * (255.0 / (2.0 * DEFAULT_BOUND))  # (L, h, w, 2)
        q = jnp.transpose(q, (1, 2, 0, 3)).reshape(h, w, -1)  # interleaved x1 y1 x2 y2 ...
        q = jax.image.resize(q, (S, S, q.shape[-1]), "linear", antialias=True)
        frame = jax.image.resize(rgb, (S, S, 3), "linear", antialias=True)
        frame = jnp.round(jnp.clip(frame, 0.0, 1.0) * 255.0)
        batch = {"frame": frame[None], "flow": q[None]}
        _, fc8 = self._forward(params["net"], batch, None, False)
        scores = IM.scores(params["regressors"], fc8, self.systems)[0]
        return new_state, scores

    def step_fn(self):
        """The jitted pure step ``(params, state, rgb (H, W, 3)) -> (state, scores (systems,))``."""
        return self._step

    # -- the streaming interface --------------------------------------------------------------

    def reset(self) -> None:
        """Forgets the frames seen (a new sequence)."""
        self.state = None

    def update(self, rgb: np.ndarray) -> float:
        """Feeds the newest frame (float32 (H, W, 3) RGB in [0, 1]); returns the score of
        ``self.system`` in [0, 1] (all systems' in ``last_scores``)."""
        rgb = np.asarray(rgb, np.float32)
        if rgb.ndim != 3 or rgb.shape[-1] != 3:
            raise ValueError(f"update: expected an (H, W, 3) RGB frame, got shape {rgb.shape}")
        if not np.all(np.isfinite(rgb)):
            raise ValueError("update: the frame holds NaN or infinite values")
        if self.state is None:
            self.state = self.initial_state()
        self.state, scores = self._step(self.params, self.state, rgb)
        self.last_scores = np.asarray(scores)
        return float(self.last_scores[self.systems.index(self.system)])

    @property
    def alert(self) -> bool:
        """True when the last score of ``self.system`` is above the threshold."""
        if self.last_scores is None:
            return False
        return bool(self.last_scores[self.systems.index(self.system)] > self.threshold)


def describe(intro: Introspector) -> str:
    """One line about a loaded introspector."""
    c = intro.config
    return json.dumps(
        {
            "systems": list(intro.systems),
            "alert_on": intro.system,
            "threshold": intro.threshold,
            "input": c.model.image_size,
            "flow_length": c.model.flow_length,
            "flow_size": list(c.data.flow_size),
        }
    )
