"""The trajectory library: 2401 dynamically feasible 5 m paths, 78 chosen by maximum dispersion.

Frame: the *body frame* of the planner is the camera frame (x right, y down, z forward,
metres), with the vehicle at the origin flying along +z; trajectories are level flight paths
that turn and climb.

Parameterisation (documented so that others can rebuild it): a path of arc length ``length``
(5 m) is integrated from the origin along +z with a horizontal curvature ``kh`` (1/m, positive
turns right, i.e. towards +x) and a vertical curvature ``kv`` (1/m, positive climbs, i.e.
towards -y), each piecewise constant over the two halves of the path. Each of the 4 controls
takes 7 values, evenly spaced in [-kh_max, kh_max] and [-kv_max, kv_max]: 7^4 = 2401 paths.
With the defaults (kh_max = 0.4 /m, a 2.5 m turning radius; kv_max = 0.15 /m) the lateral
acceleration at 1.5 m/s stays under v^2 kh = 0.9 m/s^2: all paths are flyable by a small MAV.
Heading and flight-path angle are continuous (curvature is piecewise constant), so every path
is C1.

Selection is Green & Kelly's greedy maximum dispersion: start from the straight path, then
repeatedly add the candidate whose distance to the chosen set (the minimum over chosen paths of
the mean Euclidean distance between corresponding samples) is largest; ties go to the lowest
index. The result is deterministic and cached per configuration.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import os
from typing import ClassVar

import numpy as np

from introspect_jax.configs import Config


@dataclasses.dataclass(frozen=True)
class LibraryConfig(Config):
    """The candidate set and the selection."""

    RANGES: ClassVar[dict[str, str]] = {
        "length": "> 0",
        "samples": ">= 2",
        "values_per_control": ">= 1",
        "kh_max": ">= 0",
        "kv_max": ">= 0",
        "num_selected": ">= 1",
    }

    length: float = 5.0  # arc length of every path, metres
    samples: int = 26  # points per path, evenly spaced in arc length (the first at 0)
    values_per_control: int = 7  # 7^4 = 2401 candidates
    kh_max: float = 0.4  # horizontal curvature limit, 1/m
    kv_max: float = 0.15  # vertical curvature limit, 1/m
    num_selected: int = 78  # size of the budgeted library


def integrate_path(kh: np.ndarray, kv: np.ndarray, length: float, samples: int) -> np.ndarray:
    """Integrates paths with per-sample curvatures.

    Args:
      kh, kv: float (..., samples - 1) horizontal / vertical curvature on each segment, 1/m.
    Returns:
      float64 (..., samples, 3) points in the body frame (x right, y down, z forward).
    """
    ds = length / (samples - 1)
    # Exact integration of a constant-curvature segment per step is not needed at 0.2 m steps;
    # the midpoint rule on the angles keeps the paths C1 and accurate to O(ds^2).
    psi = np.concatenate([np.zeros(kh.shape[:-1] + (1,)), np.cumsum(kh * ds, -1)], -1)
    gam = np.concatenate([np.zeros(kv.shape[:-1] + (1,)), np.cumsum(kv * ds, -1)], -1)
    psi_m, gam_m = 0.5 * (psi[..., 1:] + psi[..., :-1]), 0.5 * (gam[..., 1:] + gam[..., :-1])
    step = (
        np.stack([np.sin(psi_m) * np.cos(gam_m), -np.sin(gam_m), np.cos(psi_m) * np.cos(gam_m)], -1)
        * ds
    )
    zero = np.zeros(step.shape[:-2] + (1, 3))
    return np.concatenate([zero, np.cumsum(step, -2)], -2)


@functools.lru_cache(maxsize=8)
def _candidates_cached(cfg: LibraryConfig) -> tuple[np.ndarray, np.ndarray]:
    vals_h = np.linspace(-cfg.kh_max, cfg.kh_max, cfg.values_per_control)
    vals_v = np.linspace(-cfg.kv_max, cfg.kv_max, cfg.values_per_control)
    controls = np.array(list(itertools.product(vals_h, vals_h, vals_v, vals_v)))  # (N, 4)
    seg = cfg.samples - 1
    first = np.arange(seg) < seg / 2
    kh = np.where(first, controls[:, :1], controls[:, 1:2])
    kv = np.where(first, controls[:, 2:3], controls[:, 3:4])
    paths = integrate_path(kh, kv, cfg.length, cfg.samples)
    paths.setflags(write=False)
    controls.setflags(write=False)
    return paths, controls


def candidate_paths(cfg: LibraryConfig = LibraryConfig()) -> tuple[np.ndarray, np.ndarray]:
    """All candidates: paths float64 (N, samples, 3), controls (N, 4) = (kh1, kh2, kv1, kv2)."""
    return _candidates_cached(cfg)


def path_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Mean Euclidean distance between corresponding samples: (..., S, 3) x (..., S, 3) -> (...)."""
    return np.mean(np.linalg.norm(a - b, axis=-1), axis=-1)


