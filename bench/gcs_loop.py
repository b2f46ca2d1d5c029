"""Benchmark of the ground station's control cycle (prints figures; not a test).

For 4, 50 and 254 followers fed synthetic telemetry at 20 Hz, it measures

* **cycle**: the wall time of ``GroundStation.receive`` on the leader's
  LOCAL_POSITION_NED, which is the whole control cycle: fleet update, the
  formation law, every follower's SET_POSITION_TARGET_LOCAL_NED packed (in one
  go) and encoded as a MAVLink 2 frame, the flight metrics. p50 / p99 / max in ms;
* **CPU**: the process CPU time (``time.process_time``) of everything the GCS
  core does in a flight-second: decoding every telemetry frame, the fleet
  updates, every control cycle and the 80 Hz supervisor ticks, in CPU s per
  flight-second (1.0 would be a whole core);
* **cycle CPU**: the same cycle's thread CPU time (``time.thread_time``):
  not counting the time other processes held the CPU (their cache and
  shared-core effects still show), so on a busy machine it is closer to what
  the cycle itself costs than wall time is;
* a **baseline** measured in the same process: the pure law
  ``gcs.formation.step`` alone for the same followers, and the cycle's ratio
  to it (what the rest of the cycle costs on top of the law).

It drives the real core (gcs.station.GroundStation, gcs.manager.Manager; no
tlog recorder attached) on a
mission built in code: a leader and followers on a grid of slots 1.5 m apart
(min_spacing 1 m), every vehicle with its own local origin (its own
GPS_GLOBAL_ORIGIN), as SITL instances have. A synthetic autopilot per vehicle
answers the manager's bring-up (every COMMAND_LONG ACCEPTED; mode, arm and
takeoff take effect; HEARTBEAT ArduCopter GUIDED armed), until the manager is
in its formation phase. Then 20 s of flight: the leader on a circle (40 m
radius, 4 m/s), every follower on its slot with 5 cm of noise, LOCAL_POSITION_NED
from every vehicle at 20 Hz, ATTITUDE at 10 Hz, HEARTBEAT at 1 Hz.

254 followers and a leader use every vehicle sysid (1..255), so the GCS's own
sysid (255) is shared with the last follower here: harmless in process (the
GCS never hears itself), and a mission file cannot say it (vehicle sysids are
1..254 there).

Usage: ``python bench/gcs_loop.py [--followers 4 50 254] [--seconds 20] [--profile N]``
(``--profile N`` prints a cProfile of the control cycles for N followers).
"""

from __future__ import annotations

import argparse
import cProfile
import gc
import io
import math
import os
import pstats
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from gcs import formation
from gcs.manager import Phase, Step
from gcs.station import TICKS_PER_SETPOINT, GroundStation
from mission import geo
from mission.geo import Geodetic
from mission.model import (
    DEFAULT_REFERENCE,
    Formation,
    Gcs,
    Leader,
    Mission,
    Segment,
    Vehicle,
)
from mission.wire import FrameDecoder, FrameEncoder, Message, mavlink

RATE = 20.0  # Hz: telemetry and setpoints
ALTITUDE = 3.0  # m above each vehicle's origin
RADIUS = 40.0  # m, the leader's circle
SPEED = 4.0  # m/s, the leader's speed
NOISE = 0.05  # m, 1 sigma on follower positions
SPACING = 1.5  # m between slots on the grid
TARGETS_MS = {4: 2.0, 254: 10.0}  # p99 targets of the issue
ARDUCOPTER_GUIDED = 4
BOOT_MS = 60_000  # the vehicles booted a minute before the flight


def grid_slots(n: int, spacing: float = SPACING) -> np.ndarray:
    """``n`` slots (forward, right, down) on a square grid behind the leader, m."""
    cols = math.ceil(math.sqrt(n))
    out = np.zeros((n, 3))
    for i in range(n):
        row, col = divmod(i, cols)
        out[i] = (-2.0 - row * spacing, (col - (cols - 1) / 2.0) * spacing, 0.0)
    return out


def build_mission(n: int) -> Mission:
    slots = grid_slots(n)
    vehicles = [Vehicle("leader", 1, "leader")]
    vehicles += [
        Vehicle(f"f{i + 1}", i + 2, "follower", slot=tuple(float(x) for x in slots[i]))
        for i in range(n)
    ]
    leader = Leader(
        "scripted",
        segments=(
            Segment("constant", 1.0, velocity=(SPEED, 0.0), label="uniform"),
            Segment("turn", 600.0, radius=RADIUS, label="turn"),
        ),
    )
    return Mission(
        f"bench-{n}",
        None,
        tuple(vehicles),
        formation=Formation(min_spacing=1.0),
        leader=leader,
        gcs=Gcs(links=(), sysid=255, rate=RATE, telemetry_rate=RATE),
        reference=DEFAULT_REFERENCE,
    )


