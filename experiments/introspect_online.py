"""The online introspector on a sequence: a failure score for every frame, alerts above 0.5.

    python experiments/introspect_online.py                          # demo run, built-in val seq
    python experiments/introspect_online.py --run checkpoints/introspection/paper \\
        --sequence /data/tum/rgbd_dataset_freiburg1_desk --system vo --threshold 0.5

Loads the run's introspector (train_introspection.py writes it), feeds the sequence's frames
one at a time (one jitted call per frame: flow + network + regressors), prints the frames that
raise an alert, and writes scores.png (score per frame with the threshold, and the target
failure when the run cached it for this sequence) and scores.json into the run folder.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from introspect_jax.introspection.online import Introspector, describe


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--run", default=os.path.join("checkpoints", "introspection", "demo"))
    p.add_argument("--sequence", default="", help="a sequence folder (default: first val one)")
    p.add_argument("--data-root", default=os.path.join("checkpoints", "data", "forest"))
    p.add_argument("--system", default="", help="the system whose score alerts (default: first)")
    p.add_argument("--threshold", type=float, default=None)
    p.add_argument("--max-frames", type=int, default=0)
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    try:
        intro = Introspector.load(args.run, system=args.system or None, threshold=args.threshold)
    except (FileNotFoundError, ValueError) as e:
        p.error(str(e))
    from introspect_jax.data.formats import open_sequence

    if args.sequence:
        seq_path = Path(args.sequence)
    else:
        val = Path(args.data_root) / "val.txt"
        if not val.is_file():
            p.error(f"--sequence not given and {val} does not exist (run train_introspection.py)")
        seq_path = Path(args.data_root) / val.read_text().split()[0]
    try:
        seq = open_sequence(seq_path)
    except (FileNotFoundError, ValueError) as e:
        p.error(f"--sequence: {e}")
    print(describe(intro), file=sys.stderr)
    n = len(seq) if not args.max_frames else min(len(seq), args.max_frames)
    scores, alerts, times = [], [], []
    for i in tqdm(range(n), desc=f"introspect {seq.name}", disable=args.no_progress):
        rgb = seq.rgb(i)
        t0 = time.perf_counter()
        scores.append(intro.update(rgb))
        times.append(time.perf_counter() - t0)
        if intro.alert:
            alerts.append(i)
    target = None
    cache = Path(args.run) / "cache" / "targets" / intro.system / f"{seq.name}.npz"
    if cache.is_file():
        with np.load(cache) as z:
            target = z["failure"][:n]
    out = {
        "sequence": str(seq_path),
        "system": intro.system,
        "threshold": intro.threshold,
        "scores": [float(s) for s in scores],
        "alerts": alerts,
        "ms_per_frame_warm": float(np.median(times[1:]) * 1e3) if n > 1 else None,
    }
    (Path(args.run) / "scores.json").write_text(json.dumps(out, indent=1))
    _plot(Path(args.run) / "scores.png", np.asarray(scores), target, intro.threshold, seq.name)
    print(f"{len(alerts)} alerts in {n} frames: {alerts[:20]}{' ...' if len(alerts) > 20 else ''}")
    print(f"{out['ms_per_frame_warm']:.1f} ms per frame (warm)" if n > 1 else "")
    return out


def _plot(path, scores, target, threshold, name):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 3))
    ax.plot(scores, label="introspection score", color="tab:blue")
    if target is not None:
        ax.plot(target, label="target failure 1 - y", color="tab:red", alpha=0.6)
    ax.axhline(threshold, color="0.3", ls="--", lw=1, label="alert threshold")
    ax.set_xlabel("frame")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(name)
    ax.legend(fontsize=8, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main() and 0)
