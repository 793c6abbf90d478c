"""The validator kit: typed reads of values from TOML files and JSON messages, with one-line errors.

The room config, the messages and the calibration files read untrusted values the same way, so
they share these primitives. A *check* is a function ``value -> value`` that validates and
normalises (numpy arrays and scalars become Python lists and numbers, integers become floats
where a number is wanted) and raises :class:`Invalid` saying what is wrong; the caller adds
where (file, table, key, line). Each check also carries the JSON Schema of what it accepts
(:func:`json_schema`), from which the messages' schema files are generated. :class:`Table`
reads one TOML table key by key and reports the keys nobody asked for, suggesting the closest.
"""

from __future__ import annotations

import difflib
import math
import re
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from types import MappingProxyType
from typing import Any, NoReturn

from space.errors import SpaceError

Check = Callable[[Any], Any]
ID_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.\-]{0,63}")
REQUIRED: Any = object()
"""Default of :meth:`Table.get` for a key that must be there."""


class Invalid(Exception):
    """A value is wrong: ``what`` says how, ``suffix`` extends the field path (``[2]``,
    ``.x``), ``reason`` is ``invalid`` or ``non_finite``."""

    def __init__(self, what: str, suffix: str = "", reason: str = "invalid") -> None:
        super().__init__(what)
        self.what = what
        self.suffix = suffix
        self.reason = reason

    def within(self, prefix: str) -> Invalid:
        """The same error one level down: ``prefix`` (``[i]``, ``.key``) before the suffix."""
        return Invalid(self.what, f"{prefix}{self.suffix}", self.reason)


def describe(value: Any) -> str:
    """A value as an error names it: its kind, and its text when short (``string 'five'``)."""
    names = {str: "string", int: "integer", float: "number", bool: "boolean", list: "array"}
    kind = "table" if isinstance(value, dict) else names.get(type(value), type(value).__name__)
    text = repr(value)
    return f"{kind} {text}" if len(text) <= 40 and kind != "table" else kind


def suggestion(key: str, known: Sequence[str]) -> str:
    """``did you mean 'x'?`` for the closest known key, else the list of known keys."""
    close = difflib.get_close_matches(key, sorted(known), n=1, cutoff=0.6)
    return f"did you mean {close[0]!r}?" if close else f"known: {', '.join(known)}"


def with_schema(check: Check, schema: dict[str, Any], defs: Mapping[str, Any] = {}) -> Check:
    """``check`` carrying the JSON Schema of what it accepts; ``defs``: the ``$defs`` entries
    its ``$ref``s name (a schema, or a class whose schema the generator builds)."""
    check.json_schema = schema  # type: ignore[attr-defined]
    check.json_defs = dict(defs)  # type: ignore[attr-defined]
    return check


def json_schema(check: Check) -> dict[str, Any]:
    """The JSON Schema fragment of ``check`` ({} when it has none: anything)."""
    return dict(getattr(check, "json_schema", {}))


def json_defs(check: Check) -> dict[str, Any]:
    """The ``$defs`` entries the schema of ``check`` refers to."""
    return dict(getattr(check, "json_defs", {}))


def plain(value: Any) -> Any:
    """numpy arrays and scalars as Python lists and numbers (duck-typed: no numpy import)."""
    if type(value) is tuple or type(value) is list:
        return value
    tolist = getattr(value, "tolist", None)
    return tolist() if tolist is not None and not isinstance(value, list | tuple) else value


# ----------------------------------------------------------------------------- scalars


def number(value: Any) -> float:
    """A finite number (an integer becomes a float); not a boolean."""
    if type(value) is float and value - value == 0.0:  # finite (inf - inf and NaN are NaN)
        return value
    value = plain(value)
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise Invalid(f"expected a number, got {describe(value)}")
    if not math.isfinite(value):
        raise Invalid(f"must be finite, got {value}", reason="non_finite")
    return float(value)


def integer(value: Any) -> int:
    """An integer (not a boolean, not a float)."""
    if type(value) is int:
        return value
    value = plain(value)
    if isinstance(value, bool) or not isinstance(value, int):
        raise Invalid(f"expected an integer, got {describe(value)}")
    return int(value)


def whole_number(value: Any) -> int:
    """An integer, or a float with an integral value (JSON writers may write ``5.0``)."""
    if type(value) is int:
        return value
    value = plain(value)
    if type(value) is float and value.is_integer():
        return int(value)
    return integer(value)


def boolean(value: Any) -> bool:
    """``true`` or ``false``."""
    if value is True or value is False:
        return value
    value = plain(value)
    if type(value) is not bool:
        raise Invalid(f"expected true or false, got {describe(value)}")
    return value


def string(value: Any) -> str:
    """A string."""
    if type(value) is not str:
        raise Invalid(f"expected a string, got {describe(value)}")
    return value


