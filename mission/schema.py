"""The mission file's JSON Schema, made from the loader's own rules.

Every key, type, unit range and allowed value comes from ``mission.loader.MISSION``
(the rules the loader reads each key with); each key's description comes from its
row in mission/README.md's tables. ``python -m mission.schema`` prints the schema and
``python -m mission.schema --write`` updates ``mission/schema.json``, which
tests/test_schema.py keeps in sync with both.

YAML editors use it to complete and check mission files as they are typed (the
README shows the one line of setup). The loader stays the judge: the schema has no
cross-checks (unique names and sysids, spacing, a flyable leader profile), and a
JSON Schema integer also admits ``1.0``, which the loader refuses.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path
from typing import Any

from mission.loader import MISSION, _Conv, _ListOf, _Section, _Tagged

HERE = Path(__file__).resolve().parent
SCHEMA_PATH = HERE / "schema.json"
README_PATH = HERE / "README.md"

#: README headings of the key tables, and the path each table's keys are under.
_TABLES = {
    "Top level": "",
    "`vehicles[i]`": "vehicles[]",
    "`formation`": "formation",
    "`leader`": "leader",
    "`gcs`": "gcs",
    "`environment`": "environment",
}
_HEADER = re.compile(r"^\|\s*key\s*\|\s*type, unit\s*\|\s*default\s*\|\s*meaning\s*\|$")
_ROW = re.compile(r"^\|\s*`([^`]+)`\s*\|(.*)\|(.*)\|(.*)\|$")


def readme_docs(text: str) -> dict[str, str]:
    """Each key's description from the README's key tables, by its path in the file
    (``formation.course.max_rate``, ``vehicles[].slot``): the meaning, then the type
    and unit and the default, markdown emphasis removed."""
    docs: dict[str, str] = {}
    under: str | None = None
    in_table = False
    for line in text.splitlines():
        if line.startswith("#"):
            under = _TABLES.get(line.lstrip("#").strip())
            in_table = False
            continue
        if under is None:
            continue
        if _HEADER.match(line):
            in_table = True
            continue
        m = _ROW.match(line) if in_table else None
        if m is None:
            in_table = in_table and line.startswith("|")
            continue
        key, kind, default, meaning = (_plain(g) for g in m.groups())
        path = f"{under}.{key}" if under else key
        docs[path] = f"{meaning} ({kind}; default {default})" if default else f"{meaning} ({kind})"
    return docs


def _plain(cell: str) -> str:
    return cell.replace("**", "").replace("`", "").replace("\\|", "|").strip()


def build(docs: dict[str, str]) -> dict[str, Any]:
    """The JSON Schema (draft 2020-12) of a mission file, with ``docs`` as descriptions."""
    root = _node(MISSION, "", docs, optional=False)
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": "formation-gcs mission",
        "description": "One flight: the vehicles, the formation law's parameters, how the "
        "leader flies, how the GCS reaches the vehicles (mission/README.md). Made by "
        "python -m mission.schema from the loader's rules; the loader also cross-checks.",
        **root,
    }


def _node(
    entry: _Conv[Any] | _Section | _ListOf | _Tagged, path: str, docs: dict[str, str],
    *, optional: bool = True,
) -> dict[str, Any]:  # fmt: skip
    """The schema of one key's value at ``path``; a nested mapping may be null (empty)
    unless it needs keys."""
    if isinstance(entry, _Conv):
        out = dict(entry.schema)
    elif isinstance(entry, _ListOf):
        out = {
            "type": "array",
            "minItems": 1,
            "items": _node(entry.item, f"{path}[]", docs, optional=False),
        }
    elif isinstance(entry, _Tagged):
        kinds = list(entry.kinds)
        out = {
            "type": "object",
            "required": [entry.tag],
            "properties": {entry.tag: {"enum": kinds}},
            "allOf": [
                {
                    "if": {"properties": {entry.tag: {"const": kind}}},
                    "then": _node(section, path, docs, optional=False),
                }
                for kind, section in entry.kinds.items()
            ],
        }
    else:
        out = {
            # null is an empty mapping to the loader: fine unless it needs keys
            "type": ["object", "null"] if optional and not entry.required else "object",
            "additionalProperties": False,
            "properties": {
                key: _node(value, f"{path}.{key}" if path else key, docs)
                for key, value in entry.entries.items()
            },
        }
        if entry.required:
            out["required"] = list(entry.required)
    own = out.pop("description", None)  # the rule's own (a unit, a vector's form)
    described = docs.get(path) or own
    return {"description": described, **out} if described else out


def schema() -> dict[str, Any]:
    """The schema, with the installed README's descriptions."""
    return build(readme_docs(README_PATH.read_text(encoding="utf-8")))


def text() -> str:
    """The schema as mission/schema.json holds it."""
    return json.dumps(schema(), indent=2, ensure_ascii=False) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m mission.schema",
        description="Print the mission file's JSON Schema (made from the loader's rules).",
    )
    parser.add_argument("--write", action="store_true", help=f"update {SCHEMA_PATH}")
    args = parser.parse_args(argv)
    if args.write:
        SCHEMA_PATH.write_text(text(), encoding="utf-8")
        print(f"wrote {SCHEMA_PATH}")
    else:
        sys.stdout.write(text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
