"""A lab of mixed versions: the wire format only grows. tests/data/wire-0.1.0/ holds release
0.1.0's schemas and one message of every type as it wrote them; the current code must read them
all with their meaning unchanged, and every schema may only add optional fields, so a computer
one version behind keeps talking to one ahead. A field a newer peer adds is ignored here."""

from __future__ import annotations

import json
from pathlib import Path

import orjson
import pytest

import schemas
from schemas import codec
from tests.examples import EXAMPLES

RELEASE = Path(__file__).parent / "data" / "wire-0.1.0"
OLD_SCHEMAS = sorted(RELEASE.glob("clusterbus.*.json"))
OLD_MESSAGES = [json.loads(line) for line in (RELEASE / "messages.jsonl").read_text().splitlines()]


def growth_problems(old: dict, new: dict, where: str = "") -> list[str]:
    """What ``new`` breaks of ``old``: a property dropped or retyped, an enum value gone, a
    field newly required (an older publisher does not send it), recursively."""
    problems = []
    if old.get("type") != new.get("type"):
        problems.append(f"{where or '/'}: type {old.get('type')!r} became {new.get('type')!r}")
    if not set(old.get("enum", [])) <= set(new.get("enum", old.get("enum", []))):
        problems.append(f"{where or '/'}: enum lost {sorted(set(old['enum']) - set(new.get('enum', [])), key=str)}")
    added = set(new.get("required", [])) - set(old.get("required", []))
    if added:
        problems.append(f"{where or '/'}: newly required {sorted(added)}")
    for name, prop in old.get("properties", {}).items():
        if name not in new.get("properties", {}):
            problems.append(f"{where}/{name}: dropped")
        else:
            problems += growth_problems(prop, new["properties"][name], f"{where}/{name}")
    if isinstance(old.get("items"), dict) and isinstance(new.get("items"), dict):
        problems += growth_problems(old["items"], new["items"], f"{where}[]")
    return problems


def test_the_release_snapshot_covers_every_schema_and_message_type():
    assert {p.name for p in OLD_SCHEMAS} <= {f"{n}.json" for n in schemas.schema_names()}
    old_types = {p.stem for p in OLD_SCHEMAS}  # a type added since the release has no old message
    assert {m["schema"] for m in OLD_MESSAGES} == old_types <= {type(m).SCHEMA for m in EXAMPLES}


@pytest.mark.parametrize("old_file", OLD_SCHEMAS, ids=lambda p: p.stem)
def test_schemas_only_grow(old_file):
    old = json.loads(old_file.read_text())
    assert growth_problems(old, schemas.load_schema(old_file.stem)) == []


def test_growth_problems_are_found():
    old = {"type": "object", "required": ["t"], "properties": {
        "t": {"type": "number"}, "mode": {"type": "string", "enum": ["idle", "pushing"]}}}
    assert growth_problems(old, old) == []
    grown = {**old, "properties": {**old["properties"], "force_n": {"type": "number"}}}
    assert growth_problems(old, grown) == []
    broken = {"type": "object", "required": ["t", "force_n"], "properties": {
        "t": {"type": "integer"}, "mode": {"type": "string", "enum": ["idle"]}, "force_n": {"type": "number"}}}
    assert growth_problems(old, broken) == [
        "/: newly required ['force_n']", "/t: type 'number' became 'integer'", "/mode: enum lost ['pushing']"]


@pytest.mark.parametrize("old", OLD_MESSAGES, ids=lambda m: m["schema"])
def test_a_release_message_reads_with_its_meaning_unchanged(old):
    msg = codec.decode(codec.message_types()[old["schema"]], orjson.dumps(old["message"]))
    now = codec.to_dict(msg)
    assert {k: now[k] for k in old["message"]} == old["message"]


@pytest.mark.parametrize("example", EXAMPLES, ids=lambda m: type(m).__name__)
def test_a_field_from_a_newer_release_is_ignored(example):
    later = {**codec.to_dict(example), "added_in_a_later_release": 1.5}
    assert codec.decode(type(example), orjson.dumps(later)) == codec.decode(type(example), codec.encode(example))
