"""Closed-loop flight through the simulated forest, with and without introspection (§IV-D, §V-C).

At every camera frame (``fps``, 20 by default, like the dataset the introspection model was
trained on), :func:`fly_closed_loop` runs:

1. **render** the forest at the vehicle's actual pose with the camera effects
   (:class:`~introspect_jax.sim.camera.FlightCamera`: auto-exposure carried frame to frame,
   motion blur from the vehicle's motion, noise, 8-bit images);
2. **perception**: the map the planner sees (:mod:`introspect_jax.sim.perception`): the
   incremental direct VO's semi-dense map (conditions ``"vo"`` and ``"vo+introspection"``) or
   the exact rendered depth (``"exact"``, the upper bound);
3. **introspection** (when an introspector is given): its failure score of the frame
   (:class:`~introspect_jax.introspection.online.Introspector`, one jitted call: TV-L1 flow,
   two-stack network, hinge regressor). In ``"vo+introspection"`` a score above the threshold
   (the run's, 0.5) while planning deliberatively starts an **emergency maneuver**: the paper's
   pure translation in the image plane (no rotation, no forward motion), chosen among the 8
   :data:`~introspect_jax.planning.control.EMERGENCY_NAMES` by clearance in the *current map*
   (:func:`~introspect_jax.planning.control.choose_emergency`), flown at 0.5 m/s for N = 3 s
   (``emergency_duration * fps`` frames, yaw held) by the same pure pursuit + PD controller;
   alerts during it are logged but do not extend it; then deliberative planning resumes, and
   alerts start maneuvers again once the introspector's flow stack (L frames) no longer holds
   the maneuver's own sideways motion (``rearm_frames``; measured: without it, a maneuver's
   motion raised the score above 0.5 in 40 % of its frames, against 0 % in deliberative
   flight, so maneuvers chained); likewise for the first L frames after the introspector's
   (re)start (its flow stack is zeros at frame 0, and frame 0 scored 0.63 in a test flight).
   In ``"vo"`` the introspector, when
   given, only scores (passively: the same vehicle, nothing acts on the score), so one can see
   whether its alerts precede the failures;
4. **planning**: receding horizon over the 78-trajectory library on the map, every frame
   (:func:`~introspect_jax.planning.receding.plan`, with its altitude-hold cost towards
   ``altitude_m``);
5. **control**: one pure pursuit + PD step (:func:`~introspect_jax.planning.control.control_step`)
   of the point-mass vehicle model (1.5 m/s cruise, acceleration and yaw-rate limits);
6. **safety pilot** (:mod:`introspect_jax.sim.hazard`): if, with its new velocity, the vehicle
   would touch a trunk, crown, bush or the ground within ``ttc_s`` (0.5 s), the pilot
   intervenes: the intervention is counted, the vehicle is put back on a safe state (flown back
   along the path it came by, ``reset_back_m`` or more, to a point ``reset_clearance_m`` clear,
   turned towards free space near the goal direction, hovering; an intervention within
   ``reset_repeat_m`` of the previous one goes back one more ``reset_back_m`` each time, as a
   pilot would rather than hand back the same state: the loop is deterministic, so the same
   reset would replay the same failure), the perception restarts there (the VO
   from that frame's stereo depth) and the introspector forgets its flow history; the flight
   goes on.

The vehicle's pose used by the planner and controller is the true one (the paper's MAV has a
separate downward-looking camera for its pose); the VO's own pose estimate only carries its map,
so a VO failure corrupts the map the planner sees, as on the real system.

Everything is deterministic for a seed: the forest, the noise, and every computation (no
randomness but the seeded noise; XLA on CPU is deterministic).

Distance flown is the path length of the autonomous flight (deliberative and emergency; the
pilot's reset moves are not counted).
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import time
import zlib
from collections.abc import Callable
from typing import Any, ClassVar, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import tqdm

from introspect_jax.configs import Config
from introspect_jax.data.stereo import StereoConfig
from introspect_jax.planning.collision import depth_to_obstacles
from introspect_jax.planning.control import (
    EMERGENCY_NAMES,
    ControlConfig,
    MAVState,
    body_to_world,
    choose_emergency,
    control_step,
    emergency_paths,
)
from introspect_jax.planning.receding import PlannerConfig, load_library, plan
from introspect_jax.sim.camera import FlightCamera, Frame
from introspect_jax.sim.hazard import Obstacles, safe_reset
from introspect_jax.sim.perception import ExactDepth, IncrementalVO, MapSource
from introspect_jax.vo.pipeline import VOConfig
from introspect_jax.world.effects import EffectsConfig
from introspect_jax.world.forest import (
    Forest,
    ForestConfig,
    clear_around_path,
    generate_forest,
    resolve_forest_config,
)
from introspect_jax.world.render import RenderConfig

CONDITIONS = ("vo", "vo+introspection", "exact")
DELIBERATIVE, EMERGENCY = 0, 1


@dataclasses.dataclass(frozen=True)
class ClosedLoopConfig(Config):
    """One closed-loop flight: camera, perception, planner, pilot, and what is recorded."""

    RANGES: ClassVar[dict[str, str]] = {
        "image_size": ">= 16",
        "fps": "> 0",
        "duration_s": "> 0",
        "altitude_m": "> 0",
        "threshold": "[0, 1]",
        "rearm_frames": ">= 0",
        "ttc_s": "> 0",
        "ttc_step_m": "> 0",
        "reset_back_m": ">= 0",
        "reset_clearance_m": ">= 0",
        "reset_repeat_m": ">= 0",
        "reset_lookahead_m": "> 0",
        "reset_max_turn_deg": "[0, 180]",
        "reset_step_deg": "> 0",
        "forest_margin_m": ">= 0",
        "start_clear_m": ">= 0",
        "lead_s": ">= 0",
        "max_strips": ">= 1",
    }

    # Camera image (width, height), pixels: the size the introspection model was trained on.
    image_size: tuple[int, int] = (160, 120)
    # Camera (= perception, planning and control) rate, frames per second.
    fps: float = 20.0
    # Length of a flight, seconds of simulated time.
    duration_s: float = 60.0
    # Height of the camera at the start and after a reset, metres.
    altitude_m: float = 1.8
    # Planner: library, collision checking and costs, control (speed 1.5 m/s, emergency
    # maneuvers: 0.5 m/s for 3 s), altitude limits. ``goal_yaw`` is set by the world. Its
    # altitude hold (``w_hold``, per metre of a path's mean height error to altitude_m) is on:
    # without it the height drifts after every climb and "up" maneuver, and at the ceiling
    # only sideways maneuvers are left.
    planner: PlannerConfig = PlannerConfig(w_hold=0.5)
    # Renderer, camera effects and SGBM stereo (as the simulated dataset's).
    render: RenderConfig = RenderConfig()
    effects: EffectsConfig = EffectsConfig()
    stereo: StereoConfig = StereoConfig()
    # The direct VO (the introspection run's: stereo only at a start; when tracking is lost it
    # recovers by its own means, with the declared pose source).
    vo: VOConfig = VOConfig(progress=False)
    # Alert threshold on the introspector's score; None: the introspector's (the paper's 0.5).
    threshold: float | None = None
    # The emergency maneuvers the vehicle may choose from (subset of EMERGENCY_NAMES; the
    # paper's design: all 8 directions of the image plane).
    maneuvers: tuple[str, ...] = EMERGENCY_NAMES
    # Frames after a maneuver, and after the introspector's (re)start, during which alerts do
    # not start a maneuver (they are logged): the flow stack still holds the maneuver's own
    # motion, or is not yet filled (zeros at frame 0). None: the introspector's flow length L
    # (0 with a score function).
    rearm_frames: int | None = None
    # Safety pilot: intervene when contact is predicted within ttc_s seconds along the current
    # velocity (tested every ttc_step_m metres); the vehicle is a sphere of the planner's
    # ``collision.vehicle_radius``.
    ttc_s: float = 0.5
    ttc_step_m: float = 0.1
    # Reset: fly back along the path at least reset_back_m, to a point with reset_clearance_m
    # true clearance; turn (within +-reset_max_turn_deg of the goal, reset_step_deg steps) to
    # the heading with the most free space over reset_lookahead_m.
    reset_back_m: float = 1.5
    reset_clearance_m: float = 1.0
    # An intervention within reset_repeat_m of the previous one is a repeat: the k-th repeat in
    # a row goes back (k + 1) * reset_back_m (0: never escalate).
    reset_repeat_m: float = 2.0
    reset_lookahead_m: float = 5.0
    reset_max_turn_deg: float = 90.0
    reset_step_deg: float = 15.0
    # World: the forest is a square around the flight, margin metres beyond its reach; the
    # start is cleared of trees within start_clear_m.
    forest_margin_m: float = 30.0
    start_clear_m: float = 2.0
    # Statistics: an intervention "was alerted" when an alert came in the lead_s before it.
    lead_s: float = 2.0
    # Frame strips (Fig. 7c): frames at these offsets around an alert onset (and, shifted to end
    # at 0, before an intervention), at most max_strips of each kind per flight.
    strip_offsets: tuple[int, ...] = (-6, -3, 0, 3, 6)
    max_strips: int = 3

    def __post_init__(self):
        if not self.fps > 0 or not self.duration_s > 0:
            raise ValueError("ClosedLoopConfig: fps and duration_s must be > 0")
        if self.ttc_s < 0 or self.ttc_step_m <= 0:
            raise ValueError("ClosedLoopConfig: need ttc_s >= 0 and ttc_step_m > 0")
        if self.reset_back_m < 0 or self.reset_repeat_m < 0:
            raise ValueError("ClosedLoopConfig: need reset_back_m >= 0 and reset_repeat_m >= 0")
        if not self.strip_offsets or list(self.strip_offsets) != sorted(self.strip_offsets):
            raise ValueError("ClosedLoopConfig.strip_offsets must be non-empty and increasing")
        if self.threshold is not None and not np.isfinite(self.threshold):
            raise ValueError("ClosedLoopConfig.threshold must be finite or None")
        bad = [m for m in self.maneuvers if m not in EMERGENCY_NAMES]
        if bad or not self.maneuvers:
            raise ValueError(
                f"ClosedLoopConfig.maneuvers: unknown {bad}; choose from {EMERGENCY_NAMES}"
            )

    @property
    def num_frames(self) -> int:
        return int(round(self.duration_s * self.fps))


# ---------------------------------------------------------------------------------------------
# The world of a flight.


class World(NamedTuple):
    """A forest to fly through: start (3,) metres (world, z up), start and goal yaw (rad)."""

    forest: Forest
    forest_cfg: ForestConfig
    start: np.ndarray
    start_yaw: float
    goal_yaw: float
    name: str
    seed: int


def make_world(forest: str | ForestConfig, seed: int, cfg: ClosedLoopConfig) -> World:
    """The forest of a flight: a preset (``low_density``, ``high_density``, ...) or a config,
    drawn from ``seed`` in a square that covers the flight's reach along +x (``speed *
    duration``) with ``forest_margin_m`` to spare; trees within ``start_clear_m`` of the start
    ``(0, 0, altitude_m)`` are removed. The goal direction is +x."""
    name = forest if isinstance(forest, str) else "custom"
    fcfg = resolve_forest_config(forest)
    reach = cfg.planner.control.speed * cfg.duration_s
    ss = np.random.SeedSequence([int(seed), zlib.crc32(name.encode())])
    world = generate_forest(
        fcfg,
        np.random.default_rng(ss),
        center=(0.5 * reach, 0.0),
        half_size=0.5 * reach + cfg.forest_margin_m,
    )
    start = np.array([0.0, 0.0, cfg.altitude_m])
    world, _, _ = clear_around_path(world, start[None], cfg.start_clear_m)
    return World(world, fcfg, start, 0.0, 0.0, name, int(seed))


# ---------------------------------------------------------------------------------------------
# Jitted pieces (compiled once per configuration).


@functools.lru_cache(maxsize=16)
def _controller(dt: float, ccfg: ControlConfig):
    return jax.jit(functools.partial(control_step, dt=dt, cfg=ccfg))


@functools.partial(jax.jit, static_argnames=("pcfg", "allowed"))
def choose_maneuver(depth, K, state: MAVState, *, pcfg: PlannerConfig, allowed: tuple[str, ...]):
    """The emergency maneuver from the current map: ``(index into EMERGENCY_NAMES, its world
    path float32 (S, 3))``, by :func:`~introspect_jax.planning.control.choose_emergency` on the
    map's obstacle points (``depth_to_obstacles``) among the ``allowed`` ones."""
    pts, valid = depth_to_obstacles(depth, K, pcfg.collision)
    c = pcfg.control
    allowed = None if set(allowed) == set(EMERGENCY_NAMES) else allowed
    idx = choose_emergency(pts, valid, state.position[2], c, allowed)
    return idx, body_to_world(jnp.asarray(emergency_paths(c), jnp.float32)[idx], state)


