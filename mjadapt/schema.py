"""Turn TOML tables into frozen dataclasses, with one-line errors.

Every table of a task file is described by a frozen dataclass: its fields are
the schema (name, type, default) and its ``check()`` method rejects impossible
values. ``build(cls, table, where)`` reports an unknown key, a missing field, a
wrong type or an impossible value as a single :class:`TaskError` line naming the
file, the table, the field and the value.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from typing import Any


class TaskError(ValueError):
    """A task file or a request for a task/variant is invalid (one-line message)."""


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", str(tp))


def _coerce(value: Any, tp: Any, where: str) -> Any:
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        options = typing.get_args(tp)
        if value is None and type(None) in options:
            return None
        for option in options:
            if option is type(None):
                continue
            try:
                return _coerce(value, option, where)
            except TaskError:
                continue
        raise TaskError(f"{where} = {value!r}: expected {tp}")
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise TaskError(f"{where} = {value!r}: expected a list")
        inner = args[0]
        return tuple(_coerce(v, inner, f"{where}[{i}]") for i, v in enumerate(value))
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise TaskError(f"{where} = {value!r}: expected a number")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise TaskError(f"{where} = {value!r}: expected an integer")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise TaskError(f"{where} = {value!r}: expected true or false")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise TaskError(f"{where} = {value!r}: expected a string")
        return value
    raise TaskError(f"{where}: unsupported schema type {_type_name(tp)}")


def build(cls: type, table: Any, where: str) -> Any:
    """Validate ``table`` against dataclass ``cls``; ``where`` prefixes errors."""
    if not isinstance(table, dict):
        raise TaskError(f"{where} = {table!r}: expected a table")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for key in table:
        if key not in fields:
            raise TaskError(f"{where}: unknown key {key!r} (known: {', '.join(fields)})")
    values = {}
    for name, f in fields.items():
        if name in table:
            values[name] = _coerce(table[name], hints[name], f"{where} {name}")
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise TaskError(f"{where}: missing field {name!r}")
    obj = cls(**values)
    check = getattr(obj, "check", None)
    if check is not None:
        try:
            check()
        except ValueError as err:
            raise TaskError(f"{where} {err}") from None
    return obj


def require(condition: bool, field: str, value: Any, why: str) -> None:
    """Raise the ``field = value: why`` error used by ``check()`` methods."""
    if not condition:
        raise ValueError(f"{field} = {value!r}: {why}")


def as_dict(obj: Any) -> dict:
    """A JSON-ready dict of a schema dataclass (tuples become lists)."""
    out = {}
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        out[f.name] = list(v) if isinstance(v, tuple) else v
    return out
