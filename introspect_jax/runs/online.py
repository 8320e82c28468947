"""The online introspector on a sequence, as a run (``experiments/introspect_online.py``).

``run(cfg, workdir, sequence=...)`` loads the introspector of the introspection run folder
``workdir`` (:meth:`~introspect_jax.introspection.online.Introspector.load`), feeds the
sequence's frames one at a time (one jitted call per frame: flow, network, regressors), and
writes ``scores.json`` (the score of every frame, the alerts, the warm time per frame) and
``scores.png`` (the scores with the threshold, and the target failure when the run cached it for
this sequence) into ``workdir``. With no sequence it scores the first validation sequence of the
run's built-in forest.

With ``targets`` (``--set targets=true``) the whole target chain runs on the sequence, which
may be one the run never saw (a real recording: EuRoC, TUM, KITTI, ours): every system of the
run (the VO, and the depth CNN and patch regression as fitted on the run's training data, from
its cache), the planner's labels from each system's depth and from the sequence's stereo depth,
the targets (:func:`~introspect_jax.introspection.dataset.sequence_targets_with_run`), written
to ``targets.json``, and ``chain.png``: frames, stereo depth and the VO's depth at four times,
and every system's per-frame target with the introspection score.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from pathlib import Path
from typing import ClassVar

import numpy as np
from tqdm.auto import tqdm

from introspect_jax.configs import Config, check_preset
from introspect_jax.data.formats import open_sequence
from introspect_jax.data.sequence import FirstFrames, sequence_identity
from introspect_jax.geometry.depth import safe_inverse
from introspect_jax.introspection import dataset as D
from introspect_jax.introspection.online import Introspector, describe
from introspect_jax.runs import DATA_ROOT, forest
from introspect_jax.runs.introspection import DATA_FILE


@dataclasses.dataclass(frozen=True)
class OnlineConfig(Config):
    """How to score a sequence with a trained introspector."""

    RANGES: ClassVar[dict[str, str]] = {"threshold": "[0, 1]", "max_frames": ">= 0"}

    # The system whose score raises the alert ("" = the run's first).
    system: str = ""
    # Alert threshold (None = the run's, the paper's 0.5).
    threshold: float | None = None
    # Score at most this many frames (0 = all); with targets, the chain runs on those too.
    max_frames: int = 0
    # Also run every system of the run on the sequence (the VO, and the learned systems as
    # fitted on the run's training data) and compute their targets against the sequence's
    # stereo depth: targets.json and chain.png (a new recording, e.g. EuRoC, needs stereo).
    targets: bool = False

    def __post_init__(self):
        if self.max_frames < 0:
            raise ValueError(f"OnlineConfig.max_frames must be >= 0, got {self.max_frames}")


Config = OnlineConfig


def preset(name: str) -> OnlineConfig:
    """The same scoring for every preset (the preset names the introspection run folder)."""
    check_preset(name)
    return OnlineConfig()


def default_sequence(intro: Introspector, data_root: str | os.PathLike = DATA_ROOT) -> Path:
    """The first validation sequence of the run's built-in forest."""
    root = forest.folder(intro.config.forest, data_root)
    val = root / "val.txt"
    if not val.is_file():
        raise FileNotFoundError(f"no sequence given and {val} does not exist (run the training)")
    return root / val.read_text().split()[0]


