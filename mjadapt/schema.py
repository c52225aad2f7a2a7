"""Turn TOML tables into frozen dataclasses, with one-line errors.

Every table of a task file is described by a frozen dataclass: its fields are
the schema (name, type, default) and its ``check()`` method rejects impossible
values. ``build(cls, table, where)`` reports an unknown key, a missing field, a
wrong type or an impossible value as a single :class:`TaskError` line naming the
file, the table, the field and the value.

Numbers must be finite and at most ``MAX_MAGNITUDE`` in size unless the field
declares ``metadata={"allow_inf": True}``; names that end up in file paths
(task, variant, method) must match :data:`NAME_PATTERN` (:func:`check_name`).
"""

from __future__ import annotations

import dataclasses
import math
import re
import types
import typing
from typing import Any


class TaskError(ValueError):
    """A task file or a request for a task/variant is invalid (one-line message)."""


# Task, variant and method names become file and folder names (runs/, .cache/, recordings),
# so one pattern for all: lower-case letters, digits and _ . + = @ ~ - (for derived names such
# as ``deploy+wheelbase=1.9`` or ``grid@10~online+cmp``), never a path separator, never ``..``,
# never a leading dot.
NAME_PATTERN = re.compile(r"[a-z0-9][a-z0-9_.+=@~-]{0,99}")
#: A plug-in optimiser named by its class, ``module.path:Class`` (dotted identifiers, one colon).
#: The one form of method name outside NAME_PATTERN: method names never become file or
#: folder names (runs are named by task, variant and seed; recordings escape them).
IMPORT_PATH = re.compile(r"[A-Za-z_]\w*(\.[A-Za-z_]\w*)*:[A-Za-z_]\w*(\.[A-Za-z_]\w*)*")
MAX_MAGNITUDE = 1e9   # beyond this a physical parameter is a typo, and float models overflow


def show(value: Any, limit: int = 60) -> str:
    """``repr(value)`` cut to ``limit`` characters: an error line echoes what it rejects, but
    a value of thousands of characters (or nested thousands deep) must not become the line."""
    try:
        text = repr(value)
    except RecursionError:
        return "<nested too deeply>"
    return text if len(text) <= limit else text[: limit - 5] + "...." + text[-1]


def check_name(kind: str, name: Any) -> str:
    """``name`` if it is a valid task/variant/method name, else a one-line TaskError."""
    if not isinstance(name, str) or not NAME_PATTERN.fullmatch(name) or ".." in name:
        raise TaskError(f"{kind} {show(name)}: not a valid name (lower-case letters, digits and "
                        f"_ . + = @ ~ -, starting with a letter or digit, no '/' or '..')")
    return name


def check_method_name(name: Any) -> str:
    """A method spec's name: NAME_PATTERN, or ``module.path:Class`` followed by suffixes that
    match it (``mypkg.opt:Shooting@10+cmp``); else a one-line TaskError."""
    if isinstance(name, str):
        head = re.match(r"[^@+]*", name).group(0)
        if IMPORT_PATH.fullmatch(head):
            rest = name[len(head):]
            if not rest or (re.fullmatch(r"[a-z0-9_.+=@-]{1,99}", rest) and ".." not in rest):
                return name
    return check_name("method", name)


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", str(tp))


def _coerce(value: Any, tp: Any, where: str, allow_inf: bool = False) -> Any:
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        options = typing.get_args(tp)
        if value is None and type(None) in options:
            return None
        errors = []
        for option in options:
            if option is type(None):
                continue
            try:
                return _coerce(value, option, where, allow_inf)
            except TaskError as err:
                errors.append(err)
        if len(errors) == 1:  # `float | None`: the float's own message says more
            raise errors[0]
        raise TaskError(f"{where} = {show(value)}: expected {tp}")
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise TaskError(f"{where} = {show(value)}: expected a list")
        inner = args[0]
        return tuple(_coerce(v, inner, f"{where}[{i}]", allow_inf) for i, v in enumerate(value))
    if dataclasses.is_dataclass(tp):   # a table inside a table (e.g. a schedule entry)
        return value if isinstance(value, tp) else build(tp, value, where)
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise TaskError(f"{where} = {show(value)}: expected a number")
        x = float(value)
        if math.isnan(x) or (math.isinf(x) and not allow_inf):
            raise TaskError(f"{where} = {show(value)}: must be a finite number")
        if math.isfinite(x) and abs(x) > MAX_MAGNITUDE:
            raise TaskError(f"{where} = {show(value)}: magnitude must be <= {MAX_MAGNITUDE:g}")
        return x
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise TaskError(f"{where} = {show(value)}: expected an integer")
        if abs(value) > 2 ** 32 - 1:
            raise TaskError(f"{where} = {show(value)}: magnitude must be < 2**32")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise TaskError(f"{where} = {show(value)}: expected true or false")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise TaskError(f"{where} = {show(value)}: expected a string")
        return value
    raise TaskError(f"{where}: unsupported schema type {_type_name(tp)}")


def build(cls: type, table: Any, where: str) -> Any:
    """Validate ``table`` against dataclass ``cls``; ``where`` prefixes errors."""
    if not isinstance(table, dict):
        raise TaskError(f"{where} = {show(table)}: expected a table")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for key in table:
        if key not in fields:
            raise TaskError(f"{where}: unknown key {show(key)} (known: {', '.join(fields)})")
    values = {}
    for name, f in fields.items():
        if name in table:
            values[name] = _coerce(table[name], hints[name], f"{where} {name}",
                                   bool(f.metadata.get("allow_inf")))
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise TaskError(f"{where}: missing field {show(name)}")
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
        raise ValueError(f"{field} = {show(value)}: {why}")


def require_layers(field: str, sizes: tuple[int, ...], max_width: int = 4096, max_layers: int = 16) -> None:
    """Hidden layer sizes of a network: at least one layer, each 1..max_width units."""
    require(0 < len(sizes) <= max_layers, field, sizes, f"needs 1 to {max_layers} hidden layers")
    require(all(0 < h <= max_width for h in sizes), field, sizes, f"sizes must be in [1, {max_width}]")


def require_range(obj: Any, field: str, low: float, high: float) -> None:
    """``low <= obj.field <= high`` (inclusive), with the standard message."""
    value = getattr(obj, field)
    require(low <= value <= high, field, value, f"must be in [{low:g}, {high:g}]")


def as_dict(obj: Any) -> dict:
    """A JSON-ready dict of a schema dataclass (tuples become lists, inner tables dicts)."""
    out = {}
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if isinstance(v, tuple):
            v = [as_dict(x) if dataclasses.is_dataclass(x) else x for x in v]
        out[f.name] = v
    return out
