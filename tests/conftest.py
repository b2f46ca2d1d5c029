"""Shared test helpers: an in-process ground station for the Simulator, and the CLI.

``Gcs`` drives a ``vehicle_sim.simulator.Simulator`` on the simulation clock
(no sockets, no wall clock): it encodes real MAVLink 2 frames from the GCS's
own sysid, delivers them, and decodes everything the vehicles answer or
stream, remembering (sim time s, vehicle index, message).

``SimProcess`` starts ``python -m vehicle_sim`` and waits for the lines it
prints once its sockets are bound (``udpin:HOST:0`` gets free ports, read back).
"""

from __future__ import annotations

import math
import os
import re
import select
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import pytest
from pace import SLOWNESS, live, stretch

from gcs.replay import read_tlog
from mission.model import DEFAULT_REFERENCE
from mission.wire import FrameDecoder, FrameEncoder, Message, mavlink
from vehicle_sim.autopilot import Options
from vehicle_sim.simulator import Simulator, VehicleSpec

ROOT = Path(__file__).resolve().parent.parent
PYTHON = sys.executable
GCS_SYSID = 255
GCS_COMPID = mavlink.MAV_COMP_ID_MISSIONPLANNER  # 190
NAN = math.nan

Record = tuple[float, int, Message]


Addr = tuple[str, int]


@pytest.hookimpl(tryfirst=True)
def pytest_configure(config: pytest.Config) -> None:
    """Every test's timeout (``--timeout`` and ``timeout`` marks alike) is written for
    the reference machine; here it is SLOWNESS times as long (tests/pace.py)."""
    if config.option.timeout:
        config.option.timeout = float(config.option.timeout) * SLOWNESS


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        mark = item.get_closest_marker("timeout")
        if mark is not None and mark.args:
            item.add_marker(pytest.mark.timeout(float(mark.args[0]) * SLOWNESS), append=False)


def pytest_report_header() -> str:
    return (
        f"live flights: this machine runs Python {SLOWNESS:.2f}x slower than the reference "
        f"(tests/pace.py), so a test written for 8x flies at {live(8):g}x and for 4x at "
        f"{live(4):g}x, its wall-clock guards {SLOWNESS:.2f}x as long"
    )


