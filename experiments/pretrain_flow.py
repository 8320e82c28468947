"""Multi-task pretraining of the temporal stack on UCF-101 and HMDB-51 (or the built-in data).

    python experiments/pretrain_flow.py                          # built-in data, ~10 CPU minutes
    python experiments/pretrain_flow.py --config smoke           # seconds
    python experiments/pretrain_flow.py --config paper \\
        --ucf101-root /data/UCF-101 --ucf101-splits /data/ucfTrainTestlist \\
        --hmdb51-root /data/hmdb51 --hmdb51-splits /data/testTrainMulti_7030_splits \\
        --flow-store /fast/flow_store --split 1

With no dataset flags it writes the built-in action dataset (procedural motion clips in the
exact UCF-101 / HMDB-51 layouts, XVID .avi, official split formats) under --data-root and uses
it through the same code path. Flow is extracted into the flow store on first use (resumable).
Writes checkpoints, TensorBoard logs (tb/), metrics.jsonl, eval.json and the temporal-stack
parameters (temporal_stack.msgpack / .json, read by train_introspection.py) into --workdir
(default checkpoints/pretrain_flow/<config>); run it again with the same --workdir to resume.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

from introspect_jax.cli import (
    add_config_args,
    add_distributed_args,
    default_workdir,
    init_distributed,
    resolve_config,
)
from introspect_jax.runs.pretrain import (
    DEFAULT_DATA_ROOT,
    DatasetPaths,
    PretrainConfig,
    preset,
    run_pretraining,
)


def _dataset(parser, name: str, root: str, splits: str):
    if not root and not splits:
        return None
    if not root or not splits:
        parser.error(f"--{name}-root and --{name}-splits go together")
    for flag, p in ((f"--{name}-root", root), (f"--{name}-splits", splits)):
        if not os.path.isdir(p):
            parser.error(f"{flag}: no such folder: {p}")
    return DatasetPaths(videos=root, splits=splits)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_config_args(parser)
    add_distributed_args(parser)
    parser.add_argument("--ucf101-root", default="", help="the UCF-101 video folder")
    parser.add_argument("--ucf101-splits", default="", help="the ucfTrainTestlist folder")
    parser.add_argument("--hmdb51-root", default="", help="the HMDB-51 video folder")
    parser.add_argument("--hmdb51-splits", default="", help="the testTrainMulti_7030_splits folder")
    parser.add_argument("--split", type=int, choices=(1, 2, 3), default=None, help="split (1)")
    parser.add_argument("--flow-store", default="", help="flow store root (one folder per dataset)")
    parser.add_argument(
        "--data-root", default=DEFAULT_DATA_ROOT, help="built-in data and default flow store"
    )
    args = parser.parse_args(argv)
    init_distributed(args)  # several processes: before any JAX work
    cfg = resolve_config(args, PretrainConfig, preset)
    if args.split is not None:
        cfg = cfg.replace(split=args.split)
    datasets = {}
    for name in ("ucf101", "hmdb51"):
        d = _dataset(parser, name, getattr(args, f"{name}_root"), getattr(args, f"{name}_splits"))
        if d is not None:
            datasets[name] = d
    workdir = args.workdir or default_workdir("pretrain_flow", args.preset)
    _, result = run_pretraining(
        cfg,
        workdir,
        datasets=datasets or None,
        flow_store=args.flow_store or None,
        data_root=args.data_root,
        progress=not args.no_progress,
    )
    print(json.dumps({"workdir": workdir, "eval": result}, indent=2))
    return result


if __name__ == "__main__":
    sys.exit(main() and 0)
