"""Message schemas only grow: every shipped schema still accepts what its first published
version described.

``tests/data/schemas-v1/`` keeps the schemas as they were first shipped. For each, the shipped
schema must keep every property (at any depth) with the same type, require nothing the old one
did not, and keep the old bounds; new properties may be added.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[1]
OLD = Path(__file__).resolve().parent / "data" / "schemas-v1"
NEW = ROOT / "space" / "schemas"
BOUNDS = ("minimum", "maximum", "minItems", "maxItems", "pattern", "enum", "exclusiveMinimum")


def _resolve(node: Any, root: dict) -> Any:
    while isinstance(node, dict) and "$ref" in node:
        name = node["$ref"].removeprefix("#/$defs/")
        node = {**root["$defs"][name], **{k: v for k, v in node.items() if k != "$ref"}}
    return node


def _types(node: dict) -> set[str]:
    kind = node.get("type")
    return {kind} if isinstance(kind, str) else set(kind or ())


def compare(old: Any, new: Any, old_root: dict, new_root: dict, where: str) -> list[str]:
    """What ``new`` dropped or narrowed of ``old`` (empty: it only grew)."""
    old, new = _resolve(old, old_root), _resolve(new, new_root)
    if not isinstance(old, dict):
        return []
    if not isinstance(new, dict):
        return [f"{where}: no longer a schema"]
    wrong = []
    if _types(old) - _types(new) and _types(new):
        wrong.append(f"{where}: type {sorted(_types(old))} became {sorted(_types(new))}")
    if set(new.get("required", ())) - set(old.get("required", ())):
        extra = sorted(set(new["required"]) - set(old.get("required", ())))
        wrong.append(f"{where}: now requires {extra}")
    for bound in BOUNDS:
        if bound in old and old[bound] != new.get(bound, old[bound]):
            wrong.append(f"{where}: {bound} {old[bound]!r} became {new[bound]!r}")
    for name, sub in old.get("properties", {}).items():
        if name not in new.get("properties", {}):
            wrong.append(f"{where}.{name}: removed")
        else:
            wrong += compare(sub, new["properties"][name], old_root, new_root, f"{where}.{name}")
    if "items" in old:
        wrong += compare(old["items"], new.get("items"), old_root, new_root, f"{where}[]")
    return wrong


OLD_FILES = sorted(OLD.glob("*.json"))


def test_the_first_published_schemas_are_kept():
    assert len(OLD_FILES) >= 7


@pytest.mark.parametrize("old_file", OLD_FILES, ids=lambda p: p.stem)
def test_each_schema_only_grew(old_file: Path):
    old = json.loads(old_file.read_text())
    new = json.loads((NEW / old_file.name).read_text())
    assert old["properties"], "nothing to compare"
    assert compare(old, new, old, new, old_file.stem) == []


def test_a_narrowed_schema_is_seen():
    """Convention test: dropping a field, requiring a new one or changing a type is caught."""
    old = json.loads((OLD / "position.json").read_text())
    narrowed = json.loads((OLD / "position.json").read_text())
    del narrowed["properties"]["cameras"]
    narrowed["required"] = [*narrowed["required"], "extra"]
    narrowed["properties"]["track"]["type"] = "string"
    wrong = compare(old, narrowed, old, narrowed, "position")
    assert any("cameras: removed" in w for w in wrong)
    assert any("now requires ['extra']" in w for w in wrong)
    assert any("track: type" in w for w in wrong)
