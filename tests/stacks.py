"""Helpers for the tests that fly the real stacks (tests/test_real_stacks.py).

A flight is ``python -m flights.fly MISSION --vehicles KIND``, exactly what a user
runs: one real ArduCopter SITL or PX4 SIH instance per mission vehicle, on a
private loopback when the tests run as root. Its figures are recomputed from the
tlog alone (flights/tlog_figures.py), never taken from the GCS's own summary.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import warnings
from dataclasses import dataclass
from pathlib import Path

import pytest
import yaml
from pace import live, stretch

from flights.fleets import StackNotFound, find_arducopter, find_px4
from flights.tlog_figures import Tlog, figures, read_flight
from mission.loader import load_mission

ROOT = Path(__file__).resolve().parent.parent
PAPER = ROOT / "mission" / "paper_table3.yaml"
FOLLOW_PROFILE = ROOT / "mission" / "ardupilot_follow_profile.yaml"
#: The phases of the paper's profile flown in a straight line.
STRAIGHT = ("uniform", "accelerate forward", "decelerate", "hold")


def _missing(find) -> str | None:
    try:
        find()
    except StackNotFound as err:
        return str(err)
    return None


ARDUCOPTER_MISSING = _missing(find_arducopter)
PX4_MISSING = _missing(find_px4)
needs_arducopter = pytest.mark.skipif(
    ARDUCOPTER_MISSING is not None, reason=ARDUCOPTER_MISSING or ""
)
needs_px4 = pytest.mark.skipif(PX4_MISSING is not None, reason=PX4_MISSING or "")


@dataclass
class Flight:
    """A finished flight: the GCS's summary, the figures from its tlog, its output."""

    summary: dict
    figures: dict
    status: int
    output: str
    folder: Path
    mission: Path
    log: Tlog  # the tlog as read for ``figures``

    def figures_formed_at(self, formed: float) -> dict:
        """The tlog's figures with "once formed" counted from ``formed`` (s into the
        phase) rather than from the tlog's own time to form."""
        return figures(self.log, load_mission(self.mission), formed=formed)

    @property
    def gcs_log(self) -> str:
        """The GCS's log lines (stderr)."""
        for path in (self.folder / "logs" / "gcs.log", self.folder / "gcs.log"):
            if path.exists():
                return path.read_text()
        raise AssertionError(f"no gcs.log in {self.folder}")

    def phase(self, label: str) -> list[dict]:
        return [p for p in self.figures["phases"] if p["label"] == label]

    def worst(self, labels: tuple[str, ...], key: str) -> float:
        values = [p[key] for p in self.figures["phases"] if p["label"] in labels]
        assert values and all(v is not None for v in values), (labels, key, values)
        return max(values)


#: What a PX4 SIH instance logs when its own simulated sensors stop (seen in about one
#: flight in twelve, in one instance): it lands, and never arms again.
SIH_SENSOR_FAULTS = ("MAG #0 failed:  TIMEOUT", "No valid data from Baro")


def sih_sensor_fault(folder: Path) -> str | None:
    """The first PX4 instance of a flight whose SIH sensors stopped, with its log line."""
    for log in sorted((folder / "logs").glob("*/px4.log")):
        for line in log.read_text(errors="replace").splitlines():
            if any(fault in line for fault in SIH_SENSOR_FAULTS):
                return f"{log.parent.name}: {line.strip()}"
    return None


def fly(
    folder: Path, kind: str, mission: Path, speedup: float, *extra: str, timeout: float = 360.0
) -> Flight:
    """Fly ``mission`` on ``kind`` vehicles; every file of the flight goes in ``folder``.

    ``speedup`` and ``timeout`` (wall s) are as written for the reference machine: the
    flight runs at ``pace.live(speedup)``, guarded by ``pace.stretch(timeout)``.

    A PX4 flight that failed because one instance's own simulated sensors stopped (the
    GCS gives up its bring-up after ``gcs.prepare_timeout``) is flown once more, with a
    warning naming the instance: that is PX4 SIH's fault, not the GCS's. A flight whose
    stack fell behind its speedup is flown once more, slower (:func:`_slower_if_behind`).
    """
    speedup, timeout = live(speedup), stretch(timeout)

    def once(where: Path, k: float) -> Flight:
        """The flight at ``k``x in ``where``, flown again where PX4 SIH's sensors stopped."""
        flight = _fly(where, kind, mission, k, *extra, timeout=timeout * speedup / k)
        fault = sih_sensor_fault(where) if kind == "px4-sih" and flight.status != 0 else None
        if fault is None:
            return flight
        warnings.warn(f"PX4 SIH's sensors stopped ({fault}); flying again", stacklevel=3)
        return _fly(where / "again", kind, mission, k, *extra, timeout=timeout * speedup / k)

    return _slower_if_behind(
        once(folder, speedup), kind, speedup, lambda k: once(folder / "slower", k)
    )


