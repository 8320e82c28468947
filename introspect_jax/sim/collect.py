"""Data collection by flying the real pipeline: closed-loop flights written as dataset sequences.

The planned dataset flights (:mod:`introspect_jax.world.flight`) avoid the trees by their true
geometry, so the situations before a crash and the system's own motion (braking, maneuvers,
the pilot's resets) never appear in the introspection model's training data. Here the vehicle
flies the closed loop itself (perception -> planner with its memory -> controller, the safety
pilot resetting near-crashes, :func:`~introspect_jax.sim.flight.fly_flights`) and every frame
is recorded with its ground truth alongside: the 8-bit image, the exact depth, the SGBM
stereo depth of the frame's stereo pair (for the labels only: nothing in the loop reads it),
the true pose, the exposure and the flight mode.

A pilot's reset moves the vehicle (a jump no VO can track), so a flight is cut at each
intervention into *segments*: frames from a start (the flight's or a reset's) to the
intervention's frame, which ends its segment (the approach to the obstacle is in it). Each
segment of at least ``min_frames`` frames is one sequence in our format
(:class:`~introspect_jax.data.formats.SequenceWriter`), named
``fly_<k>_<forest>_s<seed>_<j>``; ``meta.json`` says where it came from (``source:
"closed_loop"``, the flight, its forest and seed, the segment, the condition flown) and has per
frame ``flight_mode`` ("deliberative" / "emergency"), the exposure gain and flags, and
``close_obstacle_m`` (true distance from the camera to the nearest trunk surface). A segment
whose folder is complete with the same ``collect_settings`` is kept, so a killed run resumes.

Seeds: collection flights use seeds from :data:`COLLECT_SEED` (2000) on, disjoint from the
flight experiment's validation (1000 ..) and test (0 ..) seeds.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path
from typing import ClassVar

import numpy as np

from introspect_jax import parallel
from introspect_jax.configs import Config
from introspect_jax.data.formats import SequenceWriter, is_complete
from introspect_jax.sim.flight import CONDITIONS, ClosedLoopConfig, World, fly_flights, make_world
from introspect_jax.sim.hazard import Obstacles
from introspect_jax.sim.recorder import EMERGENCY
from introspect_jax.world.forest import FOREST_PRESETS

COLLECT_SEED = 2000


@dataclasses.dataclass(frozen=True)
class CollectConfig(Config):
    """Which closed-loop flights to record (module docstring)."""

    RANGES: ClassVar[dict[str, str]] = {
        "flights": ">= 1",
        "base_seed": ">= 0",
        "min_frames": ">= 2",
    }

    # The loop flown (perception, planner, maneuvers, pilot); its duration is a flight's.
    loop: ClosedLoopConfig = ClosedLoopConfig(duration_s=20.0)
    # "vo" (the plain system) or "vo+introspection" (maneuvers on alerts: on-policy data).
    condition: str = "vo"
    # Forest presets, cycled over the flights.
    presets: tuple[str, ...] = ("summer", "winter", "high_density", "low_density")
    # Flights; flight k uses seed base_seed + k.
    flights: int = 8
    base_seed: int = COLLECT_SEED
    # Segments (between the pilot's resets) shorter than this are not written.
    min_frames: int = 20

    def __post_init__(self):
        if self.condition not in CONDITIONS:
            raise ValueError(f"CollectConfig.condition {self.condition!r} not in {CONDITIONS}")
        bad = [p for p in self.presets if p not in FOREST_PRESETS]
        if bad or not self.presets:
            raise ValueError(f"CollectConfig.presets: unknown {bad}; choose from {FOREST_PRESETS}")


def segments(n: int, intervention_frames: list[int]) -> list[range]:
    """Frame ranges of a flight of ``n`` frames cut after each intervention's frame."""
    out, start = [], 0
    for f in sorted(intervention_frames):
        out.append(range(start, f + 1))
        start = f + 1
    out.append(range(start, n))
    return [r for r in out if len(r)]


