"""UCF-101 split files, read exactly as the official release writes them.

``ucfTrainTestlist/classInd.txt``: lines ``1 ApplyEyeMakeup`` (1-based). ``trainlist0N.txt``:
``ApplyEyeMakeup/v_ApplyEyeMakeup_g08_c01.avi 1``; ``testlist0N.txt``: the path only. The official
files have CRLF line endings. Quirk: the folder ``HandstandPushups/`` holds files named
``v_HandStandPushups_*`` and the lists say ``HandstandPushups/v_HandStandPushups_...``: paths are
kept as the lists write them and resolved case-insensitively on disk
(:func:`introspect_jax.data.splits.resolve_video`). Split sizes (train/test): 9537/3783,
9586/3734, 9624/3696.

Checks (:class:`~introspect_jax.data.splits.SplitFileError` naming file and line):
``classInd.txt`` indices run 1, 2, 3, ... with none repeated, and no class name is repeated
(compared case-insensitively, as the lists' folders are matched); every list line names a known
class folder with ``.avi``, train labels match the folder's class; no video is in both the train
and the test list of the split (both files and lines named).
"""

from __future__ import annotations

import os
import re

from introspect_jax.data.splits import (
    Entry,
    Source,
    SplitFileError,
    check_disjoint,
    check_split,
    drop_missing,
    read_lines,
)


def load_ucf101_split(
    annotation_dir: str | os.PathLike, split: int, *, video_root: str | os.PathLike | None = None
) -> tuple[list[Entry], list[Entry], list[str]]:
    """Reads ``classInd.txt``, ``trainlist0{split}.txt`` and ``testlist0{split}.txt``.

    Args:
      annotation_dir: the ``ucfTrainTestlist`` folder.
      split: 1, 2 or 3.
      video_root: the ``UCF-101`` folder; when given, missing videos are reported and dropped.
    Returns:
      ``(train, test, class_names)``; labels 0-based, in ``classInd.txt`` order.
    Raises:
      SplitFileError: a missing file, a malformed line, a repeated class index or name in
        ``classInd.txt``, or a video in both lists (file and line number named).
    """
    d = os.fspath(annotation_dir)
    check_split(split)
    class_file = os.path.join(d, "classInd.txt")
    names: list[str] = []
    index_line: dict[int, int] = {}
    name_line: dict[str, tuple[int, str]] = {}
    for ln, line in read_lines(class_file):
        m = re.fullmatch(r"(\d+)\s+(\S+)", line)
        if not m:
            raise SplitFileError(f"{class_file}:{ln}: expected '<index> <ClassName>', got {line!r}")
        idx, name = int(m.group(1)), m.group(2)
        if idx in index_line:
            raise SplitFileError(
                f"{class_file}:{ln}: class index {idx} already used at line {index_line[idx]}"
            )
        if name.lower() in name_line:
            first_ln, first = name_line[name.lower()]
            raise SplitFileError(
                f"{class_file}:{ln}: class {name!r} already listed at line {first_ln}"
                + (
                    f" (as {first!r}; names are matched case-insensitively)"
                    if first != name
                    else ""
                )
            )
        index_line[idx] = ln
        name_line[name.lower()] = (ln, name)
        if idx != len(names) + 1:
            raise SplitFileError(
                f"{class_file}:{ln}: class index {idx} out of order (expected {len(names) + 1})"
            )
        names.append(name)
    by_lower = {n.lower(): i for i, n in enumerate(names)}

    def parse(path: str, with_label: bool) -> tuple[list[Entry], list[Source]]:
        out, src = [], []
        for ln, line in read_lines(path):
            parts = line.split()
            if len(parts) != (2 if with_label else 1):
                raise SplitFileError(f"{path}:{ln}: malformed line {line!r}")
            rel = parts[0].replace("\\", "/")
            folder = rel.split("/")[0] if "/" in rel else ""
            if not folder or not rel.lower().endswith(".avi"):
                raise SplitFileError(f"{path}:{ln}: expected '<Class>/<video>.avi', got {rel!r}")
            if folder.lower() not in by_lower:
                raise SplitFileError(f"{path}:{ln}: unknown class folder {folder!r}")
            label = by_lower[folder.lower()]
            if with_label:
                try:
                    lab1 = int(parts[1])
                except ValueError as e:
                    raise SplitFileError(
                        f"{path}:{ln}: label {parts[1]!r} is not an integer"
                    ) from e
                if lab1 != label + 1:
                    raise SplitFileError(
                        f"{path}:{ln}: label {lab1} does not match folder {folder!r} "
                        f"(class {label + 1} in classInd.txt)"
                    )
            out.append((rel, label))
            src.append((rel, path, ln))
        return out, src

    train, train_src = parse(os.path.join(d, f"trainlist0{split}.txt"), True)
    test, test_src = parse(os.path.join(d, f"testlist0{split}.txt"), False)
    check_disjoint(train_src, test_src, f"UCF-101 split {split}")
    root = None if video_root is None else os.fspath(video_root)
    return (
        drop_missing(train, root, f"UCF-101 split {split} train"),
        drop_missing(test, root, f"UCF-101 split {split} test"),
        names,
    )