#: A flight whose slowest vehicle's clock ran below this share of the GCS's clock
#: (``flights.tlog_figures.pace``; 0.999-1.001 when the stack keeps up) is flown again.
MIN_PACE = 0.95


def _slower_if_behind(flight: Flight, kind: str, speedup: float, again) -> Flight:
    """``flight``; or, where its stack could not keep up with the speedup it was asked for
    (its slowest vehicle's clock below MIN_PACE of the GCS's over some 5 s), the same
    flight once more by ``again(k)`` at half the speedup (at least 1x), with a warning.

    The GCS counts every timeout and every figure in flight seconds of its own clock, wall
    x speedup: a stack that falls behind (a lockstep PX4 on a busy machine) sees each
    timeout come early and its samples spaced unevenly, which no vehicle flying at 1x
    ever does. The second flight's figures are asserted as they come."""
    pace = flight.figures.get("pace")
    if pace is None or pace >= MIN_PACE or speedup <= 1.0:
        return flight
    slower = max(1.0, speedup / 2.0)
    warnings.warn(
        f"{kind} kept only {pace:.3f} of the GCS's clock at {speedup:g}x "
        f"({flight.figures['paces']}); flying again at {slower:g}x",
        stacklevel=3,
    )
    return again(slower)


def _fly(
    folder: Path, kind: str, mission: Path, speedup: float, *extra: str, timeout: float
) -> Flight:
    folder.mkdir(parents=True, exist_ok=True)
    tlog, summary = folder / "gcs.tlog", folder / "summary.json"
    proc = subprocess.run(
        [sys.executable, "-m", "flights.fly", str(mission), "--vehicles", kind,
         "--speedup", f"{speedup:g}", "--quiet", "--tlog", str(tlog), "--summary", str(summary),
         "--logs", str(folder / "logs"), *extra],
        cwd=ROOT, capture_output=True, text=True, timeout=timeout,
    )  # fmt: skip
    return _flight(proc, folder, mission)


def demo(runs: Path, kind: str, speedup: float, *extra: str, timeout: float = 360.0) -> Flight:
    """``scripts/demo --vehicles KIND`` (python -m flights.demo): the paper's flight and its
    run folder under ``runs`` (``speedup`` and ``timeout`` as in :func:`fly`)."""
    speedup, timeout = live(speedup), stretch(timeout)

    def run(k: float) -> Flight:
        proc = subprocess.run(
            [sys.executable, "-m", "flights.demo", "--vehicles", kind, "--speedup", f"{k:g}",
             "--runs", str(runs), *extra],
            cwd=ROOT, capture_output=True, text=True, timeout=timeout * speedup / k,
        )  # fmt: skip
        return _flight(proc, (runs / "latest").resolve(), PAPER)

    return _slower_if_behind(run(speedup), kind, speedup, run)


def _flight(proc: subprocess.CompletedProcess, folder: Path, mission: Path) -> Flight:
    """The finished flight whose gcs.tlog and summary.json are in ``folder``."""
    output = proc.stdout[-4000:] + proc.stderr[-4000:]
    summary = folder / "summary.json"
    assert summary.exists(), f"no summary in {folder} ({proc.returncode}): {output}"
    flown = load_mission(mission)
    log = read_flight(folder / "gcs.tlog", flown)
    return Flight(
        json.loads(summary.read_text()),
        figures(log, flown),
        proc.returncode,
        output,
        folder,
        mission,
        log,
    )


def variant(path: Path, out: Path, *, ramp: float | None = None, **formation) -> Path:
    """A copy of a mission file with its turns' ``ramp`` and formation keys changed."""
    data = yaml.safe_load(path.read_text())
    if ramp is not None:
        for segment in data["leader"]["segments"]:
            if segment["type"] == "turn":
                segment["ramp"] = ramp
    data.setdefault("formation", {}).update(formation)
    out.write_text(yaml.safe_dump(data, sort_keys=False))
    return out


