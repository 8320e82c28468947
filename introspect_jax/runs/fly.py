"""The flight experiment of Fig. 6 / Fig. 7: distance per intervention with and without
introspection, in low- and high-density forests.

``run(cfg, workdir)`` flies every (density, seed, condition) of a :class:`FlyConfig`
(the conditions of one (density, seed) fly the same forest with the same camera-noise stream:
a paired comparison), each flight with its own progress bar, in ``workers`` processes (and, in a
multi-process run, split between the processes, :func:`introspect_jax.parallel.process_share`;
process 0 writes the summary and figures), and writes into ``workdir``:

* ``config.json``: the resolved :class:`FlyConfig`;
* ``flights/<condition>_<density>_s<seed>.json`` (+ ``.npz`` with its frame strips): one
  finished flight (its identity, totals, interventions, alerts, per-frame log). A flight whose
  file exists with the same identity (loop config, forest, seed, condition, introspector file
  hash) is not flown again, so a killed run resumes; a stale one is flown again;
* ``flights.json``: per condition the totals and the **average distance per intervention**
  ``D / N`` (total autonomous distance over total interventions of its flights) with a 95 %
  interval: the exact (Garwood) Poisson interval of the intervention count given the distance
  flown (interventions as a Poisson process in distance; with N = 0 only a lower bound exists),
  and, beside it, a bootstrap over flights (whole flights resampled: between-forest variation);
* ``distance_per_intervention.png`` (Fig. 6), ``flight_map.png`` (Fig. 7a: a top-down map of one
  forest with each condition's flight, alerts as blue asterisks, interventions as red crosses),
  ``alert_strips.png`` (Fig. 7c: frames around alerts) and ``intervention_strips.png`` (frames
  before failures).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import multiprocessing
import os
import time
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import tqdm

from introspect_jax import parallel
from introspect_jax.artifacts import ensure_writable_dir
from introspect_jax.configs import Config, check_preset
from introspect_jax.introspection.metrics import auroc
from introspect_jax.introspection.online import (
    INTROSPECTOR_FILE,
    INTROSPECTOR_META,
    read_introspector_config,
)
from introspect_jax.planning.memory import MemoryConfig
from introspect_jax.sim import plots
from introspect_jax.sim.flight import (
    ALL_CONDITIONS,
    CONDITIONS,
    EMERGENCY,
    REACTIVE,
    ClosedLoopConfig,
    fly_closed_loop,
    make_world,
)
from introspect_jax.sim.intervals import (
    bootstrap_interval,
    distance_per_intervention,
    failure_sites,
    paired_ratio,
)
from introspect_jax.sim.reactive import load_policy, policy_id
from introspect_jax.sim.records import flight_name, read_flight, read_flights, write_flight
from introspect_jax.world.forest import FOREST_PRESETS
from introspect_jax.world.render import RenderConfig

UNTRAINED = ""  # FlyConfig.introspection_run value: a random-weight smoke network (tests)


@dataclasses.dataclass(frozen=True)
class FlyConfig(Config):
    """The whole experiment: which flights, with which introspector, how many processes."""

    RANGES: ClassVar[dict[str, str]] = {
        "seeds": ">= 1",
        "base_seed": ">= 0",
        "workers": ">= 0",
        "confidence": "(0, 1)",
        "bootstrap": ">= 1",
        "site_radius_m": ">= 0",
    }

    # One flight's loop (camera, perception, planner, pilot).
    loop: ClosedLoopConfig = ClosedLoopConfig(duration_s=40.0)
    # Forest presets flown (the paper: low and high clutter density).
    densities: tuple[str, ...] = ("low_density", "high_density")
    # Arms (subset of ALL_CONDITIONS: the three perception conditions, and "reactive", the
    # image-only policy of Ross et al. 2013 from reactive_run).
    conditions: tuple[str, ...] = CONDITIONS
    # Flights per (density, condition): seeds base_seed .. base_seed + seeds - 1.
    seeds: int = 4
    base_seed: int = 0
    # The trained introspection run (train_introspection.py's folder); "" = an untrained
    # random-weight network of the smoke introspection preset (tests only: its alerts mean
    # nothing).
    introspection_run: str = os.path.join("checkpoints", "introspection", "demo")
    # The system whose score raises the alert (the VO: the perception flown).
    system: str = "vo"
    # Score the frames of the "vo" flights too (passively) to see whether alerts precede
    # failures.
    passive_scores: bool = True
    # Worker processes (each flies whole flights; 1 = in this process).
    workers: int = 2
    # Interval level and bootstrap resamples.
    confidence: float = 0.95
    bootstrap: int = 2000
    # Interventions of a flight chained within this distance are one failure site, metres
    # (a trap met again after the pilot's reset; the reset goes back 1.5 m, more on repeats).
    site_radius_m: float = 3.0
    # A fly run folder whose flights of the conditions this run does not fly (same densities,
    # seeds and loop but for the threshold) are read beside this run's: summarised, paired and
    # plotted with them (a new introspector's arm against an earlier run's VO and exact-depth
    # flights, without flying those again). "" = none.
    baseline_run: str = ""
    # The reactive arm's policy folder (experiments/dagger.py's round_<r>/policy), flown when
    # "reactive" is among the conditions.
    reactive_run: str = ""

    def __post_init__(self):
        bad = [c for c in self.conditions if c not in ALL_CONDITIONS]
        if bad or not self.conditions:
            raise ValueError(f"FlyConfig.conditions: unknown {bad}; choose from {ALL_CONDITIONS}")
        bad = [d for d in self.densities if d not in FOREST_PRESETS]
        if bad or not self.densities:
            raise ValueError(f"FlyConfig.densities: unknown {bad}; choose from {FOREST_PRESETS}")
        if self.seeds < 1 or self.workers < 1:
            raise ValueError("FlyConfig: seeds and workers must be >= 1")
        if not 0.0 < self.confidence < 1.0:
            raise ValueError("FlyConfig.confidence must be in (0, 1)")


Config = FlyConfig


# Seeds of the flight forests: validation flights (every choice of the loop: threshold,
# maneuvers, memory) from VALIDATION_SEED on, test flights from 0. Flight forests are drawn from
# SeedSequence([seed, crc32(density)]) (make_world), the introspection dataset's from
# SeedSequence(seed).spawn (world.simulate): no flight forest is a training forest.
VALIDATION_SEED = 1000
EXTRA_PRESETS = ("validation", "eval")


def preset(name: str) -> FlyConfig:
    """``smoke`` (a test's seconds: one density), ``demo`` (under 20 minutes on a 2-core CPU), ``validation``
    (the flights every choice of the loop is made on: 4 seeds from :data:`VALIDATION_SEED` x
    40 s per density and arm), ``eval`` (the test protocol: 12 seeds x 60 s per density and arm,
    seeds 0-11, disjoint from the validation seeds), ``paper``."""
    check_preset(name, EXTRA_PRESETS)
    if name == "validation":
        return FlyConfig(loop=ClosedLoopConfig(duration_s=40.0), seeds=4, base_seed=VALIDATION_SEED)
    if name == "eval":
        return FlyConfig(loop=ClosedLoopConfig(duration_s=60.0), seeds=12, base_seed=0)
    if name == "smoke":
        loop = ClosedLoopConfig(
            image_size=(64, 48),
            duration_s=1.5,
            render=RenderConfig(max_trees=8, max_bushes=4, shadows=False, octaves=1),
            strip_offsets=(-2, 0, 2),
            max_strips=1,
            # The untrained network's scores sit around 0.45: a threshold there exercises the
            # emergency maneuvers (its alerts mean nothing).
            threshold=0.45,
            # 64x48 maps give 48 block points a frame: a smaller memory (the tests' time).
            memory=MemoryConfig(capacity=1024),
        )
        return FlyConfig(
            loop=loop,
            densities=("high_density",),
            seeds=1,
            introspection_run=UNTRAINED,
            workers=1,
        )
    if name == "demo":
        # 4 seeds x 25 s x 2 densities x 3 conditions = 12000 frames (about 300 m of flight
        # per condition). Two processes on two cores: on a 2-core AMD EPYC about 200 ms per VO
        # frame, 205 with introspection and 60 per exact frame; 4 x 30 s took 20 min 43 s
        # there, over the 20-minute aim (docs/results.md).
        return FlyConfig(loop=ClosedLoopConfig(duration_s=25.0), seeds=4, workers=2)
    return FlyConfig(
        loop=ClosedLoopConfig(image_size=(320, 240), duration_s=300.0),
        seeds=10,
        introspection_run=os.path.join("checkpoints", "introspection", "paper"),
        workers=max(1, (os.cpu_count() or 2) // 2),
    )


# ---------------------------------------------------------------------------------------------
# Introspectors.


def untrained_introspector(seed: int = 0, preset_name: str = "smoke"):
    """An :class:`~introspect_jax.introspection.online.Introspector` with random weights of an
    introspection preset (``smoke``: 67x67 input, L = 4, 80x60 flow): for tests and timings of
    the loop, not for results. The regressors are random (``w ~ N(0, 1/d)``, ``b = 0.5``,
    scores clipped to [0, 1]), so the scores vary from frame to frame."""
    import jax
    import jax.numpy as jnp

    from introspect_jax.introspection.online import Introspector
    from introspect_jax.models import regressor as hinge
    from introspect_jax.models.alexnet import TwoStackAlexNet
    from introspect_jax.runs.introspection import preset as intro_preset

    cfg = intro_preset(preset_name)
    cfg = cfg.replace(model=cfg.model.replace(num_classes=len(cfg.data.systems) * cfg.num_bins))
    S, L = cfg.model.image_size, cfg.model.flow_length
    model = TwoStackAlexNet(cfg.model)
    init = jax.jit(lambda k: model.init(k, jnp.zeros((1, S, S, 3)), jnp.zeros((1, S, S, 2 * L))))
    net = init(jax.random.PRNGKey(seed))["params"]
    d = cfg.model.feature_dim
    regs = {}
    for i, s in enumerate(cfg.data.systems):
        w = jax.random.normal(jax.random.PRNGKey(seed * 7919 + i + 1), (d,)) / np.sqrt(d)
        regs[s] = hinge.from_params({"w": w, "b": jnp.float32(0.5)})
    return Introspector(net, regs, cfg)


@functools.lru_cache(maxsize=4)
def _introspector(run: str, system: str):
    from introspect_jax.introspection.online import Introspector

    if run == UNTRAINED:
        intro = untrained_introspector()
        intro.system = system
        return intro
    return Introspector.load(run, system=system)


def introspector_id(run: str) -> str:
    """Identity of the introspector of ``run``: the sha1 of its weight file, or "untrained"."""
    if run == UNTRAINED:
        return "untrained"
    f = Path(run) / INTROSPECTOR_FILE
    if not f.is_file():
        raise FileNotFoundError(
            f"{f} does not exist: train the introspection model first "
            f"(python experiments/train_introspection.py), or give another run folder"
        )
    return hashlib.sha1(f.read_bytes()).hexdigest()


# ---------------------------------------------------------------------------------------------
# Flights.


def _uses_introspector(cfg: FlyConfig, condition: str) -> bool:
    return condition == "vo+introspection" or (condition == "vo" and cfg.passive_scores)


def _identity(cfg: FlyConfig, condition: str, density: str, seed: int, intro_id: str | None,
              pol_id: str | None = None):  # fmt: skip
    out = {
        "condition": condition,
        "density": density,
        "seed": int(seed),
        "loop": cfg.loop.to_dict(),
        "introspector": intro_id if _uses_introspector(cfg, condition) else None,
        "system": cfg.system if _uses_introspector(cfg, condition) else None,
    }
    if condition == REACTIVE:
        out["policy"] = pol_id
    return out


def _fly_task(task: dict) -> dict:
    """One flight in a worker (or this) process; returns its summary and file name."""
    cfg = FlyConfig.from_json(task["config"])
    cond, dens, seed = task["condition"], task["density"], task["seed"]
    world = make_world(dens, seed, cfg.loop)
    intro = (
        _introspector(cfg.introspection_run, cfg.system) if _uses_introspector(cfg, cond) else None
    )
    pos = task.get("position")
    policy = load_policy(cfg.reactive_run, seed=seed) if cond == REACTIVE else None
    rec = fly_closed_loop(
        world,
        cfg.loop,
        cond,
        introspector=intro,
        policy=policy,
        seed=seed,
        progress=task["progress"],
        desc=flight_name(cond, dens, seed),
        position=pos,
    )
    path = Path(task["path"])
    out = write_flight(path, task["identity"], rec)
    return {"name": path.stem, "summary": out["summary"]}


def _worker_init():
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")


def _slot() -> int:
    ident = multiprocessing.current_process()._identity
    return int(ident[0]) if ident else 0


def _pool_task(task: dict) -> dict:
    task = dict(task, position=_slot())
    return _fly_task(task)


def run(cfg: FlyConfig, workdir: str | os.PathLike, *, progress: bool = True) -> dict[str, Any]:
    """Flies (or resumes) every flight of ``cfg`` into ``workdir``; writes the summary and
    figures (module docstring) and returns the summary (``flights.json``'s content)."""
    t_start = time.perf_counter()
    root = Path(workdir)
    need_intro = any(_uses_introspector(cfg, c) for c in cfg.conditions)
    intro_id = introspector_id(cfg.introspection_run) if need_intro else None
    if need_intro and cfg.introspection_run != UNTRAINED:
        _check_introspector(cfg)
    if REACTIVE in cfg.conditions and not cfg.reactive_run:
        # Checked here, not in the config, so that --set order does not matter.
        raise ValueError(
            'FlyConfig: the "reactive" arm needs reactive_run (a policy folder of '
            "experiments/dagger.py)"
        )
    pol_id = policy_id(cfg.reactive_run) if REACTIVE in cfg.conditions else None
    fdir = ensure_writable_dir(root / "flights", "workdir")
    if parallel.is_main_process():
        (root / "config.json").write_text(cfg.to_json())
    tasks, done = [], {}
    # Costly conditions first, so that the processes finish together.
    order = sorted(
        cfg.conditions, key=lambda c: ("vo+introspection", "vo", "exact", REACTIVE).index(c)
    )
    for seed in range(cfg.base_seed, cfg.base_seed + cfg.seeds):
        for dens in cfg.densities:
            for cond in order:
                path = fdir / (flight_name(cond, dens, seed) + ".json")
                ident = _identity(cfg, cond, dens, seed, intro_id, pol_id)
                old = read_flight(path) if path.is_file() else None
                if old is not None and old.get("identity") == ident:
                    done[path.stem] = old["summary"]
                    continue
                tasks.append(
                    {
                        "config": cfg.to_json(),
                        "condition": cond,
                        "density": dens,
                        "seed": seed,
                        "path": str(path),
                        "identity": ident,
                        "progress": progress,
                    }
                )
    if done and parallel.is_main_process():
        print(f"fly: {len(done)} finished flights found in {fdir}, {len(tasks)} to fly", flush=True)
    tasks = parallel.process_share(tasks)  # several processes: each flies its own flights
    progress = progress and parallel.is_main_process()
    tasks = [dict(t, progress=progress) for t in tasks]
    workers = min(cfg.workers, len(tasks))
    if workers <= 1:
        for task in tqdm.tqdm(tasks, desc="flights", disable=not progress or len(tasks) < 2):
            r = _fly_task(task)
            done[r["name"]] = r["summary"]
    else:
        with parallel.spawn_pool(workers, initializer=_worker_init) as pool:
            results = pool.imap_unordered(_pool_task, tasks)
            for r in tqdm.tqdm(
                results, total=len(tasks), desc="flights", position=0, disable=not progress
            ):
                done[r["name"]] = r["summary"]
    flown = sum(parallel.gather_objects(len(tasks)))  # every process's flights (a barrier)
    summary = summarise(cfg, root)
    summary["wall_s_this_run"] = round(time.perf_counter() - t_start, 1)
    summary["flown_this_run"] = flown
    if parallel.is_main_process():
        (root / "flights.json").write_text(json.dumps(summary, indent=1, allow_nan=False))
        plot_all(cfg, root, summary)
    return summary


def _check_introspector(cfg: FlyConfig) -> None:
    """The run's frames should be the loop's image size (warn otherwise)."""
    meta = Path(cfg.introspection_run) / INTROSPECTOR_META
    icfg = read_introspector_config(cfg.introspection_run)
    if cfg.system not in icfg.data.systems:
        raise ValueError(
            f"FlyConfig.system {cfg.system!r} is not a system of {meta} ({icfg.data.systems})"
        )
    trained = tuple(icfg.forest.image_size)
    if trained != tuple(cfg.loop.image_size):
        print(
            f"fly: warning: the introspector in {cfg.introspection_run} was trained on "
            f"{trained[0]}x{trained[1]} frames, the loop renders "
            f"{cfg.loop.image_size[0]}x{cfg.loop.image_size[1]}",
            flush=True,
        )


# ---------------------------------------------------------------------------------------------
# Summary.


def _flights(cfg: FlyConfig, root: Path) -> dict[tuple[str, str], list[dict]]:
    out = read_flights(root, cfg.densities, cfg.conditions, _seeds(cfg))
    other = [c for c in ALL_CONDITIONS if c not in cfg.conditions]
    if cfg.baseline_run and other:
        base = read_flights(cfg.baseline_run, cfg.densities, other, _seeds(cfg))
        want = {k: v for k, v in cfg.loop.to_dict().items() if k != "threshold"}
        for rows in base.values():
            for f in rows:
                got = {k: v for k, v in f["identity"]["loop"].items() if k != "threshold"}
                if got != want:
                    bad = sorted(k for k in want if got.get(k) != want[k])
                    raise ValueError(
                        f"FlyConfig.baseline_run: {f['path']} flew another loop ({bad} differ)"
                    )
        out.update({k: v for k, v in base.items() if v})
    return out


def _seeds(cfg: FlyConfig) -> range:
    return range(cfg.base_seed, cfg.base_seed + cfg.seeds)


def _score_before_failure(flights: list[dict], lead_s: float, fps: float):
    """Frame scores of the deliberative frames, and whether an intervention follows within
    ``lead_s`` (the frames a perfect failure predictor would flag)."""
    scores, labels = [], []
    w = int(round(lead_s * fps))
    for f in flights:
        sc = np.asarray([np.nan if x is None else x for x in f["log"]["score"]], np.float64)
        mode = np.asarray(f["log"]["mode"])
        lab = np.zeros(sc.size, bool)
        for i in f["interventions"]:
            lab[max(0, i["frame"] - w + 1) : i["frame"] + 1] = True
        ok = np.isfinite(sc) & (mode != EMERGENCY)
        scores.append(sc[ok])
        labels.append(lab[ok])
    if not scores:
        return np.zeros(0), np.zeros(0, bool)
    return np.concatenate(scores), np.concatenate(labels)


def summarise(cfg: FlyConfig, root: str | os.PathLike) -> dict[str, Any]:
    """Per (density, condition) totals, distance per intervention and its intervals, and what
    the alerts and interventions looked like (``flights.json``)."""
    root = Path(root)
    rows = []
    flown = _flights(cfg, root)
    for (dens, cond), flights in flown.items():
        s = [f["summary"] for f in flights]
        D = float(sum(x["distance_m"] for x in s))
        N = int(sum(x["interventions"] for x in s))
        frames = int(sum(x["frames"] for x in s))
        dpi = distance_per_intervention(D, N, cfg.confidence)
        blo, bhi = bootstrap_interval(
            [x["distance_m"] for x in s],
            [x["interventions"] for x in s],
            confidence=cfg.confidence,
            resamples=cfg.bootstrap,
        )
        ints = [i for f in flights for i in f["interventions"]]
        sites = sum(_sites(f, cfg.site_radius_m) for f in flights)
        kinds: dict[str, int] = {}
        for i in ints:
            kinds[i["kind"]] = kinds.get(i["kind"], 0) + 1
        scored = sum(x["scored_frames"] for x in s)
        onsets = sum(x["alert_onsets"] for x in s)
        sc, lab = _score_before_failure(flights, cfg.loop.lead_s, cfg.loop.fps)
        both = scored and 0 < int(lab.sum()) < lab.size
        roc = auroc(lab, sc) if both else None
        rows.append(
            {
                "density": dens,
                "condition": cond,
                "flights": len(s),
                "frames": frames,
                "distance_m": round(D, 2),
                "interventions": N,
                "distance_per_intervention_m": dpi,
                "bootstrap_interval_m": [blo, bhi],
                "failure_sites": sites,
                "distance_per_failure_site_m": round(D / sites, 2) if sites else None,
                "alert_onsets": onsets,
                "alerts_per_100m": round(100.0 * onsets / D, 2) if D > 0 and scored else None,
                "alert_frame_fraction": round(sum(x["alert_frames"] for x in s) / scored, 4)
                if scored
                else None,
                # Alerting frames among the scored ones, in cruise and in maneuvers.
                **{
                    f"alert_rate_{m}": _ratio(
                        sum(x.get(f"alert_frames_{m}", 0) for x in s),
                        sum(x.get(f"scored_frames_{m}", 0) for x in s),
                    )
                    for m in ("cruise", "maneuver")
                },
                "emergency_maneuvers": int(sum(x["emergency_maneuvers"] for x in s)),
                "emergency_time_fraction": round(
                    sum(x["emergency_fraction"] * x["frames"] for x in s) / max(frames, 1), 4
                ),
                "emergency_distance_m": round(sum(x["emergency_distance_m"] for x in s), 2),
                "interventions_alerted_before": int(sum(x["interventions_alerted"] for x in s))
                if scored
                else None,
                # Chance level of the line above: frames with an alert in the 2 s up to them.
                "alert_window_fraction": round(
                    sum((x["alert_window_fraction"] or 0.0) * x["frames"] for x in s)
                    / max(frames, 1),
                    4,
                )
                if scored
                else None,
                # Does the score rank the frames in the 2 s before an intervention above the
                # others (deliberative frames; 0.5 = chance)?
                "score_auroc_before_intervention": None if roc is None else round(roc, 3),
                "intervention_kinds": kinds,
                "interventions_in_emergency": int(sum(i["mode"] == "emergency" for i in ints)),
                "interventions_with_vo_loss_1s": int(sum(i["lost_frames_1s"] > 0 for i in ints)),
                "interventions_overexposed_1s": int(
                    sum(i["overexposed_max_1s"] > 0.05 for i in ints)
                ),
                "interventions_within_2s_of_start": int(
                    sum(i["frames_since_start"] < 2 * cfg.loop.fps for i in ints)
                ),
                "mean_map_fraction_at_interventions": round(
                    float(np.mean([i["map_fraction"] for i in ints])), 4
                )
                if ints
                else None,
                "vo_lost_frame_fraction": round(
                    sum(x["vo_lost_frames"] for x in s) / max(frames, 1), 4
                ),
                "wall_s": round(sum(x["wall_s"] for x in s), 1),
                "ms_per_frame": round(1e3 * sum(x["wall_s"] for x in s) / max(frames, 1), 1),
            }
        )
    return {
        "interval": f"{cfg.confidence:.0%} exact Poisson (Garwood) on the intervention count; "
        "bootstrap over flights (seeds) beside it",
        "conditions": rows,
        "paired": _paired(cfg, root),
        "threshold": cfg.loop.threshold,
        "introspection_run": cfg.introspection_run,
        # The identity (sha1 of the weights) of the introspector the flights used.
        "introspector": next(
            (
                f["identity"]["introspector"]
                for rows in flown.values()
                for f in rows
                if f["identity"].get("introspector")
            ),
            None,
        ),
    }


def merge_summaries(summaries: list[dict[str, Any]]) -> dict[str, Any]:
    """One ``flights.json`` from several, e.g. an evaluation flown one density at a time.

    Each (density, condition) cell and each paired comparison must come from one summary
    only, and all must share the threshold. The introspector is compared by its identity (the
    sha1 of its weights, ``"introspector"``, which summaries carry since this function exists)
    where both summaries have one; a run folder can move (``checkpoints/record`` keeps copies),
    so differing ``introspection_run`` paths are kept, as a list, not refused.

    Raises:
      ValueError: naming the summary (by its position) that repeats a cell or flew another
        threshold or introspector.
    """
    if not summaries:
        raise ValueError("merge_summaries: no summaries given")
    first = summaries[0]
    merged = {k: v for k, v in first.items() if k not in ("conditions", "paired")}
    merged.update(conditions=[], paired=[])
    cells: set[tuple[str, str]] = set()
    pairs: set[tuple[str, str, str]] = set()
    ids = [s.get("introspector") for s in summaries]
    for k, s in enumerate(summaries):
        if s.get("threshold") != first.get("threshold"):
            raise ValueError(
                f"merge_summaries: summary {k} has threshold={s.get('threshold')!r}, summary 0 "
                f"{first.get('threshold')!r}: not one protocol"
            )
        known = [i for i in ids[:k] if i is not None]
        if ids[k] is not None and known and ids[k] != known[0]:
            raise ValueError(
                f"merge_summaries: summary {k} flew introspector {ids[k]}, an earlier one "
                f"{known[0]}: not one protocol"
            )
        for r in s["conditions"]:
            cell = (r["density"], r["condition"])
            if cell in cells:
                raise ValueError(f"merge_summaries: summary {k} repeats the cell {cell}")
            cells.add(cell)
            merged["conditions"].append(r)
        for p in s.get("paired") or []:
            pair = (p["density"], p["a"], p["b"])
            if pair in pairs:
                raise ValueError(f"merge_summaries: summary {k} repeats the pair {pair}")
            pairs.add(pair)
            merged["paired"].append(p)
    runs = list(dict.fromkeys(s.get("introspection_run") for s in summaries))
    merged["introspection_run"] = runs[0] if len(runs) == 1 else runs
    known = [i for i in ids if i is not None]
    merged["introspector"] = known[0] if known else None
    return merged


def merge_run(paths: list[str | os.PathLike], workdir: str | os.PathLike) -> dict[str, Any]:
    """Reads the ``flights.json`` at ``paths``, merges them (:func:`merge_summaries`) and writes
    the result with its Fig. 6 (``distance_per_intervention.png``) into ``workdir``.

    Raises:
      ValueError: naming the file that cannot be read or merged, or a ``workdir`` that is a
        run's own folder (it has ``flights/``: its ``flights.json`` is not overwritten).
    """
    import matplotlib

    matplotlib.use("Agg")
    summaries = []
    for p in paths:
        try:
            summaries.append(json.loads(Path(p).read_text()))
        except (OSError, json.JSONDecodeError) as e:
            raise ValueError(f"cannot read {p}: {e}") from e
        if not isinstance(summaries[-1], dict) or "conditions" not in summaries[-1]:
            raise ValueError(f"{p} is not a fly.py flights.json (no 'conditions')")
    try:
        merged = merge_summaries(summaries)
    except ValueError as e:
        raise ValueError(f"{e} (summaries: {', '.join(map(str, paths))})") from e
    out = Path(workdir)
    if (out / "flights").is_dir():
        raise ValueError(
            f"{out} is a fly.py run folder (it holds flights/); merge into another folder"
        )
    out.mkdir(parents=True, exist_ok=True)
    (out / "flights.json").write_text(json.dumps(merged, indent=1))
    plots.plot_distance_per_intervention(merged, out / "distance_per_intervention.png")
    return merged


def _ratio(a: int, b: int) -> float | None:
    return round(a / b, 4) if b else None


def _sites(flight: dict, radius_m: float) -> int:
    return failure_sites([i["position"] for i in flight["interventions"]], radius_m)


PAIRS = (
    ("vo+introspection", "vo"),
    ("exact", "vo"),
    ("exact", "vo+introspection"),
    ("vo+introspection", REACTIVE),
    (REACTIVE, "vo"),
)


def _paired(cfg: FlyConfig, root: Path) -> list[dict[str, Any]]:
    """Per density and pair of arms (A, B) flown on the same seeds: the ratio of A's distance
    per intervention to B's with a bootstrap over the seeds
    (:func:`~introspect_jax.sim.intervals.paired_ratio`), and per seed both arms' distance,
    interventions and failure sites."""
    flights = _flights(cfg, root)
    out = []
    for dens in cfg.densities:
        for a, b in PAIRS:
            fa = {f["identity"]["seed"]: f for f in flights.get((dens, a), [])}
            fb = {f["identity"]["seed"]: f for f in flights.get((dens, b), [])}
            seeds = sorted(set(fa) & set(fb))
            if not seeds:
                continue
            col = lambda fs, k, seeds=seeds: [fs[s]["summary"][k] for s in seeds]  # noqa: E731
            r = paired_ratio(
                col(fa, "distance_m"), col(fa, "interventions"),
                col(fb, "distance_m"), col(fb, "interventions"),
                confidence=cfg.confidence, resamples=cfg.bootstrap,
            )  # fmt: skip
            per_seed = [
                {
                    "seed": s,
                    a: [
                        fa[s]["summary"]["distance_m"],
                        fa[s]["summary"]["interventions"],
                        _sites(fa[s], cfg.site_radius_m),
                    ],
                    b: [
                        fb[s]["summary"]["distance_m"],
                        fb[s]["summary"]["interventions"],
                        _sites(fb[s], cfg.site_radius_m),
                    ],
                }  # fmt: skip
                for s in seeds
            ]
            out.append({"density": dens, "a": a, "b": b, "ratio": r, "per_seed": per_seed})
    return out


def _fmt(x: float | None) -> str:
    return "inf" if x is None else f"{x:.1f}"


def _fmt3(x: float | None) -> str:
    return "-" if x is None else f"{x:.2f}"


def table(summary: dict[str, Any]) -> str:
    """A markdown table of ``flights.json``."""
    head = (
        "| density | condition | flights | distance (m) | interventions | failure sites | "
        "m / intervention (95% Poisson) | bootstrap over seeds | alerts / 100 m | "
        "time in emergency | interventions alerted in the 2 s before (chance) | "
        "score AUROC, 2 s before interventions |\n"
        "|---|---|--:|--:|--:|--:|--:|--:|--:|--:|--:|--:|\n"
    )
    lines = []
    for r in summary["conditions"]:
        d = r["distance_per_intervention_m"]
        est = f">= {d['lo']:.1f}" if d["estimate"] is None else f"{d['estimate']:.1f}"
        b = r["bootstrap_interval_m"]
        al = r["interventions_alerted_before"]
        alerted = (
            "-" if al is None else f"{al} / {r['interventions']} ({r['alert_window_fraction']:.0%})"
        )
        lines.append(
            f"| {r['density']} | {r['condition']} | {r['flights']} | {r['distance_m']:.1f} | "
            f"{r['interventions']} | {r.get('failure_sites', '-')} | "
            f"{est} [{_fmt(d['lo'])}, {_fmt(d['hi'])}] | "
            f"[{_fmt(b[0])}, {_fmt(b[1])}] | "
            f"{'-' if r['alerts_per_100m'] is None else r['alerts_per_100m']} | "
            f"{100 * r['emergency_time_fraction']:.0f} % | "
            f"{alerted} | {_fmt3(r['score_auroc_before_intervention'])} |"
        )
    out = head + "\n".join(lines)
    pairs = summary.get("paired") or []
    if pairs:
        out += (
            "\n\n| density | A / B | seeds | ratio of m / intervention | 95 % bootstrap "
            "over seeds | 95 % exact conditional (Poisson counts) |\n|---|---|--:|--:|--:|--:|\n"
        )
        inf = lambda x: "inf" if x is None else f"{x:.2f}"  # noqa: E731
        for p in pairs:
            r = p["ratio"]
            na, nb = r.get("interventions", [None, None])
            est = inf(r["estimate"]) if r["estimate"] is not None or (na == 0 and nb) else "-"
            ex = r.get("exact") or [None, None]
            exact = "-" if ex[0] is None else f"[{ex[0]:.2f}, {inf(ex[1])}]"
            # Neither arm had an intervention: the ratio is undefined, and so is its interval
            # (every resample counts 1, the bootstrap's convention for "no difference seen").
            boot = "-" if na == 0 and nb == 0 else f"[{inf(r['lo'])}, {inf(r['hi'])}]"
            out += (
                f"| {p['density']} | {p['a']} / {p['b']} | {r['pairs']} | {est} "
                f"| {boot} | {exact} |\n"
            )
    return out


# ---------------------------------------------------------------------------------------------
# Figures.


def plot_all(cfg: FlyConfig, root: Path, summary: dict[str, Any]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    plots.plot_distance_per_intervention(summary, root / "distance_per_intervention.png")
    flights = _flights(cfg, root)
    plots.plot_flight_map(cfg, flights, root / "flight_map.png")
    plots.plot_strips(flights, "alert", root / "alert_strips.png")
    plots.plot_strips(flights, "intervention", root / "intervention_strips.png")
