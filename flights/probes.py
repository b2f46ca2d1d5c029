"""The same probes on any vehicle: what a ground station meets, measured over MAVLink.

``bench/fidelity.py`` runs them on our simulator and on the real stacks
(ArduCopter SITL, PX4 SIH) and prints the figures side by side; the tests
check our simulator's against the real stacks' recorded ones. Each probe
starts one fresh vehicle (flights/fleets.py) and talks to it through a small
blocking client (a UDP socket, mission.wire's framing): no GCS code is
involved, so the probes measure the vehicle, not our ground station.

Probes:

* ``protocol``: which messages stream before any request, the boot mode,
  arming before the position estimate is ready, entering the setpoint mode
  (GUIDED / OFFBOARD) with and without a recent setpoint, NAV_TAKEOFF's
  acknowledgement, altitude (param7 NaN for PX4: MIS_TAKEOFF_ALT) and time;
* ``velocity_step``: from a 3 m hover, a 0→2 m/s north velocity setpoint for
  8 s, then zero: 63 % time, 10–90 % rise, overshoot, peak acceleration,
  speed after 2 s and 8 s, stop distance and pull-back;
* ``setpoint_loss``: 1 m/s north, then silence: how long the velocity is kept,
  what the vehicle does after (mode, speed), and the same for a moving
  position + velocity target.

Times are the vehicle's own (``time_boot_ms``), in flight seconds.
"""

from __future__ import annotations

import math
import socket
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from flights.fleets import ROOT, make_fleet
from mission.loader import load_mission
from mission.wire import FrameDecoder, FrameEncoder, Message, mavlink

ONE_VEHICLE = ROOT / "mission" / "single_vehicle.yaml"
GUIDED = {"ardupilot": 4, "px4": 6 << 16}
PX4_LOITER = (4 << 16) | (3 << 24)
IGNORE_POS, IGNORE_VEL, IGNORE_ACC = 0b111, 0b111 << 3, 0b111 << 6
IGNORE_YAW = 1 << 10


class ProbeError(RuntimeError):
    """A probe could not bring its vehicle to the state it needs."""


@dataclass
class Sample:
    t: float  # vehicle time, s
    pos: np.ndarray
    vel: np.ndarray


