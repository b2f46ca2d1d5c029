"""Fault injection over loopback UDP: the paper's five vehicles (``vehicle_sim``) and the
GCS (``python -m gcs``) as separate processes, an impairing relay between them
(tests/impairment.py). Each case's figures come from the GCS's tlog, recomputed by
flights/tlog_figures.py (not the GCS's own).

Other faults have their own tests: garbage and forged frames (test_vehicle_udp,
test_link), signed forgeries and replays (test_signing_udp), the GCS killed and
restarted (test_manager, test_real_stacks), a follower's reboot (test_manager).
"""

from __future__ import annotations

import json
import math
import threading
import time
from dataclasses import replace
from pathlib import Path

from conftest import GcsProcess, setpoints, start_sim
from impairment import Impairment, Relay
from pace import live, stretch

from flights.tlog_figures import figures
from mission.loader import load_mission

ROOT = Path(__file__).resolve().parent.parent
PAPER = ROOT / "mission" / "paper_table3.yaml"
SPEEDUP = live(5.0)
DURATION = 30.0  # flight s of the formation phase
STRAIGHT = ("uniform", "accelerate forward")


def fly_through(relay_args: dict, tmp_path: Path, during=None) -> tuple[dict, dict, str, dict]:
    """The paper mission's first DURATION s through a relay; ``during(relay, t0)`` is
    called once the formation phase has started (t0: its monotonic start). Returns the
    GCS summary, the tlog's figures, the GCS's log and the relay's counts."""
    tlog, summary = tmp_path / "gcs.tlog", tmp_path / "summary.json"
    gcs_run = GcsProcess(PAPER, "--speedup", f"{SPEEDUP:g}", "--duration", f"{DURATION:g}",
                         "--tlog", str(tlog), "--summary", str(summary), "--quiet")  # fmt: skip
    gcs = gcs_run.proc
    relay = Relay(("127.0.0.1", gcs_run.port), **relay_args)
    relay.start()
    sim = start_sim("--mission", str(PAPER), "--connect", f"udpout:127.0.0.1:{relay.port}",
                    "--speedup", f"{SPEEDUP:g}", "--estimate-delay", "2")  # fmt: skip
    lines = gcs_run.lines
    try:
        for line in gcs.stderr:
            lines.append(line)
            if "phase formation" in line:
                if during is not None:
                    during(relay, time.monotonic())
                break
        rest = gcs.communicate(timeout=stretch(120))[1]
    finally:
        relay.stop.set()
        gcs.kill()
        sim.terminate()
        sim.communicate(timeout=stretch(10))
    log = "".join(lines) + rest
    assert gcs.returncode in (0, 1), log[-3000:]
    assert summary.exists(), f"the GCS exited {gcs.returncode} without a summary:\n{log[-3000:]}"
    mission = replace(load_mission(PAPER), duration=DURATION)
    return json.loads(summary.read_text()), figures(tlog, mission), log, relay.counts


def phases(f: dict, labels=STRAIGHT, after: float = 0.0) -> list[dict]:
    return [p for p in f["phases"] if p["label"] in labels and p["start"] >= after]


def test_the_formation_flies_through_loss_delay_jitter_duplicates_and_reordering(tmp_path):
    """Each way: 10 % of datagrams lost, 5 % sent twice, 50 ms of delay and up to 50 ms
    more (so datagrams overtake each other), flight time. It still forms within 7 s and
    keeps the straight legs within 0.1 m RMS; nobody comes within 0.5 m; every sample
    that came late, twice or out of order is placed where it was taken (figures from
    the tlog agree with the GCS's own)."""
    way = Impairment(loss=0.1, duplicate=0.05, delay=0.05 / SPEEDUP, jitter=0.05 / SPEEDUP)
    summary, f, log, counts = fly_through({"up": way, "down": way, "seed": 3}, tmp_path)
    assert counts["lost"] > 0.08 * (counts["up"] + counts["down"]), counts
    assert counts["duplicated"] > 0.03 * (counts["up"] + counts["down"]), counts
    assert summary["phase"] == "done" and summary["lost"] == [], log[-3000:]
    assert f["time_to_form"] is not None and f["time_to_form"] <= 7.0, f
    for p in phases(f):
        if p["rms"] is not None:
            assert p["rms"] <= 0.1, p
    assert f["min_separation"]["distance"] >= 0.5, f["min_separation"]
    mine = {p["segment"]: p for p in summary["formation"]["phases"]}
    for p in phases(f, after=7.0):
        assert abs(mine[p["segment"]]["rms_all"] - p["rms_all"]) <= 0.03, (p, mine)


def test_a_leader_cut_off_for_six_seconds_is_coasted_then_held_then_rejoined(tmp_path):
    """The leader's datagrams dropped for 6 flight s, 8 s into the formation: the
    followers fly on its script for ``leader_coast`` (3 s) past stale, then hold; when
    it is back the law restarts and the formation is flown again within 0.1 m RMS by
    the last leg."""

    def cut(relay, t0):
        time.sleep(8.0 / SPEEDUP)
        relay.drop(1, 6.0 / SPEEDUP)

    summary, f, log, counts = fly_through({}, tmp_path, during=cut)
    assert counts["dropped"] > 100, counts  # 6 s of the leader's telemetry
    assert "leader is stale: followers fly on its script" in log
    assert "leader is stale: followers hold" in log
    assert "leader is back: formation law restarts" in log
    assert summary["phase"] == "done", log[-3000:]
    last = f["phases"][-1]
    assert last["start"] >= 8.0 + 6.0 + 3.0, last  # well after it came back
    assert last["rms_all"] <= 0.1, last
    assert f["min_separation"]["distance"] >= 0.5, f["min_separation"]


