"""Read and validate a mission file (YAML) into a :class:`mission.model.Mission`.

The whole file is checked once, before anything flies: every key is known,
every value has the right type, unit range and allowed value, and the
cross-checks hold (one leader, unique names and sysids, slots and start
points far enough apart, a flyable leader profile, valid connection
strings). Every problem found is reported, not only the first, as a
:class:`MissionError` whose message names the file, the key and what is
wrong::

    mission/demo.yaml: vehicles[2].slot: slot (-1, 1, 0) of 'follower2' is 0.5 m from
    the slot (-1, 0.5, 0) of 'follower1' (vehicles[1]), closer than formation.min_spacing 1 m

The YAML gives angles in degrees (``leader.heading``, turn ``rate``); the
returned dataclasses hold radians. Lists become tuples. The schema, key by
key, is in ``mission/README.md``.
"""

from __future__ import annotations

import difflib
import math
import os
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Generic, NoReturn, TypeVar

import numpy as np
import yaml

from mission.connection import (
    ACCEPTED_FORMS,
    CONNECTION_PATTERN,
    ConnectionStringError,
    parse_connection,
)
from mission.geo import Geodetic
from mission.model import (
    END_ACTIONS,
    FLAVOURS,
    FRAMES,
    GUST_FIELDS,
    LOSS_ACTIONS,
    ROLES,
    SEGMENT_KINDS,
    YAW_MODES,
    Environment,
    Formation,
    Gains,
    Gcs,
    Leader,
    Mission,
    Noise,
    Segment,
    Vec3,
    Vehicle,
    Wind,
)
from mission.profile import LeaderProfile, ProfileError, slot_demands

__all__ = [
    "LEADER_MODES",
    "TURN_DIRECTIONS",
    "MissionError",
    "load_mission",
    "parse_mission",
]

LEADER_MODES = ("scripted", "external")
TURN_DIRECTIONS = ("right", "left")
#: Key shown for problems with the file as a whole (unreadable, YAML syntax, not a mapping).
FILE_KEY = "(file)"

#: Leader speeds below this are "stopped" for the profile checks, m/s.

T = TypeVar("T")


class MissionError(Exception):
    """A mission file that cannot be flown.

    ``path`` is the file as given (None for data not read from a file),
    ``key`` the key path of the first problem (``vehicles[2].slot``,
    ``formation.gains.forward.kp``, or ``(file)`` for the file as a whole) and
    ``problem`` what is wrong with it. ``problems`` lists every (key, problem)
    found, the first one included. ``str()`` is ``"{file}: {key}: {problem}"``,
    one line per problem.
    """

    def __init__(
        self,
        path: str | os.PathLike[str] | None,
        key: str,
        problem: str,
        problems: Sequence[tuple[str, str]] = (),
    ) -> None:
        self.path = path
        self.key = key
        self.problem = problem
        self.problems: tuple[tuple[str, str], ...] = tuple(problems) or ((key, problem),)
        super().__init__(path, key, problem, self.problems)

    @property
    def file(self) -> str:
        """The file name as shown in the message."""
        return os.fspath(self.path) if self.path is not None else "<mission data>"

    def __str__(self) -> str:
        return "\n".join(f"{self.file}: {key}: {problem}" for key, problem in self.problems)


# --------------------------------------------------------------------------- reading


def load_mission(path: str | os.PathLike[str]) -> Mission:
    """Read, parse and validate the mission file at ``path``.

    Raises MissionError (key ``(file)``) when the file cannot be read or is
    not valid YAML (with the line and column of the syntax error), and for
    every problem :func:`parse_mission` finds. ``Mission.path`` is ``Path(path)``.
    """
    try:
        text = Path(path).read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        _file_error(path, "file not found")
    except IsADirectoryError:
        _file_error(path, "is a directory, not a mission file")
    except PermissionError:
        _file_error(path, "cannot read the file: permission denied")
    except UnicodeDecodeError as exc:
        _file_error(path, f"not UTF-8 text (undecodable byte at offset {exc.start})")
    except OSError as exc:
        _file_error(path, f"cannot read the file: {exc.strerror or exc}")
    try:
        data = yaml.load(text, Loader=_StrictLoader)  # a SafeLoader subclass
    except yaml.YAMLError as exc:
        _file_error(path, _yaml_problem(exc))
    except RecursionError:
        _file_error(path, "YAML nested too deeply")
    return parse_mission(data, path)


def _file_error(path: str | os.PathLike[str], problem: str) -> NoReturn:
    raise MissionError(path, FILE_KEY, problem) from None


def _yaml_problem(exc: yaml.YAMLError) -> str:
    """'YAML syntax error at line L, column C: problem (context)' from a PyYAML error."""
    mark = getattr(exc, "problem_mark", None)
    problem = getattr(exc, "problem", None) or str(exc)
    where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
    context = getattr(exc, "context", None)
    context_mark = getattr(exc, "context_mark", None)
    if context and context_mark is not None:
        problem += f" ({context} at line {context_mark.line + 1})"
    elif context:
        problem += f" ({context})"
    return f"YAML syntax error{where}: {problem}"


class _StrictLoader(yaml.SafeLoader):
    """PyYAML's SafeLoader, but a key given twice in one mapping is an error.

    (PyYAML silently keeps the last one, which would hide, e.g., a second
    ``vehicles:`` list.) Keys brought in by a ``<<:`` merge may be overridden,
    as YAML intends.
    """


def _construct_mapping(loader: _StrictLoader, node: yaml.MappingNode) -> dict[Any, Any]:
    seen: dict[Any, int] = {}
    for key_node, _ in node.value:
        if key_node.tag == "tag:yaml.org,2002:merge":
            continue
        key = loader.construct_object(key_node, deep=True)
        try:
            first = seen.get(key)
        except TypeError:  # unhashable key: construct_mapping reports it
            continue
        if first is not None:
            raise yaml.constructor.ConstructorError(
                None, None, f"duplicate key {key!r} (first given at line {first})",
                key_node.start_mark,
            )  # fmt: skip
        seen[key] = key_node.start_mark.line + 1
    return loader.construct_mapping(node, deep=True)


_StrictLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping)


# --------------------------------------------------------------------------- primitives


class _Invalid(Exception):
    """One problem with one value (internal: collected by _Errors)."""

    def __init__(self, key: str, problem: str) -> None:
        super().__init__(key, problem)
        self.key = key
        self.problem = problem


class _Errors:
    """Every problem found so far, in file order, and the key paths that failed."""

    def __init__(self) -> None:
        self.items: list[tuple[str, str]] = []
        self._bad: set[str] = set()

    def add(self, key: str, problem: str) -> None:
        self.items.append((key, problem))
        self._bad.add(key)

    def failed(self, key: str) -> bool:
        """True when ``key`` or anything under it had a problem."""
        return any(b == key or b.startswith((key + ".", key + "[")) for b in self._bad)


def _fmt(x: float) -> str:
    """A number for a message: 1, 0.5, 1.25 (not 1.0, 0.50000001)."""
    return f"{x:.6g}"


def _dist(x: float) -> str:
    """A distance for a message, m: 0.539, 1.2."""
    return f"{x:.3g}"


def _fmt_vec(v: Sequence[float]) -> str:
    return "(" + ", ".join(_fmt(x) for x in v) + ")"


def _describe(value: object) -> str:
    """What a wrong value is, for 'must be X, got ...'."""
    if value is None:
        return "nothing (null / an empty value)"
    if isinstance(value, bool):
        return f"the boolean {str(value).lower()}"
    if isinstance(value, str):
        shown = repr(value) if len(value) <= 60 else repr(value[:50]) + "..."
        try:
            float(value)
        except ValueError:
            return f"the string {shown}"
        if re.fullmatch(r"\s*[-+]?\d+[eE][-+]?\d+\s*", value):
            return f"the string {shown} (YAML reads 1e3 as text: write 1.0e3)"
        return f"the string {shown} (remove the quotes to give a number)"
    if isinstance(value, dict):
        return "a mapping"
    if isinstance(value, list | tuple):
        return f"a list of {len(value)}"
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, int):
        return str(value)
    return f"a {type(value).__name__}"


def _choices(options: Sequence[str]) -> str:
    return ", ".join(options)


class _Conv(Generic[T]):
    """A value's rule: ``conv(value, key)`` checks a YAML value (raising _Invalid, which
    names ``key``) and returns it typed; ``schema`` is the same rule in JSON Schema, for
    editors (mission/schema.py)."""

    def __init__(self, check: Callable[[object, str], T], schema: dict[str, Any]) -> None:
        self.check = check
        self.schema = schema

    def __call__(self, value: object, key: str) -> T:
        return self.check(value, key)