def _pose(position: np.ndarray, yaw: float) -> np.ndarray:
    """``T_w_c`` float64 (4, 4) of the level camera at ``yaw`` (columns: right, down, forward)."""
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = np.array([[s, 0.0, c], [-c, 0.0, s], [0.0, -1.0, 0.0]])
    T[:3, 3] = position
    return T


def _wrap(a: float) -> float:
    return float((a + np.pi) % (2 * np.pi) - np.pi)


# ---------------------------------------------------------------------------------------------
# The record of a flight.


@dataclasses.dataclass
class FlightRecord:
    """What a flight did. Per-frame arrays have N = frames entries (frame t's values at the time
    the frame was taken, before its control step).

    Attributes:
      condition: one of :data:`CONDITIONS` (or the map source's name).
      fps: frames per second.
      threshold: the alert threshold (NaN without scores).
      distance_m: autonomous path length, metres; ``emergency_distance_m`` the part flown in
        emergency maneuvers.
      position: float64 (N, 3) metres; yaw float64 (N,) rad; mode int8 (N,)
        (:data:`DELIBERATIVE` / :data:`EMERGENCY`); score float32 (N,) (NaN without scores);
        best int16 (N,) the chosen library path (-1 in emergency); converged bool (N,) VO
        tracking; map_fraction float32 (N,) pixels with a depth in the map; overexposed float32
        (N,) fraction of saturated pixels; clearance float32 (N,) true clearance, metres.
      interventions: one dict per intervention (frame, position, obstacle kind, time to
        contact, mode, and the diagnostics of :func:`_diagnostics`), with ``reset_to``.
      alerts: one dict per alert onset (a frame above the threshold after one below it, or the
        first alerting frame after a maneuver), ``acted`` when it started a maneuver.
      strips: ``{"alert": [...], "intervention": [...]}``, each a dict with ``frames`` uint8
        (k, H, W, 3), ``indices`` (k,), ``scores`` (k,), ``frame`` (the event's frame).
      seconds: wall-clock time of the flight.
      lead_s: the window of "alerted before an intervention", seconds.
      stage_seconds: wall-clock seconds spent per stage over the flight: ``render`` (frame and
        effects, and the right view when stereo is needed), ``perception``, ``introspection``,
        ``planning`` (planner or maneuver choice, control step), ``pilot``.
    """

    condition: str
    fps: float
    threshold: float
    distance_m: float
    emergency_distance_m: float
    position: np.ndarray
    yaw: np.ndarray
    mode: np.ndarray
    score: np.ndarray
    best: np.ndarray
    converged: np.ndarray
    map_fraction: np.ndarray
    overexposed: np.ndarray
    clearance: np.ndarray
    interventions: list[dict]
    alerts: list[dict]
    strips: dict[str, list[dict]]
    seconds: float
    stage_seconds: dict[str, float] = dataclasses.field(default_factory=dict)
    lead_s: float = 2.0

    @property
    def frames(self) -> int:
        return int(self.position.shape[0])

    def summary(self) -> dict[str, Any]:
        """JSON-serialisable totals of the flight."""
        n = self.frames
        scored = np.isfinite(self.score)
        alerted = [i for i in self.interventions if i.get("alerted")]
        # Chance level of "alerted before": the fraction of frames with an alert in the lead_s
        # up to them (an intervention at a random frame would be "alerted" this often).
        above = np.where(scored, self.score > self.threshold, False).astype(float)
        w = max(1, int(round(self.lead_s * self.fps)))
        window = np.convolve(above, np.ones(w), mode="full")[:n] > 0 if n else above
        return {
            "condition": self.condition,
            "frames": n,
            "seconds_simulated": n / self.fps,
            "distance_m": round(self.distance_m, 3),
            "emergency_distance_m": round(self.emergency_distance_m, 3),
            "interventions": len(self.interventions),
            "alert_onsets": len(self.alerts),
            "alert_frames": int(np.sum(self.score[scored] > self.threshold)) if scored.any() else 0,
            "scored_frames": int(scored.sum()),
            "emergency_maneuvers": int(sum(a["acted"] for a in self.alerts)),
            "emergency_fraction": float(np.mean(self.mode == EMERGENCY)) if n else 0.0,
            "interventions_alerted": len(alerted),
            "alert_window_fraction": round(float(np.mean(window)), 4) if scored.any() else None,
            "vo_lost_frames": int(np.sum(~self.converged)),
            "mean_map_fraction": float(np.mean(self.map_fraction)) if n else 0.0,
            "wall_s": round(self.seconds, 2),
            "ms_per_frame": round(1e3 * self.seconds / max(n, 1), 2),
            "stage_ms_per_frame": {
                k: round(1e3 * v / max(n, 1), 2) for k, v in self.stage_seconds.items()
            },
        }

    def log(self) -> dict[str, list]:
        """The per-frame arrays as JSON lists (positions to the millimetre)."""
        r = lambda a, d: np.round(np.asarray(a, np.float64), d).tolist()
        score = [None if not np.isfinite(s) else round(float(s), 4) for s in self.score]
        return {
            "position": r(self.position, 3),
            "yaw": r(self.yaw, 4),
            "mode": self.mode.astype(int).tolist(),
            "score": score,
            "best": self.best.astype(int).tolist(),
            "converged": self.converged.astype(bool).tolist(),
            "map_fraction": r(self.map_fraction, 4),
            "overexposed": r(self.overexposed, 4),
            "clearance": r(self.clearance, 3),
        }


