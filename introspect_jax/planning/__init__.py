"""Planning and control: trajectory library, collision labels, receding horizon, PD control."""

from introspect_jax.planning.collision import (
    CollisionConfig,
    clearance,
    collision_labels,
    depth_to_obstacles,
    evaluate_depth,
    label_depth,
    label_depth_batch,
    label_points,
    smoothness,
)
from introspect_jax.planning.control import (
    EMERGENCY_NAMES,
    ControlConfig,
    MAVState,
    choose_emergency,
    control_step,
    emergency_paths,
    initial_state,
)
from introspect_jax.planning.library import (
    LibraryConfig,
    candidate_paths,
    max_dispersion,
    plot_library,
    trajectory_library,
)
from introspect_jax.planning.receding import (
    FlightLog,
    Library,
    PlannerConfig,
    fly,
    load_library,
    plan,
)

__all__ = [
    "EMERGENCY_NAMES",
    "CollisionConfig",
    "ControlConfig",
    "FlightLog",
    "Library",
    "LibraryConfig",
    "MAVState",
    "PlannerConfig",
    "candidate_paths",
    "choose_emergency",
    "clearance",
    "collision_labels",
    "control_step",
    "depth_to_obstacles",
    "emergency_paths",
    "evaluate_depth",
    "fly",
    "initial_state",
    "label_depth",
    "label_depth_batch",
    "label_points",
    "load_library",
    "max_dispersion",
    "plan",
    "plot_library",
    "smoothness",
    "trajectory_library",
]