@dataclass
class FakeAutopilot:
    """Just enough of an ArduCopter for the manager's bring-up: commands take effect at once."""

    sysid: int
    origin: np.ndarray  # its local origin, common frame NED m
    encoder: FrameEncoder
    armed: bool = False
    mode: int = 0
    z: float = 0.0  # local down, m

    def heartbeat(self) -> bytes:
        base = 89 | (mavlink.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
        msg = mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_QUADROTOR,
            mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
            base,
            self.mode,
            4 if self.armed else 3,
            3,
        )
        return self.encoder.encode(msg)

    def gps_origin(self) -> bytes:
        point = Geodetic(*geo.geodetic_of(DEFAULT_REFERENCE, self.origin))
        msg = mavlink.MAVLink_gps_global_origin_message(*point.to_mavlink(), 0)
        return self.encoder.encode(msg)

    def position(self, t_ms: int, local: np.ndarray, vel: np.ndarray) -> bytes:
        msg = mavlink.MAVLink_local_position_ned_message(t_ms, *map(float, local), *map(float, vel))
        return self.encoder.encode(msg)

    def attitude(self, t_ms: int, yaw: float) -> bytes:
        return self.encoder.encode(mavlink.MAVLink_attitude_message(t_ms, 0, 0, yaw, 0, 0, 0))

    def command(self, msg: Message) -> bytes:
        """Carry out a COMMAND_LONG; returns its COMMAND_ACK (always ACCEPTED)."""
        if msg.command == mavlink.MAV_CMD_DO_SET_MODE:
            self.mode = int(msg.param2)
        elif msg.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            self.armed = msg.param1 == 1.0
        elif msg.command == mavlink.MAV_CMD_NAV_TAKEOFF:
            self.z = -float(msg.param7)
        ack = mavlink.MAVLink_command_ack_message(msg.command, mavlink.MAV_RESULT_ACCEPTED)
        return self.encoder.encode(ack)