with_schema(number, {"type": "number"})
with_schema(integer, {"type": "integer"})
with_schema(whole_number, {"type": "integer"})
with_schema(boolean, {"type": "boolean"})
with_schema(string, {"type": "string"})


def matching(pattern: re.Pattern[str], what: str) -> Check:
    """A string matching ``pattern`` whole; ``what`` names such strings in the error."""

    def check(value: Any) -> str:
        text = string(value)
        if not pattern.fullmatch(text):
            raise Invalid(f"{text!r} is not {what}")
        return text

    return with_schema(check, {"type": "string", "pattern": f"^{pattern.pattern}$"})


_KNOWN_IDS: set[str] = set()  # a room's few ids recur in every message: each is matched once
_KNOWN_IDS_MAX = 4096
_STR = {str}
_id_pattern = matching(
    ID_PATTERN,
    "a valid id (letters, digits, '_', '.', '-'; starting with a letter or digit; at most 64 "
    "characters)",
)


def identifier(value: Any) -> str:
    """An id: a room, camera, robot or participant name that can be a part of a key."""
    if type(value) is str and value in _KNOWN_IDS:
        return value
    text = _id_pattern(value)
    if len(_KNOWN_IDS) < _KNOWN_IDS_MAX:
        _KNOWN_IDS.add(text)
    return text


with_schema(identifier, {"$ref": "#/$defs/id"}, {"id": json_schema(_id_pattern)})


def known_identifiers(values: tuple[Any, ...]) -> bool:
    """Whether every one of ``values`` is a string :func:`identifier` already accepted (a
    room's ids recur in every message: one set look-up for them all)."""
    return {*map(type, values)} == _STR and _KNOWN_IDS.issuperset(values)


def one_of(choices: Sequence[str]) -> Check:
    """One of the strings ``choices``."""

    def check(value: Any) -> str:
        if value in choices and type(value) is str:
            return value
        text = string(value)
        raise Invalid(f"{text!r} is not one of {', '.join(choices)}")

    return with_schema(check, {"enum": list(choices)})


def _bounded(check: Check, low: float | None, high: float | None, what: str, schema: dict) -> Check:
    """``check``'s number within [low, high] (None: unbounded; ``low`` excluded when the schema
    says ``exclusiveMinimum``)."""
    strict = "exclusiveMinimum" in schema
    low_ = -math.inf if low is None else low
    high_ = math.inf if high is None else high

    integral = check is integer or check is whole_number

    def bounded(value: Any) -> Any:
        if integral and type(value) is int and low_ < value <= high_:
            return value
        result = check(value)
        if result > high_ or result < low_ or (strict and result == low_):
            raise Invalid(f"{what}, got {result}")
        return result

    return with_schema(bounded, {**json_schema(check), **schema}, json_defs(check))


def positive(check: Check) -> Check:
    """``check``'s number, > 0."""
    return _bounded(check, 0, None, "must be positive", {"exclusiveMinimum": 0})


def non_negative(check: Check) -> Check:
    """``check``'s number, >= 0."""
    return _bounded(check, 0, None, "must not be negative", {"minimum": 0})


def in_range(check: Check, low: float, high: float, what: str = "") -> Check:
    """``check``'s number in [low, high]; ``what`` replaces ``must be low to high``."""
    what = what or f"must be {low:g} to {high:g}"
    return _bounded(check, low, high, what, {"minimum": low, "maximum": high})


def optional(check: Check) -> Check:
    """None, or what ``check`` accepts (JSON ``null``)."""

    def check_optional(value: Any) -> Any:
        return None if value is None else check(value)

    schema = json_schema(check)
    kind = schema.get("type")
    if isinstance(kind, str):
        schema["type"] = [kind, "null"]
    else:
        schema = {"anyOf": [schema, {"type": "null"}]}
    return with_schema(check_optional, schema, json_defs(check))


# ----------------------------------------------------------------------------- collections


def array(
    item: Check, length: int | None = None, min_length: int = 0, noun: str = "values"
) -> Check:
    """An array (list or tuple) of what ``item`` accepts, as a tuple; ``length``: exactly so
    many, ``min_length``: at least; ``noun`` names the items in a length error."""

    def check(value: Any) -> tuple:
        if type(value) is not tuple and type(value) is not list:
            value = plain(value)
            if not isinstance(value, list | tuple):
                raise Invalid(f"expected an array, got {describe(value)}")
        if length is not None and len(value) != length:
            raise Invalid(f"expected {length} {noun}, got {len(value)}")
        if len(value) < min_length:
            raise Invalid(f"expected at least {min_length} {noun}, got {len(value)}")
        try:  # items' paths are only spelt out for the error
            return tuple([item(v) for v in value])
        except Invalid:
            pass
        for index, element in enumerate(value):
            try:
                item(element)
            except Invalid as bad:
                raise bad.within(f"[{index}]") from None
        raise AssertionError("unreachable")  # pragma: no cover

    schema: dict[str, Any] = {"type": "array", "items": json_schema(item)}
    if length is not None:
        schema.update(minItems=length, maxItems=length)
    elif min_length:
        schema["minItems"] = min_length
    return with_schema(check, schema, json_defs(item))