@dataclass
class Client:
    """A blocking MAVLink client on one UDP port; the vehicle's address is learned."""

    port: int
    speedup: float = 1.0
    sock: socket.socket = field(init=False)
    peer: tuple[str, int] | None = None
    flavour: str | None = None
    heartbeat: Message | None = None
    samples: list[Sample] = field(default_factory=list)
    seen: dict[str, int] = field(default_factory=dict)
    texts: list[str] = field(default_factory=list)
    acks: list[Message] = field(default_factory=list)
    sysid: int = 1

    def __post_init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", self.port))
        self.sock.settimeout(0.02)
        self._dec = FrameDecoder()
        self._enc = FrameEncoder(255, mavlink.MAV_COMP_ID_MISSIONPLANNER)

    def close(self) -> None:
        self.sock.close()

    @property
    def t(self) -> float:
        """The vehicle's time of its newest position sample, s."""
        return self.samples[-1].t if self.samples else 0.0

    def pump(self, wall: float) -> None:
        """Receive for ``wall`` seconds of wall time."""
        end = time.monotonic() + wall
        while True:
            try:
                data, addr = self.sock.recvfrom(65536)
            except TimeoutError:
                data = None
            if data:
                for msg, _ in self._dec.feed(data):
                    if msg.get_srcComponent() != 1:
                        continue
                    self.peer = addr
                    self.sysid = msg.get_srcSystem()
                    self._take(msg)
            if time.monotonic() >= end:
                return

    def _take(self, msg: Message) -> None:
        kind = msg.get_type()
        self.seen[kind] = self.seen.get(kind, 0) + 1
        if kind == "HEARTBEAT" and msg.type != mavlink.MAV_TYPE_GCS:
            self.heartbeat = msg
            self.flavour = {3: "ardupilot", 12: "px4"}.get(msg.autopilot, "other")
        elif kind == "LOCAL_POSITION_NED":
            self.samples.append(
                Sample(msg.time_boot_ms / 1000.0, np.array([msg.x, msg.y, msg.z]),
                       np.array([msg.vx, msg.vy, msg.vz]))
            )  # fmt: skip
        elif kind == "STATUSTEXT":
            self.texts.append(msg.text)
        elif kind == "COMMAND_ACK":
            self.acks.append(msg)

    def send(self, msg: Message) -> None:
        if self.peer is not None:
            self.sock.sendto(self._enc.encode(msg), self.peer)

    def wait(self, pred, flight_seconds: float, what: str) -> None:
        """Receive until ``pred()``; ProbeError after ``flight_seconds`` of flight time."""
        end = time.monotonic() + flight_seconds / self.speedup
        while not pred():
            if time.monotonic() > end:
                raise ProbeError(f"timed out waiting for {what}")
            self.pump(0.02)

    def command(self, cmd: int, *params: float, wait: float = 3.0) -> int | None:
        """COMMAND_LONG; the first final COMMAND_ACK's result (None without one)."""
        p = [*params, *[0.0] * (7 - len(params))]
        start = len(self.acks)
        self.send(mavlink.MAVLink_command_long_message(self.sysid, 1, cmd, 0, *p))
        end = time.monotonic() + wait / self.speedup
        while time.monotonic() < end:
            self.pump(0.02)
            for ack in self.acks[start:]:
                if ack.command == cmd and ack.result != mavlink.MAV_RESULT_IN_PROGRESS:
                    return ack.result
        return None

    def acks_for(self, cmd: int, since: int) -> list[int]:
        return [a.result for a in self.acks[since:] if a.command == cmd]

    def interval(self, msg_id: int, hz: float) -> None:
        self.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / hz)

    def mode(self) -> int | None:
        return self.heartbeat.custom_mode if self.heartbeat is not None else None

    def armed(self) -> bool:
        return bool(self.heartbeat and self.heartbeat.base_mode & 128)

    def set_mode(self, custom: int) -> int | None:
        if self.flavour == "px4":
            return self.command(mavlink.MAV_CMD_DO_SET_MODE, 1, custom >> 16 & 0xFF,
                                custom >> 24 & 0xFF)  # fmt: skip
        return self.command(mavlink.MAV_CMD_DO_SET_MODE, 1, custom)

    def setpoint(self, pos=None, vel=None) -> None:
        """SET_POSITION_TARGET_LOCAL_NED: a position and/or velocity (NED), yaw rate 0."""
        mask = IGNORE_ACC | IGNORE_YAW
        if pos is None:
            mask |= IGNORE_POS
        if vel is None:
            mask |= IGNORE_VEL
        p = (0.0, 0.0, 0.0) if pos is None else tuple(float(x) for x in pos)
        v = (0.0, 0.0, 0.0) if vel is None else tuple(float(x) for x in vel)
        ms = int(self.t * 1000) & 0xFFFFFFFF
        self.send(
            mavlink.MAVLink_set_position_target_local_ned_message(
                ms, self.sysid, 1, mavlink.MAV_FRAME_LOCAL_NED, mask, *p, *v, 0, 0, 0, 0, 0
            )
        )

    def stream(self, flight_seconds: float, pos=None, vel=None, rate: float = 20.0) -> None:
        """Send one setpoint at ``rate`` Hz (flight time) for ``flight_seconds``."""
        end = self.t + flight_seconds
        while self.t < end:
            self.setpoint(pos, vel)
            self.pump(1.0 / rate / self.speedup)


class Vehicle:
    """One fresh vehicle of a kind, and a client talking to it."""

    def __init__(self, kind: str, workdir: Path, speedup: float, flavour: str = "ardupilot"):
        mission = load_mission(ONE_VEHICLE)
        self.fleet = make_fleet(kind, mission, ONE_VEHICLE, speedup=speedup, workdir=workdir,
                                flavour=flavour)  # fmt: skip
        port = int(self.fleet.start()[0].rsplit(":", 1)[1])
        self.client = Client(port, speedup)

    def close(self) -> None:
        self.client.close()
        self.fleet.stop()

    def __enter__(self) -> Client:
        return self.client

    def __exit__(self, *exc) -> None:
        self.close()


