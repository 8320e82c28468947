"""The map sources of the closed loop: the depth map the planner sees at every frame.

A map source has ``start(frame, stereo_fn)`` (a new start: the flight's first frame, or the
first frame after a pilot's intervention) and ``update(frame, stereo_fn)`` (every other frame);
both return ``(depth float32 (H, W) metres in the frame's camera, 0 = unknown, info dict)``.
``stereo_fn()`` gives the frame's SGBM stereo depth; it renders the right view, so it is only
called when needed.

* :class:`ExactDepth`: the rendered exact depth (the upper bound; no perception error).
* :class:`IncrementalVO`: the direct monocular VO as frames arrive, a
  :class:`~introspect_jax.vo.pipeline.VOTracker` (the very code :func:`~introspect_jax.vo.
  pipeline.run_vo` loops over for the introspection dataset). ``start`` initialises the
  keyframe from the frame's stereo depth (``VOConfig.init="stereo"``, which fixes the metric
  scale, as the paper's stereo rig does), its exact depth (``"exact"``) or at random
  (``"random"``), anchored at the frame's true pose; after an intervention the pilot's reset is
  such a start (the map is rebuilt where the pilot hands back control). When tracking is lost
  the map restarts from the frame's stereo depth. The planner's map is the VO's inverse depth
  in the current frame turned into depth
  (:func:`~introspect_jax.introspection.dataset.inverse_to_depth`), exactly what the
  introspection targets were computed from.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

import jax
import numpy as np

from introspect_jax.introspection.dataset import inverse_to_depth
from introspect_jax.sim.camera import Frame
from introspect_jax.vo.pipeline import TrackedFrame, VOConfig, VOTracker

StereoFn = Callable[[], np.ndarray]


class MapSource(Protocol):
    """What the closed loop asks of a perception (module docstring)."""

    name: str

    def start(self, frame: Frame, stereo_fn: StereoFn) -> tuple[np.ndarray, dict[str, Any]]: ...

    def update(self, frame: Frame, stereo_fn: StereoFn) -> tuple[np.ndarray, dict[str, Any]]: ...


class ExactDepth:
    """The exact rendered depth of every frame."""

    name = "exact"

    def start(self, frame: Frame, stereo_fn: StereoFn):
        return frame.depth, {"converged": True, "reinit": True}

    def update(self, frame: Frame, stereo_fn: StereoFn):
        return frame.depth, {"converged": True, "reinit": False}


class IncrementalVO:
    """The direct monocular VO run frame by frame (module docstring).

    Args:
      K: float (3, 3) intrinsics of the frames.
      config: :class:`~introspect_jax.vo.pipeline.VOConfig` (the introspection run's VO).
      seed: key of the ``"random"`` initialisation (folded with the frame index).
    """

    name = "vo"

    def __init__(self, K, config: VOConfig | None = None, *, seed: int = 0):
        self.config = config or VOConfig(progress=False)
        self._tracker = VOTracker(K, self.config, name="IncrementalVO")
        self._seed = int(seed)

    def _depth(self, frame: Frame, stereo_fn: StereoFn):
        return stereo_fn() if self.config.init == "stereo" else frame.depth

    @staticmethod
    def _out(f: TrackedFrame):
        info = {
            "converged": f.converged,
            "reinit": f.reinit,
            "keyframe": f.keyframe,
            "good_ratio": f.good_ratio,
        }
        return inverse_to_depth(f.idepth), info

    def start(self, frame: Frame, stereo_fn: StereoFn):
        """A new keyframe at ``frame``, anchored at its true pose."""
        if self.config.init == "random":
            key = jax.random.fold_in(jax.random.PRNGKey(self._seed), frame.index)
            f = self._tracker.start(frame.grey, T_w_c=frame.T_w_c, key=key)
        else:
            f = self._tracker.start(
                frame.grey, depth=self._depth(frame, stereo_fn), T_w_c=frame.T_w_c
            )
        depth, info = self._out(f)
        info["reinit"] = True
        return depth, info

    def update(self, frame: Frame, stereo_fn: StereoFn):
        """Tracks ``frame`` against the keyframe map and refines or replaces the map."""
        f = self._tracker.track(frame.grey, depth_fn=lambda: self._depth(frame, stereo_fn))
        return self._out(f)
