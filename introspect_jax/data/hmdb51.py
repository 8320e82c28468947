"""HMDB-51 split files, read exactly as the official release writes them.

``testTrainMulti_7030_splits/``: 153 files ``<class>_test_split{1,2,3}.txt`` with lines
``<video>.avi <tag>``: 1 = train, 2 = test, 0 = unused. There is no official class index; the
convention (used here) is the alphabetical order of the class names.
"""

from __future__ import annotations

import os

from introspect_jax.data.splits import Entry, SplitFileError, check_split, drop_missing, read_lines


def load_hmdb51_split(
    split_dir: str | os.PathLike, split: int, *, video_root: str | os.PathLike | None = None
) -> tuple[list[Entry], list[Entry], list[str]]:
    """Reads the ``<class>_test_split{split}.txt`` files of ``testTrainMulti_7030_splits``.

    Args:
      split_dir: the folder with the 153 split files.
      split: 1, 2 or 3.
      video_root: the folder with ``<class>/<video>.avi``; when given, missing videos are
        reported and dropped.
    Returns:
      ``(train, test, class_names)`` with relative paths ``<class>/<video>.avi``, labels in the
      alphabetical order of the class names; tag-0 (unused) videos are in neither list.
    Raises:
      SplitFileError: no split files, a malformed line or an unknown tag (file and line named).
    """
    d = os.fspath(split_dir)
    check_split(split)
    if not os.path.isdir(d):
        raise SplitFileError(f"HMDB-51 split folder not found: {d}")
    suffix = f"_test_split{split}.txt"
    files = sorted(f for f in os.listdir(d) if f.endswith(suffix))
    if not files:
        raise SplitFileError(f"{d}: no '*{suffix}' files (is this testTrainMulti_7030_splits?)")
    names = sorted(f[: -len(suffix)] for f in files)
    train: list[Entry] = []
    test: list[Entry] = []
    for label, name in enumerate(names):
        path = os.path.join(d, name + suffix)
        for ln, line in read_lines(path):
            parts = line.split()
            if len(parts) != 2 or not parts[0].lower().endswith(".avi"):
                raise SplitFileError(f"{path}:{ln}: expected '<video>.avi <tag>', got {line!r}")
            if parts[1] not in ("0", "1", "2"):
                raise SplitFileError(f"{path}:{ln}: tag {parts[1]!r} is not 0, 1 or 2")
            rel = f"{name}/{parts[0]}"
            if parts[1] == "1":
                train.append((rel, label))
            elif parts[1] == "2":
                test.append((rel, label))
    root = None if video_root is None else os.fspath(video_root)
    return (
        drop_missing(train, root, f"HMDB-51 split {split} train"),
        drop_missing(test, root, f"HMDB-51 split {split} test"),
        names,
    )
