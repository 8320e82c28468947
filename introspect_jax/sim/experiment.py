"""The flight experiment of Fig. 6 / Fig. 7: distance per intervention with and without
introspection, in low- and high-density forests.

``run_flights(cfg, workdir)`` flies every (density, seed, condition) of a :class:`FlyConfig`
(the conditions of one (density, seed) fly the same forest with the same camera-noise stream:
a paired comparison), each flight with its own progress bar, in ``workers`` processes, and
writes into ``workdir``:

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
import math
import multiprocessing
import os
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import tqdm

from introspect_jax.configs import Config, check_preset
from introspect_jax.introspection.metrics import auroc
from introspect_jax.sim.flight import (
    CONDITIONS,
    EMERGENCY,
    ClosedLoopConfig,
    FlightRecord,
    fly_closed_loop,
    make_world,
)
from introspect_jax.world.forest import FOREST_PRESETS
from introspect_jax.world.render import RenderConfig

UNTRAINED = ""  # FlyConfig.introspection_run value: a random-weight smoke network (tests)


@dataclasses.dataclass(frozen=True)
class FlyConfig(Config):
    """The whole experiment: which flights, with which introspector, how many processes."""

    # One flight's loop (camera, perception, planner, pilot).
    loop: ClosedLoopConfig = ClosedLoopConfig(duration_s=40.0)
    # Forest presets flown (the paper: low and high clutter density).
    densities: tuple[str, ...] = ("low_density", "high_density")
    # Perception conditions (subset of CONDITIONS).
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

    def __post_init__(self):
        bad = [c for c in self.conditions if c not in CONDITIONS]
        if bad or not self.conditions:
            raise ValueError(f"FlyConfig.conditions: unknown {bad}; choose from {CONDITIONS}")
        bad = [d for d in self.densities if d not in FOREST_PRESETS]
        if bad or not self.densities:
            raise ValueError(f"FlyConfig.densities: unknown {bad}; choose from {FOREST_PRESETS}")
        if self.seeds < 1 or self.workers < 1:
            raise ValueError("FlyConfig: seeds and workers must be >= 1")
        if not 0.0 < self.confidence < 1.0:
            raise ValueError("FlyConfig.confidence must be in (0, 1)")


def preset(name: str) -> FlyConfig:
    """``smoke`` (a test's seconds), ``demo`` (about 20 minutes on a 2-core CPU), ``paper``."""
    check_preset(name)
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
        )
        return FlyConfig(loop=loop, seeds=1, introspection_run=UNTRAINED, workers=1)
    if name == "demo":
        # 4 seeds x 40 s x 2 densities x 3 conditions = 19200 frames (about 240 m of flight
        # per condition); about 135 ms per VO frame (VO 87, render 28, introspection 20) and
        # 32 ms per exact frame on one core.
        return FlyConfig(loop=ClosedLoopConfig(duration_s=40.0), seeds=4, workers=2)
    return FlyConfig(
        loop=ClosedLoopConfig(image_size=(320, 240), duration_s=300.0),
        seeds=10,
        introspection_run=os.path.join("checkpoints", "introspection", "paper"),
        workers=max(1, (os.cpu_count() or 2) // 2),
    )


# ---------------------------------------------------------------------------------------------
# Intervals.


def _poisson_cdf(k: int, mu: float) -> float:
    """P(X <= k) for X ~ Poisson(mu)."""
    if mu <= 0:
        return 1.0
    return float(sum(math.exp(i * math.log(mu) - mu - math.lgamma(i + 1)) for i in range(k + 1)))


def _solve(f, target: float, lo: float, hi: float) -> float:
    """Root of the decreasing f(mu) = target by bisection on [lo, hi]."""
    while f(hi) > target:
        hi *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if f(mid) > target else (lo, mid)
    return 0.5 * (lo + hi)


def poisson_interval(count: int, confidence: float = 0.95) -> tuple[float, float]:
    """Exact (Garwood) two-sided interval of a Poisson mean from one observed ``count``.

    ``lo`` solves ``P(X >= count | lo) = alpha / 2`` (0 when count = 0), ``hi`` solves
    ``P(X <= count | hi) = alpha / 2``; the same as the chi-square quantiles
    ``chi2(alpha/2, 2k) / 2`` and ``chi2(1 - alpha/2, 2k + 2) / 2``.
    """
    k = int(count)
    if k < 0:
        raise ValueError(f"poisson_interval: count must be >= 0, got {count}")
    a = 1.0 - confidence
    hi = _solve(lambda m: _poisson_cdf(k, m), a / 2, 0.0, k + 10.0)
    lo = 0.0 if k == 0 else _solve(lambda m: _poisson_cdf(k - 1, m), 1 - a / 2, 0.0, k + 10.0)
    return lo, hi


def distance_per_intervention(
    distance_m: float, interventions: int, confidence: float = 0.95
) -> dict[str, Any]:
    """``D / N`` with the interval ``[D / hi, D / lo]`` from :func:`poisson_interval`.

    Returns ``{"estimate", "lo", "hi"}`` in metres; ``estimate`` and ``hi`` are None (infinite)
    when there was no intervention (``lo`` is then the one-sided-like lower bound D / hi).
    """
    lo_mu, hi_mu = poisson_interval(interventions, confidence)
    est = distance_m / interventions if interventions else None
    return {
        "estimate": est,
        "lo": distance_m / hi_mu,
        "hi": distance_m / lo_mu if lo_mu > 0 else None,
    }


def bootstrap_interval(
    distances: Sequence[float],
    counts: Sequence[int],
    *,
    confidence: float = 0.95,
    resamples: int = 2000,
    seed: int = 0,
) -> tuple[float | None, float | None]:
    """Percentile bootstrap over flights of ``sum(D) / sum(N)`` (None where infinite)."""
    d = np.asarray(distances, np.float64)
    c = np.asarray(counts, np.float64)
    if d.size == 0:
        return None, None
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, d.size, (resamples, d.size))
    num, den = d[idx].sum(1), c[idx].sum(1)
    with np.errstate(divide="ignore"):
        ratio = np.where(den > 0, num / np.maximum(den, 1e-300), np.inf)
    a = 1.0 - confidence
    lo, hi = np.quantile(ratio, [a / 2, 1 - a / 2], method="inverted_cdf")  # inf-safe
    f = lambda x: float(x) if np.isfinite(x) else None
    return f(lo), f(hi)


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
    from introspect_jax.introspection.train import preset as intro_preset
    from introspect_jax.models import regressor as hinge
    from introspect_jax.models.alexnet import TwoStackAlexNet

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
    from introspect_jax.introspection.train import INTROSPECTOR_FILE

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


