"""The safety pilot: true-geometry clearance, the time-to-contact test, and the reset after an
intervention.

The pilot sees the real forest (not the vehicle's map). Obstacles are the trunks (capped
cylinders on their leaning axes), the crowns and bushes (ellipsoids) and the ground (z = 0).
:meth:`Obstacles.clearance` is the distance from a point to the nearest obstacle surface:
exact for trunks (point-to-axis-segment distance minus the radius) and the ground, and for an
ellipsoid with semi-axes ``a`` the lower bound ``(|q / a| - 1) * min(a)`` (exact for a sphere,
conservative otherwise: the map ``x -> x / a`` shrinks distances by at most ``1 / min(a)``);
negative inside.

**Intervention** (:meth:`Obstacles.time_to_contact`): the vehicle, a sphere of radius
``vehicle_radius``, would touch an obstacle within ``ttc`` seconds if it kept its current
velocity; the straight line ``p + v t``, ``0 <= t <= ttc``, is tested at steps of at most
``step_m`` metres (the current position included). With the default ``ttc = 0.5 s`` (the time
the vehicle needs to brake from 1.5 m/s at its 3 m/s^2 limit) the pilot takes over when a crash
can no longer be avoided by the autonomy.

**Reset** (:func:`safe_reset`): the pilot flies the vehicle back along the path it came by at
least ``back_m`` metres, further until the true clearance is at least ``clearance_m``, turns it
to the heading (within ``+-max_turn_deg`` of the goal direction, in ``step_deg`` steps) with the
most free space ahead (the straight ray at the vehicle's height stays ``vehicle_radius +
margin`` clear for ``lookahead_m``; among fully free headings the one nearest the goal), and
hands back control hovering (zero velocity).
"""

from __future__ import annotations

import numpy as np

from introspect_jax.world.forest import Forest, point_segment_distance

OBSTACLE_KINDS = ("trunk", "crown", "bush", "ground")


class Obstacles:
    """The forest's true geometry for the safety pilot (float64 numpy, metres, world frame)."""

    def __init__(self, forest: Forest):
        f64 = lambda a: np.asarray(a, np.float64)
        self.trunk_base = f64(forest.trunk_base).reshape(-1, 3)
        self.trunk_axis = f64(forest.trunk_axis).reshape(-1, 3)
        self.trunk_height = f64(forest.trunk_height).reshape(-1)
        self.trunk_radius = f64(forest.trunk_radius).reshape(-1)
        self.ell_center = np.concatenate(
            [f64(forest.crown_center).reshape(-1, 3), f64(forest.bush_center).reshape(-1, 3)]
        )
        self.ell_axes = np.concatenate(
            [f64(forest.crown_axes).reshape(-1, 3), f64(forest.bush_axes).reshape(-1, 3)]
        )
        self.num_crowns = int(forest.crown_center.shape[0])

    def clearances(self, points) -> np.ndarray:
        """Clearance of points (N, 3) to each kind: float64 (N, 4) metres, columns
        :data:`OBSTACLE_KINDS` (``inf`` when the forest has none of a kind)."""
        p = np.asarray(points, np.float64).reshape(-1, 3)
        n = p.shape[0]
        out = np.full((n, 4), np.inf)
        if self.trunk_radius.size:
            d = point_segment_distance(p, self.trunk_base, self.trunk_axis, self.trunk_height)
            out[:, 0] = (d - self.trunk_radius[None]).min(-1)
        if self.ell_axes.size:
            q = (p[:, None, :] - self.ell_center[None]) / self.ell_axes[None]
            d = (np.linalg.norm(q, axis=-1) - 1.0) * self.ell_axes.min(-1)[None]
            c = self.num_crowns
            if c:
                out[:, 1] = d[:, :c].min(-1)
            if d.shape[1] > c:
                out[:, 2] = d[:, c:].min(-1)
        out[:, 3] = p[:, 2]
        return out

    def clearance(self, points) -> np.ndarray:
        """Distance float64 (N,) metres from points (N, 3) to the nearest obstacle surface."""
        return self.clearances(points).min(-1)

    def time_to_contact(
        self, position, velocity, *, radius: float, horizon_s: float, step_m: float = 0.1
    ) -> tuple[float, str] | None:
        """First contact of a sphere of ``radius`` moving from ``position`` (3,) at constant
        ``velocity`` (3,) m/s within ``horizon_s`` seconds.

        Returns:
          ``(t seconds, obstacle kind)`` of the first tested point closer than ``radius`` to an
          obstacle, or None when the line stays clear.
        """
        p = np.asarray(position, np.float64).reshape(3)
        v = np.asarray(velocity, np.float64).reshape(3)
        reach = float(np.linalg.norm(v)) * horizon_s
        n = int(np.ceil(reach / max(step_m, 1e-3))) + 1
        t = np.linspace(0.0, horizon_s, n) if n > 1 else np.zeros(1)
        c = self.clearances(p[None] + t[:, None] * v[None])
        hit = c.min(-1) < radius
        if not hit.any():
            return None
        i = int(np.argmax(hit))
        return float(t[i]), OBSTACLE_KINDS[int(np.argmin(c[i]))]

    def free_distance(
        self, position, heading: float, *, radius: float, lookahead_m: float, step_m: float = 0.2
    ) -> float:
        """Metres along the horizontal ``heading`` (rad, 0 = +x, CCW) from ``position`` (3,)
        that stay ``radius`` clear (``lookahead_m`` when all of it does)."""
        p = np.asarray(position, np.float64).reshape(3)
        s = np.arange(0.0, lookahead_m + 1e-9, step_m)
        u = np.array([np.cos(heading), np.sin(heading), 0.0])
        bad = self.clearance(p[None] + s[:, None] * u[None]) < radius
        return float(s[int(np.argmax(bad))]) if bad.any() else float(lookahead_m)


