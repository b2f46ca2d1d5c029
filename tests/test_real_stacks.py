"""Real flight stacks fly the paper's formation: ArduCopter SITL and PX4 SIH fleets.

One real instance per mission vehicle (../shared/sitl, ../shared/px4, or
$ARDUCOPTER_SITL / $PX4_SITL; skipped, saying why, where they are absent),
started by ``python -m flights.fly --vehicles ...`` as a user would. Every figure
is recomputed from the tlog's LOCAL_POSITION_NED and GPS_GLOBAL_ORIGIN
(flights/tlog_figures.py), independently of the GCS's own metrics, which are
checked against them. Times are flight seconds; ArduCopter flies at 4x, PX4 at
2x (as fast as its lockstep holds beside the GCS on two cores), or as much slower as
this machine is slower than the reference one (tests/pace.py).

PX4 SIH's figures are bounded by its own estimator: a vehicle holding a position
with PX4's controller wanders 0.3 m (EKF, one sigma per axis), five of them
standing in formation under this GCS keep 0.27 m RMS, and in flight the velocity
its EKF reports disagrees with its reported track by up to 0.6 m/s for seconds,
which swings the leader's velocity frame (and every slot 2.8 m behind it) by up
to 15 degrees. The bounds below are what that allows (README, "Real autopilots").
"""

import json
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from pace import live, stretch
from stacks import (
    FOLLOW_PROFILE,
    PAPER,
    ROOT,
    STRAIGHT,
    assert_agrees_with_the_tlog,
    demo,
    fly,
    needs_arducopter,
    needs_px4,
    run_follower_reboots,
    run_gcs_dies,
    variant,
)
from test_flight_udp import alive, children, wait_for

from flights.report import PLOTS
from mission.wire import FrameEncoder, Signing, mavlink

WIND = ("--wind", "5", "--turbulence", "2", "--wind-dir", "45")
#: The paper mission with its turn ramped in, and entered at once: the second is marked
#: slow (scripts/test -m slow) to keep the suite near 10 minutes; calm ArduCopter flies
#: it in the default run (test_arducopter_sitl_flies_the_paper_formation_entering_...)
RAMPS = ["ramped", pytest.param("ramp0", marks=pytest.mark.slow)]


def paper(tmp_path, ramp: str):
    """The paper's mission, with its ramped turn or the paper's instant turn entry."""
    if ramp == "ramped":
        return PAPER
    return variant(PAPER, tmp_path / "paper_ramp0.yaml", ramp=0.0)


def assert_arducopter_figures(flight, scale: float = 1.0, straight_rms: float = 0.08) -> None:
    """The issue's figures for real ArduCopter, ``scale`` times looser (wind: 1.5), the
    straight legs' RMS within ``straight_rms`` m."""
    f = flight.figures
    assert flight.status == 0, flight.output
    assert flight.summary["lost"] == []
    assert f["time_to_form"] is not None and f["time_to_form"] <= 5.0 * scale, f
    assert flight.worst(STRAIGHT, "rms") <= straight_rms
    assert flight.worst(("turn",), "peak") <= 0.25 * scale
    assert f["min_separation"]["distance"] >= 0.8 / scale, f["min_separation"]
    # the GCS placed its samples at the instants they were taken (it saw them this late):
    # at 4x on two busy cores one stall of 0.18 wall s (0.73 flight s) was seen in CI
    assert f["p99_sample_delay"] < 0.25, f["p99_sample_delay"]
    assert f["max_sample_delay"] < 1.5, f["max_sample_delay"]
    assert_origins_reported(flight)


def assert_origins_reported(flight) -> None:
    """Every vehicle's GPS_GLOBAL_ORIGIN is in the tlog (the GCS asks until it comes): an
    origin from PX4's first home, before its EKF has one, is off by up to a metre."""
    sources = flight.figures["origin_sources"]
    assert set(sources.values()) == {"GPS_GLOBAL_ORIGIN"}, sources


@needs_arducopter
def test_demo_on_arducopter_sitl_flies_the_paper_formation_and_reports_it(tmp_path):
    """scripts/demo --vehicles arducopter-sitl: five real instances, the run folder and
    report the default demo writes, and the figures from its tlog."""
    flight = demo(tmp_path / "runs", "arducopter-sitl", 4)
    assert_arducopter_figures(flight)
    assert_agrees_with_the_tlog(flight)
    for name in ("gcs.tlog", "telemetry.csv", "metrics.json", "report.md", *PLOTS):
        assert (flight.folder / name).stat().st_size > 0, name
    assert "Paper vs. this run" in (flight.folder / "report.md").read_text()
    for v in ("leader", "follower1", "follower4"):  # each instance had a working directory
        assert (flight.folder / v / "arducopter.log").exists()