def _number(value: object, key: str) -> float:
    """A finite real number (YAML int or float, not a boolean), as float."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise _Invalid(key, f"must be a number, got {_describe(value)}")
    try:
        f = float(value)
    except OverflowError:
        raise _Invalid(key, "must be a finite number, got a huge integer") from None
    if not math.isfinite(f):
        raise _Invalid(key, f"must be a finite number, got {_fmt(f)}")
    return f


def _num(
    *,
    gt: float | None = None,
    ge: float | None = None,
    lt: float | None = None,
    le: float | None = None,
    unit: str = "",
) -> _Conv[float]:
    """Converter: a finite number within the given bounds."""
    bounds = [
        f"{op} {_fmt(b)}"
        for op, b in ((">", gt), (">=", ge), ("<", lt), ("<=", le))
        if b is not None
    ]
    suffix = "" if not unit else f" ({unit})" if unit[0].isdigit() else f" {unit}"

    def conv(value: object, key: str) -> float:
        f = _number(value, key)
        if (
            (gt is not None and not f > gt)
            or (ge is not None and not f >= ge)
            or (lt is not None and not f < lt)
            or (le is not None and not f <= le)
        ):
            raise _Invalid(key, f"must be {' and '.join(bounds)}{suffix}, got {_fmt(f)}")
        return f

    schema: dict[str, Any] = {"type": "number", "description": unit} if unit else {"type": "number"}
    for word, bound in (
        ("exclusiveMinimum", gt), ("minimum", ge), ("exclusiveMaximum", lt), ("maximum", le),
    ):  # fmt: skip
        if bound is not None:
            schema[word] = bound
    return _Conv(conv, schema)


def _int(lo: int, hi: int) -> _Conv[int]:
    """Converter: an integer (not a float, not a boolean) in lo..hi."""

    def conv(value: object, key: str) -> int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise _Invalid(key, f"must be an integer {lo}..{hi}, got {_describe(value)}")
        if not lo <= value <= hi:
            shown = str(value) if abs(value) < 10**12 else "a huge integer"
            raise _Invalid(key, f"must be an integer {lo}..{hi}, got {shown}")
        return value

    return _Conv(conv, {"type": "integer", "minimum": lo, "maximum": hi})


def _check_text(value: object, key: str) -> str:
    """A non-empty string."""
    if not isinstance(value, str):
        raise _Invalid(key, f"must be a string, got {_describe(value)}")
    if not value.strip():
        raise _Invalid(key, "must not be empty")
    return value


def _check_any_text(value: object, key: str) -> str:
    """A string, possibly empty."""
    if not isinstance(value, str):
        raise _Invalid(key, f"must be a string, got {_describe(value)}")
    return value


_text = _Conv(_check_text, {"type": "string", "pattern": r"\S"})
_any_text = _Conv(_check_any_text, {"type": "string"})


def _choice(options: Sequence[str]) -> _Conv[str]:
    """Converter: one of the allowed strings."""

    def conv(value: object, key: str) -> str:
        if not isinstance(value, str) or value not in options:
            got = repr(value) if isinstance(value, str) else _describe(value)
            raise _Invalid(key, f"must be one of {_choices(options)}; got {got}")
        return value

    return _Conv(conv, {"enum": list(options)})


def _check_boolean(value: object, key: str) -> bool:
    if not isinstance(value, bool):
        raise _Invalid(key, f"must be true or false, got {_describe(value)}")
    return value


_boolean = _Conv(_check_boolean, {"type": "boolean"})


def _vector(names: Sequence[str], unit: str) -> _Conv[tuple[float, ...]]:
    """Converter: a list of len(names) finite numbers, as a tuple of floats."""
    form = "[" + ", ".join(names) + "]"

    def conv(value: object, key: str) -> tuple[float, ...]:
        if not isinstance(value, list | tuple) or len(value) != len(names):
            raise _Invalid(key, f"must be a list {form} ({unit}), got {_describe(value)}")
        return tuple(_number(x, f"{key}[{i}]") for i, x in enumerate(value))

    n = len(names)
    return _Conv(
        conv,
        {"type": "array", "items": {"type": "number"}, "minItems": n, "maxItems": n,
         "description": f"{form} {unit}"},
    )  # fmt: skip


def _check_connection(value: object, key: str) -> str:
    """A connection string, returned in canonical form."""
    if not isinstance(value, str):
        raise _Invalid(key, f"must be a connection string, got {_describe(value)}")
    try:
        return str(parse_connection(value))
    except ConnectionStringError as exc:
        raise _Invalid(key, str(exc)) from None


_connection = _Conv(
    _check_connection,
    {"type": "string", "pattern": CONNECTION_PATTERN, "description": ACCEPTED_FORMS},
)


# --------------------------------------------------------------------------- the keys


@dataclass(frozen=True)
class _ListOf:
    """A list key: of mappings (a _Section or _Tagged) or of values (a _Conv); ``what``
    says what it lists, for messages; it may not be empty."""

    item: _Section | _Tagged | _Conv[Any]
    what: str


@dataclass(frozen=True)
class _Section:
    """A mapping's keys, in the order messages list them: each a value (_Conv), a nested
    mapping (_Section, which may be left empty or null: an empty mapping, refused when it
    has ``required`` keys) or a list (_ListOf)."""

    entries: dict[str, _Conv[Any] | _Section | _ListOf]
    required: tuple[str, ...] = ()

    @property
    def keys(self) -> tuple[str, ...]:
        return tuple(self.entries)


@dataclass(frozen=True)
class _Tagged:
    """A mapping whose ``tag`` key's value picks its keys (a leader segment's type)."""

    tag: str
    kinds: dict[str, _Section]


_REFERENCE = _Section(
    {
        "lat": _num(ge=-90, le=90, unit="deg"),
        "lon": _num(ge=-180, le=180, unit="deg"),
        "alt": _num(ge=-500, le=20000, unit="m AMSL"),
    },
    required=("lat", "lon", "alt"),
)
_VEHICLE = _Section(
    {
        "name": _text,
        "sysid": _int(1, 254),
        "role": _choice(ROLES),
        "slot": _vector(("forward", "right", "down"), "m"),
        "start": _vector(("north", "east", "down"), "m, common frame NED"),
        "origin": _vector(("north", "east", "down"), "m"),
        "flavour": _choice(FLAVOURS),
        "frame": _choice(FRAMES),
        "connection": _connection,
    },
    required=("name", "sysid", "role"),
)
_PI = _Section({"kp": _num(gt=0, unit="1/s"), "ki": _num(ge=0, unit="1/s²")})
_FORMATION = _Section(
    {
        "gains": _Section(
            {"forward": _PI, "lateral": _PI, "vertical": _Section({"kp": _num(gt=0, unit="1/s")})}
        ),
        "max_speed": _num(gt=0, unit="m/s"),
        "max_accel": _num(gt=0, unit="m/s²"),
        "approach_accel": _num(gt=0, unit="m/s²"),
        "response_time": _num(ge=0, le=2, unit="s"),
        "max_climb": _num(gt=0, unit="m/s"),
        "integrator_limit": _num(ge=0, unit="m·s"),
        "integrator_zone": _num(gt=0, unit="m"),
        "velocity_integrator": _num(ge=0, le=5, unit="1/s"),
        "velocity_integrator_limit": _num(ge=0, unit="m/s"),
        "velocity_lag": _num(gt=0, le=3, unit="s"),
        "course": _Section(
            {
                "trust_speed": _num(gt=0, unit="m/s"),
                "freeze_speed": _num(ge=0, unit="m/s"),
                "max_rate": _num(gt=0, unit="deg/s"),
            }
        ),
        "course_rate_window": _num(ge=0, le=3, unit="s"),
        "course_tau": _num(ge=0, le=5, unit="s"),
        "estimate_tau": _num(gt=0, unit="s"),
        "accel_feedforward": _boolean,
        "lead_time": _num(ge=0, le=1, unit="s"),
        "yaw": _choice(YAW_MODES),
        "min_spacing": _num(gt=0, unit="m"),
        "position_filter": _num(ge=0, le=2, unit="s"),
        "min_separation": _num(gt=0, unit="m"),
        "separation_margin": _num(ge=0, unit="m"),
        "avoid_horizon": _num(gt=0, le=10, unit="s"),
        "avoid_range": _num(gt=0, unit="m"),
        "reassign": _boolean,
        "reassign_turn": _num(gt=0, le=180, unit="deg"),
    }
)
_SEGMENT = _Tagged(
    "type",
    {
        kind: _Section({"type": _choice((kind,)), "duration": _num(gt=0, unit="s"), **keys,
                        "label": _text},
                       required=("type", "duration"))
        for kind, keys in (
            ("hold", {}),
            ("constant", {"velocity": _vector(("forward", "right"), "m/s")}),
            ("accelerate", {"forward": _num(unit="m/s²"), "right": _num(unit="m/s²")}),
            ("turn", {"rate": _num(unit="deg/s"), "radius": _num(gt=0, unit="m"),
                      "direction": _choice(TURN_DIRECTIONS), "ramp": _num(ge=0, unit="s")}),
        )
    },
)  # fmt: skip
_LEADER = _Section(
    {
        "mode": _choice(LEADER_MODES),
        "heading": _num(unit="deg"),
        "segments": _ListOf(_SEGMENT, "segments (mappings with type and duration)"),
    }
)
_GCS = _Section(
    {
        "links": _ListOf(_connection, "connection strings, e.g. [udpin:0.0.0.0:14550]"),
        "sysid": _int(1, 255),
        "rate": _num(gt=0, le=100, unit="Hz"),
        "telemetry_rate": _num(gt=0, le=100, unit="Hz"),
        "stale_timeout": _num(gt=0, unit="s"),
        "leader_coast": _num(ge=0, unit="s"),
        "follower_coast": _num(ge=0, unit="s"),
        "max_round_trip": _num(gt=0, unit="s"),
        "connect_timeout": _num(ge=0, unit="s"),
        "prepare_timeout": _num(ge=0, unit="s"),
        "setpoint_loss": _choice(LOSS_ACTIONS),
    }
)
_ENVIRONMENT = _Section(
    {
        "wind": _Section(
            {
                "speed": _num(ge=0, le=20, unit="m/s"),
                "from": _num(ge=0, lt=360, unit="deg"),
                "gusts": _num(ge=0, le=10, unit="m/s"),
                "gust_length": _num(gt=0, unit="m"),
                "gust_field": _choice(GUST_FIELDS),
            }
        ),
        "noise": _Section(
            {
                "position": _num(ge=0, le=10, unit="m"),
                "velocity": _num(ge=0, le=10, unit="m/s"),
                "correlation": _num(ge=0, unit="s"),
            }
        ),
        "latency": _num(ge=0, le=5, unit="s"),
        "loss": _num(ge=0, lt=1, unit="(0..1, a fraction)"),
        "seed": _int(0, 2**32 - 1),
    }
)
#: The whole file: every key, its rule, what is required (mission/schema.py makes the
#: JSON Schema of it).
MISSION = _Section(
    {
        "name": _text,
        "description": _any_text,
        "reference": _REFERENCE,
        "duration": _num(gt=0, unit="s"),
        "end_action": _choice(END_ACTIONS),
        "vehicles": _ListOf(_VEHICLE, "vehicles (mappings with name, sysid, role, ...)"),
        "formation": _FORMATION,
        "leader": _LEADER,
        "gcs": _GCS,
        "environment": _ENVIRONMENT,
    },
    required=("name", "vehicles"),
)


class _Map:
    """One YAML mapping being read against its _Section: unknown and missing keys are
    reported on creation, and each key is read with its section's rule."""

    def __init__(
        self,
        errs: _Errors,
        data: dict[Any, Any],
        prefix: str,
        section: _Section,
        *,
        what: str = "",
        missing_hint: dict[str, str] | None = None,
    ) -> None:
        self.errs = errs
        self.data = data
        self.prefix = prefix
        self.section = section
        allowed = section.keys
        for k in data:
            if k in allowed:
                continue
            if not isinstance(k, str):
                errs.add(
                    self.key(str(k)),
                    f"key {k!r} is not a string (in YAML, yes/no/on/off are booleans); "
                    f"allowed keys{what}: {_choices(allowed)}",
                )
                continue
            hint = difflib.get_close_matches(k, allowed, n=1)
            errs.add(
                self.key(k),
                f"unknown key {k!r}{what}"
                + (f" (did you mean {hint[0]!r}?)" if hint else "")
                + f"; allowed keys: {_choices(allowed)}",
            )
        for k in section.required:
            if k not in data:
                hint = (missing_hint or {}).get(k, "")
                errs.add(self.key(k), "required key missing" + (f": {hint}" if hint else ""))

    def key(self, name: str) -> str:
        return f"{self.prefix}.{name}" if self.prefix else name

    def has(self, name: str) -> bool:
        return name in self.data

    def read(self, name: str, default: T) -> T:
        """The value of ``name`` by its rule, or ``default`` when absent or wrong (recorded)."""
        conv = self.section.entries[name]
        assert isinstance(conv, _Conv), name
        if name not in self.data:
            return default
        try:
            return conv(self.data[name], self.key(name))
        except _Invalid as exc:
            self.errs.add(exc.key, exc.problem)
            return default

    def ok(self, name: str) -> bool:
        """True when ``name`` is present and had no problem."""
        return name in self.data and not self.errs.failed(self.key(name))

    def sub(self, name: str) -> _Map | None:
        """A nested mapping (null counts as empty), or None when absent or not a mapping."""
        section = self.section.entries[name]
        assert isinstance(section, _Section), name
        if name not in self.data:
            return None
        value = self.data[name]
        if value is None:
            value = {}
        if not isinstance(value, dict):
            self.errs.add(
                self.key(name),
                f"must be a mapping with keys {_choices(section.keys)}, got {_describe(value)}",
            )
            return None
        return _Map(self.errs, value, self.key(name), section)

    def items(self, name: str) -> list[Any] | None:
        """A list value, or None (recorded) when it is not a list."""
        listed = self.section.entries[name]
        assert isinstance(listed, _ListOf), name
        if name not in self.data:
            return None
        value = self.data[name]
        if not isinstance(value, list):
            self.errs.add(
                self.key(name), f"must be a list of {listed.what}, got {_describe(value)}"
            )
            return None
        return value