def collect_flights(
    out,
    worlds: list[World],
    loop: ClosedLoopConfig,
    condition: str = "vo",
    *,
    names: list[str] | None = None,
    min_frames: int = 20,
    introspector=None,
    perception=None,
    settings: dict | None = None,
    progress: bool = False,
    offset: int = 0,
) -> list[dict]:
    """Flies each world's flight and writes its segments into ``out`` (module docstring).

    Args:
      out: the dataset folder.
      worlds: the flights' :class:`~introspect_jax.sim.flight.World` s.
      loop: the loop; condition: one of :data:`~introspect_jax.sim.flight.CONDITIONS`.
      names: a name per flight (default ``fly_<k>_<world name>_s<seed>``).
      min_frames: shorter segments are dropped.
      introspector: for ``"vo+introspection"`` (or passive scores in ``"vo"``); reset per
        flight. perception: a map source replacing the condition's (tests).
      settings: recorded as ``meta["collect_settings"]``; a complete segment with the same
        settings is kept.
      offset: the first world's flight index (the flights of one collection split between
        processes keep their indices and names).

    Returns:
      One entry per written (or kept) sequence: ``name``, ``flight``, ``segment``, ``frames``,
      ``first_frame``, ``ends_in_intervention``.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    settings = json.loads(json.dumps(settings or {}))
    entries = []
    for k, world in enumerate(worlds, start=offset):
        name = names[k - offset] if names else f"fly_{k:03d}_{world.name}_s{world.seed}"
        done = _kept(out, name, settings)
        if done is not None:
            entries += done
            continue
        frames: list[dict] = []
        cams = []

        def hook(i, t, frame, camera, log, frames=frames, cams=cams):
            if not cams:
                cams.append(camera)
            frames.append(
                {
                    "rgb": np.round(frame.rgb * 255.0).astype(np.uint8),
                    "depth": frame.depth,
                    "stereo": camera.stereo_depth(frame),
                    "T": frame.T_w_c,
                    "gain": frame.gain,
                    "over": frame.overexposed,
                    "under": frame.underexposed,
                    "mode": int(log["mode"]),
                }
            )

        (rec,) = fly_flights(
            [world],
            loop,
            condition,
            introspectors=[introspector],
            perceptions=[perception],
            progress=progress,
            desc=name,
            on_frame=hook,
        )
        cam = cams[0]
        obstacles = Obstacles(world.forest)
        cuts = [iv["frame"] for iv in rec.interventions]
        j = 0
        for seg in segments(len(frames), cuts):
            if len(seg) < min_frames:
                continue
            seq = f"{name}_{j:02d}"
            fs = [frames[i] for i in seg]
            wr = SequenceWriter(
                out / seq,
                K=cam.K,
                image_size=cam.image_size,
                baseline=loop.render.baseline_m,
                fps=loop.fps,
            )
            for i, fr in enumerate(fs):
                wr.add(i, fr["rgb"], depth=fr["depth"], stereo_depth=fr["stereo"])
            poses = np.stack([fr["T"] for fr in fs])
            trunk = obstacles.clearances(poses[:, :3, 3])[:, 0]
            r6 = lambda a: [round(float(x), 6) for x in a]  # noqa: E731
            entry = {
                "name": seq,
                "flight": k,
                "segment": j,
                "frames": len(fs),
                "first_frame": seg.start,
                "ends_in_intervention": (seg.stop - 1) in cuts,
            }
            meta = {
                "source": "closed_loop",
                "condition": condition,
                "forest": world.name,
                "seed": world.seed,
                **entry,
                "flight_mode": [
                    "emergency" if fr["mode"] == EMERGENCY else "deliberative" for fr in fs
                ],  # fmt: skip
                "exposure_gain": r6([fr["gain"] for fr in fs]),
                "overexposed_fraction": r6([fr["over"] for fr in fs]),
                "underexposed_fraction": r6([fr["under"] for fr in fs]),
                "close_obstacle_m": r6(np.minimum(trunk, 1e3)),
                "collect_settings": settings,
            }
            wr.close(np.arange(len(fs)) / loop.fps, poses, meta)
            entries.append(entry)
            j += 1
        # The flight's record of what was written (also when no segment was long enough).
        record = {
            "settings": settings,
            "sequences": entries_of(entries, k),
            "frames": len(frames),
            "interventions": rec.interventions,
            "summary": rec.summary(),
        }
        (out / f"{name}.flight.json").write_text(json.dumps(record, indent=1))
    return entries


def entries_of(entries: list[dict], k: int) -> list[dict]:
    return [e for e in entries if e["flight"] == k]


def _kept(out: Path, name: str, settings: dict) -> list[dict] | None:
    """The entries of a flight already written with ``settings`` (None: fly it)."""
    f = out / f"{name}.flight.json"
    try:
        info = json.loads(f.read_text())
    except (OSError, ValueError):
        return None
    if info.get("settings") != settings:
        return None
    seqs = info.get("sequences", [])
    if all(is_complete(out / e["name"]) for e in seqs):
        return seqs
    return None


def _collect_task(task: dict) -> list[dict]:
    """One flight of :func:`collect` (in a worker process, or this one)."""
    cfg = CollectConfig.from_json(task["config"])
    k = task["index"]
    intro = None
    if task["introspection_run"]:
        from introspect_jax.introspection.online import Introspector

        intro = Introspector.load(task["introspection_run"], system=task["system"])
    world = make_world(cfg.presets[k % len(cfg.presets)], cfg.base_seed + k, cfg.loop)
    return collect_flights(
        task["out"],
        [world],
        cfg.loop,
        cfg.condition,
        min_frames=cfg.min_frames,
        introspector=intro,
        settings=task["settings"],
        progress=task["progress"],
        offset=k,
    )


def collect(
    out,
    cfg: CollectConfig = CollectConfig(),
    *,
    introspection_run: str | None = None,
    system: str = "vo",
    workers: int = 1,
    split: str = "train",
    progress: bool = True,
) -> dict:
    """Flies and records the :class:`CollectConfig`'s flights into ``out`` (resumable), each
    flight in one of ``workers`` processes; writes ``collect.json`` (the config and the
    sequences) and ``<split>.txt`` (every sequence; by default ``train.txt``: collected data is
    training data, validation and test stay the planned dataset's). Returns the
    ``collect.json`` content.

    Args:
      introspection_run: a ``train_introspection.py`` run folder whose online model scores the
        frames (required by ``"vo+introspection"``: its alerts start the maneuvers), for
        ``system``; its weight file's hash is part of the settings (another model: flown again).
    """
    from introspect_jax.introspection.online import INTROSPECTOR_FILE

    if cfg.condition == "vo+introspection" and not introspection_run:
        raise ValueError('collect: condition "vo+introspection" needs an introspection_run')
    settings = cfg.to_dict()
    if introspection_run:
        f = Path(introspection_run) / INTROSPECTOR_FILE
        if not f.is_file():
            raise FileNotFoundError(f"collect: no online model {f} (train it first)")
        settings["introspector"] = hashlib.sha1(f.read_bytes()).hexdigest()
        settings["system"] = system
    settings = json.loads(json.dumps(settings))
    tasks = [
        {
            "config": cfg.to_json(),
            "index": k,
            "out": str(out),
            "introspection_run": introspection_run or "",
            "system": system,
            "settings": settings,
            "progress": progress and workers <= 1,
        }
        for k in range(cfg.flights)
    ]
    Path(out).mkdir(parents=True, exist_ok=True)
    if workers <= 1 or len(tasks) <= 1:
        results = [_collect_task(t) for t in tasks]
    else:
        import tqdm

        with parallel.spawn_pool(min(workers, len(tasks))) as pool:
            results = list(
                tqdm.tqdm(
                    pool.imap(_collect_task, tasks),
                    total=len(tasks),
                    desc="collection flights",
                    disable=not progress,
                )
            )
    entries = [e for r in results for e in r]
    info = {"config": cfg.to_dict(), "settings": settings, "sequences": entries}
    out = Path(out)
    (out / "collect.json").write_text(json.dumps(info, indent=1))
    (out / f"{split}.txt").write_text("".join(f"{e['name']}\n" for e in entries))
    return info
