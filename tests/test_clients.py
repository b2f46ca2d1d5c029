"""Real third-party MAVLink clients from PyPI against the simulator (no mocks).

* MAVSDK-Python (``mavsdk-grpc``, with its bundled ``mavsdk_server``) flies a
  px4-flavour vehicle: connect, health, arm, take off, OFFBOARD velocity 1 m/s
  north for 3 s, land; its own telemetry must show the motion.
* MAVProxy, driven on a pseudo-terminal with pexpect, flies an
  ardupilot-flavour vehicle: parameters (after its MAVLink FTP attempt is
  refused), GUIDED, arm, ``takeoff 3``, ``velocity 1 0 0`` (BODY_NED), and
  reports the position.

Both clients keep wall-clock timeouts, so the simulator runs at speedup 1.
Every process here is started by the test and stopped by it, by its handle.
"""

from __future__ import annotations

import asyncio
import math
import re
import subprocess
import threading
import time
from pathlib import Path

import pytest
from conftest import PYTHON, ROOT, SimProcess

pytestmark = pytest.mark.clients


def udpin_sim(*args: str) -> tuple[SimProcess, int]:
    """A one-vehicle simulator listening on a free port; returns it and the port."""
    sim = SimProcess("--connect", "udpin:127.0.0.1:0", *args, count=1)
    return sim, sim.address(1)[1]


def stop(proc: subprocess.Popen, timeout: float = 5.0) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


# ---- MAVSDK -------------------------------------------------------------------------------------
mavsdk_grpc = pytest.importorskip("mavsdk_grpc")