# --------------------------------------------------------------------------- the mission


def parse_mission(data: object, path: str | os.PathLike[str] | None = None) -> Mission:
    """Validate already-loaded YAML data (dicts, lists, scalars) into a Mission.

    ``path`` is only used in messages and as ``Mission.path``. Raises
    MissionError listing every problem found.
    """
    errs = _Errors()
    if not isinstance(data, dict):
        problem = (
            "the file is empty; a mission needs at least name and vehicles"
            if data is None
            else f"the top level must be a mapping (name: ..., vehicles: ...), "
            f"got {_describe(data)}"
        )
        raise MissionError(path, FILE_KEY, problem)
    top = _Map(
        errs, data, "", MISSION,
        missing_hint={"vehicles": "a mission lists its vehicles (at least the leader)"},
    )  # fmt: skip
    name = top.read("name", "")
    description = top.read("description", "")
    reference = _reference(top)
    duration = top.read("duration", None)
    end_action = top.read("end_action", "hold")
    formation = _formation(top)
    vehicles = _vehicles(
        top, None if errs.failed("formation.min_spacing") else formation.min_spacing
    )
    leader, profile = _leader(
        top, None if errs.failed("formation.max_speed") else formation.max_speed
    )
    gcs = _gcs(top)
    environment = _environment(top)

    # Cross-checks between sections.
    if not errs.failed("gcs.sysid"):
        for i, v in vehicles:
            if v.sysid == gcs.sysid and not errs.failed(f"vehicles[{i}].sysid"):
                errs.add(
                    f"vehicles[{i}].sysid",
                    f"sysid {v.sysid} of {v.name!r} is the ground station's own (gcs.sysid); "
                    "give the vehicle or the GCS another one",
                )
    if profile is not None and not (
        errs.failed("leader") or errs.failed("vehicles") or errs.failed("formation")
    ):
        _check_feasible(errs, profile, vehicles, formation)
    if leader.mode == "external" and duration is None and not top.has("duration"):
        errs.add(
            "duration",
            "required key missing: with leader.mode external the GCS cannot know how long "
            "the leader flies, so the formation phase needs a duration (s)",
        )

    if errs.items:
        problems = _in_file_order(errs.items, data)
        key, problem = problems[0]
        raise MissionError(path, key, problem, problems)
    return Mission(
        name=name,
        path=Path(path) if path is not None else None,
        vehicles=tuple(v for _, v in vehicles),
        formation=formation,
        leader=leader,
        gcs=gcs,
        reference=reference,
        duration=duration,
        end_action=end_action,
        environment=environment,
        description=description,
    )