def later(seconds: float, action) -> None:
    """``action()`` in ``seconds`` (wall time), from a thread of its own."""
    timer = threading.Timer(seconds, action)
    timer.daemon = True
    timer.start()


def test_a_fleet_whose_telemetry_comes_seconds_late_is_held_not_flown_on_it(tmp_path):
    """Every datagram held up 1 flight s each way from 8 s to 16 s into the formation (a
    radio's or a loaded machine's queue): the TIMESYNC round trip, 2 s against
    ``gcs.max_round_trip`` 1 s, shows every vehicle late, and the followers hold rather
    than fly on a picture a second old. Once the answers are on time again the law
    restarts and the formation is flown again, within 0.1 m RMS by the last leg; nobody
    comes within 0.5 m."""
    late = Impairment(delay=1.0 / SPEEDUP)

    def queue(relay, t0):
        later(8.0 / SPEEDUP, lambda: relay.impair.update(up=late, down=late))
        later(16.0 / SPEEDUP, lambda: relay.impair.update(up=Impairment(), down=Impairment()))

    summary, f, log, _ = fly_through({}, tmp_path, during=queue)
    names = [v.name for v in load_mission(PAPER).vehicles]
    assert summary["late"] == sorted(names), log[-3000:]
    for name in names:
        assert summary["vehicles"][name]["round_trip_max"] >= 1.5, summary["vehicles"][name]
    assert "leader (1) is late: TIMESYNC round trip" in log
    assert "leader is late: followers hold" in log
    assert "leader (1) is on time again" in log
    assert "leader is back: formation law restarts" in log
    # out of the GCS's hands for more than 3 s, as stale ones: named lost, the flight fails
    assert summary["phase"] == "done" and summary["lost"] == sorted(names), log[-3000:]
    last = f["phases"][-1]
    assert last["start"] >= 16.0, last
    assert last["rms_all"] <= 0.1, last
    assert f["min_separation"]["distance"] >= 0.5, f["min_separation"]


def _setpoint_speeds(tlog: Path, target: int) -> list[tuple[float, float]]:
    """(s since the GCS's first SET_POSITION_TARGET_LOCAL_NED, horizontal speed asked,
    m/s) of every such setpoint the GCS sent ``target``, from its tlog (whose times are
    the GCS's flight clock)."""
    sent = setpoints(tlog)
    start = min(rows[0, 0] for rows in sent.values())
    return [((usec - start) / 1e6, math.hypot(vx, vy)) for usec, vx, vy, _ in sent[target]]


def test_a_follower_whose_telemetry_comes_late_is_coasted_then_held_and_the_others_fly_on(
    tmp_path,
):
    """Follower 1's datagrams held up 1.5 flight s from 8 s to 16 s into the formation:
    it alone is late, flown on its slot's motion for gcs.follower_coast (3 s) from when
    it is found late, as a stale one, then held (the others keep their slots within
    0.1 m RMS meanwhile), and it is flown again once its answers are on time; nobody
    comes within 0.5 m."""

    def queue(relay, t0):
        later(8.0 / SPEEDUP, lambda: relay.hold_up(2, 1.5 / SPEEDUP, 8.0 / SPEEDUP))

    summary, f, log, _ = fly_through({}, tmp_path, during=queue)
    speeds = _setpoint_speeds(tmp_path / "gcs.tlog", 2)
    # stale from about 8.5 s, or seen again on its late samples, then found late 1.5-2.5 s
    # after its datagrams are held up (the next TIMESYNC's answer): flown on for 3 s from
    # when it was last seen (held from 11.5 s or later; held at once when found late, as
    # before, from 9.5-10.5 s), then held while still late
    held_from = min(t for t, v in speeds if t >= 8.0 and v < 0.05)
    assert 11.0 <= held_from < 16.0, held_from
    assert all(v > 0.5 for t, v in speeds if 8.0 <= t < held_from)  # its slot's motion
    assert summary["late"] == ["follower1"], log[-3000:]
    assert "follower1 (2) is late: TIMESYNC round trip" in log
    assert "follower1 (2) is on time again" in log
    assert "leader is late" not in log
    # out of the GCS's hands for more than 3 s, as a stale one: named lost, the flight fails
    assert summary["phase"] == "done" and summary["lost"] == ["follower1"], log[-3000:]
    mission = replace(load_mission(PAPER), duration=DURATION)
    without = replace(mission, vehicles=tuple(v for v in mission.vehicles if v.sysid != 2))
    for p in phases(figures(tmp_path / "gcs.tlog", without), after=12.0):
        assert p["rms_all"] <= 0.1, p  # the others, while and after it is held
    assert f["min_separation"]["distance"] >= 0.5, f["min_separation"]
