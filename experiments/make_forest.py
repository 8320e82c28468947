"""Writes a simulated forest dataset (stereo MAV flights, exact + SGBM depth, camera effects).

Examples:
  python experiments/make_forest.py                        # the demo forest, a few minutes
  python experiments/make_forest.py --config paper         # 70 x 1000 frames at 320x240
  python experiments/make_forest.py --set num_sequences=12 --set image_size=[640,480]
  python experiments/make_forest.py --set 'presets=["winter"]' --set effects=false
  python experiments/make_forest.py --samples docs/images   # the docs' sample images

The presets are the forests of train_introspection.py's presets, written to the same default
folder (<data-root>/forest/<config>, or forest/custom_<hash> for another config), so the
introspection run finds them written. Run it again after an interruption: finished sequences
are skipped, a half-written one is redone. The split is contiguous by sequence (train.txt,
val.txt, test.txt); see docs/data.md for the format.
"""

from __future__ import annotations

import sys

from introspect_jax.cli import main_guard, make_parser, setup
from introspect_jax.runs import forest


def main(argv: list[str] | None = None) -> int:
    parser = make_parser(__doc__, data=True, extra_presets=forest.EXTRA_PRESETS)
    parser.add_argument(
        "--samples", metavar="DIR", help="write the documentation's sample images into DIR"
    )
    args, cfg, workdir = setup(parser, argv, forest.Config, forest.preset, None)
    if args.samples:
        from introspect_jax.world.samples import write_sample_images

        for path in write_sample_images(args.samples):
            print(path)
        return 0
    workdir = workdir or str(forest.folder(cfg, args.data_root))
    info = forest.run(cfg, workdir, progress=not args.no_progress)
    n = {k: sum(e["split"] == k for e in info["sequences"]) for k in ("train", "val", "test")}
    print(
        f"{workdir}: {len(info['sequences'])} sequences ({n['train']} train, {n['val']} val, "
        f"{n['test']} test), {info['skipped']} already there"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main_guard(main))