def flight_name(condition: str, density: str, seed: int) -> str:
    return f"{condition.replace('+', '_')}_{density}_s{seed}"


def _uses_introspector(cfg: FlyConfig, condition: str) -> bool:
    return condition == "vo+introspection" or (condition == "vo" and cfg.passive_scores)


def _identity(cfg: FlyConfig, condition: str, density: str, seed: int, intro_id: str | None):
    return {
        "condition": condition,
        "density": density,
        "seed": int(seed),
        "loop": cfg.loop.to_dict(),
        "introspector": intro_id if _uses_introspector(cfg, condition) else None,
        "system": cfg.system if _uses_introspector(cfg, condition) else None,
    }


def _write_flight(path: Path, identity: dict, rec: FlightRecord) -> dict:
    """Writes a flight's JSON (+ strips npz) atomically; returns the JSON's content."""
    arrays = {}
    strip_meta: dict[str, list] = {}
    for kind, strips in rec.strips.items():
        strip_meta[kind] = []
        for j, s in enumerate(strips):
            arrays[f"{kind}_{j}_frames"] = s["frames"]
            arrays[f"{kind}_{j}_indices"] = s["indices"]
            arrays[f"{kind}_{j}_scores"] = s["scores"]
            strip_meta[kind].append(int(s["frame"]))
    out = {
        "identity": identity,
        "summary": rec.summary(),
        "threshold": None if not np.isfinite(rec.threshold) else rec.threshold,
        "interventions": rec.interventions,
        "alerts": rec.alerts,
        "strips": strip_meta,
        "log": rec.log(),
    }
    npz = path.with_suffix(".npz")
    tmp = npz.with_name(npz.stem + ".part.npz")
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, npz)
    tmp = path.with_name(path.name + ".part")
    tmp.write_text(json.dumps(out, allow_nan=False))
    os.replace(tmp, path)
    return out