@needs_arducopter
@pytest.mark.slow  # its ramped twin is the demo's flight, above
def test_arducopter_sitl_flies_the_paper_formation_entering_the_turn_at_once(tmp_path):
    flight = fly(tmp_path / "flight", "arducopter-sitl", paper(tmp_path, "ramp0"), 4)
    assert_arducopter_figures(flight)
    assert_agrees_with_the_tlog(flight)


@needs_arducopter
@pytest.mark.parametrize("ramp", RAMPS)
def test_arducopter_sitl_flies_the_paper_formation_in_wind(tmp_path, ramp):
    """SIM_WIND_SPD 5, SIM_WIND_TURB 2, SIM_WIND_T 1 (the same wind at every height)."""
    flight = fly(tmp_path / "flight", "arducopter-sitl", paper(tmp_path, ramp), 4, *WIND)
    # Turbulence is random: the worst straight leg's RMS measured 0.093-0.123 m in every
    # flight recorded so far, so 0.15 m here (1.5 times the calm target would be 0.12 m).
    assert_arducopter_figures(flight, scale=1.5, straight_rms=0.15)
    # Turbulence shakes every vehicle: a phase's peak is one jolt, sampled by the GCS at its
    # cycle instants and by the tlog's figures on a 50 Hz grid (measured: within 0.03 m in
    # eight flights; the margin is for the jolts).
    assert_agrees_with_the_tlog(flight, tolerance=0.06, peak_tolerance=0.06)


@needs_arducopter
def test_arducopter_sitl_on_the_follow_modes_own_profile(tmp_path):
    """ArduPilot Follow on this profile and these vehicles: formed in 2.8 s, RMS / peak
    0.22 / 0.43 m straight and 0.33 / 0.41 m in the turn. This GCS forms in about the
    same time (the vehicles' acceleration and jerk limits bound it) and keeps the
    formation five to ten times tighter."""
    flight = fly(tmp_path / "flight", "arducopter-sitl", FOLLOW_PROFILE, 4)
    f = flight.figures
    assert flight.status == 0, flight.output
    assert f["time_to_form"] is not None and f["time_to_form"] <= 3.0, f
    assert flight.worst(("straight",), "rms") <= 0.05
    assert flight.worst(("turn",), "peak") <= 0.2
    assert flight.worst(("stop",), "peak") <= 0.2
    assert f["min_separation"]["distance"] >= 0.8
    assert_agrees_with_the_tlog(flight)


@needs_px4
@pytest.mark.parametrize("ramp", RAMPS)
def test_px4_sih_flies_the_paper_formation(tmp_path, ramp):
    flight = fly(tmp_path / "flight", "px4-sih", paper(tmp_path, ramp), 2)
    f = flight.figures
    assert flight.summary["phase"] == "done" and flight.summary["lost"] == [], flight.output
    moving = [p for p in f["phases"] if p["start"] >= 10.0 and p["end"] <= 54.5]
    assert moving and all(p["rms_all"] is not None for p in moving), (moving, flight.output)
    # SIH's estimator floor (README): a phase's RMS measured 0.20-0.75 m, its peak up to
    # 1.68 m (the leader's and followers' estimates wandering by a metre for seconds),
    # over the flights recorded
    assert max(p["rms_all"] for p in moving) <= 0.9, moving
    assert max(p["peak_all"] for p in moving) <= 2.0, moving
    # stopping, the leader's velocity frame is lost in its EKF's velocity noise (0.3 m/s)
    # well above the speed the course freezes at: no runaway, no collision
    assert max(p["peak_all"] for p in f["phases"] if p["start"] >= 54.5) <= 3.0
    # no collision avoidance yet (issue 9): the estimators' wander can bring two reported
    # positions within 0.43 m though the slots are 1.4 m apart (measured 0.43-0.92 m over
    # 18 flights)
    assert f["min_separation"]["distance"] >= 0.35, f["min_separation"]
    # every vehicle's offboard-loss action was set to hold and read back before it armed
    assert flight.gcs_log.count("setpoint loss -> hold (COM_OBL_RC_ACT = 5)") == 5
    assert_origins_reported(flight)
    # PX4's noisy samples, brought to the GCS's cycle instants at their noisy velocity, read
    # 5-8 % apart from the tlog's grid (measured: RMS within 0.041 m on 0.45-0.99 m, peaks
    # within 0.072 m on 0.8-1.1 m). Stopping, the frame is lost in the EKF's velocity noise
    # (above) and each count freezes it at its own instant: those phases differ by up to
    # 0.4 m, and are not compared; nor are the kept figures (formed at different instants)
    assert_agrees_with_the_tlog(flight, tolerance=0.06, until=54.5, kept=False)