def _in_file_order(items: list[tuple[str, str]], data: dict[Any, Any]) -> list[tuple[str, str]]:
    """Problems sorted by their top-level key's place in the file, then by list index (stable)."""
    order = {k: i for i, k in enumerate(data)}

    def section(item: tuple[str, str]) -> tuple[int, int]:
        head = re.split(r"[.\[]", item[0], maxsplit=1)[0]
        index = re.search(r"\[(\d+)\]", item[0])
        return order.get(head, len(order)), int(index.group(1)) if index else -1

    return sorted(items, key=section)


def _reference(top: _Map) -> Geodetic | None:
    m = top.sub("reference")
    if m is None:
        return None
    lat = m.read("lat", 0.0)
    lon = m.read("lon", 0.0)
    alt = m.read("alt", 0.0)
    return Geodetic(lat, lon, alt)


def _formation(top: _Map) -> Formation:
    d = Formation()
    m = top.sub("formation")
    if m is None:
        return d
    forward, lateral, vertical_kp = d.forward, d.lateral, d.vertical_kp
    g = m.sub("gains")
    if g is not None:
        forward = _pi_gains(g, "forward", d.forward)
        lateral = _pi_gains(g, "lateral", d.lateral)
        v = g.sub("vertical")
        if v is not None:
            vertical_kp = v.read("kp", d.vertical_kp)
    trust, freeze = d.course_trust_speed, d.course_freeze_speed
    max_rate = d.course_max_rate
    c = m.sub("course")
    if c is not None:
        trust = c.read("trust_speed", trust)
        freeze = c.read("freeze_speed", freeze)
        max_rate = math.radians(c.read("max_rate", math.degrees(max_rate)))
        if not m.errs.failed("formation.course") and freeze >= trust:
            given = "freeze_speed" if c.has("freeze_speed") else "trust_speed"
            m.errs.add(
                f"formation.course.{given}",
                f"freeze_speed ({_fmt(freeze)} m/s) must be below trust_speed "
                f"({_fmt(trust)} m/s): the course is trusted above trust_speed and frozen "
                "below freeze_speed (hysteresis)",
            )
    min_spacing = m.read("min_spacing", d.min_spacing)
    min_separation = m.read("min_separation", d.min_separation)
    margin = m.read("separation_margin", d.separation_margin)
    bad = ("formation.min_spacing", "formation.min_separation", "formation.separation_margin")
    if not any(m.errs.failed(k) for k in bad) and min_separation + margin >= min_spacing:
        m.errs.add(
            "formation.min_separation" if m.has("min_separation") else "formation.min_spacing",
            f"min_separation + separation_margin ({_fmt(min_separation + margin)} m) must be "
            f"below min_spacing ({_fmt(min_spacing)} m): followers in their slots would be "
            "pushed apart by the safety filter",
        )
    #: keys read as they are, into the model field of the same name
    same = (
        "max_speed", "max_accel", "approach_accel", "response_time", "max_climb",
        "integrator_limit", "integrator_zone", "velocity_integrator",
        "velocity_integrator_limit", "velocity_lag", "estimate_tau", "course_tau",
        "accel_feedforward", "lead_time", "course_rate_window", "yaw", "position_filter",
        "avoid_horizon", "avoid_range", "reassign",
    )  # fmt: skip
    return Formation(
        forward=forward,
        lateral=lateral,
        vertical_kp=vertical_kp,
        course_trust_speed=trust,
        course_freeze_speed=freeze,
        course_max_rate=max_rate,
        min_spacing=min_spacing,
        min_separation=min_separation,
        separation_margin=margin,
        reassign_turn=math.radians(m.read("reassign_turn", math.degrees(d.reassign_turn))),
        **{key: m.read(key, getattr(d, key)) for key in same},
    )