class Gcs:
    """A ground station inside the test, talking to an in-process Simulator on its clock."""

    def __init__(self, sim: Simulator, sysid: int = GCS_SYSID, compid: int = GCS_COMPID) -> None:
        self.sim = sim
        self.encoder = FrameEncoder(sysid, compid)
        self._decoder = FrameDecoder()
        #: Every message received so far: (sim time s, vehicle index, message).
        self.log: list[Record] = []

    @property
    def t(self) -> float:
        """Simulation time, s since boot."""
        return self.sim.t

    def _decode(self, index: int, frames: Sequence[bytes]) -> list[Message]:
        out = []
        for frame in frames:
            for msg, _ in self._decoder.feed(frame):
                out.append(msg)
                self.log.append((self.sim.t, index, msg))
        return out

    def send_raw(self, data: bytes, index: int = 0) -> list[Message]:
        """Deliver a datagram to vehicle ``index`` now; returns its decoded replies."""
        replies, _ = self.sim.deliver(index, data)
        return self._decode(index, replies)

    def send(self, msg: Message, index: int = 0) -> list[Message]:
        """Encode ``msg`` as a MAVLink 2 frame from the GCS and deliver it."""
        return self.send_raw(self.encoder.encode(msg), index)

    def run(self, seconds: float) -> list[Record]:
        """Advance the simulation by ``seconds``; returns what the vehicles streamed."""
        start = len(self.log)
        end = self.sim.t + seconds
        while self.sim.t < end - 1e-9:
            for index, frame in self.sim.step_frame():
                self._decode(index, [frame])
        return self.log[start:]

    def run_until(
        self, pred: Callable[[Record], bool], timeout: float, step: float = 0.01
    ) -> Record:
        """Advance until a received record satisfies ``pred``; fails after ``timeout`` sim s."""
        end = self.sim.t + timeout
        while self.sim.t < end - 1e-9:
            for rec in self.run(step):
                if pred(rec):
                    return rec
        raise AssertionError(f"nothing matched within {timeout} s of simulation time")

    def run_while(self, seconds: float, each: Callable[[float], None], period: float) -> None:
        """Advance ``seconds``, calling ``each(t)`` every ``period`` s (to stream setpoints)."""
        end = self.sim.t + seconds
        while self.sim.t < end - 1e-9:
            each(self.sim.t)
            self.run(period)

    def command_replies(
        self, command: int, *params: float, index: int = 0, confirmation: int = 0, target: int = -1
    ) -> list[Message]:
        """COMMAND_LONG (unused params NaN) to vehicle ``index``; returns every reply."""
        p = [*params, *[NAN] * (7 - len(params))]
        sysid = self.sim.specs[index].sysid if target < 0 else target
        msg = mavlink.MAVLink_command_long_message(sysid, 1, command, confirmation, *p)
        return self.send(msg, index)

    def command(
        self, command: int, *params: float, index: int = 0, confirmation: int = 0, target: int = -1
    ) -> Message:
        """COMMAND_LONG (unused params NaN); returns its final COMMAND_ACK (PX4 answers a
        DO_SET_MODE twice: ACCEPTED at once, then the result)."""
        replies = self.command_replies(
            command, *params, index=index, confirmation=confirmation, target=target
        )
        return _ack_of(replies, command)

    def messages(self, kind: str, index: int | None = None, since: float = -1.0) -> list[Record]:
        """Received records of one message type (optionally one vehicle, after ``since`` s)."""
        return [
            r
            for r in self.log
            if r[2].get_type() == kind and (index is None or r[1] == index) and r[0] > since
        ]

    def texts(self, since: float = -1.0) -> list[str]:
        return [r[2].text for r in self.messages("STATUSTEXT", since=since)]

    def heartbeat(self, index: int = 0) -> Message:
        """The latest HEARTBEAT of vehicle ``index`` (advancing up to 1.1 s for a fresh one)."""
        t0 = self.sim.t
        rec = self.run_until(lambda r: r[2].get_type() == "HEARTBEAT" and r[1] == index, 1.1)
        assert rec[0] > t0
        return rec[2]


def _ack_of(replies: Sequence[Message], command: int) -> Message:
    acks = [m for m in replies if m.get_type() == "COMMAND_ACK" and m.command == command]
    if command == mavlink.MAV_CMD_DO_SET_MODE and len(acks) == 2:
        # PX4 answers DO_SET_MODE twice: ACCEPTED for the command, then the result
        assert acks[0].result == mavlink.MAV_RESULT_ACCEPTED
        acks = acks[1:]
    assert len(acks) == 1, f"expected one COMMAND_ACK for {command}, got {replies}"
    return acks[0]


def make_sim(
    flavour: str = "ardupilot",
    n: int = 1,
    *,
    grounds: Sequence[tuple[float, float, float]] | None = None,
    **options: float,
) -> Simulator:
    """A Simulator of ``n`` vehicles of one flavour, sysids 1..n, 2 m apart east-west."""
    grounds = grounds or [(0.0, 2.0 * i, 0.0) for i in range(n)]
    specs = [VehicleSpec(i + 1, g, flavour) for i, g in enumerate(grounds)]
    return Simulator(specs, DEFAULT_REFERENCE, options=Options(**options))


@pytest.fixture(params=["ardupilot", "px4"])
def flavour(request: pytest.FixtureRequest) -> str:
    return request.param


