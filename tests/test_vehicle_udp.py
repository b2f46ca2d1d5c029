"""The real command line, ``python -m vehicle_sim``, as a subprocess over loopback UDP.

The ground station here is a plain socket on a free port; everything it
checks about timing comes from the vehicles' own ``time_boot_ms`` (the
simulator runs at ``--speedup``); wall-clock timeouts are only guards.
"""

from __future__ import annotations

import asyncio
import os
import random
import signal
import socket
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
from conftest import GCS_COMPID, GCS_SYSID, NAN, PYTHON, ROOT, SimProcess, start_sim
from pace import live, stretch

from mission import geo
from mission.connection import Connection
from mission.geo import Geodetic
from mission.loader import load_mission
from mission.model import DEFAULT_REFERENCE
from mission.wire import FrameDecoder, FrameEncoder, Message, mavlink
from vehicle_sim.__main__ import parser
from vehicle_sim.simulator import MAX_CATCH_UP, Simulator, VehicleSpec

M = mavlink
Addr = tuple[str, int]


class UdpGcs:
    """A ground-station socket on 127.0.0.1 (a free port), blocking with timeouts."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.port: int = self.sock.getsockname()[1]
        self._encoder = FrameEncoder(GCS_SYSID, GCS_COMPID)
        self._decoder = FrameDecoder()

    def close(self) -> None:
        self.sock.close()

    def send(self, msg: Message, addr: Addr) -> None:
        self.sock.sendto(self._encoder.encode(msg), addr)

    def command(self, addr: Addr, sysid: int, command: int, *params: float) -> None:
        p = [*params, *[NAN] * (7 - len(params))]
        self.send(M.MAVLink_command_long_message(sysid, 1, command, 0, *p), addr)

    def receive(self, timeout: float) -> Iterator[tuple[Message, Addr]]:
        """Decoded messages and their source address, until ``timeout`` s of wall time."""
        end = time.monotonic() + timeout
        while (left := end - time.monotonic()) > 0:
            self.sock.settimeout(left)
            try:
                data, addr = self.sock.recvfrom(65535)
            except TimeoutError:
                return
            for msg, _ in self._decoder.feed(data):
                yield msg, addr

    def wait_for(
        self, pred: Callable[[Message], bool], timeout: float = 10.0
    ) -> tuple[Message, Addr]:
        for msg, addr in self.receive(timeout):
            if pred(msg):
                return msg, addr
        raise AssertionError(f"no matching message within {timeout} s")

    def collect(self, pred: Callable[[Message], bool], count: int, timeout: float = 10.0):
        got = []
        for msg, addr in self.receive(timeout):
            if pred(msg):
                got.append((msg, addr))
                if len(got) == count:
                    return got
        raise AssertionError(f"only {len(got)} of {count} messages within {timeout} s")


def is_(kind: str, sysid: int | None = None) -> Callable[[Message], bool]:
    return lambda m: m.get_type() == kind and (sysid is None or m.get_srcSystem() == sysid)


def ack_for(command: int, sysid: int | None = None) -> Callable[[Message], bool]:
    return lambda m: is_("COMMAND_ACK", sysid)(m) and m.command == command


@pytest.fixture
def gcs() -> Iterator[UdpGcs]:
    g = UdpGcs()
    yield g
    g.close()


@pytest.fixture
def sims() -> Iterator[list[SimProcess]]:
    """Simulators started by a test; stopped (and killed if need be) afterwards."""
    started: list[SimProcess] = []
    yield started
    for sim in started:
        if sim.proc.poll() is None:
            sim.stop(timeout=5.0)


def launch(sims: list[SimProcess], *args: str, count: int = 1) -> SimProcess:
    sim = SimProcess(*args, count=count)
    sims.append(sim)
    return sim


# ---- links --------------------------------------------------------------------------------------
def test_udpout_sends_to_the_gcs_and_answers_it(flavour, gcs, sims):
    speed = live(10)
    launch(
        sims,
        "--flavour",
        flavour,
        "--connect",
        f"udpout:127.0.0.1:{gcs.port}",
        "--speedup",
        f"{speed:g}",
        "--estimate-delay",
        "1",
    )
    hb, addr = gcs.wait_for(is_("HEARTBEAT"))
    assert (hb.get_srcSystem(), hb.get_srcComponent()) == (1, 1)
    assert hb.autopilot == {"ardupilot": 3, "px4": 12}[flavour]
    gcs.command(addr, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 32, 100_000)  # 10 Hz
    ack, _ = gcs.wait_for(ack_for(M.MAV_CMD_SET_MESSAGE_INTERVAL))
    assert ack.result == M.MAV_RESULT_ACCEPTED
    wall0 = time.monotonic()
    got = gcs.collect(is_("LOCAL_POSITION_NED"), 40)
    wall = time.monotonic() - wall0
    boot = np.array([m.time_boot_ms for m, _ in got]) / 1000.0
    assert np.allclose(np.diff(boot[1:]), 0.1, atol=1e-3), "exact 10 Hz on the vehicle's clock"
    # 4 s of simulation in 4 / speed s of wall time (twice that, or 2 s, at most)
    assert boot[-1] - boot[0] > 3.5 and wall < max(2.0, 2.0 * 4.0 / speed)


def test_udpin_listens_and_answers_whoever_talks_to_it(flavour, gcs, sims):
    sim = launch(sims, "--flavour", flavour, "--connect", "udpin:127.0.0.1:0", "--speedup", "5")
    kind, addr = sim.sockets[1]
    assert kind == "udpin" and addr[1] > 0
    gcs.command(addr, 1, M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    answer = gcs.collect(lambda m: m.get_type() in ("COMMAND_ACK", "AUTOPILOT_VERSION"), 2)
    assert {m.get_type() for m, _ in answer} == {"COMMAND_ACK", "AUTOPILOT_VERSION"}
    assert all(source == addr and m.get_srcSystem() == 1 for m, source in answer)
    # from now on it streams to us: heartbeats at 1 Hz of its clock
    gcs.collect(is_("HEARTBEAT", 1), 3, timeout=5.0)


def test_five_vehicles_with_distinct_sysids_each_from_its_own_socket(gcs, sims):
    sim = launch(
        sims,
        "--count",
        "5",
        "--sysid",
        "10",
        "--flavour",
        "px4",
        "--connect",
        f"udpout:127.0.0.1:{gcs.port}",
        "--speedup",
        "5",
        count=5,
    )
    sources: dict[int, Addr] = {}
    for msg, addr in gcs.receive(10.0):
        if msg.get_type() == "HEARTBEAT":
            assert sources.setdefault(msg.get_srcSystem(), addr) == addr, "one socket each"
            if len(sources) == 5:
                break
    assert sorted(sources) == [10, 11, 12, 13, 14]
    assert len(set(sources.values())) == 5
    assert {sim.address(s)[1] for s in sources} == {a[1] for a in sources.values()}
    for sysid, addr in sources.items():
        gcs.command(addr, sysid, M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
        ack, source = gcs.wait_for(ack_for(M.MAV_CMD_REQUEST_MESSAGE))
        assert (ack.get_srcSystem(), source) == (sysid, addr)
    # a command for vehicle 11 sent to vehicle 10's socket is not vehicle 10's to answer
    gcs.command(sources[10], 11, M.MAV_CMD_USER_1)
    assert not [m for m, _ in gcs.receive(1.0) if ack_for(M.MAV_CMD_USER_1)(m)]


def test_udpin_on_port_0_gives_each_vehicle_a_free_port(gcs, sims):
    sim = launch(sims, "--count", "3", "--connect", "udpin:127.0.0.1:0", "--speedup", "5", count=3)
    ports = {sim.address(s)[1] for s in (1, 2, 3)}
    assert len(ports) == 3 and 0 not in ports
    for sysid in (1, 2, 3):
        gcs.command(sim.address(sysid), sysid, M.MAV_CMD_REQUEST_MESSAGE, 148)
        gcs.wait_for(ack_for(M.MAV_CMD_REQUEST_MESSAGE, sysid))


def test_mission_places_vehicles_at_the_table3_starts(gcs, sims):
    path = ROOT / "mission" / "paper_table3.yaml"
    mission = load_mission(path)
    reference = mission.reference or DEFAULT_REFERENCE
    starts = {v.sysid: v.start for v in mission.vehicles}
    assert starts == {  # Table 3 as DESIGN reads it
        1: (0, 0, -3),
        2: (3, -2, -3),
        3: (-2, -1, -3),
        4: (-1, -2, -3),
        5: (-4, -1, -3),
    }
    sim = launch(
        sims,
        "--mission",
        str(path),
        "--connect",
        f"udpout:127.0.0.1:{gcs.port}",
        "--speedup",
        "10",
        "--estimate-delay",
        "0.5",
        count=5,
    )
    assert sorted(sim.sockets) == [1, 2, 3, 4, 5]
    positions: dict[int, Message] = {}
    for sysid in starts:
        gcs.command(sim.address(sysid), sysid, M.MAV_CMD_REQUEST_MESSAGE, 33)
    for msg, _ in gcs.receive(10.0):
        if msg.get_type() == "GLOBAL_POSITION_INT":
            positions[msg.get_srcSystem()] = msg
            if len(positions) == 5:
                break
        elif msg.get_type() == "COMMAND_ACK" and msg.result != M.MAV_RESULT_ACCEPTED:
            # asked before its estimate was ready: ask again
            gcs.command(sim.address(msg.get_srcSystem()), msg.get_srcSystem(), 512, 33)
    assert sorted(positions) == [1, 2, 3, 4, 5]
    for sysid, gpi in positions.items():
        ned = geo.ned_of(reference, Geodetic.from_mavlink(gpi.lat, gpi.lon, gpi.alt))
        north, east, _ = starts[sysid]
        assert ned == pytest.approx([north, east, 0.0], abs=0.02), sysid  # on the ground below
        assert gpi.relative_alt == 0


# ---- process ------------------------------------------------------------------------------------
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_signals_stop_it_cleanly_and_quickly(sig, gcs, sims):
    sim = launch(
        sims, "--count", "2", "--connect", f"udpout:127.0.0.1:{gcs.port}", "--speedup", "5", count=2
    )
    gcs.wait_for(is_("HEARTBEAT"))
    wall0 = time.monotonic()
    code, out, err = sim.stop(sig)
    assert code == 0, err
    assert time.monotonic() - wall0 < stretch(3.0)
    assert "stopped at t =" in out
    assert "Traceback" not in err


def test_sigterm_while_starting_up_is_clean():
    proc = start_sim("--count", "3", "--speedup", "5")
    time.sleep(0.3)  # still importing / compiling
    proc.send_signal(signal.SIGTERM)
    # Python runs the handler between bytecodes: inside numba's compile (a C call, many
    # seconds with a cold cache on a busy CI machine) the exit waits for it to return
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    assert "Traceback" not in err


def test_help_documents_every_option():
    out = subprocess.run(
        [PYTHON, "-m", "vehicle_sim", "--help"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=30,
        check=True,
    ).stdout
    for action in parser()._actions:
        for option in action.option_strings:
            assert option in out
        if action.help and action.dest != "help":
            words = action.help.split()[:3]
            assert " ".join(words) in " ".join(out.split()), action.dest
    for word in ("ardupilot", "px4", "udpin", "udpout", "SIGTERM", "SIGINT", "sysid", "+"):
        assert word in out


@pytest.mark.parametrize(
    ("args", "complaint"),
    [
        (["--connect", "tcp:127.0.0.1:5760"], "udpin or udpout"),
        (["--connect", "nonsense"], "--connect"),
        (["--speedup", "0"], "--speedup"),
        (["--count", "0"], "sysid"),
        (["--sysid", "250", "--count", "10"], "sysid"),
        (["--mission", "no/such/file.yaml"], "no/such/file.yaml"),
        (["--flavour", "inav"], "flavour"),
    ],
)
def test_bad_arguments_are_refused_with_a_message(args, complaint):
    run = subprocess.run(
        [PYTHON, "-m", "vehicle_sim", *args], cwd=ROOT, capture_output=True, text=True, timeout=30
    )
    assert run.returncode == 2
    assert complaint in run.stderr
    assert "Traceback" not in run.stderr


# ---- hostile input ------------------------------------------------------------------------------
def test_a_flood_of_garbage_datagrams_does_not_stop_it(gcs, sims):
    sim = launch(sims, "--connect", "udpin:127.0.0.1:0", "--speedup", "5")
    addr = sim.address(1)
    rng = random.Random(1)
    enc = M.MAVLink(None, GCS_SYSID, GCS_COMPID)
    real = bytes(M.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(enc))
    for i in range(3000):
        kind = i % 4
        if kind == 0:
            data = os.urandom(rng.randint(0, 1400))
        elif kind == 1:  # frame-like: a real STX, random header and body
            data = bytes([rng.choice((0xFD, 0xFE))]) + os.urandom(rng.randint(5, 300))
        elif kind == 2:  # a real frame with one bit flipped
            flipped = bytearray(real)
            bit = rng.randrange(8, 8 * len(real))
            flipped[bit // 8] ^= 1 << (bit % 8)
            data = bytes(flipped)
        else:  # oversized (over wire.MAX_DATAGRAM_BYTES)
            data = os.urandom(rng.randint(4097, 9000))
        gcs.sock.sendto(data, addr)
    assert sim.proc.poll() is None
    # the flood may still fill its socket buffer (the kernel then drops datagrams, ours
    # too): ask the way a GCS does, again every second until answered
    for _ in range(10):
        gcs.command(addr, 1, M.MAV_CMD_REQUEST_MESSAGE, 148)
        answer = [m for m, _ in gcs.receive(1.0) if ack_for(M.MAV_CMD_REQUEST_MESSAGE, 1)(m)]
        if answer:
            break
    assert answer and answer[0].result == M.MAV_RESULT_ACCEPTED
    gcs.collect(is_("HEARTBEAT", 1), 2, timeout=5.0)  # still streaming
    code, _, err = sim.stop()
    assert code == 0 and "Traceback" not in err


def test_scripts_sim_is_the_same_command_line():
    text = (ROOT / "scripts" / "sim").read_text()
    assert "-m vehicle_sim" in text and '"$@"' in text
    assert os.access(ROOT / "scripts" / "sim", os.X_OK)
    assert Path(ROOT / "scripts" / "_bootstrap.sh").exists()


# ---- the clock ----------------------------------------------------------------------------------
def test_a_starved_simulator_lets_the_lost_time_go_as_sitl_does(gcs):
    """A live simulator held up for 0.5 s (a machine with no CPU to give) catches up at most
    MAX_CATCH_UP (0.1 s, as ArduPilot's SITL keeps at most 0.1 s of sleep debt) and runs on
    from there, slower than real time: no burst of old frames races out to its ground
    station, and its clock (time_boot_ms) stays behind the wall clock by the time let go."""
    spec = VehicleSpec(
        1, (0.0, 0.0, 0.0), connection=Connection("udpout", host="127.0.0.1", port=gcs.port)
    )
    sim = Simulator([spec], DEFAULT_REFERENCE)
    step_frame = sim.step_frame

    def held_up_once() -> list[tuple[int, bytes]]:
        if sim._frames == 100:  # 1 s in
            time.sleep(0.5)
        return step_frame()

    sim.step_frame = held_up_once
    flying = threading.Thread(target=asyncio.run, args=(sim.run(duration=2.5),))
    flying.start()
    t0 = time.monotonic()
    _, addr = gcs.wait_for(is_("HEARTBEAT"), timeout=stretch(3.0))
    gcs.command(addr, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 30, 20_000)  # ATTITUDE at 50 Hz
    lags = []  # (wall s, wall s minus the vehicle's time_boot_ms)
    for msg, _ in gcs.receive(stretch(6.0)):
        if msg.get_type() == "ATTITUDE":
            now = time.monotonic() - t0
            lags.append((now, now - msg.time_boot_ms / 1000.0))
        if not flying.is_alive():
            break
    flying.join(stretch(5.0))
    assert sim.lag.max <= MAX_CATCH_UP + 1e-9
    assert sim.lag.slipped == pytest.approx(0.4, abs=0.1)
    lag = np.array(lags)
    before = np.min(lag[(lag[:, 0] > 0.2) & (lag[:, 0] < 0.9), 1])
    after = np.min(lag[lag[:, 0] > 2.0, 1])
    assert after - before == pytest.approx(sim.lag.slipped, abs=0.05)