def _pi_gains(g: _Map, name: str, default: Gains) -> Gains:
    m = g.sub(name)
    if m is None:
        return default
    return Gains(kp=m.read("kp", default.kp), ki=m.read("ki", default.ki))


def _vehicles(top: _Map, min_spacing: float | None) -> list[tuple[int, Vehicle]]:
    """The vehicles that parsed, with their index in the list, after the cross-checks."""
    errs = top.errs
    items = top.items("vehicles")
    if items is None:
        return []
    if not items:
        errs.add("vehicles", "must list at least one vehicle (the leader)")
        return []
    vehicles: list[tuple[int, Vehicle]] = []
    all_parsed = True
    for i, item in enumerate(items):
        v = _vehicle(errs, item, f"vehicles[{i}]")
        if v is None:
            all_parsed = False
        else:
            vehicles.append((i, v))

    # Names and sysids are unique.
    by_name: dict[str, int] = {}
    by_sysid: dict[int, int] = {}
    for i, v in vehicles:
        if not errs.failed(f"vehicles[{i}].name"):
            if v.name in by_name:
                j = by_name[v.name]
                errs.add(
                    f"vehicles[{i}].name",
                    f"duplicate vehicle name {v.name!r} (also vehicles[{j}]); names must be unique",
                )
            else:
                by_name[v.name] = i
        if not errs.failed(f"vehicles[{i}].sysid"):
            if v.sysid in by_sysid:
                j = by_sysid[v.sysid]
                other = dict(vehicles)[j].name
                errs.add(
                    f"vehicles[{i}].sysid",
                    f"duplicate sysid {v.sysid}: {v.name!r} and {other!r} (vehicles[{j}]) "
                    "both use it; every vehicle needs its own MAVLink system id",
                )
            else:
                by_sysid[v.sysid] = i

    # Exactly one leader; slots for followers only.
    roles_known = all_parsed and not any(errs.failed(f"vehicles[{i}].role") for i, _ in vehicles)
    leaders = [(i, v) for i, v in vehicles if v.is_leader]
    if roles_known and not leaders:
        errs.add(
            "vehicles",
            f"leader missing: exactly one vehicle needs role: leader (roles: {_choices(ROLES)})",
        )
    for i, v in leaders[1:]:
        errs.add(
            f"vehicles[{i}].role",
            f"more than one leader: {v.name!r} and {leaders[0][1].name!r} "
            f"(vehicles[{leaders[0][0]}]) both have role: leader; exactly one vehicle leads",
        )
    for i, v in vehicles:
        key = f"vehicles[{i}].slot"
        if errs.failed(key) or errs.failed(f"vehicles[{i}].role"):
            continue
        if v.is_leader and v.slot is not None:
            errs.add(
                key,
                f"slot given for the leader {v.name!r}: a slot is a follower's place relative "
                "to the leader; remove it",
            )
        elif not v.is_leader and v.slot is None:
            errs.add(
                key,
                f"slot missing for the follower {v.name!r}: give slot: [forward, right, down] "
                "(m, in the leader's velocity frame)",
            )
    if min_spacing is None:
        return vehicles

    # Slots apart from each other and from the leader (at (0, 0, 0) in the slot frame).
    leader_name = leaders[0][1].name if len(leaders) == 1 else None
    placed: list[tuple[int, Vehicle]] = []
    for i, v in vehicles:
        if v.is_leader or v.slot is None or errs.failed(f"vehicles[{i}].slot"):
            continue
        key = f"vehicles[{i}].slot"
        d0 = math.dist(v.slot, (0.0, 0.0, 0.0))
        if d0 < min_spacing:
            who = f"the leader {leader_name!r}" if leader_name is not None else "the leader"
            errs.add(
                key,
                f"slot {_fmt_vec(v.slot)} of {v.name!r} is {_dist(d0)} m from {who} (its "
                f"position is (0, 0, 0) in the slot frame), closer than formation.min_spacing "
                f"{_fmt(min_spacing)} m",
            )
        for j, w in placed:
            assert w.slot is not None
            d = math.dist(v.slot, w.slot)
            if d < min_spacing:
                errs.add(
                    key,
                    f"slot {_fmt_vec(v.slot)} of {v.name!r} is {_dist(d)} m from the slot "
                    f"{_fmt_vec(w.slot)} of {w.name!r} (vehicles[{j}]), closer than "
                    f"formation.min_spacing {_fmt(min_spacing)} m",
                )
        placed.append((i, v))

    # Start points apart on the ground (each vehicle takes off from below its start).
    started: list[tuple[int, Vehicle]] = []
    for i, v in vehicles:
        if v.start is None or errs.failed(f"vehicles[{i}].start"):
            continue
        for j, w in started:
            assert w.start is not None
            d = math.dist(v.start[:2], w.start[:2])
            if d < min_spacing:
                errs.add(
                    f"vehicles[{i}].start",
                    f"start {_fmt_vec(v.start)} of {v.name!r} is {_dist(d)} m (horizontally) "
                    f"from the start {_fmt_vec(w.start)} of {w.name!r} (vehicles[{j}]), closer "
                    f"than formation.min_spacing {_fmt(min_spacing)} m; vehicles take off "
                    "from the ground below their start points",
                )
        started.append((i, v))
    return vehicles


