"""The map sources of the closed loop: the depth map the planner sees at every frame.

A map source has ``start(frame, stereo_fn)`` (a new start: the flight's first frame, or the
first frame after a pilot's intervention) and ``update(frame, stereo_fn)`` (every other frame);
both return ``(depth float32 (H, W) metres in the frame's camera, 0 = unknown, info dict)``.
``stereo_fn()`` gives the frame's SGBM stereo depth; it renders the right view, so it is only
called when needed. Ground truth (stereo or exact depth, the true pose) reaches the VO at a
start only: its ``update`` never calls ``stereo_fn`` nor reads ``frame.depth``.

* :class:`ExactDepth`: the rendered exact depth (the upper bound; no perception error).
* :class:`NoMap`: no map at all (the reactive arm flies from the image alone).
* :class:`IncrementalVO`: the direct monocular VO as frames arrive, a
  :class:`~introspect_jax.vo.pipeline.VOTracker` (the very code :func:`~introspect_jax.vo.
  pipeline.run_vo` loops over for the introspection dataset). ``start`` initialises the
  keyframe from the frame's stereo depth (``VOConfig.init="stereo"``, which fixes the metric
  scale, as the paper's stereo rig does), its exact depth (``"exact"``) or at random
  (``"random"``), anchored at the frame's true pose; after an intervention the pilot's reset is
  such a start (the map is rebuilt where the pilot hands back control). When tracking is lost
  the VO recovers by its own means (``VOConfig.recovery``: the pose source's relative motion,
  a new keyframe after ``recovery_frames`` lost frames whose map its own epipolar stereo
  rebuilds). The pose source is the sensor ``VOConfig.pose_source`` declares (a modelled
  downward camera + IMU, :class:`~introspect_jax.data.pose_source.PoseSource`, drift and
  noise), fed with each frame's true pose ``Frame.T_w_c``; it runs through the whole flight,
  across starts. The planner's map is the VO's inverse depth in the current frame turned into
  depth (:func:`~introspect_jax.introspection.dataset.inverse_to_depth`), exactly what the
  introspection targets were computed from.

The info dict: ``converged`` (tracking passed its test; True at a start), ``lost`` (tracking
failed: the pose and map are the recovery's), ``start`` (a start), ``restart`` (a recovery
restart: a new keyframe with no depth given), ``keyframe``, ``good_ratio``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

import jax
import numpy as np

from introspect_jax.data.pose_source import PoseSource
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
        return frame.depth, {"converged": True, "lost": False, "start": True, "restart": False}

    def update(self, frame: Frame, stereo_fn: StereoFn):
        return frame.depth, {"converged": True, "lost": False, "start": False, "restart": False}


class NoMap:
    """No map (every pixel unknown): the reactive arm, which flies from the image alone."""

    name = "none"

    def start(self, frame: Frame, stereo_fn: StereoFn):
        return np.zeros_like(frame.depth), {
            "converged": True, "lost": False, "start": True, "restart": False,
        }  # fmt: skip

    def update(self, frame: Frame, stereo_fn: StereoFn):
        return np.zeros_like(frame.depth), {
            "converged": True, "lost": False, "start": False, "restart": False,
        }  # fmt: skip


class IncrementalVO:
    """The direct monocular VO run frame by frame (module docstring).

    Args:
      K: float (3, 3) intrinsics of the frames.
      config: :class:`~introspect_jax.vo.pipeline.VOConfig` (the introspection run's VO; its
        ``pose_source`` declares the sensor).
      seed: key of the ``"random"`` initialisation (folded with the frame index), and the
        pose source's extra seed.
    """

    name = "vo"

    def __init__(self, K, config: VOConfig | None = None, *, seed: int = 0):
        self.config = config or VOConfig(progress=False)
        self._tracker = VOTracker(K, self.config, name="IncrementalVO")
        self._seed = int(seed)
        ps = self.config.pose_source
        self._pose_source = PoseSource(ps, seed=self._seed) if ps.enabled else None

    def _reading(self, frame: Frame):
        """The pose source's reading at ``frame`` (None without one): one per frame, in order."""
        return None if self._pose_source is None else self._pose_source.read(frame.T_w_c)

    @staticmethod
    def _out(f: TrackedFrame, start: bool = False):
        info = {
            "converged": f.converged,
            "lost": f.lost,
            "start": start,
            "restart": f.restart,
            "keyframe": f.keyframe,
            "good_ratio": f.good_ratio,
        }
        return inverse_to_depth(f.idepth), info

    def start(self, frame: Frame, stereo_fn: StereoFn):
        """A new keyframe at ``frame``, anchored at its true pose, its depth from ``stereo_fn()``
        (``init="stereo"``), ``frame.depth`` (``"exact"``) or random."""
        odom = self._reading(frame)
        if self.config.init == "random":
            key = jax.random.fold_in(jax.random.PRNGKey(self._seed), frame.index)
            f = self._tracker.start(frame.grey, T_w_c=frame.T_w_c, key=key, odom=odom)
        else:
            depth = stereo_fn() if self.config.init == "stereo" else frame.depth
            f = self._tracker.start(frame.grey, depth=depth, T_w_c=frame.T_w_c, odom=odom)
        return self._out(f, start=True)

    def update(self, frame: Frame, stereo_fn: StereoFn):
        """Tracks ``frame`` against the keyframe map and refines or replaces the map; uses the
        grey image and the pose source only (``stereo_fn`` is never called)."""
        f = self._tracker.track(frame.grey, odom=self._reading(frame))
        return self._out(f)
