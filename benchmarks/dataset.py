"""Introspection dataset generation: labelled frames per second of the whole chain, per stage.

The chain the introspection run applies to every sequence, at the demo size (160x120, 100-frame
flights as the demo's): simulate (render both views, camera effects, SGBM stereo ground truth), the three
perception systems (direct VO; depth CNN and patch regression, fitted once on a separate
flight, their fit reported apart), the targets (the planner's labels from each system's map,
from the ground truth and from exact depth) and the TV-L1 flow of the introspection network's
input. Each stage runs sequence by sequence and one stage after the other, as the run does
(a second thread for the flow, overlapping the targets, measured no faster in the demo run:
the VO already keeps both cores busy); the first sequence compiles every jitted function and is reported apart, the figures are the
median over the following ``--sequences`` (the forest types in turn). Nothing is batched
across sequences: vmapping the VO step over 2-8 sequences measured no faster per sequence on
this 2-core CPU (XLA already uses both cores). The issue's aim is 50 labelled frames/s.

  python benchmarks/dataset.py                 # 4 timed sequences after one warm-up
  python benchmarks/dataset.py --sequences 8
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import tempfile
import time

import numpy as np

from introspect_jax.data.flow_store import extract_flow_store
from introspect_jax.introspection import dataset as D
from introspect_jax.perception.registry import make_perception
from introspect_jax.planning.library import trajectory_library
from introspect_jax.world import simulate_sequence

PRESETS = ("summer", "winter", "high_density", "low_density")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sequences", type=int, default=4, help="timed sequences (after a warm-up)")
    ap.add_argument("--frames", type=int, default=100)
    args = ap.parse_args()
    size = (160, 120)
    cfg = D.IntrospectionDataConfig()
    paths, _ = trajectory_library(cfg.library)
    t0 = time.perf_counter()
    fit_seq = simulate_sequence(seed=7000, num_frames=args.frames, image_size=size, forest="summer")
    systems = {"vo": make_perception("vo", config=cfg.vo)}
    fit_s = {}
    for name in ("depth_cnn", "patch_regression"):
        est = make_perception(name, config=getattr(cfg, name))
        t = time.perf_counter()
        est.fit([fit_seq], progress=False)
        fit_s[name] = time.perf_counter() - t
        systems[name] = est
    print(f"setup (one flight, two fits incl. compilation): {time.perf_counter() - t0:.1f} s")
    stages = ["simulate", *systems, "targets", "flow"]
    times: dict[str, list[float]] = {k: [] for k in stages}
    ex = dataclasses.replace(cfg.extract, size=tuple(cfg.flow_size), workers=0)
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(args.sequences + 1):
            t = time.perf_counter()
            seq = simulate_sequence(
                seed=7001 + k,
                num_frames=args.frames,
                image_size=size,
                forest=PRESETS[k % 4],
                name=f"bench_{k}",
            )
            row = {"simulate": time.perf_counter() - t}
            outs = {}
            for name, est in systems.items():
                t = time.perf_counter()
                outs[name] = est.run(seq, progress=False)
                row[name] = time.perf_counter() - t
            t = time.perf_counter()
            truth = D.ground_truth_depth(seq, cfg.ground_truth)
            K = np.asarray(seq.K)
            known = dict(  # as build_targets: the ground truth's labels once per sequence
                labels_truth=D.depth_labels(truth, K, paths, cfg),
                labels_exact=D.depth_labels(D.exact_depth_or_none(seq), K, paths, cfg),
            )
            for out in outs.values():
                D.sequence_targets(out, truth, K, paths, cfg, **known)
            row["targets"] = time.perf_counter() - t
            t = time.perf_counter()
            extract_flow_store([seq], os.path.join(tmp, "store"), ex, progress=False)
            row["flow"] = time.perf_counter() - t
            if k == 0:
                warm = sum(row.values())
                print(f"warm-up sequence (compilation): {warm:.1f} s")
                continue
            for s, v in row.items():
                times[s].append(v)
    n = args.frames
    print(f"\n{args.sequences} sequences x {n} frames at {size[0]}x{size[1]}, one after another")
    print("| stage | ms / frame | frames / s |")
    print("|---|---:|---:|")
    total = 0.0
    for s in stages:
        ms = 1e3 * float(np.median(times[s])) / n
        total += ms
        print(f"| {s} | {ms:.1f} | {1e3 / ms:.0f} |")
    print(f"| **whole chain** | **{total:.1f}** | **{1e3 / total:.1f}** (aim: 50) |")
    print(
        f"fits on one {n}-frame flight (incl. compilation): "
        + ", ".join(f"{k} {v:.1f} s" for k, v in fit_s.items())
    )


if __name__ == "__main__":
    main()
