"""Typed, frozen configs with presets and a JSON round trip.

Every config in the project is a frozen dataclass deriving from :class:`Config`. Fields carry a
comment saying what they mean and in which unit. A config is turned into JSON with
:meth:`Config.to_json` (written beside every checkpoint and into every run folder) and read back
with :meth:`Config.from_json`, which rejects unknown keys with a clear error so that a typo in a
hand-edited file does not pass silently.

Every config checks itself when it is built (:class:`Config` runs the checks before a
subclass's own ``__post_init__``), so a bad value stops a run before any work starts, with the
field named:

* **type**: each field against its annotation (after the lossless conversions: a list for a
  tuple field, NumPy integers and floats): ``int`` (not ``bool``, not ``2.5``), ``float``
  (an ``int`` is accepted; NaN is not), ``bool``, ``str``, ``Literal``, ``X | None``,
  ``tuple[X, ...]`` / ``tuple[X, Y]`` element by element, nested configs, mappings;
* **range**: a class's ``RANGES`` maps field names to a range, ``">= 1"``, ``"> 0"``,
  ``"<= 1"``, ``"[0, 1]"``, ``"(0, 1]"`` ... (applied to every element of a tuple field; a
  ``None`` value is not checked). :class:`ConfigError` (a ``ValueError``) names
  ``Class.field``, the value and what was expected.

Presets follow big_vision's ``get_config(runlocal)`` idea: ``smoke`` is tiny (tests, seconds),
``demo`` runs on a laptop CPU in minutes, ``paper`` is the size of the paper (GPU).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import numbers
import re
import sys
import types
import typing
from collections.abc import Mapping
from typing import Any, ClassVar, TypeVar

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
    if tp is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    return value


class ConfigError(ValueError):
    """A config value of the wrong type or out of its range (the message names the field)."""


def _type_name(tp: Any) -> str:
    if typing.get_origin(tp) is not None or isinstance(tp, types.UnionType):
        return str(tp).replace("typing.", "")
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def _type_ok(tp: Any, value: Any) -> bool:
    """Whether ``value`` fits the annotation ``tp`` (unknown annotations accept anything)."""
    origin = typing.get_origin(tp)
    if tp is Any or tp is typing.Any:
        return True
    if origin in (typing.Union, types.UnionType):
        return any(_type_ok(a, value) for a in typing.get_args(tp))
    if tp is type(None):
        return value is None
    if origin is typing.Literal:
        return value in typing.get_args(tp)
    if origin is tuple or tp is tuple:
        if not isinstance(value, tuple):
            return False
        args = typing.get_args(tp)
        if not args:
            return True
        if len(args) == 2 and args[1] is Ellipsis:
            return all(_type_ok(args[0], v) for v in value)
        return len(args) == len(value) and all(map(_type_ok, args, value))
    if origin in (dict, Mapping) or tp in (dict, Mapping):
        return isinstance(value, Mapping)
    if tp is bool:
        return isinstance(value, bool)
    if tp is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if tp is float:
        return (
            isinstance(value, int | float)
            and not isinstance(value, bool)
            and not (isinstance(value, float) and math.isnan(value))
        )
    if tp is str:
        return isinstance(value, str)
    if isinstance(tp, type):
        return isinstance(value, tp)
    return True


def _coerce(tp: Any, value: Any) -> Any:
    """The lossless conversions a config accepts before checking: a list (or tuple) for a
    tuple field becomes a tuple (element by element), a NumPy integer an ``int`` and a NumPy
    float a ``float``; anything else is returned as it is."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        if value is None:
            return None
        for arg in typing.get_args(tp):
            c = _coerce(arg, value)
            if _type_ok(arg, c):
                return c
        return value
    if (origin is tuple or tp is tuple) and isinstance(value, list | tuple):
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(args[0], v) for v in value)
        if args and len(args) == len(value):
            return tuple(map(_coerce, args, value))
        return tuple(value)
    if tp is int and isinstance(value, numbers.Integral) and not isinstance(value, bool):
        return int(value)
    if tp is float and isinstance(value, _np_floating()):
        return float(value)
    return value


