"""One process of the multi-process tests (tests/test_parallel.py), or the single-process
reference when imported: a tiny training run through ``train_loop``, or a flow extraction.

    python tests/parallel_worker.py train --workdir W --steps 3 --out P{process}.npz \\
        --coordinator-address localhost:1234 --num-processes 2 --process-id 0
    python tests/parallel_worker.py extract --store S [same flags]
"""

from __future__ import annotations

import argparse
import json
import sys

import jax
import jax.numpy as jnp
import numpy as np

from introspect_jax.cli import add_distributed_args, init_distributed

BATCH = 8  # global batch
W_TRUE = np.array([1.0, -2.0, 0.5], np.float32)


class Example:
    """Example ``i`` of the regression problem: a pure function of its index."""

    def __call__(self, i: int) -> dict[str, np.ndarray]:
        rng = np.random.default_rng((7, int(i)))
        x = rng.normal(size=3).astype(np.float32)
        return {"x": x, "y": np.float32(x @ W_TRUE + 0.1 * rng.normal())}


def init_fn(key):
    k1, k2 = jax.random.split(key)
    return {
        "w1": 0.5 * jax.random.normal(k1, (3, 16)),
        "b1": jnp.zeros((16,)),
        "w2": 0.5 * jax.random.normal(k2, (16,)),
    }


def loss_fn(params, batch, key, *, train):
    h = jax.nn.relu(batch["x"] @ params["w1"] + params["b1"][None, :])
    if train:  # dropout: the sharded step must draw the same mask as one device
        keep = jax.random.bernoulli(key, 0.8, h.shape)
        h = jnp.where(keep, h / 0.8, 0.0)
    pred = h @ params["w2"]
    return jnp.mean((pred - batch["y"]) ** 2), {"mean_pred": pred.mean()}


def optimizer():
    from introspect_jax.train import OptimConfig, make_optimizer

    return make_optimizer(
        OptimConfig(name="adam", learning_rate=0.05, weight_decay=0.0, schedule="constant")
    )


def train(workdir: str, steps: int):
    """Trains to ``steps`` (resuming from ``workdir``); returns the final state on the host."""
    from introspect_jax import parallel
    from introspect_jax.data.loader import step_batches
    from introspect_jax.train import LoopConfig, train_loop

    loop = LoopConfig(
        total_steps=steps, batch_size=BATCH, log_every=1, eval_every=0, checkpoint_every=3
    )

    def batches(start):
        return step_batches(
            Example(),
            start_step=start,
            total_steps=steps,
            global_batch=BATCH,
            rows=parallel.batch_rows(BATCH),
            workers=0,
        )

    state = train_loop(
        workdir=workdir,
        loop=loop,
        init_fn=init_fn,
        loss_fn=loss_fn,
        optimizer=optimizer(),
        batches=batches,
        progress=False,
    )
    return jax.device_get(state)


def sequences():
    """The extraction test's clips: three short ones and one too short to have a flow."""
    from introspect_jax.data.flow_store import demo_sequences

    seqs = demo_sequences(num=3, frames=4, size=(48, 32))
    short = demo_sequences(num=1, frames=1, size=(48, 32), seed=1)[0]
    short.name = "short_one"
    return [*seqs, short]


def extract(store: str):
    from introspect_jax.data.flow_store import ExtractConfig, extract_flow_store
    from introspect_jax.flow.tv_l1 import TVL1Config

    cfg = ExtractConfig(
        tvl1=TVL1Config(nscales=2, warps=2, iterations=5), batch_size=2, workers=0, fmt="jpg"
    )
    return extract_flow_store(sequences(), store, cfg, progress=False)


def main(argv=None) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("mode", choices=("train", "extract"))
    p.add_argument("--workdir", default="")
    p.add_argument("--steps", type=int, default=3)
    p.add_argument("--out", default="")
    p.add_argument("--store", default="")
    add_distributed_args(p)
    args = p.parse_args(argv)
    init_distributed(args)
    info = {"process": jax.process_index(), "processes": jax.process_count()}
    info["devices"] = jax.device_count()
    if args.mode == "train":
        state = train(args.workdir, args.steps)
        leaves = {jax.tree_util.keystr(k): v for k, v in jax.tree_util.tree_leaves_with_path(state)}
        np.savez(args.out.format(process=jax.process_index()), **leaves)
    else:
        report = extract(args.store)
        info.update(
            done=sorted(report.done), skipped=sorted(report.skipped), failed=sorted(report.failed)
        )
    print("RESULT " + json.dumps(info), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
