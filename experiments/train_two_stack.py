"""Train the two-stack AlexNet on the built-in synthetic motion data (or resume a run).

    python experiments/train_two_stack.py                      # demo preset, a few CPU minutes
    python experiments/train_two_stack.py --preset smoke       # seconds
    python experiments/train_two_stack.py --preset paper --spatial-weights bvlc_alexnet.npy

Writes checkpoints, config.json, TensorBoard logs (tb/) and metrics.jsonl to --workdir
(default checkpoints/two_stack/<preset>); run it again with the same --workdir to resume.
"""

from __future__ import annotations

import argparse
import json
import sys

from introspect_jax.cli import (
    add_config_args,
    add_distributed_args,
    default_workdir,
    init_distributed,
    resolve_config,
)
from introspect_jax.runs.two_stack import TwoStackTrainConfig, preset, train_two_stack


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_config_args(parser)
    add_distributed_args(parser)
    parser.add_argument(
        "--spatial-weights",
        default="",
        help="ImageNet AlexNet weights for the spatial conv1-5 (.npy/.pth/.npz)",
    )
    parser.add_argument(
        "--spatial-weights-layout", default="", choices=["", "caffe", "torchvision"]
    )
    args = parser.parse_args(argv)
    init_distributed(args)  # several processes: before any JAX work
    cfg = resolve_config(args, TwoStackTrainConfig, preset)
    if args.spatial_weights:
        cfg = cfg.replace(spatial_weights=args.spatial_weights)
    if args.spatial_weights_layout:
        cfg = cfg.replace(spatial_weights_layout=args.spatial_weights_layout)
    workdir = args.workdir or default_workdir("two_stack", args.preset)
    _, metrics = train_two_stack(cfg, workdir, progress=not args.no_progress)
    print(json.dumps({"workdir": workdir, "eval": metrics}, indent=2))
    return metrics


if __name__ == "__main__":
    sys.exit(main() and 0)