@needs_arducopter
@pytest.mark.parametrize(
    "name",
    [
        "seven_vee_reversal",
        # slow, to keep the default run near 10 minutes (tests/test_avoidance.py flies
        # both on the simulator by default)
        pytest.param("paper_crossing", marks=pytest.mark.slow),
        pytest.param("seven_vee_figure_eight", marks=pytest.mark.slow),
        pytest.param("ring_crossing", marks=pytest.mark.slow),
    ],
)
def test_arducopter_sitl_keeps_every_two_vehicles_apart(tmp_path, name):
    """tests/test_avoidance.py's missions on real vehicles, every figure from the tlog.
    Measured: the reversal 1.44-1.45 m apart at closest, formed again (0.02 m RMS) as
    the leader slows; the crossing 0.80-0.84 m, formed in 9.8-11.0 s; the figure-eight
    1.90 m, the filter idle, 0.07-0.09 m RMS in the loops; the ring of six crossing
    through its centre 0.90-1.15 m, formed in 10.8-16.0 s."""
    flight = fly(tmp_path / "flight", "arducopter-sitl", ROOT / "mission" / f"{name}.yaml", 4)
    f, avoidance = flight.figures, flight.summary["avoidance"]
    assert flight.status == 0, flight.output
    assert flight.summary["lost"] == []
    assert f["min_separation"]["distance"] >= 0.7, f["min_separation"]
    if name == "seven_vee_reversal":
        assert avoidance["reassignments"] == 2, avoidance  # at assembly, at the reversal
        late = [p["rms_all"] for p in f["phases"] if p["start"] >= 32.0]  # slowing, hold
        assert late and max(late) <= 0.1, f["phases"]
    elif name == "paper_crossing":
        assert avoidance["cycles"] > 0, avoidance
        assert f["time_to_form"] is not None and f["time_to_form"] <= 14.0, f
    elif name == "ring_crossing":
        assert avoidance["cycles"] > 0, avoidance
        assert f["time_to_form"] is not None and f["time_to_form"] <= 20.0, f
    else:
        assert avoidance["cycles"] <= 10, avoidance
        assert flight.worst(("right loop", "left loop"), "rms") <= 0.15


PAIR = ROOT / "mission" / "pair_straight.yaml"
PX4_HOLD, PX4_RTL, GUIDED = (4 << 16) | (3 << 24), (4 << 16) | (5 << 24), 4


@needs_px4
@pytest.mark.slow  # its ArduCopter twin runs by default; both flavours in process too
def test_px4_holds_when_the_gcs_dies_and_a_new_gcs_attaches(tmp_path):
    """With COM_OBL_RC_ACT set to Hold at bring-up, PX4 keeps its last setpoint for
    COM_OF_LOSS_T after the GCS is killed, then holds: never Return, which would fly
    every follower home across the others. Leader and follower slow down alike: the
    leader's last target is a position + velocity, the follower's velocity carries its
    own position as a target (measured in six flights: both slowed from 2.2-2.9 m/s to
    0.4 m/s within 2.2 s; the follower, often still catching up as the GCS died,
    closed in on the leader by 0.12-1.02 m and stayed 1.22-1.94 m behind it; flown by
    velocity alone it coasted on for COM_OF_LOSS_T, closed in by 1.74 m and came within
    0.58-0.81 m of it). A GCS started then attaches to the hovering pair (OFFBOARD
    again, no takeoff) and flies the formation; PX4 SIH's estimator floor (README) is
    in its figures."""
    seen = run_gcs_dies("px4-sih", PAIR, 2, tmp_path, restart=30.0)
    for sysid in ("1", "2"):
        assert seen["modes"][sysid][-1] == PX4_HOLD, seen
        assert PX4_RTL not in seen["modes"][sysid], seen
    assert seen["closed_in"]["2"] <= 1.3, seen
    assert seen["behind"]["2"] >= 0.9, seen  # its slot is 2 m behind
    assert seen["closest"] >= 1.0, seen
    assert_attached(seen["restarted"], formed=False)
    (phase,) = seen["restarted"]["summary"]["formation"]["phases"]
    assert phase["rms_all"] <= 1.3, phase


