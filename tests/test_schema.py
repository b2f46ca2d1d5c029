"""mission/schema.json against the loader it is made from, the README it is described
by, and the missions we ship: an editor using it must never flag a mission the loader
takes, and must flag every value the loader refuses for its type, range or choice."""

from __future__ import annotations

import copy
import json
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import jsonschema
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mission import schema
from mission.connection import CONNECTION_PATTERN, ConnectionStringError, parse_connection
from mission.loader import (
    MISSION,
    MissionError,
    _Conv,
    _ListOf,
    _Section,
    _Tagged,
    parse_mission,
)

ROOT = Path(__file__).resolve().parent.parent
#: The paper's mission, with a reference and a short profile of every segment type (each
#: parse walks the profile): a base every key can be set in alone.
BASE = yaml.safe_load((ROOT / "mission" / "paper_table3.yaml").read_text())
BASE["reference"] = {"lat": 47.397742, "lon": 8.545594, "alt": 488.0}
BASE["leader"]["segments"] = [
    {"type": "constant", "duration": 2, "velocity": [1.5, 0]},
    {"type": "accelerate", "duration": 1, "forward": 0.2},
    {"type": "turn", "duration": 3, "rate": 12, "ramp": 1.5},
    {"type": "hold", "duration": 1},
]
VALIDATOR = jsonschema.Draft202012Validator(json.loads(schema.SCHEMA_PATH.read_text()))


def keys() -> Iterator[tuple[str, Any]]:
    """Every key of a mission, and its rule (a value's _Conv, a _Section, a _ListOf), by
    path: ``formation.course.max_rate``, ``vehicles``, ``vehicles[].slot``,
    ``leader.segments[turn].rate``."""

    def walk(entry: Any, path: str) -> Iterator[tuple[str, Any]]:
        if path and not path.endswith("]"):
            yield path, entry
        if isinstance(entry, _ListOf):
            yield from walk(entry.item, f"{path}[]")
        elif isinstance(entry, _Tagged):
            for kind, section in entry.kinds.items():
                yield from walk(section, f"{path[:-2]}[{kind}]")
        elif not isinstance(entry, _Conv):
            for key, value in entry.entries.items():
                yield from walk(value, f"{path}.{key}" if path else key)

    yield from walk(MISSION, "")


KEYS = dict(keys())
LEAVES = {path: rule for path, rule in KEYS.items() if isinstance(rule, _Conv)}


def with_value(path: str, value: object) -> tuple[dict, str]:
    """BASE with ``path`` set to ``value``, and the key the loader names."""
    data = copy.deepcopy(BASE)
    node: Any = data
    key = ""
    parts = path.split(".")
    for i, part in enumerate(parts):
        last = i == len(parts) - 1
        if part.endswith("]"):  # vehicles[] -> a follower; segments[turn] -> one of that type
            name, kind = part[:-1].split("[")
            items = node[name]
            index = 1 if not kind else next(
                j for j, s in enumerate(items) if s["type"] == kind
            )  # fmt: skip
            node, key = items[index], f"{key}.{name}[{index}]".lstrip(".")
            continue
        key = f"{key}.{part}".lstrip(".")
        if last:
            node[part] = value
        else:
            if node.get(part) is None:  # absent, or left empty
                node[part] = {}
            node = node[part]
    return data, key


def loader_refuses(data: dict, key: str) -> bool:
    """Whether the loader refuses ``data``; a refusal must name ``key``, a key under it,
    or the mapping holding it (a turn given both rate and radius)."""
    try:
        parse_mission(data, "m.yaml")
    except MissionError as err:
        keys = [k for k, _ in err.problems]
        near = (k == key or k.startswith((key + ".", key + "[")) or key.startswith(k + ".")
                for k in keys)  # fmt: skip
        assert any(near), (
            key,
            err.problems,
        )
        return True
    return False


def schema_refuses(data: dict) -> bool:
    return any(True for _ in VALIDATOR.iter_errors(data))


def test_schema_json_is_made_from_the_loader_and_the_readme():
    assert schema.SCHEMA_PATH.read_text() == schema.text(), (
        "mission/schema.json is out of date: run python -m mission.schema --write"
    )
    jsonschema.Draft202012Validator.check_schema(json.loads(schema.SCHEMA_PATH.read_text()))


def test_every_readme_row_names_a_key_and_every_key_has_a_row():
    docs = schema.readme_docs(schema.README_PATH.read_text())
    stale = [p for p in docs if p not in KEYS]
    assert not stale, f"README rows for keys the loader does not have: {stale}"
    # described elsewhere: reference's keys in its row, a segment's in the segment table
    elsewhere = ("reference.", "leader.segments[")
    missing = [p for p in LEAVES if p not in docs and not p.startswith(elsewhere)]
    assert not missing, f"keys without a README row: {missing}"


