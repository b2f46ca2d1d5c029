"""Bringing up large fleets: commands paced (a window over the fleet, retries backing off,
the urgent first), one HEARTBEAT per link, the status counted per state, a takeoff whose
ACK was lost, and a 50-vehicle block flown whole in process."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import yaml

from flights.run import fly_offline
from gcs import autopilots as ap
from gcs.commands import COMMAND_WINDOW, Commands
from gcs.manager import BROADCAST, STATUS_ROWS, Manager
from mission.loader import load_mission
from mission.wire import decode_plain, mavlink

ROOT = Path(__file__).resolve().parent.parent
PAPER = load_mission(ROOT / "mission" / "paper_table3.yaml")


def _ack(command: int, result: int = mavlink.MAV_RESULT_ACCEPTED):
    return mavlink.MAVLink_command_ack_message(command, result, 0, 0, 255, 190)


def _block(tmp_path: Path, n: int) -> Path:
    """A leader and ``n - 1`` followers in rows of 10, 2 m apart, on a 20 s straight leg."""
    vehicles = [{"name": "leader", "sysid": 1, "role": "leader", "start": [0, 0, -4]}]
    for i in range(n - 1):
        row, col = divmod(i, 10)
        slot = [-2.0 * (row + 1), 2.0 * (col - 4.5), 0.0]
        vehicles.append({"name": f"f{i + 2}", "sysid": i + 2, "role": "follower",
                         "slot": slot, "start": [slot[0], slot[1], -4.0]})  # fmt: skip
    mission = {
        "name": f"block_{n}",
        "vehicles": vehicles,
        "formation": {"reassign": False},
        "leader": {"mode": "scripted", "segments": [
            {"type": "accelerate", "duration": 3, "forward": 0.5},
            {"type": "constant", "duration": 15},
            {"type": "accelerate", "duration": 3, "forward": -0.5},
        ]},
    }  # fmt: skip
    path = tmp_path / f"block_{n}.yaml"
    path.write_text(yaml.safe_dump(mission, sort_keys=False))
    return path


def test_no_more_than_the_window_waits_for_acks_at_once():
    c = Commands()
    for sysid in range(1, 101):
        c.submit(sysid, ap.arm(sysid), "arm")
    first = c.tick(0.0)
    assert len(first) == COMMAND_WINDOW and c.in_flight == COMMAND_WINDOW
    assert c.tick(0.1) == []  # nothing answered: nothing more goes out
    for sysid, _ in first[:10]:
        c.on_ack(sysid, _ack(mavlink.MAV_CMD_COMPONENT_ARM_DISARM), 0.2)
    assert len(c.tick(0.3)) == 10  # a place for each answered one
    c.submit(200, ap.ARDUCOPTER.set_mode(200, 5), "mode LOITER")
    assert [s for s, _ in c.tick(0.4)] == [200]  # a mode change (a hold) never waits


def test_retries_back_off_and_are_given_up():
    c = Commands()
    c.submit(7, ap.arm(7), "arm")
    sent = [t / 10 for t in range(0, 300) if c.tick(t / 10)]
    assert sent == pytest.approx([0.0, 1.0, 3.0, 7.0, 11.0])  # waits 1, 2, 4, 4 s
    assert c.result(7, "arm") == -1  # given up, the step asks again later
    assert not c.busy(7)


def test_an_armed_vehicles_takeoff_goes_before_the_others_stream_requests():
    c = Commands(window=2)
    for sysid in range(1, 5):
        c.submit(sysid, ap.message_interval(sysid, 32, 20.0), "stream LOCAL_POSITION_NED")
    c.submit(9, ap.arm(9), "arm")
    c.submit(8, ap.ARDUCOPTER.takeoff(8, 3.0, None), "takeoff")
    out = c.tick(0.0)
    assert [sysid for sysid, _ in out] == [8, 9]


def test_one_heartbeat_a_second_for_the_whole_fleet():
    m = Manager(PAPER)
    for v in PAPER.vehicles:
        hb = mavlink.MAVLink_heartbeat_message(2, 3, 0, 0, 3, 3)
        hb._header = mavlink.MAVLink_header(0, srcSystem=v.sysid, srcComponent=1)
        m.on_message(hb, 0.0)
    beats = [(s, msg) for s, msg in m.tick(0.0) if msg.get_type() == "HEARTBEAT"]
    assert [s for s, _ in beats] == [BROADCAST]
    assert not [msg for _, msg in m.tick(0.5) if msg.get_type() == "HEARTBEAT"]
    assert [s for s, msg in m.tick(1.0) if msg.get_type() == "HEARTBEAT"] == [BROADCAST]


def test_a_large_fleets_status_counts_vehicles_per_state(tmp_path):
    mission = load_mission(_block(tmp_path, STATUS_ROWS + 8))
    m = Manager(mission)
    lines = m.status(0.0)
    assert len(lines) == 5  # not one per vehicle
    assert lines[1] == f"  steps: wait {STATUS_ROWS + 8}"
    assert "heard 0/20" in lines[3]
    assert len(Manager(PAPER).status(0.0)) == 1 + len(PAPER.vehicles)  # a line each


def test_a_takeoff_whose_ack_is_lost_is_seen_climbing_and_flown_on(caplog):
    dropped = []

    def keep(t, sysid, frame):
        msg = decode_plain(frame)
        takeoff_ack = (
            msg is not None
            and msg.get_type() == "COMMAND_ACK"
            and msg.command == mavlink.MAV_CMD_NAV_TAKEOFF
        )
        if sysid == 3 and takeoff_ack and not dropped:
            dropped.append(t)
            return False
        return True

    short = replace(PAPER, leader=replace(PAPER.leader, segments=PAPER.leader.segments[:1]))
    caplog.set_level("INFO")
    result = fly_offline(short, flavour="ardupilot", keep=keep)
    assert dropped
    assert result.summary["phase"] == "done", result.summary["end_reason"]
    assert "follower2 (3) is climbing: its takeoff was taken" in caplog.text


def test_a_block_of_fifty_is_brought_up_and_flown_whole(tmp_path):
    mission = load_mission(_block(tmp_path, 50))
    result = fly_offline(mission, flavour="ardupilot")
    s = result.summary
    assert s["phase"] == "done" and not s["lost"], s["end_reason"]
    f = s["formation"]
    assert f["time_to_form"] is not None and f["max_error_kept"] < 0.3
    assert f["min_separation"]["distance"] > 1.5
    assert s["bring_up"] < 40.0
    assert np.isfinite(s["bring_up"])
