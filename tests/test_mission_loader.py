"""mission.loader: every mission file loads; every mistake is refused with file, key and problem."""

from __future__ import annotations

import contextlib
import copy
import math
import os
import pickle
import re
from pathlib import Path
from typing import Any

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mission.geo import Geodetic
from mission.loader import FILE_KEY, MissionError, load_mission, parse_mission
from mission.model import Environment, Formation, Gains, Gcs, Mission, Noise, Segment, Wind

MISSION_DIR = Path(__file__).resolve().parent.parent / "mission"
MISSION_FILES = sorted(MISSION_DIR.glob("*.yaml"))


# --------------------------------------------------------------------------- helpers


def base() -> dict[str, Any]:
    """A small valid mission as YAML data; tests break one thing in a copy."""
    return {
        "name": "test",
        "vehicles": [
            {"name": "lead", "sysid": 1, "role": "leader", "start": [0, 0, -3]},
            {
                "name": "f1",
                "sysid": 2,
                "role": "follower",
                "slot": [-1, -1, 0],
                "start": [-2, -2, -3],
            },
            {
                "name": "f2",
                "sysid": 3,
                "role": "follower",
                "slot": [-1, 1, 0],
                "start": [-2, 2, -3],
            },
        ],
        "leader": {"segments": [{"type": "constant", "duration": 10, "velocity": [1, 0]}]},
    }


def write(tmp_path: Path, data: object, name: str = "m.yaml") -> Path:
    path = tmp_path / name
    path.write_text(data if isinstance(data, str) else yaml.safe_dump(data, sort_keys=False))
    return path


def refused(tmp_path: Path, data: object) -> tuple[MissionError, Path]:
    path = write(tmp_path, data)
    with pytest.raises(MissionError) as info:
        load_mission(path)
    return info.value, path


def check(err: MissionError, path: Path | str, key: str, *fragments: str) -> str:
    """The problem at ``key`` contains every fragment; the message names file, key, problem."""
    matches = [p for k, p in err.problems if k == key and all(f in p for f in fragments)]
    assert matches, f"no problem at {key!r} with {fragments}; got:\n{err}"
    problem = matches[0]
    assert f"{os.fspath(path)}: {key}: {problem}" in str(err).splitlines()
    assert (err.key, err.problem) == err.problems[0]
    return problem


def expect(tmp_path: Path, data: object, key: str, *fragments: str, only: bool = True) -> str:
    """Load ``data`` from a file; it must be refused at ``key`` (and, by default, only there)."""
    err, path = refused(tmp_path, data)
    problem = check(err, path, key, *fragments)
    if only:
        assert len(err.problems) == 1, str(err)
        assert str(err) == f"{path}: {key}: {problem}"
    assert err.path == path
    return problem


def mutate(**changes: Any) -> dict[str, Any]:
    """base() with dotted-path changes, e.g. mutate(**{"vehicles.1.slot": [0, 0, 0]}).

    _DELETE removes a key; a list index one past the end appends.
    """
    data = base()
    for dotted, value in changes.items():
        node: Any = data
        parts = dotted.split(".")
        for part in parts[:-1]:
            node = node[int(part)] if isinstance(node, list) else node.setdefault(part, {})
        last: Any = int(parts[-1]) if isinstance(node, list) else parts[-1]
        if value is _DELETE:
            del node[last]
        elif isinstance(node, list) and last == len(node):
            node.append(value)
        else:
            node[last] = value
    return data


_DELETE = object()


# --------------------------------------------------------------------------- the missions here


@pytest.mark.parametrize("path", MISSION_FILES, ids=[p.name for p in MISSION_FILES])
def test_every_mission_file_loads(path: Path) -> None:
    m = load_mission(path)
    assert isinstance(m, Mission)
    assert m.path == path
    assert m.name == path.stem
    assert m.flight_duration > 0
    assert sum(v.is_leader for v in m.vehicles) == 1


def test_expected_mission_files_exist() -> None:
    names = {p.name for p in MISSION_FILES}
    assert {
        "paper_table3.yaml",
        "seven_vee.yaml",
        "line_abreast.yaml",
        "single_vehicle.yaml",
        "ardupilot_sitl_external.yaml",
        "px4_sitl_external.yaml",
    } <= names


def test_paper_table3_is_table3() -> None:
    m = load_mission(MISSION_DIR / "paper_table3.yaml")
    rows = [(v.name, v.sysid, v.role, v.start, v.slot, v.flavour) for v in m.vehicles]
    assert rows == [
        ("leader", 1, "leader", (0.0, 0.0, -3.0), None, "ardupilot"),
        ("follower1", 2, "follower", (3.0, -2.0, -3.0), (-1.0, -1.0, 0.0), "ardupilot"),
        ("follower2", 3, "follower", (-2.0, -1.0, -3.0), (-2.0, -2.0, 0.0), "ardupilot"),
        ("follower3", 4, "follower", (-1.0, -2.0, -3.0), (-1.0, 1.0, 0.0), "ardupilot"),
        ("follower4", 5, "follower", (-4.0, -1.0, -3.0), (-2.0, 2.0, 0.0), "ardupilot"),
    ]
    assert m.leader_vehicle.name == "leader"
    assert m.reference is None
    assert m.end_action == "hold"
    assert m.duration is None
    assert m.flight_duration == 63.5
    assert m.formation == Formation(min_spacing=1.0, reassign=False)  # defaults, own slots
    assert m.gcs == Gcs()
    assert m.leader.mode == "scripted"
    assert m.leader.heading == 0.0
    assert m.leader.segments == (
        Segment("constant", 12.0, velocity=(1.5, 0.0), label="uniform"),
        Segment("accelerate", 6.0, accel=(0.15, 0.0), label="accelerate forward"),
        Segment("constant", 6.0, label="uniform"),
        Segment("accelerate", 5.0, accel=(0.0, 0.2), label="accelerate lateral"),
        Segment("constant", 5.0, label="uniform"),
        Segment("turn", 16.5, rate=math.radians(12.0), direction="right", ramp=1.5, label="turn"),
        Segment("constant", 4.0, label="uniform"),
        Segment("accelerate", 5.0, accel=(-0.52, 0.0), label="decelerate"),
        Segment("hold", 4.0, label="hold"),
    )
    # The turn is 180 degrees to the right (the ramps at its ends cost one ramp's worth).
    turn = m.leader.segments[5]
    assert turn.rate is not None
    assert math.degrees(turn.rate * (turn.duration - turn.ramp)) == pytest.approx(180.0)


