"""On-policy introspection: rounds of flying, adding the flown frames, retraining (issue 18).

The planned dataset flights avoid the trees by their true geometry, so the introspection model
never sees an approach to an obstacle or the vehicle's own braking and sideways maneuvers; and a
model trained on passive flights meets, once its alerts act, frames it was not trained on. Here
the data comes from the closed loop itself (:mod:`introspect_jax.sim.collect`: the real pipeline,
the safety pilot resetting near-crashes, stereo depth recorded beside every frame for the labels),
DAgger-like:

* **round 0**: the plain VO flies ``collect.flights`` training forests (no introspection); their
  segments join the planned dataset's training sequences and the model is trained;
* **round r >= 1**: the vehicle flies new training forests *with* introspection and maneuvers
  (round r - 1's model and threshold: its alerts start the maneuvers, so braking and the
  maneuvers' motion are in the frames), those segments are added, and the model is retrained
  from scratch on everything so far (the same recipe every round).

Every round's model is trained for the VO only (``introspection.data.systems``: the system
flown; the VO's targets need no fitted estimator, so adding sequences costs only their own
targets and flow), validated on the planned dataset's validation sequences (C, calibration) and
measured on its test sequences (figures only). Its **flight threshold** is chosen on validation
forests, by a rule fixed in advance: the ``1 - alert_rate`` quantile of the model's score over
the frames of the plain VO's flights through the validation forests (recorded once,
``validation_frames/``: they do not depend on the model), so that the plain VO's flights there
would alert ``alert_rate`` of the time. (The quantile over the planned validation sequences,
the first version, put the threshold where the flights almost never alerted: the planned
sequences carry the failure modes at declared shares, the calm flights score lower.) The round
is then flown on the **validation flights** (:data:`~introspect_jax.runs.fly.VALIDATION_SEED`
on: forests disjoint from every training and test forest), beside the plain VO's validation
flights (flown once).

Seeds: round r's collection flights use seeds ``COLLECT_SEED + r * flights`` on (2000 ..), the
validation flights 1000 .., the test flights 0 ..; the planned dataset's forests are drawn from
another seed sequence (:mod:`introspect_jax.runs.fly`).

``run(cfg, workdir)`` writes, and resumes from (each stage is kept when finished):

* ``round_<r>/flights/``: the collection flights' sequences (our format) and ``collect.json``;
* ``round_<r>/introspection/``: the round's introspection run (``metrics.json``, the online
  model);
* ``round_<r>/validation/``: its validation flights (``flights.json``); ``validation_vo/``: the
  plain VO's; ``validation_frames/``: the plain VO's validation flights recorded (the
  threshold's frames);
* ``cache/``: the VO targets and flows of every sequence (shared by the rounds);
* ``onpolicy.json``: the config, and per round the threshold, the collection (flights, frames
  added, interventions, alert rates in cruise and in maneuvers), the training frames, the test
  figure of the VO's task error, and the validation flights' distance, interventions, distance
  per intervention with its intervals and alert rates; ``table()`` prints it.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from introspect_jax.artifacts import ensure_writable_dir
from introspect_jax.configs import Config, check_preset
from introspect_jax.data.formats import open_sequence
from introspect_jax.introspection.config import IntrospectionConfig
from introspect_jax.introspection.dataset import IntrospectionDataConfig
from introspect_jax.introspection.online import Introspector
from introspect_jax.runs import fly, forest, introspection
from introspect_jax.sim.collect import COLLECT_SEED, CollectConfig, collect
from introspect_jax.sim.flight import ClosedLoopConfig

EXTRA_PRESETS = ()
SUMMARY_FILE = "onpolicy.json"


@dataclasses.dataclass(frozen=True)
class OnPolicyConfig(Config):
    """The rounds (module docstring)."""

    RANGES: ClassVar[dict[str, str]] = {
        "rounds": ">= 0",
        "alert_rate": "(0, 1)",
        "workers": ">= 1",
    }

    # The introspection recipe trained every round (its forest: the planned dataset whose
    # training sequences every round starts from, and whose validation and test sequences it
    # keeps); trained for the VO only.
    introspection: IntrospectionConfig = IntrospectionConfig(
        data=IntrospectionDataConfig(systems=("vo",))
    )
    # One round's collection flights (their loop, forests, number and length); the condition is
    # set per round ("vo" in round 0, "vo+introspection" after), the seeds per round.
    collect: CollectConfig = CollectConfig()
    # On-policy rounds after round 0 (the paper-like plain-VO collection).
    rounds: int = 2
    # The flight threshold of each round's model: the 1 - alert_rate quantile of its score over
    # the frames of the plain VO's validation flights.
    alert_rate: float = 0.1
    # The validation flights flown per round (its conditions are set: the round's model acting,
    # and the plain VO once); its loop should be the collection's.
    validation: fly.FlyConfig = fly.FlyConfig()
    # Processes flying the collection flights.
    workers: int = 2

    def __post_init__(self):
        if self.introspection.data.systems != ("vo",):
            raise ValueError(
                "OnPolicyConfig.introspection.data.systems must be ('vo',): the system flown "
                f"(got {self.introspection.data.systems})"
            )
        if self.introspection.seeds:
            raise ValueError("OnPolicyConfig.introspection.seeds: one training seed per round")


Config = OnPolicyConfig


def preset(name: str) -> OnPolicyConfig:
    """``smoke`` (a test's seconds: the smoke recipes, one 1.5 s flight per round, one round),
    ``demo`` (the demo recipe for the VO on the demo forest, 6 x 20 s collection flights per
    round, 2 on-policy rounds, the 4 x 40 s dense-forest validation flights; about an hour on a
    2-core CPU), ``paper`` (the paper's recipe, 40 x 60 s flights per round at 320x240, 3
    rounds)."""
    check_preset(name, EXTRA_PRESETS)
    # The hinge regressor is fitted on the training frames' fc8 (C still chosen on validation):
    # on round 2 of the demo its validation gain was +0.07 against -0.31 for the out-of-fold
    # fit on the 400 validation frames (docs/flight.md, the rounds); smoke keeps the recipe's.
    vo_only = lambda c: c.replace(data=c.data.replace(systems=("vo",)))  # noqa: E731
    train_fit = lambda c: vo_only(c).replace(regressor_fit="train")  # noqa: E731
    val = fly.preset("validation").replace(
        densities=("high_density",), passive_scores=False, workers=2
    )
    if name == "smoke":
        loop = fly.preset("smoke").loop
        return OnPolicyConfig(
            introspection=vo_only(introspection.preset("smoke")),
            collect=CollectConfig(loop=loop, flights=1, presets=("high_density",), min_frames=10),
            rounds=1,
            validation=fly.preset("smoke").replace(
                base_seed=fly.VALIDATION_SEED, passive_scores=False
            ),
            alert_rate=0.5,
            workers=1,
        )
    if name == "demo":
        loop = ClosedLoopConfig(duration_s=20.0)
        return OnPolicyConfig(
            introspection=train_fit(introspection.preset("demo")),
            collect=CollectConfig(loop=loop, flights=6),
            rounds=2,
            validation=val.replace(loop=val.loop.replace(duration_s=40.0)),
        )
    icfg = train_fit(introspection.preset("paper")).replace(networks="shared")
    loop = fly.preset("paper").loop.replace(duration_s=60.0)
    return OnPolicyConfig(
        introspection=icfg,
        collect=CollectConfig(loop=loop, flights=40),
        rounds=3,
        validation=val.replace(loop=loop, seeds=10, workers=max(1, (os.cpu_count() or 2) // 2)),
        workers=max(1, (os.cpu_count() or 2) // 2),
    )


def alert_threshold(scores: np.ndarray, rate: float) -> float:
    """The threshold above which ``rate`` of ``scores`` lie: their ``1 - rate`` quantile
    (finite scores; NumPy's linear interpolation)."""
    x = np.asarray(scores, np.float64)
    x = x[np.isfinite(x)]
    if x.size == 0:
        raise ValueError("alert_threshold: no finite score")
    return float(np.quantile(x, 1.0 - rate))


def validation_frames(cfg: OnPolicyConfig, folder: Path, *, progress: bool = True) -> list:
    """The plain VO's flights through the validation forests (``cfg.validation``'s densities,
    cycled, and as many flights as it has seeds per density, seeds from its ``base_seed``),
    recorded as sequences in ``folder`` (resumable); returns them."""
    v = cfg.validation
    c = CollectConfig(
        loop=v.loop,
        condition="vo",
        presets=v.densities,
        flights=v.seeds * len(v.densities),
        base_seed=v.base_seed,
        min_frames=2,
    )
    if progress:
        print(f"recording {c.flights} plain-VO validation flights", file=sys.stderr)
    info = collect(folder, c, workers=cfg.workers, split="val", progress=progress)
    return _read_collected(folder, info)


def _read_collected(folder: Path, info: dict) -> list:
    return [open_sequence(folder / e["name"]) for e in info["sequences"]]


def _collection_row(folder: Path, info: dict) -> dict[str, Any]:
    """What the round's collection flights did (from their ``*.flight.json``)."""
    recs = [json.loads(p.read_text()) for p in sorted(folder.glob("*.flight.json"))]
    s = [r["summary"] for r in recs]
    rate = lambda m: _rate(  # noqa: E731
        sum(x.get(f"alert_frames_{m}", 0) for x in s),
        sum(x.get(f"scored_frames_{m}", 0) for x in s),
    )
    return {
        "condition": info["config"]["condition"],
        "flights": len(recs),
        "frames_flown": int(sum(r["frames"] for r in recs)),
        "sequences_added": len(info["sequences"]),
        "frames_added": int(sum(e["frames"] for e in info["sequences"])),
        "distance_m": round(float(sum(x["distance_m"] for x in s)), 2),
        "interventions": int(sum(x["interventions"] for x in s)),
        "emergency_time_fraction": round(
            sum(x["emergency_fraction"] * x["frames"] for x in s)
            / max(1, sum(x["frames"] for x in s)),
            4,
        ),
        "alert_rate_cruise": rate("cruise"),
        "alert_rate_maneuver": rate("maneuver"),
    }


def _rate(a: int, b: int) -> float | None:
    return round(a / b, 4) if b else None


def _validation_row(summary: dict, condition: str) -> dict[str, Any]:
    keep = (
        "flights", "distance_m", "interventions", "failure_sites", "distance_per_intervention_m",
        "bootstrap_interval_m", "emergency_time_fraction", "alert_rate_cruise",
        "alert_rate_maneuver", "alerts_per_100m",
    )  # fmt: skip
    rows = [r for r in summary["conditions"] if r["condition"] == condition and r["flights"]]
    if not rows:
        return {}
    if len(rows) > 1:  # several densities: the totals (the table's per-density rows in the run)
        return {"per_density": {r["density"]: {k: r.get(k) for k in keep} for r in rows}}
    return {k: rows[0].get(k) for k in keep}


def run(
    cfg: OnPolicyConfig,
    workdir: str | os.PathLike,
    *,
    train_sequences=None,
    val_sequences=None,
    test_sequences=None,
    data_dir: str | os.PathLike | None = None,
    progress: bool = True,
) -> dict:
    """Runs (or resumes) every round of ``cfg`` in ``workdir``; returns ``onpolicy.json``'s
    content (module docstring).

    Args:
      train_sequences, val_sequences, test_sequences: the planned data (all three or none;
        None = the built-in forest ``cfg.introspection.forest`` in ``data_dir``, default
        :func:`introspect_jax.runs.forest.folder`): every round trains on its training
        sequences and the flown ones, and keeps its validation and test sequences.
    """
    t0 = time.perf_counter()
    given = [x is not None for x in (train_sequences, val_sequences, test_sequences)]
    if any(given) and not all(given):
        raise ValueError("give train_sequences, val_sequences and test_sequences, or none")
    root = ensure_writable_dir(workdir, "workdir")
    (root / "config.json").write_text(cfg.to_json())
    icfg = cfg.introspection
    if train_sequences is None:
        data_dir = forest.folder(icfg.forest) if data_dir is None else data_dir
        train_sequences, val_sequences, test_sequences = forest.builtin_sequences(
            icfg.forest, data_dir, progress=progress
        )
    train, val, test = list(train_sequences), list(val_sequences), list(test_sequences)
    vcfg = cfg.validation.replace(conditions=("vo",), passive_scores=False)
    if progress:
        print("validation flights of the plain VO", file=sys.stderr)
    vo_summary = fly.run(vcfg, root / "validation_vo", progress=progress)
    val_frames = validation_frames(cfg, root / "validation_frames", progress=progress)
    collected: list = []
    rows, prev_run, prev_threshold = [], None, None
    for r in range(cfg.rounds + 1):
        rdir = root / f"round_{r}"
        on_policy = r > 0
        c = cfg.collect.replace(
            condition="vo+introspection" if on_policy else "vo",
            base_seed=COLLECT_SEED + r * cfg.collect.flights,
            loop=cfg.collect.loop.replace(threshold=prev_threshold),
        )
        if progress:
            print(f"round {r}: {c.flights} collection flights ({c.condition})", file=sys.stderr)
        info = collect(
            rdir / "flights",
            c,
            introspection_run=str(prev_run) if on_policy else None,
            workers=cfg.workers,
            progress=progress,
        )
        collected += _read_collected(rdir / "flights", info)
        run_dir = rdir / "introspection"
        if progress:
            print(
                f"round {r}: training on {len(train)} planned + {len(collected)} flown sequences",
                file=sys.stderr,
            )
        metrics = introspection.run(
            icfg,
            run_dir,
            train_sequences=[*train, *collected],
            val_sequences=val,
            test_sequences=test,
            progress=progress,
            cache_dir=root / "cache",
        )
        intro = Introspector.load(run_dir, system="vo")
        val_scores = np.concatenate([intro.score_sequence(q) for q in val_frames])
        threshold = alert_threshold(val_scores, cfg.alert_rate)
        vr = cfg.validation.replace(
            conditions=("vo+introspection",),
            passive_scores=False,
            introspection_run=str(run_dir),
            loop=cfg.validation.loop.replace(threshold=threshold),
        )
        if progress:
            print(f"round {r}: validation flights, threshold {threshold:.3f}", file=sys.stderr)
        v_summary = fly.run(vr, rdir / "validation", progress=progress)
        task = metrics["systems"]["vo"]["task"]["scores"]
        rows.append(
            {
                "round": r,
                "threshold": round(threshold, 4),
                "collection": _collection_row(rdir / "flights", info),
                "train_frames": metrics["train_frames"],
                "train_sequences": metrics["sequences"]["train"],
                "test_task_gain": {
                    n: task[n]["full"] for n in ("introspection", "confidence") if n in task
                },
                "threshold_frames": int(val_scores.size),
                "validation": _validation_row(v_summary, "vo+introspection"),
            }
        )
        prev_run, prev_threshold = run_dir, threshold
    out = {
        "config": cfg.to_dict(),
        "validation_vo": _validation_row(vo_summary, "vo"),
        "rounds": rows,
        "final": {"introspection_run": str(prev_run), "threshold": prev_threshold},
        "seconds": round(time.perf_counter() - t0, 1),
    }
    (root / SUMMARY_FILE).write_text(json.dumps(introspection._jsonable(out), indent=1))
    return out


def table(summary: dict) -> str:
    """A markdown table of ``onpolicy.json``: one row per round, and the plain VO's."""
    head = (
        "| round | collection | frames added | collection interventions | collection alert "
        "rate cruise / maneuver | training frames | threshold | validation m | validation "
        "interventions | m / intervention [95 % Poisson] | bootstrap over seeds | time in "
        "maneuvers | validation alert rate cruise / maneuver | test EFR gain, VO task error: "
        "ours / confidence |\n|" + "---|" * 14 + "\n"
    )
    f2 = lambda x: "-" if x is None else f"{x:.2f}"  # noqa: E731
    f1 = lambda x: "inf" if x is None else f"{x:.1f}"  # noqa: E731

    def flights(v):
        if not v or "distance_m" not in v:
            return ["-"] * 6
        d, b = v["distance_per_intervention_m"], v["bootstrap_interval_m"]
        est = f">= {d['lo']:.1f}" if d["estimate"] is None else f"{d['estimate']:.1f}"
        return [
            f"{v['distance_m']:.1f}",
            str(v["interventions"]),
            f"{est} [{f1(d['lo'])}, {f1(d['hi'])}]",
            f"[{f1(b[0])}, {f1(b[1])}]",
            f"{100 * v['emergency_time_fraction']:.0f} %",
            f"{f2(v.get('alert_rate_cruise'))} / {f2(v.get('alert_rate_maneuver'))}",
        ]

    lines = [
        "| plain VO | - | - | - | - | - | - | " + " | ".join(flights(summary["validation_vo"]))
        + " | - |"
    ]  # fmt: skip
    for r in summary["rounds"]:
        c = r["collection"]
        g = r["test_task_gain"]
        gain = " / ".join(
            f2((g.get(n) or {}).get("value")) for n in ("introspection", "confidence")
        )
        lines.append(
            f"| {r['round']} | {c['flights']} x {c['condition']} | {c['frames_added']} | "
            f"{c['interventions']} | {f2(c['alert_rate_cruise'])} / "
            f"{f2(c['alert_rate_maneuver'])} | {r['train_frames']} | {r['threshold']:.3f} | "
            + " | ".join(flights(r["validation"]))
            + f" | {gain} |"
        )
    return head + "\n".join(lines)
