"""Flight files: one finished flight as ``flights/<condition>_<density>_s<seed>.json`` (its
identity, totals, interventions, alerts, per-frame log) with its frame strips beside it in a
``.npz``, both written atomically (temporary name, then rename), so a killed experiment leaves
only whole flights and resumes from them."""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from introspect_jax.sim.flight import FlightRecord


def flight_name(condition: str, density: str, seed: int) -> str:
    return f"{condition.replace('+', '_')}_{density}_s{seed}"


def write_flight(path: Path, identity: dict, rec: FlightRecord) -> dict:
    """Writes a flight's JSON (+ strips npz) atomically; returns the JSON's content."""
    arrays = {}
    strip_meta: dict[str, list] = {}
    for kind, strips in rec.strips.items():
        strip_meta[kind] = []
        for j, s in enumerate(strips):
            arrays[f"{kind}_{j}_frames"] = s["frames"]
            arrays[f"{kind}_{j}_indices"] = s["indices"]
            arrays[f"{kind}_{j}_scores"] = s["scores"]
            strip_meta[kind].append(int(s["frame"]))
    out = {
        "identity": identity,
        "summary": rec.summary(),
        "threshold": None if not np.isfinite(rec.threshold) else rec.threshold,
        "interventions": rec.interventions,
        "alerts": rec.alerts,
        "strips": strip_meta,
        "log": rec.log(),
    }
    npz = path.with_suffix(".npz")
    tmp = npz.with_name(npz.stem + ".part.npz")
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, npz)
    tmp = path.with_name(path.name + ".part")
    tmp.write_text(json.dumps(out, allow_nan=False))
    os.replace(tmp, path)
    return out


def read_flight(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def load_strips(path: str | os.PathLike, kind: str, j: int) -> dict[str, np.ndarray]:
    """Strip ``j`` of ``kind`` ("alert" / "intervention") of a flight file: ``frames`` uint8
    (k, H, W, 3), ``indices`` (k,), ``scores`` (k,)."""
    npz = Path(path).with_suffix(".npz")
    try:
        with np.load(npz) as z:
            return {k: z[f"{kind}_{j}_{k}"] for k in ("frames", "indices", "scores")}
    except (OSError, KeyError, ValueError) as e:
        raise ValueError(f"{npz}: no {kind} strip {j} ({e})") from e


def read_flights(
    root: str | os.PathLike,
    densities: Sequence[str],
    conditions: Sequence[str],
    seeds: Sequence[int],
) -> dict[tuple[str, str], list[dict]]:
    """The finished flights under ``root/flights`` per ``(density, condition)``, in seed order
    (each flight's JSON with ``"path"`` added; missing or unreadable files are left out)."""
    root = Path(root)
    out: dict[tuple[str, str], list[dict]] = {}
    for dens in densities:
        for cond in conditions:
            rows = []
            for seed in seeds:
                path = root / "flights" / (flight_name(cond, dens, seed) + ".json")
                f = read_flight(path) if path.is_file() else None
                if f is not None:
                    f["path"] = str(path)
                    rows.append(f)
            out[(dens, cond)] = rows
    return out
