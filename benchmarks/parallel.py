"""Data-parallel scaling of the introspection train step: 1 device, N devices, N processes.

    python benchmarks/parallel.py                       # demo-size two-stack net, batch 16
    python benchmarks/parallel.py --scaling weak        # batch 16 per device instead
    python benchmarks/parallel.py --config paper --batch 32 --steps 5

Times the train step of ``train_introspection.py`` (the two-stack AlexNet with the softmax on
the failure classes, Adam, the config's size) exactly as the loop runs it
(:mod:`introspect_jax.parallel`): the host batch assembled into a global array sharded on
``"data"`` (``host_batch_to_global``), the step jitted once with the state replicated and the
gradient all-reduced. Every setting runs in its own process, because a process's device count
is fixed when JAX starts: on CPU 1 and 2 devices are forced host devices
(``--xla_force_host_platform_device_count``), and "2 processes" are two processes with one CPU
device each joined by ``jax.distributed`` (gloo collectives over localhost); on GPUs they are
the first N GPUs of the machine, and one process per GPU.

Printed: devices, processes, global batch, step time (median of the timed steps, the host
batch transfer included), examples/s, and the scaling efficiency
``(examples/s at N) / (N x examples/s at 1 device)``. Strong scaling (default) keeps the global
batch and splits it; weak scaling keeps the batch per device.

Forced host devices share the machine's cores: one XLA CPU device already uses all of them
for its convolutions, so on CPU the efficiency measures the overhead of the sharded program
(the all-reduce, smaller per-device convolutions), not a speed-up; it is well below 1.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import time

import numpy as np


def _build(config: str, global_batch: int):
    """State, jitted step, mesh and this process's host batch of the introspection run."""
    import jax

    from introspect_jax import parallel
    from introspect_jax.introspection import model as IM
    from introspect_jax.models.alexnet import TwoStackAlexNet
    from introspect_jax.runs.introspection import make_init_fn, preset
    from introspect_jax.train.optim import make_optimizer
    from introspect_jax.train.state import TrainState
    from introspect_jax.train.steps import make_train_step

    cfg = preset(config)
    systems = cfg.data.systems
    cfg = cfg.replace(model=cfg.model.replace(num_classes=len(systems) * cfg.num_bins))
    edges = tuple(tuple(np.linspace(0, 1, cfg.num_bins + 1)[1:-1]) for _ in systems)
    model = TwoStackAlexNet(cfg.model)
    forward = IM.make_forward(
        model,
        len(systems),
        cfg.num_bins,
        cfg.data.flow_scale,
        cfg.normalisation,
        flow_mean=cfg.flow_mean,
    )
    loss_fn = IM.make_loss_fn(
        forward, systems, edges, joint=False, C=cfg.C, epsilon=cfg.epsilon, hinge_weight=1.0
    )
    opt = make_optimizer(cfg.optim)
    init_fn = make_init_fn(cfg, model)
    mesh = parallel.data_mesh()
    create = lambda k: TrainState.create(init_fn(k), opt)  # noqa: E731
    state = jax.jit(create, out_shardings=parallel.replicated(mesh))(jax.random.PRNGKey(0))
    step = make_train_step(loss_fn, opt, mesh=mesh)
    S, L = cfg.model.image_size, cfg.model.flow_length
    rng = np.random.default_rng(0)
    batch = {  # the global batch; this process feeds its rows
        "frame": rng.integers(0, 256, (global_batch, S, S, 3), dtype=np.uint8),
        "flow": rng.integers(0, 256, (global_batch, S, S, 2 * L), dtype=np.uint8),
        "failure": rng.random((global_batch, len(systems))).astype(np.float32),
    }
    rows = parallel.batch_rows(global_batch, mesh, what="--batch")
    local = {k: v[rows] for k, v in batch.items()}
    return cfg, state, step, mesh, local


