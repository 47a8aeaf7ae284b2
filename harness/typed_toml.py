"""Typed configuration from TOML tables: coercion to type hints, and TOML writing.

:func:`build_dataclass` validates a TOML table against a frozen dataclass from its type
hints (unknown keys with a "did you mean" suggestion, wrong types, wrong number of
entries) and reports the first defect as a :class:`FieldError` carrying the dotted field
path. :func:`to_toml` writes nested mappings back as TOML text (the standard library
reads TOML but does not write it).
"""

from __future__ import annotations

import dataclasses
import difflib
import enum
import json
import math
import re
import types
import typing
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np


class FieldError(Exception):
    """Internal: a defect at a field path, turned into a ScenarioError with the file name."""

    def __init__(self, path: str, message: str) -> None:
        super().__init__(f"{path}: {message}" if path else message)
        self.path = path
        self.message = message


def join_path(path: str, key: str | int) -> str:
    if isinstance(key, int):
        return f"{path}[{key}]"
    return f"{path}.{key}" if path else key


def describe(value: Any) -> str:
    """Short description of a found value for error messages: its TOML type and value."""
    kind = {
        bool: "boolean",
        int: "integer",
        float: "float",
        str: "string",
        list: "array",
        dict: "table",
    }.get(type(value), type(value).__name__)
    text = repr(value)
    if len(text) > 60:
        text = text[:57] + "..."
    return f"{kind} {text}"


def unknown_key(path: str, key: str, known: Sequence[str]) -> FieldError:
    close = difflib.get_close_matches(key, list(known), n=1, cutoff=0.6)
    hint = f"; did you mean {close[0]!r}?" if close else ""
    return FieldError(
        join_path(path, key),
        f"unknown key {key!r}{hint} (expected one of: {', '.join(sorted(known))})",
    )


def check_keys(table: Mapping[str, Any], path: str, known: Sequence[str]) -> None:
    for key in table:
        if key not in known:
            raise unknown_key(path, key, known)


def require(table: Mapping[str, Any], key: str, path: str, expected: str) -> Any:
    if key not in table:
        typo = difflib.get_close_matches(key, [str(k) for k in table], n=1, cutoff=0.6)
        if typo:  # a misspelt required key: name the typo, not only the absence
            raise FieldError(
                join_path(path, typo[0]),
                f"unknown key {typo[0]!r}; did you mean {key!r}? ({key} is required: {expected})",
            )
        raise FieldError(join_path(path, key), f"missing required field; expected {expected}")
    return table[key]


# --------------------------------------------------------------------------------------
# Generic coercion of TOML values to type hints
# --------------------------------------------------------------------------------------


def type_name(hint: Any) -> str:
    origin = typing.get_origin(hint)
    if hint is float:
        return "a number"
    if hint is int:
        return "an integer"
    if hint is bool:
        return "a boolean"
    if hint is str:
        return "a string"
    if origin is typing.Literal:
        return "one of " + ", ".join(repr(a) for a in typing.get_args(hint))
    if origin in (typing.Union, types.UnionType):
        return " or ".join(type_name(a) for a in typing.get_args(hint) if a is not type(None))
    if origin in (tuple, list, Sequence):
        args = typing.get_args(hint)
        if origin is tuple and args and args[-1] is not Ellipsis:
            return f"an array of {len(args)} entries ({', '.join(type_name(a) for a in args)})"
        inner = type_name(args[0]) if args else "values"
        return f"an array of {inner}"
    if hint is np.ndarray:
        return "an array of numbers"
    if isinstance(hint, type) and issubclass(hint, enum.Enum):
        return "one of " + ", ".join(repr(m.value) for m in hint)
    if dataclasses.is_dataclass(hint):
        return f"a table of {hint.__name__} fields"
    return getattr(hint, "__name__", str(hint))


def coerce(value: Any, hint: Any, path: str, shape: tuple[int, ...] | None = None) -> Any:
    """Convert a TOML value to the Python value a type hint asks for, or raise FieldError."""
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if hint is Any or hint is object:
        return value
    if origin in (typing.Union, types.UnionType):
        options = [a for a in args if a is not type(None)]
        first_error: FieldError | None = None
        for option in options:
            try:
                return coerce(value, option, path, shape)
            except FieldError as err:
                first_error = first_error or err
        if len(options) == 1 and first_error is not None:
            raise first_error
        raise FieldError(path, f"found {describe(value)}; expected {type_name(hint)}")
    if origin is typing.Literal:
        if value in args and type(value) in {type(a) for a in args}:
            return value
        raise FieldError(path, f"found {describe(value)}; expected {type_name(hint)}")
    if hint is bool:
        if isinstance(value, bool):
            return value
    elif hint is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    elif hint is float:
        if isinstance(value, int | float) and not isinstance(value, bool):
            return float(value)
    elif hint is str:
        if isinstance(value, str):
            return value
    elif isinstance(hint, type) and issubclass(hint, enum.Enum):
        for member in hint:
            if value == member.value:
                return member
    elif hint is np.ndarray:
        return coerce_array(value, path, shape)
    elif origin in (tuple, list, Sequence) or hint in (tuple, list):
        if not isinstance(value, list):
            raise FieldError(path, f"found {describe(value)}; expected {type_name(hint)}")
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                raise FieldError(
                    path,
                    f"found an array of {len(value)} entries; expected {type_name(hint)}",
                )
            return tuple(
                coerce(v, a, join_path(path, i))
                for i, (v, a) in enumerate(zip(value, args, strict=True))
            )
        inner = args[0] if args else Any
        if shape is not None and len(value) != shape[0]:
            raise FieldError(
                path, f"found an array of {len(value)} entries; expected {shape[0]} entries"
            )
        items = [coerce(v, inner, join_path(path, i)) for i, v in enumerate(value)]
        return items if origin is list or hint is list else tuple(items)
    elif origin in (dict, Mapping) or hint in (dict, Mapping):
        if not isinstance(value, dict):
            raise FieldError(path, f"found {describe(value)}; expected a table")
        inner = args[1] if len(args) == 2 else Any
        return {k: coerce(v, inner, join_path(path, k)) for k, v in value.items()}
    elif dataclasses.is_dataclass(hint) and isinstance(hint, type):
        if not isinstance(value, dict):
            raise FieldError(path, f"found {describe(value)}; expected {type_name(hint)}")
        return build_dataclass(hint, value, path)
    elif isinstance(hint, type):
        if isinstance(value, hint):
            return value
    else:  # an annotation we cannot interpret: accept as given
        return value
    raise FieldError(path, f"found {describe(value)}; expected {type_name(hint)}")


