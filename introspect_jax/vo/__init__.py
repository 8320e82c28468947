"""Direct monocular visual odometry in the LSD-SLAM family: SE(3) direct image alignment
(:func:`align`, :func:`align_batch`), a semi-dense inverse-depth filter (:mod:`.mapping`),
a frame-by-frame tracker (:class:`VOTracker`), a sequence runner (:func:`run_vo`) and the planner's local map (:func:`local_map`)."""

from introspect_jax.vo.mapping import DepthMap, MappingConfig
from introspect_jax.vo.pipeline import (
    LocalMap,
    TrackedFrame,
    VOConfig,
    VOResult,
    VOTracker,
    local_map,
    run_vo,
    vo_step,
)
from introspect_jax.vo.tracking import AlignConfig, AlignResult, align, align_batch

__all__ = [
    "AlignConfig",
    "AlignResult",
    "DepthMap",
    "LocalMap",
    "MappingConfig",
    "TrackedFrame",
    "VOConfig",
    "VOResult",
    "VOTracker",
    "align",
    "align_batch",
    "local_map",
    "run_vo",
    "vo_step",
]