def assert_agrees_with_the_tlog(
    flight: Flight,
    tolerance: float = 0.03,
    peak_tolerance: float | None = None,
    until: float | None = None,
    kept: bool = True,
) -> None:
    """The GCS's own per-phase RMS agree with the tlog's within ``tolerance`` m, its peaks
    within ``peak_tolerance`` (twice ``tolerance`` unless given); phases from ``until``
    (flight s) on are not compared. With ``kept`` False only the figures over every
    sample (``rms_all``, ``peak_all``) are. The tlog's kept figures are counted from the
    GCS's own time to form, so both start at the same instant: as the last follower comes
    in its error falls fast, and the first kept sample of the two counts (a few
    hundredths of a second apart) can differ by more than the tolerance; on a formation
    hovering about the 0.3 m threshold (PX4 SIH) the two times to form can be seconds
    apart, hence ``kept``.

    A peak is one sample: the GCS takes its samples at its control cycles (the leader's
    telemetry instants, followers brought to them at their own velocity), the tlog's
    figures on a 50 Hz grid between samples, so one jolt reads a few centimetres apart
    (measured on real ArduCopter SITL in calm: RMS within 0.02 m, peaks within 0.037 m).
    """
    peak_tolerance = 2.0 * tolerance if peak_tolerance is None else peak_tolerance
    mine = {p["segment"]: p for p in flight.summary["formation"]["phases"]}
    formed = flight.summary["formation"]["time_to_form"]
    tlog = flight.figures if formed is None or not kept else flight.figures_formed_at(formed)
    for theirs in tlog["phases"]:
        if until is not None and theirs["start"] >= until:
            continue
        p = mine.get(theirs["segment"])
        assert p is not None, theirs["label"]
        keys = ("rms", "peak", "rms_all") if kept else ("rms_all", "peak_all")
        for key in keys:
            tol = peak_tolerance if key.startswith("peak") else tolerance
            if p[key] is None or theirs[key] is None:
                continue  # formed in this phase by one count and not yet by the other (kept=False)
            assert abs(p[key] - theirs[key]) <= tol, (theirs["label"], key, p, theirs)


def _real_fleet(kind: str, mission: Path, speedup: float, workdir: Path):
    """The mission's ``kind`` fleet, not started; in a private network namespace as root
    (which this process then stays in)."""
    from flights import netns
    from flights.fleets import make_fleet

    private = netns.can_unshare()
    if private:
        netns.enter_private_loopback()
    return make_fleet(kind, load_mission(mission), mission, speedup=speedup, workdir=workdir,
                      private_network=private)  # fmt: skip


def gcs_command(mission: Path, links: list[str], speedup: float, *extra: str) -> list[str]:
    """``python -m gcs MISSION --speedup K --quiet EXTRA --listen LINK...``."""
    args = [sys.executable, "-m", "gcs", str(mission), "--speedup", f"{speedup:g}", "--quiet",
            *extra]  # fmt: skip
    for link in links:
        args += ["--listen", link]
    return args


def gcs_dies(
    kind: str,
    mission: Path,
    speedup: float,
    workdir: Path,
    listen: float = 10.0,
    restart: float | None = None,
) -> dict:
    """Fly ``mission`` on real ``kind`` vehicles, SIGKILL the GCS 4 s into the formation,
    then listen where it listened for ``listen`` flight seconds: every vehicle's flight
    modes seen (custom_mode, in order) and how it coasted and stopped (:func:`_coasted`).
    With ``restart`` (s), a new
    GCS is then started against the airborne fleet for a formation phase that long: its
    exit status, summary and tlog's altitudes (``restarted``). Run in a process of its
    own (it enters a private network namespace as root): ``python -c`` below."""
    import os
    import signal
    import socket
    import time

    from mission.connection import parse_connection
    from mission.wire import FrameDecoder

    fleet = _real_fleet(kind, mission, speedup, workdir)
    try:
        links = fleet.start()
        gcs = subprocess.Popen(gcs_command(mission, links, speedup), cwd=ROOT,
                               stderr=subprocess.PIPE, text=True)  # fmt: skip
        for line in gcs.stderr:
            if "phase formation" in line:
                break
        time.sleep(4.0 / speedup)
        os.kill(gcs.pid, signal.SIGKILL)
        gcs.wait()
        socks = []
        for link in links:
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(parse_connection(link).address)
            s.setblocking(False)
            socks.append(s)
        decoder = FrameDecoder()
        modes: dict[int, list[int]] = {}
        track: dict[int, list[tuple[float, ...]]] = {}
        # until every vehicle's own clock has run ``listen`` s (an instance may run slower
        # than ``speedup`` on a busy machine), or four times as long in wall time
        end = time.monotonic() + 4.0 * listen / speedup

        def heard_enough() -> bool:
            return len(track) == len(fleet.mission.vehicles) and all(
                rows[-1][1] - rows[0][1] >= listen for rows in track.values()
            )

        while time.monotonic() < end and not heard_enough():
            for s in socks:
                try:
                    data = s.recv(65536)
                except BlockingIOError:
                    continue
                for msg, _ in decoder.feed(data):
                    sysid = msg.get_srcSystem()
                    if msg.get_type() == "HEARTBEAT" and msg.get_srcComponent() == 1:
                        seen = modes.setdefault(sysid, [])
                        if not seen or seen[-1] != msg.custom_mode:
                            seen.append(msg.custom_mode)
                    elif msg.get_type() == "LOCAL_POSITION_NED":
                        sample = (time.monotonic(), msg.time_boot_ms / 1000.0, msg.x, msg.y,
                                  msg.vx, msg.vy)  # fmt: skip
                        track.setdefault(sysid, []).append(sample)
            time.sleep(0.005)
        for s in socks:
            s.close()
        seen = {"modes": {str(k): v for k, v in modes.items()}, **_coasted(track, fleet.mission)}
        if restart is not None:
            seen["restarted"] = _restart_gcs(mission, links, speedup, restart, workdir)
        return seen
    finally:
        fleet.stop()


