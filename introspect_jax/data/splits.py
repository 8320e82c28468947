"""What the UCF-101 and HMDB-51 split readers share: line reading, errors, video lookup, the
train/test overlap check.

See ``introspect_jax.data.ucf101`` and ``introspect_jax.data.hmdb51`` for the formats. Both
readers raise :class:`SplitFileError` naming the file and line; among the checks is
:func:`check_disjoint`: a video listed in both the train and the test list of a split (paths
compared case-insensitively, as they are resolved on disk) names the video and both places.
"""

from __future__ import annotations

import os
import warnings

Entry = tuple[str, int]
Source = tuple[str, str, int]  # (relative video path, split file, line number)


class SplitFileError(ValueError):
    """A split or class-index file that is missing or malformed (names the file and line)."""


def read_lines(path: str) -> list[tuple[int, str]]:
    if not os.path.isfile(path):
        raise SplitFileError(f"split file not found: {path}")
    with open(path, "rb") as f:
        raw = f.read()
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise SplitFileError(f"{path}: not a text file ({e})") from e
    out = []
    for i, line in enumerate(text.splitlines(), 1):  # handles \r\n and \n
        line = line.strip()
        if line:
            out.append((i, line))
    if not out:
        raise SplitFileError(f"{path}: the file is empty")
    return out


def check_disjoint(train: list[Source], test: list[Source], what: str) -> None:
    """Raises :class:`SplitFileError` when a video is in both ``train`` and ``test``.

    Args:
      train, test: ``(video, file, line)`` of each list entry.
      what: the split to name in the error, e.g. ``"UCF-101 split 1"``.
    """
    first = {}
    for rel, path, ln in train:
        first.setdefault(rel.replace("\\", "/").lower(), (path, ln))
    for rel, path, ln in test:
        hit = first.get(rel.replace("\\", "/").lower())
        if hit is not None:
            raise SplitFileError(
                f"{what}: video {rel!r} is in both the train list ({hit[0]}:{hit[1]}) and the "
                f"test list ({path}:{ln})"
            )


def check_split(split: int) -> int:
    if split not in (1, 2, 3):
        raise ValueError(f"split must be 1, 2 or 3, got {split!r}")
    return split


def resolve_video(video_root: str, rel: str) -> str | None:
    """The file for ``rel`` under ``video_root``, matching names case-insensitively if needed."""
    exact = os.path.join(video_root, rel)
    if os.path.isfile(exact):
        return exact
    cur = video_root
    for part in rel.replace("\\", "/").split("/"):
        try:
            names = os.listdir(cur)
        except OSError:
            return None
        match = [n for n in names if n.lower() == part.lower()]
        if not match:
            return None
        cur = os.path.join(cur, match[0])
    return cur if os.path.isfile(cur) else None


def drop_missing(entries: list[Entry], video_root: str | None, what: str) -> list[Entry]:
    if video_root is None:
        return entries
    kept, missing = [], []
    for rel, label in entries:
        (kept if resolve_video(video_root, rel) else missing).append((rel, label))
    if missing:
        names = ", ".join(r for r, _ in missing[:5]) + (" ..." if len(missing) > 5 else "")
        warnings.warn(
            f"{what}: {len(missing)} of {len(entries)} listed videos are missing under "
            f"{video_root}: {names}",
            stacklevel=3,
        )
        print(f"{what}: {len(missing)} listed videos missing (left out)")
    return kept
