"""A simple MAV model, pure pursuit, a PD controller, and the emergency maneuvers.

World frame: z up (as ``introspect_jax.world``), metres, seconds. The MAV is a point mass with
velocity and a yaw angle; the camera looks along the yaw heading, level (pitch and roll 0), so
``T_w_c = world.flight.camera_pose(position, yaw)``.

One control step at the camera rate (``dt = 1 / fps``):

1. *Pure pursuit*: on the reference path (world-frame samples), find the closest sample and the
   *carrot*, the first sample at least ``lookahead`` metres from the vehicle beyond it.
2. *PD*: commanded acceleration ``a = kp * e_perp + kd * (v_des - v)`` with ``e_perp`` the
   cross-track error (vector to the closest path point, its along-track part removed) and
   ``v_des = speed * unit(carrot - p)``; ``|a|`` is clipped to ``max_accel``.
3. *Yaw*: turns towards the direction of ``v_des`` at most ``max_yaw_rate``.
4. Semi-implicit Euler: ``v += a dt``, ``p += v dt``; ``|v|`` clipped to ``max_speed``.

*Emergency maneuvers* (paper §IV-D): pure translations in the image plane (no forward motion, no
rotation: the two things a monocular VO fails on are rotation and exposure changes from turning
towards the light) in 8 directions: up, down, left, right and the diagonals. The rule that picks
one: the direction whose straight 3 s path keeps the most clearance from the current obstacle
points, among those that keep the altitude within [min_altitude, max_altitude]; ties go to the
first in the order up, up-left, up-right, left, right, down-left, down-right, down (up first:
forest canopies leave most room above bushes, and climbing keeps the horizon in view).
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from introspect_jax.configs import Config


@dataclasses.dataclass(frozen=True)
class ControlConfig(Config):
    """Vehicle limits and controller gains."""

    RANGES: ClassVar[dict[str, str]] = {
        "speed": ">= 0",
        "max_speed": "> 0",
        "max_accel": "> 0",
        "max_yaw_rate": ">= 0",
        "lookahead": "> 0",
        "kp": ">= 0",
        "kd": ">= 0",
        "k_yaw": ">= 0",
        "emergency_duration": ">= 0",
        "emergency_speed": ">= 0",
        "min_altitude": ">= 0",
        "max_altitude": "> 0",
    }

    speed: float = 1.5  # cruise speed, m/s (the paper's 1.5 m/s)
    max_speed: float = 2.5  # m/s
    max_accel: float = 3.0  # m/s^2
    max_yaw_rate: float = 1.5  # rad/s
    lookahead: float = 1.0  # pure-pursuit carrot distance, metres
    kp: float = 4.0  # cross-track gain, 1/s^2
    kd: float = 3.0  # velocity gain, 1/s
    k_yaw: float = 3.0  # yaw gain, 1/s
    emergency_duration: float = 3.0  # N = 3 s of emergency maneuver
    emergency_speed: float = 0.5  # m/s of the translation
    min_altitude: float = 0.8  # metres above the ground
    max_altitude: float = 3.5  # metres


class MAVState(NamedTuple):
    """position float (3,) m, velocity float (3,) m/s, yaw float () rad (0 = +x, CCW)."""

    position: jax.Array
    velocity: jax.Array
    yaw: jax.Array


def initial_state(position: ArrayLike, yaw: float, speed: float = 0.0) -> MAVState:
    p = jnp.asarray(position, jnp.float32)
    y = jnp.asarray(yaw, jnp.float32)
    v = speed * jnp.stack([jnp.cos(y), jnp.sin(y), 0.0 * y])
    return MAVState(p, v.astype(jnp.float32), y)


def camera_rotation(yaw: ArrayLike) -> jax.Array:
    """``R_w_c`` (3, 3) of the level forward camera at ``yaw`` (columns: right, down, forward)."""
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    z = jnp.zeros_like(c)
    right = jnp.stack([s, -c, z])
    down = jnp.stack([z, z, z - 1.0])
    fwd = jnp.stack([c, s, z])
    return jnp.stack([right, down, fwd], axis=1)


def body_to_world(paths_c: ArrayLike, state: MAVState) -> jax.Array:
    """Body/camera-frame path samples (..., 3) -> world frame at the vehicle's pose."""
    R = camera_rotation(state.yaw)
    out = jnp.einsum("ij,...j->...i", R, paths_c, precision="highest")
    return out + state.position.reshape((1,) * (out.ndim - 1) + (3,))


