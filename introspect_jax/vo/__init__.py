"""Direct monocular visual odometry in the LSD-SLAM family: SE(3) direct image alignment
(:func:`align`, :func:`align_batch`), a semi-dense inverse-depth filter (:mod:`.mapping`),
a sequence runner (:func:`run_vo`) and the planner's local map (:func:`local_map`)."""

from introspect_jax.vo.mapping import DepthMap, MappingConfig
from introspect_jax.vo.pipeline import LocalMap, VOConfig, VOResult, local_map, run_vo, vo_step
from introspect_jax.vo.tracking import AlignConfig, AlignResult, align, align_batch

__all__ = [
    "AlignConfig",
    "AlignResult",
    "DepthMap",
    "LocalMap",
    "MappingConfig",
    "VOConfig",
    "VOResult",
    "align",
    "align_batch",
    "local_map",
    "run_vo",
    "vo_step",
]