class Bench:
    """One GCS core and its synthetic fleet of 1 + ``n`` vehicles."""

    def __init__(self, n: int, seed: int = 1) -> None:
        self.n = n
        self.mission = build_mission(n)
        self.station = GroundStation(self.mission)
        self.decoder = FrameDecoder()
        self.rng = np.random.default_rng(seed)
        self.slots = grid_slots(n)
        # every vehicle's own origin: where it stood on the ground, metres to tens of metres apart
        origins = np.zeros((n + 1, 3))
        origins[1:, :2] = self.slots[:, :2] + self.rng.normal(0.0, 3.0, (n, 2))
        self.vehicles = [
            FakeAutopilot(i + 1, origins[i], FrameEncoder(i + 1, mavlink.MAV_COMP_ID_AUTOPILOT1))
            for i in range(n + 1)
        ]
        self.by_sysid = {v.sysid: v for v in self.vehicles}
        self.cmd_decoder = FrameDecoder()

    # ---- the GCS side: what the benchmark times -----------------------------------------------
    def feed(self, frame: bytes, now: float) -> list[tuple[int, bytes]]:
        """One frame from a vehicle, as a link would hand it over: decode, then the core."""
        out: list[tuple[int, bytes]] = []
        for msg, raw in self.decoder.feed(frame):
            out += self.station.receive(msg, raw, now)
        return out

    # ---- bring-up -----------------------------------------------------------------------------
    def answer(self, outgoing: list[tuple[int, bytes]], now: float) -> None:
        """The synthetic autopilots carry out every command the GCS sent, and ACK it."""
        for sysid, frame in outgoing:
            for msg, _ in self.cmd_decoder.feed(frame):
                if msg.get_type() == "COMMAND_LONG":
                    self.answer(self.feed(self.by_sysid[sysid].command(msg), now), now)

    def bring_up(self, limit: float = 120.0) -> float:
        """Run the manager from connect to its formation phase; returns the GCS time then, s."""
        period = 1.0 / (RATE * TICKS_PER_SETPOINT)
        t, k = 0.0, 0
        for v in self.vehicles:
            self.feed(v.heartbeat(), t)
            self.feed(v.gps_origin(), t)
        manager = self.station.manager
        while manager.phase != Phase.FORMATION:
            if t > limit or manager.phase == Phase.FAILED:
                steps = {s.value for s in (manager.tasks[v.sysid].step for v in self.vehicles)}
                raise RuntimeError(f"bring-up stuck in {manager.phase} (steps {steps}) at {t} s")
            if k % TICKS_PER_SETPOINT == 0:
                t_ms = BOOT_MS + int(t * 1000)
                for v in self.vehicles:
                    local = np.array([0.0, 0.0, v.z])
                    self.answer(self.feed(v.position(t_ms, local, np.zeros(3)), t), t)
            if k % round(RATE * TICKS_PER_SETPOINT) == 0:
                for v in self.vehicles:
                    self.feed(v.heartbeat(), t)
            self.answer(self.station.tick(t), t)
            k += 1
            t = k * period
        not_ready = [s for s, task in manager.tasks.items() if task.step != Step.READY]
        assert not not_ready, not_ready
        return t

    # ---- the flight ---------------------------------------------------------------------------
    def leader_state(self, tau: float) -> tuple[np.ndarray, np.ndarray, float]:
        """Leader position, velocity (common frame NED) and course ``tau`` s into the circle."""
        w = SPEED / RADIUS
        theta = w * tau - math.pi / 2.0  # start at the circle's west point, heading north
        centre = np.array([0.0, RADIUS])
        pos = np.array([centre[0] + RADIUS * math.cos(theta), centre[1] + RADIUS * math.sin(theta)])
        course = theta + math.pi / 2.0
        vel = SPEED * np.array([math.cos(course), math.sin(course)])
        return np.r_[pos, -ALTITUDE], np.r_[vel, 0.0], course

    def script(self, t0: float, seconds: float) -> list[tuple[float, list[bytes], bytes, list]]:
        """Every cycle's telemetry, made in advance: (GCS time, follower and other frames,
        the leader's LOCAL_POSITION_NED frame, law inputs for the baseline)."""
        cycles = []
        origins = np.array([v.origin for v in self.vehicles])
        for k in range(round(seconds * RATE)):
            tau = k / RATE
            now = t0 + tau
            t_ms = BOOT_MS + int(now * 1000)
            pos, vel, course = self.leader_state(tau)
            r = formation.rotation(course)
            truth = np.empty((self.n, 3))
            truth[:, :2] = pos[:2] + self.slots[:, :2] @ r.T
            truth[:, 2] = pos[2]
            truth += self.rng.normal(0.0, NOISE, truth.shape)
            fvel = vel + self.rng.normal(0.0, NOISE, (self.n, 3))
            frames = []
            for i, v in enumerate(self.vehicles[1:]):
                frames.append(v.position(t_ms, truth[i] - origins[i + 1], fvel[i]))
                if k % 2 == 0:
                    frames.append(v.attitude(t_ms, course))
            if k % round(RATE) == 0:
                frames += [v.heartbeat() for v in self.vehicles]
                frames.append(self.vehicles[0].attitude(t_ms, course))
            leader_frame = self.vehicles[0].position(t_ms, pos - origins[0], vel)
            law_in = [now, pos, vel, course, truth, fvel]
            cycles.append((now, frames, leader_frame, law_in))
        return cycles

    def fly(self, cycles, profiler: cProfile.Profile | None = None, each=None) -> dict:
        """Feed the scripted flight; returns per-cycle times (s) and CPU s. ``each(k, now)``
        is called after cycle k's ticks (bench/web_cost.py runs the web view there)."""
        decoder = self.decoder
        station = self.station
        period = 1.0 / (RATE * TICKS_PER_SETPOINT)
        cycle_times = np.empty(len(cycles))
        cycle_cpu = np.empty(len(cycles))
        sent = 0
        valid = 0
        gc.collect()
        cpu0 = time.process_time()
        for k, (now, frames, leader_frame, _) in enumerate(cycles):
            for frame in frames:
                for msg, raw in decoder.feed(frame):
                    station.receive(msg, raw, now)
            ((msg, raw),) = decoder.feed(leader_frame)
            if profiler is not None:
                profiler.enable()
            c0 = time.thread_time()
            t0 = time.perf_counter()
            out = station.receive(msg, raw, now)
            cycle_times[k] = time.perf_counter() - t0
            cycle_cpu[k] = time.thread_time() - c0
            if profiler is not None:
                profiler.disable()
            sent += len(out)
            cmd = station.manager.last_command
            valid += int(cmd.valid.sum()) if cmd is not None else 0
            for j in range(1, TICKS_PER_SETPOINT + 1):
                station.tick(now + j * period)
            if each is not None:
                each(k, now)
        cpu = time.process_time() - cpu0
        return {
            "cycle": cycle_times,
            "cycle_cpu": cycle_cpu,
            "cpu": cpu,
            "sent": sent,
            "valid": valid,
        }

    def baseline(self, cycles) -> np.ndarray:
        """The pure law alone on the same inputs: seconds per call."""
        params = self.mission.formation
        state = formation.LawState()
        fresh = np.ones(self.n, dtype=bool)
        times = np.empty(len(cycles))
        for k, (_, _, _, (now, pos, vel, course, truth, fvel)) in enumerate(cycles):
            leader = formation.Leader(BOOT_MS / 1000.0 + now, pos, vel, course)
            followers = formation.Followers(truth, fvel, self.slots, fresh)
            t0 = time.perf_counter()
            _, state = formation.step(params, state, leader, followers)
            times[k] = time.perf_counter() - t0
        return times


