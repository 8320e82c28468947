"""The online introspector on a sequence: a failure score for every frame, alerts above 0.5.

    python experiments/introspect_online.py                          # demo run, built-in val seq
    python experiments/introspect_online.py --workdir checkpoints/introspection/paper \\
        --sequence /data/tum/rgbd_dataset_freiburg1_desk --set system=vo --set threshold=0.5

Loads the introspector of the train_introspection.py run folder --workdir (default
checkpoints/introspection/<config>), feeds the sequence's frames one at a time (one jitted call
per frame: flow + network + regressors), prints the frames that raise an alert, and writes
scores.png (score per frame with the threshold, and the target failure when the run cached it
for this sequence) and scores.json into the run folder.
"""

from __future__ import annotations

import sys

from introspect_jax.cli import main_guard, make_parser, setup
from introspect_jax.runs import online


def main(argv: list[str] | None = None) -> dict:
    parser = make_parser(__doc__, data=True)
    parser.add_argument("--sequence", default="", help="a sequence folder (default: first val one)")
    args, cfg, workdir = setup(
        parser, argv, online.Config, online.preset, "introspection", writes=False
    )
    try:
        out = online.run(
            cfg,
            workdir,
            sequence=args.sequence or None,
            data_root=args.data_root,
            progress=not args.no_progress,
        )
    except (FileNotFoundError, ValueError) as e:
        parser.error(str(e))
    alerts, n = out["alerts"], len(out["scores"])
    print(f"{len(alerts)} alerts in {n} frames: {alerts[:20]}{' ...' if len(alerts) > 20 else ''}")
    if out["ms_per_frame_warm"] is not None:
        print(f"{out['ms_per_frame_warm']:.1f} ms per frame (warm)")
    return out


if __name__ == "__main__":
    sys.exit(main_guard(main))
