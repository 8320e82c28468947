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

import json
import os
import sys

from introspect_jax.cli import main_guard, make_parser, setup
from introspect_jax.runs import pretrain


def main(argv: list[str] | None = None) -> dict:
    parser = make_parser(__doc__, data=True)
    for name, videos, splits in (
        ("ucf101", "UCF-101 video", "ucfTrainTestlist"),
        ("hmdb51", "HMDB-51 video", "testTrainMulti_7030_splits"),
    ):
        parser.add_argument(f"--{name}-root", default="", help=f"the {videos} folder")
        parser.add_argument(f"--{name}-splits", default="", help=f"the {splits} folder")
    parser.add_argument("--split", type=int, choices=(1, 2, 3), default=None, help="split (1)")
    parser.add_argument("--flow-store", default="", help="flow store root (one folder per dataset)")
    args, cfg, workdir = setup(parser, argv, pretrain.Config, pretrain.preset, "pretrain_flow")
    if args.split is not None:
        cfg = cfg.replace(split=args.split)
    datasets = {}
    for name in pretrain.DATASETS:
        root, splits = getattr(args, f"{name}_root"), getattr(args, f"{name}_splits")
        if bool(root) != bool(splits):
            parser.error(f"--{name}-root and --{name}-splits go together")
        for flag, p in ((f"--{name}-root", root), (f"--{name}-splits", splits)):
            if p and not os.path.isdir(p):
                parser.error(f"{flag}: no such folder: {p}")
        if root:
            datasets[name] = pretrain.DatasetPaths(videos=root, splits=splits)
    _, result = pretrain.run(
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
    sys.exit(main_guard(main))
