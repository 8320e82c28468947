"""Which one bounds flow pretraining: the data pipeline or the train step?

    python benchmarks/pretrain.py                 # demo config on the built-in data
    python benchmarks/pretrain.py --config paper  # paper-size stacks and network (CPU: slow)

Measures, for a config:

* **data**: clips/s of the loader alone (flow JPEGs -> random L-stack, crop, flip, uint8
  batches) with 0 (threads in the main process), 1 and 2 grain worker processes, reading a
  flow store of the config's frame size (the built-in one, or a synthetic store at 320x240 for
  the paper config);
* **train**: clips/s of the jitted multi-task train step alone, on batches already in memory,
  and its FLOPs per clip (XLA's cost analysis), from which the step time on an accelerator is
  predicted at a stated sustained FLOP rate.

The run is data-bound when the data rate (at the workers used) is below the train rate.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from introspect_jax.data import action_clips
from introspect_jax.flow import codec
from introspect_jax.models.alexnet import MultiHeadTemporal
from introspect_jax.runs.pretrain import (
    DEFAULT_DATA_ROOT,
    builtin_paths,
    load_splits,
    make_loss_fn,
    preset,
)
from introspect_jax.train.optim import make_optimizer
from introspect_jax.train.state import TrainState
from introspect_jax.train.steps import make_train_step

# Sustained rate assumed for the GPU prediction: ~35 % of an H100's dense TF32 peak (495 TFLOP/s),
# typical of convnets of AlexNet's size in XLA. Stated, not measured (no device lent).
ASSUMED_GPU_FLOPS = 0.35 * 495e12


def synthetic_store(root: Path, num_videos: int, num_flows: int, size=(320, 240)) -> list:
    """A flow store of random smooth flows (real JPEG decode cost at UCF-101's frame size)."""
    rng = np.random.default_rng(0)
    w, h = size
    videos = []
    for k in range(num_videos):
        folder = root / f"v{k:03d}"
        codec.begin_video(folder)
        for i in range(1, num_flows + 1):
            flow = rng.normal(0, 3, (h // 8, w // 8, 2)).astype(np.float32)
            flow = cv2.resize(flow, (w, h), interpolation=cv2.INTER_CUBIC)
            codec.write_flow_images(folder, i, flow)
        codec.mark_complete(folder, num_flows=num_flows, height=h, width=w, bound=20.0, fmt="jpg")
        videos.append(
            action_clips.ActionVideo(
                "ucf101", 0, folder.name, str(folder), 0, num_flows, h, w, 20.0, "jpg"
            )
        )
    return videos


def data_rate(videos, cfg, workers: int, steps: int) -> float:
    L, crop, bs = cfg.model.flow_length, cfg.model.image_size, cfg.loop.batch_size
    sampler = action_clips.ClipSampler([videos], [0] * bs, L, crop, seed=1)
    it = action_clips.train_batches(
        sampler, start_step=0, total_steps=steps + 2, workers=workers, prefetch=cfg.prefetch
    )
    next(it)  # workers started, first batch ready
    t0 = time.perf_counter()
    n = 0
    for _ in range(steps):
        n += len(next(it)["label"])
    dt = time.perf_counter() - t0
    it.close()
    return n / dt


def train_rate(cfg, steps: int) -> tuple[float, float]:
    heads = (("ucf101", 101), ("hmdb51", 51)) if cfg.model.heads[0][1] > 10 else cfg.model.heads
    model = MultiHeadTemporal(cfg.model.replace(heads=heads))
    L, crop, bs = cfg.model.flow_length, cfg.model.image_size, cfg.loop.batch_size
    x0 = jnp.zeros((1, crop, crop, 2 * L))
    opt = make_optimizer(cfg.optim)
    state = TrainState.create(model.init(jax.random.PRNGKey(0), x0)["params"], opt)
    step = make_train_step(make_loss_fn(model, cfg.bound), opt)
    rng = np.random.default_rng(0)
    batch = {
        "flow": rng.integers(0, 256, (bs, crop, crop, 2 * L), dtype=np.uint8),
        "label": np.zeros(bs, np.int32),
        "head": (np.arange(bs) % 2).astype(np.int32),
    }
    key = jax.random.PRNGKey(0)
    compiled = step.lower(state, batch, key).compile()
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, list | tuple) else cost
    flops = float(cost.get("flops", float("nan"))) if cost else float("nan")
    state, m = step(state, batch, key)
    jax.block_until_ready(m)
    t0 = time.perf_counter()
    for _ in range(steps):
        state, m = step(state, batch, key)
    jax.block_until_ready(m)
    dt = (time.perf_counter() - t0) / steps
    return bs / dt, flops / bs


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", default="demo", choices=("smoke", "demo", "paper"))
    p.add_argument("--data-root", default=DEFAULT_DATA_ROOT)
    p.add_argument("--steps", type=int, default=0, help="timed steps (default per config)")
    p.add_argument("--workers", default="0,1,2", help="worker counts to time")
    args = p.parse_args(argv)
    cfg = preset(args.config)
    steps = args.steps or (3 if args.config == "paper" else 10)
    if args.config == "paper":
        cfg = cfg.replace(loop=cfg.loop.replace(batch_size=16))  # CPU-sized batch
        tmp = tempfile.TemporaryDirectory()
        videos = synthetic_store(Path(tmp.name), 8, cfg.model.flow_length + 10)
    else:
        # The built-in store (written and extracted on first use, as the run itself does).
        paths = builtin_paths(args.data_root, cfg, progress=False)["ucf101"]
        train, _, _ = load_splits("ucf101", paths, 1)
        videos = action_clips.prepare_videos(
            "ucf101",
            0,
            paths.videos,
            train,
            Path(args.data_root) / "builtin_flow_store" / "ucf101",
            cfg.extract,
            progress=True,
        )
    rows = []
    train_cps, flops = train_rate(cfg, steps)
    for w in [int(x) for x in args.workers.split(",") if x]:
        rows.append({"what": f"data, {w} workers", "clips/s": data_rate(videos, cfg, w, steps)})
    rows.append({"what": "train step (CPU)", "clips/s": train_cps})
    gpu = ASSUMED_GPU_FLOPS / flops if flops == flops else float("nan")
    print(
        f"\nconfig {args.config}: {cfg.model.image_size}x{cfg.model.image_size}x"
        f"{2 * cfg.model.flow_length} stacks, batch {cfg.loop.batch_size}, "
        f"{jax.devices()[0].device_kind}, {os.cpu_count()} CPUs"
    )
    print(f"{'':28s} {'clips/s':>10s}")
    for r in rows:
        print(f"{r['what']:28s} {r['clips/s']:10.1f}")
    print(f"train step FLOPs per clip: {flops / 1e9:.2f} GFLOP")
    print(
        f"predicted GPU train rate at {ASSUMED_GPU_FLOPS / 1e12:.0f} TFLOP/s sustained: "
        f"{gpu:,.0f} clips/s (needs that many from the loader)"
    )
    best = max(r["clips/s"] for r in rows if r["what"].startswith("data"))
    print(f"bound here: {'data' if best < train_cps else 'training'}", file=sys.stderr)
    return rows


if __name__ == "__main__":
    main()