@needs_arducopter
def test_arducopter_brakes_and_holds_in_guided_when_the_gcs_dies_and_a_new_gcs_attaches(
    tmp_path,
):
    """GUID_TIMEOUT: the last velocity for 3 s, then a stop, still in GUIDED. A GCS started
    then attaches to the hovering pair (no takeoff) and flies the formation.

    Every vehicle stops the same way: the leader is flown by velocity like its follower
    (a leader flown by a position + velocity target overshot its timed-out target by
    1.3 m and flew back to it, and its braking follower ended 0.7 m ahead of it).
    Measured: both moved 7.6 m and stopped 4.3 s after, the follower 2.0 m behind the
    leader all along (its slot is 2 m behind), closest 2.2 m."""
    seen = run_gcs_dies("arducopter-sitl", PAIR, 4, tmp_path, restart=20.0)
    assert seen["modes"]["2"] == [GUIDED], seen
    for sysid in ("1", "2"):
        v = seen["speed"][sysid]  # as the first GCS died: 2.0 m/s
        # its last velocity for (at most) GUID_TIMEOUT, then a stop of 1.7 m from 2 m/s
        assert seen["moved"][sysid] <= 3.0 * v + 0.5 * v * v + 0.3, seen
        # stopped for good within 3 s and a 4 s stop
        assert seen["stopped"][sysid] is not None, seen
        assert seen["stopped"][sysid] <= 8.0, seen
    assert abs(seen["moved"]["1"] - seen["moved"]["2"]) <= 0.5, seen  # alike
    assert seen["behind"]["2"] >= 1.0, seen  # never overran the leader
    assert seen["closest"] >= 1.5, seen
    assert_attached(seen["restarted"])


@pytest.mark.parametrize(
    ("kind", "speedup", "bound"),
    [
        pytest.param("arducopter-sitl", 4, 0.3, marks=needs_arducopter),
        # PX4 SIH's estimator floor (README): measured 0.71 m over the last leg; slow, to
        # keep the default run near 10 minutes
        pytest.param("px4-sih", 2, 1.0, marks=[needs_px4, pytest.mark.slow]),
    ],
)
def test_a_follower_power_cycled_in_flight_is_brought_up_again_and_rejoins(
    tmp_path, kind, speedup, bound
):
    """The follower's SITL instance killed and started again 6 s into the formation (a
    power cycle: it comes back on the ground at its home, its clock from zero, its EKF
    origin set afresh). ArduCopter sends from a new UDP port, which the GCS refuses until
    the operator types ``move 2``. The GCS sees the reboot, takes its new origin, brings
    it up again (streams, mode, arm, takeoff) and it rejoins: back in its slot over the
    last leg, by the tlog (whose figures take the new origin too)."""
    data = yaml.safe_load(PAIR.read_text())
    data["leader"]["segments"] = [
        {"type": "hold", "duration": 20, "label": "power cycle"},
        {"type": "hold", "duration": 35 if kind == "arducopter-sitl" else 40, "label": "back up"},
        {"type": "hold", "duration": 10, "label": "rejoined"},
    ]
    mission = tmp_path / "pair_hover.yaml"
    mission.write_text(yaml.safe_dump(data))
    seen = run_follower_reboots(kind, mission, speedup, tmp_path)
    summary, f = seen["summary"], seen["figures"]
    assert summary is not None, seen["log"]
    assert "follower (2) rebooted" in seen["log"]
    if kind == "arducopter-sitl":
        assert "operator moved sysid 2" in seen["log"]
    assert summary["rejoined"] == ["follower"] and summary["lost"] == [], seen["log"]
    assert summary["phase"] == "done" and seen["status"] == 0, seen["log"]
    last = f["phases"][-1]
    assert last["label"] == "rejoined" and last["rms_all"] <= bound, last
    mine = next(p for p in summary["formation"]["phases"] if p["label"] == "rejoined")
    assert abs(mine["rms_all"] - last["rms_all"]) <= 0.1, (mine, last)  # the same origin


