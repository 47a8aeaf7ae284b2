"""Typed configuration from TOML: reading, coercion to type hints, and TOML writing.

The one validation pass of every configuration file (scenarios and sweeps):

* :func:`read_config` resolves a library name or a path, reads the file and decodes the
  TOML (a missing file names the closest library entry; nesting deeper than
  :data:`MAX_NESTING` is refused before the parser recurses);
* :func:`build_dataclass` validates a TOML table against a frozen dataclass from its type
  hints (unknown keys with a "did you mean" suggestion, wrong types, wrong number of
  entries, non-finite or absurd floats) and reports the first defect as a
  :class:`FieldError` carrying the dotted field path; a dataclass's ``__post_init__`` may
  name the rejected field by raising an exception with ``field`` and ``detail`` attributes
  (:class:`InvalidField`, or ``rhc.solvers.SettingsError``);
* :func:`did_you_mean` is the one "did you mean" helper of the project.

Messages have one form: ``FILE: FIELD: found ...; expected ...``. :func:`to_toml` writes
nested mappings back as TOML text (the standard library reads TOML but does not write it).
"""

from __future__ import annotations

import dataclasses
import difflib
import enum
import json
import math
import re
import tomllib
import types
import typing
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

MAX_NESTING = 16
"""Deepest nesting of arrays and inline tables a configuration file may use (the library
uses 3: a linked sweep axis of pairs)."""

MAX_MAGNITUDE = 1e12
"""Largest absolute value of any float in a configuration file, in the field's own unit;
larger values (``1e300``) are typos that overflow the arithmetic they enter."""


class FieldError(Exception):
    """Internal: a defect at a field path, turned into a ScenarioError with the file name."""

    def __init__(self, path: str, message: str) -> None:
        super().__init__(f"{path}: {message}" if path else message)
        self.path = path
        self.message = message


class InvalidField(ValueError):
    """Raised by a configuration dataclass's ``__post_init__`` to reject one of its fields.

    :func:`build_dataclass` reports it at the field's path. Any exception with the same
    two attributes (``field``, ``detail``) is reported the same way.

    Attributes:
        field: Name of the rejected field (a dotted suffix such as ``"x0_box"``).
        detail: ``"found ...; expected ..."``.
    """

    def __init__(self, field: str, found: str, expected: str) -> None:
        self.field = field
        self.detail = f"found {found}; expected {expected}"
        super().__init__(f"{field}: {self.detail}")


def join_path(path: str, key: str | int) -> str:
    """``path.key`` (a key that is not a bare TOML key is quoted), or ``path[key]``."""
    if isinstance(key, int):
        return f"{path}[{key}]"
    key = _toml_key(key)
    return f"{path}.{key}" if path else key


def closest(word: str, known: Sequence[str]) -> str | None:
    """The entry of ``known`` most like ``word`` (difflib ratio >= 0.6), or None."""
    close = difflib.get_close_matches(str(word), [str(k) for k in known], n=1, cutoff=0.6)
    return close[0] if close else None


def did_you_mean(word: str, known: Sequence[str]) -> str:
    """``"; did you mean 'x'?"`` for the closest of ``known`` to ``word``, or ``""``."""
    close = closest(word, known)
    return f"; did you mean {close!r}?" if close is not None else ""


def check_choice(value: Any, path: str, known: Sequence[str], what: str) -> None:
    """Raise FieldError at ``path`` unless ``value`` is one of ``known`` (a ``what``)."""
    if value not in known:
        raise FieldError(
            path,
            f"unknown {what} {value!r}{did_you_mean(value, known)} "
            f"(known: {', '.join(sorted(known))})",
        )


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
    return FieldError(
        join_path(path, key),
        f"unknown key {key!r}{did_you_mean(key, known)} (expected one of: "
        f"{', '.join(sorted(known))})",
    )


def check_keys(table: Mapping[str, Any], path: str, known: Sequence[str]) -> None:
    for key in table:
        if key not in known:
            raise unknown_key(path, key, known)


