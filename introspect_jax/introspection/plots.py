"""Figures of the introspection evaluation (matplotlib, written as PNG)."""

from __future__ import annotations

import os
from collections.abc import Mapping

import numpy as np

TITLES = {
    "vo": "(a) Direct VO",
    "depth_cnn": "(b) Depth CNN",
    "patch_regression": "(c) Non-linear regression",
}
STYLES = {
    "introspection": dict(color="tab:blue", lw=2.2, label="introspection (ours)"),
    "confidence": dict(color="tab:orange", lw=1.8, label="confidence (depth variance)"),
    "combination": dict(color="tab:purple", lw=1.4, label="introspection + confidence"),
    "oracle": dict(color="tab:green", lw=1.4, ls="--", label="oracle"),
    "chance": dict(color="0.4", lw=1.4, ls=":", label="chance"),
}


YLABELS = {
    "task": "mean task error 1 - y of the rest",
    "safety": "mean missed-obstacle share of the rest",
    "depth": "mean inverse-depth error of the rest (1/m)",
}


def plot_efr(
    path: str | os.PathLike, curves: Mapping[str, Mapping[str, Mapping[str, tuple]]]
) -> None:
    """The paper's Fig. 5: one panel per perception system, error vs failure rate; one row per
    error (the task error the model learns, the depth error the paper plots).

    Args:
      path: PNG file to write.
      curves: ``{error: {system: {name: (failure_rate (P,), mean_error (P,)[, low (P,),
        high (P,)])}}}`` with names among ``introspection``, ``confidence``, ``combination``,
        ``oracle``, ``chance``; ``low``/``high`` (an interval, e.g. a bootstrap's) are drawn
        as a band.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = list(curves)
    cols = max(len(v) for v in curves.values())
    fig, axes = plt.subplots(len(rows), cols, figsize=(4.2 * cols, 3.4 * len(rows)), squeeze=False)
    for r, error in enumerate(rows):
        for ax, (system, by_name) in zip(axes[r], curves[error].items(), strict=False):
            for name in ("chance", "oracle", "combination", "confidence", "introspection"):
                if name in by_name:
                    fr, err, *band = by_name[name]
                    ax.plot(np.asarray(fr), np.asarray(err), **STYLES[name])
                    if band:
                        c = STYLES[name]["color"]
                        ax.fill_between(np.asarray(fr), band[0], band[1], color=c, alpha=0.15)
            ax.set_title(f"{TITLES.get(system, system)}: {error} error")
            ax.set_xlabel("failure rate (fraction of frames rejected)")
            ax.set_ylabel(YLABELS.get(error, "mean error of the rest"))
            ax.set_xlim(0, 1)
            ax.grid(alpha=0.3)
    axes[0][0].legend(loc="lower left", fontsize=8)
    fig.tight_layout()
    fig.savefig(os.fspath(path), dpi=100)
    plt.close(fig)


def plot_reliability(
    path: str | os.PathLike, rows: Mapping[str, Mapping[str, Mapping[str, list]]]
) -> None:
    """Reliability diagram: per system, the observed frequency of the failure event against
    the mean calibrated score in each score bin, for each split (validation: where the map was
    fitted, out of fold; test: held out), marker area by frame count.

    Args:
      rows: ``{system: {split: {"score", "frequency", "frames"}}}`` (``evaluation.reliability``).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(rows), figsize=(4.0 * len(rows), 3.8), squeeze=False)
    colours = {"validation": "tab:orange", "test": "tab:blue"}
    for ax, (system, by_split) in zip(axes[0], rows.items(), strict=True):
        ax.plot([0, 1], [0, 1], color="0.5", ls=":", lw=1, label="calibrated")
        for split, r in by_split.items():
            n = np.asarray(r["frames"], float)
            ax.plot(r["score"], r["frequency"], "-", color=colours.get(split), lw=1)
            ax.scatter(
                r["score"], r["frequency"], s=10 + 200 * n / max(n.sum(), 1),
                color=colours.get(split), label=split,
            )  # fmt: skip
        ax.set_title(TITLES.get(system, system))
        ax.set_xlabel("score (calibrated)")
        ax.set_ylabel("observed failure-event frequency")
        ax.set_xlim(0, 1)
        ax.set_ylim(0, 1)
        ax.grid(alpha=0.3)
    axes[0][0].legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    fig.savefig(os.fspath(path), dpi=100)
    plt.close(fig)