def start_sim(*args: str) -> subprocess.Popen[str]:
    """``python -m vehicle_sim ARGS`` as a subprocess (text stdout/stderr pipes) that gets
    SIGTERM if the test process dies (flights.fleets' parent-death hook): no orphans."""
    from flights.fleets import die_with_parent

    return subprocess.Popen(
        [PYTHON, "-m", "vehicle_sim", *args],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=die_with_parent,
    )


class GcsProcess:
    """``python -m gcs MISSION --listen udpin:127.0.0.1:0 ARGS`` as a subprocess (stdin
    and stdout closed, stderr a text pipe), started and waited for until it listens.

    ``port`` is the port it bound (the OS's choice, so no other socket can hold it);
    ``lines`` what it logged up to then. Raises AssertionError with its log if it
    exits first. Timeouts here are wall seconds on the reference machine (tests/pace.py).
    """

    def __init__(self, mission: Path | str, *args: str, timeout: float = 60.0) -> None:
        from flights.fleets import die_with_parent

        self.proc = subprocess.Popen(
            [PYTHON, "-m", "gcs", str(mission), "--listen", "udpin:127.0.0.1:0", *args],
            cwd=ROOT, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE, text=True, preexec_fn=die_with_parent,
        )  # fmt: skip
        self.lines: list[str] = []
        deadline = time.monotonic() + stretch(timeout)
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            self.lines.append(line)
            m = re.search(r"listening on udpin:127\.0\.0\.1:(\d+)", line)
            if m:
                self.port = int(m.group(1))
                return
            if time.monotonic() > deadline:
                break
        self.proc.kill()
        rest = self.proc.communicate()[1]
        raise AssertionError(f"the GCS never said where it listens:\n{''.join(self.lines)}{rest}")

    def wait_for(self, pattern: str, timeout: float = 60.0) -> re.Match[str]:
        """The first line logged (so far, or from now on) matching ``pattern``."""
        for line in self.lines:
            if m := re.search(pattern, line):
                return m
        end = time.monotonic() + stretch(timeout)
        assert self.proc.stderr is not None
        for line in iter(self.proc.stderr.readline, ""):
            self.lines.append(line)
            if m := re.search(pattern, line):
                return m
            if time.monotonic() > end:
                break
        raise AssertionError(f"the GCS never logged {pattern!r}:\n{''.join(self.lines)[-3000:]}")


#: What the CLI prints per vehicle once bound: where it listens (udpin), or where it
#: sends and the local address it sends from (udpout).
SOCKET_LINE = re.compile(
    r"vehicle_sim: sysid (\d+) (udpin|udpout):([\d.]+):(\d+)(?: from ([\d.]+):(\d+))?"
)


class SimProcess:
    """A ``python -m vehicle_sim ARGS`` subprocess, started and waited for.

    ``sockets`` is what it printed once bound, by sysid: (kind, (host, port))
    where the vehicle's own socket is (udpout: the address its datagrams come from).
    """

    def __init__(self, *args: str, count: int) -> None:
        self.proc = start_sim(*args)
        self.sockets: dict[int, tuple[str, Addr]] = {}
        self.output: list[str] = []
        self._buffer = b""
        end = time.monotonic() + stretch(30.0)
        try:
            while len(self.sockets) < count:
                line = self._line(end - time.monotonic())
                match = SOCKET_LINE.match(line)
                if match:
                    sysid, kind, host, port, _, from_port = match.groups()
                    if kind == "udpout":  # sends from a wildcard address: seen as loopback
                        host, port = "127.0.0.1", from_port
                    self.sockets[int(sysid)] = (kind, (host, int(port)))
        except BaseException:
            self.proc.kill()  # never leave a simulator behind a failed start
            self.proc.wait()
            raise

    def _line(self, timeout: float) -> str:
        """The next line of its stdout (read from the pipe itself: no buffering to hide lines)."""
        assert self.proc.stdout is not None
        fd = self.proc.stdout.fileno()
        end = time.monotonic() + timeout
        while b"\n" not in self._buffer:
            ready, _, _ = select.select([fd], [], [], max(end - time.monotonic(), 0.0))
            if not ready:
                raise AssertionError(f"vehicle_sim printed no socket lines: {self.output}")
            chunk = os.read(fd, 4096)
            if not chunk:
                raise AssertionError(f"vehicle_sim exited: {self.output} {self.proc.stderr.read()}")
            self._buffer += chunk
        raw, self._buffer = self._buffer.split(b"\n", 1)
        line = raw.decode() + "\n"
        self.output.append(line)
        return line

    def address(self, sysid: int) -> Addr:
        """Where vehicle ``sysid``'s socket is (its datagrams come from there)."""
        return self.sockets[sysid][1]

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 10.0) -> tuple[int, str, str]:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            out, err = self.proc.communicate(timeout=stretch(timeout))
        except subprocess.TimeoutExpired:
            self.proc.kill()
            out, err = self.proc.communicate()
        return self.proc.returncode, "".join(self.output) + self._buffer.decode() + out, err


