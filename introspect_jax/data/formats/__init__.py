"""Sequence formats on disk: ours, TUM RGB-D, KITTI odometry and EuRoC MAV (ASL), all read as
a lazy :class:`~introspect_jax.data.sequence.Sequence` (poses ``T_w_c``, K, frames on demand).

One module a format, each documenting its layout: :mod:`.ours` (written by
:func:`write_sequence` / :class:`SequenceWriter`), :mod:`.tum`, :mod:`.kitti` and
:mod:`.euroc`; the shared helpers (PNG and depth PNG I/O, quaternions, TUM trajectories,
line parsers, K and frame-size checks) are in :mod:`.common`. :func:`open_sequence` picks the
reader from a folder's contents and :func:`open_sequences` opens a list of sequence folders or
folders holding them.

Readers raise ``FileNotFoundError`` / ``ValueError`` naming the file (and line) for a missing
file, a truncated or undecodable PNG, a malformed line, invalid intrinsics, a frame of the wrong
size, TUM clocks that do not meet, or missing ground truth (see each format's module doc).

Which folder is a sequence folder (:func:`is_sequence_folder`): one holding any of
:data:`SEQUENCE_MARKERS`, the files and folders that some format here puts at a sequence's top
level: ``calibration.json``, ``meta.json`` (ours); ``rgb.txt``, ``depth.txt``,
``groundtruth.txt``, ``rgb/``, ``depth/`` (TUM and ours); ``sequences/``, ``poses/`` (a KITTI
root); ``mav0/`` (a EuRoC / ASL root; a ``mav0`` folder with ``cam0/`` and ``cam1/`` counts too);
``calib.txt``, ``times.txt`` (a KITTI ``sequences/NN`` folder, which is not opened itself:
the error says to pass the KITTI root). A folder with a marker is opened and any error is
raised; a folder with none is not a sequence (a parent folder's unmarked subfolders are
ignored).

Errors of :func:`open_sequences`: a path that does not exist, is not a folder or holds no
sequence folder: ``FileNotFoundError`` naming it. A path that is a sequence folder: the reader's
own error. A parent folder: every marked subfolder is opened, and when any fails one
:class:`SequenceOpenError` (a ``ValueError``) lists every broken subfolder with its error. With
``skip_bad=True`` broken sequence folders (named or found) are skipped instead: one line
``skipped <path>: <error>`` each on stderr, and the returned :class:`OpenedSequences` (a list)
holds them in ``.skipped``; if nothing at all opens, :class:`SequenceOpenError` is raised.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Iterable
from pathlib import Path

from introspect_jax.data.formats.common import (
    DEPTH_FACTOR,
    check_frame_size,
    check_K,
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
from introspect_jax.data.formats.euroc import EurocSequence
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
    "SEQUENCE_MARKERS",
    "TUM_INTRINSICS",
    "EurocSequence",
    "KittiSequence",
    "OpenedSequences",
    "OurSequence",
    "SequenceOpenError",
    "SequenceWriter",
    "TumSequence",
    "check_K",
    "check_frame_size",
    "depth_to_png",
    "is_complete",
    "is_sequence_folder",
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


SEQUENCE_MARKERS = (
    "calibration.json",
    "meta.json",
    "rgb.txt",
    "depth.txt",
    "groundtruth.txt",
    "rgb",
    "depth",
    "sequences",
    "poses",
    "calib.txt",
    "times.txt",
    "mav0",
)


class SequenceOpenError(ValueError):
    """Sequence folders that could not be opened; ``failures`` is ``[(folder, error), ...]``
    and the message lists each folder with its own error (file and line)."""

    def __init__(self, message: str, failures: list[tuple[Path, Exception]]):
        super().__init__(message)
        self.failures = failures


class OpenedSequences(list[Sequence]):
    """The list :func:`open_sequences` returns; ``skipped`` is ``[(folder, error), ...]`` of the
    broken sequence folders left out with ``skip_bad=True`` (empty otherwise)."""

    def __init__(self, sequences=(), skipped=()):
        super().__init__(sequences)
        self.skipped: list[tuple[Path, Exception]] = list(skipped)


def is_sequence_folder(path) -> bool:
    """True when folder ``path`` holds any of :data:`SEQUENCE_MARKERS` (see module doc)."""
    path = Path(path)
    return path.is_dir() and (any((path / m).exists() for m in SEQUENCE_MARKERS) or _is_mav0(path))


def _is_mav0(path: Path) -> bool:
    """A EuRoC ``mav0`` folder itself (``cam0/`` and ``cam1/`` inside)."""
    return path.name == "mav0" and (path / "cam0").is_dir() and (path / "cam1").is_dir()


def open_sequence(path, **kwargs):
    """Opens ``path`` as our format (``calibration.json``), TUM (``rgb.txt``; keywords of
    :class:`TumSequence`), KITTI (``sequences/``; keywords of :class:`KittiSequence`, e.g.
    ``sequence=``, default "00") or EuRoC / ASL (``mav0/``, or the ``mav0`` folder itself;
    keywords of :class:`EurocSequence`).

    Raises:
      FileNotFoundError naming ``calibration.json`` for a folder of ours that lost it (it has
      ``meta.json``: not opened as TUM), or naming ``path`` when it holds no known format; the
      reader's ``FileNotFoundError`` / ``ValueError`` otherwise.
    """
    path = Path(path)
    if (path / "calibration.json").is_file():
        return OurSequence(path)
    if (path / "meta.json").is_file():
        raise FileNotFoundError(
            f"{path / 'calibration.json'}: file not found; {path} holds meta.json, so it is a "
            "sequence in our format whose calibration was lost (rewrite it, or read it with "
            "TumSequence(path, K=...)); not opened as TUM"
        )
    if (path / "rgb.txt").is_file():
        return TumSequence(path, **kwargs)
    if (path / "sequences").is_dir():
        return KittiSequence(path, **kwargs)
    if (path / "mav0").is_dir() or _is_mav0(path):
        return EurocSequence(path, **kwargs)
    if (path / "calib.txt").is_file() and (path / "times.txt").is_file():
        raise FileNotFoundError(
            f"{path}: a KITTI sequences/NN folder; open the KITTI root (holding sequences/ and "
            f"poses/) with sequence={path.name!r}"
        )
    hint = ""
    if (path / "rgb").is_dir():
        hint = " (rgb/ without rgb.txt: a sequence of ours whose writer did not finish?)"
    raise FileNotFoundError(
        f"{path}: no calibration.json, rgb.txt, sequences/ or mav0/ found; not a known sequence "
        f"format{hint}"
    )


def _one_line(e: Exception) -> str:
    return " ".join(str(e).split("\n"))


def open_sequences(
    paths: Iterable[str | os.PathLike], *, skip_bad: bool = False, **reader_kwargs
) -> OpenedSequences:
    """Opens sequences on disk (e.g. for the flow extractor or training).

    Args:
      paths: each a sequence folder (our format, TUM RGB-D or KITTI, via
        :func:`open_sequence`) or a folder whose subfolders are (unmarked subfolders, see
        :data:`SEQUENCE_MARKERS`, are ignored).
      skip_bad: skip a sequence folder that fails to open, printing ``skipped <path>: <error>``
        on stderr, instead of raising.
      **reader_kwargs: passed to the TUM and KITTI readers (:func:`open_sequence`), e.g.
        ``require_groundtruth=False`` where poses are not needed (flow extraction).
    Returns:
      the sequences in order (a parent's subfolders sorted by name), as an
      :class:`OpenedSequences` list whose ``skipped`` holds ``(folder, error)`` of each folder
      skipped.
    Raises:
      FileNotFoundError: a path that does not exist, is not a folder or holds no sequence.
      FileNotFoundError / ValueError: a broken sequence folder named in ``paths``, the reader's
        own error (unless ``skip_bad``).
      SequenceOpenError: a parent folder with broken sequence folders, all listed (unless
        ``skip_bad``); with ``skip_bad``, every sequence folder broken.
    """
    out = OpenedSequences()

    def attempt(folder: Path) -> Exception | None:
        try:
            out.append(open_sequence(folder, **reader_kwargs))
        except (OSError, ValueError) as e:
            if skip_bad:
                out.skipped.append((folder, e))
                print(f"skipped {folder}: {_one_line(e)}", file=sys.stderr, flush=True)
            return e
        return None

    for path in map(Path, paths):
        if not path.exists():
            raise FileNotFoundError(f"{path}: no such sequence folder")
        if not path.is_dir():
            raise FileNotFoundError(f"{path}: not a folder (expected a sequence folder)")
        if is_sequence_folder(path):
            e = attempt(path)
            if e is not None and not skip_bad:
                raise e
            continue
        subs = sorted(p for p in path.iterdir() if is_sequence_folder(p))
        if not subs:
            raise FileNotFoundError(
                f"{path}: neither a sequence folder nor one holding any (no subfolder holds any "
                f"of {', '.join(SEQUENCE_MARKERS)})"
            )
        failed = [(sub, e) for sub in subs if (e := attempt(sub)) is not None]
        if failed and not skip_bad:
            lines = "".join(f"\n  {sub.name}: {_one_line(e)}" for sub, e in failed)
            raise SequenceOpenError(
                f"{path}: {len(failed)} of {len(subs)} sequence folders could not be opened "
                f"(skip_bad=True skips them):{lines}",
                failed,
            )
    if not out and out.skipped:
        lines = "".join(f"\n  {p}: {_one_line(e)}" for p, e in out.skipped)
        raise SequenceOpenError(
            f"no sequence could be opened ({len(out.skipped)} skipped):{lines}", out.skipped
        )
    return out