def _wrap(a):
    return (a + jnp.pi) % (2 * jnp.pi) - jnp.pi


def pursuit_targets(path_w: jax.Array, p: jax.Array, lookahead: float):
    """Closest sample index, cross-track error vector, and carrot point on ``path_w`` (S, 3)."""
    d = jnp.linalg.norm(path_w - p[None], axis=-1)
    i = jnp.argmin(d)
    s = path_w.shape[0]
    idx = jnp.arange(s)
    beyond = (idx >= i) & (d >= lookahead)
    j = jnp.where(jnp.any(beyond), jnp.argmax(beyond), s - 1)
    carrot = path_w[j]
    # Cross-track error: to the closest point, along-track component removed.
    nxt = path_w[jnp.minimum(i + 1, s - 1)]
    prv = path_w[jnp.maximum(i - 1, 0)]
    tan = nxt - prv
    tan = tan / jnp.maximum(jnp.linalg.norm(tan), 1e-9)
    e = path_w[i] - p
    e_perp = e - jnp.dot(e, tan) * tan
    return i, e_perp, carrot


def control_step(
    state: MAVState, path_w: ArrayLike, dt: float, cfg: ControlConfig = ControlConfig()
) -> tuple[MAVState, dict[str, jax.Array]]:
    """One pure-pursuit + PD step along ``path_w`` float (S, 3) (world frame).

    Returns the new state and ``{"cross_track": float () m, "accel": float (3,)}``.
    """
    path_w = jnp.asarray(path_w, jnp.float32)
    p, v, yaw = state
    _, e_perp, carrot = pursuit_targets(path_w, p, cfg.lookahead)
    to = carrot - p
    v_des = cfg.speed * to / jnp.maximum(jnp.linalg.norm(to), 1e-6)
    a = cfg.kp * e_perp + cfg.kd * (v_des - v)
    na = jnp.linalg.norm(a)
    a = a * jnp.minimum(1.0, cfg.max_accel / jnp.maximum(na, 1e-9))
    v = v + a * dt
    nv = jnp.linalg.norm(v)
    v = v * jnp.minimum(1.0, cfg.max_speed / jnp.maximum(nv, 1e-9))
    p = p + v * dt
    yaw_des = jnp.arctan2(v_des[1], v_des[0])
    horiz = jnp.linalg.norm(v_des[:2]) > 1e-3
    rate = jnp.clip(cfg.k_yaw * _wrap(yaw_des - yaw), -cfg.max_yaw_rate, cfg.max_yaw_rate)
    yaw = _wrap(yaw + jnp.where(horiz, rate, 0.0) * dt)
    return MAVState(p, v, yaw), {"cross_track": jnp.linalg.norm(e_perp), "accel": a}


# Emergency maneuvers: unit directions in the camera frame (x right, y down), in tie order.
EMERGENCY_NAMES = (
    "up",
    "up_left",
    "up_right",
    "left",
    "right",
    "down_left",
    "down_right",
    "down",
)
_S = 1.0 / np.sqrt(2.0)
EMERGENCY_DIRECTIONS_C = np.array(
    [
        [0.0, -1.0, 0.0],
        [-_S, -_S, 0.0],
        [_S, -_S, 0.0],
        [-1.0, 0.0, 0.0],
        [1.0, 0.0, 0.0],
        [-_S, _S, 0.0],
        [_S, _S, 0.0],
        [0.0, 1.0, 0.0],
    ]
)


def emergency_paths(cfg: ControlConfig = ControlConfig(), samples: int = 16) -> np.ndarray:
    """The 8 straight translation paths in the camera frame, float64 (8, samples, 3)."""
    length = cfg.emergency_speed * cfg.emergency_duration
    s = np.linspace(0.0, length, samples)
    return EMERGENCY_DIRECTIONS_C[:, None, :] * s[None, :, None]