def test_sitl_missions_connections() -> None:
    ap = load_mission(MISSION_DIR / "ardupilot_sitl_external.yaml")
    assert [v.connection for v in ap.vehicles] == [
        f"tcp:127.0.0.1:{p}" for p in range(5760, 5801, 10)
    ]
    assert ap.leader.mode == "external" and ap.leader.segments == ()
    assert ap.flight_duration == 120.0
    px4 = load_mission(MISSION_DIR / "px4_sitl_external.yaml")
    assert [v.connection for v in px4.vehicles] == [
        f"udpin:127.0.0.1:{p}" for p in range(14540, 14545)
    ]
    assert [v.sysid for v in px4.vehicles] == [1, 2, 3, 4, 5]
    assert {v.flavour for v in px4.vehicles} == {"px4"}
    assert px4.leader.mode == "external"
    # Same Table 3 geometry as the paper mission.
    paper = load_mission(MISSION_DIR / "paper_table3.yaml")
    for m in (ap, px4):
        assert [(v.start, v.slot) for v in m.vehicles] == [
            (v.start, v.slot) for v in paper.vehicles
        ]


def test_other_missions_shapes() -> None:
    vee = load_mission(MISSION_DIR / "seven_vee.yaml")
    assert [v.sysid for v in vee.vehicles] == list(range(1, 8))
    assert any(s.kind == "turn" for s in vee.leader.segments)
    line = load_mission(MISSION_DIR / "line_abreast.yaml")
    assert sorted(v.slot for v in line.followers) == [  # type: ignore[type-var]
        (0.0, -4.0, 0.0), (0.0, -2.0, 0.0), (0.0, 2.0, 0.0), (0.0, 4.0, 0.0)
    ]  # fmt: skip
    single = load_mission(MISSION_DIR / "single_vehicle.yaml")
    assert single.followers == ()
    assert single.leader_vehicle.start == (0.0, 0.0, -3.0)
    turned = sum(math.degrees(s.rate * s.duration) for s in single.leader.segments if s.rate)
    assert turned == pytest.approx(0.0)  # a right and a left 90 deg turn
    for m in (vee, line, single):
        assert 30 <= m.flight_duration <= 50


def test_readme_example_loads(tmp_path: Path) -> None:
    readme = (MISSION_DIR / "README.md").read_text()
    block = re.search(r"```yaml\n(.*?)```", readme, re.S)
    assert block is not None
    m = load_mission(write(tmp_path, block.group(1)))
    assert m.name == "three_ship"
    assert m.leader.heading == pytest.approx(math.pi / 2)


# --------------------------------------------------------------------------- what a good file gives


def test_defaults_and_conversions(tmp_path: Path) -> None:
    data = base()
    data["leader"] = {
        "heading": 90,
        "segments": [
            {"type": "hold", "duration": 2},
            {"type": "constant", "duration": 3, "velocity": [2, 0.5]},
            {"type": "accelerate", "duration": 1, "right": 0.3},
            {"type": "accelerate", "duration": 1, "forward": 0.2, "right": 0.1},
            {"type": "turn", "duration": 4, "rate": -10},
            {"type": "turn", "duration": 4, "radius": 20, "direction": "left", "label": "arc"},
            {"type": "turn", "duration": 4, "radius": 20},
        ],
    }
    path = write(tmp_path, data)
    m = load_mission(str(path))
    assert m.path == path
    assert m.description == ""
    assert m.end_action == "hold"
    assert m.formation == Formation()
    assert m.gcs == Gcs()
    assert m.leader.heading == pytest.approx(math.pi / 2)
    segs = m.leader.segments
    assert [s.label for s in segs] == [
        "hold", "uniform", "accelerate lateral", "accelerate", "turn", "arc", "turn",
    ]  # fmt: skip
    assert segs[1].velocity == (2.0, 0.5) and isinstance(segs[1].velocity, tuple)
    assert segs[2].accel == (0.0, 0.3)
    assert segs[4].rate == pytest.approx(math.radians(-10)) and segs[4].direction == "left"
    assert (segs[5].radius, segs[5].direction, segs[5].rate) == (20.0, "left", None)
    assert segs[6].direction == "right"
    f1 = m.vehicles[1]
    assert f1.slot == (-1.0, -1.0, 0.0) and isinstance(f1.slot, tuple)
    assert all(isinstance(x, float) for x in f1.slot)
    assert (f1.flavour, f1.frame, f1.origin, f1.connection) == ("ardupilot", "x", None, None)
    assert m.by_sysid(3) is m.vehicles[2]


def test_every_key_given(tmp_path: Path) -> None:
    data = base()
    data.update(
        description="all keys",
        reference={"lat": 47.397742, "lon": 8.545594, "alt": 488.0},
        duration=30,
        end_action="land",
        formation={
            "gains": {
                "forward": {"kp": 0.8, "ki": 0.05},
                "lateral": {"kp": 1.2, "ki": 0},
                "vertical": {"kp": 0.7},
            },
            "max_speed": 4,
            "max_accel": 2.5,
            "approach_accel": 1.5,
            "response_time": 0.4,
            "max_climb": 1.0,
            "integrator_limit": 0,
            "integrator_zone": 0.8,
            "velocity_integrator": 0.5,
            "velocity_integrator_limit": 2.0,
            "velocity_lag": 0.8,
            "course": {"trust_speed": 1.5, "freeze_speed": 0},
            "course_rate_window": 0.5,
            "course_tau": 0,
            "estimate_tau": 0.5,
            "accel_feedforward": False,
            "lead_time": 0.2,
            "yaw": "course",
            "min_spacing": 1.2,
            "position_filter": 0.6,
        },
        environment={
            "wind": {
                "speed": 3,
                "from": 270,
                "gusts": 0.6,
                "gust_length": 40,
                "gust_field": "per_vehicle",
            },
            "noise": {"position": 0.1, "velocity": 0.05, "correlation": 2},
            "latency": 0.05,
            "loss": 0.02,
            "seed": 7,
        },
        gcs={
            "links": ["udp:0.0.0.0:14550", "/dev/ttyUSB0"],
            "sysid": 250,
            "rate": 10,
            "telemetry_rate": 10,
            "stale_timeout": 1,
            "connect_timeout": 0,
            "prepare_timeout": 60,
            "setpoint_loss": "land",
        },
    )
    data["vehicles"][1].update(
        origin=[1, 2, 0], flavour="px4", frame="+", connection="udp:127.0.0.1:14560"
    )
    m = load_mission(write(tmp_path, data))
    assert m.description == "all keys"
    assert m.reference == Geodetic(47.397742, 8.545594, 488.0)
    assert (m.duration, m.end_action) == (30.0, "land")
    assert m.formation == Formation(
        forward=Gains(0.8, 0.05),
        lateral=Gains(1.2, 0.0),
        vertical_kp=0.7,
        max_speed=4.0,
        max_accel=2.5,
        approach_accel=1.5,
        response_time=0.4,
        max_climb=1.0,
        integrator_limit=0.0,
        integrator_zone=0.8,
        velocity_integrator=0.5,
        velocity_integrator_limit=2.0,
        velocity_lag=0.8,
        course_trust_speed=1.5,
        course_freeze_speed=0.0,
        course_rate_window=0.5,
        course_tau=0.0,
        estimate_tau=0.5,
        accel_feedforward=False,
        lead_time=0.2,
        yaw="course",
        min_spacing=1.2,
        position_filter=0.6,
    )
    assert m.environment == Environment(
        wind=Wind(
            speed=3.0,
            direction=math.radians(270),
            gusts=0.6,
            gust_length=40.0,
            gust_field="per_vehicle",
        ),
        noise=Noise(position=0.1, velocity=0.05, correlation=2.0),
        latency=0.05,
        loss=0.02,
        seed=7,
    )
    assert not m.environment.calm
    assert Environment(seed=3).calm
    assert m.gcs == Gcs(
        links=("udpin:0.0.0.0:14550", "/dev/ttyUSB0:57600"),  # canonical forms
        sysid=250,
        rate=10.0,
        telemetry_rate=10.0,
        stale_timeout=1.0,
        connect_timeout=0.0,
        prepare_timeout=60.0,
        setpoint_loss="land",
    )
    f1 = m.vehicles[1]
    assert (f1.origin, f1.flavour, f1.frame) == ((1.0, 2.0, 0.0), "px4", "+")
    assert f1.connection == "udpin:127.0.0.1:14560"


