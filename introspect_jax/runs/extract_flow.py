"""Flow extraction as a run (``experiments/extract_flow.py``): videos or sequences in, a
resumable flow store out (:func:`introspect_jax.data.flow_store.extract_flow_store`).

``run(cfg, workdir, source=...)`` writes the store into ``workdir``; ``source`` is a folder of
videos (searched recursively), one video, a ``{key: video}`` mapping or a list of sequences;
None means the built-in demo clips. Finished videos are skipped, a half-written one is redone;
in a multi-process run the videos are split between the processes, which write one store.
"""

from __future__ import annotations

import os
from pathlib import Path

from introspect_jax.artifacts import ensure_writable_dir
from introspect_jax.configs import check_preset
from introspect_jax.data.flow_store import (
    ExtractConfig,
    ExtractReport,
    demo_sequences,
    extract_flow_store,
)
from introspect_jax.runs import DATA_ROOT

Config = ExtractConfig


def preset(name: str) -> ExtractConfig:
    """``smoke`` (OpenCV DIS in the main process: seconds), ``demo`` (TV-L1, 2 decoding
    processes), ``paper`` (TV-L1, 4 decoding processes, 16 pairs per device call)."""
    check_preset(name)
    if name == "smoke":
        return ExtractConfig(method="dis", workers=0)
    if name == "demo":
        return ExtractConfig()
    return ExtractConfig(workers=4, batch_size=16)


def default_store(data_root: str | os.PathLike = DATA_ROOT, *, builtin: bool) -> Path:
    """``<data_root>/flow_store`` (the user's videos) or ``<data_root>/flow_store_demo``."""
    return Path(data_root) / ("flow_store_demo" if builtin else "flow_store")


def run(
    cfg: ExtractConfig, workdir: str | os.PathLike, *, source=None, progress: bool = True
) -> ExtractReport:
    """Extracts the flow of ``source`` (None: the built-in demo clips) into the store
    ``workdir``; returns the report of the whole store (failed videos named in it and in
    ``<workdir>/failures.json``)."""
    ensure_writable_dir(workdir, "flow store folder")
    return extract_flow_store(
        demo_sequences() if source is None else source, workdir, cfg, progress=progress
    )