def choose_emergency(
    points_c: ArrayLike,
    valid: ArrayLike,
    altitude: ArrayLike,
    cfg: ControlConfig = ControlConfig(),
    allowed: tuple[str, ...] | None = None,
) -> jax.Array:
    """Index into ``EMERGENCY_NAMES`` by the rule of the module docstring.

    Args:
      points_c: float (P, 3) obstacle points in the camera frame; valid: bool (P,).
      altitude: the vehicle's height above the ground, metres.
      allowed: the names the choice is restricted to (same rule among them), or a bool (8,)
        mask over ``EMERGENCY_NAMES``; None: all 8.
    """
    from introspect_jax.planning.collision import clearance

    paths = jnp.asarray(emergency_paths(cfg), jnp.float32)
    clear = clearance(paths, points_c, valid)
    clear = jnp.minimum(clear, 1e3)
    end_alt = altitude - paths[:, -1, 1]  # camera y is down
    return _best_maneuver(clear, end_alt, cfg, allowed, "choose_emergency")


def _best_maneuver(room, end_alt, cfg: ControlConfig, allowed, who: str) -> jax.Array:
    """The maneuver with the most ``room`` (8,) among those whose end height ``end_alt`` (8,)
    is within [min_altitude, max_altitude] (the others rank below), restricted to ``allowed``;
    the first maximum: the documented tie order."""
    ok = (end_alt >= cfg.min_altitude) & (end_alt <= cfg.max_altitude)
    score = jnp.where(ok, room, -1.0 + room * 1e-3)
    if allowed is not None:
        if isinstance(allowed, (tuple, list)):
            bad = [n for n in allowed if n not in EMERGENCY_NAMES]
            if bad or not allowed:
                raise ValueError(f"{who}: allowed {allowed!r}; choose from {EMERGENCY_NAMES}")
            allowed = [n in allowed for n in EMERGENCY_NAMES]
        score = jnp.where(jnp.asarray(allowed, bool), score, -jnp.inf)
    return jnp.argmax(score).astype(jnp.int32)


def brake_step(state: MAVState, dt: float, cfg: ControlConfig = ControlConfig()) -> MAVState:
    """One braking step: the velocity towards zero at most ``max_accel`` (reaching zero when it
    can within the step), yaw held; semi-implicit Euler as :func:`control_step`."""
    p, v, yaw = state
    speed = jnp.linalg.norm(v)
    dv = jnp.minimum(cfg.max_accel * dt, speed)
    v = v - v / jnp.maximum(speed, 1e-9) * dv
    return MAVState(p + v * dt, v, yaw)


def stopping_point(state: MAVState, dt: float, cfg: ControlConfig = ControlConfig()) -> jax.Array:
    """Where :func:`brake_step`, repeated, brings the vehicle to rest: float32 (3,) world.

    With ``s = |v|`` and ``a dt`` the speed shed per step, the vehicle moves ``dt (s - k a dt)``
    in the k-th of the ``n = floor(s / (a dt))`` full steps and stops in the next."""
    p, v, _ = state
    s = jnp.linalg.norm(v)
    adt = cfg.max_accel * dt
    n = jnp.floor(s / adt)
    dist = dt * (n * s - adt * n * (n + 1) / 2)
    return p + v / jnp.maximum(s, 1e-9) * dist


def emergency_paths_world(
    origin: ArrayLike, yaw: ArrayLike, cfg: ControlConfig = ControlConfig(), samples: int = 16
) -> jax.Array:
    """The 8 maneuver paths from ``origin`` (3,) in the world frame of a camera at ``yaw``:
    float32 (8, samples, 3)."""
    paths_c = jnp.asarray(emergency_paths(cfg, samples), jnp.float32)
    R = camera_rotation(yaw)
    out = jnp.einsum("ij,...j->...i", R, paths_c, precision="highest")
    return out + jnp.asarray(origin, jnp.float32)[None, None]


