"""The safety pilot of one flight (host side: it sees the true geometry, :mod:`.hazard`).

After every control step the pilot tests the vehicle's new state: if, with its new velocity, it
would touch a trunk, crown, bush or the ground within ``ttc_s``, the pilot intervenes: the
intervention is counted, and the vehicle is put back on a safe state (flown back along the path
it came by, ``reset_back_m`` or more, to a point ``reset_clearance_m`` clear, turned towards
free space near the goal direction, hovering; an intervention within ``reset_repeat_m`` of the
previous one goes back one more ``reset_back_m`` each time, as a pilot would rather than hand
back the same state: the loop is deterministic, so the same reset would replay the same
failure). The path flown is kept continuous across resets (the pilot flew it back).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from introspect_jax.sim.hazard import Obstacles, safe_reset


@dataclasses.dataclass(frozen=True)
class Intervention:
    """One intervention: ``kind`` of obstacle, ``ttc_s`` seconds to contact, ``position`` (3,)
    where the pilot took over, ``reset_to`` (3,) and ``reset_yaw`` the state handed back,
    ``repeat`` how many interventions in a row came within ``reset_repeat_m``."""

    kind: str
    ttc_s: float
    position: np.ndarray
    reset_to: np.ndarray
    reset_yaw: float
    repeat: int


class Pilot:
    """The safety pilot of one flight.

    Args:
      obstacles: the world's true geometry.
      start: float (3,) where the flight starts.
      cfg: the :class:`~introspect_jax.sim.flight.ClosedLoopConfig` (``ttc_s``, ``ttc_step_m``,
        ``reset_*``).
      radius: the vehicle's radius, metres; margin: the planner's collision margin (a free
        heading keeps ``radius + margin``); goal_yaw: the goal direction, rad.
    """

    def __init__(self, obstacles: Obstacles, start, cfg, *, radius: float, margin: float,
                 goal_yaw: float):  # fmt: skip
        self.obstacles = obstacles
        self.cfg = cfg
        self.radius = float(radius)
        self.margin = float(margin)
        self.goal_yaw = float(goal_yaw)
        self.trail = [np.asarray(start, np.float64).copy()]
        self.last_hit: np.ndarray | None = None
        self.repeats = 0

    def check(self, position, velocity) -> Intervention | None:
        """Tests the new state; on a predicted contact returns the :class:`Intervention` (and
        the trail is cut back to the reset point), else extends the trail and returns None."""
        p = np.asarray(position, np.float64).reshape(3)
        v = np.asarray(velocity, np.float64).reshape(3)
        cfg = self.cfg
        hit = self.obstacles.time_to_contact(
            p, v, radius=self.radius, horizon_s=cfg.ttc_s, step_m=cfg.ttc_step_m
        )
        if hit is None:
            self.trail.append(p.copy())
            return None
        near = self.last_hit is not None and np.linalg.norm(p - self.last_hit) < cfg.reset_repeat_m
        self.repeats = self.repeats + 1 if near else 0
        self.last_hit = p.copy()
        path = np.stack(self.trail + [p])
        pos, yaw = safe_reset(
            self.obstacles,
            path,
            goal_yaw=self.goal_yaw,
            back_m=cfg.reset_back_m * (self.repeats + 1),
            clearance_m=cfg.reset_clearance_m,
            radius=self.radius + self.margin,
            lookahead_m=cfg.reset_lookahead_m,
            max_turn_deg=cfg.reset_max_turn_deg,
            step_deg=cfg.reset_step_deg,
        )
        # The path back to the reset point stays the trail (the pilot flew it back).
        at = np.nonzero(np.all(path == pos, axis=1))[0]
        self.trail = list(path[: int(at[-1]) + 1]) if at.size else [pos.copy()]
        return Intervention(hit[1], float(hit[0]), p, np.asarray(pos), float(yaw), self.repeats)
