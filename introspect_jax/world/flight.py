"""Smooth MAV flights through the forest, with the motions that hurt visual odometry.

A flight is integrated at the camera rate (``fps``) from a first-order model of a multirotor:
speed, yaw rate and climb rate follow their set points with time constants, the body banks into
turns (``roll = -atan(v * yaw_rate / g)``) and pitches with forward acceleration; the camera is
rigidly mounted looking forward (tilted down by ``camera_tilt_deg``). A schedule of segments sets
the set points; each frame is labelled with its segment (mode):

- ``cruise``: ``speed_mps`` with a slowly wandering heading that steers around trunks ahead;
- ``fast_yaw``: a fast heading change while moving (strong inter-frame rotation);
- ``pure_rotation``: brake to a hover (labelled ``cruise``), then turn on the spot (no
  translation: no parallax);
- ``climb``: a sudden climb of 1.5-2.5 m, then a slow descent during the next cruise;
- ``open_ground``: a pass through open ground (the forest is cleared around it: a scene unlike
  the forest the networks train on);
- ``close_pass``: cruise past a trunk whose surface comes within ``close_pass_m`` (0.9-1.3 m) of
  the camera centre, 80 % of the way through the segment (a close obstacle; the trunk is added
  to the forest, :attr:`Flight.close_trunks`, where the clearing keeps it);
- ``exposure``: cruise while the scene radiance is multiplied by ``exposure_factor`` (x4-x8, out
  of shade into sun) for the first half of the segment, then back to 1
  (:attr:`Flight.radiance_scale`): the lagging auto-exposure over-exposes, then under-exposes;
- ``shake``: cruise with a strong angular vibration of the camera (peak 150-300 deg/s at
  2.5-4 Hz about all three axes): large inter-frame rotation and motion blur.

Declared shares and the scheduling rule. :meth:`FlightConfig.shares` fixes the share of all
frames in each mode before any flight is drawn: ``event_share`` (0.45) split among ``events``
in proportion to their ``<event>_weight``; cruise has the rest (the lead-in counts as cruise).
For a flight of N frames, event e has a quota of ``share_e * N`` labelled frames; its segments
(each with a duration drawn from its range) are taken whole while they fit the quota, and the
one that would overshoot is taken with probability (quota left) / (its frames), so each mode's
count is within one segment of its quota and equal to it in expectation (short flights, such
as 80 frames, meet the shares on average over flights). The segments are spread evenly: the
j-th of an event's J segments sits at ``(j + u) / J`` of the flight (u uniform), sorted. The
flight starts with ``lead_in_s`` of cruise; the cruise frames left after the lead-in and the
events are split among the stretches after each event in proportion to draws from
``cruise_s`` (so the stretches may be shorter or longer than ``cruise_s``). When the events
do not fit (a short flight drew more than its room), the flight ends where the frames run out.
Everything is drawn from the flight's generator: the same seed, the same schedule.
``events=()`` is cruise only.

The flight is made collision-free afterwards by :func:`~introspect_jax.world.forest.clear_around_path`
(trees within ``clearance_m`` of the flight, and within ``open_ground_radius_m`` of open-ground
frames, are removed); the avoidance keeps the number removed small. A close-pass trunk is placed
only where the clearing keeps it (``close_pass_m[0] > clearance_m``); if neither side of the
path allows one, that segment is relabelled ``cruise`` (rare).
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar, NamedTuple

import numpy as np

from introspect_jax.configs import Config
from introspect_jax.world.forest import Forest, add_trees, clear_around_path

SEGMENT_LABELS = (
    "cruise",
    "fast_yaw",
    "pure_rotation",
    "climb",
    "open_ground",
    "close_pass",
    "exposure",
    "shake",
)
# Every event (failure mode); pass ``FlightConfig(events=ALL_EVENTS)`` for all of them.
ALL_EVENTS = SEGMENT_LABELS[1:]
# The default ``FlightConfig.events`` (the first four failure modes).
EVENTS = ALL_EVENTS[:4]
_G = 9.81


@dataclasses.dataclass(frozen=True)
class FlightConfig(Config):
    """Flight model and segment schedule (declared share of frames per mode: :meth:`shares`)."""

    RANGES: ClassVar[dict[str, str]] = {
        "speed_mps": ">= 0",
        "fps": "> 0",
        "altitude_m": "> 0",
        "cruise_s": ">= 0",
        "lead_in_s": ">= 0",
        "event_share": "[0, 1)",
        "fast_yaw_weight": ">= 0",
        "pure_rotation_weight": ">= 0",
        "climb_weight": ">= 0",
        "open_ground_weight": ">= 0",
        "close_pass_weight": ">= 0",
        "exposure_weight": ">= 0",
        "shake_weight": ">= 0",
        "fast_yaw_dps": ">= 0",
        "fast_yaw_s": "> 0",
        "rotation_dps": ">= 0",
        "rotation_s": "> 0",
        "climb_m": ">= 0",
        "climb_mps": "> 0",
        "descent_mps": "> 0",
        "open_ground_s": "> 0",
        "open_ground_radius_m": ">= 0",
        "close_pass_s": "> 0",
        "close_pass_m": "> 0",
        "close_pass_radius_m": "> 0",
        "exposure_s": "> 0",
        "exposure_factor": "> 0",
        "exposure_bright": "(0, 1]",
        "shake_s": "> 0",
        "shake_dps": ">= 0",
        "shake_hz": "> 0",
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
    # Relative lengths of the cruise stretches between events, seconds (range; the stretches
    # are scaled together to the cruise frames the declared shares leave, see the module doc).
    cruise_s: tuple[float, float] = (2.0, 4.0)
    # The flight always starts with this much cruise, seconds (lets VO initialise).
    lead_in_s: float = 2.0
    # Events (failure modes) the flight has; empty: cruise only. Default: all of ALL_EVENTS
    # (EVENTS: the four of earlier versions).
    events: tuple[str, ...] = ALL_EVENTS
    # Declared share of all frames (lead-in included) in events, split among ``events`` in
    # proportion to their weights; the rest is cruise.
    event_share: float = 0.45
    # Relative weights of the events in ``event_share`` (with ALL_EVENTS: 6 % of frames for a
    # weight of 4, 7.5 % for 5).
    fast_yaw_weight: float = 4.0
    pure_rotation_weight: float = 4.0
    climb_weight: float = 4.0
    open_ground_weight: float = 5.0
    close_pass_weight: float = 4.0
    exposure_weight: float = 5.0
    shake_weight: float = 4.0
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
    # Close pass: duration (s), closest distance from the camera centre to the passed trunk's
    # surface (m; must exceed clearance_m), and that trunk's radius (m). The closest approach
    # is 80 % of the way through the segment (the trunk is in view, close, before it).
    close_pass_s: tuple[float, float] = (1.5, 2.5)
    close_pass_m: tuple[float, float] = (0.9, 1.3)
    close_pass_radius_m: tuple[float, float] = (0.15, 0.3)
    # Exposure: duration (s) and scene radiance factor (out of shade into sun); the radiance
    # is multiplied for the first ``exposure_bright`` of the segment, then back to 1 (into
    # shade again), so the lagging auto-exposure over-exposes, then under-exposes.
    exposure_s: tuple[float, float] = (2.0, 3.0)
    exposure_factor: tuple[float, float] = (4.0, 8.0)
    exposure_bright: float = 0.5
    # Shake: duration (s), peak angular rate (deg/s) and frequency (Hz) of an angular
    # vibration of the camera about all three axes (inter-frame rotation, motion blur).
    shake_s: tuple[float, float] = (1.0, 2.0)
    shake_dps: tuple[float, float] = (150.0, 300.0)
    shake_hz: tuple[float, float] = (2.5, 4.0)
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
        bad = [e for e in self.events if e not in ALL_EVENTS]
        if bad:
            raise ValueError(f"FlightConfig.events: unknown {bad}; choose from {ALL_EVENTS}")
        if len(set(self.events)) != len(self.events):
            raise ValueError(f"FlightConfig.events: repeated names in {self.events}")
        if not self.fps > 0 or not self.speed_mps >= 0:
            raise ValueError("FlightConfig: need fps > 0 and speed_mps >= 0")
        if self.events and self.event_share > 0 and not sum(self._weights().values()) > 0:
            raise ValueError("FlightConfig: the weights of the events are all 0")
        if "close_pass" in self.events and not self.close_pass_m[0] > self.clearance_m:
            raise ValueError("FlightConfig: need close_pass_m[0] > clearance_m")
        for name in (
            "cruise_s",
            "fast_yaw_s",
            "rotation_s",
            "open_ground_s",
            "close_pass_s",
            "exposure_s",
            "shake_s",
            "close_pass_m",
            "exposure_factor",
            "shake_hz",
        ):
            lo, hi = getattr(self, name)
            if not lo <= hi:
                raise ValueError(f"FlightConfig.{name}: need lo <= hi, got {(lo, hi)}")

    def _weights(self) -> dict[str, float]:
        return {e: float(getattr(self, f"{e}_weight")) for e in self.events}

    def shares(self) -> dict[str, float]:
        """Declared share of all frames per label (:data:`SEGMENT_LABELS`; 0 for events not
        in ``events``); they add up to 1."""
        w = self._weights()
        tot = sum(w.values())
        out = {lab: 0.0 for lab in SEGMENT_LABELS}
        for e, we in w.items():
            out[e] = self.event_share * we / tot if tot > 0 else 0.0
        out["cruise"] = 1.0 - sum(out[e] for e in ALL_EVENTS)
        return out


class Flight(NamedTuple):
    """A flight of N frames.

    Attributes:
      T_w_c: float64 (N, 4, 4) camera poses (camera to world).
      labels: list of N segment labels (:data:`SEGMENT_LABELS`).
      omega_c: float64 (N, 3) camera angular velocity, rad/s, camera frame.
      vel_c: float64 (N, 3) camera velocity, m/s, camera frame.
      clear_radius: float64 (N,) free radius kept around each position (metres).
      radiance_scale: float64 (N,) factor on the scene radiance (``exposure`` events; else 1).
      close_trunks: float64 (K, 3) trunks the ``close_pass`` segments pass, rows
        ``(x, y, radius)`` (vertical; add them with :func:`~introspect_jax.world.forest.add_trees`
        before clearing: the clearing keeps them).
    """

    T_w_c: np.ndarray
    labels: list
    omega_c: np.ndarray
    vel_c: np.ndarray
    clear_radius: np.ndarray
    radiance_scale: np.ndarray | None = None
    close_trunks: np.ndarray | None = None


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


def _draw_event(ev: str, cfg: FlightConfig, rng: np.random.Generator):
    """One event segment: (label, labelled frames k, cruise frames before them b, params)."""
    fps = cfg.fps
    sign = float(rng.choice([-1.0, 1.0]))
    frames = lambda r: max(1, round(rng.uniform(*r) * fps))
    b, p = 0, {}
    if ev == "fast_yaw":
        p = dict(rate=np.deg2rad(rng.uniform(*cfg.fast_yaw_dps)) * sign)
        k = frames(cfg.fast_yaw_s)
    elif ev == "pure_rotation":
        k = frames(cfg.rotation_s)
        p = dict(rate=np.deg2rad(rng.uniform(*cfg.rotation_dps)) * sign)
        b = round(5.0 * cfg.brake_tau_s * fps)  # braking to a hover: labelled cruise
    elif ev == "climb":
        dz = rng.uniform(*cfg.climb_m)
        p = dict(dz=dz)
        k = max(1, round((dz / max(cfg.climb_mps, 1e-3) + 3.0 * cfg.climb_tau_s) * fps))
    elif ev == "open_ground":
        k = frames(cfg.open_ground_s)
    elif ev == "close_pass":
        k = frames(cfg.close_pass_s)
        p = dict(
            side=sign,
            dist=rng.uniform(*cfg.close_pass_m),
            radius=rng.uniform(*cfg.close_pass_radius_m),
        )
    elif ev == "exposure":
        k = frames(cfg.exposure_s)
        p = dict(factor=rng.uniform(*cfg.exposure_factor))
    elif ev == "shake":
        k = frames(cfg.shake_s)
        rate = np.deg2rad(rng.uniform(*cfg.shake_dps))
        hz = rng.uniform(*cfg.shake_hz) * rng.uniform(0.8, 1.2, 3)  # per axis
        # Peak rate of each axis rate / sqrt(3): the total is about ``rate``.
        p = dict(hz=hz, amp=rate / np.sqrt(3.0) / (2.0 * np.pi * hz), phase=rng.uniform(0, 6.3, 3))
    else:  # pragma: no cover - checked by FlightConfig
        raise ValueError(ev)
    return ev, k, b, p


def _schedule(cfg: FlightConfig, n: int, rng: np.random.Generator):
    """List of (label, frames, params) covering n frames (module doc: the scheduling rule)."""
    fps = cfg.fps
    lead = min(n, max(1, round(cfg.lead_in_s * fps)))
    if not cfg.events:
        # Cruise only: the cruise stretches of earlier versions are drawn (and dropped: every
        # frame is cruise), so a calm flight is the same flight as before for a seed.
        total = max(1, round(cfg.lead_in_s * fps))
        while total < n:
            total += max(1, round(rng.uniform(*cfg.cruise_s) * fps))
        return [("cruise", n, {})]
    shares = cfg.shares()
    segs = []
    for ev in cfg.events:
        quota, count = shares[ev] * n, 0
        while count < quota:
            seg = _draw_event(ev, cfg, rng)
            k = seg[1]
            # Whole segments while they fit the quota; the last one with probability
            # (what is left) / k, so the expected count is the quota.
            if count + k > quota and rng.random() >= (quota - count) / k:
                break
            segs.append(seg)
            count += k
    # Spread each event's segments evenly over the flight (the j-th of J at (j + u) / J).
    keys, by_ev = [], {}
    for seg in segs:
        j = by_ev[seg[0]] = by_ev.get(seg[0], -1) + 1
        keys.append(j)
    tot = {e: c + 1 for e, c in by_ev.items()}
    keys = [(j + rng.uniform()) / tot[seg[0]] for j, seg in zip(keys, segs, strict=True)]
    segs = [segs[i] for i in np.argsort(keys, kind="stable")]
    # A close pass next to an open-ground pass would lose its trunk to the clearing: move it
    # to the nearest place with no open ground beside it (if there is one).
    near_og = lambda sq, i: any(
        0 <= j < len(sq) and j != i and sq[j][0] == "open_ground" for j in (i - 1, i + 1)
    )
    for i in range(len(segs)):
        if segs[i][0] != "close_pass" or not near_og(segs, i):
            continue
        for j in sorted(range(len(segs)), key=lambda j: abs(j - i)):
            sq = list(segs)
            sq[i], sq[j] = sq[j], sq[i]
            if segs[j][0] not in ("open_ground", "close_pass") and not near_og(sq, j):
                if not (sq[i][0] == "open_ground" or near_og(sq, i) and sq[i][0] == "close_pass"):
                    segs = sq
                    break
    # Cruise stretches after each event share the cruise frames that are left.
    left = n - lead - sum(k + b for _, k, b, _ in segs)
    gaps = np.zeros(len(segs), int)
    if segs and left > 0:
        u = rng.uniform(*cfg.cruise_s, len(segs)) + 1e-9
        x = left * u / u.sum()
        gaps = np.floor(x).astype(int)
        rest = left - int(gaps.sum())
        gaps[np.argsort(gaps - x, kind="stable")[:rest]] += 1  # largest remainders
    out = [("cruise", lead if segs else max(lead, n), {})]
    for (ev, k, b, p), g in zip(segs, gaps, strict=True):
        if ev == "pure_rotation":
            out.append((ev, k + b, dict(p, rotate=k)))
        else:
            out.append((ev, k, p))
        if g > 0:
            out.append(("cruise", int(g), {}))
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


def _place_close_trunks(forest: Forest, cfg: FlightConfig, pos, clear, labels, close):
    """Trunks (K, 3) ``(x, y, radius)`` passed by the close-pass segments (module doc); a
    segment whose trunk cannot be placed is relabelled ``cruise``."""
    empty = forest.select_trees(np.zeros(forest.num_trees, bool))
    empty = empty.select_bushes(np.zeros(forest.num_bushes, bool))
    placed: list[tuple[float, float, float]] = []
    lo = cfg.close_pass_m[0]
    if close and forest.num_trees:  # trunks the clearing keeps (a new one must not touch them)
        kept = clear_around_path(
            forest.select_bushes(np.zeros(forest.num_bushes, bool)), pos, clear
        )[0]
    else:
        kept = empty
    for i0, m, p in close:
        seg = np.arange(i0, min(len(pos), i0 + m))
        r, found = p["radius"], None
        # Closest approach 80 % of the way through the segment, else elsewhere in it.
        cands = [(f, sd) for f in (0.8, 0.95, 0.65, 0.5) for sd in (p["side"], -p["side"])]
        for frac, side in cands:
            ic = min(len(pos) - 1, i0 + int(round(frac * (m - 1))))
            d = np.diff(pos[max(0, ic - 2) : ic + 3, :2], axis=0).sum(0)
            if np.linalg.norm(d) < 1e-6:  # no motion (cannot happen at cruise speed)
                d = np.array([1.0, 0.0])
            fwd = d / np.linalg.norm(d)
            left = np.array([-fwd[1], fwd[0]])
            off = p["dist"] + r
            for _ in range(8):
                c = pos[ic, :2] + side * off * left
                surf = np.hypot(*(pos[:, :2] - c).T) - r  # camera centre to the trunk surface
                if surf.min() < lo - 1e-3:  # the path bends towards it: move it out
                    off += lo - surf.min() + 0.02
                    continue
                ok = surf.min() <= cfg.close_pass_m[1] and int(np.argmin(surf)) in seg
                ok = ok and bool(np.all(surf > clear + 1e-3))
                others = [(kept.trunk_base[:, :2], kept.trunk_radius)]
                if placed:
                    q = np.asarray(placed)
                    others.append((q[:, :2], q[:, 2]))
                for xy, rr in others:
                    ok = ok and bool(np.all(np.hypot(*(xy - c).T) > rr + r + 0.2))
                if ok:  # the clearing must keep it (its crown too)
                    one = add_trees(empty, [(c[0], c[1], r)])
                    ok = clear_around_path(one, pos, clear, bushes=False)[1] == 0
                if ok:
                    found = (float(c[0]), float(c[1]), float(r))
                break
            if found:
                break
        if found:
            placed.append(found)
        else:
            for i in seg:
                labels[i] = "cruise"
    return np.asarray(placed, np.float64).reshape(-1, 3)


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
    poses, labels, clear, scale, close = [], [], [], [], []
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
            shake = np.zeros(3)
            if label in ("cruise", "climb", "close_pass", "exposure", "shake"):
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
                # Braking (and any frame still translating): cruise.
                still = rotating and speed < 0.02 and abs(vz) < 0.02
                lab = "pure_rotation" if still else "cruise"
            if label == "shake":
                env = min(1.0, (k + 1) / 3.0, (m - k) / 3.0)  # taper in and out over 3 frames
                shake = env * p["amp"] * np.sin(2.0 * np.pi * p["hz"] * k * dt + p["phase"])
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
            poses.append(
                camera_pose(pos.copy(), yaw + shake[2], pitch + shake[0], roll + shake[1], tilt)
            )
            labels.append(lab)
            clear.append(cfg.open_ground_radius_m if label == "open_ground" else cfg.clearance_m)
            bright = label == "exposure" and k < max(1, round(cfg.exposure_bright * m))
            scale.append(p["factor"] if bright else 1.0)
            if label == "close_pass" and k == 0:
                close.append((len(poses) - 1, m, p))
            # Integrate to the next frame.
            yaw += yaw_rate * dt
            pos[0] += np.cos(yaw) * speed * dt
            pos[1] += np.sin(yaw) * speed * dt
            pos[2] = max(0.8, pos[2] + vz * dt)
    T = np.stack(poses)
    trunks = _place_close_trunks(forest, cfg, T[:, :3, 3], np.asarray(clear), labels, close)
    omega, vel = camera_velocities(T, cfg.fps)
    return Flight(
        T_w_c=T,
        labels=labels,
        omega_c=omega,
        vel_c=vel,
        clear_radius=np.asarray(clear, np.float64),
        radiance_scale=np.asarray(scale, np.float64),
        close_trunks=trunks,
    )
