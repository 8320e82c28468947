"""Artifact files: a parameter tree as flax msgpack with a JSON file beside it, one convention.

Every trained thing the project hands from one run to another is written this way: the
pretrained temporal stack (``temporal_stack.msgpack`` + ``temporal_stack.json``), a learned
perception system (``params.msgpack`` + ``config.json``) and the online introspector
(``introspector.msgpack`` + ``introspector.json``). Each owner module names its own files and
checks what it reads against what it expects; this module only writes and reads the pair:

* :func:`save_artifact` writes both files to temporary names and renames them, so a killed run
  never leaves a half-written artifact under the real name; array leaves are stored as NumPy
  arrays, other leaves (strings, numbers) as they are. The JSON is ``indent=2, sort_keys``.
* :func:`load_artifact` reads them back; a missing file raises :class:`MissingArtifactError`
  (also a ``FileNotFoundError``), an unreadable one :class:`ArtifactError`; both name the file.

Owners raise :class:`ArtifactError` (or a subclass of it) for their own checks, so a caller
catching ``ArtifactError`` sees every artifact problem, each naming its file.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np


class ArtifactError(ValueError):
    """An artifact file that is unreadable or does not match what reads it (the message names
    the file)."""


class MissingArtifactError(ArtifactError, FileNotFoundError):
    """An artifact file that does not exist (the message names it and what writes it)."""


def _numpy_leaves(tree: Any) -> Any:
    import jax

    return jax.tree.map(lambda x: np.asarray(x) if hasattr(x, "shape") else x, tree)


def _write_atomic(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def save_artifact(
    directory: str | os.PathLike,
    tree: Any,
    meta: Mapping[str, Any],
    *,
    params_file: str,
    meta_file: str,
) -> Path:
    """Writes ``tree`` to ``directory/params_file`` (msgpack) and ``meta`` beside it (JSON).

    Args:
      directory: the folder (created when missing).
      tree: a pytree of arrays (JAX or NumPy) and plain values.
      meta: a JSON-serialisable mapping (configs as ``Config.to_dict()``).
      params_file, meta_file: the two file names (the owner module's constants).
    Returns:
      The path of the parameter file.
    """
    from flax import serialization

    folder = Path(directory)
    folder.mkdir(parents=True, exist_ok=True)
    blob = serialization.msgpack_serialize(_numpy_leaves(tree))
    _write_atomic(folder / params_file, blob)
    text = json.dumps(dict(meta), indent=2, sort_keys=True)
    _write_atomic(folder / meta_file, text.encode("utf-8"))
    return folder / params_file


def read_meta(path: str | os.PathLike, *, written_by: str = "") -> dict[str, Any]:
    """The JSON object in ``path``.

    Raises:
      MissingArtifactError: no such file (``written_by`` says what writes it).
      ArtifactError: not JSON, or not an object.
    """
    path = Path(path)
    if not path.is_file():
        hint = f" ({written_by})" if written_by else ""
        raise MissingArtifactError(f"{path} does not exist{hint}")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ArtifactError(f"{path}: unreadable ({e})") from e
    if not isinstance(data, dict):
        raise ArtifactError(f"{path}: expected a JSON object")
    return data


def read_tree(path: str | os.PathLike, *, written_by: str = "") -> Any:
    """The msgpack tree in ``path`` (NumPy arrays and plain values).

    Raises:
      MissingArtifactError: no such file.
      ArtifactError: not a msgpack tree.
    """
    from flax import serialization

    path = Path(path)
    if not path.is_file():
        hint = f" ({written_by})" if written_by else ""
        raise MissingArtifactError(f"{path} does not exist{hint}")
    try:
        return serialization.msgpack_restore(path.read_bytes())
    except Exception as e:  # noqa: BLE001 - any decoding error, named
        raise ArtifactError(f"{path}: unreadable ({e})") from e


def load_artifact(
    directory: str | os.PathLike,
    *,
    params_file: str,
    meta_file: str,
    written_by: str = "",
) -> tuple[Any, dict[str, Any], Path]:
    """Reads :func:`save_artifact`'s pair from ``directory`` (or from the parameter file's
    folder when ``directory`` is that file).

    Returns:
      ``(tree, meta, params_path)``; the meta is read first, so a mismatch the owner finds in
      it is reported before the (larger) parameter file is decoded.
    Raises:
      MissingArtifactError / ArtifactError: as :func:`read_meta` and :func:`read_tree`.
    """
    path = Path(directory)
    folder = path if not path.is_file() else path.parent
    pfile = folder / params_file if not path.is_file() else path
    meta = read_meta(folder / meta_file, written_by=written_by)
    return read_tree(pfile, written_by=written_by), meta, pfile
