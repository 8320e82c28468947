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

``--profile`` (issue 20, deliverable 3) prints instead, per batch size, where a train step's
time goes in both frameworks, layer by layer (forward and backward apart), beside a roofline:

    python benchmarks/nets.py --profile                  # paper size, batch 8 and 32

* JAX: the default variant's compiled step under ``jax.profiler``; every executed XLA op (a
  thunk: a fusion, a convolution, a GEMM, a copy) is attributed to its row by the op's source
  path in the HLO metadata (flax module names, the model's ``relu_*`` / ``lrn_*`` / ``pool_*``
  named scopes; ``transpose(...)`` marks the backward pass), its bytes (operands + result, as
  XLA's cost model counts them) from the optimised HLO.
* PyTorch: ``torch.profiler`` over the same steps, each module's forward ops labelled by a
  ``record_function`` hook, each backward op by its autograd node's sequence number (the
  forward op that created it), self CPU times.
* Roofline: this machine's measured ceilings, SGEMM GFLOP/s (the larger of XLA's ``jnp.dot``
  and ``torch.mm`` on 2048x2048 float32) and streaming bandwidth (an XLA elementwise op on
  128 MiB); a row's floor is ``max(FLOP / SGEMM peak, bytes / bandwidth)``, with analytic FLOP
  of the convolutions and dense layers (multiply-adds x 2; backward: input and weight
  gradients, none for the input images) and XLA's bytes.

Op times are summed over the ops of a row (XLA runs independent ops on two threads at once,
so a row's time can overlap another's); the step rows are wall clock without a profiler.
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import platform
import re
import statistics
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np

from introspect_jax.models.alexnet import (
    AlexNetStack,
    TwoStackAlexNet,
    layout_specs,
    two_stack_preset,
)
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


def _jax_setup(cfg, batch: int):
    """(model, params, data, state, optimizer, loss_fn) of one benchmark batch."""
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
    return model, params, data, TrainState.create(params, opt), opt, loss_fn


def bench_jax(cfg, batch: int, iters: int) -> dict:
    model, params, data, state, opt, loss_fn = _jax_setup(cfg, batch)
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


def _torch_setup(cfg, batch: int, torch, *, bf16: bool = False):
    """(net, forward pass, train step) of one benchmark batch in PyTorch."""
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
    record = torch.profiler.record_function

    def fwd():
        net.eval()
        with torch.no_grad(), autocast():
            net(frame, flow)

    def step():
        net.train()
        opt.zero_grad(set_to_none=True)
        with autocast():
            out = net(frame, flow)
            with record("L|loss"):
                loss = loss_fn(out, label)
        loss.backward()
        with record("L|optimizer"):
            opt.step()

    return net, fwd, step


def bench_torch(cfg, batch: int, iters: int, *, bf16: bool = False) -> dict | None:
    try:
        import torch
    except ImportError:
        return None
    _, fwd, step = _torch_setup(cfg, batch, torch, bf16=bf16)
    return {
        "fwd": batch / _median_time(fwd, iters),
        "train": batch / _median_time(step, iters),
        "threads": torch.get_num_threads(),
        "version": torch.__version__,
    }


# ---------------------------------------------------------------------------------------------
# --profile: per-op profiles of a train step in both frameworks, and the roofline.

# Rows of the profile, in print order; the convolution and dense rows add both stacks.
_GEMM_ROWS = (
    "conv1 spatial",
    "conv1 temporal",
    "conv2",
    "conv3",
    "conv4",
    "conv5",
    "fc6",
    "fc7",
    "fc8 + head",
)
_OTHER_ROWS = ("LRN", "max-pool", "ReLU", "dropout", "loss", "optimizer", "other")