def vector(length: int) -> Check:
    """``length`` finite numbers as a tuple of floats; a fast path for Python floats."""
    slow = array(number, length, noun="numbers")

    def check(value: Any) -> tuple:
        if (type(value) is tuple or type(value) is list) and len(value) == length:
            if length == 3:  # the common case, unrolled
                a, b, c = value
                if type(a) is float and type(b) is float and type(c) is float:
                    total = a + b + c  # finite unless an item is not (or it overflows)
                    if total - total == 0.0:
                        return (a, b, c)
            elif all(type(v) is float for v in value):
                total = sum(value)
                if total - total == 0.0:
                    return tuple(value)
        return slow(value)

    return with_schema(check, json_schema(slow))


def matrix(rows: int, columns: int) -> Check:
    """``rows`` rows of ``columns`` finite numbers (a numpy array comes in as nested lists)."""
    row = vector(columns)
    slow = array(row, rows, noun=f"rows of {columns} numbers")

    def check(value: Any) -> tuple:
        if type(value) is not tuple and type(value) is not list:
            value = plain(value)
        if (type(value) is tuple or type(value) is list) and len(value) == rows:
            try:
                return tuple([row(r) for r in value])
            except Invalid:
                pass
        return slow(value)

    return with_schema(check, json_schema(slow))


def mapping(item: Check, what: str = "a table") -> Check:
    """A mapping of string keys to what ``item`` accepts (read-only)."""

    def check(value: Any) -> Mapping[str, Any]:
        if not isinstance(value, Mapping):
            raise Invalid(f"expected {what}, got {describe(value)}")
        out = {}
        for key, element in value.items():
            try:
                out[string(key)] = item(element)
            except Invalid as bad:
                raise bad.within(f".{key}") from None
        return MappingProxyType(out)

    schema = {"type": "object", "additionalProperties": json_schema(item)}
    return with_schema(check, schema, json_defs(item))


# ----------------------------------------------------------------------------- tables


class Table:
    """A table of a file being read: typed access by key, its errors naming the file and the
    key as a dotted path (``cameras[2].bracket.exposures_s``), and :meth:`done` refusing the
    keys nobody asked for. ``error``: the exception class raised (a SpaceError)."""

    error: type[SpaceError] = SpaceError

    def __init__(self, file: Path | str, where: str, data: Any) -> None:
        self.file = file
        self.where = where
        if not isinstance(data, dict):
            self.fail(None, f"expected a table, got {describe(data)}")
        self.data = data
        self.used: set[str] = set()

    def field(self, key: str | None) -> str:
        """The dotted path of ``key`` (of the table itself for None)."""
        if key is None:
            return self.where or "(top level)"
        return f"{self.where}.{key}" if self.where else key

    def fail(self, key: str | None, what: str) -> NoReturn:
        """Raise the one-line error about ``key`` of this table."""
        raise self.error(f"{self.file}: {self.field(key)}: {what}")

    def missing(self, key: str) -> NoReturn:
        """Raise the error for a required ``key`` that is not there."""
        self.fail(key, "missing required field")

    def has(self, key: str) -> bool:
        return key in self.data

    def get(self, key: str, check: Check, default: Any = REQUIRED) -> Any:
        """``check`` of the value at ``key``; ``default`` when it is absent (if given)."""
        self.used.add(key)
        if key not in self.data:
            if default is REQUIRED:
                self.missing(key)
            return default
        try:
            return check(self.data[key])
        except Invalid as bad:
            self.fail(f"{key}{bad.suffix}", bad.what)

    def table(self, key: str) -> Table:
        """The sub-table at ``key`` (empty when absent)."""
        self.used.add(key)
        return type(self)(self.file, self.field(key), self.data.get(key, {}))

    def tables(self, key: str) -> list[Table]:
        """The array of tables at ``key`` (``[[key]]``; none when absent)."""
        self.used.add(key)
        items = self.data.get(key, [])
        if not isinstance(items, list):
            self.fail(key, f"expected an array of tables ([[{key}]]), got {describe(items)}")
        cls = type(self)
        return [cls(self.file, f"{self.field(key)}[{i}]", item) for i, item in enumerate(items)]

    def rest(self) -> dict[str, Any]:
        """The keys not asked for, with their values (for files that keep what they do not
        know)."""
        return {k: v for k, v in self.data.items() if k not in self.used}

    def done(self) -> None:
        """Refuse any key not asked for, suggesting the closest known one."""
        for key in self.data:
            if key not in self.used:
                self.fail(key, f"unknown key; {suggestion(key, list(self.used))}")