def run(
    cfg: OnlineConfig,
    workdir: str | os.PathLike,
    *,
    sequence: str | os.PathLike | None = None,
    data_root: str | os.PathLike = DATA_ROOT,
    progress: bool = True,
) -> dict:
    """Scores ``sequence`` (a sequence folder; None: :func:`default_sequence`) with the
    introspector of the run folder ``workdir``; returns ``scores.json``'s content."""
    run_dir = Path(workdir)
    intro = Introspector.load(run_dir, system=cfg.system or None, threshold=cfg.threshold)
    seq_path = Path(sequence) if sequence else default_sequence(intro, data_root)
    seq = open_sequence(seq_path, require_groundtruth=False)  # scores need no poses
    print(describe(intro), flush=True)
    n = len(seq) if not cfg.max_frames else min(len(seq), cfg.max_frames)
    scores, alerts, times = [], [], []
    for i in tqdm(range(n), desc=f"introspect {seq.name}", disable=not progress):
        rgb = seq.rgb(i)
        t0 = time.perf_counter()
        scores.append(intro.update(rgb))
        times.append(time.perf_counter() - t0)
        if intro.alert:
            alerts.append(i)
    target = None
    cache = run_dir / "cache" / "targets" / intro.system / f"{seq.name}.npz"
    if cache.is_file():  # the run's target of this sequence, if it was made from these data
        t, meta = D.load_targets(cache)
        if meta.get("sequence_id") == sequence_identity(seq):
            target = t["failure"][:n]
    if cfg.targets:
        data_file = run_dir / DATA_FILE  # the run's training sequences
        train = json.loads(data_file.read_text())["train"] if data_file.is_file() else None
        head = FirstFrames(seq, n)  # the frames scored (max_frames), as the chain's input
        chain = D.sequence_targets_with_run(head, run_dir / "cache", intro.config.data, train=train)
        target = chain[intro.system][0]["failure"][:n]
        record = {
            s: {k: [float(x) for x in t[k][:n]] for k in ("failure", "error", "confidence")}
            for s, (t, _) in chain.items()
        }
        if "converged" in chain.get("vo", ({},))[0]:
            record["vo"]["converged"] = [bool(x) for x in chain["vo"][0]["converged"][:n]]
        (run_dir / "targets.json").write_text(json.dumps(record, indent=1, allow_nan=True))
        plot_chain(run_dir / "chain.png", seq, chain, np.asarray(scores), intro.system, n)
    out = {
        "sequence": str(seq_path),
        "system": intro.system,
        "threshold": intro.threshold,
        "scores": [float(s) for s in scores],
        "alerts": alerts,
        "ms_per_frame_warm": float(np.median(times[1:]) * 1e3) if n > 1 else None,
    }
    (run_dir / "scores.json").write_text(json.dumps(out, indent=1))
    plot_scores(run_dir / "scores.png", np.asarray(scores), target, intro.threshold, seq.name)
    return out


def plot_chain(path, seq, chain, scores, system: str, n: int) -> None:
    """Frames, stereo depth and the VO's depth at four times, and every system's per-frame
    failure target with the introspection score, over the first ``n`` frames."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    picks = sorted({0, n // 3, (2 * n) // 3, n - 1})
    vo = chain.get("vo", (None, None))[1]
    rows = 3 if vo is not None else 2
    fig = plt.figure(figsize=(3 * len(picks), 2.2 * rows + 2.6))
    grid = fig.add_gridspec(rows + 1, len(picks), height_ratios=[1] * rows + [1.3])
    for c, i in enumerate(picks):
        st = seq.stereo_depth(i)
        images = [
            (seq.grey(i), "gray", f"frame {i}"),
            (safe_inverse(st), "magma", "stereo 1/depth"),
        ]
        if vo is not None:
            images.append((vo.idepth[i], "magma", "VO 1/depth"))
        vmax = float(np.percentile(images[1][0][images[1][0] > 0], 98)) if (st > 0).any() else 1
        for r, (img, cmap, title) in enumerate(images):
            ax = fig.add_subplot(grid[r, c])
            ax.imshow(img, cmap=cmap, vmin=0, vmax=None if r == 0 else vmax)
            ax.set_title(title, fontsize=8)
            ax.axis("off")
    ax = fig.add_subplot(grid[rows, :])
    for s, (t, _) in chain.items():
        ax.plot(t["failure"][:n], label=f"{s} target failure")
    ax.plot(scores[:n], "k--", label=f"introspection score ({system})")
    ax.set_xlabel("frame")
    ax.set_ylim(-0.02, 1.02)
    ax.legend(fontsize=7, ncol=2)
    ax.set_title(f"{seq.name}: targets against stereo depth, and the score", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def plot_scores(path, scores, target, threshold, name) -> None:
    """The score per frame with the threshold (and the target failure, when known)."""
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
