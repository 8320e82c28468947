"""Closed-loop flight: the per-frame cost of each stage of the loop, per condition.

    python benchmarks/flight.py                       # 160x120, the demo introspector if trained
    python benchmarks/flight.py --size 320x240 --frames 100 --run checkpoints/introspection/paper

For each condition ("exact", "vo", "vo" with passive scores, "vo+introspection") it flies a
short warm-up flight (compilation), then ``--frames`` frames in a high-density forest, and
prints the wall-clock milliseconds per frame of each stage (``FlightRecord.stage_seconds``):
render (the frame at the vehicle's pose with the camera effects; the right view and SGBM when
the VO starts), perception (the VO step or the exact depth), introspection
(``Introspector.update``: TV-L1 flow + network + regressors), planning (the 78-path planner or
the maneuver choice, and the control step) and the pilot (time-to-contact test and the record).
Without a trained run it uses an untrained network of the demo introspection preset (the cost
does not depend on the weights). Multiply by the frames of ``fly.py``'s preset for its budget.
"""

from __future__ import annotations

import argparse
import os
import time

import jax

from introspect_jax.runs.fly import untrained_introspector
from introspect_jax.sim import ClosedLoopConfig, fly_closed_loop, make_world


def main(argv=None) -> list[tuple[str, dict]]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--run", default=os.path.join("checkpoints", "introspection", "demo"))
    p.add_argument("--size", default="160x120", help="WIDTHxHEIGHT")
    p.add_argument("--frames", type=int, default=60)
    p.add_argument("--density", default="high_density")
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
    world = make_world(args.density, 0, cfg)
    runs = [
        ("exact", "exact", None),
        ("vo", "vo", None),
        ("vo + passive scores", "vo", intro),
        ("vo+introspection", "vo+introspection", intro),
    ]
    rows = []
    for name, cond, it in runs:
        fly_closed_loop(world, cfg, cond, introspector=it, num_frames=8)  # compile
        t = time.perf_counter()
        rec = fly_closed_loop(world, cfg, cond, introspector=it, num_frames=args.frames)
        wall = time.perf_counter() - t
        ms = {k: 1e3 * v / rec.frames for k, v in rec.stage_seconds.items()}
        ms["total"] = 1e3 * wall / rec.frames
        rows.append((name, ms))
    print(
        f"\n{args.density}, {w}x{h}, {args.frames} frames after a warm-up; introspector: "
        f"{which}; {jax.devices()[0].device_kind}, {os.cpu_count()} CPUs, load "
        f"{os.getloadavg()[0]:.1f}"
    )
    keys = ["render", "perception", "introspection", "planning", "pilot", "total"]
    print("| condition | " + " | ".join(keys) + " | frames/s |")
    print("|---|" + "--:|" * (len(keys) + 1))
    for name, ms in rows:
        cells = " | ".join(f"{ms[k]:.1f}" for k in keys)
        print(f"| {name} | {cells} | {1e3 / ms['total']:.1f} |")
    return rows


if __name__ == "__main__":
    main()
