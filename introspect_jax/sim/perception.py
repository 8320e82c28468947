"""The map sources of the closed loop: the depth map the planner sees at every frame.

A map source has ``start(frame, stereo_fn)`` (a new start: the flight's first frame, or the
first frame after a pilot's intervention) and ``update(frame, stereo_fn)`` (every other frame);
both return ``(depth float32 (H, W) metres in the frame's camera, 0 = unknown, info dict)``.
``stereo_fn()`` gives the frame's SGBM stereo depth; it renders the right view, so it is only
called when needed.

* :class:`ExactDepth`: the rendered exact depth (the upper bound; no perception error).
* :class:`IncrementalVO`: the direct monocular VO of :mod:`introspect_jax.vo.pipeline`, one
  jitted :func:`~introspect_jax.vo.pipeline.vo_step` per frame, with the host-side bookkeeping
  of :func:`~introspect_jax.vo.pipeline.run_vo` (keyframe pose in float64, constant-velocity
  prediction, re-initialisation from stereo when tracking is lost). ``start`` initialises the
  keyframe from the frame's stereo depth (``VOConfig.init="stereo"``, which fixes the metric
  scale, as the paper's stereo rig does), its exact depth (``"exact"``) or at random
  (``"random"``); after an intervention the pilot's reset is such a start (the map is rebuilt
  where the pilot hands back control). The planner's map is the VO's inverse depth in the
  current frame turned into depth (:func:`~introspect_jax.introspection.dataset.inverse_to_depth`),
  exactly what the introspection targets were computed from.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

import jax
import jax.numpy as jnp
import numpy as np

from introspect_jax.introspection.dataset import inverse_to_depth
from introspect_jax.sim.camera import Frame
from introspect_jax.vo import mapping as mp
from introspect_jax.vo.pipeline import VOConfig, _orthonormal, _se3_inv, _vo_step_jit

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
      seed: key of the ``"random"`` initialisation.
    """

    name = "vo"

    def __init__(self, K, config: VOConfig | None = None, *, seed: int = 0):
        self.config = config or VOConfig(progress=False)
        K = np.asarray(K, np.float64)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)):
            raise ValueError(f"IncrementalVO: K must be a finite (3, 3) matrix, got {K!r}")
        self._K = jnp.asarray(K, jnp.float32)
        self._seed = int(seed)
        self._dmap: mp.DepthMap | None = None

    def _init_map(self, frame: Frame, stereo_fn: StereoFn) -> mp.DepthMap:
        cfg = self.config
        if cfg.init == "random":
            key = jax.random.fold_in(jax.random.PRNGKey(self._seed), frame.index)
            return mp.init_random(frame.grey, key, cfg.mapping)
        depth = stereo_fn() if cfg.init == "stereo" else frame.depth
        return mp.init_from_depth(frame.grey, depth, cfg.mapping)

    def start(self, frame: Frame, stereo_fn: StereoFn):
        """A new keyframe at ``frame`` (anchored at its true pose, as ``run_vo``'s first)."""
        self._dmap = self._init_map(frame, stereo_fn)
        self._T_w_kf = np.asarray(frame.T_w_c, np.float64)
        self._T_w_prev = self._T_w_kf.copy()
        self._V = np.eye(4)
        idepth = np.asarray(self._dmap.idepth)
        return inverse_to_depth(idepth), {"converged": True, "reinit": True, "good_ratio": 1.0}

    def update(self, frame: Frame, stereo_fn: StereoFn):
        """Tracks ``frame`` against the keyframe map and refines or replaces the map."""
        if self._dmap is None:
            raise RuntimeError("IncrementalVO.update before start")
        cfg = self.config
        img = np.asarray(frame.grey, np.float32)
        if img.shape != self._dmap.image.shape:
            raise ValueError(
                f"IncrementalVO: frame {frame.index} has shape {img.shape}, "
                f"expected {tuple(self._dmap.image.shape)}"
            )
        T_prev_kf = _se3_inv(self._T_w_prev) @ self._T_w_kf
        T_init = (self._V @ T_prev_kf).astype(np.float32)
        out = _vo_step_jit(self._dmap, jnp.asarray(img), jnp.asarray(T_init), self._K, cfg)
        T_cur_kf = _orthonormal(np.asarray(out.T_cur_kf, np.float64))
        T_w_cur = self._T_w_kf @ _se3_inv(T_cur_kf)
        self._V = _orthonormal(_se3_inv(T_w_cur) @ self._T_w_prev)
        self._T_w_prev = T_w_cur
        keyframe = bool(out.is_keyframe)
        if keyframe:
            self._T_w_kf = T_w_cur
        self._dmap = out.dmap
        idepth = np.asarray(out.idepth)
        converged = bool(out.track.converged)
        reinit = False
        if not converged and cfg.reinit_on_loss and cfg.init != "random":
            self._dmap = self._init_map(frame, stereo_fn)
            self._T_w_kf = T_w_cur
            idepth = np.asarray(self._dmap.idepth)
            reinit = keyframe = True
        info = {
            "converged": converged,
            "reinit": reinit,
            "keyframe": keyframe,
            "good_ratio": float(out.track.good_ratio),
        }
        return inverse_to_depth(idepth), info