def coerce_array(value: Any, path: str, shape: tuple[int, ...] | None) -> np.ndarray:
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise FieldError(
            path, f"found {describe(value)}; expected a (nested) array of numbers"
        ) from None
    if arr.dtype == object or (isinstance(value, list) and _has_bool(value)):
        raise FieldError(path, f"found {describe(value)}; expected a (nested) array of numbers")
    if shape is not None and arr.shape != tuple(shape):
        raise FieldError(path, f"found shape {arr.shape}; expected shape {tuple(shape)}")
    return arr


def _has_bool(value: Any) -> bool:
    if isinstance(value, bool):
        return True
    if isinstance(value, list):
        return any(_has_bool(v) for v in value)
    return False


def build_dataclass(
    cls: type, table: Mapping[str, Any], path: str, skip: Sequence[str] = ()
) -> Any:
    """Build dataclass ``cls`` from a TOML table, validating every key against its type hints.

    Fields listed in ``skip`` are not accepted from the table (the scenario sets them).
    A field's ``metadata["shape"]`` (a tuple of ints) fixes an array's shape. Errors from
    the dataclass's own ``__post_init__`` are reported at ``path``.
    """
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init and f.name not in skip}
    check_keys(table, path, list(fields))
    kwargs: dict[str, Any] = {}
    for name, f in fields.items():
        if name in table:
            shape = f.metadata.get("shape") if f.metadata else None
            kwargs[name] = coerce(table[name], hints.get(name, Any), join_path(path, name), shape)
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise FieldError(
                join_path(path, name), f"missing required field; expected {type_name(hints[name])}"
            )
    try:
        return cls(**kwargs)
    except (ValueError, TypeError) as err:
        raise FieldError(path, f"rejected by {cls.__name__}: {err}") from None


def plain(value: Any) -> Any:
    """A JSON/TOML-serialisable copy of a configuration value (None stays None)."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: plain(getattr(value, f.name)) for f in dataclasses.fields(value) if f.init}
    if isinstance(value, enum.Enum):
        return value.value
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Mapping):
        return {str(k): plain(v) for k, v in value.items()}
    if isinstance(value, tuple | list):
        return [plain(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


def drop_none(d: Mapping[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in d.items() if v is not None}


# --------------------------------------------------------------------------------------
# TOML output (for ``show`` and for the resolved scenario in a run folder)
# --------------------------------------------------------------------------------------


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, Mapping):
        return (
            "{ " + ", ".join(f"{_toml_key(k)} = {_toml_value(v)}" for k, v in value.items()) + " }"
        )
    raise TypeError(f"cannot write {type(value).__name__} value {value!r} as TOML")


def _toml_key(key: str) -> str:
    return key if re.fullmatch(r"[A-Za-z0-9_-]+", key) else json.dumps(key)


def _is_table_array(value: Any) -> bool:
    return isinstance(value, list) and bool(value) and all(isinstance(v, Mapping) for v in value)


def to_toml(data: Mapping[str, Any]) -> str:
    """Write a nested mapping (scalars, arrays, tables, arrays of tables) as TOML text.

    ``None`` values are left out (TOML has no null).
    """
    lines: list[str] = []

    def emit(table: Mapping[str, Any], prefix: str) -> None:
        scalars = {
            k: v
            for k, v in table.items()
            if v is not None and not isinstance(v, Mapping) and not _is_table_array(v)
        }
        for k, v in scalars.items():
            lines.append(f"{_toml_key(k)} = {_toml_value(v)}")
        for k, v in table.items():
            name = f"{prefix}.{_toml_key(k)}" if prefix else _toml_key(k)
            if isinstance(v, Mapping):
                lines.append("")
                lines.append(f"[{name}]")
                emit(v, name)
            elif _is_table_array(v):
                for item in v:
                    lines.append("")
                    lines.append(f"[[{name}]]")
                    emit(item, name)

    emit(data, "")
    return "\n".join(lines).lstrip("\n") + "\n"


def library_path(path_or_name: str | Path, directory: Path) -> Path:
    """Resolve a file path, or a bare library name (``thesis_ch4_delay_v1``), to a path.

    Anything with a ``.toml`` suffix, a folder part, or that exists is taken as a path; a bare
    name resolves to ``directory / f"{name}.toml"``.
    """
    candidate = Path(path_or_name)
    if candidate.suffix == ".toml" or candidate.exists() or len(candidate.parts) > 1:
        return candidate
    return directory / f"{path_or_name}.toml"
