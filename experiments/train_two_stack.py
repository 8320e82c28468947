"""Train the two-stack AlexNet on the built-in synthetic motion data (or resume a run).

    python experiments/train_two_stack.py                      # demo preset, a few CPU minutes
    python experiments/train_two_stack.py --config smoke       # seconds
    python experiments/train_two_stack.py --config paper --spatial-weights bvlc_alexnet.npy

Writes checkpoints, config.json, TensorBoard logs (tb/) and metrics.jsonl to --workdir
(default checkpoints/two_stack/<preset>); run it again with the same --workdir to resume.
"""

from __future__ import annotations

import json
import sys

from introspect_jax.cli import main_guard, make_parser, setup
from introspect_jax.runs import two_stack


def main(argv: list[str] | None = None) -> dict:
    parser = make_parser(__doc__)
    parser.add_argument(
        "--spatial-weights",
        default="",
        help="ImageNet AlexNet weights for the spatial conv1-5 (.npy/.pth/.npz)",
    )
    parser.add_argument(
        "--spatial-weights-layout", default="", choices=["", "caffe", "torchvision"]
    )
    args, cfg, workdir = setup(parser, argv, two_stack.Config, two_stack.preset, "two_stack")
    if args.spatial_weights:
        cfg = cfg.replace(spatial_weights=args.spatial_weights)
    if args.spatial_weights_layout:
        cfg = cfg.replace(spatial_weights_layout=args.spatial_weights_layout)
    _, metrics = two_stack.run(cfg, workdir, progress=not args.no_progress)
    print(json.dumps({"workdir": workdir, "eval": metrics}, indent=2))
    return metrics


if __name__ == "__main__":
    sys.exit(main_guard(main))