def child(args) -> dict:
    """One setting: times the step in this process (joined to the others, if any)."""
    import jax

    from introspect_jax import parallel

    parallel.initialize(args.coordinator_address, args.num_processes, args.process_id)
    cfg, state, step, mesh, local = _build(args.config, args.batch)
    key = jax.device_put(jax.random.PRNGKey(1), parallel.replicated(mesh))
    t0 = time.perf_counter()
    state, m = step(state, parallel.host_batch_to_global(local, mesh, args.batch), key)
    jax.block_until_ready(m)
    compile_s = time.perf_counter() - t0
    times = []
    for i in range(args.warmup + args.steps):
        t0 = time.perf_counter()
        g = parallel.host_batch_to_global(local, mesh, args.batch)
        state, m = step(state, g, key)
        jax.block_until_ready(m)
        if i >= args.warmup:
            times.append(time.perf_counter() - t0)
    return {
        "devices": jax.device_count(),
        "processes": jax.process_count(),
        "batch": args.batch,
        "step_s": float(np.median(times)),
        "compile_s": compile_s,
        "compiles": step._cache_size(),
        "device_kind": jax.devices()[0].device_kind,
        "platform": jax.default_backend(),
        "image": cfg.model.image_size,
        "flow_length": cfg.model.flow_length,
    }


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def _spawn(args, *, devices: int, processes: int, batch: int, gpu: bool) -> dict:
    """Runs one setting in fresh processes; its record (process 0's)."""
    base = [sys.executable, os.path.abspath(__file__), "--child", "--config", args.config]
    base += ["--batch", str(batch), "--steps", str(args.steps), "--warmup", str(args.warmup)]
    per = devices // processes
    port = _free_port()
    procs = []
    for p in range(processes):
        env = dict(os.environ)
        if gpu:
            env["CUDA_VISIBLE_DEVICES"] = ",".join(str(p * per + d) for d in range(per))
        else:
            env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={per}"
        cmd = list(base)
        if processes > 1:
            cmd += ["--coordinator-address", f"localhost:{port}"]
            cmd += ["--num-processes", str(processes), "--process-id", str(p)]
        procs.append(subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, text=True))
    outs = [pr.communicate(timeout=args.timeout)[0] for pr in procs]
    for pr, out in zip(procs, outs, strict=True):
        if pr.returncode:
            raise RuntimeError(f"{devices} devices / {processes} processes failed:\n{out}")
    lines = [x for x in outs[0].splitlines() if x.startswith("RESULT ")]
    return json.loads(lines[-1][len("RESULT ") :])


def _probe() -> tuple[str, int]:
    out = subprocess.run(
        [sys.executable, "-c", "import jax; print(jax.default_backend(), jax.device_count())"],
        capture_output=True,
        text=True,
        check=True,
        env={**os.environ, "XLA_PYTHON_CLIENT_PREALLOCATE": "false"},
    ).stdout.split()
    return out[-2], int(out[-1])


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", default="demo", choices=("smoke", "demo", "paper"))
    p.add_argument("--batch", type=int, default=0, help="global (strong) or per-device batch")
    p.add_argument("--scaling", default="strong", choices=("strong", "weak"))
    p.add_argument("--devices", default="", help="device counts, e.g. 1,2,4 (default 1,2)")
    p.add_argument("--no-processes", action="store_true", help="skip the multi-process rows")
    p.add_argument("--steps", type=int, default=10, help="timed steps per setting")
    p.add_argument("--warmup", type=int, default=2, help="untimed steps after compilation")
    p.add_argument("--timeout", type=int, default=1200, help="seconds per setting")
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--coordinator-address", default=None, help=argparse.SUPPRESS)
    p.add_argument("--num-processes", type=int, default=None, help=argparse.SUPPRESS)
    p.add_argument("--process-id", type=int, default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        print("RESULT " + json.dumps(child(args)), flush=True)
        return []

    from introspect_jax.runs.introspection import preset

    platform, available = _probe()
    gpu = platform == "gpu"
    counts = [int(x) for x in args.devices.split(",") if x] or [1, 2]
    if gpu:
        counts = [n for n in counts if n <= available]
    base = args.batch or preset(args.config).loop.batch_size
    settings = [(n, 1) for n in counts]
    if not args.no_processes:
        settings += [(n, n) for n in counts if n > 1]  # one device per process
    rows = []
    for devices, processes in settings:
        batch = base * devices if args.scaling == "weak" else base
        print(f"timing {devices} devices, {processes} processes ...", file=sys.stderr)
        rows.append(_spawn(args, devices=devices, processes=processes, batch=batch, gpu=gpu))
    one = next(r for r in rows if r["devices"] == 1)
    r0 = rows[0]
    print(
        f"\nintrospection train step, config {args.config}: two-stack AlexNet "
        f"{r0['image']}x{r0['image']}, L={r0['flow_length']}, {args.scaling} scaling; "
        f"{r0['device_kind']} ({platform}), {os.cpu_count()} CPUs"
    )
    print(
        f"{'devices':>7s} {'processes':>9s} {'batch':>6s} {'step ms':>9s} {'examples/s':>11s} "
        f"{'efficiency':>10s} {'compile s':>9s}"
    )
    for r in rows:
        r["examples_per_s"] = r["batch"] / r["step_s"]
        r["efficiency"] = r["examples_per_s"] / (r["devices"] * one["batch"] / one["step_s"])
        print(
            f"{r['devices']:7d} {r['processes']:9d} {r['batch']:6d} {r['step_s'] * 1e3:9.1f} "
            f"{r['examples_per_s']:11.1f} {r['efficiency']:10.2f} {r['compile_s']:9.1f}"
        )
        assert r["compiles"] == 1, r
    return rows


if __name__ == "__main__":
    main()
