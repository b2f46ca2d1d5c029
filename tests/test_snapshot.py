"""The web view's data (gcs/snapshot.py) through a whole offline flight of the paper
mission: valid JSON at every instant (no NaN: a browser's JSON.parse refuses it), each
vehicle where the simulator has it, slots where the law puts them, the planned path, the
past a page opened late gets, and what a hold shows."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from flights.run import fly_offline
from gcs.snapshot import Snapshots
from mission.loader import load_mission

ROOT = Path(__file__).resolve().parent.parent
PAPER = load_mission(ROOT / "mission" / "paper_table3.yaml")


def test_every_state_of_a_flight_is_json_and_shows_the_fleet_as_it_flies():
    seen: dict[str, dict] = {}
    snaps: list[Snapshots] = []

    def on_frame(sim, station):
        m = station.manager
        if not snaps:
            snaps.append(Snapshots(m))
        if round(sim.t * 100) % 25:  # every 0.25 s
            return
        state = snaps[0].state(sim.t, {"in-process": {"packets": 1}})
        json.dumps(state, allow_nan=False)
        t = None if m.formation_start is None else sim.t - m.formation_start
        key = "before" if t is None else "formed" if 10.0 <= t < 10.3 else None
        if t is not None and 20.0 <= t < 20.3 and m.paused_since is None:
            station.operate("hold", None, sim.t, "test")
        if t is not None and 24.0 <= t < 24.3:
            key = "holding"
        if key and key not in seen:
            seen[key] = {"state": state, "truth": sim.vehicles.pos.copy(),
                         "hello": snaps[0].hello(sim.t)}  # fmt: skip

    fly_offline(PAPER, on_frame=on_frame, limit=80.0)
    before = seen["before"]["state"]
    assert before["progress"] is None and len(before["vehicles"]) == 5
    formed = seen["formed"]["state"]
    assert formed["phase"] == "formation" and formed["progress"]["label"] == "uniform"
    assert [v["state"] for v in formed["vehicles"]] == ["leading"] + ["in formation"] * 4
    truth = seen["formed"]["truth"]
    leader_ne = truth[0, :2]
    for k, v in enumerate(formed["vehicles"]):
        # the common frame is the leader's origin: relative positions are the truth's
        rel = np.array(v["pos"][:2]) - formed["vehicles"][0]["pos"][:2]
        assert np.allclose(rel, truth[k, :2] - leader_ne, atol=0.15), (v["name"], rel)
        if k:
            assert v["error"] < 0.3 and np.hypot(*np.subtract(v["slot"][:2], v["pos"][:2])) < 0.3
    hello = seen["formed"]["hello"]
    planned = np.array(hello["path"][20])  # 10 s into the formation, every 0.5 s
    assert len(hello["path"]) > 100
    # the leader flies the script's velocity from a hover: it trails the path by the lag of
    # its start (1.15 m on the paper's 1.5 m/s step), and is never thrown back onto it
    assert np.hypot(*(planned - formed["vehicles"][0]["pos"][:2])) < 1.5
    assert all(len(track) >= 20 for track in hello["tracks"].values())
    assert all(len(row) == 5 for row in hello["errors"])
    json.dumps(hello, allow_nan=False)
    holding = seen["holding"]["state"]
    assert (
        holding["paused"]
        and [v["state"] for v in holding["vehicles"]] == ["holding (operator)"] * 5
    )
    assert all(v["slot"] is None and v["error"] is None for v in holding["vehicles"])
