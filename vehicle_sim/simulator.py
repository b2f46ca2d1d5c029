"""N simulated vehicles on one clock: physics, autopilots and MAVLink endpoints together.

The simulator advances in frames of 10 ms of simulation time: every
autopilot updates its vehicle's setpoint row, the wind at every vehicle is
sampled, the physics and inner loops run 10 steps of 1 ms, and every endpoint
emits the telemetry due. Datagrams from a ground station are delivered
between frames, at the current simulation time. An ``environment``
(mission.model.Environment, vehicle_sim/environment.py) adds wind and gusts,
telemetry noise, latency on what the vehicles send (their answers too) and
loss each way.

``Simulator.advance_to`` and ``Simulator.deliver`` are all an in-process
driver needs (the offline runner uses them). ``Simulator.run`` is the live
driver: real UDP sockets and the wall clock times ``speedup``; starved of CPU it
catches up at most ``MAX_CATCH_UP`` and then runs slow, as a SITL instance does.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from mission.connection import Connection
from mission.geo import Geodetic
from mission.model import Environment
from mission.timing import Histogram
from mission.wire import Signing
from vehicle_sim.autopilot import FLAVOURS, Autopilot, Options
from vehicle_sim.endpoint import Endpoint, VehicleSocket
from vehicle_sim.environment import LinkImpairment, TelemetryNoise, atmosphere
from vehicle_sim.vehicles import Vehicles

FRAME_DT = 0.01  # s of simulation time per frame
#: How far behind the wall clock a live simulator catches up, wall s: beyond it the time
#: lost is let go and the simulation runs on from there, slower than asked. ArduPilot's
#: SITL does the same (Aircraft::sync_frame_time keeps at most 0.1 s of sleep debt): a
#: stack starved of CPU runs slow, it does not race through seconds of flight in a burst
#: that would reach its ground station as a bunch of stale-looking samples.
MAX_CATCH_UP = 0.1


@dataclass(frozen=True)
class VehicleSpec:
    """One simulated vehicle: where it boots and how it talks.

    ``ground`` is its boot point in the world frame (NED m, on the ground:
    down = 0); ``origin`` is where its EKF origin is in that frame (default:
    its boot point, like a SITL instance).
    """

    sysid: int
    ground: tuple[float, float, float]
    flavour: str = "ardupilot"
    frame: str = "x"
    yaw: float = 0.0
    origin: tuple[float, float, float] | None = None
    connection: Connection | None = None


class LagMeter(Histogram):
    """How late each live frame ran, wall seconds after its due time (1 ms bins to 10 s;
    at most MAX_CATCH_UP), and the wall time let go beyond that (``slipped``, s)."""

    def __init__(self) -> None:
        super().__init__(0.001, 10_000)
        self.slipped = 0.0

    def describe(self) -> str:
        return (
            f"behind real time p50 {self.quantile(0.5) * 1e3:.0f} ms, "
            f"p99 {self.quantile(0.99) * 1e3:.0f} ms, max {self.max * 1e3:.0f} ms "
            f"over {self.count} frames, slipped {self.slipped:.2f} s"
        )


class Simulator:
    """N vehicles in one process, stepped together."""

    def __init__(
        self,
        specs: Sequence[VehicleSpec],
        reference: Geodetic,
        *,
        options: Options | None = None,
        physics_dt: float = 0.001,
        epoch: float = 0.0,
        signing_key: bytes | None = None,
        environment: Environment | None = None,
    ) -> None:
        """``signing_key``: every vehicle signs what it sends and accepts only signed
        frames (MAVLink 2 signing, mission.wire.Signing); None: until a ground station
        installs a key with SETUP_SIGNING. ``environment``: wind, noise, latency and
        loss (None: still air, the truth, a perfect link)."""
        if not specs:
            raise ValueError("no vehicles to simulate")
        sysids = [s.sysid for s in specs]
        if len(set(sysids)) != len(sysids):
            raise ValueError(f"duplicate sysids in {sysids}")
        for s in specs:
            if s.flavour not in FLAVOURS:
                raise ValueError(
                    f"unknown flavour {s.flavour!r}: expected one of {sorted(FLAVOURS)}"
                )
        self.specs = tuple(specs)
        self.reference = reference
        self.steps_per_frame = round(FRAME_DT / physics_dt)
        if abs(self.steps_per_frame * physics_dt - FRAME_DT) > 1e-12:
            raise ValueError(f"physics step {physics_dt} s does not divide the {FRAME_DT} s frame")
        ground = np.array([s.ground for s in specs], dtype=float)
        self.vehicles = Vehicles(
            ground,
            np.array([s.yaw for s in specs]),
            frames=[s.frame for s in specs],
            dt=physics_dt,
        )
        env = environment or Environment()
        self.environment = env
        self.air = atmosphere(env, len(specs), FRAME_DT)
        noisy = env.noise.position > 0.0 or env.noise.velocity > 0.0
        self.link = (
            LinkImpairment(env.latency, env.loss, env.seed) if env.latency or env.loss else None
        )
        self.autopilots: list[Autopilot] = []
        self.endpoints: list[Endpoint] = []
        for i, s in enumerate(specs):
            origin = np.array(s.origin if s.origin is not None else s.ground, dtype=float)
            ap = FLAVOURS[s.flavour](self.vehicles, i, s.sysid, origin, options)
            self.autopilots.append(ap)
            signing = Signing(signing_key) if signing_key is not None else None
            noise = TelemetryNoise(env.noise, env.seed, s.sysid) if noisy else None
            self.endpoints.append(
                Endpoint(ap, reference, epoch=epoch, signing=signing, noise=noise)
            )
        self.t = 0.0
        self._frames = 0
        #: Simulation time each vehicle (re)booted at, s: its own clock is t − boot_at.
        self.boot_at = [0.0] * len(self.specs)
        self.options, self.epoch = options, epoch
        #: How late live frames ran against the wall clock (``run``).
        self.lag = LagMeter()

    @property
    def n(self) -> int:
        return len(self.specs)

    def advance_to(self, t: float) -> list[tuple[int, bytes]]:
        """Run whole frames up to simulation time ``t``; returns (vehicle index, frame) to send."""
        out: list[tuple[int, bytes]] = []
        while (self._frames + 1) * FRAME_DT <= t + 1e-9:
            out.extend(self.step_frame())
        return out

    def step_frame(self) -> list[tuple[int, bytes]]:
        """One 10 ms frame: autopilots, wind, physics, telemetry (what reaches the link now)."""
        for i, ep in enumerate(self.endpoints):
            if ep.reboot_requested:  # asked for over MAVLink, and acknowledged
                self.reboot(i)
        t_next = (self._frames + 1) * FRAME_DT
        for i, ap in enumerate(self.autopilots):
            ap.update(self.t - self.boot_at[i], FRAME_DT)
        if self.air is not None:
            self.vehicles.wind[:] = self.air.sample(self.vehicles.pos)
        self.vehicles.step(self.steps_per_frame)
        self._frames += 1
        self.t = t_next
        out: list[tuple[int, bytes]] = []
        t = self.t
        for i, ep in enumerate(self.endpoints):
            frames = ep.poll(t - self.boot_at[i])
            if frames:
                out.extend((i, frame) for frame in frames)
        if self.link is not None:
            self.link.send(t, out)
            return self.link.arrived(t)
        return out

    def deliver(self, index: int, data: bytes) -> tuple[list[bytes], bool]:
        """Hand vehicle ``index`` a datagram now; returns its replies, and if it held MAVLink.

        With an impaired link the datagram may be lost (nothing happens), and the replies
        go out with the telemetry, as late (they come back from ``step_frame``)."""
        if self.link is not None and not self.link.delivered():
            return [], False
        ep = self.endpoints[index]
        before = ep.counters.packets
        replies = ep.receive(data, self.t - self.boot_at[index])
        if self.link is not None:
            self.link.send(self.t, [(index, r) for r in replies])
            replies = []
        return replies, ep.counters.packets > before

    def reboot(self, index: int) -> None:
        """Vehicle ``index``'s autopilot restarts now, as a power cycle of its flight
        controller: disarmed (its motors stop, so in the air it falls), in its boot mode,
        its clock (time_boot_ms) from zero, position estimate not ready for
        ``estimate_delay``, streams back to its flavour's defaults; its parameters (kept
        in EEPROM) and signing key stay."""
        spec, old_ap, old_ep = self.specs[index], self.autopilots[index], self.endpoints[index]
        ap = FLAVOURS[spec.flavour](self.vehicles, index, spec.sysid, old_ap.origin, self.options)
        ap.params = old_ap.params
        self.autopilots[index] = ap
        self.endpoints[index] = Endpoint(
            ap, self.reference, epoch=self.epoch + self.t, signing=old_ep.signing,
            noise=old_ep.noise,
        )  # fmt: skip
        self.boot_at[index] = self.t

    def index_of(self, sysid: int) -> int:
        return next(i for i, s in enumerate(self.specs) if s.sysid == sysid)

    async def run(
        self,
        speedup: float = 1.0,
        stop: asyncio.Event | None = None,
        duration: float | None = None,
        on_open: Callable[[list[VehicleSocket]], None] | None = None,
    ) -> None:
        """Fly live over UDP at ``speedup`` x real time until ``stop`` is set or ``duration`` s
        of simulation time (behind by more than MAX_CATCH_UP, it lets the rest go: the time
        let go is ``lag.slipped``).

        ``on_open`` is called with the vehicles' sockets (in ``specs`` order)
        once they are all bound, e.g. to report the ports a ``udpin`` on port 0
        was given.
        """
        if not speedup > 0:
            raise ValueError(f"speedup must be positive, got {speedup}")
        stop = stop or asyncio.Event()
        sockets: list[VehicleSocket] = []
        try:
            for i, spec in enumerate(self.specs):
                if spec.connection is None:
                    raise ValueError(f"vehicle {spec.sysid} has no connection")
                sock = VehicleSocket(spec.connection, lambda data, i=i: self.deliver(i, data))
                sockets.append(await sock.open())
            # compile the physics kernel now, not in the first frame: the clock must
            # not start with a catch-up burst of speedup x the compile time
            self.vehicles.step(0)
            if self.air is not None:
                self.air.prepare(self.vehicles.pos)  # and the gusts' first minute
            if on_open is not None:
                on_open(sockets)
            wall0 = time.monotonic() - self.t / speedup
            while not stop.is_set():
                if duration is not None and self.t >= duration - 1e-9:
                    break  # simulated so far (a late simulator still flies all of it)
                wall = time.monotonic() - wall0
                now = wall * speedup
                due = (self._frames + 1) * FRAME_DT
                if due <= now + 1e-9:
                    # one frame at a time, the sockets read between frames: a simulator
                    # behind real time still hears its ground station
                    behind = wall - due / speedup
                    if behind > MAX_CATCH_UP:  # let the rest go, as SITL does
                        wall0 += behind - MAX_CATCH_UP
                        self.lag.slipped += behind - MAX_CATCH_UP
                        behind = MAX_CATCH_UP
                    self.lag.add(behind)
                    by_socket: dict[int, list[bytes]] = {}
                    for i, frame in self.step_frame():
                        by_socket.setdefault(i, []).append(frame)
                    for i, frames in by_socket.items():
                        sockets[i].send(frames)
                    due += FRAME_DT
                await asyncio.sleep(max(0.0, due / speedup - (time.monotonic() - wall0)))
        finally:
            for sock in sockets:
                sock.close()


def spread_connections(connection: Connection, n: int) -> list[Connection]:
    """One connection per vehicle from one string: ``udpout`` is shared (each
    vehicle sends from its own socket, like SITL instances all sending to one
    GCS port); ``udpin`` gives vehicle i the port PORT + i (port 0: every
    vehicle a free port of its own)."""
    if connection.kind == "udpin" and connection.port != 0:
        return [
            Connection("udpin", host=connection.host, port=connection.port + i) for i in range(n)
        ]
    return [connection] * n


def line_specs(
    count: int, sysid: int, flavour: str, frame: str, connection: Connection
) -> list[VehicleSpec]:
    """``count`` vehicles 2 m apart on an east-west line, sysids sysid, sysid+1, ..."""
    conns = spread_connections(connection, count)
    return [
        VehicleSpec(sysid + i, (0.0, 2.0 * i, 0.0), flavour, frame, connection=conns[i])
        for i in range(count)
    ]


def mission_specs(mission, connection: Connection | None, flavour: str | None) -> list[VehicleSpec]:
    """The vehicles of a mission (mission.model.Mission), on the ground below their starts.

    A vehicle's link: ``connection`` when given (spread as above), else the
    mirror of its own ``connection`` in the mission, else the mirror of the
    mission's first GCS link. ``flavour``, when given, overrides the mission's.
    """
    from mission.connection import parse_connection

    vehicles = mission.vehicles
    spread = spread_connections(connection, len(vehicles)) if connection is not None else None
    default = parse_connection(mission.gcs.links[0]).mirrored()
    specs = []
    for i, v in enumerate(vehicles):
        start = v.start if v.start is not None else (0.0, 2.0 * i, -3.0)
        if spread is not None:
            conn = spread[i]
        elif v.connection is not None:
            conn = parse_connection(v.connection).mirrored()
        else:
            conn = default
        specs.append(
            VehicleSpec(
                v.sysid,
                (start[0], start[1], 0.0),
                flavour or v.flavour,
                v.frame,
                origin=v.origin,
                connection=conn,
            )
        )
    return specs