def connect(c: Client, rate: float = 50.0) -> None:
    c.wait(lambda: c.heartbeat is not None, 60.0, "a HEARTBEAT")
    for msg_id, hz in ((mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, rate),
                       (mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 5.0)):  # fmt: skip
        c.interval(msg_id, hz)


def arm(c: Client, timeout: float = 120.0) -> list[int]:
    """Arm, retrying every 2 s until accepted; returns the results seen."""
    results = []
    end = time.monotonic() + timeout / c.speedup
    while not c.armed():
        if time.monotonic() > end:
            raise ProbeError(f"not armed after {timeout} s: {results} {c.texts[-3:]}")
        results.append(c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1))
        c.pump(0.5 / c.speedup)
    return results


def wait_ready(c: Client, timeout: float = 120.0) -> None:
    """Until its position estimate is ready (LOCAL_POSITION_NED arrives)."""
    c.wait(lambda: len(c.samples) > 5, timeout, "LOCAL_POSITION_NED")


def take_off(c: Client, altitude: float = 3.0) -> dict:
    """Arm and NAV_TAKEOFF; returns the ack, the altitude reached and the time to 95 %."""
    home_z = c.samples[-1].pos[2]
    if c.flavour == "ardupilot":
        c.set_mode(GUIDED["ardupilot"])
        c.wait(lambda: c.mode() == GUIDED["ardupilot"], 10, "GUIDED")
    arm(c)
    t0 = c.t
    if c.flavour == "px4":
        alt = float("nan")  # MIS_TAKEOFF_ALT
        result = c.command(mavlink.MAV_CMD_NAV_TAKEOFF, *[math.nan] * 6, alt)
    else:
        result = c.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, 0, 0, altitude)
    c.wait(lambda: c.t - t0 > 15.0, 40.0, "the takeoff")
    climbed = np.array([home_z - s.pos[2] for s in c.samples if s.t >= t0])
    times = np.array([s.t for s in c.samples if s.t >= t0])
    final = float(np.median(climbed[-20:]))
    reached = times[np.argmax(climbed >= 0.95 * final)] - t0
    return {"takeoff_ack": _result(result), "takeoff_altitude": final, "takeoff_time": reached}


def hover_in_setpoint_mode(c: Client) -> None:
    """Airborne and steady in GUIDED / OFFBOARD, holding where it is."""
    here = c.samples[-1].pos.copy()
    if c.flavour == "px4":
        c.stream(1.0, pos=here)
        c.set_mode(GUIDED["px4"])
        c.stream(0.5, pos=here)
    c.stream(4.0, pos=here)
    if c.mode() != GUIDED[c.flavour]:
        raise ProbeError(f"not in the setpoint mode: custom_mode {c.mode()}")


def hovering(c: Client) -> None:
    """From boot to a steady hover in GUIDED / OFFBOARD: connected, ready, taken off."""
    connect(c)
    wait_ready(c)
    take_off(c)
    hover_in_setpoint_mode(c)


def velocity_step(kind: str, workdir: Path, speedup: float, flavour: str = "ardupilot") -> dict:
    """The 0→2 m/s north step and the stop, from a 3 m hover (see the module docstring)."""
    with Vehicle(kind, workdir, speedup, flavour) as c:
        hovering(c)
        t0 = c.t
        c.stream(8.0, vel=(2.0, 0.0, 0.0))
        t1 = c.t
        c.stream(8.0, vel=(0.0, 0.0, 0.0))
        return step_figures(c.samples, t0, t1, 2.0)


