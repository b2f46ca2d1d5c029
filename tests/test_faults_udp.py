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
import time
from dataclasses import replace
from pathlib import Path

from conftest import GcsProcess, start_sim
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
