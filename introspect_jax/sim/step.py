"""One closed-loop flight step as a pure function: ``flight_step(state, inputs) -> (state, log)``.

The pattern of :func:`~introspect_jax.vo.pipeline.vo_step` and its host driver: everything a
flight decides from one frame's map and score is here, jitted and vmappable (several flights
in lockstep are one call); the host driver (:mod:`introspect_jax.sim.flight`) renders, runs the
perception and the introspector, asks the safety pilot (:mod:`introspect_jax.sim.pilot`, the
true geometry), and records.

The parts, each a pure function tested alone:

* :func:`trigger`: the introspection trigger. An *alert* is a score above the threshold; an
  alert while planning deliberatively and *armed* starts a maneuver (in the acting condition);
  the trigger disarms for ``rearm`` frames after a maneuver and after a (re)start of the
  perception (the introspector's flow stack still holds the maneuver's sideways motion, or is
  not yet filled).
* the **memory** (:mod:`introspect_jax.planning.memory`): each map enters the planner's local
  point cloud at the vehicle's pose; a (re)start clears it.
* :func:`start_maneuver`: the emergency maneuver chosen at an alert: ``"cloud"`` (by the free
  length of each of the 8 image-plane translations in the memory, unseen space occupied,
  :func:`~introspect_jax.planning.control.choose_emergency_cloud`) or ``"map"`` (the paper's
  plain rule: clearance in the current map, unknown space free,
  :func:`~introspect_jax.planning.control.choose_emergency`); with ``brake`` the paths start at
  the point where braking brings the vehicle to rest, and the maneuver brakes first.
* :func:`maneuver_step`: one frame of a maneuver: braking (velocity to zero at the
  acceleration limit, yaw held) until at rest, then the translation at the emergency speed by
  the pure pursuit + PD controller with the yaw held; it lasts ``emergency_duration`` (N = 3 s)
  in all, braking included.
* :func:`deliberative_step`: the receding-horizon plan (on the memory, or on the current map
  without one) and one control step along it.
* :func:`reset_state`: the state the safety pilot hands back (hovering, deliberative).
* the **reactive** arm (Ross et al. 2013, :mod:`introspect_jax.planning.reactive`): when the
  input ``command`` is finite (a lateral velocity from the image-only policy) or ``expert`` is
  set (DAgger's mixing: the expert's own command flies this frame), the vehicle flies
  :func:`~introspect_jax.planning.control.reactive_control_step` (forward at cruise speed, the
  lateral command, height hold, heading to the goal) instead of the plan; no maneuver starts.
  Every frame logs the *expert's* command, :func:`~introspect_jax.planning.control.
  lateral_command` of the plan on the memory: with exact depth as the map (DAgger's
  labelling flights) it is the label of the visited state.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from introspect_jax.planning.collision import depth_to_obstacles
from introspect_jax.planning.control import (
    EMERGENCY_NAMES,
    MAVState,
    body_to_world,
    brake_step,
    choose_emergency,
    choose_emergency_cloud,
    control_step,
    emergency_paths,
    emergency_paths_world,
    lateral_command,
    reactive_control_step,
    stopping_point,
)
from introspect_jax.planning.memory import (
    Cloud,
    MemoryConfig,
    cloud_update,
    empty_cloud,
    seen,
)
from introspect_jax.planning.receding import Library, PlannerConfig, camera_pose, plan, plan_memory

DELIBERATIVE, EMERGENCY = 0, 1
MANEUVER_CHOICES = ("cloud", "map")
PATH_SAMPLES = 16  # samples of a maneuver path


@dataclasses.dataclass(frozen=True)
class StepSpec:
    """What a flight step is compiled for (static, hashable).

    Attributes:
      planner: the planner (``goal_yaw`` set to the world's).
      memory: the planner's memory (``enabled=False``: the current map only).
      image_size: (width, height) of the maps.
      dt: seconds per frame.
      em_frames: frames of a maneuver (``emergency_duration * fps``).
      maneuver_choice: ``"cloud"`` or ``"map"`` (module docstring).
      brake: maneuvers brake to rest first, and their paths start there.
      altitude: the height the planner holds, metres (the flight's start height).
    """

    planner: PlannerConfig
    memory: MemoryConfig
    image_size: tuple[int, int]
    dt: float
    em_frames: int
    maneuver_choice: str = "cloud"
    brake: bool = True
    altitude: float = 1.8

    def __post_init__(self):
        if self.maneuver_choice not in MANEUVER_CHOICES:
            raise ValueError(
                f"maneuver_choice must be one of {MANEUVER_CHOICES}, got {self.maneuver_choice!r}"
            )


class FlightState(NamedTuple):
    """The state of one flight between frames.

    mav: the :class:`~introspect_jax.planning.control.MAVState`; mode int32 ()
    (:data:`DELIBERATIVE` / :data:`EMERGENCY`); em_left int32 () frames of the maneuver left;
    em_path float32 (16, 3) its world path; braking bool (); maneuver int32 () its index in
    ``EMERGENCY_NAMES`` (-1: none yet); rearm_left int32 () frames until the trigger is armed;
    prev_alert bool () the last frame's alert; cloud: the planner's
    :class:`~introspect_jax.planning.memory.Cloud`.
    """

    mav: MAVState
    mode: jax.Array
    em_left: jax.Array
    em_path: jax.Array
    braking: jax.Array
    maneuver: jax.Array
    rearm_left: jax.Array
    prev_alert: jax.Array
    cloud: Cloud


class FlightInputs(NamedTuple):
    """What the host gives a step: depth float32 (H, W) the perception's map of this frame
    (metres, 0 unknown); score float32 () the introspector's (NaN: none); start bool () the
    perception (re)started at this frame; threshold float32 () the alert threshold; rearm
    int32 () frames the trigger stays disarmed after a maneuver or a (re)start; act bool ()
    whether alerts start maneuvers (the ``"vo+introspection"`` condition); allowed bool (8,)
    the maneuvers that may be chosen (:func:`maneuver_mask`); command float32 () the reactive
    policy's lateral command, m/s, camera x (NaN: not the reactive arm); expert bool () the
    expert's own command flies this frame (DAgger's mixing). threshold, rearm, act and allowed
    are the flight's constants: inputs rather than compile-time settings, so that every
    condition and maneuver set runs one compiled step."""

    depth: jax.Array
    score: jax.Array
    start: jax.Array
    threshold: jax.Array
    rearm: jax.Array
    act: jax.Array
    allowed: jax.Array
    command: jax.Array = np.float32(np.nan)
    expert: jax.Array = np.bool_(False)


def maneuver_mask(names: tuple[str, ...] = EMERGENCY_NAMES) -> np.ndarray:
    """bool (8,): which of ``EMERGENCY_NAMES`` are in ``names`` (unknown names: ValueError)."""
    bad = [n for n in names if n not in EMERGENCY_NAMES]
    if bad or not names:
        raise ValueError(f"maneuvers {tuple(names)!r}: choose from {EMERGENCY_NAMES}")
    return np.asarray([n in names for n in EMERGENCY_NAMES])


def initial_state(mav: MAVState, spec: StepSpec) -> FlightState:
    """A flight at its start (hovering or moving as ``mav`` says), deliberative (the first
    step's ``start`` input disarms the trigger)."""
    return FlightState(
        mav=MAVState(*(jnp.asarray(x, jnp.float32) for x in mav)),
        mode=jnp.int32(DELIBERATIVE),
        em_left=jnp.int32(0),
        em_path=jnp.zeros((PATH_SAMPLES, 3), jnp.float32),
        braking=jnp.bool_(False),
        maneuver=jnp.int32(-1),
        rearm_left=jnp.int32(0),
        prev_alert=jnp.bool_(False),
        cloud=empty_cloud(spec.memory),
    )


def reset_state(state: FlightState, position, yaw, spec: StepSpec) -> FlightState:
    """The pilot's hand-back: hovering at ``position`` (3,) facing ``yaw``, deliberative, no
    alert pending (the perception restarts at the next frame, which clears the memory)."""
    mav = MAVState(
        jnp.asarray(position, jnp.float32), jnp.zeros(3, jnp.float32), jnp.asarray(yaw, jnp.float32)
    )
    return state._replace(
        mav=mav,
        mode=jnp.int32(DELIBERATIVE),
        em_left=jnp.int32(0),
        braking=jnp.bool_(False),
        prev_alert=jnp.bool_(False),
    )


class TriggerOut(NamedTuple):
    """alert bool (); onset bool () an alert after none, or the first armed one after a
    maneuver; fire bool () it starts a maneuver; armed bool ()."""

    alert: jax.Array
    onset: jax.Array
    fire: jax.Array
    armed: jax.Array


def trigger(score, threshold, prev_alert, mode, rearm_left, act) -> tuple[TriggerOut, jax.Array]:
    """The introspection trigger (module docstring): ``(TriggerOut, rearm_left counted down)``.

    Args:
      score: float () (NaN: none, never an alert); threshold: float ().
      prev_alert: bool () the last frame's alert; mode: int32 (); rearm_left: int32 ().
      act: bool (), whether an armed alert in deliberative flight starts a maneuver.
    """
    alert = jnp.asarray(score > threshold)  # NaN > x is False
    armed = rearm_left == 0
    deliberative = mode == DELIBERATIVE
    fire = alert & deliberative & armed & act
    onset = alert & (~prev_alert | (deliberative & armed & act))
    return TriggerOut(alert, onset, fire, armed), jnp.maximum(rearm_left - 1, 0)


def start_maneuver(
    state: FlightState, depth, K, spec: StepSpec, allowed=None
) -> tuple[jax.Array, jax.Array]:
    """The maneuver an alert starts now: ``(index into EMERGENCY_NAMES int32 (), world path
    float32 (16, 3))`` (module docstring), among the ``allowed`` ones (bool (8,); None: all)."""
    c = spec.planner.control
    mav = state.mav
    origin = stopping_point(mav, spec.dt, c) if spec.brake else mav.position
    paths_w = emergency_paths_world(origin, mav.yaw, c, PATH_SAMPLES)
    if spec.maneuver_choice == "cloud":
        mask = seen(state.cloud, paths_w, K, spec.image_size, spec.planner.collision.max_range)
        mask = mask.at[:, 0].set(True)  # the stopping point itself
        idx = choose_emergency_cloud(
            paths_w, state.cloud.points, state.cloud.valid, mask, c, allowed
        )
    else:  # the paper's rule on the current map, as seen from the stopping point's camera
        pts, valid = depth_to_obstacles(depth, K, spec.planner.collision)
        R = camera_pose(mav)[:3, :3]
        pts = pts - (R.T @ (origin - mav.position))[None]
        idx = choose_emergency(pts, valid, origin[2], c, allowed)
        paths_w = body_to_world(
            jnp.asarray(emergency_paths(c, PATH_SAMPLES), jnp.float32),
            MAVState(origin, mav.velocity, mav.yaw),
        )
    return idx, paths_w[idx]


def maneuver_step(state: FlightState, spec: StepSpec) -> tuple[MAVState, jax.Array]:
    """One frame of the maneuver: ``(new MAVState, still braking bool ())``."""
    c = spec.planner.control
    braked = brake_step(state.mav, spec.dt, c)
    flown, _ = control_step(
        state.mav, state.em_path, spec.dt, c.replace(speed=c.emergency_speed, max_yaw_rate=0.0)
    )
    braking = state.braking
    new = jax.tree.map(lambda a, b: jnp.where(braking, a, b), braked, flown)
    return new, braking & (jnp.linalg.norm(braked.velocity) > 0)


def deliberative_step(state: FlightState, depth, K, lib: Library, spec: StepSpec):
    """The plan of this frame and one control step along it: ``(new MAVState, plan dict)``."""
    altitude = jnp.float32(spec.altitude)
    if spec.memory.enabled:
        res = plan_memory(
            state.cloud,
            K,
            state.mav,
            lib,
            altitude,
            image_size=spec.image_size,
            cfg=spec.planner,
            memory=spec.memory,
        )
    else:
        res = plan(depth, K, state.mav, lib, altitude, cfg=spec.planner)
        res["unseen"] = jnp.zeros_like(res["collides"])
    new, _ = control_step(state.mav, res["path_w"], spec.dt, spec.planner.control)
    return new, res


def flight_step(
    state: FlightState, inputs: FlightInputs, K, lib: Library, spec: StepSpec
) -> tuple[FlightState, dict[str, jax.Array]]:
    """One frame of a flight (module docstring), before the safety pilot's check.

    Args:
      state: the :class:`FlightState` at the frame.
      inputs: the frame's :class:`FlightInputs`.
      K: float32 (3, 3) intrinsics of the maps; lib: the planner's library.
      spec: the :class:`StepSpec` (static).

    Returns:
      The state after the frame's control step, and its log: ``mode`` int32 () the frame's
      mode (after a maneuver started), ``best`` int32 () the chosen library path (-1 in a
      maneuver), ``alert``/``onset``/``fired``/``armed`` bool (), ``maneuver`` int32 () the
      maneuver flown (-1 in deliberative flight), ``braking`` bool (), ``segment`` float32 ()
      metres flown, ``yaw_rate`` float32 () rad/s, ``cloud_points`` int32 () points in the
      memory, ``unseen_best`` bool () the chosen path enters unseen space, ``unseen_paths``
      int32 () library paths that do, ``expert_command`` float32 () the plan's lateral command
      (the reactive arm's label), ``command`` float32 () the lateral command flown (NaN
      outside the reactive arm).
    """
    K = jnp.asarray(K, jnp.float32)
    depth = jnp.asarray(inputs.depth, jnp.float32)
    start = jnp.asarray(inputs.start, bool)
    fresh = empty_cloud(spec.memory)
    cloud = jax.tree.map(lambda a, b: jnp.where(start, a, b), fresh, state.cloud)
    rearm = jnp.asarray(inputs.rearm, jnp.int32)
    rearm_left = jnp.where(start, rearm, state.rearm_left)
    if spec.memory.enabled:
        cloud = cloud_update(
            cloud,
            depth,
            K,
            camera_pose(state.mav),
            cfg=spec.memory,
            collision=spec.planner.collision,
        )
    state = state._replace(cloud=cloud)
    command = jnp.asarray(inputs.command, jnp.float32)
    expert = jnp.asarray(inputs.expert, bool)
    reactive = jnp.isfinite(command) | expert
    act = jnp.asarray(inputs.act, bool) & ~reactive
    trig, rearm_left = trigger(
        inputs.score, inputs.threshold, state.prev_alert, state.mode, rearm_left, act
    )
    idx, path = start_maneuver(state, depth, K, spec, jnp.asarray(inputs.allowed, bool))
    fire = trig.fire
    state = state._replace(
        mode=jnp.where(fire, EMERGENCY, state.mode),
        em_left=jnp.where(fire, spec.em_frames, state.em_left),
        em_path=jnp.where(fire, path, state.em_path),
        braking=jnp.where(fire, spec.brake, state.braking),
        maneuver=jnp.where(fire, idx, state.maneuver),
    )
    emergency = state.mode == EMERGENCY
    em_mav, still_braking = maneuver_step(state, spec)
    de_mav, res = deliberative_step(state, depth, K, lib, spec)
    expert_command = lateral_command(state.mav, res["path_w"], spec.planner.control)
    flown = jnp.where(expert, expert_command, command)
    re_mav = reactive_control_step(
        state.mav,
        jnp.where(reactive, flown, 0.0),
        spec.altitude,
        spec.planner.goal_yaw,
        spec.dt,
        spec.planner.control,
    )
    mav = jax.tree.map(lambda a, b: jnp.where(emergency, a, b), em_mav, de_mav)
    mav = jax.tree.map(lambda a, b: jnp.where(reactive, a, b), re_mav, mav)
    em_left = jnp.where(emergency, state.em_left - 1, state.em_left)
    done = emergency & (em_left == 0)
    new = state._replace(
        mav=mav,
        mode=jnp.where(done, DELIBERATIVE, state.mode),
        em_left=em_left,
        braking=jnp.where(emergency, still_braking, state.braking),
        rearm_left=jnp.where(done, rearm, rearm_left),
        prev_alert=trig.alert,
    )
    dyaw = (mav.yaw - state.mav.yaw + jnp.pi) % (2 * jnp.pi) - jnp.pi
    log = {
        "mode": state.mode,
        "best": jnp.where(emergency, -1, res["best"]),
        "alert": trig.alert,
        "onset": trig.onset,
        "fired": trig.fire,
        "armed": trig.armed,
        "maneuver": jnp.where(emergency, state.maneuver, -1),
        "braking": emergency & state.braking,
        "segment": jnp.linalg.norm(mav.position - state.mav.position),
        "yaw_rate": dyaw / spec.dt,
        "cloud_points": jnp.sum(cloud.valid).astype(jnp.int32),
        "unseen_best": ~emergency & res["unseen"][res["best"]],
        "unseen_paths": jnp.sum(res["unseen"]).astype(jnp.int32),
        "expert_command": expert_command,
        "command": jnp.where(reactive, flown, jnp.nan).astype(jnp.float32),
    }
    return new, log


@functools.partial(jax.jit, static_argnames=("spec",))
def flight_step_jit(state, inputs, K, lib, *, spec: StepSpec):
    """:func:`flight_step`, jitted."""
    return flight_step(state, inputs, K, lib, spec)


@functools.partial(jax.jit, static_argnames=("spec",))
def flight_step_batch(states, inputs, K, lib, *, spec: StepSpec):
    """:func:`flight_step` of B flights in lockstep: states and inputs with a leading axis B,
    one ``K`` and library."""
    return jax.vmap(lambda s, i: flight_step(s, i, K, lib, spec))(states, inputs)