def test_partial_gains_keep_other_defaults(tmp_path: Path) -> None:
    m = load_mission(write(tmp_path, mutate(**{"formation.gains.forward": {"ki": 0.3}})))
    assert m.formation.forward == Gains(Formation().forward.kp, 0.3)
    assert m.formation.lateral == Formation().lateral


def test_empty_optional_sections(tmp_path: Path) -> None:
    text = yaml.safe_dump(base(), sort_keys=False) + "formation:\ngcs:\n"
    m = load_mission(write(tmp_path, text))
    assert m.formation == Formation() and m.gcs == Gcs()


def test_single_vehicle_mission_is_valid(tmp_path: Path) -> None:
    data = base()
    data["vehicles"] = data["vehicles"][:1]
    assert load_mission(write(tmp_path, data)).followers == ()


def test_yaml_merge_keys_allowed(tmp_path: Path) -> None:
    text = """\
name: merged
vehicles:
  - &common {name: lead, sysid: 1, role: leader, flavour: px4}
  - {<<: *common, name: f1, sysid: 2, role: follower, slot: [-2, 0, 0]}
leader: {segments: [{type: hold, duration: 1}]}
"""
    m = load_mission(write(tmp_path, text))
    assert m.vehicles[1].flavour == "px4" and m.vehicles[1].role == "follower"


def test_parse_mission_without_path() -> None:
    m = parse_mission(base(), None)
    assert m.path is None
    data = mutate(**{"vehicles.1.sysid": 0})
    with pytest.raises(MissionError) as info:
        parse_mission(data)
    assert str(info.value).startswith("<mission data>: vehicles[1].sysid: ")
    assert info.value.path is None


def test_mission_error_pickles() -> None:
    err = MissionError(Path("a.yaml"), "name", "required key missing", [("name", "x"), ("b", "y")])
    again = pickle.loads(pickle.dumps(err))
    assert (again.path, again.key, again.problem, again.problems) == (
        err.path, err.key, err.problem, err.problems,
    )  # fmt: skip
    assert str(again) == "a.yaml: name: x\na.yaml: b: y"


# --------------------------------------------------------------------------- file-level problems


def test_file_missing(tmp_path: Path) -> None:
    path = tmp_path / "nope.yaml"
    with pytest.raises(MissionError) as info:
        load_mission(path)
    assert str(info.value) == f"{path}: (file): file not found"
    assert (info.value.key, info.value.path) == (FILE_KEY, path)


