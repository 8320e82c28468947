"""DAgger for the reactive arm: Ross et al. (2013)'s monocular reactive control, learned in the
simulator from the planner on exact depth (issue 21).

The policy (:class:`~introspect_jax.sim.reactive.ReactivePolicy`): per-frame visual features
of the current image and its optical flow over a window grid
(:mod:`introspect_jax.planning.reactive`: Radon, structure tensor, Laws' masks, flow
statistics), a ridge regressor to the lateral command, flown by the reactive controller at the
cruise speed of the other arms with the heading held to the goal
(:func:`~introspect_jax.planning.control.reactive_control_step`).

The expert: the receding-horizon planner on exact depth with its memory (the upper-bound arm's
planner), its command in the reactive action space the lateral component of pure pursuit's
desired velocity along its chosen path (:func:`~introspect_jax.planning.control.
lateral_command`), logged at every frame of every flight here as the label of the state.

**Rounds** (DAgger, Ross, Gordon & Bagnell 2011): round ``r`` flies ``flights`` training
flights in which each frame is flown by the expert with probability ``betas[r]`` and by the
previous round's policy otherwise (round 0: ``betas[0] = 1``, the expert alone); every visited
frame is labelled with the expert's command; the data of all rounds so far are aggregated and
the ridge regressor is refitted. The default schedule is the DAgger paper's parameter-free
``beta_i = I(i = 0)`` (the expert only in the first round, which the paper reports works best
in practice). The ridge penalty of each fit is chosen from ``lambdas`` by the mean squared
error on the labelled frames of the validation flights flown so far (round 0: the expert's own
validation flights; then each round's policy's). Each round's policy then flies the
validation flights alone; its interventions and distance are the per-round report. The policy
handed to the flight evaluation (``final``) is the round with the most validation distance per
intervention (validation flights only; ties: the later round).

Seeds: training forests from :data:`DAGGER_SEED` (3000) on, ``DAGGER_SEED + r * flights + k``
for flight ``k`` of round ``r``, disjoint from the collection (2000 ..), validation (1000 ..)
and test (0 ..) forests; validation flights are the flight experiment's
(:data:`~introspect_jax.runs.fly.VALIDATION_SEED` on, ``validation_seeds`` per density).

Ground truth: the exact depth reaches only the expert's planner (the labels); the policy reads
the camera image alone, in training and in the evaluation (where no map is computed at all).

Writes into the work folder: ``round_<r>/train/<flight>.npz`` (per visited frame: features,
label, the command flown, whether the expert flew it) and ``.json`` (its identity and totals),
``round_<r>/policy/`` (the fitted policy), ``round_<r>/validation/`` (the validation flights),
``validation_expert/`` and ``dagger.json`` (the per-round table); a flight already written with
the same identity is kept, so a killed run resumes.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import time
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import tqdm

from introspect_jax import parallel
from introspect_jax.configs import Config, check_preset
from introspect_jax.planning import reactive as R
from introspect_jax.runs import fly
from introspect_jax.sim.flight import REACTIVE, ClosedLoopConfig, fly_flights, make_world
from introspect_jax.sim.intervals import failure_sites
from introspect_jax.sim.reactive import ReactivePolicy, load_policy, policy_id, save_policy
from introspect_jax.sim.records import read_flight
from introspect_jax.world.forest import FOREST_PRESETS

DAGGER_SEED = 3000
EXTRA_PRESETS: tuple[str, ...] = ()


@dataclasses.dataclass(frozen=True)
class DaggerConfig(Config):
    """The DAgger run (module docstring)."""

    RANGES: ClassVar[dict[str, str]] = {
        "flights": ">= 1",
        "betas": "[0, 1]",
        "lambdas": ">= 0",
        "max_lateral": "> 0",
        "validation_seeds": ">= 1",
        "validation_duration_s": "> 0",
        "workers": ">= 1",
    }

    # One flight's loop (camera, planner of the expert, pilot); its duration is a training
    # flight's. Its image size is the camera's; the features resize to their own size.
    loop: ClosedLoopConfig = ClosedLoopConfig(duration_s=20.0)
    # The policy's features.
    features: R.ReactiveFeatureConfig = R.ReactiveFeatureConfig()
    # Training forests, cycled over a round's flights.
    densities: tuple[str, ...] = ("low_density", "high_density")
    # Training flights per round.
    flights: int = 6
    # Per round, the probability that the expert flies a frame; len(betas) rounds, round 0's
    # must be 1 (no policy yet).
    betas: tuple[float, ...] = (1.0, 0.0, 0.0, 0.0)
    # Ridge penalties to choose from on validation (standardised features).
    lambdas: tuple[float, ...] = (1.0, 10.0, 100.0, 1000.0, 10000.0, 100000.0)
    # The policy's command bound, m/s (the expert's command never exceeds the cruise speed).
    max_lateral: float = 1.5
    # Validation flights: these densities, validation_seeds each, of validation_duration_s.
    validation_densities: tuple[str, ...] = ("low_density", "high_density")
    validation_seeds: int = 2
    validation_duration_s: float = 40.0
    # Processes flying the flights.
    workers: int = 2

    def __post_init__(self):
        if not self.betas or self.betas[0] != 1.0:
            raise ValueError(
                f"DaggerConfig.betas: round 0 has no policy yet, its beta must be 1 (got {self.betas})"
            )
        for name in ("densities", "validation_densities"):
            bad = [d for d in getattr(self, name) if d not in FOREST_PRESETS]
            if bad or not getattr(self, name):
                raise ValueError(
                    f"DaggerConfig.{name}: unknown {bad}; choose from {FOREST_PRESETS}"
                )
        if not self.lambdas:
            raise ValueError("DaggerConfig.lambdas: give at least one penalty")

    @property
    def rounds(self) -> int:
        return len(self.betas)

    def validation_loop(self) -> ClosedLoopConfig:
        return self.loop.replace(duration_s=self.validation_duration_s)


Config = DaggerConfig


def preset(name: str) -> DaggerConfig:
    """``smoke`` (a test's seconds: the smoke loop, 2 x 1.5 s flights, 2 rounds, one
    validation flight), ``demo`` (6 x 20 s training flights per round, 4 rounds, 2 x 40 s
    validation flights per density; CPU minutes), ``paper`` (320x240, 20 x 60 s flights per
    round, 6 rounds, 5 validation flights per density)."""
    check_preset(name, EXTRA_PRESETS)
    if name == "smoke":
        loop = fly.preset("smoke").loop
        return DaggerConfig(
            loop=loop,
            features=R.ReactiveFeatureConfig(size=(60, 48), grid=(2, 3), radon_angles=4),
            densities=("high_density",),
            flights=2,
            betas=(1.0, 0.0),
            validation_densities=("high_density",),
            validation_seeds=1,
            validation_duration_s=loop.duration_s,
            workers=1,
        )
    if name == "demo":
        return DaggerConfig()
    return DaggerConfig(
        loop=fly.preset("paper").loop.replace(duration_s=60.0),
        features=R.ReactiveFeatureConfig(size=(320, 240)),
        flights=20,
        betas=(1.0, 0.0, 0.0, 0.0, 0.0, 0.0),
        validation_seeds=5,
        validation_duration_s=60.0,
        workers=max(1, (os.cpu_count() or 2) // 2),
    )


# ---------------------------------------------------------------------------------------------
# Flights.


def _identity(cfg: DaggerConfig, kind: str, density: str, seed: int, beta: float,
              policy: str | None, duration_s: float) -> dict:  # fmt: skip
    return {
        "kind": kind,
        "density": density,
        "seed": int(seed),
        "beta": float(beta),
        "policy": policy,
        "loop": cfg.loop.replace(duration_s=duration_s).to_dict(),
        "features": cfg.features.to_dict(),
        "max_lateral": cfg.max_lateral,
    }


def _flight_task(task: dict) -> dict:
    """One labelled flight (in a worker process, or this one): writes its frames' data
    (``.npz``) and its record (``.json``); returns the record."""
    cfg = DaggerConfig.from_json(task["config"])
    ident = task["identity"]
    loop = cfg.loop.replace(duration_s=task["duration_s"])
    world = make_world(ident["density"], ident["seed"], loop)
    if task["policy_dir"]:
        policy = load_policy(task["policy_dir"], beta=ident["beta"], seed=ident["seed"],
                             labelled=True)  # fmt: skip
    else:
        policy = ReactivePolicy(None, cfg.features, max_lateral=cfg.max_lateral, beta=1.0,
                                seed=ident["seed"], labelled=True)  # fmt: skip
    rows: dict[str, list] = {"features": [], "label": [], "command": [], "expert": []}

    def hook(i, t, frame, camera, log):
        rows["features"].append(policy.last_features)
        rows["label"].append(float(log["expert_command"]))
        rows["command"].append(float(log["command"]))
        rows["expert"].append(policy.last_expert)

    (rec,) = fly_flights(
        [world],
        loop,
        REACTIVE,
        policies=[policy],
        seeds=[ident["seed"]],
        progress=task["progress"],
        desc=task["name"],
        on_frame=hook,
    )
    path = Path(task["path"])
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".part.npz")
    np.savez_compressed(
        tmp,
        features=np.stack(rows["features"]).astype(np.float32),
        label=np.asarray(rows["label"], np.float32),
        command=np.asarray(rows["command"], np.float32),
        expert=np.asarray(rows["expert"], bool),
    )
    os.replace(tmp, path.with_suffix(".npz"))
    summary = rec.summary()
    out = {
        "identity": ident,
        "summary": {k: summary[k] for k in ("frames", "distance_m", "interventions", "wall_s")},
        "intervention_positions": [iv["position"] for iv in rec.interventions],
        "expert_fraction": float(np.mean(rows["expert"])),
    }
    tmp = path.with_name(path.name + ".part")
    tmp.write_text(json.dumps(out))
    os.replace(tmp, path)
    return out


def _tasks(cfg: DaggerConfig, folder: Path, kind: str, worlds: list[tuple[str, int]],
           beta: float, policy_dir: Path | None, duration_s: float, progress: bool):  # fmt: skip
    """The flights of one phase not yet flown with the same identity, and the finished ones."""
    pid = policy_id(policy_dir) if policy_dir is not None else None
    todo, done = [], []
    for density, seed in worlds:
        name = f"{density}_s{seed}"
        path = folder / f"{name}.json"
        ident = _identity(cfg, kind, density, seed, beta, pid, duration_s)
        old = read_flight(path)
        if old is not None and old.get("identity") == ident and path.with_suffix(".npz").is_file():
            done.append(old)
            continue
        todo.append(
            {
                "config": cfg.to_json(),
                "identity": ident,
                "duration_s": duration_s,
                "policy_dir": str(policy_dir) if policy_dir is not None else "",
                "path": str(path),
                "name": f"{kind} {name}",
                "progress": progress,
            }
        )
    return todo, done


def _fly(pool, tasks: list[dict], desc: str, progress: bool) -> list[dict]:
    if pool is None:
        return [_flight_task(t) for t in tasks]
    it = pool.imap_unordered(_flight_task, [dict(t, progress=False) for t in tasks])
    return list(tqdm.tqdm(it, total=len(tasks), desc=desc, disable=not progress))


def _load_data(folder: Path) -> dict[str, np.ndarray]:
    """The frames of every flight in ``folder`` (name order), concatenated."""
    parts = []
    for f in sorted(folder.glob("*.npz")):
        if f.name.endswith(".part.npz"):
            continue
        with np.load(f) as z:
            parts.append({k: z[k] for k in ("features", "label", "command", "expert")})
    if not parts:
        raise ValueError(f"dagger: no flight data in {folder}")
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def _phase_summary(records: list[dict], site_radius_m: float) -> dict:
    dist = float(sum(r["summary"]["distance_m"] for r in records))
    n = int(sum(r["summary"]["interventions"] for r in records))
    sites = int(sum(failure_sites(r["intervention_positions"], site_radius_m) for r in records))
    return {
        "flights": len(records),
        "distance_m": round(dist, 2),
        "interventions": n,
        "failure_sites": sites,
        "m_per_intervention": round(dist / n, 2) if n else None,
        "expert_fraction": round(float(np.mean([r["expert_fraction"] for r in records])), 4),
    }


def _validation_worlds(cfg: DaggerConfig) -> list[tuple[str, int]]:
    return [
        (d, fly.VALIDATION_SEED + s)
        for s in range(cfg.validation_seeds)
        for d in cfg.validation_densities
    ]


def run(cfg: DaggerConfig, workdir: str | os.PathLike, *, progress: bool = True) -> dict[str, Any]:
    """Runs (or resumes) every round of ``cfg`` in ``workdir`` (module docstring); writes and
    returns ``dagger.json``'s content: ``rounds`` (per round: beta, the training flights'
    totals, training frames so far, the chosen lambda and the validation errors, the
    validation flights' totals), ``expert`` (the expert's validation flights), ``final`` (the
    chosen round and its policy folder)."""
    t0 = time.perf_counter()
    root = Path(workdir)
    root.mkdir(parents=True, exist_ok=True)
    (root / "config.json").write_text(cfg.to_json())
    vloop = cfg.validation_duration_s
    radius = fly.FlyConfig().site_radius_m
    pool = parallel.spawn_pool(cfg.workers) if cfg.workers > 1 else None
    try:
        # The expert's validation flights: its own action-space quality, and round 0's
        # validation labels.
        todo, done = _tasks(cfg, root / "validation_expert", "validation", _validation_worlds(cfg),
                            1.0, None, vloop, progress)  # fmt: skip
        expert = done + _fly(pool, todo, "expert validation flights", progress)
        val_dirs = [root / "validation_expert"]
        rows, policy_dir = [], None
        for r, beta in enumerate(cfg.betas):
            rdir = root / f"round_{r}"
            worlds = [
                (cfg.densities[k % len(cfg.densities)], DAGGER_SEED + r * cfg.flights + k)
                for k in range(cfg.flights)
            ]
            todo, done = _tasks(cfg, rdir / "train", "train", worlds, beta, policy_dir,
                                cfg.loop.duration_s, progress)  # fmt: skip
            train = done + _fly(pool, todo, f"round {r} training flights", progress)
            data = [_load_data(root / f"round_{q}" / "train") for q in range(r + 1)]
            X = np.concatenate([d["features"] for d in data])
            y = np.concatenate([d["label"] for d in data])
            vdata = [_load_data(v) for v in val_dirs]
            Xv = np.concatenate([d["features"] for d in vdata])
            yv = np.concatenate([d["label"] for d in vdata])
            lam, errors = R.choose_lambda(X, y, Xv, yv, cfg.lambdas)
            model = R.fit_ridge(X, y, lam)
            train_mse = float(np.mean((np.asarray(R.predict(model, X)) - y) ** 2))
            policy_dir = rdir / "policy"
            data_sha = hashlib.sha1(np.ascontiguousarray(X).tobytes() + y.tobytes()).hexdigest()
            save_policy(policy_dir, model, cfg.features, max_lateral=cfg.max_lateral, round=r,
                        lam=lam, training_frames=int(len(y)), data_sha1=data_sha)  # fmt: skip
            todo, done = _tasks(cfg, rdir / "validation", "validation", _validation_worlds(cfg),
                                0.0, policy_dir, vloop, progress)  # fmt: skip
            val = done + _fly(pool, todo, f"round {r} validation flights", progress)
            val_dirs.append(rdir / "validation")
            rows.append(
                {
                    "round": r,
                    "beta": beta,
                    "training_flights": _phase_summary(train, radius),
                    "training_frames": int(len(y)),
                    "lambda": lam,
                    "validation_mse": [round(float(e), 5) for e in errors],
                    "training_mse": round(train_mse, 5),
                    "label_var_validation": round(float(np.var(yv)), 5),
                    "validation": _phase_summary(val, radius),
                    "policy": str(policy_dir),
                }
            )
    finally:
        if pool is not None:
            pool.close()
            pool.join()

    def rank(row):
        v = row["validation"]
        mpi = v["m_per_intervention"]
        return (float("inf") if mpi is None else mpi, v["distance_m"], row["round"])

    best = max(rows, key=rank)
    summary = {
        "config": cfg.to_dict(),
        "expert": _phase_summary(expert, radius),
        "rounds": rows,
        "final": {"round": best["round"], "policy": best["policy"]},
        "seconds": round(time.perf_counter() - t0, 1),
    }
    (root / "dagger.json").write_text(json.dumps(summary, indent=1, allow_nan=False))
    return summary


def table(summary: dict) -> str:
    """The per-round table (Markdown)."""
    lines = [
        "| round | beta | training frames | lambda | validation MSE (m/s)^2 | validation m | "
        "interventions | sites | m / intervention |",
        "|---|--:|--:|--:|--:|--:|--:|--:|--:|",
    ]
    e = summary["expert"]
    lines.append(
        f"| expert | 1 | - | - | - | {e['distance_m']:.1f} | {e['interventions']} | "
        f"{e['failure_sites']} | {e['m_per_intervention'] or 'inf'} |"
    )
    for row in summary["rounds"]:
        v = row["validation"]
        lam = row["lambda"]
        mse = min(row["validation_mse"])
        lines.append(
            f"| {row['round']} | {row['beta']:g} | {row['training_frames']} | {lam:g} | "
            f"{mse:.4f} | {v['distance_m']:.1f} | {v['interventions']} | {v['failure_sites']} | "
            f"{v['m_per_intervention'] or 'inf'} |"
        )
    f = summary["final"]
    lines.append(f"\nfinal: round {f['round']} ({f['policy']})")
    return "\n".join(lines)
