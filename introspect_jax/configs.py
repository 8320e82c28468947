"""Typed, frozen configs with presets and a JSON round trip.

Every config in the project is a frozen dataclass deriving from :class:`Config`. Fields carry a
comment saying what they mean and in which unit. A config is turned into JSON with
:meth:`Config.to_json` (written beside every checkpoint and into every run folder) and read back
with :meth:`Config.from_json`, which rejects unknown keys with a clear error so that a typo in a
hand-edited file does not pass silently.

Presets follow big_vision's ``get_config(runlocal)`` idea: ``smoke`` is tiny (tests, seconds),
``demo`` runs on a laptop CPU in minutes, ``paper`` is the size of the paper (GPU).
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from collections.abc import Mapping
from typing import Any, TypeVar

C = TypeVar("C", bound="Config")

PRESETS = ("smoke", "demo", "paper")


def _from_value(tp: Any, value: Any, where: str) -> Any:
    """Converts a JSON value to the annotated field type ``tp`` (nested configs, tuples)."""
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp) and isinstance(tp, type) and issubclass(tp, Config):
        if not isinstance(value, Mapping):
            raise ValueError(f"{where}: expected an object for {tp.__name__}, got {value!r}")
        return tp.from_dict(value, _where=where)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if value is None:
            return None
        return _from_value(args[0], value, where) if len(args) == 1 else value
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, list | tuple):
            raise ValueError(f"{where}: expected a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_from_value(args[0], v, f"{where}[{i}]") for i, v in enumerate(value))
        return tuple(value)
    if origin in (dict, Mapping):
        return dict(value)
    if tp is float and isinstance(value, int):
        return float(value)
    return value


class Config:
    """Mixin for frozen dataclass configs: JSON round trip and keyword replace."""

    def replace(self: C, **changes: Any) -> C:
        """Returns a copy with ``changes`` applied (``dataclasses.replace``)."""
        return dataclasses.replace(self, **changes)  # type: ignore[type-var]

    def to_dict(self) -> dict[str, Any]:
        """A plain, JSON-serialisable dict (nested configs become dicts, tuples lists)."""

        def conv(v: Any) -> Any:
            if isinstance(v, Config):
                return v.to_dict()
            if isinstance(v, tuple | list):
                return [conv(x) for x in v]
            if isinstance(v, Mapping):
                return {k: conv(x) for k, x in v.items()}
            return v

        return {f.name: conv(getattr(self, f.name)) for f in dataclasses.fields(self)}  # type: ignore[arg-type]

    def to_json(self, indent: int | None = 2) -> str:
        return json.dumps(self.to_dict(), indent=indent, sort_keys=True)

    @classmethod
    def from_dict(cls: type[C], data: Mapping[str, Any], *, _where: str | None = None) -> C:
        """Builds the config from a dict; unknown keys raise ``ValueError`` naming them."""
        where = _where or cls.__name__
        hints = typing.get_type_hints(cls)
        names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(f"{where}: unknown config keys {unknown}; known: {sorted(names)}")
        kwargs = {k: _from_value(hints[k], v, f"{where}.{k}") for k, v in data.items()}
        return cls(**kwargs)

    @classmethod
    def from_json(cls: type[C], text: str) -> C:
        return cls.from_dict(json.loads(text))


def check_preset(name: str) -> str:
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose one of {PRESETS}")
    return name


def override(cfg: C, assignments: list[str] | tuple[str, ...]) -> C:
    """Applies ``key.sub=value`` overrides (values parsed as JSON, else as strings).

    Used by the experiment scripts' ``--set`` flag, e.g. ``--set optim.learning_rate=0.01``.
    """
    for item in assignments:
        if "=" not in item:
            raise ValueError(f"--set expects key=value, got {item!r}")
        key, raw = item.split("=", 1)
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        cfg = _set_path(cfg, key.split("."), value, key)
    return cfg


def _set_path(cfg: Any, path: list[str], value: Any, full: str) -> Any:
    names = {f.name for f in dataclasses.fields(cfg)}
    head = path[0]
    if head not in names:
        raise ValueError(f"--set {full}: {type(cfg).__name__} has no field {head!r}")
    if len(path) == 1:
        tp = typing.get_type_hints(type(cfg))[head]
        return dataclasses.replace(cfg, **{head: _from_value(tp, value, full)})
    return dataclasses.replace(cfg, **{head: _set_path(getattr(cfg, head), path[1:], value, full)})
