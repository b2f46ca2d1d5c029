"""Recorded leaders replayed over UDP to a live GCS whose followers are simulated.

Three processes on loopback UDP at one speedup: ``python -m gcs.replay --to``
plays the recorded leader (sysid 1), ``python -m vehicle_sim --sysids`` flies
the followers, ``python -m gcs`` flies the formation on the replayed leader
(``leader: {mode: external}``). Times are flight seconds.
"""

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from conftest import SHARED_TLOGS, needs_tlogs
from pace import live, stretch

from flights.fleets import die_with_parent, free_udp_port
from flights.run import fly_offline
from gcs.replay import read_tlog
from mission import geo
from mission.loader import load_mission
from mission.model import Segment
from mission.wire import FrameDecoder

ROOT = Path(__file__).resolve().parent.parent
PAPER = ROOT / "mission" / "paper_table3.yaml"
REAL = (SHARED_TLOGS or Path("/nonexistent")) / "arducopter-real-flight_dronekit.tlog"
SPEEDUP = live(10)


def start(*args, log=None, stdout=subprocess.DEVNULL):
    return subprocess.Popen(
        [sys.executable, *args], cwd=ROOT, preexec_fn=die_with_parent, text=True,
        stdout=stdout, stderr=open(log, "w") if log else subprocess.DEVNULL,
    )  # fmt: skip


def fly_on_replayed_leader(
    tmp_path, mission_text, tlog, replay_args=(), sim_args=(), speedup=SPEEDUP
):
    """Run GCS, simulated followers and the replayed leader, all at ``speedup``; returns
    the GCS summary and tlog."""
    port = free_udp_port()
    mission = tmp_path / "mission.yaml"
    mission.write_text(mission_text.replace("PORT", str(port)))
    k = f"{speedup:g}"
    gcs = start("-m", "gcs", str(mission), "--speedup", k, "--quiet", "--summary",
                str(tmp_path / "summary.json"), "--tlog", str(tmp_path / "gcs.tlog"),
                log=tmp_path / "gcs.log")  # fmt: skip
    followers = start("-m", "vehicle_sim", "--mission", str(mission), "--sysids", "2,3,4,5",
                      "--speedup", k, *sim_args, stdout=subprocess.PIPE)  # fmt: skip
    # sped up, a second of start-up is many s of flight: play the leader once they fly
    for line in followers.stdout:
        if line.startswith("vehicle_sim: sysid 5 "):
            break
    leader = start("-m", "gcs.replay", str(tlog), "--to", f"udpout:127.0.0.1:{port}",
                   "--speed", k, "--sysids", "1", *replay_args)  # fmt: skip
    try:
        assert gcs.wait(stretch(180)) == 0, (tmp_path / "gcs.log").read_text()[-3000:]
    finally:
        for proc in (gcs, followers, leader):
            if proc.poll() is None:
                proc.terminate()
                proc.wait(stretch(10))
    return json.loads((tmp_path / "summary.json").read_text()), tmp_path / "gcs.tlog"


def external(text: str, extra: str) -> str:
    """paper_table3.yaml's vehicles with an external leader and the given tail."""
    return text.split("leader:\n  mode: scripted")[0] + extra


@pytest.mark.slow  # its twin, a real flight's replayed leader below, runs by default
def test_followers_form_on_a_replayed_leader_as_in_a_live_flight(tmp_path):
    # a leader-only flight of the paper's profile, recorded by our GCS; it hovers 10 s
    # first, so the followers' start-up (a little later than its own) does not matter,
    # then accelerates into the profile's 1.5 m/s
    paper = load_mission(PAPER)
    start = (Segment("hold", 10.0, label="hold"), Segment("accelerate", 3.0, accel=(0.5, 0.0)))
    leader = replace(paper.leader, segments=(*start, *paper.leader.segments))
    solo = replace(paper, vehicles=(paper.leader_vehicle,), leader=leader)
    fly_offline(solo, tlog=tmp_path / "leader.tlog")
    text = external(
        PAPER.read_text(),
        "leader:\n  mode: external\nduration: 50\ngcs:\n  links: [udpin:127.0.0.1:PORT]\n",
    )
    # at 5x, not 10x: the mission's stale_timeout (0.5 s of flight) is then 0.1 wall s, and
    # a replay stalled longer by a busy machine is a stale leader, so a hold, so 1 m lost
    summary, _ = fly_on_replayed_leader(tmp_path, text, tmp_path / "leader.tlog", speedup=live(5))
    assert summary["phase"] == "done"
    f = summary["formation"]
    # the live flight's figures (tests/test_flight_udp.py)
    assert f["time_to_form"] <= 7.0
    assert f["max_error_kept"] <= 0.3
    assert f["phases"][0]["rms"] <= 0.1
    assert f["min_separation"]["distance"] >= 0.5
    assert summary["vehicles"]["leader"]["flavour"] == "ardupilot"  # the replayed one


