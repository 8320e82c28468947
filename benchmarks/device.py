"""Every benchmark at paper sizes on the current JAX device, in one run under a time budget.

The script a session runs when it is lent an accelerator (issue 20, deliverable 5): one call,
no arguments, at most ``--budget`` seconds (default 540, under the device's 10-minute limit per
command), each benchmark in its own process with its share of the budget left (time one does
not use goes to the ones after it), its output kept in ``--out`` (default ``$OUT`` when set, else ``benchmarks/device_results``), and a summary
table (benchmark, exit status, seconds, log) with the device printed at the end and written
to ``summary.md`` there. A benchmark that runs past its share is stopped (its log up to then is
kept) and the next one starts; nothing is retried.

The benchmarks, in this order (the most informative per second first):

| name | command | share of the budget |
|---|---|--:|
| nets | ``nets.py`` (paper-size two-stack AlexNet, batch 8 and 32, JAX vs PyTorch) | 0.15 |
| pretrain | ``pretrain.py --config paper --workers 0,2`` | 0.15 |
| render | ``render.py --sizes 320x240,640x480`` | 0.10 |
| vo | ``vo.py --part pairs`` (alignment vs ``cv2.Odometry``) | 0.12 |
| flow | ``flow.py --only-middlebury`` (TV-L1 vs DIS on the real pairs) | 0.10 |
| flow batched | ``flow.py --no-forest --no-middlebury`` (synthetic pairs, pairs/s by batch) | 0.10 |
| flight | ``flight.py --size 320x240 --frames 60`` | 0.10 |
| parallel | ``parallel.py --config paper --batch 32 --steps 5`` | 0.08 |
| introspection | ``introspection.py --frames 20`` (the demo run's network, untrained without one) | 0.05 |
| dataset | ``dataset.py --sequences 2 --frames 60`` | 0.05 |

``--quick`` runs the same list at the smallest sizes each script takes (a check that the
suite works, minutes on a laptop CPU; its figures are not paper-size ones); ``--only a,b``
runs a subset; ``--dry-run`` prints the commands.

  python benchmarks/device.py                  # on the GPU machine: everything, <= 9 minutes
  python benchmarks/device.py --quick --budget 900 --out /tmp/suite   # CPU check
"""

from __future__ import annotations

import argparse
import os
import shlex
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent

# (name, arguments at paper size, arguments with --quick, share of the budget)
SUITE: tuple[tuple[str, str, str, float], ...] = (
    ("nets", "nets.py", "nets.py --preset demo --batch-sizes 8 --iters 2", 0.15),
    (
        "pretrain",
        "pretrain.py --config paper --workers 0,2",
        "pretrain.py --config smoke --workers 0",
        0.15,
    ),
    ("render", "render.py --sizes 320x240,640x480", "render.py --sizes 160x120 --repeats 1", 0.10),
    ("vo", "vo.py --part pairs", "vo.py --part pairs --quick --repeats 1", 0.12),
    ("flow", "flow.py --only-middlebury", "flow.py --only-middlebury --repeats 1", 0.10),
    (
        "flow batched",
        "flow.py --no-forest --no-middlebury",
        "flow.py --no-forest --no-middlebury --repeats 1",
        0.10,
    ),
    ("flight", "flight.py --size 320x240 --frames 60", "flight.py --frames 10", 0.10),
    (
        "parallel",
        "parallel.py --config paper --batch 32 --steps 5",
        "parallel.py --batch 4 --steps 2 --no-processes",
        0.08,
    ),
    ("introspection", "introspection.py --frames 20", "introspection.py --frames 4", 0.05),
    (
        "dataset",
        "dataset.py --sequences 2 --frames 60",
        "dataset.py --sequences 1 --frames 10",
        0.05,
    ),
)


