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
    "oracle": dict(color="tab:green", lw=1.4, ls="--", label="oracle"),
    "chance": dict(color="0.4", lw=1.4, ls=":", label="chance"),
}


YLABELS = {
    "task": "mean task error 1 - y of the rest",
    "depth": "mean inverse-depth error of the rest (1/m)",
}


def plot_efr(
    path: str | os.PathLike, curves: Mapping[str, Mapping[str, Mapping[str, tuple]]]
) -> None:
    """The paper's Fig. 5: one panel per perception system, error vs failure rate; one row per
    error (the task error the model learns, the depth error the paper plots).

    Args:
      path: PNG file to write.
      curves: ``{error: {system: {name: (failure_rate (P,), mean_error (P,))}}}`` with names
        among ``introspection``, ``confidence``, ``oracle``, ``chance``.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = list(curves)
    cols = max(len(v) for v in curves.values())
    fig, axes = plt.subplots(len(rows), cols, figsize=(4.2 * cols, 3.4 * len(rows)), squeeze=False)
    for r, error in enumerate(rows):
        for ax, (system, by_name) in zip(axes[r], curves[error].items(), strict=False):
            for name in ("chance", "oracle", "confidence", "introspection"):
                if name in by_name:
                    fr, err = by_name[name]
                    ax.plot(np.asarray(fr), np.asarray(err), **STYLES[name])
            ax.set_title(f"{TITLES.get(system, system)}: {error} error")
            ax.set_xlabel("failure rate (fraction of frames rejected)")
            ax.set_ylabel(YLABELS.get(error, "mean error of the rest"))
            ax.set_xlim(0, 1)
            ax.grid(alpha=0.3)
    axes[0][0].legend(loc="lower left", fontsize=8)
    fig.tight_layout()
    fig.savefig(os.fspath(path), dpi=100)
    plt.close(fig)
