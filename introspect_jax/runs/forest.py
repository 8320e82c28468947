"""The built-in simulated forest dataset as a run (``experiments/make_forest.py``).

``run(cfg, workdir)`` writes (or completes) the dataset of a
:class:`~introspect_jax.world.dataset.DatasetConfig` into ``workdir``
(:func:`~introspect_jax.world.dataset.write_dataset`: our sequence format, SGBM stereo depth,
a contiguous split by sequence); finished sequences are kept, so a killed run resumes. In a
multi-process run process 0 writes and the others wait. :func:`builtin_sequences` is the same
followed by opening the split, as the introspection run uses it.

The presets are the forests of the introspection presets, so ``make_forest.py --config demo``
writes exactly the data ``train_introspection.py`` (demo) trains on, into the same default
folder, ``<data_root>/forest/<preset>`` (:func:`folder`).
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

from introspect_jax import parallel
from introspect_jax.artifacts import ensure_writable_dir
from introspect_jax.configs import PRESETS, check_preset
from introspect_jax.data.formats import read_sequence
from introspect_jax.runs import DATA_ROOT
from introspect_jax.world.dataset import DatasetConfig, sequence_entries, write_dataset

Config = DatasetConfig


# The presets of the introspection run besides smoke / demo / paper.
EXTRA_PRESETS = ("eval",)


def preset(name: str) -> DatasetConfig:
    """``smoke`` (4 x 10 frames at 96x72: 1 training, 2 validation, 1 test sequence, seconds), ``demo`` (48 x 100
    frames at 160x120: 40 training, 4 validation, 4 test sequences, each split balanced over
    the four forest types; about 10 CPU minutes),
    ``paper`` (70 x 1000 frames at 320x240: 50 / 10 / 10, the paper's 50k training and 10k
    validation frames, and 10k test frames); ``eval`` (96 x 100 frames at
    160x120: 56 / 16 / 24, each split balanced over the forest types: the eval protocol's)."""
    check_preset(name, EXTRA_PRESETS)
    if name == "eval":  # the eval protocol's: 24 test sequences, 16 validation, 56 training
        return DatasetConfig(
            num_sequences=96, num_frames=100, image_size=(160, 120), val_fraction=1 / 6,
            test_fraction=1 / 4,
        )  # fmt: skip
    if name == "smoke":
        return DatasetConfig(
            num_sequences=4, num_frames=10, image_size=(96, 72), val_fraction=0.5,
            test_fraction=0.25,
        )  # fmt: skip
    if name == "demo":  # 4,000 training frames from 40 sequences, 10 of each forest type
        return DatasetConfig(
            num_sequences=48, num_frames=100, image_size=(160, 120), val_fraction=1 / 12,
            test_fraction=1 / 12,
        )  # fmt: skip
    return DatasetConfig(num_sequences=70, num_frames=1000, val_fraction=1 / 7, test_fraction=1 / 7)


def folder(cfg: DatasetConfig, data_root: str | os.PathLike = DATA_ROOT) -> Path:
    """The default folder of the dataset of ``cfg``: ``<data_root>/forest/<preset>`` when
    ``cfg`` is a preset's, else ``<data_root>/forest/custom_<hash of the config>`` (so that two
    different datasets never share a folder)."""
    name = next((n for n in (*PRESETS, *EXTRA_PRESETS) if preset(n) == cfg), None)
    if name is None:
        name = "custom_" + hashlib.sha1(cfg.to_json().encode()).hexdigest()[:10]
    return Path(data_root) / "forest" / name


def run(cfg: DatasetConfig, workdir: str | os.PathLike, *, progress: bool = True) -> dict:
    """Writes (or completes) the dataset into ``workdir``; returns its ``dataset.json`` content
    (with ``"skipped"``: the sequences found finished). Every process returns it."""
    ensure_writable_dir(workdir, "forest dataset folder")
    info = parallel.run_on_main_process(
        "forest dataset", write_dataset, workdir, cfg, progress=progress
    )
    if info is None:  # another process wrote it
        info = json.loads((Path(workdir) / "dataset.json").read_text())
    return info


def builtin_sequences(cfg: DatasetConfig, workdir: str | os.PathLike, *, progress: bool = True):
    """Writes (or reuses) the dataset in ``workdir``; returns its ``(train, val, test)``
    sequences (test empty when ``cfg.test_fraction`` is 0)."""
    run(cfg, workdir, progress=progress)
    root = Path(workdir)
    entries = sequence_entries(cfg)
    split = lambda name: [read_sequence(root / e["name"]) for e in entries if e["split"] == name]
    return split("train"), split("val"), split("test")