def max_dispersion(paths: np.ndarray, k: int, start: int) -> np.ndarray:
    """Greedy maximum-dispersion selection of ``k`` path indices, starting from ``start``."""
    n = len(paths)
    if not 1 <= k <= n:
        raise ValueError(f"cannot select {k} of {n} paths")
    chosen = [int(start)]
    dmin = path_distance(paths, paths[start][None])
    for _ in range(k - 1):
        dmin[chosen] = -np.inf
        nxt = int(np.argmax(dmin))  # argmax returns the lowest index among ties
        chosen.append(nxt)
        dmin = np.minimum(dmin, path_distance(paths, paths[nxt][None]))
    return np.asarray(chosen)


@functools.lru_cache(maxsize=8)
def _library_cached(cfg: LibraryConfig) -> tuple[np.ndarray, np.ndarray]:
    paths, controls = candidate_paths(cfg)
    straight = int(np.argmin(np.abs(controls).sum(-1)))
    idx = max_dispersion(paths, cfg.num_selected, straight)
    sel = paths[idx]
    sel.setflags(write=False)
    idx.setflags(write=False)
    return sel, idx


def trajectory_library(cfg: LibraryConfig = LibraryConfig()) -> tuple[np.ndarray, np.ndarray]:
    """The budgeted library: paths float64 (78, samples, 3) and their candidate indices.

    The first path is the straight one; ``paths[i]`` is the i-th selected.
    """
    return _library_cached(cfg)


def plot_library(path: str | os.PathLike, cfg: LibraryConfig = LibraryConfig()) -> None:
    """Writes a PNG: top and side views of the 2401 candidates (grey) and the chosen (colour)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cands, _ = candidate_paths(cfg)
    sel, _ = trajectory_library(cfg)
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.5))
    for ax, (i, j, lab) in zip(axes, [(0, 2, "x right [m]"), (1, 2, "y down [m]")], strict=True):
        for p in cands[::3]:
            ax.plot(p[:, i], p[:, j], color="0.85", lw=0.4)
        colors = plt.cm.viridis(np.linspace(0, 1, len(sel)))
        for p, c in zip(sel, colors, strict=True):
            ax.plot(p[:, i], p[:, j], color=c, lw=1.0)
        ax.plot(sel[0][:, i], sel[0][:, j], color="red", lw=2.0, label="first (straight)")
        ax.set_xlabel(lab)
        ax.set_ylabel("z forward [m]")
        ax.set_aspect("equal")
    axes[0].set_title(f"top view: {len(cands)} candidates, {len(sel)} chosen")
    axes[1].set_title("side view")
    axes[0].legend(loc="lower left", fontsize=8)
    fig.tight_layout()
    fig.savefig(os.fspath(path), dpi=90)
    plt.close(fig)
