"""Closed-loop flight in the simulated forest: render, perceive, introspect, plan, control, and a
safety pilot who counts the interventions (paper §IV-D, §V-C/D)."""

from introspect_jax.sim.camera import FlightCamera, Frame
from introspect_jax.sim.flight import (
    CONDITIONS,
    DELIBERATIVE,
    EMERGENCY,
    ClosedLoopConfig,
    FlightRecord,
    World,
    fly_closed_loop,
    make_world,
)
from introspect_jax.sim.hazard import OBSTACLE_KINDS, Obstacles, safe_reset
from introspect_jax.sim.perception import ExactDepth, IncrementalVO, MapSource

__all__ = [
    "CONDITIONS",
    "DELIBERATIVE",
    "EMERGENCY",
    "OBSTACLE_KINDS",
    "ClosedLoopConfig",
    "ExactDepth",
    "FlightCamera",
    "FlightRecord",
    "Frame",
    "IncrementalVO",
    "MapSource",
    "Obstacles",
    "World",
    "fly_closed_loop",
    "make_world",
    "safe_reset",
]
