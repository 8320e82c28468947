"""A learned perception system's parameter files: ``params.msgpack`` (flax msgpack) and
``config.json`` (``{"name", "config"}``) in one folder, written and read through
:mod:`introspect_jax.artifacts` and checked against the estimator that loads them."""

from __future__ import annotations

import json
import os
from typing import Any

import jax
import numpy as np

from introspect_jax.artifacts import ArtifactError, read_meta, read_tree, save_artifact
from introspect_jax.configs import Config
from introspect_jax.perception.interface import PerceptionFileError

PARAMS_FILE = "params.msgpack"
CONFIG_FILE = "config.json"


def read_perception_meta(path: str | os.PathLike) -> dict:
    """``config.json`` of a perception folder (``{"name", "config"}``).

    Raises:
      PerceptionFileError: missing, unreadable or not an object (naming the file).
    """
    try:
        return read_meta(os.path.join(os.fspath(path), CONFIG_FILE))
    except ArtifactError as e:
        raise PerceptionFileError(str(e)) from e


def save_params(path: str | os.PathLike, name: str, config: Config, params: Any) -> str:
    """Writes ``params`` (flax msgpack) and ``{"name", "config"}`` (JSON) into folder ``path``.

    Both files are written to temporary names first and then renamed. Returns the folder.
    """
    meta = {"name": name, "config": config.to_dict()}
    save_artifact(path, params, meta, params_file=PARAMS_FILE, meta_file=CONFIG_FILE)
    return os.fspath(path)


def load_params(path: str | os.PathLike, name: str, config: Config, target: Any) -> Any:
    """Reads :func:`save_params`'s files and checks them against the estimator.

    Args:
      path: the folder.
      name: the estimator's registry name (must equal the file's).
      config: the estimator's config (must equal the file's, field by field).
      target: a parameter tree (arrays or ``jax.ShapeDtypeStruct``) of the expected structure,
        shapes and dtypes.

    Returns:
      The parameter tree (NumPy arrays) in ``target``'s structure.

    Raises:
      PerceptionFileError: a missing/unreadable file, or a name, config, structure, shape or
        dtype mismatch; the message names the file and the difference.
    """
    from flax import serialization

    directory = os.fspath(path)
    cfg_file = os.path.join(directory, CONFIG_FILE)
    par_file = os.path.join(directory, PARAMS_FILE)
    meta = read_perception_meta(directory)
    if meta.get("name") != name:
        raise PerceptionFileError(f"{cfg_file}: saved by {meta.get('name')!r}, not {name!r}")
    saved, want = meta.get("config", {}), json.loads(config.to_json())
    diff = sorted(k for k in set(saved) | set(want) if saved.get(k) != want.get(k))
    if diff:
        detail = ", ".join(f"{k}: file {saved.get(k)!r} vs {want.get(k)!r}" for k in diff)
        raise PerceptionFileError(f"{cfg_file}: config does not match the estimator ({detail})")
    try:
        raw = read_tree(par_file)
    except ArtifactError as e:
        raise PerceptionFileError(str(e)) from e
    try:
        params = serialization.from_state_dict(target, raw)
    except Exception as e:  # noqa: BLE001 - any decoding or structure error
        raise PerceptionFileError(f"{par_file}: unreadable or wrong structure ({e})") from e
    flat_t = jax.tree_util.tree_flatten_with_path(target)[0]
    flat_p = jax.tree.leaves(params)
    for (kp, t), p in zip(flat_t, flat_p, strict=True):
        p = np.asarray(p)
        if tuple(p.shape) != tuple(t.shape) or p.dtype != np.dtype(t.dtype):
            raise PerceptionFileError(
                f"{par_file}: {jax.tree_util.keystr(kp)} has shape {p.shape} {p.dtype}, "
                f"expected {tuple(t.shape)} {np.dtype(t.dtype)}"
            )
    return jax.tree.map(np.asarray, params)
