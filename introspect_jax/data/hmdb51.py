"""HMDB-51 split files, read exactly as the official release writes them.

``testTrainMulti_7030_splits/``: 153 files ``<class>_test_split{1,2,3}.txt`` with lines
``<video>.avi <tag>``: 1 = train, 2 = test, 0 = unused. There is no official class index; the
convention (used here) is the alphabetical order of the class names.

The class list is the set of classes with a split file, and it must be complete
(:class:`~introspect_jax.data.splits.SplitFileError` naming the missing files otherwise):

* every class with a file for some split needs one for the requested split too;
* ``classes=`` (names) or ``num_classes=`` (a count), when given, must match it exactly;
* given neither, a folder whose class names are all official HMDB-51 names
  (:data:`HMDB51_CLASSES`) is taken for the official release and must hold all 51 classes
  (pass ``classes=``/``num_classes=`` to read a subset); a folder with other names (the
  built-in dataset's, :mod:`introspect_jax.data.builtin_actions`) is checked for consistency
  across splits only.

A video tagged both 1 (train) and 2 (test) in a split raises naming the video, the file and
both lines (:func:`~introspect_jax.data.splits.check_disjoint`).
"""

from __future__ import annotations

import os
import re
from collections.abc import Iterable

from introspect_jax.data.splits import (
    Entry,
    Source,
    SplitFileError,
    check_disjoint,
    check_split,
    drop_missing,
    read_lines,
)

# The 51 classes of the official release (the <class> of its split files), alphabetical.
HMDB51_CLASSES = (
    "brush_hair", "cartwheel", "catch", "chew", "clap", "climb", "climb_stairs", "dive",
    "draw_sword", "dribble", "drink", "eat", "fall_floor", "fencing", "flic_flac", "golf",
    "handstand", "hit", "hug", "jump", "kick", "kick_ball", "kiss", "laugh", "pick", "pour",
    "pullup", "punch", "push", "pushup", "ride_bike", "ride_horse", "run", "shake_hands",
    "shoot_ball", "shoot_bow", "shoot_gun", "sit", "situp", "smile", "smoke", "somersault",
    "stand", "swing_baseball", "sword", "sword_exercise", "talk", "throw", "turn", "walk",
    "wave",
)  # fmt: skip

_SPLIT_FILE = re.compile(r"(.+)_test_split([123])\.txt")


def _files(names: Iterable[str], suffix: str, limit: int = 8) -> str:
    names = sorted(names)
    more = f" ... ({len(names)} in all)" if len(names) > limit else ""
    return ", ".join(n + suffix for n in names[:limit]) + more


def load_hmdb51_split(
    split_dir: str | os.PathLike,
    split: int,
    *,
    video_root: str | os.PathLike | None = None,
    classes: Iterable[str] | None = None,
    num_classes: int | None = None,
) -> tuple[list[Entry], list[Entry], list[str]]:
    """Reads the ``<class>_test_split{split}.txt`` files of ``testTrainMulti_7030_splits``.

    Args:
      split_dir: the folder with the 153 split files.
      split: 1, 2 or 3.
      video_root: the folder with ``<class>/<video>.avi``; when given, missing videos are
        reported and dropped.
      classes: the class names expected (exactly these need a file for ``split``).
      num_classes: the number of classes expected. With neither, see the module doc (51 for
        a folder of official class names).
    Returns:
      ``(train, test, class_names)`` with relative paths ``<class>/<video>.avi``, labels in the
      alphabetical order of the class names; tag-0 (unused) videos are in neither list.
    Raises:
      SplitFileError: no split files, a class's file missing for ``split`` (named), classes
        other than expected, a malformed line or an unknown tag, a video tagged both train and
        test (file and line named).
    """
    d = os.fspath(split_dir)
    check_split(split)
    if not os.path.isdir(d):
        raise SplitFileError(f"HMDB-51 split folder not found: {d}")
    suffix = f"_test_split{split}.txt"
    splits_of: dict[str, set[int]] = {}
    for f in os.listdir(d):
        m = _SPLIT_FILE.fullmatch(f)
        if m:
            splits_of.setdefault(m.group(1), set()).add(int(m.group(2)))
    names = sorted(c for c, s in splits_of.items() if split in s)
    if not names:
        raise SplitFileError(f"{d}: no '*{suffix}' files (is this testTrainMulti_7030_splits?)")
    lost = sorted(set(splits_of) - set(names))
    if lost:
        raise SplitFileError(
            f"{d}: missing {_files(lost, suffix)}: those classes have split files for split(s) "
            f"{', '.join(str(k) for k in sorted(set().union(*(splits_of[c] for c in lost))))} "
            f"but not for split {split}"
        )
    expected = None
    if classes is not None:
        expected = set(classes)
    elif num_classes is None and set(names) <= set(HMDB51_CLASSES):
        expected = set(HMDB51_CLASSES)
    if expected is not None:
        missing, extra = expected - set(names), set(names) - expected
        if missing:
            full = " (HMDB-51 has 51 classes; pass classes= or num_classes= for a subset)"
            raise SplitFileError(
                f"{d}: {len(names)} of {len(expected)} classes found; missing "
                f"{_files(missing, suffix)}" + (full if classes is None else "")
            )
        if extra:
            raise SplitFileError(f"{d}: files of classes not expected: {_files(extra, suffix)}")
    if num_classes is not None and len(names) != num_classes:
        raise SplitFileError(
            f"{d}: '*{suffix}' files of {len(names)} classes, expected {num_classes} classes"
        )
    train: list[Entry] = []
    test: list[Entry] = []
    train_src: list[Source] = []
    test_src: list[Source] = []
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
                train_src.append((rel, path, ln))
            elif parts[1] == "2":
                test.append((rel, label))
                test_src.append((rel, path, ln))
    check_disjoint(train_src, test_src, f"HMDB-51 split {split}")
    root = None if video_root is None else os.fspath(video_root)
    return (
        drop_missing(train, root, f"HMDB-51 split {split} train"),
        drop_missing(test, root, f"HMDB-51 split {split} test"),
        names,
    )
