"""Geometry: SO(3)/SE(3) (jaxlie), pinhole camera, bilinear sampling with validity masks."""

from introspect_jax.geometry.camera import pixel_grid, project, scale_intrinsics, unproject
from introspect_jax.geometry.lie import (
    SE3,
    SO3,
    adjoint,
    apply,
    compose,
    exp,
    hat,
    inverse,
    log,
    rotation_angle,
)
from introspect_jax.geometry.sampling import bilinear_sample, downsample2

__all__ = [
    "SE3",
    "SO3",
    "adjoint",
    "apply",
    "bilinear_sample",
    "compose",
    "downsample2",
    "exp",
    "hat",
    "inverse",
    "log",
    "pixel_grid",
    "project",
    "rotation_angle",
    "scale_intrinsics",
    "unproject",
]
