"""Forest renderer benchmark: frames/s of RGB + depth (+ stereo, + camera effects + SGBM).

Rows, at 320x240 and 640x480 on the current JAX device:
  * mono: one view per frame (radiance, depth, surface), batch 1 and batch 8 (one vmapped call);
  * stereo: the left + right views of a frame in one call (batch 2 views, and 8 frames = 16);
  * both again with ``view_renderer(..., library_fusions=False)`` (XLA:CPU's YNNPACK fusions
    off: its own emitters for every op; last bits differ, see ``view_renderer``), the program
    that meets issue 20's 30 frames/s at 320x240, batch 1, on this project's CPU;
  * camera: camera effects (vignetting, auto-exposure gain, motion blur, noise) on a batch of 8;
  * SGBM: OpenCV StereoSGBM on one pair (host, the stereo ground truth);
  * simulate: the whole pipeline per stereo frame (``iter_simulation``: render both views,
    effects, SGBM), as the dataset writer runs it.

Times are wall clock, median of ``--repeats`` runs after a warm-up call (compilation reported
separately), views of a real summer flight (the same forest and poses for every row). "CPU
ms/frame" is the process CPU time (all threads): on a machine shared with other jobs it shows the
work independent of the load; with C idle cores, frames/s is at most about C * 1000 / CPU ms.

  python benchmarks/render.py
  python benchmarks/render.py --sizes 320x240 --repeats 5
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from introspect_jax.data.stereo import sgbm_depth
from introspect_jax.world.effects import EffectsConfig, batched_camera
from introspect_jax.world.render import RenderConfig, make_scene, stereo_poses, view_renderer
from introspect_jax.world.simulate import iter_simulation, plan_sequence

_CPU: list[float] = []  # CPU seconds (all threads) of the last _time call's median run


def _time(fn, repeats: int) -> tuple[float, float]:
    """(first call incl. compilation, median of the following calls), seconds; the median CPU
    time (process, all threads) goes to ``_CPU`` (a load-independent measure of the work)."""
    t = time.perf_counter()
    jax.block_until_ready(fn())
    first = time.perf_counter() - t
    ts, cs = [], []
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        jax.block_until_ready(fn())
        ts.append(time.perf_counter() - t)
        cs.append(time.process_time() - c)
    _CPU[:] = [float(np.median(cs))]
    return first, float(np.median(ts))


def run(size: tuple[int, int], repeats: int, frames: int = 16) -> list[tuple]:
    w, h = size
    plan = plan_sequence(seed=0, num_frames=frames, image_size=size, forest="summer")
    rcfg = RenderConfig()
    scene = make_scene(plan.forest, plan.forest_cfg, rcfg)
    K = jnp.asarray(plan.K, jnp.float32)
    T = plan.flight.T_w_c
    fn = view_renderer(h, w, rcfg)
    rows = []
    for lib in (True, False):
        f = view_renderer(h, w, rcfg, library_fusions=lib)
        tag = "" if lib else ", library fusions off"
        for what, stereo in (("mono RGB+depth", False), ("stereo pair", True)):
            for batch in (1, 8):
                P = T[:batch]
                if stereo:  # left and right views in one call
                    P = np.concatenate([P, stereo_poses(P, 0.12)])
                P = jnp.asarray(P, jnp.float32)
                first, t = _time(lambda P=P, f=f: f(scene, P, K), repeats)
                rows.append(
                    (
                        f"{w}x{h}",
                        what + tag,
                        batch,
                        batch / t,
                        1e3 * t / batch,
                        1e3 * _CPU[0] / batch,
                        first,
                    )
                )
    out = fn(scene, jnp.asarray(T[:8], jnp.float32), K)
    cam = batched_camera(EffectsConfig())
    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.key(0), i))(jnp.arange(8))
    args = (
        out["radiance"],
        out["depth"],
        K,
        jnp.ones(8),
        jnp.asarray(plan.flight.omega_c[:8], jnp.float32),
        jnp.asarray(plan.flight.vel_c[:8], jnp.float32),
        keys,
        jnp.int32(5),
    )
    first, t = _time(lambda: cam(*args), repeats)
    rows.append(
        (
            f"{w}x{h}",
            "camera effects (5 blur samples)",
            8,
            8 / t,
            1e3 * t / 8,
            1e3 * _CPU[0] / 8,
            first,
        )
    )
    img = np.asarray(jnp.round(jnp.clip(out["radiance"][0], 0, 1) ** (1 / 2.2) * 255)).astype(
        np.uint8
    )
    img_r = np.roll(img, -4, axis=1)
    first, t = _time(lambda: sgbm_depth(img, img_r, float(plan.K[0, 0]), 0.12), repeats)
    rows.append(
        (f"{w}x{h}", "OpenCV SGBM (3-way), one pair", 1, 1 / t, 1e3 * t, 1e3 * _CPU[0], first)
    )
    for label in ("incl. compile", "warm"):
        t0, c0 = time.perf_counter(), time.process_time()
        n = sum(len(c["index"]) for c in iter_simulation(plan, batch=8))
        t, c = time.perf_counter() - t0, time.process_time() - c0
        rows.append(
            (
                f"{w}x{h}",
                f"simulate (stereo+effects+SGBM), {label}",
                8,
                n / t,
                1e3 * t / n,
                1e3 * c / n,
                float("nan"),
            )
        )
    return rows


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--sizes", default="320x240,640x480")
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args(argv)
    sizes = [tuple(int(v) for v in s.split("x")) for s in args.sizes.split(",")]
    print(
        f"device: {jax.devices()[0].device_kind} ({jax.default_backend()}), "
        f"{len(jax.devices())} device(s)"
    )
    rows = []
    for size in sizes:
        rows += run(size, args.repeats)
    print(
        f"| {'size':8} | {'what':48} | batch | frames/s | ms/frame | CPU ms/frame | first call s |"
    )
    print(f"|{'-' * 10}|{'-' * 50}|------:|---------:|---------:|-------------:|-------------:|")
    for size, what, b, fps, ms, cpu, first in rows:
        fs = "" if np.isnan(first) else f"{first:.1f}"
        print(
            f"| {size:8} | {what:48} | {b:5d} | {fps:8.1f} | {ms:8.1f} | {cpu:12.1f} | {fs:>12} |"
        )
    print("\ntarget (issue 20): >= 30 frames/s at 320x240, batch 1 (mono RGB+depth)")


if __name__ == "__main__":
    main()