def test_path_as_given_in_message(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    with pytest.raises(MissionError) as info:
        load_mission("./sub/../nope.yaml")
    assert str(info.value).startswith("./sub/../nope.yaml: (file): ")


def test_file_is_directory(tmp_path: Path) -> None:
    with pytest.raises(MissionError) as info:
        load_mission(tmp_path)
    check(info.value, tmp_path, FILE_KEY, "is a directory")


@pytest.mark.skipif(not hasattr(os, "geteuid") or os.geteuid() == 0, reason="root reads anything")
def test_file_unreadable(tmp_path: Path) -> None:
    path = write(tmp_path, base())
    path.chmod(0)
    with pytest.raises(MissionError) as info:
        load_mission(path)
    check(info.value, path, FILE_KEY, "permission denied")


def test_file_not_utf8(tmp_path: Path) -> None:
    path = tmp_path / "m.yaml"
    path.write_bytes(b"name: caf\xe9\n")
    with pytest.raises(MissionError) as info:
        load_mission(path)
    check(info.value, path, FILE_KEY, "not UTF-8")


def test_yaml_syntax_error_has_line(tmp_path: Path) -> None:
    text = "name: x\nvehicles:\n  - name: a\n    sysid: [1\n    role: leader\n"
    err, path = refused(tmp_path, text)
    problem = check(err, path, FILE_KEY, "YAML syntax error at line")
    assert re.search(r"line \d+, column \d+", problem)


def test_yaml_syntax_error_line_number_is_right(tmp_path: Path) -> None:
    text = "name: x\nvehicles: []\nformation:\n  max_speed: 1\n   yaw: hold\n"
    err, path = refused(tmp_path, text)
    check(err, path, FILE_KEY, "line 5")


def test_yaml_tab_indent(tmp_path: Path) -> None:
    err, path = refused(tmp_path, "name: x\nvehicles:\n\t- name: a\n")
    check(err, path, FILE_KEY, "YAML syntax error at line 3")


def test_duplicate_key(tmp_path: Path) -> None:
    text = "name: x\nvehicles: []\nname: y\n"
    problem = expect(tmp_path, text, FILE_KEY, "duplicate key 'name'", "line 3")
    assert "first given at line 1" in problem


def test_duplicate_key_nested(tmp_path: Path) -> None:
    text = "name: x\nvehicles:\n  - {name: a, sysid: 1, role: leader, sysid: 2}\n"
    expect(tmp_path, text, FILE_KEY, "duplicate key 'sysid'", "line 3")


def test_two_documents(tmp_path: Path) -> None:
    err, path = refused(tmp_path, "name: a\n---\nname: b\n")
    check(err, path, FILE_KEY, "YAML syntax error", "single document")


def test_empty_file(tmp_path: Path) -> None:
    expect(tmp_path, "# nothing\n", FILE_KEY, "empty")


@pytest.mark.parametrize(
    ("text", "got"),
    [("- a\n- b\n", "a list of 2"), ("just text\n", "the string 'just text'"), ("42\n", "42")],
)
def test_top_level_not_mapping(tmp_path: Path, text: str, got: str) -> None:
    expect(tmp_path, text, FILE_KEY, "top level must be a mapping", got)


def test_deeply_nested_yaml(tmp_path: Path) -> None:
    err, _ = refused(tmp_path, "name: " + "[" * 5000 + "]" * 5000 + "\n")
    assert err.key in (FILE_KEY, "name")


# ------------------------------------------------------------------- unknown and missing keys


@pytest.mark.parametrize(
    ("dotted", "key", "allowed"),
    [
        ("nmae", "nmae", "allowed keys: name, description, reference, duration"),
        ("vehicles.1.slto", "vehicles[1].slto", "allowed keys: name, sysid, role, slot, start"),
        ("formation.maxspeed", "formation.maxspeed", "allowed keys: gains, max_speed"),
        ("formation.gains.yaw", "formation.gains.yaw", "allowed keys: forward, lateral, vertical"),
        ("formation.gains.forward.kd", "formation.gains.forward.kd", "allowed keys: kp, ki"),
        ("formation.gains.vertical.ki", "formation.gains.vertical.ki", "allowed keys: kp"),
        ("formation.course.trust", "formation.course.trust", "trust_speed, freeze_speed"),
        ("leader.speed", "leader.speed", "allowed keys: mode, heading, segments"),
        ("leader.segments.0.rate", "leader.segments[0].rate", "for a constant segment"),
        ("gcs.port", "gcs.port", "allowed keys: links, sysid, rate, telemetry_rate"),
        ("environment.gusts", "environment.gusts", "allowed keys: wind, noise, latency"),
        ("environment.wind.dir", "environment.wind.dir", "allowed keys: speed, from, gusts"),
        ("environment.noise.gps", "environment.noise.gps", "position, velocity, correlation"),
    ],
)
def test_unknown_key(tmp_path: Path, dotted: str, key: str, allowed: str) -> None:
    name = dotted.rsplit(".", 1)[-1]
    expect(tmp_path, mutate(**{dotted: 1}), key, f"unknown key {name!r}", allowed)


def test_unknown_key_in_reference(tmp_path: Path) -> None:
    data = mutate(reference={"lat": 0, "lon": 0, "alt": 0, "height": 1})
    expect(tmp_path, data, "reference.height", "unknown key 'height'", "lat, lon, alt")


def test_unknown_key_suggests(tmp_path: Path) -> None:
    problem = expect(tmp_path, mutate(**{"vehicles.1.flavor": "px4"}), "vehicles[1].flavor")
    assert "did you mean 'flavour'?" in problem


def test_non_string_key(tmp_path: Path) -> None:
    text = yaml.safe_dump(base(), sort_keys=False) + "on: 1\n"  # YAML 1.1: on is a boolean
    expect(tmp_path, text, "True", "is not a string", "allowed keys")


@pytest.mark.parametrize(
    ("dotted", "key"),
    [
        ("name", "name"),
        ("vehicles", "vehicles"),
        ("vehicles.1.name", "vehicles[1].name"),
        ("vehicles.1.sysid", "vehicles[1].sysid"),
        ("vehicles.2.role", "vehicles[2].role"),
        ("leader.segments.0.duration", "leader.segments[0].duration"),
        ("leader.segments.0.type", "leader.segments[0].type"),
    ],
)
def test_missing_required_key(tmp_path: Path, dotted: str, key: str) -> None:
    err, path = refused(tmp_path, mutate(**{dotted: _DELETE}))
    check(err, path, key, "required key missing")


def test_missing_reference_part(tmp_path: Path) -> None:
    expect(
        tmp_path, mutate(reference={"lat": 1, "lon": 2}), "reference.alt", "required key missing"
    )


# --------------------------------------------------------------------------- wrong types


@pytest.mark.parametrize(
    ("dotted", "value", "key", "fragments"),
    [
        ("name", 12, "name", ("must be a string", "12")),
        ("name", "", "name", ("must not be empty",)),
        ("description", ["a"], "description", ("must be a string",)),
        ("vehicles.1.name", True, "vehicles[1].name", ("must be a string", "boolean")),
        ("vehicles.1.sysid", 2.0, "vehicles[1].sysid", ("must be an integer", "2.0")),
        ("vehicles.1.sysid", True, "vehicles[1].sysid", ("must be an integer", "boolean true")),
        ("vehicles.1.sysid", "2", "vehicles[1].sysid", ("must be an integer", "string '2'")),
        ("vehicles.1.sysid", None, "vehicles[1].sysid", ("must be an integer", "null")),
        ("vehicles.1.slot", [-1, -1], "vehicles[1].slot", ("[forward, right, down]", "list of 2")),
        ("vehicles.1.slot", "behind", "vehicles[1].slot", ("[forward, right, down]",)),
        ("vehicles.1.slot", [-1, "x", 0], "vehicles[1].slot[1]", ("must be a number",)),
        ("vehicles.1.slot", [-1, False, 0], "vehicles[1].slot[1]", ("must be a number", "boolean")),
        ("vehicles.1.start", [1, 2, 3, 4], "vehicles[1].start", ("[north, east, down]",)),
        ("vehicles.1.origin", {"n": 1}, "vehicles[1].origin", ("[north, east, down]", "mapping")),
        ("vehicles.1.connection", 14550, "vehicles[1].connection", ("connection string",)),
        ("formation.max_speed", True, "formation.max_speed", ("must be a number", "boolean")),
        ("formation.max_speed", "fast", "formation.max_speed", ("must be a number",)),
        ("formation.max_speed", "1e3", "formation.max_speed", ("write 1.0e3",)),
        ("formation.max_speed", "4", "formation.max_speed", ("remove the quotes",)),
        ("formation.max_speed", float("nan"), "formation.max_speed", ("finite", "nan")),
        ("formation.max_speed", float("inf"), "formation.max_speed", ("finite", "inf")),
        ("formation.max_accel", 10**400, "formation.max_accel", ("finite",)),
        ("formation.gains.forward.kp", [1], "formation.gains.forward.kp", ("must be a number",)),
        ("formation.accel_feedforward", "yes", "formation.accel_feedforward", ("true or false",)),
        ("formation.accel_feedforward", 1, "formation.accel_feedforward", ("true or false",)),
        ("formation", 5, "formation", ("must be a mapping",)),
        ("formation.gains", [1, 2], "formation.gains", ("must be a mapping",)),
        ("formation.course", "slow", "formation.course", ("must be a mapping",)),
        ("leader", "external", "leader", ("must be a mapping",)),
        ("leader.heading", "north", "leader.heading", ("must be a number",)),
        ("leader.segments", {"type": "hold"}, "leader.segments", ("must be a list",)),
        ("leader.segments.0", "hold 5", "leader.segments[0]", ("must be a mapping",)),
        ("leader.segments.0.label", 3, "leader.segments[0].label", ("must be a string",)),
        ("leader.segments.0.velocity", [1], "leader.segments[0].velocity", ("[forward, right]",)),
        ("gcs", ["udpin:0.0.0.0:14550"], "gcs", ("must be a mapping",)),
        ("gcs.links", "udpin:0.0.0.0:14550", "gcs.links", ("must be a list",)),
        ("gcs.links", [14550], "gcs.links[0]", ("must be a connection string",)),
        ("gcs.sysid", 255.0, "gcs.sysid", ("must be an integer",)),
        ("gcs.rate", None, "gcs.rate", ("must be a number", "null")),
        ("reference", [1, 2, 3], "reference", ("must be a mapping",)),
        ("reference", {"lat": "1", "lon": 2, "alt": 3}, "reference.lat", ("must be a number",)),
        ("duration", "60 s", "duration", ("must be a number",)),
    ],
)
def test_wrong_type(
    tmp_path: Path, dotted: str, value: object, key: str, fragments: tuple[str, ...]
) -> None:
    expect(tmp_path, mutate(**{dotted: value}), key, *fragments)


def test_vehicles_not_a_list(tmp_path: Path) -> None:
    expect(tmp_path, mutate(vehicles={"lead": 1}), "vehicles", "must be a list", "mapping")


def test_vehicles_empty(tmp_path: Path) -> None:
    expect(tmp_path, mutate(vehicles=[]), "vehicles", "at least one vehicle")


def test_vehicle_not_a_mapping(tmp_path: Path) -> None:
    expect(tmp_path, mutate(**{"vehicles.2": "f2"}), "vehicles[2]", "must be a mapping")


def test_yaml_booleans_are_not_numbers(tmp_path: Path) -> None:
    text = yaml.safe_dump(base(), sort_keys=False) + "formation:\n  max_speed: yes\n"
    expect(tmp_path, text, "formation.max_speed", "must be a number", "boolean true")


# --------------------------------------------------------------------------- out of range


@pytest.mark.parametrize(
    ("dotted", "value", "key", "bound"),
    [
        ("vehicles.1.sysid", 0, "vehicles[1].sysid", "1..254"),
        ("vehicles.1.sysid", 255, "vehicles[1].sysid", "1..254"),
        ("vehicles.1.sysid", -3, "vehicles[1].sysid", "1..254"),
        ("vehicles.1.sysid", 10**30, "vehicles[1].sysid", "1..254"),
        ("gcs.sysid", 0, "gcs.sysid", "1..255"),
        ("gcs.sysid", 256, "gcs.sysid", "1..255"),
        ("duration", 0, "duration", "> 0"),
        ("duration", -5, "duration", "> 0"),
        ("reference", {"lat": 91, "lon": 0, "alt": 0}, "reference.lat", ">= -90 and <= 90"),
        ("reference", {"lat": 0, "lon": -181, "alt": 0}, "reference.lon", ">= -180 and <= 180"),
        ("formation.gains.forward.kp", 0, "formation.gains.forward.kp", "> 0"),
        ("formation.gains.lateral.ki", -0.1, "formation.gains.lateral.ki", ">= 0"),
        ("formation.gains.vertical.kp", -1, "formation.gains.vertical.kp", "> 0"),
        ("formation.max_speed", 0, "formation.max_speed", "> 0 m/s"),
        ("formation.max_accel", -1, "formation.max_accel", "> 0"),
        ("formation.max_climb", 0, "formation.max_climb", "> 0"),
        ("formation.integrator_limit", -1, "formation.integrator_limit", ">= 0"),
        ("formation.course.trust_speed", 0, "formation.course.trust_speed", "> 0"),
        ("formation.course.freeze_speed", -0.1, "formation.course.freeze_speed", ">= 0"),
        ("formation.estimate_tau", 0, "formation.estimate_tau", "> 0"),
        ("formation.lead_time", -0.1, "formation.lead_time", ">= 0 and <= 1"),
        ("formation.lead_time", 1.5, "formation.lead_time", ">= 0 and <= 1"),
        ("formation.approach_accel", 0, "formation.approach_accel", "> 0"),
        ("formation.response_time", 3, "formation.response_time", ">= 0 and <= 2"),
        ("formation.integrator_zone", 0, "formation.integrator_zone", "> 0"),
        ("formation.velocity_integrator", 6, "formation.velocity_integrator", ">= 0 and <= 5"),
        ("formation.velocity_integrator_limit", -1, "formation.velocity_integrator_limit", ">= 0"),
        ("formation.velocity_lag", 0, "formation.velocity_lag", "> 0 and <= 3"),
        ("formation.course_rate_window", -1, "formation.course_rate_window", ">= 0 and <= 3"),
        ("formation.course_tau", 6, "formation.course_tau", ">= 0 and <= 5"),
        ("formation.min_spacing", 0, "formation.min_spacing", "> 0"),
        ("formation.position_filter", 3, "formation.position_filter", ">= 0 and <= 2"),
        ("environment.wind", {"speed": -1}, "environment.wind.speed", ">= 0 and <= 20"),
        ("environment.wind", {"from": 360}, "environment.wind.from", ">= 0 and < 360"),
        ("environment.wind", {"gusts": 11}, "environment.wind.gusts", ">= 0 and <= 10"),
        ("environment.wind", {"gust_length": 0}, "environment.wind.gust_length", "> 0"),
        ("environment.noise", {"position": -0.1}, "environment.noise.position", ">= 0"),
        ("environment.noise", {"velocity": 11}, "environment.noise.velocity", "<= 10"),
        ("environment.noise", {"correlation": -1}, "environment.noise.correlation", ">= 0"),
        ("environment.latency", 6, "environment.latency", ">= 0 and <= 5"),
        ("environment.loss", 1, "environment.loss", ">= 0 and < 1"),
        ("environment.seed", -1, "environment.seed", "0..4294967295"),
        ("gcs.rate", 0, "gcs.rate", "> 0 and <= 100"),
        ("gcs.rate", 101, "gcs.rate", "> 0 and <= 100"),
        ("gcs.telemetry_rate", 0, "gcs.telemetry_rate", "> 0 and <= 100"),
        ("gcs.telemetry_rate", 200, "gcs.telemetry_rate", "> 0 and <= 100"),
        ("gcs.stale_timeout", 0, "gcs.stale_timeout", "> 0"),
        ("gcs.connect_timeout", -1, "gcs.connect_timeout", ">= 0"),
        ("gcs.prepare_timeout", -5, "gcs.prepare_timeout", ">= 0"),
        ("leader.segments.0.duration", 0, "leader.segments[0].duration", "> 0"),
        ("leader.segments.0.duration", -2, "leader.segments[0].duration", "> 0"),
    ],
)
def test_out_of_range(tmp_path: Path, dotted: str, value: object, key: str, bound: str) -> None:
    expect(tmp_path, mutate(**{dotted: value}), key, "must be", bound)


def test_gcs_links_empty(tmp_path: Path) -> None:
    expect(tmp_path, mutate(**{"gcs.links": []}), "gcs.links", "at least one connection string")


def test_gcs_links_duplicate(tmp_path: Path) -> None:
    data = mutate(**{"gcs.links": ["udpin:0.0.0.0:14550", "udp:0.0.0.0:14550"]})
    expect(tmp_path, data, "gcs.links[1]", "duplicate link", "gcs.links[0]")


def test_stale_timeout_shorter_than_telemetry(tmp_path: Path) -> None:
    data = mutate(**{"gcs.telemetry_rate": 2, "gcs.stale_timeout": 0.5})
    expect(tmp_path, data, "gcs.stale_timeout", "two telemetry periods", "1 s", "2 Hz")
    data = mutate(**{"gcs.telemetry_rate": 1})  # default stale_timeout 0.5 s
    expect(tmp_path, data, "gcs.telemetry_rate", "stale_timeout 0.5 s")


# --------------------------------------------------------------------------- allowed values


@pytest.mark.parametrize(
    ("dotted", "value", "key", "allowed"),
    [
        ("end_action", "rtl", "end_action", "hold, land"),
        ("vehicles.1.role", "wingman", "vehicles[1].role", "leader, follower"),
        ("vehicles.1.flavour", "inav", "vehicles[1].flavour", "ardupilot, px4"),
        ("vehicles.1.frame", "X", "vehicles[1].frame", "x, +"),
        ("vehicles.1.frame", "h", "vehicles[1].frame", "x, +"),
        ("formation.yaw", "free", "formation.yaw", "hold, course"),
        ("leader.mode", "manual", "leader.mode", "scripted, external"),
        ("gcs.setpoint_loss", "rtl", "gcs.setpoint_loss", "hold, land"),
        (
            "environment.wind.gust_field",
            "shared",
            "environment.wind.gust_field",
            "frozen, per_vehicle",
        ),
    ],
)
def test_not_an_allowed_value(
    tmp_path: Path, dotted: str, value: str, key: str, allowed: str
) -> None:
    err, path = refused(tmp_path, mutate(**{dotted: value}))
    check(err, path, key, f"must be one of {allowed}", repr(value))


def test_plus_frame_accepted(tmp_path: Path) -> None:
    text = yaml.safe_dump(base(), sort_keys=False).replace(
        "role: follower", "role: follower\n  frame: +", 1
    )
    assert load_mission(write(tmp_path, text)).vehicles[1].frame == "+"


def test_turn_direction_not_allowed(tmp_path: Path) -> None:
    data = mutate(
        **{"leader.segments.1": {"type": "turn", "duration": 2, "radius": 5, "direction": "cw"}}
    )
    expect(tmp_path, data, "leader.segments[1].direction", "right, left", "'cw'")


# --------------------------------------------------------------------------- vehicles


def test_duplicate_sysid(tmp_path: Path) -> None:
    problem = expect(
        tmp_path, mutate(**{"vehicles.2.sysid": 2}), "vehicles[2].sysid", "duplicate sysid 2"
    )
    assert "'f2'" in problem and "'f1'" in problem and "vehicles[1]" in problem


def test_duplicate_name(tmp_path: Path) -> None:
    problem = expect(tmp_path, mutate(**{"vehicles.2.name": "f1"}), "vehicles[2].name", "duplicate")
    assert "'f1'" in problem and "vehicles[1]" in problem


def test_sysid_is_gcs_sysid(tmp_path: Path) -> None:
    problem = expect(tmp_path, mutate(**{"gcs.sysid": 3}), "vehicles[2].sysid", "gcs.sysid")
    assert "sysid 3 of 'f2'" in problem


def test_leader_missing(tmp_path: Path) -> None:
    data = mutate(**{"vehicles.0.role": "follower", "vehicles.0.slot": [2, 0, 0]})
    problem = expect(tmp_path, data, "vehicles", "leader missing")
    assert "role: leader" in problem


def test_leader_missing_not_claimed_when_a_role_is_wrong(tmp_path: Path) -> None:
    # The leader's own role is misspelt: say that, not also "leader missing".
    expect(tmp_path, mutate(**{"vehicles.0.role": "leeder"}), "vehicles[0].role", "must be one of")


def test_two_leaders(tmp_path: Path) -> None:
    data = mutate(**{"vehicles.2.role": "leader", "vehicles.2.slot": _DELETE})
    problem = expect(tmp_path, data, "vehicles[2].role", "more than one leader")
    assert "'f2'" in problem and "'lead'" in problem and "vehicles[0]" in problem


def test_slot_for_leader(tmp_path: Path) -> None:
    problem = expect(
        tmp_path,
        mutate(**{"vehicles.0.slot": [0, 0, 0]}),
        "vehicles[0].slot",
        "slot given for the leader",
    )
    assert "'lead'" in problem


def test_slot_missing_for_follower(tmp_path: Path) -> None:
    problem = expect(
        tmp_path,
        mutate(**{"vehicles.2.slot": _DELETE}),
        "vehicles[2].slot",
        "slot missing for the follower",
    )
    assert "'f2'" in problem and "[forward, right, down]" in problem


def test_slots_too_close(tmp_path: Path) -> None:
    data = mutate(**{"vehicles.2.slot": [-1, -0.5, 0]})
    problem = expect(tmp_path, data, "vehicles[2].slot", "0.5 m", "min_spacing 1 m")
    assert "'f2'" in problem and "'f1'" in problem and "vehicles[1]" in problem


def test_slots_too_close_in_3d(tmp_path: Path) -> None:
    # 0.6 m apart horizontally and 0.6 m vertically: 0.85 m, closer than 1 m.
    data = mutate(**{"vehicles.2.slot": [-1, -0.4, 0.6]})
    expect(tmp_path, data, "vehicles[2].slot", "0.849 m", "'f1'")
    # 1 m apart only in altitude: allowed.
    load_mission(write(tmp_path, mutate(**{"vehicles.2.slot": [-1, -1, -1]})))


def test_slot_too_close_to_leader(tmp_path: Path) -> None:
    problem = expect(
        tmp_path,
        mutate(**{"vehicles.1.slot": [-0.5, 0, 0.5]}),
        "vehicles[1].slot",
        "0.707 m from the leader 'lead'",
    )
    assert "'f1'" in problem and "min_spacing" in problem


def test_min_spacing_applies(tmp_path: Path) -> None:
    # The base slots are 2 m apart and 1.41 m from the leader.
    expect(
        tmp_path,
        mutate(**{"formation.min_spacing": 1.5}),
        "vehicles[1].slot",
        "1.41 m from the leader",
        only=False,
    )
    load_mission(write(tmp_path, mutate(**{"formation.min_spacing": 1.4})))


def test_starts_too_close(tmp_path: Path) -> None:
    data = mutate(**{"vehicles.2.start": [-2, -1.5, -3]})
    problem = expect(tmp_path, data, "vehicles[2].start", "0.5 m", "min_spacing 1 m")
    assert "'f2'" in problem and "'f1'" in problem and "vehicles[1]" in problem


def test_starts_above_each_other_too_close(tmp_path: Path) -> None:
    # Different altitudes, same ground point: they would take off from the same spot.
    data = mutate(**{"vehicles.2.start": [-2, -2, -6]})
    expect(tmp_path, data, "vehicles[2].start", "0 m (horizontally)", "'f1'")


@pytest.mark.parametrize("down", [0, 0.0, 2])
def test_start_at_or_below_ground(tmp_path: Path, down: float) -> None:
    problem = expect(
        tmp_path,
        mutate(**{"vehicles.1.start": [-2, -2, down]}),
        "vehicles[1].start",
        "at or below the ground",
        "down must be < 0",
    )
    assert "'f1'" in problem


def test_start_optional(tmp_path: Path) -> None:
    data = mutate(**{"vehicles.1.start": _DELETE, "vehicles.2.start": _DELETE})
    assert load_mission(write(tmp_path, data)).vehicles[1].start is None


@pytest.mark.parametrize(
    ("where", "key"),
    [("gcs.links", "gcs.links[0]"), ("vehicles.1.connection", "vehicles[1].connection")],
)
@pytest.mark.parametrize(
    ("text", "fragment"),
    [("udpout:127.0.0.1", "port missing"), ("tcp:127.0.0.1:0", "out of range"), ("bogus", "not a")],
)
def test_bad_connection_string(
    tmp_path: Path, where: str, key: str, text: str, fragment: str
) -> None:
    value: object = [text] if where == "gcs.links" else text
    problem = expect(
        tmp_path, mutate(**{where: value}), key, f"connection string {text!r}", fragment
    )
    assert "accepted forms" in problem


# --------------------------------------------------------------------------- formation


def test_freeze_not_below_trust(tmp_path: Path) -> None:
    data = mutate(**{"formation.course": {"trust_speed": 1.0, "freeze_speed": 1.0}})
    expect(tmp_path, data, "formation.course.freeze_speed", "must be below trust_speed")
    data = mutate(**{"formation.course": {"freeze_speed": 1.5}})  # default trust 1.0
    expect(tmp_path, data, "formation.course.freeze_speed", "(1.5 m/s)", "(1 m/s)")
    data = mutate(**{"formation.course": {"trust_speed": 0.4}})  # default freeze 0.5
    expect(tmp_path, data, "formation.course.trust_speed", "must be below trust_speed")


# --------------------------------------------------------------------------- leader and segments


def test_scripted_leader_without_segments(tmp_path: Path) -> None:
    expect(tmp_path, mutate(leader=_DELETE), "leader.segments", "scripted leader needs")
    expect(tmp_path, mutate(**{"leader.segments": []}), "leader.segments", "non-empty list")
    expect(
        tmp_path, mutate(leader={"mode": "scripted"}), "leader.segments", "scripted leader needs"
    )


def test_segments_with_external_leader(tmp_path: Path) -> None:
    data = mutate(duration=60, **{"leader.mode": "external"})
    expect(tmp_path, data, "leader.segments", "segments given with an external leader")


def test_external_leader(tmp_path: Path) -> None:
    m = load_mission(write(tmp_path, mutate(duration=60, leader={"mode": "external"})))
    assert (m.leader.mode, m.leader.segments, m.flight_duration) == ("external", (), 60.0)


def test_external_leader_needs_duration(tmp_path: Path) -> None:
    expect(
        tmp_path,
        mutate(leader={"mode": "external"}),
        "duration",
        "required key missing",
        "external",
    )


def test_unknown_segment_type(tmp_path: Path) -> None:
    data = mutate(**{"leader.segments.0.type": "loop"})
    problem = expect(tmp_path, data, "leader.segments[0].type", "unknown segment type 'loop'")
    assert "hold, constant, accelerate, turn" in problem
    expect(tmp_path, mutate(**{"leader.segments.0.type": 3}), "leader.segments[0].type", "unknown")


@pytest.mark.parametrize(
    ("segment", "fragment"),
    [
        ({"type": "turn", "duration": 5, "rate": 10, "radius": 5}, "not both"),
        ({"type": "turn", "duration": 5}, "needs rate or radius"),
        ({"type": "turn", "duration": 5, "direction": "left"}, "needs rate or radius"),
    ],
)
def test_turn_rate_or_radius(tmp_path: Path, segment: dict[str, Any], fragment: str) -> None:
    expect(tmp_path, mutate(**{"leader.segments.1": segment}), "leader.segments[1]", fragment)


def test_turn_rate_zero(tmp_path: Path) -> None:
    data = mutate(**{"leader.segments.1": {"type": "turn", "duration": 5, "rate": 0}})
    expect(tmp_path, data, "leader.segments[1].rate", "must not be 0")


def test_turn_rate_with_direction(tmp_path: Path) -> None:
    data = mutate(
        **{"leader.segments.1": {"type": "turn", "duration": 5, "rate": 5, "direction": "left"}}
    )
    expect(tmp_path, data, "leader.segments[1].direction", "only for a turn given by radius")


def test_turn_radius_range(tmp_path: Path) -> None:
    data = mutate(**{"leader.segments.1": {"type": "turn", "duration": 5, "radius": 0}})
    expect(tmp_path, data, "leader.segments[1].radius", "must be > 0")


def test_radius_turn_needs_moving_leader(tmp_path: Path) -> None:
    segments = [{"type": "hold", "duration": 1}, {"type": "turn", "duration": 5, "radius": 5}]
    data = mutate(**{"leader.segments": segments})
    expect(tmp_path, data, "leader.segments[1]", "needs a moving leader")


def test_rate_turn_of_stopped_leader_allowed(tmp_path: Path) -> None:
    segments = [
        {"type": "turn", "duration": 9, "rate": 10},
        {"type": "constant", "duration": 1, "velocity": [1, 0]},
    ]
    data = mutate(**{"leader.segments": segments})
    assert load_mission(write(tmp_path, data)).leader.segments[0].rate == pytest.approx(
        math.radians(10)
    )


def test_accelerate_needs_acceleration(tmp_path: Path) -> None:
    data = mutate(**{"leader.segments.1": {"type": "accelerate", "duration": 5}})
    expect(tmp_path, data, "leader.segments[1]", "non-zero forward or right")


def test_leader_faster_than_followers_can_fly(tmp_path: Path) -> None:
    data = mutate(**{"leader.segments.1": {"type": "accelerate", "duration": 10, "forward": 0.5}})
    problem = expect(tmp_path, data, "leader.segments[1]", "6 m/s", "formation.max_speed 5 m/s")
    assert "keep up" in problem
    data = mutate(**{"leader.segments.0.velocity": [3, 4.5]})
    expect(tmp_path, data, "leader.segments[0]", "5.40833 m/s")
    # Raising max_speed makes it flyable.
    load_mission(
        write(
            tmp_path, mutate(**{"leader.segments.0.velocity": [3, 4.5], "formation.max_speed": 6})
        )
    )


def test_profile_walk_follows_course(tmp_path: Path) -> None:
    # Lateral acceleration turns the course; a later forward deceleration along
    # the new course brings the leader to rest instead of leaving it moving sideways.
    segs = [
        {"type": "constant", "duration": 1, "velocity": [3, 0]},
        {"type": "accelerate", "duration": 10, "right": 0.4},  # -> (3, 4): 5 m/s
        {"type": "accelerate", "duration": 5, "forward": -1},  # -> 0 along the new course
        {"type": "turn", "duration": 1, "radius": 3},  # stopped: refused
    ]
    expect(tmp_path, mutate(**{"leader.segments": segs}), "leader.segments[3]", "moving leader")


# --------------------------------------------------------------------------- reporting


def test_all_problems_reported_in_file_order(tmp_path: Path) -> None:
    data = base()
    data["gcs"] = {"rate": 0}
    data["vehicles"][2]["sysid"] = 2
    data["vehicles"][1]["flavour"] = "inav"
    data["formation"] = {"yaw": "spin"}
    data["end_action"] = "rtl"
    err, path = refused(tmp_path, data)
    keys = [k for k, _ in err.problems]
    assert keys == [
        "vehicles[1].flavour",
        "vehicles[2].sysid",
        "gcs.rate",
        "formation.yaw",
        "end_action",
    ]
    lines = str(err).splitlines()
    assert len(lines) == 5
    assert all(line.startswith(f"{path}: ") for line in lines)
    assert (err.key, err.problem) == err.problems[0]


def test_no_cascade_from_a_bad_value(tmp_path: Path) -> None:
    # A malformed slot is reported once, not again as "missing" or as a collision.
    expect(tmp_path, mutate(**{"vehicles.1.slot": [0, "a", 0]}), "vehicles[1].slot[1]")
    # A bad min_spacing does not trigger spacing checks with a made-up value.
    expect(tmp_path, mutate(**{"formation.min_spacing": -1}), "formation.min_spacing")


# --------------------------------------------------------------------------- robustness

_scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(10**20), 10**20),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=12),
    st.sampled_from(["leader", "follower", "hold", "turn", "udpin:0.0.0.0:14550", "x", "+"]),
)
_keys = st.sampled_from(
    ["name", "sysid", "role", "slot", "start", "vehicles", "formation", "leader", "gcs",
     "segments", "type", "duration", "rate", "radius", "links", "gains", "forward", "kp", "bogus"]
)  # fmt: skip
_data = st.recursive(
    _scalars,
    lambda children: st.one_of(
        st.lists(children, max_size=4), st.dictionaries(_keys, children, max_size=5)
    ),
    max_leaves=25,
)