def safe_reset(
    obstacles: Obstacles,
    path: np.ndarray,
    *,
    goal_yaw: float,
    back_m: float,
    clearance_m: float,
    radius: float,
    lookahead_m: float,
    max_turn_deg: float,
    step_deg: float,
) -> tuple[np.ndarray, float]:
    """The pilot's reset (module docstring): ``(position float64 (3,), yaw rad)``.

    Args:
      obstacles: the true geometry.
      path: float (N, 3) a collision-free path flown to here, oldest first (the closed loop
        gives the whole flight's, continuous across resets); the last is where the pilot took
        over.
      goal_yaw: the goal direction, rad.
      back_m: minimum path length flown back, metres.
      clearance_m: minimum true clearance of the reset position, metres.
      radius: clearance that a free heading keeps (vehicle radius + planner margin), metres.
      lookahead_m: length of a fully free heading, metres.
      max_turn_deg, step_deg: the headings tried, ``goal_yaw + k step`` within the limit.
    """
    path = np.asarray(path, np.float64).reshape(-1, 3)
    if path.shape[0] == 0:
        raise ValueError("safe_reset: the path flown is empty")
    seg = np.linalg.norm(np.diff(path, axis=0), axis=-1)
    back = np.concatenate([np.cumsum(seg[::-1])[::-1], [0.0]])  # path length from i to the end
    clear = obstacles.clearance(path)
    ok = (back >= back_m) & (clear >= clearance_m)
    # The latest such point (the least flown back); else the safest of the path.
    i = int(np.nonzero(ok)[0][-1]) if ok.any() else int(np.argmax(clear))
    pos = path[i].copy()
    k = int(np.floor(max_turn_deg / max(step_deg, 1e-6) + 1e-9))
    offsets = np.deg2rad(step_deg) * np.array(sorted(range(-k, k + 1), key=lambda j: (abs(j), j)))
    free = np.array(
        [
            obstacles.free_distance(pos, goal_yaw + o, radius=radius, lookahead_m=lookahead_m)
            for o in offsets
        ]
    )
    j = int(np.argmax(free))  # first maximum: the offsets are ordered nearest the goal first
    yaw = float((goal_yaw + offsets[j] + np.pi) % (2 * np.pi) - np.pi)
    return pos, yaw