def real_flight_origin() -> geo.Geodetic:
    """The recorded vehicle's EKF origin: its first GLOBAL_POSITION_INT minus its local position."""
    decoder = FrameDecoder()
    gp = lp = None
    for rec in read_tlog(REAL):
        for msg, _ in decoder.feed(rec.frame):
            if msg.get_srcSystem() != 1:
                continue
            if msg.get_type() == "GLOBAL_POSITION_INT":
                gp = msg
            elif msg.get_type() == "LOCAL_POSITION_NED" and gp is not None:
                lp = msg
                break
        if lp is not None:
            break
    point = geo.Geodetic.from_mavlink(gp.lat, gp.lon, gp.alt)
    lat, lon, alt = geo.geodetic_of(point, -np.array([lp.x, lp.y, lp.z]))
    return geo.Geodetic(float(lat), float(lon), float(alt))


@needs_tlogs
def test_a_real_arducopter_flight_as_the_leader_of_simulated_followers(tmp_path):
    """A hand-flown real quad (up to 8 m/s, LOCAL_POSITION_NED at ~3 Hz, MAVLink 1, bad CRCs,
    no GPS_GLOBAL_ORIGIN: its origin comes from the mission) leads four followers placed
    around its home. They follow its track, form whenever it flies steadily, and no
    follower setpoint ever exceeds the mission's speed limit."""
    o = real_flight_origin()
    text = f"""name: real_leader
reference: {{lat: {o.lat:.9f}, lon: {o.lon:.9f}, alt: {o.alt:.3f}}}
vehicles:
  - {{name: leader,    sysid: 1, role: leader, origin: [0, 0, 0]}}
  - {{name: follower1, sysid: 2, role: follower, slot: [-2, -2, 0], start: [-3, -3, -3]}}
  - {{name: follower2, sysid: 3, role: follower, slot: [-4, -4, 0], start: [-3, 3, -3]}}
  - {{name: follower3, sysid: 4, role: follower, slot: [-2, 2, 0],  start: [-6, -6, -3]}}
  - {{name: follower4, sysid: 5, role: follower, slot: [-4, 4, 0],  start: [-6, 6, -3]}}
formation: {{max_speed: 10, max_accel: 5, max_climb: 3, min_spacing: 2}}
leader: {{mode: external}}
duration: 100
gcs: {{links: [udpin:127.0.0.1:PORT], stale_timeout: 1.5, telemetry_rate: 5}}
"""
    summary, tlog = fly_on_replayed_leader(
        tmp_path, text, REAL, replay_args=("--from", "590", "--until", "720"),
        sim_args=("--flavour", "px4"),  # agile followers: the leader is hand-flown
    )  # fmt: skip
    assert summary["phase"] == "done"
    f = summary["formation"]
    assert f["samples"] > 200  # the law ran on the real leader's telemetry all along
    assert f["time_to_form"] is not None  # formed once the leader flew steadily
    errors = [p["rms_all"] for p in f["phases"]]
    assert max(errors) < 15.0  # on its track, a few metres behind an 8 m/s hand-flown leader
    decoder = FrameDecoder()
    speeds = []
    for rec in read_tlog(tlog):
        for msg, _ in decoder.feed(rec.frame):
            if msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED" and msg.target_system != 1:
                speeds.append((np.hypot(msg.vx, msg.vy), abs(msg.vz)))
    speeds = np.array(speeds)
    assert len(speeds) > 1000
    assert speeds[:, 0].max() <= 10.0 * (1 + 1e-6)  # float32 on the wire
    assert speeds[:, 1].max() <= 3.0 * (1 + 1e-6)
    link = next(iter(summary["links"].values()))
    assert link["mavlink1"] > 1000  # a MAVLink 1 vehicle (its log's bad CRCs are its GCS's)
