"""Forward and train-step throughput of the two-stack AlexNet, JAX vs the same net in PyTorch.

    python benchmarks/nets.py                       # paper size, batch 8 and 32
    python benchmarks/nets.py --batch-sizes 8 --iters 3 --preset demo

Prints one table: examples/s (an example = one 227x227 RGB frame + one 20-channel flow stack)
for the forward pass (inference, no dropout) and for a full SGD-momentum train step (forward,
backward, update) for each JAX variant (compute dtype / convolution implementation, see
``introspect_jax.models.alexnet``), with JAX's compile times separately; when torch is
importable, the same architecture in PyTorch (Caffe layout: LRN, grouped conv2/4/5, ceil
pooling) in float32 and under bfloat16 autocast, and the ratio of the best JAX variant to
PyTorch float32 (above 1 = JAX faster). Timings are medians over ``--iters`` runs after one
warm-up. XLA flags are taken from the environment (``XLA_FLAGS``).
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from introspect_jax.models.alexnet import TwoStackAlexNet, two_stack_preset
from introspect_jax.runs.two_stack import classification_fns
from introspect_jax.train import OptimConfig, TrainState, make_optimizer, make_train_step


def _median_time(fn, iters: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(iters):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def bench_jax(cfg, batch: int, iters: int) -> dict:
    model = TwoStackAlexNet(cfg)
    s, L = cfg.image_size, cfg.flow_length
    rng = np.random.default_rng(0)
    data = {
        "frame": jnp.asarray(rng.uniform(size=(batch, s, s, 3)), jnp.float32),
        "flow": jnp.asarray(rng.normal(size=(batch, s, s, 2 * L)), jnp.float32),
        "label": jnp.asarray(rng.integers(0, cfg.num_classes, batch), jnp.int32),
    }
    params = jax.jit(model.init)(jax.random.PRNGKey(0), data["frame"][:1], data["flow"][:1])[
        "params"
    ]
    loss_fn, _ = classification_fns(model)
    opt = make_optimizer(OptimConfig(learning_rate=1e-3, schedule="constant"))
    state = TrainState.create(params, opt)
    key = jax.random.PRNGKey(1)

    fwd = jax.jit(lambda p, f, w: model.apply({"params": p}, f, w)[0])
    t = time.perf_counter()
    fwd_c = fwd.lower(params, data["frame"], data["flow"]).compile()
    fwd_compile = time.perf_counter() - t
    fwd_time = _median_time(
        lambda: fwd_c(params, data["frame"], data["flow"]).block_until_ready(), iters
    )

    step = make_train_step(loss_fn, opt)
    t = time.perf_counter()
    step_c = step.lower(state, data, key).compile()
    step_compile = time.perf_counter() - t
    box = [state]

    def run_step():
        box[0], m = step_c(box[0], data, key)
        m["loss"].block_until_ready()

    step_time = _median_time(run_step, iters)
    return {
        "fwd": batch / fwd_time,
        "train": batch / step_time,
        "fwd_compile": fwd_compile,
        "train_compile": step_compile,
    }


def _torch_two_stack(cfg, torch):
    nn = torch.nn

    def stack(cin):
        w = cfg.spatial.width
        c = [max(2, int(round(f * w / 2)) * 2) for f in (96, 256, 384, 384, 256)]
        return nn.Sequential(
            nn.Conv2d(cin, c[0], 11, 4),
            nn.ReLU(),
            nn.LocalResponseNorm(5, 1e-4, 0.75, 1.0),
            nn.MaxPool2d(3, 2, ceil_mode=True),
            nn.Conv2d(c[0], c[1], 5, padding=2, groups=2),
            nn.ReLU(),
            nn.LocalResponseNorm(5, 1e-4, 0.75, 1.0),
            nn.MaxPool2d(3, 2, ceil_mode=True),
            nn.Conv2d(c[1], c[2], 3, padding=1),
            nn.ReLU(),
            nn.Conv2d(c[2], c[3], 3, padding=1, groups=2),
            nn.ReLU(),
            nn.Conv2d(c[3], c[4], 3, padding=1, groups=2),
            nn.ReLU(),
            nn.MaxPool2d(3, 2, ceil_mode=True),
            nn.Flatten(),
            nn.LazyLinear(cfg.spatial.fc_dim),
            nn.ReLU(),
            nn.Dropout(cfg.spatial.dropout),
            nn.Linear(cfg.spatial.fc_dim, cfg.spatial.fc_dim),
            nn.ReLU(),
            nn.Dropout(cfg.spatial.dropout),
        )

    class TwoStack(nn.Module):
        def __init__(self):
            super().__init__()
            self.spatial = stack(3)
            self.temporal = stack(2 * cfg.flow_length)
            self.fc8 = nn.Linear(2 * cfg.spatial.fc_dim, cfg.feature_dim)
            self.head = nn.Linear(cfg.feature_dim, cfg.num_classes)

        def forward(self, frame, flow):
            h = torch.cat([self.spatial(frame), self.temporal(flow)], 1)
            return self.head(torch.relu(self.fc8(h)))

    return TwoStack()


def bench_torch(cfg, batch: int, iters: int, *, bf16: bool = False) -> dict | None:
    try:
        import torch
    except ImportError:
        return None
    torch.manual_seed(0)
    s, L = cfg.image_size, cfg.flow_length
    net = _torch_two_stack(cfg, torch)
    frame = torch.rand(batch, 3, s, s)
    flow = torch.randn(batch, 2 * L, s, s)
    label = torch.randint(0, cfg.num_classes, (batch,))
    with torch.no_grad():
        net(frame[:1], flow[:1])  # materialise the lazy fc6
    opt = torch.optim.SGD(net.parameters(), lr=1e-3, momentum=0.9, weight_decay=5e-4)
    loss_fn = torch.nn.CrossEntropyLoss()
    autocast = lambda: torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16)

    def fwd():
        net.eval()
        with torch.no_grad(), autocast():
            net(frame, flow)

    def step():
        net.train()
        opt.zero_grad(set_to_none=True)
        with autocast():
            loss = loss_fn(net(frame, flow), label)
        loss.backward()
        opt.step()

    return {
        "fwd": batch / _median_time(fwd, iters),
        "train": batch / _median_time(step, iters),
        "threads": torch.get_num_threads(),
        "version": torch.__version__,
    }


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--preset", default="paper", choices=["smoke", "demo", "paper"])
    p.add_argument("--batch-sizes", type=int, nargs="+", default=[8, 32])
    p.add_argument("--iters", type=int, default=5)
    p.add_argument(
        "--variants",
        nargs="+",
        default=["float32/auto", "float32/split", "float32/matmul"],
        help="JAX variants as dtype/conv_impl (conv_impl: auto, hybrid, split, xla, matmul)",
    )
    p.add_argument("--no-torch", action="store_true")
    args = p.parse_args(argv)

    base = two_stack_preset(args.preset, num_classes=2)
    dev = jax.devices()[0]
    print(
        f"# two-stack AlexNet ({args.preset}: {base.image_size}px, 2L={2 * base.flow_length}, "
        f"d={base.feature_dim}); examples/s, median of {args.iters} after a warm-up"
    )
    print(
        f"# device: {dev.platform} {dev.device_kind}, {os.cpu_count()} CPUs, "
        f"{platform.processor() or platform.machine()}; jax {jax.__version__}; "
        f"XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}"
    )
    rows = []
    for b in args.batch_sizes:
        jax_res = {}
        for v in args.variants:
            dtype, impl = v.split("/")
            stack = base.spatial.replace(conv_impl=impl, dtype=dtype)
            jax_res[v] = bench_jax(base.replace(spatial=stack, temporal=stack), b, args.iters)
        t32 = None if args.no_torch else bench_torch(base, b, args.iters)
        t16 = None if args.no_torch else bench_torch(base, b, args.iters, bf16=True)
        rows.append((b, jax_res, t32, t16))
    if rows and rows[0][2]:
        print(
            f"# torch {rows[0][2]['version']}, {rows[0][2]['threads']} threads; "
            "bf16 = torch.autocast('cpu', bfloat16)"
        )
    print()
    head = " | ".join(f"JAX {v}" for v in args.variants)
    print(f"| batch | pass | {head} | PyTorch fp32 | PyTorch bf16 | best JAX / PyTorch fp32 |")
    print("|---:|---|" + "---:|" * (len(args.variants) + 3))
    for b, jr, t32, t16 in rows:
        for kind, key, comp in (
            ("forward", "fwd", "fwd_compile"),
            ("train step", "train", "train_compile"),
        ):
            cells = " | ".join(f"{jr[v][key]:.2f} ({jr[v][comp]:.0f} s)" for v in args.variants)
            best = max(jr[v][key] for v in args.variants)
            f32 = f"{t32[key]:.2f}" if t32 else "n/a"
            f16 = f"{t16[key]:.2f}" if t16 else "n/a"
            ratio = f"{best / t32[key]:.2f}" if t32 else "n/a"
            print(f"| {b} | {kind} | {cells} | {f32} | {f16} | {ratio} |")
    print("\n(in parentheses: JAX compile time of that function)")


if __name__ == "__main__":
    main()
