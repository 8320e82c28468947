"""Extracts optical flow of a folder of videos (or of sequences) into a resumable flow store.

Examples:
  python experiments/extract_flow.py                      # built-in demo clips
  python experiments/extract_flow.py --input UCF-101 --workdir flow/ucf101 --set workers=4
  python experiments/extract_flow.py --input clips --set method=dis --set fmt=png
  python experiments/extract_flow.py --input clips --set tvl1.iterations=10 --set size=[320,240]
  python experiments/extract_flow.py --sequences data/forest --workdir flow/forest

The store goes to --workdir (default <data-root>/flow_store, or flow_store_demo for the demo
clips). Run it again after an interruption: finished videos are skipped, a half-written one is
redone. Several processes (e.g. one per host, --coordinator-address/--num-processes/
--process-id or the JAX_* / SLURM variables) split the videos between them and write the same
store. Exit status 1 when some video failed (all are listed at the end and in failures.json).
"""

from __future__ import annotations

import sys

from introspect_jax import parallel
from introspect_jax.cli import main_guard, make_parser, setup
from introspect_jax.data.formats import open_sequences
from introspect_jax.runs import extract_flow


def main(argv: list[str] | None = None) -> int:
    parser = make_parser(__doc__, data=True)
    parser.add_argument("--input", help="folder of videos (recursive) or one video")
    parser.add_argument(
        "--sequences",
        nargs="+",
        default=None,
        help="sequence folders (ours, TUM RGB-D, KITTI), or folders holding them",
    )
    parser.add_argument(
        "--skip-bad", action="store_true", help="skip (and list) sequences that cannot be read"
    )
    args, cfg, workdir = setup(parser, argv, extract_flow.Config, extract_flow.preset, None)
    if args.input and args.sequences:
        parser.error("give --input (videos) or --sequences, not both")
    source = args.input or None
    if args.sequences:
        try:
            source = open_sequences(  # flow needs no poses
                args.sequences, skip_bad=args.skip_bad, require_groundtruth=False
            )
        except (FileNotFoundError, ValueError) as e:
            parser.error(f"--sequences: {e}")
    if not workdir:
        workdir = str(extract_flow.default_store(args.data_root, builtin=source is None))
    report = extract_flow.run(cfg, workdir, source=source, progress=not args.no_progress)
    if parallel.is_main_process():
        print(report.summary())
    return 1 if report.failed else 0


if __name__ == "__main__":
    sys.exit(main_guard(main))