def require(table: Mapping[str, Any], key: str, path: str, expected: str) -> Any:
    if key not in table:
        typo = closest(key, list(table))
        if typo is not None:  # a misspelt required key: name the typo, not only the absence
            raise FieldError(
                join_path(path, typo),
                f"unknown key {typo!r}; did you mean {key!r}? ({key} is required: {expected})",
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
        plural = {float: "numbers", int: "integers", str: "strings", bool: "booleans"}
        inner = plural.get(args[0], type_name(args[0])) if args and args[0] is not Any else None
        return f"an array of {inner}" if inner else "an array"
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
            return finite_float(value, path)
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
        if inner in (float, int, bool, str) and any(isinstance(v, list) for v in value):
            raise FieldError(
                path, f"found an array of shape {array_shape(value)}; expected {type_name(hint)}"
            )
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
    bad = ~np.isfinite(arr) | (np.abs(arr) > MAX_MAGNITUDE)
    if bad.any():
        index = tuple(int(i) for i in np.argwhere(bad)[0])
        where = path + "".join(f"[{i}]" for i in index)
        finite_float(float(arr[index]), where)
    return arr


def finite_float(value: float, path: str) -> float:
    """``float(value)``, or FieldError unless it is finite with magnitude <= MAX_MAGNITUDE."""
    out = float(value)
    if not (math.isfinite(out) and abs(out) <= MAX_MAGNITUDE):
        raise FieldError(
            path, f"found {out!r}; expected a finite number of magnitude <= {MAX_MAGNITUDE:g}"
        )
    return out


def array_shape(value: Any) -> tuple[int, ...] | str:
    """Shape of a nested list (the first entries' lengths down to a non-list), or ``"ragged"``.

    Depth is bounded by :data:`MAX_NESTING` (deeper lists never get past :func:`parse_toml`).
    """
    dims: list[int] = []
    level: list[Any] = [value]
    for _ in range(MAX_NESTING + 1):
        if not all(isinstance(v, list) for v in level):
            if any(isinstance(v, list) for v in level):
                return "ragged"
            return tuple(dims)
        lengths = {len(v) for v in level}
        if len(lengths) != 1:
            return "ragged"
        dims.append(lengths.pop())
        level = [item for v in level for item in v]
    return "ragged"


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
    A field's ``metadata["shape"]`` (a tuple of ints) fixes an array's shape and its
    ``metadata["expected"]`` (text) replaces the generic type description in messages.
    An error from the dataclass's own ``__post_init__`` is reported at the field it names
    (an exception with ``field`` and ``detail`` attributes, e.g. :class:`InvalidField`),
    otherwise at ``path``.
    """
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init and f.name not in skip}
    check_keys(table, path, list(fields))
    kwargs: dict[str, Any] = {}
    for name, f in fields.items():
        where = join_path(path, name)
        if name in table:
            shape = f.metadata.get("shape")
            try:
                kwargs[name] = coerce(table[name], hints.get(name, Any), where, shape)
            except FieldError as err:
                if err.path != where or "expected" not in f.metadata:
                    raise
                raise FieldError(
                    where, f"found {describe(table[name])}; expected {f.metadata['expected']}"
                ) from None
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            expected = f.metadata.get("expected") or type_name(hints[name])
            raise FieldError(where, f"missing required field; expected {expected}")
    try:
        return cls(**kwargs)
    except (ValueError, TypeError) as err:
        raise field_error(path, cls, err) from None


def field_error(path: str, owner: type, err: Exception) -> FieldError:
    """A dataclass's rejection as a FieldError: at the field it names, else at ``path``."""
    name, detail = getattr(err, "field", None), getattr(err, "detail", None)
    if isinstance(name, str) and name and isinstance(detail, str):
        return FieldError(join_path(path, name) if path else name, detail)
    return FieldError(path, f"rejected by {owner.__name__}: {err}")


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


# --------------------------------------------------------------------------------------
# Reading files (scenarios and sweeps alike)
# --------------------------------------------------------------------------------------


def library_path(path_or_name: str | Path, directory: Path) -> Path:
    """Resolve a file path, or a bare library name (``thesis_ch4_delay_v1``), to a path.

    Anything with a ``.toml`` suffix, a folder part, or that exists is taken as a path; a bare
    name resolves to ``directory / f"{name}.toml"``.
    """
    candidate = Path(path_or_name)
    if candidate.suffix == ".toml" or candidate.exists() or len(candidate.parts) > 1:
        return candidate
    return directory / f"{path_or_name}.toml"


def library_names(directory: Path) -> list[str]:
    """Names (file stems) of the ``*.toml`` files in a library folder, sorted."""
    return sorted(p.stem for p in directory.glob("*.toml"))


def read_config(
    path_or_name: str | Path, directory: Path, what: str, error: type[Exception]
) -> tuple[Path, dict[str, Any]]:
    """Find, read and decode one configuration file: a path or a bare library name.

    Args:
        path_or_name: A path, or a name looked up as ``directory / NAME.toml``.
        directory: The library folder.
        what: What the file is, for messages (``"scenario"``, ``"sweep"``).
        error: Exception class raised with the one-line message.

    Returns:
        The resolved path and the decoded TOML table.

    Raises:
        error: no such file (the message names the closest library entry and lists the
            library), unreadable, malformed TOML or nesting deeper than MAX_NESTING.
    """
    path = library_path(path_or_name, directory)
    if not path.is_file():
        known = library_names(directory)
        raise error(
            f"{path}: no such {what} file{did_you_mean(Path(path_or_name).stem, known)} "
            f"(library {directory}: {', '.join(known) or 'empty'})"
        )
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise error(f"{path}: cannot read: {err}") from None
    try:
        return path, parse_toml(text)
    except FieldError as err:
        raise error(f"{path}: {err}") from None


def parse_toml(text: str) -> dict[str, Any]:
    """Decode TOML text, refusing nesting deeper than :data:`MAX_NESTING` first.

    Raises:
        FieldError: malformed TOML (at the document), or too deep (at the key of the value).
    """
    deep = _too_deep(text)
    if deep is not None:
        raise deep
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise FieldError("", f"malformed TOML: {err}") from None
    except RecursionError:  # not reached after _too_deep; kept so no traceback can escape
        raise FieldError(
            "", f"malformed TOML: found values nested too deep; expected at most {MAX_NESTING}"
        ) from None


def _too_deep(text: str) -> FieldError | None:
    """FieldError for the first value nested deeper than MAX_NESTING, or None.

    A scan of the text that skips strings and comments and counts ``[``/``{`` inside values
    (a ``[`` opening a line outside any value is a table header). It only needs to be right
    for valid TOML; malformed text is then reported by the parser.
    """
    depth, i, n, line = 0, 0, len(text), 1
    table, key, statement, line_start = "", "", 0, True
    while i < n:
        c = text[i]
        if c == "\n":
            line, line_start = line + 1, True
            if depth == 0:
                statement = i + 1
            i += 1
        elif c in " \t\r":
            i += 1
        elif c == "#":
            end = text.find("\n", i)
            i = n if end < 0 else end
        elif c in "\"'":
            line += text.count("\n", i, _string_end(text, i))
            i, line_start = _string_end(text, i), False
        elif c == "[" and depth == 0 and line_start:
            end = text.find("\n", i)
            end = n if end < 0 else end
            table = text[i:end].split("#")[0].strip().strip("[]").strip()
            i = end
        else:
            line_start = False
            if c == "=" and depth == 0:
                key = text[statement:i].strip()
            elif c in "[{":
                depth += 1
                if depth > MAX_NESTING:
                    where = ".".join(part for part in (table, key) if part)
                    return FieldError(
                        where,
                        f"found arrays or inline tables nested more than {MAX_NESTING} deep "
                        f"(line {line}); expected at most {MAX_NESTING} levels",
                    )
            elif c in "]}":
                depth = max(depth - 1, 0)
            i += 1
    return None


def _string_end(text: str, i: int) -> int:
    """Index just after the TOML string starting at ``text[i]`` (basic, literal, multi-line)."""
    quote = text[i]
    if text.startswith(quote * 3, i):
        j = i + 3
        while True:
            k = text.find(quote * 3, j)
            if k < 0:
                return len(text)
            if quote == '"' and _escaped(text, k):
                j = k + 1
                continue
            k += 3
            while k < len(text) and text[k] == quote:  # up to two quotes may end the content
                k += 1
            return k
    j = i + 1
    while j < len(text) and text[j] != "\n":
        if quote == '"' and text[j] == "\\":
            j += 2
            continue
        if text[j] == quote:
            return j + 1
        j += 1
    return j


def _escaped(text: str, k: int) -> bool:
    """Whether ``text[k]`` is preceded by an odd number of backslashes."""
    count = 0
    while k - count - 1 >= 0 and text[k - count - 1] == "\\":
        count += 1
    return count % 2 == 1
