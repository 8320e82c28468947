"""The direct monocular VO (:mod:`introspect_jax.vo`) behind the perception interface."""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from introspect_jax.data.sequence import Sequence
from introspect_jax.perception.interface import PerceptionOutput
from introspect_jax.vo.pipeline import VOConfig, run_vo


class VOPerception:
    """The direct monocular VO (:func:`introspect_jax.vo.pipeline.run_vo`) as a :class:`Perception`.

    Its inverse depth and variance are the VO's semi-dense map in each frame, unchanged;
    ``last_run`` keeps the VO's whole output of the last :meth:`run` (poses, ``converged``,
    keyframes, ``lost`` and ``restart``), for logs. Of the sequence's ground truth it reads
    frame 0's depth (``VOConfig.init``) and pose (the anchor) and, through the declared pose
    source sensor (``VOConfig.pose_source``), the poses; no other frame's depth.
    """

    name = "vo"

    def __init__(self, config=None):
        self.config = config if config is not None else VOConfig()
        self.last_run = None

    def run(self, sequence: Sequence, *, progress: bool = True) -> PerceptionOutput:
        """Runs the VO over ``sequence``; ``progress`` overrides ``config.progress``.

        Returns:
          :class:`PerceptionOutput`; ``seconds_per_frame`` is ``run_vo``'s wall time / N
          (including its step's compilation on the first call at an image size).
        """
        cfg = dataclasses.replace(self.config, progress=progress)
        t0 = time.perf_counter()
        res = run_vo(sequence, config=cfg)
        seconds = time.perf_counter() - t0
        self.last_run = res
        idepth = np.asarray(res.idepth, np.float32)
        var = np.where(idepth > 0, np.asarray(res.idepth_var, np.float32), 0.0)
        return PerceptionOutput(idepth, var.astype(np.float32), seconds / max(len(sequence), 1))
