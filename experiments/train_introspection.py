"""The main job: learn to predict the perception's failures, and measure it (paper §III, §V).

    python experiments/train_introspection.py                    # built-in forest, ~15 CPU min
    python experiments/train_introspection.py --config smoke     # seconds
    python experiments/train_introspection.py --config paper \\
        --train /data/bird/seq_00 /data/bird/seq_01 ... --val /data/bird/seq_50 ... \\
        --imagenet-weights bvlc_alexnet.npy --temporal-weights checkpoints/pretrain_flow/paper

With no sequence flags it writes (or reuses) the built-in forest dataset under --data-root.
Sequences are folders in our format, TUM RGB-D or KITTI odometry (with stereo depth: KITTI's
stereo pair, our format's stereo_depth/; TUM has none, so its targets need stereo_depth/
added). The temporal stack starts from pretrain_flow.py's output: --temporal-weights, or the
default pretrain_flow run folder of the same config when it exists (--no-temporal-weights to
start from scratch). Writes metrics.json, efr.png, TensorBoard logs (tb/), the checkpoints and
introspector.msgpack/.json into --workdir (default checkpoints/introspection/<config>);
run it again with the same --workdir to resume.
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
from introspect_jax.models.weights import TEMPORAL_STACK_FILE, WeightFileError
from introspect_jax.runs.introspection import (
    IntrospectionConfig,
    preset,
    run_introspection,
    summary_table,
    temporal_init,
)


def _sequences(parser, flag: str, paths: list[str]):
    from introspect_jax.data.formats import open_sequences

    try:
        return open_sequences(paths)
    except (FileNotFoundError, ValueError) as e:
        parser.error(f"{flag}: {e}")


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_config_args(parser)
    add_distributed_args(parser)
    parser.add_argument("--train", nargs="+", default=[], help="training sequence folders")
    parser.add_argument("--val", nargs="+", default=[], help="validation sequence folders")
    parser.add_argument(
        "--data-root",
        default=os.path.join("checkpoints", "data", "forest"),
        help="where the built-in forest dataset is written (or reused)",
    )
    parser.add_argument("--imagenet-weights", default="", help="spatial conv1-5 (.npy/.pth/.npz)")
    parser.add_argument("--imagenet-layout", default="caffe", choices=("caffe", "torchvision"))
    parser.add_argument("--temporal-weights", default="", help="pretrain_flow.py run folder")
    parser.add_argument("--no-temporal-weights", action="store_true")
    args = parser.parse_args(argv)
    init_distributed(args)  # several processes: before any JAX work
    cfg = resolve_config(args, IntrospectionConfig, preset)
    if bool(args.train) != bool(args.val):
        parser.error("--train and --val go together")
    train = _sequences(parser, "--train", args.train) if args.train else None
    val = _sequences(parser, "--val", args.val) if args.val else None
    for flag in ("imagenet_weights", "temporal_weights"):
        p = getattr(args, flag)
        if p and not os.path.exists(p):
            parser.error(f"--{flag.replace('_', '-')}: no such file or folder: {p}")
    temporal, required = args.temporal_weights, True
    if not temporal and not args.no_temporal_weights:
        default = default_workdir("pretrain_flow", args.preset)
        if os.path.isfile(os.path.join(default, TEMPORAL_STACK_FILE)):
            temporal, required = default, False
            print(f"temporal stack from {default} (pretrain_flow.py)", file=sys.stderr)
    if temporal and required:
        try:
            temporal_init(temporal, cfg)
        except WeightFileError as e:
            parser.error(f"--temporal-weights: {e}")
    workdir = args.workdir or default_workdir("introspection", args.preset)
    results = run_introspection(
        cfg,
        workdir,
        train_sequences=train,
        val_sequences=val,
        data_root=args.data_root,
        imagenet_weights=args.imagenet_weights,
        imagenet_layout=args.imagenet_layout,
        temporal_weights=temporal,
        temporal_required=required,
        progress=not args.no_progress,
    )
    print(summary_table(results))
    print(json.dumps({"workdir": workdir, "metrics": os.path.join(workdir, "metrics.json")}))
    return results


if __name__ == "__main__":
    sys.exit(main() and 0)
