"""Typed configuration from TOML tables: frozen dataclasses, checked field by field.

A dataclass field may carry metadata:

``unit``, ``doc``
    shown by ``rig config show``;
``gt``, ``ge``, ``lt``, ``le``
    numeric bounds;
``choices``
    the allowed values of a string.

Unknown keys, wrong types and out-of-range values raise :class:`ConfigError` whose message
starts with the key path, e.g. ``controller.k_R: must be > 0, got -1``. A ``ValueError`` raised
by a dataclass's ``__post_init__`` is re-raised with the section path in front.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import re
import types
import typing
from collections.abc import Mapping
from typing import Any, TypeVar, get_args, get_origin, get_type_hints

from drivers.errors import ConfigError

T = TypeVar("T")

_META_KEYS = frozenset({"unit", "doc", "gt", "ge", "lt", "le", "choices"})


# A key that TOML would accept bare (letters, digits, '-', '_') is shown as is; any other key
# (empty, with whitespace, control characters, dots, quotes, ...) is shown quoted, repr()-style,
# so that an error message stays one line and its key path stays unambiguous.
_BARE_KEY = re.compile(r"[A-Za-z0-9_-]+")


def show_key(key: object) -> str:
    """``key`` as it appears in an error message: bare if TOML allows it bare, else quoted."""
    if isinstance(key, str) and _BARE_KEY.fullmatch(key):
        return key
    return repr(key)


def _join(path: str, key: object) -> str:
    k = show_key(key)
    return f"{path}.{k}" if path else k


def _show(value: Any) -> str:
    if isinstance(value, str):
        return repr(value)
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, dict):
        return "a table"
    try:
        return repr(value)
    except ValueError:  # an integer of more digits than int -> str allows (4300)
        return f"an integer of {value.bit_length()} bits"


def _num(value: int | float) -> str:
    """A number for a message; an integer too large for a float is shown exactly."""
    try:
        return f"{value:g}"
    except OverflowError:
        return _show(value)


def _type_name(tp: Any) -> str:
    origin = get_origin(tp)
    if tp is float:
        return "a number"
    if tp is int:
        return "an integer"
    if tp is bool:
        return "true or false"
    if tp is str:
        return "a string"
    if origin is tuple:
        args = get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of {_type_name(args[0]).removeprefix('a ').removeprefix('an ')}s"
        return f"a list of {len(args)} values"
    if dataclasses.is_dataclass(tp):
        return "a table"
    return str(tp)


def convert(tp: Any, value: Any, path: str) -> Any:
    """Check ``value`` against the annotation ``tp`` and convert it (lists -> tuples)."""
    origin = get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return convert(arg, value, path)
            except ConfigError as err:
                errors.append(str(err))
        raise ConfigError(errors[0] if len(errors) == 1 else f"{path}: unexpected {_show(value)}")
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{path}: must be a number, got {_show(value)}")
        try:
            f = float(value)
        except OverflowError:  # an integer beyond the float range
            raise ConfigError(f"{path}: must be finite, got {_show(value)}") from None
        if not math.isfinite(f):
            raise ConfigError(f"{path}: must be finite, got {_show(value)}")
        return f
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{path}: must be an integer, got {_show(value)}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{path}: must be true or false, got {_show(value)}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{path}: must be a string, got {_show(value)}")
        return value
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{path}: must be {_type_name(tp)}, got {_show(value)}")
        args = get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(convert(args[0], v, f"{path}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{path}: must have {len(args)} values, got {len(value)}")
        return tuple(
            convert(a, v, f"{path}[{i}]") for i, (a, v) in enumerate(zip(args, value, strict=True))
        )
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        if not isinstance(value, Mapping):
            raise ConfigError(f"{path}: must be a table, got {_show(value)}")
        return load(tp, value, path)
    raise TypeError(f"{path}: unsupported annotation {tp!r}")  # a programming error


def check_bounds(meta: Mapping[str, Any], value: Any, path: str) -> None:
    unknown = set(meta) - _META_KEYS
    if unknown:
        raise TypeError(f"{path}: unknown field metadata {sorted(unknown)}")  # programming error
    if isinstance(value, int | float) and not isinstance(value, bool):
        for key, op, ok in (
            ("gt", ">", lambda a, b: a > b),
            ("ge", ">=", lambda a, b: a >= b),
            ("lt", "<", lambda a, b: a < b),
            ("le", "<=", lambda a, b: a <= b),
        ):
            if key in meta and not ok(value, meta[key]):
                raise ConfigError(f"{path}: must be {op} {meta[key]:g}, got {_num(value)}")
    if isinstance(value, tuple):
        for i, v in enumerate(value):
            check_bounds(
                {k: m for k, m in meta.items() if k in ("gt", "ge", "lt", "le")}, v, f"{path}[{i}]"
            )
    choices = meta.get("choices")
    if choices is not None and value not in choices:
        raise ConfigError(
            f"{path}: must be one of {', '.join(map(str, choices))}; got {_show(value)}"
        )


@functools.cache
def _shape(cls: type[Any]) -> tuple[dict[str, Any], dict[str, dataclasses.Field[Any]]]:
    """A config dataclass's type hints and init fields: get_type_hints evaluates every string
    annotation again on each call (6-10 ms of each configuration loaded)."""
    return get_type_hints(cls), {f.name: f for f in dataclasses.fields(cls) if f.init}


def load(cls: type[T], data: Mapping[str, Any], path: str = "") -> T:
    """Build the frozen dataclass ``cls`` from the mapping ``data``; see the module docstring."""
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"{cls!r} is not a dataclass")
    hints, fields = _shape(cls)
    unknown = [k for k in data if k not in fields]
    if unknown:
        valid = ", ".join(sorted(fields)) or "(none)"
        raise ConfigError(f"{_join(path, unknown[0])}: unknown key; valid keys here: {valid}")
    kwargs: dict[str, Any] = {}
    for name, f in fields.items():
        sub = _join(path, name)
        if name in data:
            value = convert(hints[name], data[name], sub)
            check_bounds(f.metadata, value, sub)
            kwargs[name] = value
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise ConfigError(f"{sub}: missing (required)")
    try:
        return cls(**kwargs)
    except ValueError as err:
        if isinstance(err, ConfigError):
            raise
        raise ConfigError(f"{path}.{err}" if path else str(err)) from err


def describe(obj: Any, path: str = "") -> list[tuple[str, Any, str, str]]:
    """Flatten a config object into rows (key path, value, unit, doc) for display."""
    rows: list[tuple[str, Any, str, str]] = []
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        sub = _join(path, f.name)
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            rows.extend(describe(value, sub))
        elif isinstance(value, tuple) and value and dataclasses.is_dataclass(value[0]):
            for i, item in enumerate(value):
                rows.extend(describe(item, f"{sub}[{i}]"))
        else:
            rows.append(
                (sub, value, str(f.metadata.get("unit", "")), str(f.metadata.get("doc", "")))
            )
    return rows


def to_dict(obj: Any) -> Any:
    """A config object as plain TOML/JSON-able data (tuples become lists)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, tuple | list):
        return [to_dict(v) for v in obj]
    return obj
