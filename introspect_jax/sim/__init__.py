"""Closed-loop flight in the simulated forest: render, perceive, introspect, plan, control, and a
safety pilot who counts the interventions (paper §IV-D, §V-C/D)."""

from introspect_jax.sim.camera import FlightCamera, Frame
from introspect_jax.sim.collect import CollectConfig, collect_flights
from introspect_jax.sim.flight import (
    CONDITIONS,
    DELIBERATIVE,
    EMERGENCY,
    ClosedLoopConfig,
    FlightRecord,
    World,
    fly_closed_loop,
    fly_flights,
    make_world,
    step_spec,
)
from introspect_jax.sim.hazard import OBSTACLE_KINDS, Obstacles, safe_reset
from introspect_jax.sim.perception import ExactDepth, IncrementalVO, MapSource
from introspect_jax.sim.pilot import Intervention, Pilot
from introspect_jax.sim.recorder import FlightRecorder
from introspect_jax.sim.step import (
    FlightInputs,
    FlightState,
    StepSpec,
    flight_step,
    flight_step_batch,
    flight_step_jit,
)

__all__ = [
    "CONDITIONS",
    "CollectConfig",
    "DELIBERATIVE",
    "EMERGENCY",
    "OBSTACLE_KINDS",
    "ClosedLoopConfig",
    "ExactDepth",
    "FlightCamera",
    "FlightInputs",
    "FlightRecord",
    "FlightRecorder",
    "FlightState",
    "Frame",
    "IncrementalVO",
    "Intervention",
    "MapSource",
    "Obstacles",
    "Pilot",
    "StepSpec",
    "World",
    "collect_flights",
    "flight_step",
    "flight_step_batch",
    "flight_step_jit",
    "fly_closed_loop",
    "fly_flights",
    "make_world",
    "safe_reset",
    "step_spec",
]
