"""Writes a simulated forest dataset: N sequences in our format, split contiguously by sequence.

Layout::

    <out>/
      dataset.json              the resolved settings and the list of sequences with their split
      train.txt, val.txt, test.txt   sequence folder names, one a line
      seq_0000_summer/ ...      one folder per sequence (introspect_jax.data.formats layout)

Sequence ``i`` uses preset ``presets[i % len(presets)]`` and seed ``seed * 100003 + i``; the first
``N - n_val - n_test`` sequences are the training split, the next ``n_val`` the validation split
(every choice of a run is made on it) and the last ``n_test`` the test split (reported once,
never used for a choice): contiguous sequences, never frames, as the paper splits. A finished sequence (``meta.json``
present) whose recorded settings (``meta.json``'s ``dataset_settings``: seed, preset, frame count,
image size, camera effects, stereo, flight and render settings) equal the current ones is
skipped, so a killed run resumes; one written with other settings is reported in one line and
rewritten, never reused.
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
from pathlib import Path
from typing import ClassVar

from tqdm import tqdm

from introspect_jax.configs import Config
from introspect_jax.data.formats import SequenceWriter, is_complete
from introspect_jax.data.stereo import StereoConfig
from introspect_jax.world.effects import EffectsConfig
from introspect_jax.world.flight import FlightConfig
from introspect_jax.world.forest import FOREST_PRESETS
from introspect_jax.world.render import RenderConfig
from introspect_jax.world.simulate import iter_simulation, per_frame_meta, plan_sequence


@dataclasses.dataclass(frozen=True)
class DatasetConfig(Config):
    """What :func:`write_dataset` writes (defaults: a small dataset, minutes on a 2-core CPU)."""

    RANGES: ClassVar[dict[str, str]] = {
        "num_sequences": ">= 1",
        "num_frames": ">= 2",
        "image_size": ">= 16",
        "val_fraction": "[0, 1)",
        "test_fraction": "[0, 1)",
        "seed": ">= 0",
        "batch": ">= 1",
    }

    # Number of sequences.
    num_sequences: int = 6
    # Frames per sequence (at 20 fps: 80 frames = 4 s, 6 m of flight).
    num_frames: int = 80
    # (width, height) pixels.
    image_size: tuple[int, int] = (320, 240)
    # Forest presets, cycled over the sequences.
    presets: tuple[str, ...] = ("summer", "winter", "high_density", "low_density")
    # Fraction of sequences held out for validation (before the test ones); at least one if
    # N > 1.
    val_fraction: float = 1.0 / 3.0
    # Fraction of sequences (the last ones) held out for testing; at least one if > 0 and
    # N > 2 (0: no test split).
    test_fraction: float = 0.0
    # Base seed.
    seed: int = 0
    # Compute SGBM stereo depth.
    stereo: bool = True
    # Camera effects on (defaults) or off (clean renders).
    effects: bool = True
    # Frames rendered per device call.
    batch: int = 8

    def __post_init__(self):
        if self.num_sequences < 1 or self.num_frames < 1:
            raise ValueError("DatasetConfig: num_sequences and num_frames must be >= 1")
        bad = [p for p in self.presets if p not in FOREST_PRESETS]
        if bad or not self.presets:
            raise ValueError(f"DatasetConfig.presets: unknown {bad}; choose from {FOREST_PRESETS}")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError("DatasetConfig.val_fraction must be in [0, 1)")


def split_sizes(n: int, val_fraction: float, test_fraction: float = 0.0):
    """(train, val) counts of a contiguous split of n sequences; with ``test_fraction`` > 0,
    (train, val, test). Each held-out part has at least one sequence when there is room
    (one training sequence always stays)."""

    def part(frac, room):
        return 0 if room < 1 or frac <= 0 else max(1, min(room, math.ceil(n * frac - 1e-9)))

    n_test = part(test_fraction, n - 2)
    n_val = part(val_fraction, n - n_test - 1)
    if test_fraction > 0:
        return n - n_val - n_test, n_val, n_test
    return n - n_val, n_val


def sequence_entries(cfg: DatasetConfig) -> list[dict]:
    """Name, preset, seed and split of each sequence."""
    n_train, n_val, *_ = split_sizes(cfg.num_sequences, cfg.val_fraction, cfg.test_fraction)
    out = []
    for i in range(cfg.num_sequences):
        preset = cfg.presets[i % len(cfg.presets)]
        out.append(
            {
                "name": f"seq_{i:04d}_{preset}",
                "preset": preset,
                "seed": cfg.seed * 100003 + i,
                "split": "train" if i < n_train else "val" if i < n_train + n_val else "test",
            }
        )
    return out


def _settings(entry: dict, cfg: DatasetConfig, effects, stereo, flight, render) -> dict:
    """Everything a written sequence depends on (JSON-normalised)."""
    d = {
        "seed": entry["seed"],
        "preset": entry["preset"],
        "num_frames": cfg.num_frames,
        "image_size": list(cfg.image_size),
        "effects": effects.to_dict(),
        "stereo": None if stereo is None else stereo.to_dict(),
        "flight": (flight or FlightConfig()).to_dict(),
        "render": (render or RenderConfig()).to_dict(),
    }
    return json.loads(json.dumps(d))


def _finished(root: Path, settings: dict) -> bool:
    """Whether ``root`` holds a complete sequence written with ``settings`` (one written with
    other settings is reported and will be rewritten)."""
    if not is_complete(root):
        return False
    try:
        meta = json.loads((root / "meta.json").read_text())
    except (OSError, ValueError):
        return False
    old = meta.get("dataset_settings") or {}
    differs = sorted(k for k in settings if old.get(k) != settings[k])
    if differs:
        print(f"{root}: written with other {', '.join(differs)}; rewriting it", file=sys.stderr)
    return not differs


def write_dataset(
    out,
    cfg: DatasetConfig | None = None,
    *,
    flight: FlightConfig | None = None,
    render: RenderConfig | None = None,
    progress: bool = True,
) -> dict:
    """Writes (or completes) the dataset in folder ``out``; returns the ``dataset.json`` dict.

    Each sequence is streamed to disk chunk by chunk (memory stays small for long sequences);
    ``meta.json`` is written last, so a sequence interrupted half-way is redone on the next run.
    """
    cfg = cfg or DatasetConfig()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    entries = sequence_entries(cfg)
    effects = EffectsConfig() if cfg.effects else EffectsConfig.off()
    stereo = StereoConfig() if cfg.stereo else None
    total = cfg.num_sequences * cfg.num_frames
    bar = tqdm(total=total, unit="frame", desc="forest dataset", disable=not progress)
    skipped = 0
    for e in entries:
        root = out / e["name"]
        settings = _settings(e, cfg, effects, stereo, flight, render)
        if _finished(root, settings):
            bar.update(cfg.num_frames)
            skipped += 1
            continue
        bar.set_postfix_str(e["name"])
        plan = plan_sequence(
            seed=e["seed"],
            num_frames=cfg.num_frames,
            image_size=cfg.image_size,
            forest=e["preset"],
            effects=effects,
            flight=flight,
            render=render,
            stereo=stereo,
        )
        wr = SequenceWriter(
            root,
            K=plan.K,
            image_size=plan.image_size,
            baseline=plan.render_cfg.baseline_m,
            fps=plan.flight_cfg.fps,
        )
        gains, bright, over, under = [], [], [], []
        for chunk in iter_simulation(plan, batch=cfg.batch):
            for k, i in enumerate(chunk["index"]):
                wr.add(
                    int(i),
                    chunk["rgb"][k],
                    depth=chunk["depth"][k],
                    stereo_depth=chunk["stereo_depth"][k] if stereo else None,
                    right=chunk["right"][k],
                    surface=chunk["surface"][k],
                )
            gains += list(chunk["gain"])
            bright += list(chunk["brightness"])
            over += list(chunk["over"])
            under += list(chunk["under"])
            bar.update(len(chunk["index"]))
        meta = plan.meta()
        meta.update(per_frame_meta(plan, gains, bright, over, under))
        meta.update(preset=e["preset"], split=e["split"], name=e["name"], dataset_settings=settings)
        n = cfg.num_frames
        wr.close([i / plan.flight_cfg.fps for i in range(n)], plan.flight.T_w_c, meta)
    bar.close()
    info = {"config": cfg.to_dict(), "sequences": entries, "skipped": skipped}
    (out / "dataset.json").write_text(json.dumps(info, indent=2))
    for split in ("train", "val", "test"):
        names = [e["name"] for e in entries if e["split"] == split]
        (out / f"{split}.txt").write_text("".join(f"{n}\n" for n in names))
    return info
