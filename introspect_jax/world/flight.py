"""Smooth MAV flights through the forest, with the motions that hurt visual odometry.

A flight is integrated at the camera rate (``fps``) from a first-order model of a multirotor:
speed, yaw rate and climb rate follow their set points with time constants, the body banks into
turns (``roll = -atan(v * yaw_rate / g)``) and pitches with forward acceleration; the camera is
rigidly mounted looking forward (tilted down by ``camera_tilt_deg``). A schedule of segments sets
the set points:

- ``cruise``: ``speed_mps`` with a slowly wandering heading that steers around trunks ahead;
- ``fast_yaw``: a fast heading change while moving;
- ``pure_rotation``: brake to a hover, then turn on the spot (no translation: no parallax);
- ``climb``: a sudden climb of 1.5-2.5 m, then a slow descent during the next cruise;
- ``open_ground``: a pass through open ground (the forest is cleared around it).

The flight is made collision-free afterwards by :func:`~introspect_jax.world.forest.clear_around_path`
(trees within ``clearance_m`` of the flight, and within ``open_ground_radius_m`` of open-ground
frames, are removed); the avoidance keeps the number removed small.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar, NamedTuple

import numpy as np

from introspect_jax.configs import Config
from introspect_jax.world.forest import Forest

SEGMENT_LABELS = ("cruise", "fast_yaw", "pure_rotation", "climb", "open_ground")
EVENTS = SEGMENT_LABELS[1:]
_G = 9.81


@dataclasses.dataclass(frozen=True)
class FlightConfig(Config):
    """Flight model and segment schedule."""

    RANGES: ClassVar[dict[str, str]] = {
        "speed_mps": ">= 0",
        "fps": "> 0",
        "altitude_m": "> 0",
        "cruise_s": ">= 0",
        "lead_in_s": ">= 0",
        "fast_yaw_dps": ">= 0",
        "fast_yaw_s": ">= 0",
        "rotation_dps": ">= 0",
        "rotation_s": ">= 0",
        "climb_m": ">= 0",
        "climb_mps": "> 0",
        "descent_mps": "> 0",
        "open_ground_s": ">= 0",
        "open_ground_radius_m": ">= 0",
        "clearance_m": ">= 0",
        "wander_dps": ">= 0",
        "avoid_lookahead_m": "> 0",
        "avoid_dps": ">= 0",
        "speed_tau_s": "> 0",
        "brake_tau_s": "> 0",
        "yaw_tau_s": "> 0",
        "climb_tau_s": "> 0",
    }

    # Cruise speed, m/s (the paper: 1.5).
    speed_mps: float = 1.5
    # Camera rate, frames per second.
    fps: float = 20.0
    # Cruise altitude of the camera, metres.
    altitude_m: float = 1.8
    # Duration of the cruise stretches between events, seconds (range).
    cruise_s: tuple[float, float] = (2.0, 4.0)
    # The flight always starts with this much cruise, seconds (lets VO initialise).
    lead_in_s: float = 2.0
    # Events between cruise stretches, each once per round in a random order; empty: cruise only.
    events: tuple[str, ...] = EVENTS
    # Fast yaw: rate (deg/s) and duration (s) ranges.
    fast_yaw_dps: tuple[float, float] = (90.0, 150.0)
    fast_yaw_s: tuple[float, float] = (0.8, 1.4)
    # Pure rotation: rate (deg/s) and duration of the turn on the spot (s).
    rotation_dps: tuple[float, float] = (40.0, 80.0)
    rotation_s: tuple[float, float] = (1.5, 2.5)
    # Climb: height gain (m) and climb rate (m/s); descent rate afterwards (m/s).
    climb_m: tuple[float, float] = (1.5, 2.5)
    climb_mps: float = 2.0
    descent_mps: float = 0.4
    # Open ground: duration (s) and radius of the clearing around those frames (m).
    open_ground_s: tuple[float, float] = (2.5, 4.0)
    open_ground_radius_m: float = 7.0
    # Free space kept around the camera centre: trunk surface, crowns, bushes (m).
    clearance_m: float = 0.6
    # Cruise heading wander: standard deviation of the yaw-rate set point, deg/s.
    wander_dps: float = 15.0
    # Cruise trunk avoidance: look-ahead (m) and largest avoidance yaw rate (deg/s).
    avoid_lookahead_m: float = 5.0
    avoid_dps: float = 70.0
    # Time constants of speed, yaw rate and climb rate, seconds.
    speed_tau_s: float = 0.5
    brake_tau_s: float = 0.2
    yaw_tau_s: float = 0.2
    climb_tau_s: float = 0.25
    # Downward tilt of the camera on the body, degrees.
    camera_tilt_deg: float = 5.0

    def __post_init__(self):
        bad = [e for e in self.events if e not in EVENTS]
        if bad:
            raise ValueError(f"FlightConfig.events: unknown {bad}; choose from {EVENTS}")
        if not self.fps > 0 or not self.speed_mps >= 0:
            raise ValueError("FlightConfig: need fps > 0 and speed_mps >= 0")


class Flight(NamedTuple):
    """A flight of N frames.

    Attributes:
      T_w_c: float64 (N, 4, 4) camera poses (camera to world).
      labels: list of N segment labels (:data:`SEGMENT_LABELS`).
      omega_c: float64 (N, 3) camera angular velocity, rad/s, camera frame.
      vel_c: float64 (N, 3) camera velocity, m/s, camera frame.
      clear_radius: float64 (N,) free radius kept around each position (metres).
    """

    T_w_c: np.ndarray
    labels: list
    omega_c: np.ndarray
    vel_c: np.ndarray
    clear_radius: np.ndarray


def _rz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _ry(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rx(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


# Camera axes in the body frame (body: x forward, y left, z up; camera: x right, y down, z fwd).
R_BODY_CAM = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def camera_pose(position, yaw, pitch=0.0, roll=0.0, tilt=0.0) -> np.ndarray:
    """``T_w_c`` float64 (4, 4) of a forward-looking camera on a body at ``position`` (3,).

    Angles in radians: yaw about world z (0 = looking along +x, counter-clockwise positive),
    pitch positive nose-down, roll positive right side down, tilt = extra downward camera tilt.
    """
    T = np.eye(4)
    T[:3, :3] = _rz(yaw) @ _ry(pitch) @ _rx(roll) @ _ry(tilt) @ R_BODY_CAM
    T[:3, 3] = position
    return T


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation vector (..., 3) of rotation matrices (..., 3, 3) (numpy, angles < pi)."""
    R = np.asarray(R, np.float64)
    cos = np.clip((np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    th = np.arccos(cos)
    v = np.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1
    )
    s = np.sin(th)
    scale = np.where(th < 1e-6, 0.5 + th**2 / 12.0, th / (2.0 * np.where(th < 1e-6, 1.0, s)))
    return v * scale[..., None]


def camera_velocities(T_w_c: np.ndarray, fps: float) -> tuple[np.ndarray, np.ndarray]:
    """Angular (rad/s) and linear (m/s) velocity (N, 3) in the camera frame by central differences
    of poses (N, 4, 4) sampled at ``fps`` (one-sided at the ends)."""
    T = np.asarray(T_w_c, np.float64)
    n = T.shape[0]
    if n < 2:
        return np.zeros((n, 3)), np.zeros((n, 3))
    lo = np.clip(np.arange(n) - 1, 0, n - 1)
    hi = np.clip(np.arange(n) + 1, 0, n - 1)
    dt = (hi - lo) / fps
    R = T[:, :3, :3]
    dR = np.einsum("nji,njk->nik", R[lo], R[hi])  # R_lo^T R_hi, in the lo camera frame
    omega = so3_log(dR) / dt[:, None]
    vel_w = (T[hi, :3, 3] - T[lo, :3, 3]) / dt[:, None]
    vel_c = np.einsum("nji,nj->ni", R, vel_w)
    return omega, vel_c


def _schedule(cfg: FlightConfig, n: int, rng: np.random.Generator):
    """List of (label, frames, params) covering at least n frames."""
    fps = cfg.fps
    out = [("cruise", max(1, round(cfg.lead_in_s * fps)), {})]
    total = out[0][1]
    bag: list[str] = []
    while total < n:
        if cfg.events:
            if not bag:  # shuffled bag: every event comes once per round, in random order
                bag = [cfg.events[i] for i in rng.permutation(len(cfg.events))]
            ev = bag.pop()
            sign = float(rng.choice([-1.0, 1.0]))
            if ev == "fast_yaw":
                p = dict(rate=np.deg2rad(rng.uniform(*cfg.fast_yaw_dps)) * sign)
                m = round(rng.uniform(*cfg.fast_yaw_s) * fps)
            elif ev == "pure_rotation":
                rot = round(rng.uniform(*cfg.rotation_s) * fps)
                p = dict(rate=np.deg2rad(rng.uniform(*cfg.rotation_dps)) * sign, rotate=rot)
                m = rot + round(5.0 * cfg.brake_tau_s * fps)
            elif ev == "climb":
                dz = rng.uniform(*cfg.climb_m)
                p = dict(dz=dz)
                m = round((dz / max(cfg.climb_mps, 1e-3) + 3.0 * cfg.climb_tau_s) * fps)
            else:
                m = round(rng.uniform(*cfg.open_ground_s) * fps)
                p = {}
            out.append((ev, max(1, m), p))
            total += max(1, m)
        c = max(1, round(rng.uniform(*cfg.cruise_s) * fps))
        out.append(("cruise", c, {}))
        total += c
    return out


def _avoid_rate(pos, yaw, forest: Forest, cfg: FlightConfig) -> float:
    """Yaw-rate set point (rad/s) steering away from trunks ahead (0 if none)."""
    if forest.num_trees == 0:
        return 0.0
    ax = forest.trunk_axis.astype(np.float64)
    # Trunk centre at the camera's height (leaning trunks move with height).
    at_h = forest.trunk_base[:, :2] + ax[:, :2] * (pos[2] / np.maximum(ax[:, 2], 1e-3))[:, None]
    rel = at_h - pos[None, :2]
    fwd = np.array([np.cos(yaw), np.sin(yaw)])
    along = rel @ fwd
    lateral = rel[:, 0] * fwd[1] * -1.0 + rel[:, 1] * fwd[0]  # > 0: trunk to the left
    reach = forest.trunk_radius + cfg.clearance_m + 0.8
    L = cfg.avoid_lookahead_m
    m = (along > 0.0) & (along < L) & (np.abs(lateral) < reach)
    if not m.any():
        return 0.0
    push = (1.0 - along[m] / L) * (1.0 - np.abs(lateral[m]) / reach[m])
    side = np.where(lateral[m] >= 0.0, -1.0, 1.0)  # trunk left -> turn right (negative)
    return float(np.clip(np.sum(side * push) * 3.0, -1.0, 1.0)) * np.deg2rad(cfg.avoid_dps)


def generate_flight(
    forest: Forest,
    cfg: FlightConfig,
    num_frames: int,
    rng: np.random.Generator,
    *,
    start=(0.0, 0.0),
) -> Flight:
    """Integrates a flight of ``num_frames`` frames through ``forest`` (see module doc).

    Args:
      forest: the forest to avoid (trunks); clear it with ``clear_radius`` afterwards.
      cfg: flight parameters.
      num_frames: N >= 1.
      rng: numpy Generator (schedule, heading wander, start heading).
      start: (x, y) start position, metres.

    Returns:
      A :class:`Flight`.
    """
    if num_frames < 1:
        raise ValueError(f"generate_flight: num_frames must be >= 1, got {num_frames}")
    dt = 1.0 / cfg.fps
    sched = _schedule(cfg, num_frames, rng)
    a = lambda tau: 1.0 - np.exp(-dt / max(tau, 1e-6))
    pos = np.array([start[0], start[1], cfg.altitude_m], np.float64)
    yaw = rng.uniform(-np.pi, np.pi)
    speed, yaw_rate, vz, wander = cfg.speed_mps, 0.0, 0.0, 0.0
    z_target = cfg.altitude_m
    tilt = np.deg2rad(cfg.camera_tilt_deg)
    poses, labels, clear = [], [], []
    prev_speed = speed
    wander_std = np.deg2rad(cfg.wander_dps)
    for label, m, p in sched:
        if label == "climb":
            z_target = pos[2] + p["dz"]
        for k in range(m):
            if len(poses) == num_frames:
                break
            lab = label
            v_set, yr_set, tau_v = cfg.speed_mps, 0.0, cfg.speed_tau_s
            # Ornstein-Uhlenbeck heading wander (correlation time about 1.5 s).
            wander += -wander * dt / 1.5 + wander_std * np.sqrt(2.0 * dt / 1.5) * rng.normal()
            if label in ("cruise", "climb"):
                yr_set = wander + _avoid_rate(pos, yaw, forest, cfg)
            elif label == "open_ground":
                yr_set = 0.5 * wander
            elif label == "fast_yaw":
                yr_set = p["rate"]
            elif label == "pure_rotation":
                v_set, tau_v = 0.0, cfg.brake_tau_s
                rotating = k >= m - p["rotate"]
                yr_set = p["rate"] if rotating else 0.0
                z_target = min(z_target, pos[2]) if k == 0 else z_target  # hold altitude
                lab = "pure_rotation" if speed < 0.02 and abs(vz) < 0.02 else "cruise"
            if label != "climb" and z_target > cfg.altitude_m and label != "pure_rotation":
                z_target = max(cfg.altitude_m, z_target - cfg.descent_mps * dt)
            vz_set = np.clip(
                (z_target - pos[2]) / max(4.0 * cfg.climb_tau_s, dt), -cfg.climb_mps, cfg.climb_mps
            )
            speed += (v_set - speed) * a(tau_v)
            if v_set == 0.0 and speed < 0.01:
                speed = 0.0
            yaw_rate += (yr_set - yaw_rate) * a(cfg.yaw_tau_s)
            vz += (vz_set - vz) * a(cfg.climb_tau_s)
            acc = (speed - prev_speed) / dt
            prev_speed = speed
            pitch = np.arctan(acc / _G)
            roll = -np.arctan(speed * yaw_rate / _G)
            poses.append(camera_pose(pos.copy(), yaw, pitch, roll, tilt))
            labels.append(lab)
            clear.append(cfg.open_ground_radius_m if label == "open_ground" else cfg.clearance_m)
            # Integrate to the next frame.
            yaw += yaw_rate * dt
            pos[0] += np.cos(yaw) * speed * dt
            pos[1] += np.sin(yaw) * speed * dt
            pos[2] = max(0.8, pos[2] + vz * dt)
    T = np.stack(poses)
    omega, vel = camera_velocities(T, cfg.fps)
    return Flight(T_w_c=T, labels=labels, omega_c=omega, vel_c=vel, clear_radius=np.asarray(clear))
