"""The validator kit: typed reads, their one-line errors, their JSON Schemas, tables."""

from __future__ import annotations

import math

import jsonschema
import numpy as np
import pytest

from space import validate as v
from space.errors import SpaceError


def what(check, value) -> str:
    with pytest.raises(v.Invalid) as info:
        check(value)
    return f"{info.value.suffix}: {info.value.what}"


def test_scalars_normalise_and_name_what_is_wrong() -> None:
    assert v.number(2) == 2.0 and type(v.number(2)) is float
    assert v.number(np.float32(0.5)) == 0.5
    assert what(v.number, "five") == ": expected a number, got string 'five'"
    assert what(v.number, True) == ": expected a number, got boolean True"
    assert what(v.number, math.inf) == ": must be finite, got inf"
    with pytest.raises(v.Invalid) as info:
        v.number(math.nan)
    assert info.value.reason == "non_finite"
    assert v.integer(np.int64(3)) == 3
    assert what(v.integer, 3.0) == ": expected an integer, got number 3.0"
    assert v.whole_number(3.0) == 3 and what(v.whole_number, 3.5).endswith("number 3.5")
    assert v.boolean(np.bool_(True)) is True
    assert what(v.boolean, 1) == ": expected true or false, got integer 1"
    assert what(v.string, ["x"]) == ": expected a string, got array ['x']"
    assert "is not a valid id" in what(v.identifier, "a/b")
    assert what(v.one_of(("a", "b")), "c") == ": 'c' is not one of a, b"


def test_bounds_say_the_bound_and_the_value() -> None:
    assert what(v.positive(v.number), 0) == ": must be positive, got 0.0"
    assert what(v.non_negative(v.integer), -1) == ": must not be negative, got -1"
    assert what(v.in_range(v.integer, 0, 99), 120) == ": must be 0 to 99, got 120"
    assert v.optional(v.positive(v.number))(None) is None


def test_arrays_name_the_item_that_is_wrong() -> None:
    check = v.array(v.array(v.number, 2))
    assert check([[1, 2], [3, 4]]) == ((1.0, 2.0), (3.0, 4.0))
    assert what(check, [[1, 2], [3, "x"]]) == "[1][1]: expected a number, got string 'x'"
    assert what(check, [[1, 2], [3]]) == "[1]: expected 2 values, got 1"
    assert what(v.array(v.number, min_length=1), []) == ": expected at least 1 values, got 0"
    assert what(v.vector(3), [1.0, 2.0]) == ": expected 3 numbers, got 2"
    assert v.vector(3)(np.array([1.0, 2.0, 3.0])) == (1.0, 2.0, 3.0)
    assert what(v.mapping(v.integer), {"a": 1, "b": "2"}).startswith(".b: expected an integer")


@pytest.mark.parametrize(
    ("check", "values"),
    [
        (v.number, [1, 1.5, -2.0, "1", True, None]),
        (v.non_negative(v.whole_number), [0, 3, -1, 2.5, "3"]),
        (v.positive(v.number), [0.1, 0, -1.0]),
        (v.optional(v.string), ["x", None, 3]),
        (v.one_of(("ok", "failed")), ["ok", "no", 1]),
        (v.array(v.number, 3), [[1, 2, 3], [1, 2], [1, 2, "x"], "abc"]),
        (v.array(v.positive(v.number), min_length=1), [[1.0], [], [0.0]]),
        (v.mapping(v.non_negative(v.integer)), [{"a": 1}, {"a": -1}, [1]]),
        (v.in_range(v.integer, 0, 99), [0, 99, 100, -1]),
    ],
)
def test_a_checks_json_schema_accepts_what_it_accepts(check, values) -> None:
    schema = {"$defs": {}, **v.json_schema(check)}
    for value in values:
        try:
            check(value)
            accepted = True
        except v.Invalid:
            accepted = False
        assert jsonschema.Draft202012Validator(schema).is_valid(value) == accepted, value


def test_identifier_schema_refers_to_its_definition() -> None:
    schema = {"$defs": v.json_defs(v.identifier), **v.json_schema(v.identifier)}
    validator = jsonschema.Draft202012Validator(schema)
    assert validator.is_valid("cam0") and not validator.is_valid("a/b")


class _Table(v.Table):
    error = SpaceError


def test_table_names_file_and_dotted_key_and_suggests_the_closest() -> None:
    top = _Table("room.toml", "", {"cameras": [{"id": "c", "seeed": 1}], "size": "x"})
    camera = top.tables("cameras")[0]
    assert camera.get("id", v.string) == "c"
    with pytest.raises(SpaceError, match=r"^room\.toml: cameras\[0\]\.seed: missing required"):
        camera.get("seed", v.integer)
    with pytest.raises(SpaceError, match=r"cameras\[0\]\.seeed: unknown key; did you mean 'seed'"):
        camera.done()
    with pytest.raises(SpaceError, match=r"^room\.toml: size: expected a number, got string"):
        top.get("size", v.number)
    assert top.get("absent", v.number, 1.5) == 1.5
    assert top.table("zenoh").rest() == {}
    with pytest.raises(SpaceError, match=r"size\[0\]: expected a number"):
        _Table("f", "", {"size": ["a"]}).get("size", v.array(v.number))
    with pytest.raises(SpaceError, match=r"^f: x: expected a table, got integer 3"):
        _Table("f", "", {"x": 3}).table("x")
