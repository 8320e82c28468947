"""Closed-loop flight: the per-frame cost of each stage of the loop, per condition, and
flight-seconds per wall-second one flight at a time and B flights in lockstep.

    python benchmarks/flight.py                       # 160x120, the demo introspector if trained
    python benchmarks/flight.py --size 320x240 --frames 100 --run checkpoints/introspection/paper
    python benchmarks/flight.py --batch 4

For each condition ("exact", "vo", "vo" with passive scores, "vo+introspection") it flies a
short warm-up flight (compilation), then ``--frames`` frames in a high-density forest, and
prints the wall-clock milliseconds per frame of each stage (``FlightRecord.stage_seconds``):
render (the frame at the vehicle's pose with the camera effects; the right view and SGBM when
the VO starts), perception (the VO step or the exact depth), introspection
(``Introspector.update``: TV-L1 flow + network + regressors), planning (the 78-path planner or
the maneuver choice, and the control step) and the pilot (time-to-contact test and the record).
Without a trained run it uses an untrained network of the demo introspection preset (the cost
does not depend on the weights). Multiply by the frames of ``fly.py``'s preset for its budget.
"exact, current map only" is the planner without its memory (``memory.enabled=False``). The
"batch B" rows fly B flights (seeds 0 .. B-1) in lockstep
(:func:`~introspect_jax.sim.flight.fly_flights`: one vmapped flight step for all, the rest
per flight); their per-stage figures are per flight-frame, and "flight-s / wall-s" is simulated
seconds of all the flights per second of wall-clock time.
"""

from __future__ import annotations

import argparse
import os
import time

import jax

from introspect_jax.planning.memory import MemoryConfig
from introspect_jax.runs.fly import untrained_introspector
from introspect_jax.sim import ClosedLoopConfig, fly_flights, make_world


def main(argv=None) -> list[tuple[str, dict]]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--run", default=os.path.join("checkpoints", "introspection", "demo"))
    p.add_argument("--size", default="160x120", help="WIDTHxHEIGHT")
    p.add_argument("--frames", type=int, default=60)
    p.add_argument("--density", default="high_density")
    p.add_argument("--batch", type=int, default=4, help="flights in lockstep (the batch rows)")
    args = p.parse_args(argv)
    try:
        w, h = (int(x) for x in args.size.lower().split("x"))
    except ValueError:
        p.error(f"--size: expected WIDTHxHEIGHT, got {args.size!r}")
    from introspect_jax.introspection.online import Introspector, has_introspector

    if has_introspector(args.run):
        intro, which = Introspector.load(args.run, system="vo"), args.run
    else:
        intro, which = untrained_introspector(0, "demo"), "untrained demo-preset network"
    cfg = ClosedLoopConfig(image_size=(w, h), duration_s=args.frames / 20.0)
    nomem = cfg.replace(memory=MemoryConfig(enabled=False), maneuver_choice="map")
    runs = [
        ("exact", "exact", None, cfg, 1),
        ("exact, current map only", "exact", None, nomem, 1),
        ("vo", "vo", None, cfg, 1),
        ("vo + passive scores", "vo", intro, cfg, 1),
        ("vo+introspection", "vo+introspection", intro, cfg, 1),
        (f"exact, batch {args.batch}", "exact", None, cfg, args.batch),
        (f"vo, batch {args.batch}", "vo", None, cfg, args.batch),
    ]
    rows = []
    for name, cond, it, c, b in runs:
        worlds = [make_world(args.density, s, c) for s in range(b)]
        its = [it] * b if it is None else [it]
        fly_flights(worlds, c, cond, introspectors=its, num_frames=8)  # compile
        t = time.perf_counter()
        recs = fly_flights(worlds, c, cond, introspectors=its, num_frames=args.frames)
        wall = time.perf_counter() - t
        n = sum(r.frames for r in recs)
        ms = {k: 1e3 * sum(r.stage_seconds[k] for r in recs) / n for k in recs[0].stage_seconds}
        ms["total"] = 1e3 * wall / n
        ms["flight_s"] = n / c.fps / wall
        rows.append((name, ms))
    print(
        f"\n{args.density}, {w}x{h}, {args.frames} frames after a warm-up; introspector: "
        f"{which}; {jax.devices()[0].device_kind}, {os.cpu_count()} CPUs, load "
        f"{os.getloadavg()[0]:.1f}"
    )
    keys = ["render", "perception", "introspection", "planning", "pilot", "total"]
    print("| condition | " + " | ".join(keys) + " | frames/s | flight-s / wall-s |")
    print("|---|" + "--:|" * (len(keys) + 2))
    for name, ms in rows:
        cells = " | ".join(f"{ms[k]:.1f}" for k in keys)
        print(f"| {name} | {cells} | {1e3 / ms['total']:.1f} | {ms['flight_s']:.2f} |")
    return rows


if __name__ == "__main__":
    main()