@pytest.mark.parametrize("path", sorted((ROOT / "mission").glob("*.yaml")), ids=lambda p: p.name)
def test_every_shipped_mission_is_valid_by_the_schema(path):
    errors = [e.message for e in VALIDATOR.iter_errors(yaml.safe_load(path.read_text()))]
    assert not errors, errors


def bad_values(conv: _Conv[Any]) -> list[object]:
    """Values the rule refuses: the wrong type, and each bound or choice just missed."""
    s = conv.schema
    kind = s.get("type")
    out: list[object] = [{"a": 1}]
    if "enum" in s:
        out += ["nonsense", 3]
    if kind == "number":
        out += ["fast", True, [1.0]]
        for word, delta in (("exclusiveMinimum", 0.0), ("minimum", -1e-3),
                            ("exclusiveMaximum", 0.0), ("maximum", 1e-3)):  # fmt: skip
            if word in s:
                out.append(s[word] + delta)
    if kind == "integer":
        out += [1.5, "7", False, s["minimum"] - 1, s["maximum"] + 1]
    if kind == "boolean":
        out += ["yes", 1]
    if kind == "array":
        out += [[1.0] * (s["minItems"] + 1), [1.0] * (s["minItems"] - 1), ["a"] * s["minItems"]]
    if kind == "string":
        out += [5, ["x"]]
        if "pattern" in s:
            out.append("   " if s["pattern"] == r"\S" else "carrier-pigeon:3")
    return out


@pytest.mark.parametrize("path", sorted(LEAVES))
def test_every_value_the_schema_refuses_the_loader_refuses_naming_its_key(path):
    for value in bad_values(LEAVES[path]):
        data, key = with_value(path, value)
        assert schema_refuses(data), (path, value)
        assert loader_refuses(data, key), (path, value)


SECTIONS = ["", "formation", "formation.gains.forward", "vehicles[]", "leader",
            "leader.segments[turn]", "gcs", "environment.wind"]  # fmt: skip


@pytest.mark.parametrize("section", SECTIONS)
def test_an_unknown_key_is_refused_by_both(section):
    data, key = with_value(f"{section}.bogus".lstrip("."), 1.0)
    assert schema_refuses(data)
    assert loader_refuses(data, key)


NESTED = sorted(p for p, rule in KEYS.items() if isinstance(rule, _Section))


@pytest.mark.parametrize("path", NESTED)
def test_a_section_left_null_is_refused_by_both_where_it_needs_keys(path):
    """null is an empty mapping: refused by both where the section needs keys
    (``reference: null`` lacks lat, lon and alt), else valid by the schema (the loader
    may still refuse it by a cross-check: a scripted ``leader: null`` has no segments)."""
    data, key = with_value(path, None)
    if KEYS[path].required:
        assert schema_refuses(data) and loader_refuses(data, key), path
    else:
        assert not schema_refuses(data), path


scalars = st.one_of(
    st.none(), st.booleans(), st.integers(-10**6, 10**6),
    st.floats(allow_nan=False, allow_infinity=False, width=32), st.text(max_size=8),
)  # fmt: skip
values = st.one_of(
    scalars,
    st.lists(scalars, max_size=4),
    st.dictionaries(st.text(max_size=3), scalars, max_size=2),
)


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(path=st.sampled_from(sorted(LEAVES)), value=values)
def test_any_value_the_schema_refuses_the_loader_refuses(path, value):
    """So an editor never flags a mission the loader takes. (The loader refuses more: its
    cross-checks, and an integer written 1.0.)"""
    data, key = with_value(path, value)
    if schema_refuses(data):
        assert loader_refuses(data, key), (path, value)


CONNECTIONS = [
    "udpin:0.0.0.0:14550", "udp:127.0.0.1:14550", "UDPOUT:localhost:14551", "tcp:[::1]:5760",
    "tcpin:0.0.0.0:0", "/dev/ttyUSB0", "/dev/ttyACM0:115200", "/dev/serial0,57600", "COM3",
    "com4:921600",
]  # fmt: skip


@given(text=st.one_of(st.sampled_from(CONNECTIONS), st.text(max_size=24)))
def test_the_connection_pattern_never_refuses_a_string_the_loader_takes(text):
    try:
        parse_connection(text)
    except ConnectionStringError:
        return
    assert re.fullmatch(CONNECTION_PATTERN, text), text
