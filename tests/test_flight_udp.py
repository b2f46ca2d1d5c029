"""The paper's formation flown live over loopback UDP: vehicles and GCS as separate processes.

``python -m flights.fly`` (scripts/fly) starts ``python -m vehicle_sim`` and
``python -m gcs`` on a free UDP port at a speedup; the figures are read from
the GCS's summary. Times are flight (simulated) seconds.
"""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import assert_paper_figures
from pace import live, stretch

from flights.run import fly_offline
from flights.tlog_figures import figures, read_flight
from mission.loader import load_mission

ROOT = Path(__file__).resolve().parent.parent
PAPER = str(ROOT / "mission" / "paper_table3.yaml")
SPEEDUP = live(8)


def fly(tmp_path, *args, timeout=120.0):
    summary = tmp_path / "summary.json"
    proc = subprocess.run(
        [sys.executable, "-m", "flights.fly", PAPER, "--speedup", f"{SPEEDUP:g}", "--quiet",
         "--summary", str(summary), *args],
        cwd=ROOT, capture_output=True, text=True, timeout=stretch(timeout),
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return json.loads(summary.read_text()), proc


@pytest.mark.parametrize(
    # PX4's flavour: slow (it flies in process in test_manager, and real PX4 SIH by default)
    "flavour",
    ["ardupilot", pytest.param("px4", marks=pytest.mark.slow)],
)
def test_paper_formation_over_udp(tmp_path, flavour):
    summary, _ = fly(tmp_path, "--flavour", flavour, "--tlog", str(tmp_path / "gcs.tlog"))
    assert summary["phase"] == "done"
    f = summary["formation"]
    assert_paper_figures(f)
    link = next(iter(summary["links"].values()))
    assert link["dropped"] == 0 and link["packets"] > 10_000
    assert (tmp_path / "gcs.tlog").stat().st_size > 100_000
    # The offline runner flies the same code in one process. Over UDP each message
    # lands up to a 10 ms simulation frame or two later or earlier relative to the
    # others (scheduling jitter x speedup, more on a loaded machine), which moves
    # the figures by this much: every phase's RMS within 0.03 m; its peak (one sample,
    # moved by a single late message) within 0.15 m; the minimum separation within
    # 0.1 m; time to form within 1 s, because
    # it is counted from the instant the GCS sees the last vehicle at altitude,
    # and the climb's last centimetres are slow.
    offline = fly_offline(load_mission(PAPER), flavour=flavour).summary["formation"]
    assert f["time_to_form"] == pytest.approx(offline["time_to_form"], abs=1.0)
    theirs = {p["segment"]: p for p in offline["phases"]}
    assert len(theirs) - len(f["phases"]) in (-1, 0, 1)  # the instant the profile ends
    for a in f["phases"]:
        b = theirs.get(a["segment"])
        if b is None or a["label"] == "end":
            continue
        assert a["label"] == b["label"]
        if a["rms"] is not None and b["rms"] is not None:
            assert a["rms"] == pytest.approx(b["rms"], abs=0.03), a["label"]
            assert a["peak"] == pytest.approx(b["peak"], abs=0.15), a["label"]
    sep = f["min_separation"]["distance"]
    assert sep == pytest.approx(offline["min_separation"]["distance"], abs=0.1)


@pytest.mark.parametrize(
    "flavour",
    # the PX4 flavour's twin is slow, to keep the default run near 10 minutes
    ["ardupilot", pytest.param("px4", marks=pytest.mark.slow)],
)
def test_a_cpu_hog_beside_the_flight_changes_neither_the_flight_nor_its_figures(tmp_path, flavour):
    """Two busy processes (one per core) beside vehicles and GCS: datagrams arrive late and
    in bunches, the simulator catches up in bursts. The GCS places every sample at the
    instant the vehicle took it, so its own figures still agree with the tlog's
    (recomputed from telemetry alone) and the paper's figures hold."""
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(2)]
    try:
        summary, _ = fly(tmp_path, "--flavour", flavour, "--tlog", str(tmp_path / "gcs.tlog"))
    finally:
        for hog in hogs:
            hog.kill()
            hog.wait()
    assert_paper_figures(summary["formation"])
    formed = summary["formation"]["time_to_form"]
    log = read_flight(tmp_path / "gcs.tlog", load_mission(PAPER))
    theirs = figures(log, load_mission(PAPER))
    # the tlog's figures once formed from the GCS's own time to form, over the same samples
    # (the first kept sample falls fast as the last follower comes in)
    same = figures(log, load_mission(PAPER), formed=formed)
    mine = {p["segment"]: p for p in summary["formation"]["phases"]}
    # RMS within 0.03 m; a peak is one sample, taken at the GCS's cycle instants and on
    # the tlog's 50 Hz grid: within 0.06 m (measured under this load: up to 0.031 m)
    for p in same["phases"]:
        for key, tol in (("rms", 0.03), ("peak", 0.06)):
            if p[key] is not None and mine[p["segment"]][key] is not None:
                assert abs(p[key] - mine[p["segment"]][key]) <= tol, (p, mine[p["segment"]])
    assert theirs["time_to_form"] == pytest.approx(formed, abs=0.3)


def children(pid):
    path = Path(f"/proc/{pid}/task/{pid}/children")
    return [int(x) for x in path.read_text().split()] if path.exists() else []


def alive(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    stat = Path(f"/proc/{pid}/stat")
    return stat.exists() and stat.read_text().split()[2] != "Z"


def wait_for(predicate, timeout):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.05)
    return predicate()


@pytest.mark.parametrize(
    # SIGKILL: slow (a real fleet killed so is torn down by default in test_real_stacks)
    "sig",
    [signal.SIGINT, signal.SIGTERM, pytest.param(signal.SIGKILL, marks=pytest.mark.slow)],
)
def test_fly_tears_down_both_processes(sig):
    proc = subprocess.Popen(
        [sys.executable, "-m", "flights.fly", PAPER, "--speedup", f"{live(4):g}", "--quiet"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    assert wait_for(lambda: len(children(proc.pid)) == 2, stretch(20))
    kids = children(proc.pid)
    for line in proc.stdout:  # into the formation phase
        if "phase formation" in line:
            break
    proc.send_signal(sig)
    out, _ = proc.communicate(timeout=stretch(30))
    if sig != signal.SIGKILL:
        assert "phase end: shutdown: every vehicle holds" in out  # the GCS stopped first
        assert proc.returncode in (0, 1)
    assert wait_for(lambda: not any(alive(k) for k in kids), stretch(15)), "orphans left"