def step_figures(samples: list[Sample], t0: float, t1: float, speed: float) -> dict:
    """Rise, overshoot, acceleration and stop figures of a north velocity step at t0 ended at t1."""
    t = np.array([s.t for s in samples])
    vn = np.array([s.vel[0] for s in samples])
    xn = np.array([s.pos[0] for s in samples])
    on = (t >= t0) & (t <= t1)
    ts, vs = t[on] - t0, vn[on]

    def first(level: float) -> float:
        k = np.flatnonzero(vs >= level * speed)
        return float(ts[k[0]]) if len(k) else math.nan

    grid = np.arange(0.0, ts[-1], 0.02)
    v = np.interp(grid, ts, vs)
    acc = np.gradient(v, grid)
    acc = np.convolve(acc, np.ones(5) / 5, mode="same")
    after = t >= t1
    x_stop = xn[after]
    stop_at = float(np.interp(t1, t, xn))
    return {
        "t63": first(0.632),
        "rise_10_90": first(0.9) - first(0.1),
        "overshoot": float(max(np.max(vs) / speed - 1.0, 0.0)),
        "peak_accel": float(np.max(acc)),
        "speed_after_2s": float(np.interp(t0 + 2.0, t, vn)),
        "speed_after_8s": float(np.interp(t0 + 8.0 - 1e-3, t, vn)),
        "stop_distance": float(np.max(x_stop) - stop_at),
        "pull_back": float(np.max(x_stop) - x_stop[-1]),
    }


def protocol(kind: str, workdir: Path, speedup: float, flavour: str = "ardupilot") -> dict:
    """Boot mode, default streams, arming and mode rules, takeoff (see the module docstring)."""
    with Vehicle(kind, workdir, speedup, flavour) as c:
        c.wait(lambda: c.heartbeat is not None, 60.0, "a HEARTBEAT")
        c.pump(3.0 / speedup)
        out: dict = {
            "autopilot": c.flavour,
            "boot_mode": c.mode(),
            "default_streams": sorted(k for k in c.seen if k not in ("STATUSTEXT",)),
        }
        out["arm_before_ready"] = _result(c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1))
        if c.armed():
            c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0)
        connect(c)
        wait_ready(c)
        mark = len(c.acks)
        out["setpoint_mode_without_setpoint"] = _result(c.set_mode(GUIDED[c.flavour]))
        c.pump(1.0 / speedup)
        out["set_mode_acks"] = [_result(r) for r in c.acks_for(mavlink.MAV_CMD_DO_SET_MODE, mark)]
        if c.flavour == "px4":
            here = c.samples[-1].pos.copy()
            c.setpoint(pos=here)
            c.pump(0.1 / speedup)
            out["setpoint_mode_after_one_setpoint"] = _result(c.set_mode(GUIDED["px4"]))
            c.set_mode(PX4_LOITER)
        out.update(take_off(c))
        return out


def setpoint_loss(kind: str, workdir: Path, speedup: float, flavour: str = "ardupilot") -> dict:
    """1 m/s north then silence; then a moving position + velocity target, then silence."""
    with Vehicle(kind, workdir, speedup, flavour) as c:
        hovering(c)
        c.stream(4.0, vel=(1.0, 0.0, 0.0))
        out = {"velocity": _silence(c, 8.0)}
        if c.mode() != GUIDED[c.flavour]:
            hover_in_setpoint_mode(c)
        c.stream(3.0, pos=c.samples[-1].pos)
        start = c.samples[-1].pos.copy()
        t0 = c.t
        while c.t - t0 < 4.0:
            target = start + np.array([1.0 * (c.t - t0), 0.0, 0.0])
            c.setpoint(pos=target, vel=(1.0, 0.0, 0.0))
            c.pump(0.05 / c.speedup)
        out["position_velocity"] = _silence(c, 8.0)
        return out


def _silence(c: Client, seconds: float) -> dict:
    """Send nothing for ``seconds``: how long the speed is kept, and what follows."""
    t0 = c.t
    modes = []
    while c.t - t0 < seconds:
        c.pump(0.05 / c.speedup)
        if c.mode() not in modes:
            modes.append(c.mode())
    t = np.array([s.t for s in c.samples if s.t >= t0]) - t0
    v = np.array([s.vel[0] for s in c.samples if s.t >= t0])
    kept = np.flatnonzero(v < 0.5)
    return {
        "kept_for": float(t[kept[0]]) if len(kept) else math.inf,
        "speed_at_end": float(np.hypot(*c.samples[-1].vel[:2])),
        "modes": modes,
    }


def _result(result: int | None) -> str:
    if result is None:
        return "no ack"
    entry = mavlink.enums["MAV_RESULT"].get(result)
    return entry.name.removeprefix("MAV_RESULT_") if entry else str(result)