def run(n: int, seconds: float, profile: bool) -> dict:
    bench = Bench(n)
    t0 = bench.bring_up()
    cycles = bench.script(t0, seconds)
    profiler = cProfile.Profile() if profile else None
    result = bench.fly(cycles, profiler)
    assert result["valid"] == n * len(cycles), "followers were not all commanded by the law"
    assert bench.station.manager.phase == Phase.FORMATION
    result["law"] = bench.baseline(cycles)
    result["n"] = n
    result["seconds"] = seconds
    if profiler is not None:
        text = io.StringIO()
        pstats.Stats(profiler, stream=text).sort_stats("cumulative").print_stats(25)
        result["profile"] = text.getvalue()
    return result


def ms(x: float) -> str:
    return f"{x * 1e3:7.3f}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--followers", type=int, nargs="+", default=[4, 50, 254])
    ap.add_argument("--seconds", type=float, default=20.0, help="flight seconds per size")
    ap.add_argument("--profile", type=int, default=None, help="cProfile the cycles for N")
    args = ap.parse_args(argv)
    if any(not 1 <= n <= 254 for n in args.followers):
        ap.error("followers must be 1..254")

    print(
        f"GCS control cycle: leader LOCAL_POSITION_NED -> every follower's setpoint encoded; "
        f"telemetry {RATE:g} Hz, {args.seconds:g} s of flight per size, python "
        f"{sys.version.split()[0]}, numpy {np.__version__}, {os.cpu_count()} CPUs, "
        f"load average {os.getloadavg()[0]:.2f} (p99 is sensitive to other processes)"
    )
    header = (
        f"{'followers':>9} | {'cycle p50':>9} {'p99':>7} {'max':>7} ms | "
        f"{'cycle CPU p99':>13} | {'law p50':>7} {'p99':>7} ms | {'ratio':>5} | "
        f"{'CPU s/flight-s':>14} | "
        f"{'target p99':>10}"
    )
    print(header)
    print("-" * len(header))
    results = []
    missed = []
    for n in args.followers:
        r = run(n, args.seconds, args.profile == n)
        results.append(r)
        c, law = r["cycle"], r["law"]
        p50, p99, mx = np.percentile(c, 50), np.percentile(c, 99), c.max()
        l50, l99 = np.percentile(law, 50), np.percentile(law, 99)
        target = TARGETS_MS.get(n)
        verdict = ""
        if target is not None:
            ok = p99 * 1e3 <= target
            verdict = f"<= {target:g} {'ok' if ok else 'MISSED'}"
            if not ok:
                missed.append(n)
        print(
            f"{n:>9} | {ms(p50):>9} {ms(p99)} {ms(mx)} ms | "
            f"{ms(np.percentile(r['cycle_cpu'], 99)):>10} ms | {ms(l50)} {ms(l99)} ms | "
            f"{p50 / l50:5.1f} | {r['cpu'] / r['seconds']:14.3f} | {verdict:>10}"
        )
    print(
        "cycle: GroundStation.receive(leader position) wall time; cycle CPU: its thread CPU "
        "time (time preempted by other processes left out);\n"
        "law: gcs.formation.step alone, same inputs; ratio: cycle p50 / law p50;\n"
        "CPU s/flight-s: process time of decoding all telemetry + every receive + 80 Hz ticks, "
        "per flight-second (1.0 = one core)"
    )
    for r in results:
        if "profile" in r:
            print(f"\ncProfile of the control cycles, {r['n']} followers:\n{r['profile']}")
    if missed:
        print(f"\np99 target missed for {missed} followers (--profile N shows where time goes)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