def _restart_gcs(mission: Path, links: list[str], speedup: float, duration: float,
                 workdir: Path) -> dict:  # fmt: skip
    """A new GCS against the flying fleet: its status, summary, and every vehicle's first,
    lowest and highest altitude above its origin in its tlog (m, up)."""
    from pymavlink import mavutil

    summary, tlog = workdir / "restart-summary.json", workdir / "restart.tlog"
    args = gcs_command(mission, links, speedup, "--duration", f"{duration:g}",
                       "--summary", str(summary), "--tlog", str(tlog))  # fmt: skip
    proc = subprocess.run(args, cwd=ROOT, capture_output=True, text=True, timeout=stretch(240))
    heights: dict[str, list[float]] = {}
    log = mavutil.mavlink_connection(str(tlog))
    while (msg := log.recv_match(type="LOCAL_POSITION_NED")) is not None:
        h = heights.setdefault(str(msg.get_srcSystem()), [-msg.z, math.inf, -math.inf])
        h[1], h[2] = min(h[1], -msg.z), max(h[2], -msg.z)
    return {
        "status": proc.returncode,
        "stderr": proc.stderr[-2000:],
        "summary": json.loads(summary.read_text()) if summary.exists() else None,
        "heights": heights,
    }


def _coasted(track: dict[int, list[tuple[float, ...]]], mission) -> dict:
    """What each vehicle did once nobody commanded it, from its LOCAL_POSITION_NED
    samples (``track[sysid]``: (received, monotonic s; its time_boot, s; x, y, m; vx, vy,
    m/s)): its speed in the first sample, m/s (``speed``), how far it moved, m
    (``moved``), how long until it was slower than 0.2 m/s for good, s of its own time
    (``stopped``; None: never), how far behind the leader each follower stayed at least,
    along the leader's course as the GCS died, m (``behind``; negative: it passed it),
    and by how much it closed in on it (``closed_in``: that distance as first heard less
    the least), and the closest two came, m (``closest``: each local frame placed at the
    vehicle's mission start, its home; samples compared as received).
    """
    import numpy as np

    starts = {v.sysid: np.array(v.start[:2]) for v in mission.vehicles}
    out: dict = {"speed": {}, "moved": {}, "stopped": {}}
    placed = {}
    for sysid, rows in track.items():
        r = np.array(rows)
        boot, xy, speed = r[:, 1], r[:, 2:4], np.hypot(r[:, 4], r[:, 5])
        key = str(sysid)
        out["speed"][key] = float(speed[0])
        out["moved"][key] = float(np.linalg.norm(xy[-1] - xy[0]))
        fast = np.flatnonzero(speed >= 0.2)
        if not len(fast):
            out["stopped"][key] = 0.0
        elif fast[-1] == len(boot) - 1:
            out["stopped"][key] = None
        else:
            out["stopped"][key] = float(boot[fast[-1] + 1] - boot[0])
        placed[sysid] = (r[:, 0], xy + starts[sysid])
    grid = np.arange(
        max(t[0] for t, _ in placed.values()), min(t[-1] for t, _ in placed.values()), 0.005
    )

    def at(sysid: int) -> np.ndarray:
        t, xy = placed[sysid]
        return np.column_stack([np.interp(grid, t, xy[:, k]) for k in (0, 1)])

    ids = sorted(placed)
    lead = mission.leader_vehicle.sysid
    first = np.array(track[lead][0][4:6])
    course = first / np.linalg.norm(first)  # the leader's as the GCS died
    behind = {k: (at(lead) - at(k)) @ course for k in ids if k != lead}
    out["behind"] = {str(k): float(np.min(b)) for k, b in behind.items()}
    out["closed_in"] = {str(k): float(b[0] - np.min(b)) for k, b in behind.items()}
    out["closest"] = min(
        float(np.min(np.linalg.norm(at(a) - at(b), axis=1)))
        for i, a in enumerate(ids) for b in ids[i + 1:]
    )  # fmt: skip
    return out