def _device() -> str:
    """The JAX device this machine's benchmarks run on, in words (a child process: the parent
    stays free of JAX so that each benchmark owns the accelerator alone)."""
    code = (
        "import jax; d = jax.devices()[0]; "
        "print(f'{len(jax.devices())} x {d.device_kind} ({d.platform}), jax {jax.__version__}')"
    )
    try:
        out = subprocess.run(
            [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True
        )
        return out.stdout.strip().splitlines()[-1]
    except (subprocess.SubprocessError, IndexError) as e:
        return f"unknown ({type(e).__name__})"


def _run(name: str, args: str, limit: float, out: Path) -> tuple[int | None, float, Path]:
    """Runs one benchmark for at most ``limit`` s; (exit status or None if stopped, s, log)."""
    log = out / f"{name.replace(' ', '_')}.log"
    cmd = [sys.executable, str(HERE / args.split()[0]), *shlex.split(args)[1:]]
    t = time.perf_counter()
    with log.open("w") as f:
        f.write(f"$ {shlex.join(cmd)}\n")
        f.flush()
        proc = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, cwd=HERE.parent)
        try:
            rc: int | None = proc.wait(timeout=limit)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
            rc = None
            f.write(f"\n[stopped after {limit:.0f} s: its share of the budget]\n")
    return rc, time.perf_counter() - t, log


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--budget", type=float, default=540.0, help="seconds for the whole suite")
    p.add_argument("--out", default=os.environ.get("OUT") or str(HERE / "device_results"))
    p.add_argument("--quick", action="store_true", help="smallest sizes (a check, not figures)")
    p.add_argument("--only", default="", help="comma-separated names from the table")
    p.add_argument("--dry-run", action="store_true", help="print the commands and stop")
    args = p.parse_args(argv)
    names = {n for n, *_ in SUITE}
    only = [s.strip() for s in args.only.split(",") if s.strip()]
    unknown = sorted(set(only) - names)
    if unknown:
        p.error(f"--only: unknown benchmark(s) {unknown}; known: {sorted(names)}")
    suite = [s for s in SUITE if not only or s[0] in only]
    if args.budget <= 0:
        p.error(f"--budget must be > 0 seconds, got {args.budget}")
    total_share = sum(s[3] for s in suite)
    if args.dry_run:  # the shares if every benchmark used all of its own
        for name, full, quick, share in suite:
            limit = args.budget * share / total_share
            print(f"{name:14s} {limit:5.0f} s  python benchmarks/{quick if args.quick else full}")
        return 0

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    device = _device()
    print(f"device: {device}; budget {args.budget:.0f} s; logs in {out}", flush=True)
    rows = []
    for k, (name, full, quick, share) in enumerate(suite):
        left = args.budget - (time.perf_counter() - start)
        if left < 5:
            rows.append((name, "not run (budget spent)", 0.0, "-"))
            continue
        # Its share of what is left, so that time a benchmark did not use goes to the next.
        limit = left * share / sum(s[3] for s in suite[k:])
        print(f"[{name}] up to {limit:.0f} s: python benchmarks/{quick if args.quick else full}")
        rc, seconds, log = _run(name, quick if args.quick else full, limit, out)
        status = "stopped (time share)" if rc is None else ("ok" if rc == 0 else f"exit {rc}")
        rows.append((name, status, seconds, log.name))
        print(f"[{name}] {status} in {seconds:.0f} s", flush=True)
    lines = [
        f"Benchmark suite on {device}{' (--quick: not paper sizes)' if args.quick else ''}, "
        f"{time.perf_counter() - start:.0f} s of a {args.budget:.0f} s budget",
        "",
        "| benchmark | status | seconds | log |",
        "|---|---|--:|---|",
        *(f"| {n} | {s} | {t:.0f} | {log} |" for n, s, t, log in rows),
    ]
    (out / "summary.md").write_text("\n".join(lines) + "\n")
    print("\n" + "\n".join(lines))
    return 0 if all(s == "ok" for _, s, _, _ in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