def assert_attached(run: dict, formed: bool = True) -> None:
    """The restarted GCS took nobody off again (no vehicle more than 1.5 m above or below
    where it was found, in the GCS's tlog: a takeoff climbs 3 m; a PX4 follower follows
    its leader's altitude, whose estimate can sit a metre off), attached both and
    completed the flight; formed (exit 0)."""
    summary = run["summary"]
    assert summary is not None, run["stderr"]
    assert summary["attached"] == ["follower", "leader"], summary
    assert summary["phase"] == "done" and summary["end_reason"] == "flight complete", summary
    if formed:
        assert run["status"] == 0, run["stderr"]
        assert summary["formation"]["time_to_form"] is not None, summary["formation"]
    for sysid, (first, low, high) in run["heights"].items():
        assert first - 1.5 <= low and high <= first + 1.5, (sysid, first, low, high)


@pytest.mark.parametrize(
    ("kind", "binary", "sig"),
    [
        pytest.param("arducopter-sitl", "arducopter", signal.SIGINT, marks=needs_arducopter),
        pytest.param("px4-sih", "px4", signal.SIGKILL, marks=needs_px4),
    ],
)
def test_a_real_fleet_is_torn_down_with_nothing_left_running(kind, binary, sig):
    """Ctrl-C stops the GCS first (it leaves every vehicle holding), then every instance;
    a killed launcher takes them with it (parent-death signal)."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "flights.fly", str(PAIR), "--vehicles", kind,
         "--speedup", f"{live(2):g}", "--quiet"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    assert wait_for(lambda: len(children(proc.pid)) == 3, stretch(30)), "two instances, GCS"
    kids = children(proc.pid)
    names = [Path(f"/proc/{k}/comm").read_text().strip() for k in kids]
    assert names.count(binary) == 2, names
    proc.send_signal(sig)
    proc.wait(timeout=stretch(60))
    assert wait_for(lambda: not any(alive(k) for k in kids), stretch(20)), "instances left"


@needs_arducopter
def test_arducopter_sitl_flies_signed_and_a_forged_leader_moves_nothing(tmp_path):
    """``scripts/fly --signing-key``: each ArduCopter SITL gets the key over SETUP_SIGNING
    on its first serial port (ArduPilot's trusted link), then signs everything; the GCS
    hears only signed frames. A forger claims the leader at the GCS's port all flight
    (unsigned, and signed with a wrong key, 50 m away): refused, counted, nothing moves."""
    key = tmp_path / "fleet.key"
    key.write_text("formation-gcs real-stack key\n")
    logs, summary = tmp_path / "logs", tmp_path / "summary.json"
    proc = subprocess.Popen(
        [sys.executable, "-m", "flights.fly", str(PAIR), "--vehicles", "arducopter-sitl",
         "--speedup", f"{live(4):g}", "--network", "host", "--signing-key", str(key), "--quiet",
         "--summary", str(summary), "--logs", str(logs), "--duration", "30"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    forged = 0
    try:
        port = wait_for_gcs_port(logs / "gcs.log", proc)
        unsigned, wrong = FrameEncoder(1, 1), FrameEncoder(1, 1, Signing(bytes(32)))
        far = mavlink.MAVLink_local_position_ned_message(0, 50.0, 50.0, -3.0, 0, 0, 0)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as forger:
            while proc.poll() is None:
                for enc in (unsigned, wrong):
                    far.time_boot_ms = int(time.monotonic() * 1000) % 2**32
                    forger.sendto(enc.encode(far), ("127.0.0.1", port))
                    forged += 1
                time.sleep(0.05)
        _, err = proc.communicate(timeout=stretch(30))
    finally:
        proc.kill()
    assert proc.returncode == 0, err[-3000:]
    result = json.loads(summary.read_text())
    assert result["phase"] == "done" and result["lost"] == []
    assert result["formation"]["time_to_form"] is not None
    s = result["signing"]
    assert s["unsigned"] + s["bad_signature"] >= 0.9 * forged > 100, (s, forged)
    assert s["packets"] > 2000  # ArduCopter's own frames, every one signed
    gcs_log = (logs / "gcs.log").read_text()
    assert "moved" not in gcs_log and "claimed" not in gcs_log


def wait_for_gcs_port(log: Path, proc: subprocess.Popen, timeout: float = 180.0) -> int:
    """The UDP port the GCS of a ``flights.fly`` run listens on, from its log."""
    end = time.monotonic() + stretch(timeout)
    while time.monotonic() < end and proc.poll() is None:
        if log.exists():
            m = re.search(r"listening on udpin:127\.0\.0\.1:(\d+)", log.read_text())
            if m:
                return int(m.group(1))
        time.sleep(0.2)
    raise AssertionError(f"the GCS never said where it listens ({log})")
