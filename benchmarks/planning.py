"""Time to label the 78-trajectory library against depth maps, on the current device.

    python benchmarks/planning.py

Prints a table: one 320x240 depth map (labels only, and labels + costs + best), and a batch
of 64 (vmapped), for the default 8x8 obstacle blocks and for 4x4; median of 20 runs after a
warm-up (jit compile excluded).
"""

from __future__ import annotations

import os
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from introspect_jax.planning import (
    CollisionConfig,
    evaluate_depth,
    label_depth,
    label_depth_batch,
    load_library,
)


def _median_ms(fn, iters=20):
    jax.block_until_ready(fn())
    ts = []
    for _ in range(iters):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        ts.append(time.perf_counter() - t)
    return statistics.median(ts) * 1e3


def main() -> None:
    lib = load_library()
    w, h = 320, 240
    f = 0.5 * w / np.tan(np.deg2rad(33.0))
    K = jnp.asarray([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]], jnp.float32)
    rng = np.random.default_rng(0)
    depth = jnp.asarray(rng.uniform(1.0, 12.0, (h, w)), jnp.float32)
    depths = jnp.asarray(rng.uniform(1.0, 12.0, (64, h, w)), jnp.float32)
    goal = jnp.asarray([0.0, 0.0, 1.0])
    dev = jax.devices()[0]
    print(
        f"# device: {dev.platform} {dev.device_kind}, {os.cpu_count()} CPUs; jax {jax.__version__}"
    )
    print(
        f"# library: {lib.paths.shape[0]} trajectories x {lib.paths.shape[1]} samples; "
        f"depth {w}x{h}"
    )
    print()
    print(
        "| obstacle block | labels, 1 map (ms) | labels + costs + best, 1 map (ms) "
        "| labels, batch 64 (ms) | per map in batch (ms) |"
    )
    print("|---:|---:|---:|---:|---:|")
    for block in (8, 4):
        cfg = CollisionConfig(block=block)
        one = _median_ms(lambda cfg=cfg: label_depth(depth, K, lib.paths, cfg=cfg))
        full = _median_ms(
            lambda cfg=cfg: evaluate_depth(depth, K, lib.paths, goal, lib.smooth, cfg=cfg)["best"]
        )
        bat = _median_ms(lambda cfg=cfg: label_depth_batch(depths, K, lib.paths, cfg=cfg), iters=5)
        print(f"| {block}x{block} | {one:.2f} | {full:.2f} | {bat:.1f} | {bat / 64:.2f} |")


if __name__ == "__main__":
    main()
