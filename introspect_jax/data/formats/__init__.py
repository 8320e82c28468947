"""Sequence formats on disk: ours, TUM RGB-D and KITTI odometry, all read as a lazy
:class:`~introspect_jax.data.sequence.Sequence` (poses ``T_w_c``, K, frames on demand).

One module a format, each documenting its layout: :mod:`.ours` (written by
:func:`write_sequence` / :class:`SequenceWriter`), :mod:`.tum` and :mod:`.kitti`; the shared
helpers (PNG and depth PNG I/O, quaternions, TUM trajectories, line parsers) are in
:mod:`.common`. :func:`open_sequence` picks the reader from a folder's contents and
:func:`open_sequences` opens a list of sequence folders or folders holding them.

Readers raise ``FileNotFoundError`` / ``ValueError`` naming the file (and line) for a missing
file, a truncated or undecodable PNG, or a malformed line.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path

from introspect_jax.data.formats.common import (
    DEPTH_FACTOR,
    depth_to_png,
    quat_to_rot,
    read_depth_png,
    read_png,
    read_tum_trajectory,
    rgb_u8,
    rot_to_quat,
    write_png,
    write_tum_trajectory,
)
from introspect_jax.data.formats.kitti import KittiSequence, read_kitti_calib, read_kitti_poses
from introspect_jax.data.formats.ours import (
    OurSequence,
    SequenceWriter,
    is_complete,
    read_sequence,
    write_sequence,
)
from introspect_jax.data.formats.tum import TUM_INTRINSICS, TumSequence
from introspect_jax.data.sequence import Sequence

__all__ = [
    "DEPTH_FACTOR",
    "TUM_INTRINSICS",
    "KittiSequence",
    "OurSequence",
    "SequenceWriter",
    "TumSequence",
    "depth_to_png",
    "is_complete",
    "open_sequence",
    "open_sequences",
    "quat_to_rot",
    "read_depth_png",
    "read_kitti_calib",
    "read_kitti_poses",
    "read_png",
    "read_sequence",
    "read_tum_trajectory",
    "rgb_u8",
    "rot_to_quat",
    "write_png",
    "write_sequence",
    "write_tum_trajectory",
]


def open_sequence(path, **kwargs):
    """Opens ``path`` as our format (``calibration.json``), TUM (``rgb.txt``) or KITTI
    (``sequences/``; pass ``sequence=``)."""
    path = Path(path)
    if (path / "calibration.json").is_file():
        return OurSequence(path)
    if (path / "rgb.txt").is_file():
        return TumSequence(path, **kwargs)
    if (path / "sequences").is_dir():
        return KittiSequence(path, **kwargs)
    raise FileNotFoundError(
        f"{path}: no calibration.json, rgb.txt or sequences/ found; not a known sequence format"
    )


def open_sequences(paths: Iterable[str | os.PathLike]) -> list[Sequence]:
    """Sequences on disk (e.g. for the flow extractor): each path is a sequence folder (our
    format, TUM RGB-D or KITTI, via :func:`open_sequence`) or a folder whose subfolders are;
    raises ``FileNotFoundError`` naming a path that holds none."""
    out = []
    for path in map(Path, paths):
        try:
            out.append(open_sequence(path))
            continue
        except (FileNotFoundError, ValueError):
            pass
        found = []
        for sub in sorted(p for p in path.iterdir() if p.is_dir()) if path.is_dir() else []:
            try:
                found.append(open_sequence(sub))
            except (FileNotFoundError, ValueError):
                continue
        if not found:
            raise FileNotFoundError(f"{path}: neither a sequence folder nor one holding any")
        out.extend(found)
    return out
