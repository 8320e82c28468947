"""Closed-loop flight through the simulated forest, with and without introspection (§IV-D, §V-C).

At every camera frame (``fps``, 20 by default, like the dataset the introspection model was
trained on) the host driver :func:`fly_flights` (one flight: :func:`fly_closed_loop`) runs, for
each flight of a batch in lockstep:

1. **render** the forest at the vehicle's actual pose with the camera effects
   (:class:`~introspect_jax.sim.camera.FlightCamera`: auto-exposure carried frame to frame,
   motion blur from the vehicle's motion, noise, 8-bit images);
2. **perception**: the map of the frame (:mod:`introspect_jax.sim.perception`): the incremental
   direct VO's semi-dense map (conditions ``"vo"`` and ``"vo+introspection"``) or the exact
   rendered depth (``"exact"``, the upper bound);
3. **introspection** (when an introspector is given): its failure score of the frame
   (:class:`~introspect_jax.introspection.online.Introspector`, one jitted call: TV-L1 flow,
   two-stack network, hinge regressor); in ``"vo"`` it scores passively (nothing acts on it);
4. **the flight step** (:func:`~introspect_jax.sim.step.flight_step`, pure, jitted, vmapped over
   the batch): the map enters the planner's memory (a bounded local point cloud in the world
   frame, :mod:`introspect_jax.planning.memory`, ``memory``), the trigger turns the score
   into alerts, an armed alert in deliberative flight (``"vo+introspection"``) starts an
   **emergency maneuver** (brake to rest, then one of the paper's 8 image-plane translations
   at 0.5 m/s, for N = 3 s in all, yaw held; chosen by ``maneuver_choice``: ``"cloud"``, free
   length in the memory with unseen space occupied, or ``"map"``, the paper's plain rule on the
   current map), otherwise the receding-horizon planner picks one of the 78 library paths
   against the memory (with its altitude-hold cost towards ``altitude_m``), and one pure
   pursuit + PD step of the point-mass vehicle flies it (1.5 m/s cruise, acceleration and
   yaw-rate limits). Alerts wait ``rearm_frames`` after a maneuver and after the
   introspector's (re)start before acting again (the flow stack still holds the maneuver's own
   sideways motion, or is zeros: measured without it, a maneuver's motion raised the score
   above 0.5 in 40 % of its frames, so maneuvers chained);
5. **safety pilot** (:class:`~introspect_jax.sim.pilot.Pilot`, the true geometry): if, with its
   new velocity, the vehicle would touch a trunk, crown, bush or the ground within ``ttc_s``
   (0.5 s), the pilot intervenes, counts it, and hands the vehicle back hovering on a safe
   state behind (:mod:`introspect_jax.sim.pilot`); the perception restarts there (the VO from
   that frame's stereo depth), the planner's memory is cleared and the introspector forgets
   its flow history; the flight goes on.
6. **record** (:class:`~introspect_jax.sim.recorder.FlightRecorder`): per-frame logs, alert
   onsets, interventions with the seconds before them, frame strips.

Nothing but the pilot's reset refreshes a map by stereo (not a maneuver, not an alert).

The ``"reactive"`` condition (Ross et al. 2013's baseline, :mod:`introspect_jax.sim.reactive`)
replaces steps 2-3: no map (or exact depth only for the expert's labels in DAgger's flights)
and no introspector; the policy's lateral command from the frame alone flies the step's
reactive controller.

The vehicle's pose used by the planner, its memory and the controller is the true one (the
paper's MAV has a separate downward-looking camera for its pose); the VO's own pose estimate
only carries its map, so a VO failure corrupts the map the planner sees, as on the real system.

Everything is deterministic for a seed: the forest, the noise, and every computation (no
randomness but the seeded noise; XLA on CPU is deterministic). A batch of flights equals the
same flights flown one by one (tested).

Distance flown is the path length of the autonomous flight (deliberative and emergency; the
pilot's reset moves are not counted).
"""

from __future__ import annotations

import dataclasses
import time
import zlib
from collections.abc import Callable, Sequence
from typing import ClassVar, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import tqdm