def _np_floating() -> tuple[type, ...]:
    """NumPy's float scalar types when NumPy is imported (configs do not import it)."""
    np = sys.modules.get("numpy")
    return (np.floating,) if np is not None else ()


_RANGE = re.compile(r"^\s*(?:(>=|>|<=|<)\s*(\S+)|([\[(])\s*([^,]+),\s*([^\])]+)([\])]))\s*$")


@functools.cache
def _parse_range(spec: str) -> tuple[float, bool, float, bool]:
    """``">= 1"``, ``"(0, 1]"`` ... -> (low, low inclusive, high, high inclusive)."""
    m = _RANGE.match(spec)
    if not m:
        raise ValueError(f"bad range spec {spec!r}")
    op, bound, lb, lo, hi, rb = m.groups()
    if op:
        b = float(bound)
        return {
            ">=": (b, True, math.inf, True),
            ">": (b, False, math.inf, True),
            "<=": (-math.inf, True, b, True),
            "<": (-math.inf, True, b, False),
        }[op]
    return float(lo), lb == "[", float(hi), rb == "]"


def _in_range(value: Any, spec: str) -> bool:
    if value is None:
        return True
    if isinstance(value, tuple):
        return all(_in_range(v, spec) for v in value)
    if isinstance(value, bool) or not isinstance(value, int | float):
        return True  # the type check speaks for non-numbers
    lo, lo_in, hi, hi_in = _parse_range(spec)
    return (value >= lo if lo_in else value > lo) and (value <= hi if hi_in else value < hi)


@functools.cache
def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def validate(cfg: Config) -> None:
    """Checks every field of ``cfg`` against its annotation and its ``RANGES`` entry.

    Raises:
      ConfigError: naming ``Class.field``, the value and the type or range expected.
    """
    cls = type(cfg)
    hints = _hints(cls)
    ranges = cls.RANGES
    for f in dataclasses.fields(cfg):  # type: ignore[arg-type]
        value = getattr(cfg, f.name)
        tp = hints.get(f.name, Any)
        coerced = _coerce(tp, value)
        if coerced is not value:
            object.__setattr__(cfg, f.name, coerced)  # frozen: set once, while being built
            value = coerced
        if not _type_ok(tp, value):
            raise ConfigError(
                f"{cls.__name__}.{f.name}: expected {_type_name(tp)}, got {value!r} "
                f"({type(value).__name__})"
            )
        spec = ranges.get(f.name)
        if spec is not None and not _in_range(value, spec):
            raise ConfigError(f"{cls.__name__}.{f.name}: must be {spec.strip()}, got {value!r}")
    unknown = set(ranges) - {f.name for f in dataclasses.fields(cfg)}  # type: ignore[arg-type]
    if unknown:
        raise TypeError(f"{cls.__name__}.RANGES names no field: {sorted(unknown)}")


class Config:
    """Mixin for frozen dataclass configs: checked fields, JSON round trip, keyword replace.

    ``RANGES`` (a class attribute) maps field names to range specs checked with the types when
    an instance is built (:func:`validate`), before the class's own ``__post_init__``.
    """

    RANGES: ClassVar[Mapping[str, str]] = {}

    def __post_init__(self) -> None:
        validate(self)

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        own = cls.__dict__.get("__post_init__")
        if own is not None:  # run the checks first, then the subclass's own

            @functools.wraps(own)
            def __post_init__(self) -> None:
                validate(self)
                own(self)

            cls.__post_init__ = __post_init__  # type: ignore[method-assign]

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


def check_preset(name: str, extra: tuple[str, ...] = ()) -> str:
    """``name`` when it is one of :data:`PRESETS` (or of a script's ``extra`` presets)."""
    names = (*PRESETS, *extra)
    if name not in names:
        raise ValueError(f"unknown preset {name!r}; choose one of {names}")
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
        try:
            cfg = _set_path(cfg, key.split("."), value, key)
        except ConfigError as e:
            raise ConfigError(f"--set {item}: {e}") from None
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
