"""The flight experiment's figures: Fig. 6 (distance per intervention per condition, with its
interval), Fig. 7a (a top-down map of one forest with each condition's flight, alerts and
interventions) and Fig. 7c (frame strips around alerts and before interventions).

``cfg`` below is the experiment's config (:class:`introspect_jax.runs.fly.FlyConfig`: its
``densities``, ``conditions`` and ``loop``); ``flights`` is
:func:`introspect_jax.sim.records.read_flights`'s mapping."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from introspect_jax.sim.flight import EMERGENCY, make_world
from introspect_jax.sim.records import load_strips

_COLORS = {
    "vo": "#888888",
    "vo+introspection": "#1f77b4",
    "exact": "#2ca02c",
    "reactive": "#d62728",
}


def plot_distance_per_intervention(summary: dict[str, Any], path: Path) -> None:
    """Fig. 6: bars of D / N per condition, one panel per density, with the Poisson interval;
    a hatched bar is a flight set without intervention (its height: the distance flown)."""
    import matplotlib.pyplot as plt

    rows = summary["conditions"]
    dens = list(dict.fromkeys(r["density"] for r in rows))
    fig, axes = plt.subplots(1, len(dens), figsize=(4.6 * len(dens), 4.2), squeeze=False)
    for ax, d in zip(axes[0], dens, strict=True):
        sub = [r for r in rows if r["density"] == d]
        for j, r in enumerate(sub):
            dpi = r["distance_per_intervention_m"]
            zero = dpi["estimate"] is None
            h = r["distance_m"] if zero else dpi["estimate"]
            ax.bar(
                j,
                h,
                color=_COLORS.get(r["condition"], "C3"),
                hatch="//" if zero else None,
                edgecolor="k",
                lw=0.6,
            )
            if not zero:
                hi = dpi["hi"] if dpi["hi"] is not None else h
                ax.errorbar(j, h, yerr=[[h - dpi["lo"]], [hi - h]], color="k", capsize=4)
            label = f"{h:.0f} m\n{r['interventions']} int." if not zero else f"none in\n{h:.0f} m"
            ax.annotate(
                label,
                (j, h),
                ha="center",
                va="bottom",
                fontsize=8,
                xytext=(0, 3),
                textcoords="offset points",
            )
        ax.set_xticks(range(len(sub)), [r["condition"] for r in sub], fontsize=9)
        ax.set_title(d.replace("_", " "))
        ax.set_ylabel("distance per intervention [m]")
        ax.set_yscale("log")
        top = max(
            [r["distance_m"] for r in sub]
            + [r["distance_per_intervention_m"]["hi"] or 0.0 for r in sub]
        )
        ax.set_ylim(1.0, max(10.0, top) * 3.0)
    fig.suptitle("average distance flown per intervention (95% Poisson interval)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _pick_map(cfg, flights) -> tuple[str, int] | None:
    """The (density, seed) drawn in Fig. 7a: the densest forest's seed whose introspective
    flight alerted the most (else the first)."""
    dens = cfg.densities[-1]
    best, best_n = None, -1
    for f in flights.get((dens, "vo+introspection"), []) or flights.get(
        (dens, cfg.conditions[0]), []
    ):
        n = f["summary"]["alert_onsets"]
        if n > best_n:
            best, best_n = f["identity"]["seed"], n
    return None if best is None else (dens, best)


def plot_flight_map(cfg, flights, path: Path) -> None:
    """Fig. 7a: top-down map of one forest, one panel per condition: trunks (brown), bushes
    (green), the path (black; orange in emergency maneuvers), alerts (blue asterisks),
    interventions (red crosses, dashed to the reset point)."""
    import matplotlib.pyplot as plt

    pick = _pick_map(cfg, flights)
    if pick is None:
        return
    dens, seed = pick
    world = make_world(dens, seed, cfg.loop)
    conds = [
        c for c in cfg.conditions if any(f["identity"]["seed"] == seed for f in flights[(dens, c)])
    ]
    f0 = world.forest
    runs = {c: next(f for f in flights[(dens, c)] if f["identity"]["seed"] == seed) for c in conds}
    allpos = np.concatenate([np.asarray(f["log"]["position"])[:, :2] for f in runs.values()])
    lo, hi = allpos.min(0) - 4.0, allpos.max(0) + 4.0  # one extent for every panel
    panel_h = float(np.clip(12.0 * (hi[1] - lo[1]) / max(hi[0] - lo[0], 1.0) + 0.8, 2.5, 7.0))
    fig, axes = plt.subplots(len(conds), 1, figsize=(13, panel_h * len(conds)), squeeze=False)
    alt = cfg.loop.altitude_m
    ax_xy = (
        f0.trunk_base[:, :2]
        + f0.trunk_axis[:, :2] * (alt / np.maximum(f0.trunk_axis[:, 2], 1e-3))[:, None]
    )
    for ax, cond in zip(axes[:, 0], conds, strict=True):
        fl = runs[cond]
        pos = np.asarray(fl["log"]["position"])
        mode = np.asarray(fl["log"]["mode"])
        keep = np.all((ax_xy > lo) & (ax_xy < hi), axis=1)
        for (x, y), r in zip(ax_xy[keep], f0.trunk_radius[keep], strict=True):
            ax.add_patch(plt.Circle((x, y), r, color="saddlebrown"))
        bk = np.all((f0.bush_center[:, :2] > lo) & (f0.bush_center[:, :2] < hi), axis=1)
        for (x, y), r in zip(f0.bush_center[bk, :2], f0.bush_axes[bk, 0], strict=True):
            ax.add_patch(plt.Circle((x, y), r, color="yellowgreen", alpha=0.5))
        # Break the path at resets.
        jumps = {i["frame"] + 1 for i in fl["interventions"]}
        start = 0
        for end in sorted(jumps | {len(pos)}):
            seg = slice(start, end)
            ax.plot(pos[seg, 0], pos[seg, 1], color="k", lw=1.0)
            em = np.where(mode[seg] == EMERGENCY, 1.0, np.nan)
            ax.plot(pos[seg, 0] * em, pos[seg, 1] * em, color="darkorange", lw=2.5)
            start = end
        for a in fl["alerts"]:
            ax.plot(*a["position"][:2], "*", color="blue", ms=6, alpha=0.7, zorder=1)
        for i in fl["interventions"]:
            ax.plot(*i["position"][:2], "x", color="red", ms=9, mew=2)
            ax.plot(
                [i["position"][0], i["reset_to"][0]],
                [i["position"][1], i["reset_to"][1]],
                "--",
                color="red",
                lw=0.8,
            )
        s = fl["summary"]
        ax.set_title(
            f"{cond}: {s['distance_m']:.0f} m, {s['interventions']} interventions, "
            f"{s['alert_onsets']} alerts ({dens.replace('_', ' ')}, seed {seed})",
            fontsize=10,
        )
        ax.set_aspect("equal")
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_ylabel("y [m]")
    axes[-1, 0].set_xlabel("x [m] (goal direction)")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def plot_strips(flights, kind: str, path: Path, max_rows: int = 4) -> None:
    """Fig. 7c: rows of frames around alert onsets (``kind="alert"``, from the introspective
    flights first) or before interventions (``"intervention"``, from the "vo" flights first),
    one row per event from different flights, with each frame's score."""
    import matplotlib.pyplot as plt

    if kind == "alert":  # the alerts that acted; the passive ones only if there are none
        order = (
            ("vo+introspection",)
            if any(
                f["strips"].get(kind)
                for (_, c), fl in flights.items()
                if c == "vo+introspection"
                for f in fl
            )
            else ("vo",)
        )
    else:
        order = ("vo", "vo+introspection", "exact")
    events = []
    dens = list(dict.fromkeys(d for d, _ in flights))[::-1]  # the densest forest first
    for cond in order:
        # Round robin over the densities: seed 0 of each, then seed 1 of each, ...
        per = [[f for f in flights.get((d, cond), []) if f["strips"].get(kind)] for d in dens]
        for k in range(max((len(p) for p in per), default=0)):
            events.extend((p[k], 0) for p in per if k < len(p))
    # The first event of each flight, in that order; an event seen in another condition's
    # flight (the flights of one forest are the same until they diverge) only once.
    rows, seen = [], set()
    for f, j in events:
        idn = f["identity"]
        key = (idn["density"], idn["seed"], f["strips"][kind][j])
        if key not in seen and len(rows) < max_rows:
            seen.add(key)
            rows.append((f, j))
    if not rows:
        return
    strips = [load_strips(f["path"], kind, j) for f, j in rows]
    k = max(len(s["indices"]) for s in strips)
    fig, axes = plt.subplots(len(rows), k, figsize=(2.2 * k, 1.9 * len(rows)), squeeze=False)
    for r, ((f, j), s) in enumerate(zip(rows, strips, strict=True)):
        ev = f["strips"][kind][j]
        info = next((a for a in f[kind + "s"] if a["frame"] == ev), {})
        for c in range(k):
            ax = axes[r, c]
            ax.axis("off")
            if c >= len(s["indices"]):
                continue
            ax.imshow(s["frames"][c])
            sc = s["scores"][c]
            dt = (
                (int(s["indices"][c]) - ev)
                / f["summary"]["frames"]
                * f["summary"]["seconds_simulated"]
            )
            ax.set_title(
                f"t{dt:+.2f}s" + ("" if not np.isfinite(sc) else f"  score {sc:.2f}"), fontsize=7
            )
        idn = f["identity"]
        what = (
            f"{idn['condition']}\n{idn['density'].replace('_', ' ')} s{idn['seed']}, frame {ev}"
            + (f", {info.get('kind')}" if kind == "intervention" else "")
            + f"\noverexp. {info.get('overexposed', info.get('overexposed_max_1s', 0)):.2f}, "
            f"yaw {info.get('yaw_rate_dps', info.get('yaw_rate_dps_1s', 0)):.0f} deg/s"
        )
        axes[r, 0].text(
            -0.05, 0.5, what, transform=axes[r, 0].transAxes, ha="right", va="center", fontsize=7
        )
    title = "frames around alerts" if kind == "alert" else "frames before interventions"
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.subplots_adjust(left=0.22)
    fig.savefig(path, dpi=90)
    plt.close(fig)