def _diagnostics(rows: list[dict], t: int, fps: float, lead_s: float, threshold: float) -> dict:
    """What the last second (and ``lead_s``) before frame ``t`` looked like."""
    w1 = [r for r in rows if t - fps < r["t"] <= t]
    wl = [r for r in rows if t - lead_s * fps < r["t"] <= t]
    scores = [r["score"] for r in wl if np.isfinite(r["score"])]
    last = rows[-1]
    return {
        "lost_frames_1s": int(sum(not r["converged"] for r in w1)),
        "yaw_rate_dps_1s": round(float(np.mean([abs(r["yaw_rate"]) for r in w1])) * 180 / np.pi, 2),
        "overexposed_max_1s": round(float(max(r["overexposed"] for r in w1)), 4),
        "underexposed_max_1s": round(float(max(r["underexposed"] for r in w1)), 4),
        "map_fraction": round(float(last["map_fraction"]), 4),
        "score_max_lead": round(float(max(scores)), 4) if scores else None,
        "alerted": bool(scores) and max(scores) > threshold,
        "frames_since_start": int(last["since_start"]),
    }


# ---------------------------------------------------------------------------------------------
# The loop.


def fly_closed_loop(
    world: World,
    cfg: ClosedLoopConfig,
    condition: str = "vo",
    *,
    introspector=None,
    score_fn: Callable[[Frame], float] | None = None,
    perception: MapSource | None = None,
    seed: int | None = None,
    num_frames: int | None = None,
    progress: bool = False,
    desc: str | None = None,
    position: int | None = None,
) -> FlightRecord:
    """Flies one closed-loop flight (module docstring).

    Args:
      world: the :class:`World` (:func:`make_world`).
      cfg: the :class:`ClosedLoopConfig`.
      condition: ``"vo"`` (VO map; the introspector, if given, scores passively),
        ``"vo+introspection"`` (VO map, emergency maneuvers on alerts) or ``"exact"`` (exact
        depth; no introspection).
      introspector: an :class:`~introspect_jax.introspection.online.Introspector` (reset
        here); required for ``"vo+introspection"`` unless ``score_fn`` is given.
      score_fn: ``frame -> score`` replacing the introspector (tests, other failure predictors).
      perception: a map source replacing the condition's (e.g. a blind one in tests).
      seed: the camera noise stream; None: ``world.seed``.
      num_frames: frames to fly; None: ``cfg.num_frames``.
      progress, desc, position: a tqdm bar per flight (``position`` for parallel workers).

    Returns:
      A :class:`FlightRecord`.
    """
    if condition not in CONDITIONS:
        raise ValueError(f"fly_closed_loop: condition {condition!r} not in {CONDITIONS}")
    act = condition == "vo+introspection"
    if condition == "exact":
        introspector = None  # nothing to introspect (a score_fn is still logged)
    if act and introspector is None and score_fn is None:
        raise ValueError('fly_closed_loop: "vo+introspection" needs an introspector or score_fn')
    seed = world.seed if seed is None else int(seed)
    n = cfg.num_frames if num_frames is None else int(num_frames)
    if n < 1:
        raise ValueError(f"fly_closed_loop: num_frames must be >= 1, got {n}")
    threshold = cfg.threshold
    if threshold is None:
        threshold = float(introspector.threshold) if introspector is not None else 0.5
    scoring = score_fn is not None or introspector is not None
    rearm = cfg.rearm_frames
    if rearm is None:
        rearm = int(introspector.config.model.flow_length) if introspector is not None else 0

    camera = FlightCamera(
        world.forest,
        world.forest_cfg,
        cfg.image_size,
        render=cfg.render,
        effects=cfg.effects,
        stereo=cfg.stereo,
        seed=seed,
    )
    K = camera.K
    Kj = jnp.asarray(K, jnp.float32)
    if perception is None:
        perception = ExactDepth() if condition == "exact" else IncrementalVO(K, cfg.vo, seed=seed)
    obstacles = Obstacles(world.forest)
    pcfg = cfg.planner.replace(goal_yaw=float(world.goal_yaw))
    ccfg = pcfg.control
    lib = load_library(pcfg.library)
    dt = 1.0 / cfg.fps
    step = _controller(dt, ccfg)
    em_step = _controller(dt, ccfg.replace(speed=ccfg.emergency_speed, max_yaw_rate=0.0))
    em_frames = max(1, int(round(ccfg.emergency_duration * cfg.fps)))
    radius = pcfg.collision.vehicle_radius
    alt0 = jnp.float32(cfg.altitude_m)
    allowed = tuple(cfg.maneuvers)

    def state_of(p, v, yaw) -> MAVState:
        return MAVState(
            jnp.asarray(p, jnp.float32), jnp.asarray(v, jnp.float32), jnp.asarray(yaw, jnp.float32)
        )

    p = np.asarray(world.start, np.float64).copy()
    v = np.zeros(3)
    yaw = float(world.start_yaw)
    state = state_of(p, v, yaw)
    yaw_rate = 0.0
    restart = True
    mode, em_left, em_path = DELIBERATIVE, 0, None
    rearm_left = 0  # frames until alerts may start a maneuver again
    trail = [p.copy()]  # the collision-free path flown to here (continuous across resets)
    last_hit, repeats = None, 0
    since_start = 0
    prev_alert = False
    distance = em_distance = 0.0
    rows: list[dict] = []
    logs = {k: [] for k in ("position", "yaw", "mode", "score", "best", "converged")}
    logs.update({k: [] for k in ("map_fraction", "overexposed", "clearance")})
    interventions: list[dict] = []
    alerts: list[dict] = []
    off = np.asarray(cfg.strip_offsets, int)
    off_int = off - off.max()
    ring: collections.deque = collections.deque(maxlen=int(max(-off.min(), -off_int.min())) + 1)
    pending: list[dict] = []
    strips: dict[str, list[dict]] = {"alert": [], "intervention": []}

    stage = dict.fromkeys(("render", "perception", "introspection", "planning", "pilot"), 0.0)
    clock = time.perf_counter
    t0 = clock()
    bar = tqdm.tqdm(
        total=n,
        desc=desc or f"fly {condition}",
        disable=not progress,
        position=position,
        leave=position is None,
        unit="frame",
    )
    for t in range(n):
        # 1. render at the true pose.
        tic = clock()
        T = _pose(p, yaw)
        R = T[:3, :3]
        frame = camera.capture(t, T, R.T @ np.array([0.0, 0.0, yaw_rate]), R.T @ v)

        def stereo_fn(frame=frame):  # the right view and SGBM count as rendering
            start = clock()
            out = camera.stereo_depth(frame)
            spent = clock() - start
            stage["render"] += spent
            stage["perception"] -= spent
            return out

        toc = clock()
        stage["render"] += toc - tic
        # 2. perception.
        if restart:
            depth, info = perception.start(frame, stereo_fn)
            if introspector is not None:
                introspector.reset()
            restart, since_start, rearm_left = False, 0, rearm
        else:
            depth, info = perception.update(frame, stereo_fn)
            since_start += 1
        tic = clock()
        stage["perception"] += tic - toc
        # 3. introspection.
        if score_fn is not None:
            score = float(score_fn(frame))
        elif introspector is not None:
            score = float(introspector.update(frame.rgb))
        else:
            score = float("nan")
        toc = clock()
        stage["introspection"] += toc - tic
        alert = bool(score > threshold)
        onset = alert and (not prev_alert or (act and mode == DELIBERATIVE and rearm_left == 0))
        prev_alert = alert
        # 4.-5. emergency maneuver or deliberative planning, then one control step.
        acted = False
        armed = rearm_left == 0
        if act and alert and mode == DELIBERATIVE and armed:
            idx, path = choose_maneuver(
                jnp.asarray(depth, jnp.float32), Kj, state, pcfg=pcfg, allowed=allowed
            )
            mode, em_left, em_path, acted = EMERGENCY, em_frames, path, True
            em_name = EMERGENCY_NAMES[int(idx)]
        rearm_left = max(rearm_left - 1, 0)
        frame_mode = mode
        if mode == EMERGENCY:
            new_state, _ = em_step(state, em_path)
            em_left -= 1
            best = -1
            if em_left == 0:
                mode, rearm_left = DELIBERATIVE, rearm
        else:
            res = plan(jnp.asarray(depth, jnp.float32), Kj, state, lib, alt0, cfg=pcfg)
            new_state, _ = step(state, res["path_w"])
            best = int(res["best"])
        p_new = np.asarray(new_state.position, np.float64)
        v_new = np.asarray(new_state.velocity, np.float64)
        yaw_new = float(new_state.yaw)
        tic = clock()
        stage["planning"] += tic - toc
        seg = float(np.linalg.norm(p_new - p))
        distance += seg
        if frame_mode == EMERGENCY:
            em_distance += seg

        clear = float(obstacles.clearance(p[None])[0])
        row = {
            "t": t,
            "score": score,
            "converged": bool(info.get("converged", True)),
            "yaw_rate": yaw_rate,
            "overexposed": frame.overexposed,
            "underexposed": frame.underexposed,
            "map_fraction": float(np.mean(depth > 0)),
            "since_start": since_start,
        }
        rows.append(row)
        rows = rows[-int(max(cfg.lead_s, 1.0) * cfg.fps) - 2 :]
        for k, val in (
            ("position", p.copy()),
            ("yaw", yaw),
            ("mode", frame_mode),
            ("score", score),
            ("best", best),
            ("converged", row["converged"]),
            ("map_fraction", row["map_fraction"]),
            ("overexposed", frame.overexposed),
            ("clearance", clear),
        ):
            logs[k].append(val)

        # Frame strips.
        u8 = np.round(frame.rgb * 255.0).astype(np.uint8)
        ring.append((t, u8, score))
        for s in pending:
            if t in s["want"]:
                s["got"][t] = (u8, score)
        for s in [s for s in pending if len(s["got"]) == len(s["want"])]:
            pending.remove(s)
            strips["alert"].append(_strip(s["frame"], s["want"], s["got"]))
        if onset:
            alerts.append(
                {
                    "frame": t,
                    "position": np.round(p, 3).tolist(),
                    "score": round(score, 4),
                    "acted": acted,
                    "maneuver": em_name if acted else None,
                    "during": "emergency"
                    if (frame_mode == EMERGENCY and not acted)
                    else ("rearm" if not armed else "deliberative"),
                    "overexposed": round(frame.overexposed, 4),
                    "underexposed": round(frame.underexposed, 4),
                    "yaw_rate_dps": round(abs(yaw_rate) * 180 / np.pi, 2),
                    "converged": row["converged"],
                    "map_fraction": round(row["map_fraction"], 4),
                }
            )
            # Strips of the alerts that act (or would act, in the passive condition).
            room = len(strips["alert"]) + len(pending) < cfg.max_strips
            if room and (acted or (not act and armed)):
                want = [int(t + o) for o in off if 0 <= t + o < n]
                have = {i: (f, sc) for i, f, sc in ring if i in want}
                pending.append({"frame": t, "want": want, "got": have})

        # 6. the safety pilot.
        hit = obstacles.time_to_contact(
            p_new, v_new, radius=radius, horizon_s=cfg.ttc_s, step_m=cfg.ttc_step_m
        )
        if hit is not None:
            near = last_hit is not None and np.linalg.norm(p_new - last_hit) < cfg.reset_repeat_m
            repeats = repeats + 1 if near else 0
            last_hit = p_new.copy()
            path = np.stack(trail + [p_new])
            pos, new_yaw = safe_reset(
                obstacles,
                path,
                goal_yaw=pcfg.goal_yaw,
                back_m=cfg.reset_back_m * (repeats + 1),
                clearance_m=cfg.reset_clearance_m,
                radius=radius + pcfg.collision.margin,
                lookahead_m=cfg.reset_lookahead_m,
                max_turn_deg=cfg.reset_max_turn_deg,
                step_deg=cfg.reset_step_deg,
            )
            rec = {
                "frame": t,
                "position": np.round(p_new, 3).tolist(),
                "kind": hit[1],
                "ttc_s": round(hit[0], 3),
                "mode": "emergency" if frame_mode == EMERGENCY else "deliberative",
                "reset_to": np.round(pos, 3).tolist(),
                "reset_yaw": round(new_yaw, 4),
                "repeat": repeats,
            }
            rec.update(_diagnostics(rows, t, cfg.fps, cfg.lead_s, threshold))
            interventions.append(rec)
            if len(strips["intervention"]) < cfg.max_strips:
                want = [int(t + o) for o in off_int if t + o >= 0]
                have = {i: (f, sc) for i, f, sc in ring if i in want}
                strips["intervention"].append(_strip(t, want, have))
            p, v, yaw, yaw_rate = pos, np.zeros(3), new_yaw, 0.0
            state = state_of(p, v, yaw)
            # The path back to the reset point stays the trail (the pilot flew it back).
            at = np.nonzero(np.all(path == pos, axis=1))[0]
            trail = list(path[: int(at[-1]) + 1]) if at.size else [p.copy()]
            restart, mode, em_left, em_path, prev_alert = True, DELIBERATIVE, 0, None, False
        else:
            yaw_rate = _wrap(yaw_new - yaw) / dt
            p, v, yaw, state = p_new, v_new, yaw_new, new_state
            trail.append(p.copy())
        stage["pilot"] += clock() - tic
        if progress and (t % 20 == 0 or t == n - 1):
            bar.set_postfix(
                m=f"{distance:.0f}", interventions=len(interventions), alerts=len(alerts)
            )
        bar.update(1)
    bar.close()
    return FlightRecord(
        condition=condition,
        fps=float(cfg.fps),
        threshold=float(threshold) if scoring else float("nan"),
        distance_m=float(distance),
        emergency_distance_m=float(em_distance),
        position=np.asarray(logs["position"], np.float64).reshape(-1, 3),
        yaw=np.asarray(logs["yaw"], np.float64),
        mode=np.asarray(logs["mode"], np.int8),
        score=np.asarray(logs["score"], np.float32),
        best=np.asarray(logs["best"], np.int16),
        converged=np.asarray(logs["converged"], bool),
        map_fraction=np.asarray(logs["map_fraction"], np.float32),
        overexposed=np.asarray(logs["overexposed"], np.float32),
        clearance=np.asarray(logs["clearance"], np.float32),
        interventions=interventions,
        alerts=alerts,
        strips=strips,
        seconds=clock() - t0,
        stage_seconds=stage,
        lead_s=float(cfg.lead_s),
    )


def _strip(frame: int, want: list[int], got: dict) -> dict:
    idx = sorted(i for i in want if i in got)
    return {
        "frame": int(frame),
        "indices": np.asarray(idx, np.int32),
        "frames": np.stack([got[i][0] for i in idx]),
        "scores": np.asarray([got[i][1] for i in idx], np.float32),
    }