from introspect_jax.configs import Config
from introspect_jax.data.stereo import StereoConfig
from introspect_jax.planning.control import EMERGENCY_NAMES, MAVState
from introspect_jax.planning.memory import MemoryConfig
from introspect_jax.planning.receding import PlannerConfig, load_library
from introspect_jax.sim.camera import FlightCamera, Frame
from introspect_jax.sim.hazard import Obstacles
from introspect_jax.sim.perception import ExactDepth, IncrementalVO, MapSource, NoMap
from introspect_jax.sim.pilot import Pilot
from introspect_jax.sim.recorder import DELIBERATIVE, EMERGENCY, FlightRecord, FlightRecorder
from introspect_jax.sim.step import (
    MANEUVER_CHOICES,
    FlightInputs,
    StepSpec,
    flight_step_batch,
    initial_state,
    maneuver_mask,
    reset_state,
)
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

__all__ = ["DELIBERATIVE", "EMERGENCY", "FlightRecord"]

CONDITIONS = ("vo", "vo+introspection", "exact")
# The reactive arm (Ross et al. 2013): an image-only policy's lateral command flies the vehicle
# (introspect_jax.sim.reactive); flown by fly_flights with policies, not one of fly.py's
# perception conditions.
REACTIVE = "reactive"
ALL_CONDITIONS = (*CONDITIONS, REACTIVE)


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
    # How a maneuver is chosen: "cloud" (free length in the planner's memory, unseen space
    # occupied) or "map" (the paper's plain rule: clearance in the current map, unknown free).
    maneuver_choice: str = "cloud"
    # Maneuvers brake to rest first (their paths start where the vehicle stops).
    brake: bool = True
    # The planner's memory: a bounded local point cloud (enabled=False: the current map only).
    memory: MemoryConfig = MemoryConfig()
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
        if self.maneuver_choice not in MANEUVER_CHOICES:
            raise ValueError(
                f"ClosedLoopConfig.maneuver_choice must be one of {MANEUVER_CHOICES}, "
                f"got {self.maneuver_choice!r}"
            )
        if self.maneuver_choice == "cloud" and not self.memory.enabled:
            raise ValueError(
                'ClosedLoopConfig: maneuver_choice="cloud" chooses in the planner\'s memory; '
                'with memory.enabled=False use maneuver_choice="map"'
            )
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


def _pose(position: np.ndarray, yaw: float) -> np.ndarray:
    """``T_w_c`` float64 (4, 4) of the level camera at ``yaw`` (columns: right, down, forward)."""
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = np.array([[s, 0.0, c], [-c, 0.0, s], [0.0, -1.0, 0.0]])
    T[:3, 3] = position
    return T


def _wrap(a: float) -> float:
    return float((a + np.pi) % (2 * np.pi) - np.pi)


def step_spec(cfg: ClosedLoopConfig, goal_yaw: float) -> StepSpec:
    """The :class:`~introspect_jax.sim.step.StepSpec` a flight of ``cfg`` compiles its step
    for (one for every condition: the condition and the maneuver set are step inputs)."""
    pcfg = cfg.planner.replace(goal_yaw=float(goal_yaw))
    return StepSpec(
        planner=pcfg,
        memory=cfg.memory,
        image_size=tuple(cfg.image_size),
        dt=1.0 / cfg.fps,
        em_frames=max(1, int(round(pcfg.control.emergency_duration * cfg.fps))),
        maneuver_choice=cfg.maneuver_choice,
        brake=cfg.brake,
        altitude=float(cfg.altitude_m),
    )