def run_gcs_dies(
    kind: str, mission: Path, speedup: float, workdir: Path, restart: float | None = None
) -> dict:
    """``gcs_dies`` in a process of its own; returns what it saw."""
    return _in_own_process("gcs_dies", kind, mission, speedup, workdir, restart=restart)


def _in_own_process(name: str, kind: str, mission: Path, speedup: float, workdir: Path,
                    **kw) -> dict:  # fmt: skip
    """``stacks.NAME(kind, mission, pace.live(speedup), workdir, **kw)`` run by ``python -c``
    (it may enter a private network namespace, which is for good); returns its JSON result."""
    speedup = live(speedup)
    here = str(Path(__file__).parent)
    extra = "".join(f", {k}={v!r}" for k, v in kw.items())
    code = (
        f"import json, sys; sys.path.insert(0, {here!r}); import stacks; "
        "from pathlib import Path; "
        f"print(json.dumps(stacks.{name}({kind!r}, Path({str(mission)!r}), {speedup!r}, "
        f"Path({str(workdir)!r}){extra})))"
    )
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                          text=True, timeout=stretch(400))  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


def follower_reboots(kind: str, mission: Path, speedup: float, workdir: Path) -> dict:
    """Fly ``mission`` on real ``kind`` vehicles; 6 s into the formation the follower's
    instance (sysid 2, the mission's second vehicle) is power-cycled (killed and started
    again: it comes back on the ground at its home, sending from a new UDP port); when
    the GCS says sysid 2 is claimed from that new address, the operator types ``move 2``
    on its console. Returns the GCS's exit status, summary, the tlog's figures and its log.
    Run in a process of its own (``python -c``, as ``gcs_dies``)."""
    import threading
    import time

    fleet = _real_fleet(kind, mission, speedup, workdir)
    summary = workdir / "summary.json"
    lines: list[str] = []
    try:
        links = fleet.start()
        tlog = workdir / "gcs.tlog"
        args = gcs_command(mission, links, speedup, "--summary", str(summary), "--tlog", str(tlog))
        gcs = subprocess.Popen(args, cwd=ROOT, stdin=subprocess.PIPE, stderr=subprocess.PIPE,
                               text=True)  # fmt: skip

        formed = threading.Event()

        def read():  # the GCS's log, as it comes
            for line in gcs.stderr:
                lines.append(line)
                if "phase formation" in line:
                    formed.set()

        reader = threading.Thread(target=read, daemon=True)
        reader.start()
        formed.wait(timeout=stretch(240))
        time.sleep(6.0 / speedup)
        # from this (long-lived) thread: a child's parent-death signal follows its thread
        fleet.power_cycle(1)
        seen = 0
        while gcs.poll() is None:
            new, seen = lines[seen:], len(lines)
            if any("sysid 2 claimed from" in line for line in new):
                gcs.stdin.write("move 2\n")
                gcs.stdin.flush()
            time.sleep(0.05)
        reader.join(timeout=stretch(10))
        gcs.wait(timeout=stretch(240))
        return {
            "status": gcs.returncode,
            "summary": json.loads(summary.read_text()) if summary.exists() else None,
            "figures": figures(tlog, fleet.mission),
            "log": "".join(lines)[-6000:],
        }
    finally:
        fleet.stop()


def run_follower_reboots(kind: str, mission: Path, speedup: float, workdir: Path) -> dict:
    """``follower_reboots`` in a process of its own; returns what it saw."""
    return _in_own_process("follower_reboots", kind, mission, speedup, workdir)