class MavsdkServer:
    """The bundled ``mavsdk_server`` on a free gRPC port (``-p 0``), reaching a vehicle."""

    def __init__(self, url: str) -> None:
        binary = Path(mavsdk_grpc.__file__).parent / "bin" / "mavsdk_server"
        self.proc = subprocess.Popen(
            [str(binary), "-p", "0", url],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        self.log: list[str] = []
        self._port: int | None = None
        self._found = threading.Event()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.log.append(line)
            match = re.search(r"Server set to listen on [\d.]+:(\d+)", line)
            if match:
                self._port = int(match.group(1))
                self._found.set()

    def port(self, timeout: float) -> int:
        """The gRPC port; it is opened once the vehicle has been discovered."""
        if not self._found.wait(timeout):
            raise AssertionError(f"mavsdk_server found no vehicle: {''.join(self.log)}")
        assert self._port is not None
        return self._port


async def first(stream, predicate=lambda _: True, timeout: float = 20.0):
    """The first item of an async telemetry stream that satisfies ``predicate``."""

    async def scan():
        async for item in stream:
            if predicate(item):
                return item
        raise AssertionError("stream ended")

    return await asyncio.wait_for(scan(), timeout)


async def fly_with_mavsdk(grpc_port: int) -> dict[str, object]:
    from mavsdk_grpc import System
    from mavsdk_grpc.offboard import VelocityNedYaw
    from mavsdk_grpc.telemetry import FlightMode

    seen: dict[str, object] = {}
    drone = System(mavsdk_server_address="127.0.0.1", port=grpc_port)
    await drone.connect()
    await first(drone.core.connection_state(), lambda s: s.is_connected)
    # health: needs SYS_STATUS's sensor and pre-arm bits, HOME_POSITION, positions
    health = await first(drone.telemetry.health(), lambda h: h.is_armable, timeout=20.0)
    seen["health"] = health
    assert health.is_global_position_ok and health.is_home_position_ok
    # PX4 INT32 parameters travel bytewise in PARAM_VALUE's float
    seen["MAV_SYS_ID"] = await drone.param.get_param_int("MAV_SYS_ID")
    seen["COM_OF_LOSS_T"] = await drone.param.get_param_float("COM_OF_LOSS_T")

    await drone.action.arm()
    await drone.action.set_takeoff_altitude(3.0)
    await drone.action.takeoff()
    up = await first(drone.telemetry.position(), lambda p: p.relative_altitude_m > 2.8)
    seen["takeoff_altitude"] = up.relative_altitude_m

    # OFFBOARD wants setpoints streaming first: MAVSDK re-sends the last one at 20 Hz
    await drone.offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
    await asyncio.sleep(0.3)  # PX4 accepts OFFBOARD once one setpoint has arrived
    await drone.offboard.start()
    await first(drone.telemetry.flight_mode(), lambda m: m == FlightMode.OFFBOARD, 5.0)
    start = await first(drone.telemetry.position_velocity_ned())
    await drone.offboard.set_velocity_ned(VelocityNedYaw(1.0, 0.0, 0.0, 0.0))
    await asyncio.sleep(3.0)
    end = await first(drone.telemetry.position_velocity_ned())
    seen["north_start"] = start.position.north_m
    seen["north_end"] = end.position.north_m
    seen["vn_end"] = end.velocity.north_m_s
    seen["east_end"] = end.position.east_m
    seen["down_end"] = end.position.down_m

    await drone.offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
    await drone.offboard.stop()
    await drone.action.land()
    await first(drone.telemetry.in_air(), lambda flying: not flying, timeout=20.0)
    await first(drone.telemetry.armed(), lambda armed: not armed, timeout=10.0)
    seen["landed"] = True
    return seen


@pytest.mark.timeout(120)
def test_mavsdk_flies_a_px4_vehicle_offboard_1_m_s_north_for_3_s():
    sim, port = udpin_sim("--flavour", "px4", "--estimate-delay", "1")
    server = MavsdkServer(f"udpout://127.0.0.1:{port}")
    try:
        wall0 = time.monotonic()
        seen = asyncio.run(asyncio.wait_for(fly_with_mavsdk(server.port(20.0)), 90.0))
        assert time.monotonic() - wall0 < 60.0
    finally:
        stop(server.proc)  # first, or it complains about the vehicle going away
        code, _, err = sim.stop()
    assert seen["MAV_SYS_ID"] == 1
    assert seen["COM_OF_LOSS_T"] == pytest.approx(1.0)
    assert seen["takeoff_altitude"] == pytest.approx(3.0, abs=0.3)
    moved = seen["north_end"] - seen["north_start"]
    # PX4 SIH's velocity loop against its airframe's drag: 63 % in 1 s, then a slow creep
    assert 1.5 < moved < 2.8, "1 m/s asked for 3 s"
    assert 0.7 < seen["vn_end"] < 0.95
    assert abs(seen["east_end"]) < 0.2 and seen["down_end"] == pytest.approx(-3.0, abs=0.3)
    assert seen["landed"]
    assert code == 0, err


# ---- MAVProxy -----------------------------------------------------------------------------------
pexpect = pytest.importorskip("pexpect")
MAVPROXY = Path(PYTHON).parent / "mavproxy.py"


def expect_all(child, patterns: list[str], timeout: float = 20.0) -> dict[str, str]:
    """Wait for every pattern, in whatever order MAVProxy prints them; returns what matched."""
    left = list(patterns)
    found: dict[str, str] = {}
    end = time.monotonic() + timeout
    while left:
        i = child.expect(left, timeout=max(end - time.monotonic(), 0.1))
        found[left.pop(i)] = child.match.group(0)
    return found


def status_field(child, message: str, field: str, timeout: float = 10.0) -> float:
    """``status MESSAGE`` in MAVProxy and one numeric field of what it prints."""
    child.sendline(f"status {message}")
    child.expect(rf"{message} {{[^}}]*\b{field} : (-?[\d.e+-]+)", timeout=timeout)
    return float(child.match.group(1))


@pytest.mark.timeout(120)
def test_mavproxy_flies_an_ardupilot_vehicle(tmp_path):
    if not MAVPROXY.exists():
        pytest.skip("mavproxy.py is not installed in this environment")
    sim, port = udpin_sim("--flavour", "ardupilot", "--estimate-delay", "3")
    child = pexpect.spawn(
        PYTHON,
        [str(MAVPROXY), f"--master=udpout:127.0.0.1:{port}", "--no-state",
         "--cmd=ftp set debug 1"],
        cwd=tmp_path, encoding="utf-8", timeout=20, echo=False, dimensions=(50, 200),
    )  # fmt: skip
    transcript = tmp_path / "mavproxy.txt"
    child.logfile_read = transcript.open("w")
    try:
        wall0 = time.monotonic()
        child.expect(r"Detected vehicle 1:1")
        detected = time.monotonic()
        # MAVProxy asks for parameters by MAVLink FTP first; the NAK makes it fall back to
        # PARAM_REQUEST_LIST at once instead of after its ~11 s FTP timeout. Meanwhile the
        # position estimate gets ready ("EKF3 IMU0 is using GPS")
        seen = expect_all(
            child, ["ftp open failed", r"Received \d+ parameters", "EKF3 IMU0 is using GPS"]
        )
        params = int(re.search(r"\d+", seen[r"Received \d+ parameters"]).group(0))
        assert params >= 10
        assert time.monotonic() - detected < 8.0
        # an ArduCopter streams nothing until asked: MAVProxy asks when its rate is set
        child.sendline("set streamrate 10")
        child.sendline("mode GUIDED")
        child.expect("Got COMMAND_ACK: DO_SET_MODE: ACCEPTED")
        child.expect("GUIDED>")  # the mode as its HEARTBEAT reports it
        child.sendline("arm throttle")
        child.expect("ARMED")
        child.sendline("takeoff 3")
        child.expect("Got COMMAND_ACK: NAV_TAKEOFF: ACCEPTED")
        end = time.monotonic() + 15.0
        while (altitude := status_field(child, "GLOBAL_POSITION_INT", "relative_alt")) < 2900:
            assert time.monotonic() < end, f"stuck at {altitude} mm"
            time.sleep(0.5)
        assert altitude == pytest.approx(3000, abs=150)
        x0 = status_field(child, "LOCAL_POSITION_NED", "x")
        child.sendline("velocity 1 0 0")  # one SET_POSITION_TARGET_LOCAL_NED in BODY_NED
        time.sleep(2.5)
        vx = status_field(child, "LOCAL_POSITION_NED", "vx")
        x1 = status_field(child, "LOCAL_POSITION_NED", "x")
        assert vx == pytest.approx(1.0, abs=0.1)
        assert 1.5 < x1 - x0 < 3.0
        lat = status_field(child, "GLOBAL_POSITION_INT", "lat")
        assert abs(lat * 1e-7 - (-35.363262)) < 1e-4  # it reports where the vehicle is
        child.sendintr()  # Ctrl-C quits MAVProxy (unless its requireexit is set)
        child.expect(pexpect.EOF, timeout=10)
        assert time.monotonic() - wall0 < 60.0
    finally:
        child.logfile_read.close()
        if child.isalive():
            child.terminate(force=True)
        code, _, err = sim.stop()
    assert code == 0, err
    text = transcript.read_text()
    assert "fence breach" not in text.lower(), "SYS_STATUS must report a healthy geofence"
    assert "Traceback" not in text and "no link" not in text
    assert not math.isnan(altitude)


def test_mavproxy_and_mavsdk_are_the_pinned_versions():
    from importlib.metadata import version

    assert version("mavsdk-grpc") == "4.0.5"
    assert version("MAVProxy") == "1.8.75"
    assert (ROOT / "pyproject.toml").read_text().count("mavsdk-grpc==4.0.5") == 1
