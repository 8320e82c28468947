"""The perception registry: every system by name, and a learned one loaded from its folder.

It lives apart from the interface and the implementations, which it imports (they never import
it back).
"""

from __future__ import annotations

import os

from introspect_jax.perception.depth_cnn import DepthCNNPerception
from introspect_jax.perception.files import CONFIG_FILE, read_perception_meta
from introspect_jax.perception.interface import Perception, PerceptionFileError
from introspect_jax.perception.patch_regression import PatchRegressionPerception
from introspect_jax.perception.vo import VOPerception


def make_perception(name: str, **kwargs) -> Perception:
    """Builds a perception system by name.

    Args:
      name: ``"vo"`` (:class:`VOPerception`), ``"depth_cnn"``
        (:class:`~introspect_jax.perception.depth_cnn.DepthCNNPerception`) or
        ``"patch_regression"``
        (:class:`~introspect_jax.perception.patch_regression.PatchRegressionPerception`).
      **kwargs: passed to the class (``config=...``).

    Returns:
      The estimator; the learned ones need ``fit`` (or ``load``) before ``run``.
    """
    if name == "vo":
        return VOPerception(**kwargs)
    if name == "depth_cnn":
        return DepthCNNPerception(**kwargs)
    if name == "patch_regression":
        return PatchRegressionPerception(**kwargs)
    raise ValueError(f"unknown perception {name!r}; choose one of {PERCEPTIONS}")


PERCEPTIONS = ("vo", "depth_cnn", "patch_regression")


def load_perception(path: str | os.PathLike):
    """Builds a learned estimator from a folder written by its ``save`` (config from JSON).

    Args:
      path: the folder holding ``params.msgpack`` and ``config.json``.

    Returns:
      The fitted estimator.
    """
    cfg_file = os.path.join(os.fspath(path), CONFIG_FILE)
    meta = read_perception_meta(path)
    name = meta.get("name")
    if name not in ("depth_cnn", "patch_regression"):
        raise PerceptionFileError(f"{cfg_file}: 'name' is {name!r}, not a learned perception")
    cls = type(make_perception(name).config)
    try:
        cfg = cls.from_dict(meta.get("config", {}))
    except (ValueError, TypeError) as e:
        raise PerceptionFileError(f"{cfg_file}: bad config ({e})") from e
    return make_perception(name, config=cfg).load(path)
