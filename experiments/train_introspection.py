"""The main job: learn to predict the perception's failures, and measure it (paper §III, §V).

    python experiments/train_introspection.py                    # built-in forest, ~15 CPU min
    python experiments/train_introspection.py --config smoke     # seconds
    python experiments/train_introspection.py --config eval      # the docs' figures, < 1 h
    python experiments/train_introspection.py --config paper \\
        --train /data/bird/seq_00 ... --val /data/bird/seq_40 ... --test /data/bird/seq_50 ... \\
        --imagenet-weights bvlc_alexnet.npy --temporal-weights checkpoints/pretrain_flow/paper

With no sequence flags it writes (or reuses) the built-in forest dataset under --data-root
(forest/<config>, the same as make_forest.py's). Sequences are folders in our format, TUM RGB-D,
KITTI odometry or EuRoC / ASL, split by sequence: the network trains on --train, every choice
(C, the score's calibration, the combination with the confidence) is made on --val, and the
figures are measured once on --test. The targets need stereo depth (KITTI's and EuRoC's
rectified pairs, our format's stereo_depth/; TUM has none, so its targets need stereo_depth/
added). The temporal stack starts from
pretrain_flow.py's output: --temporal-weights, or the default pretrain_flow run folder of the
same config when it exists (--no-temporal-weights to start from scratch). Writes metrics.json,
efr.png, reliability.png, TensorBoard logs (tb/), the checkpoints and introspector.msgpack/.json into --workdir
(default checkpoints/introspection/<config>); run it again with the same --workdir to resume.
"""

from __future__ import annotations

import json
import os
import sys

from introspect_jax.cli import main_guard, make_parser, setup
from introspect_jax.data.formats import open_sequences
from introspect_jax.models.weights import WeightFileError
from introspect_jax.runs import forest, introspection


def main(argv: list[str] | None = None) -> dict:
    parser = make_parser(__doc__, data=True, extra_presets=forest.EXTRA_PRESETS)
    parser.add_argument("--train", nargs="+", default=[], help="training sequence folders")
    parser.add_argument("--val", nargs="+", default=[], help="validation sequence folders")
    parser.add_argument("--test", nargs="+", default=[], help="test sequence folders")
    parser.add_argument(
        "--skip-bad", action="store_true", help="skip (and list) sequences that cannot be read"
    )
    parser.add_argument("--imagenet-weights", default="", help="spatial conv1-5 (.npy/.pth/.npz)")
    parser.add_argument("--imagenet-layout", default="caffe", choices=("caffe", "torchvision"))
    parser.add_argument("--temporal-weights", default="", help="pretrain_flow.py run folder")
    parser.add_argument("--no-temporal-weights", action="store_true")
    args, cfg, workdir = setup(
        parser, argv, introspection.Config, introspection.preset, "introspection"
    )
    if len({bool(args.train), bool(args.val), bool(args.test)}) > 1:
        parser.error("--train, --val and --test go together")
    split = {}
    for flag in ("train", "val", "test"):
        try:
            split[flag] = (
                open_sequences(getattr(args, flag), skip_bad=args.skip_bad) if args.train else None
            )
        except (FileNotFoundError, ValueError) as e:
            parser.error(f"--{flag}: {e}")
    for flag in ("imagenet_weights", "temporal_weights"):
        p = getattr(args, flag)
        if p and not os.path.exists(p):
            parser.error(f"--{flag.replace('_', '-')}: no such file or folder: {p}")
    temporal, required = introspection.temporal_source(
        args.temporal_weights, args.preset, disabled=args.no_temporal_weights
    )
    if temporal and required:
        try:
            introspection.temporal_init(temporal, cfg)
        except WeightFileError as e:
            parser.error(f"--temporal-weights: {e}")
    run = introspection.run_seeds if cfg.seeds else introspection.run
    results = run(
        cfg,
        workdir,
        train_sequences=split["train"],
        val_sequences=split["val"],
        test_sequences=split["test"],
        data_dir=forest.folder(cfg.forest, args.data_root),
        imagenet_weights=args.imagenet_weights,
        imagenet_layout=args.imagenet_layout,
        temporal_weights=temporal,
        temporal_required=required,
        progress=not args.no_progress,
    )
    print(introspection.summary_table(results))
    print(json.dumps({"workdir": workdir, "metrics": os.path.join(workdir, "metrics.json")}))
    return results


if __name__ == "__main__":
    sys.exit(main_guard(main))
