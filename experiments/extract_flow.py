"""Extracts optical flow of a folder of videos into a resumable flow store.

Examples:
  python experiments/extract_flow.py                      # built-in demo clips
  python experiments/extract_flow.py --input UCF-101 --output flow/ucf101 --workers 4
  python experiments/extract_flow.py --input clips --method dis --format png
  python experiments/extract_flow.py --input clips --set tvl1.iterations=10
  python experiments/extract_flow.py --sequences data/forest --output flow/forest

Run it again after an interruption: finished videos are skipped, a half-written one is redone.
Several processes (e.g. one per host, --coordinator-address/--num-processes/--process-id or
the JAX_* / SLURM variables) split the videos between them and write the same store.
Exit status 1 when some video failed (all are listed at the end and in failures.json).
"""

from __future__ import annotations

import argparse
import sys

import jax

from introspect_jax.cli import add_distributed_args, init_distributed
from introspect_jax.configs import override
from introspect_jax.data.flow_store import ExtractConfig, demo_sequences, extract_flow_store
from introspect_jax.data.formats import open_sequences


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument(
        "--input", help="folder of videos (recursive) or one video; default: built-in demo clips"
    )
    p.add_argument(
        "--sequences",
        nargs="+",
        default=None,
        help="sequence folders (ours, TUM RGB-D, KITTI), or folders holding them, instead of "
        "--input",
    )
    p.add_argument(
        "--output", default=None, help="flow store root (default checkpoints/flow_store[_demo])"
    )
    p.add_argument("--method", default="tvl1", choices=("tvl1", "dis", "farneback"))
    p.add_argument("--format", default="jpg", choices=("jpg", "png"))
    p.add_argument("--bound", type=float, default=20.0, help="clipping bound, pixels")
    p.add_argument("--quality", type=int, default=95, help="JPEG quality")
    p.add_argument("--batch-size", type=int, default=8, help="pairs per device call")
    p.add_argument("--workers", type=int, default=2, help="decoding processes (0 = none)")
    p.add_argument("--max-frames", type=int, default=None, help="frames per video at most")
    p.add_argument("--size", default=None, help="resize frames to WxH first, e.g. 320x240")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override any ExtractConfig field, e.g. tvl1.iterations=10",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_distributed_args(p)
    args = p.parse_args(argv)
    init_distributed(args)  # several processes split the videos between them

    size = None
    if args.size:
        try:
            w, h = (int(v) for v in args.size.lower().split("x"))
        except ValueError:
            p.error(f"--size expects WxH, e.g. 320x240, got {args.size!r}")
        size = (w, h)
    config = ExtractConfig(
        method=args.method,
        fmt=args.format,
        bound=args.bound,
        quality=args.quality,
        batch_size=args.batch_size,
        workers=args.workers,
        max_frames=args.max_frames,
        size=size,
    )
    config = override(config, args.set)
    if args.input and args.sequences:
        p.error("give --input (videos) or --sequences, not both")
    if args.sequences:
        source = open_sequences(args.sequences)
    else:
        source = args.input if args.input else demo_sequences()
    real = args.input or args.sequences
    out = args.output or ("checkpoints/flow_store" if real else "checkpoints/flow_store_demo")
    report = extract_flow_store(source, out, config, progress=not args.no_progress)
    if jax.process_index() == 0:
        print(report.summary())
    return 1 if report.failed else 0


if __name__ == "__main__":
    sys.exit(main())