class _Flight:
    """The host side of one flight of a batch: camera, perception, introspector, pilot,
    recorder, and the vehicle's host copy (position, velocity, yaw, yaw rate)."""

    def __init__(self, world: World, cfg: ClosedLoopConfig, condition: str, introspector,
                 score_fn, perception, seed, n: int, policy=None):  # fmt: skip
        self.world = world
        if (condition == REACTIVE) != (policy is not None):
            raise ValueError(
                f'fly_flights: the "{REACTIVE}" condition flies a policy, and only it '
                f"(condition {condition!r}, policy {type(policy).__name__})"
            )
        self.policy = policy
        self.introspector = None if condition in ("exact", REACTIVE) else introspector
        self.score_fn = score_fn
        self.scoring = score_fn is not None or self.introspector is not None
        if condition == "vo+introspection" and not self.scoring:
            raise ValueError(
                'fly_closed_loop: "vo+introspection" needs an introspector or score_fn'
            )
        seed = world.seed if seed is None else int(seed)
        self.camera = FlightCamera(
            world.forest,
            world.forest_cfg,
            cfg.image_size,
            render=cfg.render,
            effects=cfg.effects,
            stereo=cfg.stereo,
            seed=seed,
        )
        if perception is None and policy is not None:
            # The expert's labels (DAgger) come from the planner on exact depth; the policy
            # itself never reads the map.
            perception = ExactDepth() if policy.labelled else NoMap()
        elif perception is None:
            K = self.camera.K
            perception = (
                ExactDepth() if condition == "exact" else IncrementalVO(K, cfg.vo, seed=seed)
            )
        self.perception = perception
        intro = self.introspector
        threshold = cfg.threshold
        if threshold is None:
            threshold = float(intro.threshold) if intro is not None else 0.5
        self.threshold = float(threshold)
        rearm = cfg.rearm_frames
        if rearm is None:
            rearm = int(intro.config.model.flow_length) if intro is not None else 0
        self.rearm = int(rearm)
        pcfg = cfg.planner
        self.pilot = Pilot(
            Obstacles(world.forest),
            world.start,
            cfg,
            radius=pcfg.collision.vehicle_radius,
            margin=pcfg.collision.margin,
            goal_yaw=world.goal_yaw,
        )
        self.recorder = FlightRecorder(
            cfg, n, act=condition == "vo+introspection", threshold=self.threshold
        )
        self.p = np.asarray(world.start, np.float64).copy()
        self.v = np.zeros(3)
        self.yaw = float(world.start_yaw)
        self.yaw_rate = 0.0
        self.restart = True
        self.since_start = 0
        self.stage = dict.fromkeys(
            ("render", "perception", "introspection", "planning", "pilot"), 0.0
        )

    def sense(self, t: int):
        """Render, perceive and score frame ``t``: ``(frame, depth, info, score, start,
        command, expert)`` (the last two: the reactive policy's lateral command, NaN without
        one, and whether the expert flies this frame)."""
        clock, stage = time.perf_counter, self.stage
        tic = clock()
        T = _pose(self.p, self.yaw)
        R = T[:3, :3]
        frame = self.camera.capture(t, T, R.T @ np.array([0.0, 0.0, self.yaw_rate]), R.T @ self.v)

        def stereo_fn(frame=frame):  # the right view and SGBM count as rendering
            start = clock()
            out = self.camera.stereo_depth(frame)
            spent = clock() - start
            stage["render"] += spent
            stage["perception"] -= spent
            return out

        toc = clock()
        stage["render"] += toc - tic
        start = self.restart
        if start:
            depth, info = self.perception.start(frame, stereo_fn)
            if self.introspector is not None:
                self.introspector.reset()
            if self.policy is not None:
                self.policy.reset()
            self.restart, self.since_start = False, 0
        else:
            depth, info = self.perception.update(frame, stereo_fn)
            self.since_start += 1
        tic = clock()
        stage["perception"] += tic - toc
        if self.score_fn is not None:
            score = float(self.score_fn(frame))
        elif self.introspector is not None:
            score = float(self.introspector.update(frame.rgb))
        else:
            score = float("nan")
        command, expert = float("nan"), False
        if self.policy is not None:  # the reactive policy's time counts as introspection's
            command, expert = float(self.policy.command(frame)), bool(self.policy.expert(t))
        stage["introspection"] += clock() - tic
        return frame, np.asarray(depth, np.float32), info, score, start, command, expert