def _vehicle(errs: _Errors, item: object, prefix: str) -> Vehicle | None:
    if not isinstance(item, dict):
        errs.add(
            prefix,
            f"a vehicle must be a mapping (name: ..., sysid: ..., role: ...), "
            f"got {_describe(item)}",
        )
        return None
    m = _Map(errs, item, prefix, _VEHICLE)
    name = m.read("name", "")
    start = m.read("start", None)
    if start is not None and not start[2] < 0:
        errs.add(
            m.key("start"),
            f"start {_fmt_vec(start)} of {name or prefix!r} is at or below the ground: "
            "down must be < 0 (NED: 3 m up is -3); start is the hover point after takeoff",
        )
    return Vehicle(
        name=name,
        sysid=m.read("sysid", 0),
        role=m.read("role", "follower"),
        slot=_vec3(m.read("slot", None)),
        start=_vec3(start),
        origin=_vec3(m.read("origin", None)),
        flavour=m.read("flavour", "ardupilot"),
        frame=m.read("frame", "x"),
        connection=m.read("connection", None),
    )


def _vec3(v: tuple[float, ...] | None) -> Vec3 | None:
    return None if v is None else (v[0], v[1], v[2])


def _leader(top: _Map, max_speed: float | None) -> tuple[Leader, LeaderProfile | None]:
    """The leader section, and its profile when it is scripted and flyable."""
    errs = top.errs
    m = top.sub("leader")
    if m is None and top.has("leader"):
        return Leader(), None  # not a mapping: reported
    if m is None:
        m = _Map(errs, {}, "leader", _LEADER)
    mode = m.read("mode", "scripted")
    heading_deg = m.read("heading", 0.0)
    items = m.items("segments")
    segments: list[Segment] = []
    profile = None
    if mode == "external" and m.has("segments") and not errs.failed("leader.mode"):
        errs.add(
            "leader.segments",
            "segments given with an external leader: an external leader is only watched, "
            "never driven; remove segments or use mode: scripted",
        )
    elif mode == "scripted" and not errs.failed("leader.mode"):
        if not m.has("segments") or (items is not None and not items):
            errs.add(
                "leader.segments",
                "a scripted leader needs a non-empty list of segments "
                f"(types: {_choices(SEGMENT_KINDS)}); use mode: external to only watch it",
            )
        for i, item in enumerate(items or []):
            seg = _segment(errs, item, f"leader.segments[{i}]")
            if seg is not None:
                segments.append(seg)
        if not errs.failed("leader"):
            profile = _check_profile(errs, math.radians(heading_deg), segments, max_speed)
    leader = Leader(mode=mode, heading=math.radians(heading_deg), segments=tuple(segments))
    return leader, profile


def _segment(errs: _Errors, item: object, prefix: str) -> Segment | None:
    if not isinstance(item, dict):
        errs.add(
            prefix,
            f"a segment must be a mapping (type: ..., duration: ...), got {_describe(item)}",
        )
        return None
    if "type" not in item:
        errs.add(f"{prefix}.type", f"required key missing: one of {_choices(SEGMENT_KINDS)}")
        return None
    kind = item["type"]
    if not isinstance(kind, str) or kind not in _SEGMENT.kinds:
        got = repr(kind) if isinstance(kind, str) else _describe(kind)
        errs.add(
            f"{prefix}.type",
            f"unknown segment type {got}; allowed: {_choices(SEGMENT_KINDS)}",
        )
        return None
    m = _Map(errs, item, prefix, _SEGMENT.kinds[kind], what=f" for a {kind} segment")
    duration = m.read("duration", 1.0)
    label = m.read("label", "")
    if kind == "hold":
        return Segment(kind, duration, label=label or "hold")
    if kind == "constant":
        velocity = m.read("velocity", None)
        vel2 = None if velocity is None else (velocity[0], velocity[1])
        return Segment(kind, duration, velocity=vel2, label=label or "uniform")
    if kind == "accelerate":
        forward = m.read("forward", 0.0)
        right = m.read("right", 0.0)
        if forward == 0 and right == 0 and not errs.failed(prefix):
            errs.add(
                prefix,
                "an accelerate segment needs a non-zero forward or right acceleration (m/s²); "
                "use a constant segment to keep the velocity",
            )
        if not label:
            label = (
                "accelerate lateral" if forward == 0
                else ("decelerate" if forward < 0 else "accelerate forward") if right == 0
                else "accelerate"
            )  # fmt: skip
        return Segment(kind, duration, accel=(forward, right), label=label)
    # turn
    ramp = m.read("ramp", 0.0)
    if ramp > duration / 2 and not errs.failed(m.key("ramp")):
        errs.add(m.key("ramp"), f"must be at most half the duration ({_fmt(duration / 2)} s)")
    has_rate, has_radius = m.has("rate"), m.has("radius")
    if has_rate == has_radius:
        errs.add(
            prefix,
            ("a turn takes either rate or radius, not both" if has_rate
             else "a turn needs rate or radius")
            + ": rate in deg/s (+ = right, - = left), or radius in m (> 0) with "
            "direction right or left (the rate is then the leader's speed / radius)",
        )  # fmt: skip
        return Segment(kind, duration, label=label or "turn")
    if has_rate:
        if m.has("direction"):
            errs.add(
                m.key("direction"),
                "direction is only for a turn given by radius; with rate, its sign gives "
                "the direction (+ = right, - = left)",
            )
        rate = m.read("rate", 1.0)
        if rate == 0 and not errs.failed(m.key("rate")):
            errs.add(m.key("rate"), "must not be 0 (use a constant segment to fly straight)")
        return Segment(
            kind, duration, rate=math.radians(rate), ramp=ramp,
            direction="right" if rate >= 0 else "left", label=label or "turn",
        )  # fmt: skip
    radius = m.read("radius", 1.0)
    direction = m.read("direction", "right")
    return Segment(
        kind, duration, radius=radius, direction=direction, ramp=ramp, label=label or "turn"
    )


