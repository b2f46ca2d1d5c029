"""The operator's controls (Manager.operate, GroundStation.operate): hold all and
resume, one follower held, one vehicle landed, land all, abort to hold. Offline, on the
paper's vehicles; what each vehicle did comes from the simulator's own state, and the
record of each control from the tlog."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from flights.run import fly_offline
from gcs.__main__ import exit_status
from gcs.manager import OperatorError
from gcs.replay import read_tlog
from mission.loader import load_mission
from mission.model import Segment
from mission.wire import FrameDecoder

ROOT = Path(__file__).resolve().parent.parent
PAPER = load_mission(ROOT / "mission" / "paper_table3.yaml")
GUIDED = {"ardupilot": 4, "px4": 6 << 16}
HOLD = {"ardupilot": 5, "px4": (4 << 16) | (3 << 24)}
LAND = {"ardupilot": 9, "px4": (4 << 16) | (6 << 24)}


def straight(seconds: float = 30.0):
    leader = replace(
        PAPER.leader,
        segments=(Segment("constant", seconds, velocity=(1.5, 0.0), label="uniform"),),
    )
    return replace(PAPER, leader=leader)


class Script:
    """An on_frame hook: the operator's ``(t_rel, action, sysid)`` controls, each at the
    first frame that far into the formation (its time kept in ``at``, its answer in
    ``answers``), and every frame's vehicle state."""

    def __init__(self, *controls: tuple[float, str, int | None]) -> None:
        self.controls = list(controls)
        self.at: dict[str, float] = {}
        self.answers: dict[str, str] = {}
        self.rows: list[dict] = []
        self.start: float | None = None

    def __call__(self, sim, station) -> None:
        m = station.manager
        if m.formation_start is None:
            return
        if self.start is None:
            self.start = m.formation_start
        t = sim.t - self.start  # time into the formation, holds included
        self.rows.append({"t": t, "vel": sim.vehicles.vel.copy(), "pos": sim.vehicles.pos.copy(),
                          "modes": [a.mode for a in sim.autopilots],
                          "armed": [a.armed for a in sim.autopilots],
                          "errors": m.last_errors.copy()})  # fmt: skip
        while self.controls and t >= self.controls[0][0]:
            _, action, sysid = self.controls.pop(0)
            key = action if sysid is None else f"{action} {sysid}"
            self.at[key] = t
            self.answers[key] = station.operate(action, sysid, sim.t, "test")  # GCS time

    def between(self, a: float, b: float) -> list[dict]:
        return [r for r in self.rows if a <= r["t"] < b]


def texts(tlog: Path) -> list[str]:
    decoder = FrameDecoder()
    return [
        msg.text
        for rec in read_tlog(tlog)
        for msg, _ in decoder.feed(rec.frame)
        if msg.get_type() == "STATUSTEXT" and msg.get_srcSystem() == 255
    ]


@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
def test_hold_all_stops_every_vehicle_and_resume_flies_the_script_on(flavour, tmp_path):
    script = Script((8.0, "hold", None), (16.0, "resume", None))
    result = fly_offline(straight(24.0), flavour=flavour, on_frame=script, tlog=tmp_path / "t.tlog")
    assert script.answers["hold"].startswith("every vehicle holds")
    assert script.answers["resume"] == "resumed: the formation, after 8.0 s"
    for row in script.between(12.0, 16.0):  # stopped, still in their guided mode
        assert np.all(np.hypot(row["vel"][:, 0], row["vel"][:, 1]) < 0.25), row["vel"]
        assert row["modes"] == [GUIDED[flavour]] * 5
    held = script.between(12.0, 16.0)
    drift = np.linalg.norm(held[-1]["pos"][:, :2] - held[0]["pos"][:, :2], axis=1)
    assert np.all(drift < 0.3), drift
    # flying again (the leader steps back to its script's 1.5 m/s from a hover, as at the
    # start), formed within 6 s, and the whole script flown: 24 s + the 8 s hold
    for row in script.between(21.0, 24.0):
        assert abs(row["vel"][0, 0] - 1.5) < 0.1, row["vel"][0]
    assert all(np.nanmax(r["errors"]) < 0.3 for r in script.between(22.0, 31.5))
    assert script.rows[-1]["t"] >= 32.0
    s = result.summary
    assert s["phase"] == "done" and s["end_reason"] == "flight complete" and s["lost"] == []
    assert texts(tmp_path / "t.tlog") == ["operator: hold all", "operator: resume"]


def test_a_held_follower_stops_the_others_fly_on_and_it_rejoins_on_resume():
    script = Script((8.0, "hold", 3), (14.0, "resume", None))
    result = fly_offline(straight(24.0), on_frame=script)
    assert script.answers["hold 3"] == "follower2 (3) holds, out of the formation until resume"
    for row in script.between(11.0, 14.0):
        speed = np.hypot(row["vel"][:, 0], row["vel"][:, 1])
        assert speed[2] < 0.2 and np.all(speed[[0, 1, 3, 4]] > 1.3), speed
    assert script.answers["resume"] == "resumed: follower2"
    assert all(np.nanmax(r["errors"]) < 0.3 for r in script.between(21.0, 24.0))
    assert result.summary["lost"] == []


def test_a_landed_vehicle_lands_and_is_not_lost_and_the_others_fly_on():
    script = Script((8.0, "land", 4))
    result = fly_offline(straight(20.0), on_frame=script, after=5.0)
    assert script.answers["land 4"] == "follower3 (4) lands and leaves the formation"
    last = script.rows[-1]
    assert last["modes"][3] == LAND["ardupilot"] and not last["armed"][3]
    assert last["pos"][3, 2] > -0.2  # on the ground
    assert all(last["armed"][i] for i in (0, 1, 2, 4))
    s = result.summary
    assert s["lost"] == [] and exit_status(s) == (0, "ok")
    assert s["formation"]["followers"]["follower1"]["peak"] < 0.3


@pytest.mark.parametrize(
    ("action", "mode", "armed"), [("land", LAND, False), ("abort", HOLD, True)]
)
def test_land_all_and_abort_end_the_flight_in_the_land_or_hold_mode(action, mode, armed):
    script = Script((8.0, action, None))
    result = fly_offline(straight(30.0), on_frame=script, after=2.0)
    last = script.rows[-1]
    assert last["modes"] == [mode["ardupilot"]] * 5
    assert last["armed"] == [armed] * 5
    assert last["t"] < 30.0  # ended early
    s = result.summary
    assert s["phase"] == "done"
    assert s["end_reason"] == (
        "operator: land all" if action == "land" else "operator: abort to hold"
    )


def test_controls_that_cannot_be_taken_are_refused_saying_why():
    refused: list[str] = []

    def on_frame(sim, station):
        m = station.manager
        if m.formation_start is None and not refused and m.phase.value == "prepare":
            for action, sysid in (
                ("hold", None), ("land", 2), ("resume", 3), ("fly", None), ("hold", 9)
            ):  # fmt: skip
                try:
                    station.operate(action, sysid, sim.t, "test")
                except OperatorError as err:
                    refused.append(str(err))
        if m.formation_start is not None and len(refused) == 5:
            refused.append(station.operate("resume", None, sim.t, "test"))

    fly_offline(straight(4.0), on_frame=on_frame)
    assert refused == [
        "hold: the formation is not flying (prepare)",
        "land: the formation is not flying (prepare)",  # the bring-up would undo it
        "resume is for the whole fleet, not one vehicle",
        "unknown action 'fly'; one of hold, land, resume, abort",
        "hold: sysid 9 is not a mission vehicle",
        "nothing to resume",
    ]