def choose_emergency_cloud(
    paths_w: ArrayLike,
    points_w: ArrayLike,
    valid: ArrayLike,
    seen_mask: ArrayLike,
    cfg: ControlConfig = ControlConfig(),
    allowed: tuple[str, ...] | None = None,
) -> jax.Array:
    """Index into ``EMERGENCY_NAMES`` by clearance in the planner's memory, unseen space
    occupied: a maneuver path's *free length* is the smaller of its clearance to the memory's
    points and the path length to its first sample in unseen space (``inf`` when all seen);
    the maneuver with the largest free length wins, among those that keep the altitude within
    [min_altitude, max_altitude] (the others rank below, as in :func:`choose_emergency`); ties
    go to the tie order.

    Args:
      paths_w: float (8, S, 3) the maneuvers from the stopping point
        (:func:`emergency_paths_world`); points_w: float (P, 3) the memory's world points;
        valid: bool (P,); seen_mask: bool (8, S) samples in seen space
        (:func:`~introspect_jax.planning.memory.seen`).
      allowed: the names the choice is restricted to, or a bool (8,) mask; None: all 8.
    """
    from introspect_jax.planning.collision import clearance

    paths_w = jnp.asarray(paths_w, jnp.float32)
    clear = jnp.minimum(clearance(paths_w, points_w, valid), 1e3)
    step = jnp.linalg.norm(paths_w[:, 1:] - paths_w[:, :-1], axis=-1)
    arc = jnp.concatenate([jnp.zeros((8, 1), jnp.float32), jnp.cumsum(step, -1)], -1)
    unseen = ~jnp.asarray(seen_mask, bool)
    first = jnp.min(jnp.where(unseen, arc, 1e3), -1)
    free = jnp.minimum(clear, first)
    return _best_maneuver(free, paths_w[:, -1, 2], cfg, allowed, "choose_emergency_cloud")


# The reactive policy's controller (the Ross et al. arm, introspect_jax.planning.reactive).


def lateral_command(state: MAVState, path_w: ArrayLike, cfg: ControlConfig = ControlConfig()):
    """The lateral command that flies ``path_w`` float (S, 3) (world frame): the camera-x
    (right) component of pure pursuit's desired velocity ``v_des = speed * unit(carrot - p)``
    (:func:`control_step`), m/s, positive to the right; float32 (). The expert's label of a
    state in the reactive action space (forward speed fixed, heading held)."""
    path_w = jnp.asarray(path_w, jnp.float32)
    _, _, carrot = pursuit_targets(path_w, state.position, cfg.lookahead)
    to = carrot - state.position
    v_des = cfg.speed * to / jnp.maximum(jnp.linalg.norm(to), 1e-6)
    right = camera_rotation(state.yaw)[:, 0]
    return jnp.dot(v_des, right).astype(jnp.float32)


def reactive_control_step(
    state: MAVState,
    lateral: ArrayLike,
    altitude: ArrayLike,
    goal_yaw: ArrayLike,
    dt: float,
    cfg: ControlConfig = ControlConfig(),
    *,
    k_altitude: float = 1.0,
    max_climb: float = 0.5,
) -> MAVState:
    """One step of the reactive controller: forward at ``cfg.speed`` along the heading, the
    ``lateral`` command (m/s, camera x, positive right), and a height hold; the heading turns
    towards ``goal_yaw``.

    The desired velocity is ``speed * forward + lateral * right + clip(k_altitude * (altitude -
    z), +-max_climb) * up`` (forward and right of the level camera at the current yaw); the
    acceleration ``kd * (v_des - v)``, clipped to ``max_accel``; the yaw rate ``k_yaw * (goal_yaw
    - yaw)``, clipped to ``max_yaw_rate``; semi-implicit Euler and the speed limit as
    :func:`control_step`. Returns the new :class:`MAVState`."""
    p, v, yaw = state
    R = camera_rotation(yaw)
    right, fwd = R[:, 0], R[:, 2]
    climb = jnp.clip(
        k_altitude * (jnp.asarray(altitude, jnp.float32) - p[2]), -max_climb, max_climb
    )
    up = jnp.asarray([0.0, 0.0, 1.0], jnp.float32)
    v_des = cfg.speed * fwd + jnp.asarray(lateral, jnp.float32) * right + climb * up
    a = cfg.kd * (v_des - v)
    a = a * jnp.minimum(1.0, cfg.max_accel / jnp.maximum(jnp.linalg.norm(a), 1e-9))
    v = v + a * dt
    v = v * jnp.minimum(1.0, cfg.max_speed / jnp.maximum(jnp.linalg.norm(v), 1e-9))
    p = p + v * dt
    rate = jnp.clip(cfg.k_yaw * _wrap(goal_yaw - yaw), -cfg.max_yaw_rate, cfg.max_yaw_rate)
    return MAVState(p, v, _wrap(yaw + rate * dt))