# ---- the public tlogs -----------------------------------------------------------------------
def find_shared_tlogs() -> Path | None:
    """The folder of public tlogs the tests read (never copied into the project):
    $FORMATION_GCS_TLOGS, else ``../shared/tlogs`` beside this checkout, else the
    workplace's ``/work/shared/tlogs`` (a clean clone elsewhere still finds it)."""
    for candidate in (
        os.environ.get("FORMATION_GCS_TLOGS"),
        ROOT.parent / "shared" / "tlogs",
        Path("/work/shared/tlogs"),
    ):
        if candidate and (Path(candidate) / "README.md").is_file():
            return Path(candidate)
    return None


SHARED_TLOGS = find_shared_tlogs()
#: Mark for tests that need the public tlogs; they skip, saying why, where there are none.
needs_tlogs = pytest.mark.skipif(
    SHARED_TLOGS is None,
    reason="the public tlogs (../shared/tlogs or $FORMATION_GCS_TLOGS) are not on this machine",
)


# ---- the paper's figures ----------------------------------------------------------------------
PAPER_STRAIGHT = ("uniform", "accelerate forward", "decelerate", "hold")


def assert_paper_figures(f: dict) -> None:
    """The issue's figures for paper_table3.yaml, on a GCS summary's ``formation`` figures:
    formed within 0.3 m by 7 s and kept there, RMS <= 0.1 m on the straight legs and
    <= 0.3 m in the turn, never two vehicles within 0.5 m, and paper Fig. 11 in the right
    turn: the left (outer) followers faster than the leader, the right (inner) slower."""
    assert f["time_to_form"] is not None and f["time_to_form"] <= 7.0
    assert f["max_error_kept"] <= 0.3
    for p in f["phases"]:
        if p["label"] in PAPER_STRAIGHT:
            assert p["rms"] <= 0.1, p
        elif p["label"] == "turn":
            assert p["rms"] <= 0.3, p
    assert f["min_separation"]["distance"] >= 0.5
    turn = next(p for p in f["phases"] if p["label"] == "turn")["mean_speed"]
    outer = [turn["follower1"], turn["follower2"]]  # slots right < 0
    inner = [turn["follower3"], turn["follower4"]]  # slots right > 0
    assert min(outer) > turn["leader"] > max(inner)
    assert turn["follower2"] > turn["follower1"] and turn["follower4"] < turn["follower3"]


def setpoints(path, src=255):
    """SET_POSITION_TARGET_LOCAL_NED a tlog holds from ``src``: {target: [(usec, vx, vy, vz)]}."""
    decoder = FrameDecoder()
    out = {}
    for rec in read_tlog(path):
        for msg, _ in decoder.feed(rec.frame):
            if msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED" and msg.get_srcSystem() == src:
                out.setdefault(msg.target_system, []).append((rec.usec, msg.vx, msg.vy, msg.vz))
    return {k: np.array(v) for k, v in out.items()}