def _check_profile(
    errs: _Errors, heading: float, segments: Sequence[Segment], max_speed: float | None
) -> LeaderProfile | None:
    """Fly the profile on paper: radius turns need a moving leader; the leader must stay
    within max_speed. Returns the profile, None if it cannot be flown."""
    try:
        profile = LeaderProfile(Leader(heading=heading, segments=tuple(segments)))
    except ProfileError as err:
        errs.add(
            f"leader.segments[{err.segment}]",
            "a turn given by radius needs a moving leader, but the leader is stopped "
            "at the start of this segment; give rate (deg/s) or a velocity first",
        )
        return None
    speed, index = profile.max_speed()
    _check_speed(errs, f"leader.segments[{index}]", speed, max_speed)
    return profile


def _check_feasible(
    errs: _Errors,
    profile: LeaderProfile,
    vehicles: list[tuple[int, Vehicle]],
    formation: Formation,
) -> None:
    """Walk the scripted profile with every follower's slot (mission.profile.slot_demands):
    a follower that would need more than formation.max_speed or max_accel to keep its
    slot is reported once, at the first instant, in the segment of that instant."""
    followers = [(i, v) for i, v in vehicles if v.role == "follower" and v.slot is not None]
    if not followers or not profile.pieces:
        return
    t, speed, accel = slot_demands(profile, np.array([v.slot for _, v in followers]))
    starts = np.array([p.start for p in profile.pieces])
    for q, (i, v) in enumerate(followers):
        for doing, need, limit, key, unit in (
            ("fly at", speed[:, q], formation.max_speed, "max_speed", "m/s"),
            ("accelerate at", accel[:, q], formation.max_accel, "max_accel", "m/s²"),
        ):
            over = np.flatnonzero(need > limit + 1e-9)
            if not over.size:
                continue
            k = int(over[0])
            segment = int(np.searchsorted(starts, t[k], side="right")) - 1
            worst = float(need.max())
            errs.add(
                f"leader.segments[{segment}]",
                f"follower {v.name!r} (vehicles[{i}], slot {_fmt(v.slot[0])}, "
                f"{_fmt(v.slot[1])}) would need to {doing} {need[k]:.2f} {unit} at "
                f"t = {t[k]:.2f} s into the profile (up to {worst:.2f} {unit}), above "
                f"formation.{key} {_fmt(limit)} {unit}: slow the leader, widen the turn "
                "or bring the slot closer in",
            )
            break


def _check_speed(errs: _Errors, key: str, speed: float, max_speed: float | None) -> bool:
    """Record a problem when the leader outruns the followers' speed limit."""
    if max_speed is None or speed <= max_speed + 1e-9:
        return True
    errs.add(
        key,
        f"the leader reaches {_fmt(speed)} m/s in this segment, above formation.max_speed "
        f"{_fmt(max_speed)} m/s: the followers could not keep up",
    )
    return False


def _environment(top: _Map) -> Environment:
    d = Environment()
    m = top.sub("environment")
    if m is None:
        return d
    wind, noise = d.wind, d.noise
    w = m.sub("wind")
    if w is not None:
        wind = Wind(
            speed=w.read("speed", wind.speed),
            direction=math.radians(w.read("from", math.degrees(wind.direction))),
            gusts=w.read("gusts", wind.gusts),
            gust_length=w.read("gust_length", wind.gust_length),
            gust_field=w.read("gust_field", wind.gust_field),
        )
    n = m.sub("noise")
    if n is not None:
        noise = Noise(
            position=n.read("position", noise.position),
            velocity=n.read("velocity", noise.velocity),
            correlation=n.read("correlation", noise.correlation),
        )
    return Environment(
        wind=wind,
        noise=noise,
        latency=m.read("latency", d.latency),
        loss=m.read("loss", d.loss),
        seed=m.read("seed", d.seed),
    )


def _gcs(top: _Map) -> Gcs:
    d = Gcs()
    m = top.sub("gcs")
    if m is None:
        return d
    links = d.links
    items = m.items("links")
    if items is not None:
        if not items:
            m.errs.add(
                "gcs.links",
                f"must list at least one connection string (default: [{d.links[0]}])",
            )
        parsed: list[str] = []
        for i, text in enumerate(items):
            key = f"gcs.links[{i}]"
            try:
                link = _connection(text, key)
            except _Invalid as exc:
                m.errs.add(exc.key, exc.problem)
                continue
            if link in parsed:
                m.errs.add(key, f"duplicate link {link!r} (also gcs.links[{parsed.index(link)}])")
            parsed.append(link)
        links = tuple(parsed)
    telemetry_rate = m.read("telemetry_rate", d.telemetry_rate)
    stale_timeout = m.read("stale_timeout", d.stale_timeout)
    if (
        not m.errs.failed("gcs.telemetry_rate")
        and not m.errs.failed("gcs.stale_timeout")
        and stale_timeout < 2.0 / telemetry_rate
    ):
        m.errs.add(
            "gcs.stale_timeout" if m.has("stale_timeout") else "gcs.telemetry_rate",
            f"stale_timeout {_fmt(stale_timeout)} s is shorter than two telemetry periods "
            f"({_fmt(2.0 / telemetry_rate)} s at telemetry_rate {_fmt(telemetry_rate)} Hz): "
            "every vehicle would go stale between two position messages",
        )
    return Gcs(
        links=links,
        sysid=m.read("sysid", d.sysid),
        rate=m.read("rate", d.rate),
        telemetry_rate=telemetry_rate,
        stale_timeout=stale_timeout,
        leader_coast=m.read("leader_coast", d.leader_coast),
        follower_coast=m.read("follower_coast", d.follower_coast),
        max_round_trip=m.read("max_round_trip", d.max_round_trip),
        connect_timeout=m.read("connect_timeout", d.connect_timeout),
        prepare_timeout=m.read("prepare_timeout", d.prepare_timeout),
        setpoint_loss=m.read("setpoint_loss", d.setpoint_loss),
    )