def fly_flights(
    worlds: Sequence[World],
    cfg: ClosedLoopConfig,
    condition: str = "vo",
    *,
    introspectors: Sequence | None = None,
    score_fns: Sequence[Callable[[Frame], float] | None] | None = None,
    perceptions: Sequence[MapSource | None] | None = None,
    seeds: Sequence[int | None] | None = None,
    policies: Sequence | None = None,
    num_frames: int | None = None,
    progress: bool = False,
    desc: str | None = None,
    position: int | None = None,
    on_frame: Callable[[int, int, Frame, FlightCamera, dict], None] | None = None,
) -> list[FlightRecord]:
    """Flies B closed-loop flights in lockstep (module docstring), one per world: each frame
    renders, perceives and scores every flight, then one vmapped
    :func:`~introspect_jax.sim.step.flight_step` steps them all, then each flight's pilot.

    Args:
      worlds: the B :class:`World` s (:func:`make_world`).
      cfg: the :class:`ClosedLoopConfig` (one for all).
      condition: ``"vo"`` (VO map; an introspector, if given, scores passively),
        ``"vo+introspection"`` (VO map, emergency maneuvers on alerts), ``"exact"`` (exact
        depth; no introspection) or ``"reactive"`` (the image-only policy of ``policies``
        flies; no map, or exact depth for the expert's labels when the policy is
        ``labelled``).
      introspectors: per flight an :class:`~introspect_jax.introspection.online.Introspector`
        (reset here; each flight needs its own, they hold a flow history) or None; required
        for ``"vo+introspection"`` unless a score function is given.
      score_fns: per flight ``frame -> score`` replacing the introspector (tests, other
        failure predictors), or None.
      perceptions: per flight a map source replacing the condition's (e.g. a blind one in
        tests), or None.
      seeds: per flight the camera noise stream; None: the world's seed.
      policies: per flight a :class:`~introspect_jax.sim.reactive.ReactivePolicy` (its own:
        it holds the previous frame), for ``"reactive"`` only.
      num_frames: frames to fly; None: ``cfg.num_frames``.
      progress, desc, position: a tqdm bar over the flights' frames (``position`` for
        parallel workers).
      on_frame: called as ``on_frame(flight index, t, frame, camera, log)`` after each frame's
        step (the frame still the camera's last, so ``camera.stereo_depth(frame)`` works; the
        step's log as host values), before the pilot's check (a recorder of the frames:
        :mod:`introspect_jax.sim.collect`).

    Returns:
      The B :class:`FlightRecord` s, in the order of ``worlds``.
    """
    if condition not in ALL_CONDITIONS:
        raise ValueError(f"fly_closed_loop: condition {condition!r} not in {ALL_CONDITIONS}")
    b = len(worlds)
    if b < 1:
        raise ValueError("fly_flights: no worlds given")
    n = cfg.num_frames if num_frames is None else int(num_frames)
    if n < 1:
        raise ValueError(f"fly_closed_loop: num_frames must be >= 1, got {n}")
    goal = {float(w.goal_yaw) for w in worlds}
    if len(goal) != 1:
        raise ValueError(f"fly_flights: the worlds' goal directions differ ({sorted(goal)})")

    def per(xs, name):
        xs = [None] * b if xs is None else list(xs)
        if len(xs) != b:
            raise ValueError(f"fly_flights: {name} has {len(xs)} entries for {b} worlds")
        return xs

    intros, fns = per(introspectors, "introspectors"), per(score_fns, "score_fns")
    percs, sds = per(perceptions, "perceptions"), per(seeds, "seeds")
    pols = per(policies, "policies")
    flights = [
        _Flight(w, cfg, condition, intros[i], fns[i], percs[i], sds[i], n, pols[i])
        for i, w in enumerate(worlds)
    ]
    spec = step_spec(cfg, goal.pop())
    lib = load_library(spec.planner.library)
    K = jnp.asarray(flights[0].camera.K, jnp.float32)
    mav = lambda f: MAVState(
        jnp.asarray(f.p, jnp.float32), jnp.zeros(3, jnp.float32), jnp.float32(f.yaw)
    )
    states = jax.tree.map(lambda *a: jnp.stack(a), *[initial_state(mav(f), spec) for f in flights])
    threshold = np.asarray([f.threshold for f in flights], np.float32)
    rearm = np.asarray([f.rearm for f in flights], np.int32)
    act = np.full(b, condition == "vo+introspection")
    allowed = np.tile(maneuver_mask(tuple(cfg.maneuvers)), (b, 1))
    clock = time.perf_counter
    t0 = clock()
    bar = tqdm.tqdm(
        total=n * b,
        desc=desc or f"fly {condition}",
        disable=not progress,
        position=position,
        leave=position is None,
        unit="frame",
    )
    for t in range(n):
        sensed = [f.sense(t) for f in flights]
        tic = clock()
        inputs = FlightInputs(
            depth=np.stack([s[1] for s in sensed]),
            score=np.asarray([s[3] for s in sensed], np.float32),
            start=np.asarray([s[4] for s in sensed], bool),
            threshold=threshold,
            rearm=rearm,
            act=act,
            allowed=allowed,
            command=np.asarray([s[5] for s in sensed], np.float32),
            expert=np.asarray([s[6] for s in sensed], bool),
        )
        states, logs = flight_step_batch(states, inputs, K, lib, spec=spec)
        host = jax.device_get((states.mav, logs))
        (pos, vel, yaw), logs = host
        spent = (clock() - tic) / b
        resets = []
        for i, (f, (frame, depth, info, score, *_)) in enumerate(zip(flights, sensed, strict=True)):
            tic = clock()
            f.stage["planning"] += spent
            log = {k: v[i] for k, v in logs.items()}
            if on_frame is not None:
                on_frame(i, t, frame, f.camera, log)
            clear = float(f.pilot.obstacles.clearance(f.p[None])[0])
            f.recorder.frame(
                t, frame, f.p, f.yaw, f.yaw_rate, score, info, float(np.mean(depth > 0)), clear,
                log, f.since_start,
            )  # fmt: skip
            p_new, v_new = np.asarray(pos[i], np.float64), np.asarray(vel[i], np.float64)
            iv = f.pilot.check(p_new, v_new)
            if iv is not None:
                f.recorder.intervention(t, iv, int(log["mode"]))
                f.p, f.v, f.yaw, f.yaw_rate = iv.reset_to.copy(), np.zeros(3), iv.reset_yaw, 0.0
                f.restart = True
                resets.append(i)
            else:
                yaw_new = float(yaw[i])
                f.yaw_rate = _wrap(yaw_new - f.yaw) / spec.dt
                f.p, f.v, f.yaw = p_new, v_new, yaw_new
            f.stage["pilot"] += clock() - tic
        for i in resets:
            f = flights[i]
            one = reset_state(jax.tree.map(lambda a, i=i: a[i], states), f.p, f.yaw, spec)
            states = jax.tree.map(lambda a, x, i=i: a.at[i].set(x), states, one)
        if progress and (t % 20 == 0 or t == n - 1):
            rec = flights[0].recorder
            bar.set_postfix(
                m=f"{rec.distance:.0f}",
                interventions=len(rec.interventions),
                alerts=len(rec.alerts),
            )
        bar.update(b)
    bar.close()
    seconds = (clock() - t0) / b
    return [f.recorder.record(condition, f.scoring, seconds, f.stage) for f in flights]


def fly_closed_loop(
    world: World,
    cfg: ClosedLoopConfig,
    condition: str = "vo",
    *,
    introspector=None,
    score_fn: Callable[[Frame], float] | None = None,
    perception: MapSource | None = None,
    seed: int | None = None,
    policy=None,
    num_frames: int | None = None,
    progress: bool = False,
    desc: str | None = None,
    position: int | None = None,
) -> FlightRecord:
    """Flies one closed-loop flight: :func:`fly_flights` with one world (its arguments, one
    each). Returns the :class:`FlightRecord`."""
    return fly_flights(
        [world],
        cfg,
        condition,
        introspectors=[introspector],
        score_fns=[score_fn],
        perceptions=[perception],
        seeds=[seed],
        policies=[policy],
        num_frames=num_frames,
        progress=progress,
        desc=desc,
        position=position,
    )[0]