def _layer_flops(cfg, batch: int) -> dict[str, tuple[float, float]]:
    """Analytic (forward, backward) FLOP of each GEMM row: 2 x multiply-adds; backward = the
    input gradient (none for a stack's first layer, whose input is data) + the weight gradient.
    """
    out: dict[str, list[float]] = collections.defaultdict(lambda: [0.0, 0.0])
    for stack, cin in (("spatial", 3), ("temporal", 2 * cfg.flow_length)):
        scfg = getattr(cfg, stack)
        x = jax.ShapeDtypeStruct((1, cfg.image_size, cfg.image_size, cin), jnp.float32)
        model = AlexNetStack(scfg)
        shapes = jax.eval_shape(lambda x, m=model: m.init_with_output(jax.random.PRNGKey(0), x), x)
        (_, inter), _ = shapes
        c = cin
        for spec in layout_specs(scfg.layout):
            _, oh, ow, co = inter[spec.name].shape
            f = 2.0 * batch * oh * ow * co * (c // spec.groups) * spec.kernel**2
            row = f"conv1 {stack}" if spec.name == "conv1" else spec.name
            out[row][0] += f
            out[row][1] += f if spec.name == "conv1" else 2 * f
            c = co
        fin = int(np.prod(inter["pool5"].shape[1:]))
        for name in ("fc6", "fc7"):
            f = 2.0 * batch * fin * scfg.fc_dim
            out[name][0] += f
            out[name][1] += 2 * f
            fin = scfg.fc_dim
    f8 = 2.0 * batch * (cfg.spatial.fc_dim + cfg.temporal.fc_dim) * cfg.feature_dim
    fh = 2.0 * batch * cfg.feature_dim * cfg.num_classes
    out["fc8 + head"] = [f8 + fh, 2 * (f8 + fh)]
    return {k: (v[0], v[1]) for k, v in out.items()}


_SHAPE = re.compile(r"\b(pred|s8|u8|s16|u16|s32|u32|s64|u64|f16|bf16|f32|f64)\[([\d,]*)\]")
_BYTES = {"pred": 1, "s8": 1, "u8": 1, "s16": 2, "u16": 2, "f16": 2, "bf16": 2}


def _hlo_ops(hlo_text: str):
    """``(ops, dots)``: ``ops`` maps the name of every instruction of the optimised HLO's
    entry computation (the ops that run as thunks) to (metadata op_name, bytes of its operands
    + result); ``dots`` the entry's unfused dots to (lhs dims, rhs dims, lhs contracting, rhs
    contracting).

    XLA drops the metadata of some ops it creates. A fusion without an op_name of its own
    takes its fused computation's (the root's, else the first found); a convolution or GEMM
    still without one whose result has a kernel's shape is that kernel's gradient
    (``"kernel_grad:<dims>"``, resolved by :func:`profile_jax`); any other op takes its first
    consumer's op_name (the iotas, copies and transposes XLA inserts for an op)."""
    sizes: dict[str, float] = {}
    dims_of: dict[str, tuple[int, ...]] = {}
    lines = []
    comp_op: dict[str, str] = {}  # computation -> op_name of its root, else its first
    comp_gemm: set[str] = set()  # computations with a convolution or a dot
    comp, entry = None, False
    for line in hlo_text.splitlines():
        c = re.match(r"(ENTRY )?%?([\w.\-]+) .*\{\s*$", line)
        if c and not line.startswith(" "):
            comp, entry = c.group(2), bool(c.group(1))
            continue
        if line.startswith("}"):
            comp, entry = None, False
            continue
        m = re.match(r"\s*(ROOT )?%?([\w.\-]+) = (.*)", line)
        if not m:
            continue
        root, name, rest = m.groups()
        op = re.search(r'op_name="([^"]*)"', rest)
        if comp and op and (root or comp not in comp_op):
            comp_op[comp] = op.group(1)
        head = rest.split("(", 1)[0] if not rest.startswith("(") else rest.split(") ", 1)[0]
        if comp and re.search(r"\b(convolution|dot)\(", rest):
            comp_gemm.add(comp)
        nbytes = 0.0
        shapes = _SHAPE.findall(head)
        for dt, dims in shapes:
            n = np.prod([int(d) for d in dims.split(",") if d]) if dims else 1
            nbytes += float(n) * _BYTES.get(dt, 8 if dt.endswith("64") else 4)
        sizes[name] = nbytes
        if len(shapes) == 1:
            dims_of[name] = tuple(int(d) for d in shapes[0][1].split(",") if d)
        if entry:
            lines.append((name, rest))
    names, users = {}, collections.defaultdict(list)
    ops, eigen_dots = {}, {}
    for name, rest in lines:
        op = re.search(r'op_name="([^"]*)"', rest)
        calls = re.search(r"calls=%?([\w.\-]+)", rest)
        op_name = op.group(1) if op else comp_op.get(calls.group(1), "") if calls else ""
        gemm = re.match(r"\S+ (convolution|dot)\(", rest) or (calls and calls.group(1) in comp_gemm)
        if not op_name and gemm and name in dims_of:
            op_name = "kernel_grad:" + ",".join(map(str, sorted(dims_of[name])))
        args = rest.split("(", 1)[1] if "(" in rest else ""
        args = args.split("), ", 1)[0]
        operands = re.findall(r"%([\w.\-]+)", args)
        for o in operands:
            users[o].append(name)
        names[name] = op_name
        ops[name] = [op_name, sizes[name] + sum(sizes.get(o, 0.0) for o in operands)]
        dot = re.match(r"\S+ dot\(", rest)
        lc = re.search(r"lhs_contracting_dims=\{([\d,]*)\}", rest)
        rc = re.search(r"rhs_contracting_dims=\{([\d,]*)\}", rest)
        if dot and lc and rc and len(operands) == 2 and all(o in dims_of for o in operands):
            dims = lambda g: tuple(int(d) for d in g.group(1).split(",") if d)
            eigen_dots[name] = (dims_of[operands[0]], dims_of[operands[1]], dims(lc), dims(rc))
    for name in ops:
        todo, seen = list(users[name]), set()
        while not ops[name][0] and todo:
            u = todo.pop(0)
            if u not in seen:
                seen.add(u)
                ops[name][0] = names[u]
                todo += users[u]
    return {k: (v[0], v[1]) for k, v in ops.items()}, eigen_dots


def _jax_row(op_name: str) -> tuple[str, str]:
    """(row, pass) of one XLA op from its source path."""
    backward = "transpose(" in op_name
    parts = op_name.split("/")
    if "TwoStackAlexNet" not in op_name:
        if "jvp(" in op_name or backward:
            return "loss", "backward" if backward else "forward"
        return ("optimizer" if op_name else "other"), ""
    pss = "backward" if backward else "forward"
    for i, part in enumerate(parts):
        if part.startswith(("lrn_", "pool_", "relu_")):
            return {"lrn": "LRN", "pool": "max-pool", "relu": "ReLU"}[part.split("_")[0]], pss
        if part.endswith("_dropout"):
            return "dropout", pss
        if part == "conv1" and i > 0:
            return f"conv1 {parts[i - 1]}", pss
        if re.fullmatch(r"conv[2-5]|fc[67]", part):
            return part, pss
        if part in ("fc8", "head"):
            return "fc8 + head", pss
    if "log_softmax" in op_name or "cross" in op_name:
        return "loss", pss
    return "other", pss


def profile_jax(cfg, batch: int, iters: int) -> dict:
    """Step wall time (no profiler) and per-(row, pass) op time (ms) and bytes of JAX's step."""
    _, _, data, state, opt, loss_fn = _jax_setup(cfg, batch)
    key = jax.random.PRNGKey(1)
    step_c = make_train_step(loss_fn, opt).lower(state, data, key).compile()
    ops, dots = _hlo_ops(step_c.as_text())
    # A kernel gradient XLA left without metadata: the layer whose kernel has its shape.
    kernels = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(state.params)[0]:
        keys = [getattr(k, "key", str(k)) for k in path]
        if keys[-1] == "kernel":
            shapes = [leaf.shape]
            if leaf.ndim == 4:  # one group's kernel of a 2-group convolution (split groups)
                shapes.append(leaf.shape[:3] + (leaf.shape[3] // 2,))
            for shape in shapes:
                kernels.setdefault(",".join(map(str, sorted(shape))), "/".join(keys[:-1]))
    for name, (op_name, b) in ops.items():
        if op_name.startswith("kernel_grad:"):
            layer = kernels.get(op_name.split(":", 1)[1])
            ops[name] = (f"transpose(TwoStackAlexNet)/{layer}" if layer else "", b)
    box = [state]

    def run_step():
        box[0], m = step_c(box[0], data, key)
        m["loss"].block_until_ready()

    wall = _median_time(run_step, iters)
    with tempfile.TemporaryDirectory(prefix="nets_profile_") as folder:
        with jax.profiler.trace(folder, create_perfetto_trace=True):
            for _ in range(iters):
                run_step()
        (trace,) = glob.glob(os.path.join(folder, "**", "*.trace.json.gz"), recursive=True)
        with gzip.open(trace) as f:
            events = json.load(f)["traceEvents"]
    # An unfused dot runs as an asynchronous Eigen task: its trace event closes when the task
    # is launched, so each is timed alone on its shapes instead (same precision, random data).
    alone = {}
    rng = np.random.default_rng(0)
    for name, (ld, rd, lc, rc) in dots.items():
        a = jnp.asarray(rng.standard_normal(ld), jnp.float32)
        b = jnp.asarray(rng.standard_normal(rd), jnp.float32)
        f = jax.jit(
            lambda a, b, lc=lc, rc=rc: jax.lax.dot_general(
                a, b, ((lc, rc), ((), ())), precision=jax.lax.Precision.HIGHEST
            )
        )
        alone[name] = 1e3 * _median_time(lambda f=f, a=a, b=b: f(a, b).block_until_ready(), 3)
    ms: dict[tuple[str, str], float] = collections.Counter()
    nbytes: dict[tuple[str, str], float] = collections.Counter()
    per_op: dict[str, float] = collections.Counter()
    for e in events:
        if e.get("ph") != "X" or e["name"] not in ops:
            continue
        op_name, b = ops[e["name"]]
        row = _jax_row(op_name)
        t = alone[e["name"]] / iters if e["name"] in alone else e["dur"] / 1e3 / iters
        ms[row] += t
        per_op[e["name"]] += t
        nbytes[row] += b / iters
    top = [(n, _jax_row(ops[n][0]), ops[n][0], t) for n, t in per_op.items()]
    top.sort(key=lambda r: -r[3])
    return {"wall_ms": 1e3 * wall, "ms": dict(ms), "bytes": dict(nbytes), "ops": top}


def profile_torch(cfg, batch: int, iters: int) -> dict | None:
    """Step wall time (no profiler) and per-(row, pass) self CPU time (ms) of PyTorch's step."""
    try:
        import torch
    except ImportError:
        return None
    from torch.profiler import ProfilerActivity, profile, record_function

    net, _, step = _torch_setup(cfg, batch, torch)
    wall = _median_time(step, iters)
    labels = {net.fc8: "fc8 + head", net.head: "fc8 + head"}
    kinds = {"LocalResponseNorm": "LRN", "MaxPool2d": "max-pool", "ReLU": "ReLU"}
    for stack in ("spatial", "temporal"):
        conv = lin = 0
        for m in getattr(net, stack):
            kind = type(m).__name__
            if kind == "Conv2d":
                conv += 1
                labels[m] = f"conv1 {stack}" if conv == 1 else f"conv{conv}"
            elif kind in ("Linear", "LazyLinear"):
                lin += 1
                labels[m] = f"fc{5 + lin}"
            elif kind == "Dropout":
                labels[m] = "dropout"
            elif kind in kinds:
                labels[m] = kinds[kind]
    open_ranges = {}

    def pre(m, args):
        open_ranges[m] = record_function("L|" + labels[m])
        open_ranges[m].__enter__()

    def post(m, args, out):
        open_ranges.pop(m).__exit__(None, None, None)

    hooks = [m.register_forward_pre_hook(pre) for m in labels]
    hooks += [m.register_forward_hook(post) for m in labels]
    step()
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(iters):
            step()
    for h in hooks:
        h.remove()

    def label(e):
        while e is not None:
            if e.name.startswith("L|"):
                return e.name[2:]
            e = e.cpu_parent
        return None

    events = prof.events()
    made_by = {}  # autograd sequence number -> the row of the forward op that recorded it
    for e in events:
        if e.sequence_nr >= 0 and not e.name.startswith("autograd::"):
            made_by.setdefault(e.sequence_nr, label(e))
    ms: dict[tuple[str, str], float] = collections.Counter()
    per_op: dict[tuple[str, tuple[str, str]], float] = collections.Counter()
    for e in events:
        if e.name.startswith("L|"):
            continue
        row = label(e)
        if row is not None:
            key = (row, "" if row == "optimizer" else "forward")
        else:
            p, row = e, None
            while p is not None and row is None:
                if "Backward" in p.name and made_by.get(p.sequence_nr):
                    row = made_by[p.sequence_nr]
                p = p.cpu_parent
            key = (row, "backward") if row else ("other", "")
        ms[key] += e.self_cpu_time_total / 1e3 / iters
        per_op[(e.name, key)] += e.self_cpu_time_total / 1e3 / iters
    top = sorted(((n, k, t) for (n, k), t in per_op.items()), key=lambda r: -r[2])
    return {"wall_ms": 1e3 * wall, "ms": dict(ms), "ops": top}


def roofline_peaks() -> dict:
    """This machine's ceilings: SGEMM GFLOP/s (XLA and, where installed, PyTorch, 2048^2
    float32) and memory bandwidth GB/s (the larger of a NumPy copy between two preallocated
    256 MiB buffers, read + write, and an XLA sum over one, read only: no page faults)."""
    n = 2048
    a = jnp.asarray(np.random.default_rng(0).standard_normal((n, n)), jnp.float32)
    dot = jax.jit(lambda a: a @ a)
    peaks = {"xla_gflops": 2 * n**3 / _median_time(lambda: dot(a).block_until_ready(), 5) / 1e9}
    try:
        import torch

        t = torch.from_numpy(np.asarray(a))
        peaks["torch_gflops"] = 2 * n**3 / _median_time(lambda: torch.mm(t, t), 5) / 1e9
    except ImportError:
        pass
    src = np.ones(1 << 26, np.float32)
    dst = np.empty_like(src)
    copy = 2 * src.nbytes / _median_time(lambda: np.copyto(dst, src), 5)
    x = jnp.asarray(src)
    total = jax.jit(jnp.sum)
    read = x.nbytes / _median_time(lambda: total(x).block_until_ready(), 5)
    peaks["gbps"] = max(copy, read) / 1e9
    return peaks


def print_profile(cfg, batch: int, iters: int, peaks: dict, top: int = 0) -> None:
    flops = _layer_flops(cfg, batch)
    jp = profile_jax(cfg, batch, iters)
    tp = profile_torch(cfg, batch, iters)
    peak = max(peaks["xla_gflops"], peaks.get("torch_gflops", 0.0)) * 1e9
    bw = peaks["gbps"] * 1e9
    tms = (lambda k: tp["ms"].get(k, 0.0)) if tp else (lambda k: float("nan"))
    print(f"\n## batch {batch}: one train step, ms")
    print(
        f"JAX step {jp['wall_ms']:.0f} ms wall (ops summed {sum(jp['ms'].values()):.0f} ms)"
        + (
            f"; PyTorch step {tp['wall_ms']:.0f} ms wall (ops summed "
            f"{sum(tp['ms'].values()):.0f} ms); JAX / PyTorch throughput "
            f"{tp['wall_ms'] / jp['wall_ms']:.2f}"
            if tp
            else "; PyTorch not installed"
        )
    )
    print(
        "\n| row | pass | GFLOP | MB (XLA) | JAX ms | PyTorch ms | floor ms | JAX GFLOP/s | "
        "PyTorch GFLOP/s | JAX / floor |"
    )
    print("|---|---|--:|--:|--:|--:|--:|--:|--:|--:|")
    tot = collections.Counter()
    for row in _GEMM_ROWS + _OTHER_ROWS:
        passes = ("forward", "backward") if row not in ("optimizer", "other") else ("",)
        for i, pss in enumerate(passes):
            key = (row, pss)
            f = flops[row][i] if row in flops else 0.0
            b = jp["bytes"].get(key, 0.0)
            j, t = jp["ms"].get(key, 0.0), tms(key)
            if not (j or f or (t == t and t)):
                continue
            floor = 1e3 * max(f / peak, b / bw)
            tot.update({"f": f, "b": b, "j": j, "t": t, "floor": floor})
            gj = f"{f / j / 1e6:.0f}" if f and j else ""
            gt = f"{f / t / 1e6:.0f}" if f and t == t and t else ""
            ratio = f"{j / floor:.1f}" if floor else ""
            print(
                f"| {row} | {pss} | {f / 1e9:.2f} | {b / 1e6:.0f} | {j:.1f} | {t:.1f} | "
                f"{floor:.1f} | {gj} | {gt} | {ratio} |"
            )
    print(
        f"| **sum** | | {tot['f'] / 1e9:.2f} | {tot['b'] / 1e6:.0f} | {tot['j']:.0f} | "
        f"{tot['t']:.0f} | {tot['floor']:.0f} | {tot['f'] / max(tot['j'], 1e-9) / 1e6:.0f} | "
        f"{tot['f'] / max(tot['t'], 1e-9) / 1e6:.0f} | {tot['j'] / max(tot['floor'], 1e-9):.1f} |"
    )
    if top:
        print(f"\nJAX's {top} slowest ops (XLA thunks), ms per step:")
        print("\n| op | row | pass | ms | source (HLO metadata, last 70 characters) |")
        print("|---|---|---|--:|---|")
        for name, (row, pss), op_name, t in jp["ops"][:top]:
            print(f"| {name} | {row} | {pss} | {t:.1f} | {op_name[-70:]} |")
    if top and tp:
        print(f"\nPyTorch's {top} slowest ops (self CPU time), ms per step:")
        print("\n| op | row | pass | ms |")
        print("|---|---|---|--:|")
        for name, (row, pss), t in tp["ops"][:top]:
            print(f"| {name} | {row} | {pss} | {t:.1f} |")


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
    p.add_argument(
        "--profile",
        action="store_true",
        help="per-op profile of the default variant's train step in both frameworks + roofline",
    )
    p.add_argument("--top", type=int, default=15, help="--profile: list this many slowest ops")
    args = p.parse_args(argv)

    base = two_stack_preset(args.preset, num_classes=2)
    dev = jax.devices()[0]
    if args.profile:
        peaks = roofline_peaks()
        print(
            f"# train-step profile, two-stack AlexNet ({args.preset}: {base.image_size}px, "
            f"2L={2 * base.flow_length}); {dev.platform} {dev.device_kind}, {os.cpu_count()} "
            f"CPUs, {platform.processor() or platform.machine()}; jax {jax.__version__}; "
            f"op times summed over {args.iters} profiled steps"
        )
        print(
            f"# ceilings: SGEMM {peaks['xla_gflops']:.0f} GFLOP/s (XLA jnp.dot 2048^2)"
            + (f", {peaks['torch_gflops']:.0f} (torch.mm)" if "torch_gflops" in peaks else "")
            + f"; memory {peaks['gbps']:.1f} GB/s (NumPy copy / XLA sum, 256 MiB)"
        )
        for b in args.batch_sizes:
            print_profile(base, b, args.iters, peaks, args.top)
        return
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