@settings(max_examples=300, deadline=None)
@given(_data)
def test_random_data_only_raises_mission_error(data: object) -> None:
    try:
        parse_mission(data, Path("random.yaml"))
    except MissionError as err:
        assert err.problems
        assert all(line.startswith("random.yaml: ") for line in str(err).splitlines())


@settings(max_examples=200, deadline=None)
@given(st.dictionaries(st.sampled_from(["0", "1", "2"]), _data, max_size=3), st.data())
def test_random_vehicle_mutations_only_raise_mission_error(
    changes: dict[str, object], draw: st.DataObject
) -> None:
    data = base()
    for index, value in changes.items():
        vehicle = data["vehicles"][int(index)]
        vehicle[draw.draw(_keys)] = value
    with contextlib.suppress(MissionError):
        parse_mission(copy.deepcopy(data), None)


@settings(
    max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(st.text(max_size=80))
def test_random_text_only_raises_mission_error(tmp_path: Path, text: str) -> None:
    path = tmp_path / "r.yaml"
    path.write_text(text, encoding="utf-8", errors="surrogatepass")
    with contextlib.suppress(MissionError):
        load_mission(path)


def test_a_slot_the_follower_cannot_keep_up_with_is_refused_by_name_time_and_figure(
    tmp_path: Path,
) -> None:
    """The issue's case: a 4.5 m/s leader turning 90 degrees at R = 8 m. The leader is
    within max_speed 5 m/s, but the outer slot (2 m behind, 2 m left) must fly
    4.5 x |(1 + 2/8, 2/8)| = 5.74 m/s."""
    turn = {"type": "turn", "duration": 2.79, "radius": 8, "direction": "right"}
    data = mutate(
        **{
            "vehicles.1.slot": [-2, -2, 0],
            "vehicles.1.start": [-3, -3, -3],
            "leader.segments": [
                {"type": "constant", "duration": 5, "velocity": [4.5, 0]},
                turn,
            ],
        }
    )
    problem = expect(tmp_path, data, "leader.segments[1]", "follower 'f1'", "vehicles[1]")
    assert "to fly at 5.74 m/s at t = 5.00 s" in problem
    assert "formation.max_speed 5 m/s" in problem
    # the same turn at 3.5 m/s asks 4.46 m/s of it: accepted
    data["leader"]["segments"][0]["velocity"] = [3.5, 0]
    load_mission(write(tmp_path, data))


def test_an_acceleration_beyond_max_accel_is_refused_but_a_turn_entered_at_once_is_not(
    tmp_path: Path,
) -> None:
    data = mutate(
        **{
            "formation.max_accel": 1.0,
            "leader.segments": [
                {"type": "constant", "duration": 2, "velocity": [1, 0]},
                {"type": "accelerate", "duration": 1, "forward": 1.2},
            ],
        }
    )
    problem = expect(
        tmp_path, data, "leader.segments[1]", "follower 'f1'", "to accelerate at 1.20 m/s²",
        only=False,
    )  # fmt: skip
    assert "formation.max_accel 1 m/s²" in problem
    # a turn with ramp 0 steps the course rate: the law ramps that step, it is accepted
    data["leader"]["segments"][1] = {"type": "turn", "duration": 5, "rate": 20, "ramp": 0}
    load_mission(write(tmp_path, data))
