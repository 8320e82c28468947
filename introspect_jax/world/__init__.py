"""The simulated forest world: procedural forest, JAX ray caster, camera effects, stereo depth,
MAV flights, and :func:`simulate_sequence` that puts them together.

World frame: z up, ground plane z = 0, metres; poses ``T_w_c`` with the OpenCV camera frame.
"""

from introspect_jax.data.stereo import StereoConfig, sgbm_depth
from introspect_jax.world.effects import EffectsConfig
from introspect_jax.world.flight import (
    ALL_EVENTS,
    SEGMENT_LABELS,
    Flight,
    FlightConfig,
    generate_flight,
)
from introspect_jax.world.forest import (
    FOREST_PRESETS,
    Forest,
    ForestConfig,
    clear_around_path,
    generate_forest,
)
from introspect_jax.world.render import (
    RenderConfig,
    extension_intrinsics,
    intrinsics,
    render_poses,
    render_view,
)
from introspect_jax.world.simulate import SimulatedSequence, plan_sequence, simulate_sequence

__all__ = [
    "FOREST_PRESETS",
    "SEGMENT_LABELS",
    "ALL_EVENTS",
    "EffectsConfig",
    "Flight",
    "FlightConfig",
    "Forest",
    "ForestConfig",
    "RenderConfig",
    "SimulatedSequence",
    "StereoConfig",
    "clear_around_path",
    "extension_intrinsics",
    "generate_flight",
    "generate_forest",
    "intrinsics",
    "plan_sequence",
    "render_poses",
    "render_view",
    "sgbm_depth",
    "simulate_sequence",
]