def _read_flight(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def load_strips(path: str | os.PathLike, kind: str, j: int) -> dict[str, np.ndarray]:
    """Strip ``j`` of ``kind`` ("alert" / "intervention") of a flight file: ``frames`` uint8
    (k, H, W, 3), ``indices`` (k,), ``scores`` (k,)."""
    npz = Path(path).with_suffix(".npz")
    try:
        with np.load(npz) as z:
            return {k: z[f"{kind}_{j}_{k}"] for k in ("frames", "indices", "scores")}
    except (OSError, KeyError, ValueError) as e:
        raise ValueError(f"{npz}: no {kind} strip {j} ({e})") from e


def _fly_task(task: dict) -> dict:
    """One flight in a worker (or this) process; returns its summary and file name."""
    cfg = FlyConfig.from_json(task["config"])
    cond, dens, seed = task["condition"], task["density"], task["seed"]
    world = make_world(dens, seed, cfg.loop)
    intro = (
        _introspector(cfg.introspection_run, cfg.system) if _uses_introspector(cfg, cond) else None
    )
    pos = task.get("position")
    rec = fly_closed_loop(
        world,
        cfg.loop,
        cond,
        introspector=intro,
        seed=seed,
        progress=task["progress"],
        desc=flight_name(cond, dens, seed),
        position=pos,
    )
    path = Path(task["path"])
    out = _write_flight(path, task["identity"], rec)
    return {"name": path.stem, "summary": out["summary"]}


def _worker_init():
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")


def _slot() -> int:
    ident = multiprocessing.current_process()._identity
    return int(ident[0]) if ident else 0


def _pool_task(task: dict) -> dict:
    task = dict(task, position=_slot())
    return _fly_task(task)


def run_flights(
    cfg: FlyConfig, workdir: str | os.PathLike, *, progress: bool = True
) -> dict[str, Any]:
    """Flies (or resumes) every flight of ``cfg`` into ``workdir``; writes the summary and
    figures (module docstring) and returns the summary (``flights.json``'s content)."""
    t_start = time.perf_counter()
    root = Path(workdir)
    need_intro = any(_uses_introspector(cfg, c) for c in cfg.conditions)
    intro_id = introspector_id(cfg.introspection_run) if need_intro else None
    if need_intro and cfg.introspection_run != UNTRAINED:
        _check_introspector(cfg)
    fdir = root / "flights"
    fdir.mkdir(parents=True, exist_ok=True)
    (root / "config.json").write_text(cfg.to_json())
    tasks, done = [], {}
    # Costly conditions first, so that the processes finish together.
    order = sorted(cfg.conditions, key=lambda c: ("vo+introspection", "vo", "exact").index(c))
    for seed in range(cfg.base_seed, cfg.base_seed + cfg.seeds):
        for dens in cfg.densities:
            for cond in order:
                path = fdir / (flight_name(cond, dens, seed) + ".json")
                ident = _identity(cfg, cond, dens, seed, intro_id)
                old = _read_flight(path) if path.is_file() else None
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
    if done:
        print(f"fly: {len(done)} finished flights found in {fdir}, {len(tasks)} to fly", flush=True)
    workers = min(cfg.workers, len(tasks))
    if workers <= 1:
        for task in tqdm.tqdm(tasks, desc="flights", disable=not progress or len(tasks) < 2):
            r = _fly_task(task)
            done[r["name"]] = r["summary"]
    else:
        ctx = multiprocessing.get_context("spawn")
        with ctx.Pool(workers, initializer=_worker_init) as pool:
            results = pool.imap_unordered(_pool_task, tasks)
            for r in tqdm.tqdm(
                results, total=len(tasks), desc="flights", position=0, disable=not progress
            ):
                done[r["name"]] = r["summary"]
    summary = summarise(cfg, root)
    summary["wall_s_this_run"] = round(time.perf_counter() - t_start, 1)
    summary["flown_this_run"] = len(tasks)
    (root / "flights.json").write_text(json.dumps(summary, indent=1, allow_nan=False))
    plot_all(cfg, root, summary)
    return summary


def _check_introspector(cfg: FlyConfig) -> None:
    """The run's frames should be the loop's image size (warn otherwise)."""
    from introspect_jax.introspection.train import INTROSPECTOR_META, IntrospectionConfig

    meta = Path(cfg.introspection_run) / INTROSPECTOR_META
    icfg = IntrospectionConfig.from_json(meta.read_text())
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
    out: dict[tuple[str, str], list[dict]] = {}
    for dens in cfg.densities:
        for cond in cfg.conditions:
            rows = []
            for seed in range(cfg.base_seed, cfg.base_seed + cfg.seeds):
                path = root / "flights" / (flight_name(cond, dens, seed) + ".json")
                f = _read_flight(path) if path.is_file() else None
                if f is not None:
                    f["path"] = str(path)
                    rows.append(f)
            out[(dens, cond)] = rows
    return out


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
    for (dens, cond), flights in _flights(cfg, root).items():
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
                "alert_onsets": onsets,
                "alerts_per_100m": round(100.0 * onsets / D, 2) if D > 0 and scored else None,
                "alert_frame_fraction": round(sum(x["alert_frames"] for x in s) / scored, 4)
                if scored
                else None,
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
        "bootstrap over flights beside it",
        "conditions": rows,
        "threshold": cfg.loop.threshold,
        "introspection_run": cfg.introspection_run,
    }


