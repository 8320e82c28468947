"""Writes a simulated forest dataset (stereo MAV flights, exact + SGBM depth, camera effects).

Examples:
  python experiments/make_forest.py                        # small default dataset, minutes
  python experiments/make_forest.py --out data_out/big --sequences 60 --frames 1000
  python experiments/make_forest.py --presets winter --size 640x480 --no-effects
  python experiments/make_forest.py --set num_frames=200 --set val_fraction=0.2
  python experiments/make_forest.py --samples docs/images   # the README's sample images

Run it again after an interruption: finished sequences are skipped, a half-written one is redone.
The split is contiguous by sequence (train.txt / val.txt); see docs/world.md for the format.
"""

from __future__ import annotations

import argparse
import sys

from introspect_jax.configs import override
from introspect_jax.world.dataset import DatasetConfig, write_dataset


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--out", default="data_out/forest", help="dataset folder (default %(default)s)")
    p.add_argument("--sequences", type=int, default=None, help="number of sequences (default 6)")
    p.add_argument("--frames", type=int, default=None, help="frames per sequence (default 80)")
    p.add_argument("--size", default=None, help="WxH, e.g. 640x480 (default 320x240)")
    p.add_argument(
        "--presets",
        default=None,
        help="comma-separated forest presets, cycled (default "
        "summer,winter,high_density,low_density)",
    )
    p.add_argument("--val-fraction", type=float, default=None, help="default 1/3")
    p.add_argument("--seed", type=int, default=None, help="base seed (default 0)")
    p.add_argument("--no-stereo", action="store_true", help="skip SGBM stereo depth")
    p.add_argument("--no-effects", action="store_true", help="clean renders, no camera effects")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override any DatasetConfig field",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--samples",
        metavar="DIR",
        default=None,
        help="write the documentation's sample images into DIR and exit",
    )
    args = p.parse_args(argv)
    if args.samples:
        from introspect_jax.world.samples import write_sample_images

        for path in write_sample_images(args.samples):
            print(path)
        return 0

    cfg = DatasetConfig()
    changes = {}
    if args.sequences is not None:
        changes["num_sequences"] = args.sequences
    if args.frames is not None:
        changes["num_frames"] = args.frames
    if args.size:
        try:
            w, h = (int(x) for x in args.size.lower().split("x"))
        except ValueError:
            p.error(f"--size expects WxH, got {args.size!r}")
        changes["image_size"] = (w, h)
    if args.presets:
        changes["presets"] = tuple(s.strip() for s in args.presets.split(",") if s.strip())
    if args.val_fraction is not None:
        changes["val_fraction"] = args.val_fraction
    if args.seed is not None:
        changes["seed"] = args.seed
    if args.no_stereo:
        changes["stereo"] = False
    if args.no_effects:
        changes["effects"] = False
    try:
        cfg = override(cfg.replace(**changes), args.set)
    except ValueError as e:
        p.error(str(e))
    info = write_dataset(args.out, cfg, progress=not args.no_progress)
    n_train = sum(e["split"] == "train" for e in info["sequences"])
    print(
        f"{args.out}: {len(info['sequences'])} sequences ({n_train} train, "
        f"{len(info['sequences']) - n_train} val), {info['skipped']} already there"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