def _fmt(x: float | None) -> str:
    return "inf" if x is None else f"{x:.1f}"


def _fmt3(x: float | None) -> str:
    return "-" if x is None else f"{x:.2f}"


def table(summary: dict[str, Any]) -> str:
    """A markdown table of ``flights.json``."""
    head = (
        "| density | condition | flights | distance (m) | interventions | m / intervention "
        "(95% Poisson) | bootstrap | alerts / 100 m | time in emergency | interventions "
        "alerted in the 2 s before (chance) | score AUROC, 2 s before interventions |\n"
        "|---|---|--:|--:|--:|--:|--:|--:|--:|--:|--:|\n"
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
            f"{r['interventions']} | {est} [{_fmt(d['lo'])}, {_fmt(d['hi'])}] | "
            f"[{_fmt(b[0])}, {_fmt(b[1])}] | "
            f"{'-' if r['alerts_per_100m'] is None else r['alerts_per_100m']} | "
            f"{100 * r['emergency_time_fraction']:.0f} % | "
            f"{alerted} | {_fmt3(r['score_auroc_before_intervention'])} |"
        )
    return head + "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# Figures.


def plot_all(cfg: FlyConfig, root: Path, summary: dict[str, Any]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    plot_distance_per_intervention(summary, root / "distance_per_intervention.png")
    flights = _flights(cfg, root)
    plot_flight_map(cfg, flights, root / "flight_map.png")
    plot_strips(flights, "alert", root / "alert_strips.png")
    plot_strips(flights, "intervention", root / "intervention_strips.png")


_COLORS = {"vo": "#888888", "vo+introspection": "#1f77b4", "exact": "#2ca02c"}


def plot_distance_per_intervention(summary: dict[str, Any], path: Path) -> None:
    """Fig. 6: bars of D / N per condition, one panel per density, with the Poisson interval;
    a hatched bar is a flight set without intervention (its height: the distance flown)."""
    import matplotlib.pyplot as plt

    rows = summary["conditions"]
    dens = list(dict.fromkeys(r["density"] for r in rows))
    fig, axes = plt.subplots(1, len(dens), figsize=(4.6 * len(dens), 4.2), squeeze=False)
    for ax, d in zip(axes[0], dens, strict=True):
        sub = [r for r in rows if r["density"] == d]
        for j, r in enumerate(sub):
            dpi = r["distance_per_intervention_m"]
            zero = dpi["estimate"] is None
            h = r["distance_m"] if zero else dpi["estimate"]
            ax.bar(
                j,
                h,
                color=_COLORS.get(r["condition"], "C3"),
                hatch="//" if zero else None,
                edgecolor="k",
                lw=0.6,
            )
            if not zero:
                hi = dpi["hi"] if dpi["hi"] is not None else h
                ax.errorbar(j, h, yerr=[[h - dpi["lo"]], [hi - h]], color="k", capsize=4)
            label = f"{h:.0f} m\n{r['interventions']} int." if not zero else f"none in\n{h:.0f} m"
            ax.annotate(
                label,
                (j, h),
                ha="center",
                va="bottom",
                fontsize=8,
                xytext=(0, 3),
                textcoords="offset points",
            )
        ax.set_xticks(range(len(sub)), [r["condition"] for r in sub], fontsize=9)
        ax.set_title(d.replace("_", " "))
        ax.set_ylabel("distance per intervention [m]")
        ax.set_yscale("log")
        top = max(
            [r["distance_m"] for r in sub]
            + [r["distance_per_intervention_m"]["hi"] or 0.0 for r in sub]
        )
        ax.set_ylim(1.0, max(10.0, top) * 3.0)
    fig.suptitle("average distance flown per intervention (95% Poisson interval)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _pick_map(cfg: FlyConfig, flights) -> tuple[str, int] | None:
    """The (density, seed) drawn in Fig. 7a: the densest forest's seed whose introspective
    flight alerted the most (else the first)."""
    dens = cfg.densities[-1]
    best, best_n = None, -1
    for f in flights.get((dens, "vo+introspection"), []) or flights.get(
        (dens, cfg.conditions[0]), []
    ):
        n = f["summary"]["alert_onsets"]
        if n > best_n:
            best, best_n = f["identity"]["seed"], n
    return None if best is None else (dens, best)


def plot_flight_map(cfg: FlyConfig, flights, path: Path) -> None:
    """Fig. 7a: top-down map of one forest, one panel per condition: trunks (brown), bushes
    (green), the path (black; orange in emergency maneuvers), alerts (blue asterisks),
    interventions (red crosses, dashed to the reset point)."""
    import matplotlib.pyplot as plt

    pick = _pick_map(cfg, flights)
    if pick is None:
        return
    dens, seed = pick
    world = make_world(dens, seed, cfg.loop)
    conds = [
        c for c in cfg.conditions if any(f["identity"]["seed"] == seed for f in flights[(dens, c)])
    ]
    f0 = world.forest
    runs = {c: next(f for f in flights[(dens, c)] if f["identity"]["seed"] == seed) for c in conds}
    allpos = np.concatenate([np.asarray(f["log"]["position"])[:, :2] for f in runs.values()])
    lo, hi = allpos.min(0) - 4.0, allpos.max(0) + 4.0  # one extent for every panel
    panel_h = float(np.clip(12.0 * (hi[1] - lo[1]) / max(hi[0] - lo[0], 1.0) + 0.8, 2.5, 7.0))
    fig, axes = plt.subplots(len(conds), 1, figsize=(13, panel_h * len(conds)), squeeze=False)
    alt = cfg.loop.altitude_m
    ax_xy = (
        f0.trunk_base[:, :2]
        + f0.trunk_axis[:, :2] * (alt / np.maximum(f0.trunk_axis[:, 2], 1e-3))[:, None]
    )
    for ax, cond in zip(axes[:, 0], conds, strict=True):
        fl = runs[cond]
        pos = np.asarray(fl["log"]["position"])
        mode = np.asarray(fl["log"]["mode"])
        keep = np.all((ax_xy > lo) & (ax_xy < hi), axis=1)
        for (x, y), r in zip(ax_xy[keep], f0.trunk_radius[keep], strict=True):
            ax.add_patch(plt.Circle((x, y), r, color="saddlebrown"))
        bk = np.all((f0.bush_center[:, :2] > lo) & (f0.bush_center[:, :2] < hi), axis=1)
        for (x, y), r in zip(f0.bush_center[bk, :2], f0.bush_axes[bk, 0], strict=True):
            ax.add_patch(plt.Circle((x, y), r, color="yellowgreen", alpha=0.5))
        # Break the path at resets.
        jumps = {i["frame"] + 1 for i in fl["interventions"]}
        start = 0
        for end in sorted(jumps | {len(pos)}):
            seg = slice(start, end)
            ax.plot(pos[seg, 0], pos[seg, 1], color="k", lw=1.0)
            em = np.where(mode[seg] == EMERGENCY, 1.0, np.nan)
            ax.plot(pos[seg, 0] * em, pos[seg, 1] * em, color="darkorange", lw=2.5)
            start = end
        for a in fl["alerts"]:
            ax.plot(*a["position"][:2], "*", color="blue", ms=6, alpha=0.7, zorder=1)
        for i in fl["interventions"]:
            ax.plot(*i["position"][:2], "x", color="red", ms=9, mew=2)
            ax.plot(
                [i["position"][0], i["reset_to"][0]],
                [i["position"][1], i["reset_to"][1]],
                "--",
                color="red",
                lw=0.8,
            )
        s = fl["summary"]
        ax.set_title(
            f"{cond}: {s['distance_m']:.0f} m, {s['interventions']} interventions, "
            f"{s['alert_onsets']} alerts ({dens.replace('_', ' ')}, seed {seed})",
            fontsize=10,
        )
        ax.set_aspect("equal")
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_ylabel("y [m]")
    axes[-1, 0].set_xlabel("x [m] (goal direction)")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def plot_strips(flights, kind: str, path: Path, max_rows: int = 4) -> None:
    """Fig. 7c: rows of frames around alert onsets (``kind="alert"``, from the introspective
    flights first) or before interventions (``"intervention"``, from the "vo" flights first),
    one row per event from different flights, with each frame's score."""
    import matplotlib.pyplot as plt

    if kind == "alert":  # the alerts that acted; the passive ones only if there are none
        order = (
            ("vo+introspection",)
            if any(
                f["strips"].get(kind)
                for (_, c), fl in flights.items()
                if c == "vo+introspection"
                for f in fl
            )
            else ("vo",)
        )
    else:
        order = ("vo", "vo+introspection", "exact")
    events = []
    dens = list(dict.fromkeys(d for d, _ in flights))[::-1]  # the densest forest first
    for cond in order:
        # Round robin over the densities: seed 0 of each, then seed 1 of each, ...
        per = [[f for f in flights.get((d, cond), []) if f["strips"].get(kind)] for d in dens]
        for k in range(max((len(p) for p in per), default=0)):
            events.extend((p[k], 0) for p in per if k < len(p))
    # The first event of each flight, in that order; an event seen in another condition's
    # flight (the flights of one forest are the same until they diverge) only once.
    rows, seen = [], set()
    for f, j in events:
        idn = f["identity"]
        key = (idn["density"], idn["seed"], f["strips"][kind][j])
        if key not in seen and len(rows) < max_rows:
            seen.add(key)
            rows.append((f, j))
    if not rows:
        return
    strips = [load_strips(f["path"], kind, j) for f, j in rows]
    k = max(len(s["indices"]) for s in strips)
    fig, axes = plt.subplots(len(rows), k, figsize=(2.2 * k, 1.9 * len(rows)), squeeze=False)
    for r, ((f, j), s) in enumerate(zip(rows, strips, strict=True)):
        ev = f["strips"][kind][j]
        info = next((a for a in f[kind + "s"] if a["frame"] == ev), {})
        for c in range(k):
            ax = axes[r, c]
            ax.axis("off")
            if c >= len(s["indices"]):
                continue
            ax.imshow(s["frames"][c])
            sc = s["scores"][c]
            dt = (
                (int(s["indices"][c]) - ev)
                / f["summary"]["frames"]
                * f["summary"]["seconds_simulated"]
            )
            ax.set_title(
                f"t{dt:+.2f}s" + ("" if not np.isfinite(sc) else f"  score {sc:.2f}"), fontsize=7
            )
        idn = f["identity"]
        what = (
            f"{idn['condition']}\n{idn['density'].replace('_', ' ')} s{idn['seed']}, frame {ev}"
            + (f", {info.get('kind')}" if kind == "intervention" else "")
            + f"\noverexp. {info.get('overexposed', info.get('overexposed_max_1s', 0)):.2f}, "
            f"yaw {info.get('yaw_rate_dps', info.get('yaw_rate_dps_1s', 0)):.0f} deg/s"
        )
        axes[r, 0].text(
            -0.05, 0.5, what, transform=axes[r, 0].transAxes, ha="right", va="center", fontsize=7
        )
    title = "frames around alerts" if kind == "alert" else "frames before interventions"
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.subplots_adjust(left=0.22)
    fig.savefig(path, dpi=90)
    plt.close(fig)
