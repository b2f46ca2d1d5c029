"""The formation manager: brings every vehicle up, flies the formation, ends the flight.

No I/O and no clock of its own: ``on_message(msg, now)`` takes each decoded
message, ``tick(now)`` runs the fixed-rate supervisor, ``shutdown(now)``
leaves everyone holding; each returns the messages to send as
``(sysid, message)``. ``now`` is the GCS clock in seconds (wall time x
speedup live, the log's time in replay), so the same input gives the same
output.

Phases::

    connect ──► prepare ──► formation ──► end ──► done
    (every       (per vehicle, per      (law on each     (hold or land,
     mission      flavour, below)        leader update)   confirmed)
     vehicle heard)

Preparation of one vehicle:

* ArduCopter: streams (SET_MESSAGE_INTERVAL; it sends only HEARTBEAT until
  asked) → GUIDED, confirmed from HEARTBEAT and retried (an early mode can
  be overridden) → arm, retried until its position estimate is ready → take
  off at once (it disarms itself after ~10 s on the ground) → climb → ready.
* PX4: streams → its offboard-loss action set to ``gcs.setpoint_loss`` (hold
  or land) and read back (else it would fly home when setpoints stop) →
  setpoints streaming for ``prestream`` s → OFFBOARD, confirmed and retried →
  arm → climb on a position setpoint → ready.
* An ``external`` leader is only watched: streams, then ready when its
  position is known in the common frame.
* A follower that reboots in flight (its time_boot_ms goes back; a vehicle heard
  without positions is asked for its streams again until they show it) is
  brought up again the same way from where it came down, and rejoins the
  formation; meanwhile it gets no formation setpoint. One merely disarmed is
  never re-armed.
* A vehicle found armed and flying when it would be armed (this GCS started
  against an airborne fleet, e.g. after the last one died) is **attached**: no
  takeoff; it holds where it is until every vehicle is ready, and the
  formation (a scripted leader's profile from its start) begins from there.

Formation: each new leader LOCAL_POSITION_NED runs the law (gcs/formation.py)
and sends every follower its setpoint; the supervisor drives a scripted
leader at ``gcs.rate``. Failsafes: a leader out of hand — stale (no update
for ``gcs.stale_timeout``), late (its answer to the TIMESYNC the GCS sends
every second back after more than ``gcs.max_round_trip``: its telemetry is as
late; back means at the GCS's socket, so a GCS slow to read is not counted: its own
lateness, up to ``gcs.stale_timeout``, is not held against the vehicles),
disarmed, or (one the GCS flies) out of its guided mode — makes
followers hold (zero velocity) until it is back, when the law restarts; the
law restarts too when the leader's time goes back (a reboot); a cycle that
fails holds the followers; a setpoint is re-sent between slow leader samples
for at most ``gcs.stale_timeout``, never later; a stale or late follower is
flown on its slot's motion for ``gcs.follower_coast`` from when it was last
seen, then held, reckoned on what it is sent meanwhile, reported, and its
integrator reset when it rejoins; ``shutdown`` sends zero velocity and each
autopilot's hold mode.

Operator controls (``operate``; the web view and the console): ``hold`` pauses
the formation the failsafes' way (zero velocity to every vehicle the GCS flies;
the script's clock stops) until ``resume``, which restarts the law and flies the
script on from where the leader stopped; ``hold SYSID`` takes one follower out
of the formation (zero velocity) until ``resume``; ``land SYSID`` lands one
vehicle (its autopilot's land mode; no longer counted as lost); ``land`` and
``abort`` end the flight as its end phase does, in the land or the hold mode.
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from dataclasses import dataclass, replace
from enum import Enum

import numpy as np

from gcs import autopilots as ap
from gcs import drag, formation, safety
from gcs.commands import COMMAND_RETRY, Commands, Outgoing, result_name
from gcs.fleet import Fleet, VehicleState
from gcs.metrics import FlightMetrics
from mission.model import Mission
from mission.profile import LeaderProfile
from mission.wire import Message, Packed, mavlink

log = logging.getLogger("gcs.manager")

#: Seconds between retries of mode/arm requests (commands: gcs/commands.py).
MODE_RETRY = 1.5
ARM_RETRY = 2.0
#: A vehicle heard (HEARTBEAT) without positions in flight is asked for its streams again
#: this often, s (a rebooted autopilot has forgotten them).
STREAM_RETRY = 2.0
#: Vehicles sent to ``BROADCAST`` (the HEARTBEAT): once on every link, to every peer.
BROADCAST = 0
#: With more vehicles than this, the live status counts them per state instead of a
#: line each.
STATUS_ROWS = 12
#: A climb that has not reached this fraction of the takeoff altitude...
CLIMB_DONE = 0.95
#: ... within this many seconds is asked again.
CLIMB_TIMEOUT = 20.0
#: After the end action is asked, give up waiting for confirmation after this long, s.
END_TIMEOUT = 30.0
#: A vehicle out of the GCS's hands this long during the formation (stale, disarmed, out
#: of its guided mode) is lost: named in the summary, and the GCS exits non-zero, s.
LOST_AFTER = 3.0
#: Seconds between PARAM_SETs of the setpoint-loss action, and tries of one name before
#: the next (older) name is tried.
PARAM_RETRY = 1.0
PARAM_TRIES = 3
#: Samples are brought forward to the cycle time by at most this much, s.
MAX_EXTRAPOLATION = 0.5
_UNKNOWN = np.full(3, math.nan)  # a velocity not reported
#: On ArduCopter a scripted leader is flown by velocity, like the followers, so that when
#: the GCS dies every vehicle stops the same way (Dialect.holds_path); its altitude is
#: held by this gain times its height off the script's (1/s, ArduCopter's PSC_POSZ_P) ...
LEADER_ALTITUDE_GAIN = 1.0
#: ... at most this fast, m/s.
LEADER_CLIMB_MAX = 0.5
#: On PX4 a follower's velocity setpoint carries its own position as a target (so that
#: when the GCS dies it slows as its leader does, Manager._setpoints) only with telemetry
#: asked for at this rate or more, Hz: a target from a 5 Hz picture pulled the followers
#: about (paper mission, PX4 flavour: 0.05-0.12 m RMS against 0.015-0.08 m without;
#: at 10 and 20 Hz no difference).
POSITION_TARGET_RATE = 10.0
#: What the operator can ask (``Manager.operate``).
OPERATOR_ACTIONS = ("hold", "land", "resume", "abort")


class OperatorError(ValueError):
    """An operator control that cannot be taken now (the message says why)."""


class Phase(Enum):
    CONNECT = "connect"
    PREPARE = "prepare"
    FORMATION = "formation"
    END = "end"
    DONE = "done"
    FAILED = "failed"


class Step(Enum):
    """Where one vehicle is in its preparation."""

    WAIT = "wait"
    STREAMS = "streams"
    LOSS_ACTION = "loss-action"
    PRESTREAM = "prestream"
    MODE = "mode"
    ARM = "arm"
    TAKEOFF = "takeoff"
    CLIMB = "climb"
    READY = "ready"


def _airborne(s: VehicleState) -> bool:
    """Armed, flying and no longer climbing: EXTENDED_SYS_STATE says it is in the air (or,
    without it, it is 1 m above its origin) and its vertical speed is under 0.3 m/s."""
    if not s.armed or s.local_vel is None or abs(float(s.local_vel[2])) >= 0.3:
        return False
    if s.landed_state != mavlink.MAV_LANDED_STATE_UNDEFINED:
        return s.landed_state == mavlink.MAV_LANDED_STATE_IN_AIR
    return s.local_pos is not None and float(s.local_pos[2]) < -1.0


@dataclass(frozen=True)
class _DialectFlags:
    """Each follower's dialect, by follower row: its flavours (``key``), its guided mode
    number, ``Dialect.holds_path`` and ``Dialect.acceleration_feedforward``."""

    key: tuple[str | None, ...]
    guided: np.ndarray
    holds_path: np.ndarray
    acceleration_feedforward: np.ndarray


@dataclass(frozen=True)
class _MovingTargets:
    """A cycle's follower setpoints as packed (``ap.velocity_setpoints``' arguments, rows
    of ``targets``, the sysids) at ``at`` s, and the messages, so that a keep-alive can
    move their position targets on."""

    targets: np.ndarray
    vel: np.ndarray
    acc: np.ndarray
    yaw: np.ndarray
    pos: np.ndarray
    at: float
    msgs: list[Packed]


def _age(s: VehicleState, now: float) -> float:
    """How far a vehicle's last sample is brought forward to ``now``, s: its age, bounded."""
    return min(s.age(now), MAX_EXTRAPOLATION)


def _ready(s: VehicleState, task: _Task) -> bool:
    """Brought up and placed in the common frame: the formation can start with it."""
    return task.step == Step.READY and s.origin_offset is not None


@dataclass(frozen=True)
class Cycle:
    """One control cycle for the record: common frame NED, SI; rows in mission order.

    ``pos`` is brought to ``now`` (GCS time), ``vel`` is each one's reported
    velocity; ``command`` is the velocity setpoint sent (a scripted leader's from
    its profile, NaN for an external one); ``slot`` and ``error`` are NaN for the
    leader.
    """

    t: float  # s since the formation phase started
    now: float
    segment: int
    label: str
    sysids: tuple[int, ...]
    pos: np.ndarray
    vel: np.ndarray
    command: np.ndarray
    slot: np.ndarray
    error: np.ndarray


@dataclass
class _Task:
    """One vehicle's preparation state."""

    step: Step = Step.WAIT
    since: float = 0.0
    next_try: float = 0.0
    ground_z: float | None = None  # local z when it armed, m
    target: np.ndarray | None = None  # PX4: local position setpoint while climbing/ready
    stale: bool = False
    late: bool = False  # its last TIMESYNC round trip over gcs.max_round_trip
    late_since: float = 0.0  # when it was found late, GCS s
    #: Since when the formation cycle has not seen it (stale or late), GCS s: None while
    #: it is seen, -inf until it is first seen in the formation (it never coasts then).
    unseen_since: float | None = -math.inf
    origin_next: float = 0.0  # next GPS_GLOBAL_ORIGIN / HOME_POSITION request
    param_tries: int = 0  # PARAM_SETs of the setpoint-loss action sent so far
    reboots: int = 0  # the vehicle's reboots (fleet.py) this task knows of
    streams_next: float = 0.0  # next stream request to a vehicle heard without positions


class Manager:
    """Sequences the mission's vehicles and flies the formation (see the module docstring)."""

    def __init__(self, mission: Mission, fleet: Fleet | None = None) -> None:
        self.mission = mission
        self.fleet = fleet or Fleet(mission)
        self.params = mission.formation
        self.gcs = mission.gcs
        self.phase = Phase.CONNECT
        self.phase_since = 0.0
        self.commands = Commands()
        self.external_leader = mission.leader.mode == "external"
        self.profile = None if self.external_leader else LeaderProfile(mission.leader)
        self.tasks = {v.sysid: _Task() for v in mission.vehicles}
        self.followers = [self.fleet.vehicles[v.sysid] for v in mission.followers]
        self._follower_ids = [v.sysid for v in mission.followers]  # by follower row
        self.slots = np.array([v.slot for v in mission.followers], dtype=float).reshape(-1, 3)
        names = [v.name for v in mission.vehicles]
        self.metrics = FlightMetrics([v.name for v in mission.followers], names)
        self.law_state = formation.LawState()
        self.formation_start: float | None = None
        self.end_reason = ""
        #: What the vehicles do as the flight ends: the mission's end action, or hold.
        self.end_action = mission.end_action
        self.last_errors = np.full(len(self.followers), math.nan)
        self.last_command: formation.Command | None = None
        self._start = None
        self._next_heartbeat = 0.0
        self._next_setpoint = 0.0
        self._last_cycle = -math.inf
        self._leader_stale = False
        self._coasting = False  # flying the followers on a stale leader's script
        #: which slot each follower flies (row of self.slots), and the course then
        self._slot_of = np.arange(len(self.followers))
        self._assigned_course: float | None = None
        self.reassignments = 0
        #: cycles in which the safety filter changed a command, and per follower
        self.avoiding_cycles = 0
        self.avoided = np.zeros(len(self.followers), dtype=int)
        f = mission.formation
        self._limits = safety.Limits(
            separation=f.min_separation + f.separation_margin,
            horizon=f.avoid_horizon,
            reach=f.avoid_range,
            reaction=f.response_time,
            brake=f.approach_accel,
            max_speed=self.params.max_speed,
        )
        self._leader_cmd = np.full(3, math.nan)  # last velocity sent to a scripted leader
        self._leader_climb = 0.0  # m/s (NED down), sent it on top of its script's velocity
        self._leader_start: np.ndarray | None = None  # its local position at formation start
        self._follower_out: dict[int, Message | Packed] = {}
        self._moving_targets: _MovingTargets | None = None  # the last cycle's, to move on
        #: Stale followers dead-reckoned on what they were sent (_reckon): which ones,
        #: where they are taken to be and their velocity, common frame NED, m and m/s.
        self._reckoning = np.zeros(len(self.followers), dtype=bool)
        #: The velocity last sent to each follower (zero when held), NED m/s.
        self._sent_vel = np.zeros((len(self.followers), 3))
        self._reckoned_pos = np.zeros((len(self.followers), 3))
        self._reckoned_vel = np.zeros((len(self.followers), 3))
        self._flags: _DialectFlags | None = None  # the followers' dialects (_dialect_flags)
        self._params_out: list[Outgoing] = []  # PARAM_SETs of this tick
        #: Vehicles lost during the formation, by name; when each one's trouble began.
        self.lost: set[str] = set()
        self._trouble_since: dict[int, float] = {}
        #: Vehicles held at some time because their TIMESYNC came back late, by name.
        self.late: set[str] = set()
        #: Vehicles found flying at bring-up and attached without a takeoff.
        self.attached: set[str] = set()
        #: Followers being brought up again after a reboot in flight (sysids), and those
        #: that rejoined (names).
        self._rejoining: set[int] = set()
        self.rejoined: set[str] = set()
        self._operator_out: list[Outgoing] = []  # one-shot commands the operator asked for
        #: The operator's holds: of the whole formation (since when), of single followers,
        #: and the vehicles the operator landed (sysids).
        self.paused_since: float | None = None
        self.held: set[int] = set()
        self.operator_landed: set[int] = set()
        self._land_next: dict[int, float] = {}  # when to ask a landed one for LAND again
        #: The last control cycle, for the record, and how many there have been.
        self.cycle: Cycle | None = None
        self.cycles = 0
        #: Formation cycles that raised (each one held the followers).
        self.cycle_errors = 0
        #: Supervision ticks that raised; the first ends the flight in a hold, as ``failed``.
        self.tick_errors = 0
        self.failed = False
        self._sysids = tuple(v.sysid for v in mission.vehicles)  # record rows, mission order
        self._leader_row = self._sysids.index(mission.leader_vehicle.sysid)
        self._follower_rows = np.array(
            [self._sysids.index(v.sysid) for v in mission.followers], dtype=int
        )
        self._end_next_try = -math.inf
        rate = self.gcs.telemetry_rate
        self.streams = {
            mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: rate,
            # yaw: the course before moving; roll and pitch: the drag estimate (gcs/drag.py)
            mavlink.MAVLINK_MSG_ID_ATTITUDE: min(rate, 10.0),
            mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 2.0,
            # as often as the local position: outside tools check the flight from the tlog
            mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: rate,
            mavlink.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
            # PX4 streams it at 25 Hz by default; the GCS has what it sent (0: off)
            mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: 0.0,
        }

    @property
    def leader_start(self) -> np.ndarray | None:
        """Where a scripted leader's path is anchored: its local position (NED m) as the
        formation started, moved at a resume to where it stopped (None before)."""
        return self._leader_start

    # ---- helpers ---------------------------------------------------------------
    def _ms(self, now: float) -> int:
        return int(now * 1000.0) & 0xFFFFFFFF

    def _t_rel(self, now: float) -> float:
        """Seconds into the formation phase, to the microsecond (a tlog's resolution, so a
        replay makes the same decisions at the profile's boundaries as the flight did)."""
        return round(now - self.formation_start, 6)

    def _set_phase(self, phase: Phase, now: float, why: str = "") -> None:
        self.phase = phase
        self.phase_since = now
        log.info("phase %s%s", phase.value, f": {why}" if why else "")

    def _set_step(self, s: VehicleState, task: _Task, step: Step, now: float) -> None:
        if task.step != step:
            log.info("%s (%d): %s", s.name, s.sysid, step.value)
        task.step = step
        task.since = now
        task.next_try = now

    def _commanded(self) -> list[VehicleState]:
        """Vehicles this GCS flies (all but an external leader)."""
        return [
            s
            for s in self.fleet.vehicles.values()
            if not (self.external_leader and s.vehicle.is_leader)
        ]

    def _dialect(self, s: VehicleState) -> ap.Dialect:
        return ap.dialect_for(s.flavour)

    def _dialect_flags(self) -> _DialectFlags:
        """What each follower's dialect says, as arrays by follower row (looked up again
        only when a flavour changes: per follower per cycle it cost 0.5 ms at 254)."""
        key = tuple(f.flavour for f in self.followers)
        if self._flags is None or self._flags.key != key:
            ds = [ap.dialect_for(k) for k in key]
            self._flags = _DialectFlags(
                key,
                np.array([d.guided for d in ds], dtype=np.int64),
                np.array([d.holds_path for d in ds], dtype=bool),
                np.array([d.acceleration_feedforward for d in ds], dtype=bool),
            )
        return self._flags

    def _in_guided(self, s: VehicleState) -> bool:
        return s.custom_mode == self._dialect(s).guided

    # ---- input -------------------------------------------------------------------
    def on_message(self, msg: Message, now: float, heard: float | None = None) -> list[Outgoing]:
        """Take in a decoded message read at ``now`` that arrived at ``heard`` (if earlier:
        it waited in the OS's queue while the GCS was busy; the fleet takes it as heard
        then, so a burst read after a control cycle is placed as it came); returns what
        to send in response."""
        if self._start is None:
            self._start = now
            self.phase_since = now
        leader = self.fleet.leader
        before = leader.position_updates
        state = self.fleet.handle(msg, now, heard)
        if state is None:
            return []
        if msg.get_type() == "COMMAND_ACK":
            if msg.command == mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN:
                log.warning("%s (%d): reboot -> %s", state.name, state.sysid,
                            result_name(msg.result))  # fmt: skip
            self.commands.on_ack(state.sysid, msg, now)
        elif msg.get_type() == "STATUSTEXT" and msg.severity <= mavlink.MAV_SEVERITY_WARNING:
            log.info("%s (%d) says: %s", state.name, state.sysid, state.texts[-1][2])
        if (
            self.phase == Phase.FORMATION
            and state is leader
            and leader.position_updates > before
            and self._leader_in_hand(now)
            and self.paused_since is None
        ):
            return self._cycle(now)
        return []

    def _cycle(self, now: float, coast: formation.Leader | None = None) -> list[Outgoing]:
        """A control cycle (on the leader's newest sample, or ``coast``: its scripted state)."""
        try:
            return self._control_cycle(now, coast)
        except Exception:  # a cycle that fails must leave no follower on its last command
            self.cycle_errors += 1
            if self.cycle_errors == 1:
                log.exception("formation cycle failed: followers hold")
            return self._hold_followers(now)

    def _out_of_hand(self, s: VehicleState, now: float) -> str | None:
        """Why a vehicle is out of the GCS's hands — "stale", "late", "disarmed" or "out
        of its guided mode" (this last only for those the GCS flies) — or None."""
        if not s.fresh(now, self.gcs.stale_timeout):
            return "stale"
        if self._late(s, now):
            return "late"
        if not s.armed:
            return "disarmed"
        if not (self.external_leader and s.vehicle.is_leader) and not self._in_guided(s):
            return "out of its guided mode"
        return None

    def _late(self, s: VehicleState, now: float) -> bool:
        """Whether its last TIMESYNC answer came back after ``gcs.max_round_trip``: its
        telemetry is then taken to be that late too (a radio's or a loaded machine's
        queue), too late to steer anyone by. Each change is logged (and the time it went
        late, ``now``, kept), and a vehicle once late is named in the summary."""
        late = s.round_trip is not None and s.round_trip > self.gcs.max_round_trip
        task = self.tasks[s.sysid]
        if late != task.late:
            task.late = late
            if late:
                task.late_since = now
                self.late.add(s.name)
                log.warning("%s (%d) is late: TIMESYNC round trip %.2f s", s.name, s.sysid,
                            s.round_trip)  # fmt: skip
            else:
                log.info("%s (%d) is on time again (round trip %.2f s)", s.name, s.sysid,
                         s.round_trip)  # fmt: skip
        return late

    def _leader_in_hand(self, now: float) -> bool:
        """Whether the leader's state can steer the followers: fresh, armed, and (when this
        GCS flies it) in its guided mode. A rebooted or landed leader is none of these."""
        return self._out_of_hand(self.fleet.leader, now) is None

    def _hold_followers(self, now: float) -> list[Outgoing]:
        """Zero velocity to every follower (but one being brought up again), kept as its
        last setpoint."""
        ms = self._ms(now)
        out: list[Outgoing] = []
        for f in self.followers:
            if f.sysid in self._rejoining or f.sysid in self.operator_landed:
                continue
            msg = ap.velocity_setpoint(f.sysid, ms, np.zeros(3))
            self._follower_out[f.sysid] = msg
            out.append((f.sysid, msg))
        self._sent_vel[:] = 0.0
        return out

    # ---- the formation cycle ----------------------------------------------------------
    def _control_cycle(self, now: float, coast: formation.Leader | None) -> list[Outgoing]:
        """The law on the leader's newest sample (or on ``coast``, the state its script
        gives it), every position brought to ``now``."""
        leader = self.fleet.leader
        if self._leader_stale and coast is None:
            log.info("leader is back: formation law restarts")
            self._leader_stale = self._coasting = False
            self.law_state = formation.LawState()
        if coast is None and self.law_state.started and leader.boot_time < self.law_state.t:
            log.warning(
                "leader's time went back (%.3f s -> %.3f s; a reboot?): formation law restarts",
                self.law_state.t, leader.boot_time,
            )  # fmt: skip
            self.law_state = formation.LawState()
        # each sample brought forward to now by its age (from the instant it was taken,
        # gcs/fleet.py) at its own velocity: samples of different vehicles are taken at
        # different times, and the law and the figures compare positions of one instant
        followers = self.followers
        m = len(followers)
        pos = np.full((m, 3), math.nan)  # common frame
        local = np.full((m, 3), math.nan)  # each one's own local frame
        vel = np.zeros((m, 3))
        age = np.zeros(m)
        fresh = np.zeros(m, dtype=bool)
        coasting = np.zeros(m, dtype=bool)  # unseen for at most gcs.follower_coast
        unseen = np.zeros(m, dtype=bool)  # stale or late: reckoned (_reckon)
        flags = self._dialect_flags()
        guided = flags.guided
        follower_coast, stale = self.gcs.follower_coast, self.gcs.stale_timeout
        for i, (f, sysid) in enumerate(zip(followers, self._follower_ids, strict=True)):
            task = self.tasks[sysid]
            ok = f.fresh(now, stale)
            if ok != (not task.stale):
                task.stale = not ok
                log.info("%s (%d) %s", f.name, sysid, "is stale" if task.stale else "rejoined")
            late = self._late(f, now)
            flown = (
                task.step == Step.READY and f.armed and f.custom_mode == guided[i]
                and sysid not in self.held and sysid not in self.operator_landed
            )  # fmt: skip
            fresh[i] = ok and flown and not late
            unseen[i] = not ok or late
            if not unseen[i]:
                task.unseen_since = None
            elif task.unseen_since is None:  # unseen from when it went stale or was found late
                stale_at = now if ok or f.sample_at is None else f.stale_at(stale)
                task.unseen_since = min(stale_at, task.late_since if late else now)
            # its slot's motion for less than follower_coast of the time it has been unseen
            coasting[i] = (
                unseen[i] and flown and f.sample_at is not None and f.origin_offset is not None
                and now - task.unseen_since < follower_coast
            )  # fmt: skip
        # every placed sample at once (common_pos, _age): a row per follower cost more
        placed = [
            i for i, f in enumerate(followers)
            if f.local_pos is not None and f.origin_offset is not None
        ]  # fmt: skip
        if placed:
            at = [followers[i].sample_at for i in placed]
            local[placed] = [followers[i].local_pos for i in placed]
            pos[placed] = local[placed] + [followers[i].origin_offset for i in placed]
            vel[placed] = [
                _UNKNOWN if followers[i].local_vel is None else followers[i].local_vel
                for i in placed
            ]
            taken = np.array([math.nan if t is None else t for t in at])
            age[placed] = np.nan_to_num(np.clip(now - taken, 0.0, MAX_EXTRAPOLATION))
        pos += vel * age[:, None]
        local += vel * age[:, None]
        measured = pos.copy()  # for the record: what telemetry says
        seen = self._reckon(now, unseen, pos, vel)  # pos: the unseen ones' rows too
        moved = self._reckoning
        local[moved] += pos[moved] - measured[moved]  # a PX4 one's position target with it
        if coast is None:
            coast = formation.Leader(
                leader.boot_time,
                leader.common_pos,
                leader.local_vel,
                leader.yaw,
                _age(leader, now),
            )
        slots = self._assigned_slots(pos, coast)
        before = self.law_state
        cmd, self.law_state = formation.step(
            self.params,
            before,
            coast,
            formation.Followers(pos, vel, slots, fresh, coasting),
            self._plan(now),
        )
        safe = self._keep_apart(cmd, pos, seen, coast)
        if safe is not cmd:
            changed = np.any(safe.vel[:, :2] != cmd.vel[:, :2], axis=1)
            self.law_state = formation.overridden(self.law_state, before, changed, vel)
            cmd = safe
        self.last_command = cmd
        # a saturated command carries no acceleration: no drag to hold either
        held = cmd.valid & ~cmd.saturated
        accel = cmd.acc.copy()
        drags = np.where(flags.acceleration_feedforward, [f.drag.k for f in followers], 0.0)
        accel[held] = drag.feedforward(accel[held], cmd.vel[held], drags[held])
        out = self._setpoints(now, cmd, accel, local, flags.holds_path)
        errors = np.where(fresh, np.linalg.norm(cmd.slot_pos - pos, axis=1), math.nan)
        self.last_errors = errors
        self._last_cycle = now
        vel[np.isnan(measured[:, 0])] = math.nan
        self._record_cycle(now, cmd, errors, measured, vel)
        return out

    def _setpoints(
        self,
        now: float,
        cmd: formation.Command,
        accel: np.ndarray,
        local: np.ndarray,
        holds_path: np.ndarray,
    ) -> list[Outgoing]:
        """Every follower's setpoint for this cycle, packed at once (but for one being
        brought up again, whose own sequence talks to it, or one landing): ``cmd``'s
        velocity with ``accel`` fed forward (NED m/s²) where valid, else zero velocity.

        Where the autopilot does not integrate the velocity itself (PX4, not
        ``Dialect.holds_path``), a valid one carries a position target too: where the
        follower is by now (``local``, its local NED, m), half a cycle on (a cycle runs
        on each of the leader's samples, asked for at ``telemetry_rate``), so that the
        target is where it is on average until the next one and asks nothing of the
        velocity. When setpoints stop, it then slows towards it as its leader slows
        towards its own last target. Only with telemetry of POSITION_TARGET_RATE or more.
        ``now``: the cycle's time, s; ``holds_path``: each follower's
        ``Dialect.holds_path``."""
        sending = [
            i for i, sysid in enumerate(self._follower_ids)
            if sysid not in self._rejoining and sysid not in self.operator_landed
        ]  # fmt: skip
        if not sending:
            return []
        rows = np.array(sending)
        valid = cmd.valid[rows]
        vel = np.where(valid[:, None], cmd.vel[rows], 0.0)
        acc = accel[rows] if self.params.accel_feedforward else math.nan
        acc = np.where(valid[:, None], acc, math.nan)
        yaw = np.where(valid, cmd.yaw[rows], math.nan)
        pos = np.full((len(rows), 3), math.nan)
        if self.gcs.telemetry_rate >= POSITION_TARGET_RATE:
            flown_from = valid & ~holds_path[rows]
            # half a cycle on: a cycle runs on each of the leader's samples
            lead = 0.5 / self.gcs.telemetry_rate
            pos[flown_from] = local[rows[flown_from]] + vel[flown_from] * lead
        targets = np.array(self._follower_ids)[rows]
        self._sent_vel[rows] = vel
        msgs = ap.velocity_setpoints(targets, self._ms(now), vel, acc, yaw, pos)
        self._moving_targets = _MovingTargets(targets, vel, acc, yaw, pos, now, msgs)
        out = list(zip(targets.tolist(), msgs, strict=True))
        self._follower_out.update(out)
        return out

    def _reckon(
        self, now: float, unseen: np.ndarray, pos: np.ndarray, vel: np.ndarray
    ) -> np.ndarray:
        """Where each ``unseen`` follower (stale, or late) is taken to be, and how fast it
        flies: from its sample when it was last seen (brought to the cycle instant as the
        fresh ones are), on the velocities the GCS has sent it since, which it takes up
        through a first-order lag of ``formation.response_time`` (a held one slows down
        along its way, one flying its slot's motion turns with it). One that cannot be
        placed (a reboot forgot its origin) is not reckoned. ``pos`` (M, 3) is written
        for those rows; returns the velocities (M, 3) the others are kept clear of them
        with (the reported ones for the rest), common frame NED, m and m/s."""
        dt = min(max(now - self._last_cycle, 0.0), 1.0)
        seen = vel.copy()
        placed = np.all(np.isfinite(pos), axis=1)
        started = unseen & placed & ~self._reckoning
        self._reckoned_pos[started] = pos[started]
        self._reckoned_vel[started] = np.nan_to_num(vel[started])
        going = unseen & placed & self._reckoning
        if going.any():
            take = 1.0 - math.exp(-dt / max(self.params.response_time, 1e-3))
            gap = self._sent_vel[going] - self._reckoned_vel[going]
            self._reckoned_vel[going] += gap * take
            self._reckoned_pos[going] += self._reckoned_vel[going] * dt
        self._reckoning = going | started
        pos[self._reckoning] = self._reckoned_pos[self._reckoning]
        seen[self._reckoning] = self._reckoned_vel[self._reckoning]
        return seen

    def _keep_alive(self, now: float) -> list[Outgoing]:
        """Every follower's last setpoint again (leader telemetry slower than the setpoint
        rate), each last cycle's position target moved on to ``now`` (s) at its velocity:
        sent as it was, a target left behind would pull a PX4 follower back at MPC_XY_P
        times the distance (1.4 m/s after 0.5 s at 3 m/s)."""
        again: dict[int, Message | Packed] = {}
        last = self._moving_targets
        targeted = np.zeros(0, dtype=bool) if last is None else np.isfinite(last.pos).all(axis=1)
        if targeted.any():
            sent = zip(last.targets.tolist(), last.msgs, strict=True)
            current = np.array([self._follower_out.get(t) is m for t, m in sent])
            moving = current & targeted
            if moving.any():
                pos = last.pos[moving] + last.vel[moving] * (now - last.at)
                msgs = ap.velocity_setpoints(
                    last.targets[moving], self._ms(now), last.vel[moving], last.acc[moving],
                    last.yaw[moving], pos,
                )  # fmt: skip
                again = dict(zip(last.targets[moving].tolist(), msgs, strict=True))
        return [(sysid, again.get(sysid, msg)) for sysid, msg in self._follower_out.items()]

    def _assigned_slots(self, pos: np.ndarray, leader: formation.Leader) -> np.ndarray:
        """The slots (M, 3) the followers fly, in follower order: the mission's, or with
        ``formation.reassign`` handed to the nearest followers when the formation starts
        and whenever its frame has turned ``reassign_turn`` since (a reversal)."""
        p = self.params
        if not p.reassign:
            return self.slots
        course = self.law_state.course if self.law_state.started else leader.yaw
        turned = (
            math.inf
            if self._assigned_course is None
            else abs(formation.wrap(course - self._assigned_course))
        )
        if turned >= p.reassign_turn:
            targets = formation.slot_positions(leader.pos, formation.rotation(course), self.slots)
            perm = safety.assign(pos, targets)
            moved = perm != self._slot_of
            if moved.any():
                log.log(
                    logging.INFO if self._assigned_course is None else logging.WARNING,
                    "slots handed to the nearest followers: %s",
                    ", ".join(
                        f"{f.name} -> slot of {self.followers[perm[i]].name}"
                        for i, f in enumerate(self.followers)
                        if moved[i]
                    ),
                )
                self.reassignments += 1
                if self.law_state.integral is not None:
                    integral = self.law_state.integral.copy()
                    integral[moved] = 0.0
                    self.law_state = replace(self.law_state, integral=integral)
            self._slot_of, self._assigned_course = perm, course
        return self.slots[self._slot_of]

    def _keep_apart(
        self, cmd: formation.Command, pos: np.ndarray, vel: np.ndarray, leader: formation.Leader
    ) -> formation.Command:
        """The law's commands through the safety filter (gcs/safety.py): no two vehicles,
        the leader included, closer than ``min_separation``. A changed command carries no
        acceleration feedforward and is no faster than ``max_speed``."""
        p = self.params
        everyone = np.vstack([cmd.leader_pos[None, :], pos])
        velocities = np.vstack([np.asarray(leader.vel, dtype=float)[None, :], vel])
        way = np.hypot(*(cmd.slot_pos[:, :2] - pos[:, :2]).T)  # each stops in its slot
        planned = np.full((len(everyone), 2), math.nan)
        planned[0] = self._leader_cmd[:2]  # a scripted leader's velocity this cycle
        out = safety.filter_commands(
            everyone, velocities, np.arange(1, len(pos) + 1), cmd.vel[:, :2], cmd.valid,
            self._limits, np.where(np.isfinite(way), way, math.inf), planned,
            np.asarray(leader.vel, dtype=float)[:2],
        )  # fmt: skip
        if not out.changed.any():
            return cmd
        self.avoiding_cycles += 1
        self.avoided += out.changed
        new_vel, new_acc = cmd.vel.copy(), cmd.acc.copy()
        speed = np.hypot(out.vel[:, 0], out.vel[:, 1])
        fast = speed > p.max_speed
        new_vel[:, :2] = out.vel
        new_vel[fast, :2] *= (p.max_speed / speed[fast])[:, None]
        new_acc[out.changed] = 0.0
        return replace(cmd, vel=new_vel, acc=new_acc, saturated=cmd.saturated | out.changed)

    def _drag(self, s: VehicleState) -> float:
        """The drag to feed forward to this vehicle's acceleration setpoints, 1/s (the
        followers' is taken for all of them at once in the cycle, by the same rule)."""
        return s.drag.k if self._dialect(s).acceleration_feedforward else 0.0

    def _plan(self, now: float) -> formation.LeaderPlan | None:
        """A scripted leader's commanded motion now (the profile's, with the correction
        last sent on top of its velocity), for the law's feedforward."""
        if self.profile is None:
            return None
        t_rel = self._t_rel(now)
        c = self.profile.at(t_rel)
        rate, rate_acc = self.profile.smoothed_course_rate(t_rel, self.params.course_rate_window)
        vel = np.array([c.vel[0], c.vel[1], self._leader_climb])
        return formation.LeaderPlan(vel, np.array([c.acc[0], c.acc[1], 0.0]), rate, rate_acc)

    def _record_cycle(
        self,
        now: float,
        cmd: formation.Command,
        errors: np.ndarray,
        pos: np.ndarray,
        vel: np.ndarray,
    ) -> None:
        """Keep the cycle (``self.cycle``) and feed the figures; rows in mission order."""
        t_rel = self._t_rel(now)
        if self.profile is not None:
            c = self.profile.at(t_rel)
            segment, label = c.index, c.label
        else:
            segment, label = 0, "external"
        n = len(self._sysids)
        lead, rows = self._leader_row, self._follower_rows
        all_pos = np.full((n, 3), math.nan)
        all_vel = np.full((n, 3), math.nan)
        all_pos[lead], all_vel[lead] = cmd.leader_pos, self.fleet.leader.local_vel
        all_pos[rows], all_vel[rows] = pos, vel
        command = np.full((n, 3), math.nan)
        command[lead] = self._leader_cmd
        command[rows] = np.where(cmd.valid[:, None], cmd.vel, 0.0)
        slot = np.full((n, 3), math.nan)
        slot[rows] = cmd.slot_pos
        error = np.full(n, math.nan)
        error[rows] = errors
        self.cycle = Cycle(
            t_rel, now, segment, label, self._sysids, all_pos, all_vel, command, slot, error
        )
        self.cycles += 1
        speeds = np.hypot(all_vel[:, 0], all_vel[:, 1])
        self.metrics.add(t_rel, segment, label, errors, all_pos, speeds)

    # ---- the supervisor ----------------------------------------------------------------
    def tick(self, now: float) -> list[Outgoing]:
        """Fixed-rate supervision at ``now``: sequencing, the scripted leader, failsafes."""
        if self._start is None:
            self._start = now
            self.phase_since = now
        out: list[Outgoing] = []
        if now >= self._next_heartbeat:
            self._next_heartbeat = now + 1.0
            if any(s.heartbeat_at is not None for s in self.fleet.vehicles.values()):
                # one per link, not one per vehicle; every vehicle answers the TIMESYNC
                out.append((BROADCAST, ap.heartbeat()))
                out.append((BROADCAST, ap.timesync(self.fleet.timesync(now))))
        setpoint_due = now >= self._next_setpoint
        if setpoint_due:
            self._next_setpoint = now + 1.0 / self.gcs.rate
        try:
            out += self._supervise(now, setpoint_due)
        except Exception as err:  # a GCS fault must end in a hold, never in a dead GCS
            out += self._internal_error(err, now)
        out += self.commands.tick(now)
        out += self._operator_out
        self._operator_out = []
        return out

    def _supervise(self, now: float, setpoint_due: bool) -> list[Outgoing]:
        out: list[Outgoing] = []
        if self.phase == Phase.CONNECT:
            self._connect(now)
        if self.phase == Phase.PREPARE:
            out += self._prepare(now, setpoint_due)
        if self.phase == Phase.FORMATION:
            out += self._formation(now, setpoint_due)
        if self.phase == Phase.END:
            out += self._end(now, setpoint_due)
        return out

    def _internal_error(self, err: Exception, now: float) -> list[Outgoing]:
        """A supervision tick that raised: logged with its traceback, counted, and the
        flight ended as the failsafes end it — every vehicle told to hold, the phase
        ``failed`` once they do (or at once, if ending is what failed)."""
        self.tick_errors += 1
        if self.tick_errors == 1:
            log.exception("ground station fault: every vehicle holds")
        if self.phase in (Phase.DONE, Phase.FAILED):
            return []
        self.failed = True
        self.end_reason = f"ground station fault: {type(err).__name__}: {err}"
        if self.phase == Phase.END:
            self._set_phase(Phase.FAILED, now, self.end_reason)
            return []
        self.end_action = "hold"
        self._set_phase(Phase.END, now, f"hold ({self.end_reason})")
        try:
            return self._hold_followers(now) + self._end(now, True)
        except Exception:
            self._set_phase(Phase.FAILED, now, self.end_reason)
            return []

    def request_reboot(self, sysid: int) -> str:
        """The operator's ``reboot SYSID``: MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN to a disarmed
        vehicle, sent once (re-sent, it could restart the vehicle again once back); the
        answer is logged. An armed one is refused here (autopilots refuse it too:
        ArduCopter SITL answers FAILED)."""
        s = self.fleet.vehicles.get(sysid)
        if s is None:
            return f"reboot: sysid {sysid} is not a mission vehicle"
        if s.armed:
            return f"reboot: {s.name} ({sysid}) is armed; disarm it first"
        self._operator_out.append((sysid, ap.reboot(sysid)))
        return f"reboot sent to {s.name} ({sysid})"

    def _connect(self, now: float) -> None:
        missing = [s for s in self.fleet.vehicles.values() if s.heartbeat_at is None]
        if not missing:
            names = ", ".join(
                f"{s.name} ({s.sysid}, {s.flavour})" for s in self.fleet.vehicles.values()
            )
            self._set_phase(Phase.PREPARE, now, f"all vehicles heard: {names}")
            return
        timeout = self.gcs.connect_timeout
        if timeout and now - self.phase_since > timeout:
            names = ", ".join(f"{s.name} (sysid {s.sysid})" for s in missing)
            self.end_reason = f"never heard from {names} within {timeout:g} s"
            self._set_phase(Phase.FAILED, now, self.end_reason)

    def _request_streams(self, s: VehicleState) -> None:
        for msg_id, rate in self.streams.items():
            name = mavlink.mavlink_map[msg_id].msgname
            self.commands.submit(
                s.sysid, ap.message_interval(s.sysid, msg_id, rate), f"stream {name}"
            )

    def _request_origin(self, s: VehicleState, task: _Task, now: float) -> None:
        """Ask for GPS_GLOBAL_ORIGIN every 2 s until the vehicle reports it (an origin from
        its home is a stand-in), and for HOME_POSITION until some origin is known."""
        if s.origin_reported or s.vehicle.origin is not None or now < task.origin_next:
            return
        task.origin_next = now + 2.0
        wanted = [(mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN, "request GPS_GLOBAL_ORIGIN")]
        if s.origin is None:
            wanted.append((mavlink.MAVLINK_MSG_ID_HOME_POSITION, "request HOME_POSITION"))
        for msg_id, label in wanted:
            if not self.commands.busy(s.sysid, label):
                self.commands.submit(s.sysid, ap.request_message(s.sysid, msg_id), label)

    def _prepare(self, now: float, setpoint_due: bool) -> list[Outgoing]:
        timeout = self.gcs.prepare_timeout
        if timeout and now - self.phase_since > timeout:
            return self._give_up_preparing(now, timeout)
        out: list[Outgoing] = self._params_out
        self._params_out = []
        ready = True
        for s in self.fleet.vehicles.values():
            task = self.tasks[s.sysid]
            self._request_origin(s, task, now)
            if self.external_leader and s.vehicle.is_leader:
                self._watch(s, task, now)
            else:
                self._sequence(s, task, now)
                if setpoint_due and task.target is not None:
                    out.append((s.sysid, ap.position_setpoint(s.sysid, self._ms(now), task.target)))
            ready &= _ready(s, task)
        if ready:
            for s in self.fleet.vehicles.values():
                self.tasks[s.sysid].reboots = s.reboots
            self.formation_start = now
            self.law_state = formation.LawState()
            leader = self.fleet.leader
            if self.profile is not None:
                task = self.tasks[leader.sysid]
                self._leader_start = leader.local_pos.copy()
                self._leader_start[2] = task.ground_z - leader.vehicle.takeoff_altitude
            self._set_phase(Phase.FORMATION, now, f"{self.mission.flight_duration:g} s")
            out += self._formation(now, True)
        return out

    def _give_up_preparing(self, now: float, timeout: float) -> list[Outgoing]:
        """Bring-up took longer than ``timeout``: say who was not ready and why, and end
        with every vehicle in the air holding."""
        stuck = []
        for s in self.fleet.vehicles.values():
            task = self.tasks[s.sysid]
            if _ready(s, task):
                continue
            step = task.step.value if task.step != Step.READY else "origin"
            said = f", last said: {s.texts[-1][2].strip()!r}" if s.texts else ""
            stuck.append(f"{s.name} ({s.sysid}) at {step}{said}")
        self.end_reason = f"not ready within {timeout:g} s: " + "; ".join(stuck)
        self.end_action = "hold"
        self._set_phase(Phase.END, now, f"hold ({self.end_reason})")
        return self._end(now, True)

    def _watch(self, s: VehicleState, task: _Task, now: float) -> None:
        """An external leader: ask for its telemetry; ready once it is seen flying level."""
        if task.step == Step.WAIT:
            self._request_streams(s)
            self._set_step(s, task, Step.STREAMS, now)
        elif task.step == Step.STREAMS and s.fresh(now, self.gcs.stale_timeout) and _airborne(s):
            self._set_step(s, task, Step.READY, now)

    def _sequence(self, s: VehicleState, task: _Task, now: float) -> None:
        d = self._dialect(s)
        step = task.step
        # where the sequence goes once the streams (and the loss action) are set
        after = Step.MODE if d.takeoff_by_command else Step.PRESTREAM
        if step == Step.WAIT:
            self._request_streams(s)
            self._set_step(s, task, Step.STREAMS, now)
        elif step == Step.STREAMS:
            if not self.commands.busy(s.sysid):
                self._set_step(s, task, Step.LOSS_ACTION if d.loss_params else after, now)
        elif step == Step.LOSS_ACTION:
            if self._loss_action_set(s, task, d, now):
                self._set_step(s, task, after, now)
        elif step == Step.PRESTREAM:
            # PX4 needs setpoints streaming before OFFBOARD: hold where it stands
            if s.local_pos is None:
                task.since = now
            elif task.target is None:
                task.target = s.local_pos.copy()
                task.since = now
            elif now - task.since >= d.prestream:
                self._set_step(s, task, Step.MODE, now)
        elif step == Step.MODE:
            if self._in_guided(s):
                self._set_step(s, task, Step.ARM, now)
            elif now >= task.next_try:
                task.next_try = now + MODE_RETRY
                self.commands.submit(
                    s.sysid, d.set_mode(s.sysid, d.guided), "mode " + d.mode_name(d.guided)
                )
        elif step == Step.ARM:
            if not self._in_guided(s):
                log.info(
                    "%s (%d): mode is %s, not %s",
                    s.name,
                    s.sysid,
                    d.mode_name(s.custom_mode),
                    d.mode_name(d.guided),
                )
                self._set_step(s, task, Step.MODE, now)
            elif s.armed and _airborne(s):
                # attach: flying already (a GCS restarted mid-flight), at its altitude
                task.ground_z = float(s.local_pos[2]) + s.vehicle.takeoff_altitude
                task.target = s.local_pos.copy()
                self.attached.add(s.name)
                log.info("%s (%d) is flying already: attached where it is, no takeoff",
                         s.name, s.sysid)  # fmt: skip
                self._set_step(s, task, Step.READY, now)
            elif s.armed:
                task.ground_z = float(s.local_pos[2]) if s.local_pos is not None else None
                if d.takeoff_by_command:
                    self._set_step(s, task, Step.TAKEOFF, now)
                else:
                    task.target = s.local_pos.copy() - [0.0, 0.0, s.vehicle.takeoff_altitude]
                    self._set_step(s, task, Step.CLIMB, now)
            elif now >= task.next_try:
                task.next_try = now + ARM_RETRY
                self.commands.submit(s.sysid, ap.arm(s.sysid), "arm")
        elif step == Step.TAKEOFF:
            if not s.armed:
                self._set_step(s, task, Step.ARM, now)
            elif self.commands.result(s.sysid, "takeoff") == mavlink.MAV_RESULT_ACCEPTED:
                self.commands.forget(s.sysid, "takeoff")
                self._set_step(s, task, Step.CLIMB, now)
            elif self._leaving_ground(s, task):
                # its ACK was lost or late, and the next try refused: it is climbing
                log.info("%s (%d) is climbing: its takeoff was taken", s.name, s.sysid)
                self.commands.forget(s.sysid, "takeoff")
                self._set_step(s, task, Step.CLIMB, now)
            elif now >= task.next_try and not self.commands.busy(s.sysid, "takeoff"):
                task.next_try = now + COMMAND_RETRY
                home_amsl = s.home.alt if s.home is not None else None
                self.commands.submit(
                    s.sysid, d.takeoff(s.sysid, s.vehicle.takeoff_altitude, home_amsl), "takeoff"
                )
        elif step == Step.CLIMB:
            if not s.armed:
                log.warning("%s (%d) disarmed while climbing", s.name, s.sysid)
                task.target = None if d.takeoff_by_command else task.target
                self._set_step(s, task, Step.ARM, now)
            elif self._climbed(s, task):
                self._set_step(s, task, Step.READY, now)
            elif now - task.since > CLIMB_TIMEOUT and d.takeoff_by_command:
                log.warning("%s (%d) has not reached altitude; asking again", s.name, s.sysid)
                self._set_step(s, task, Step.TAKEOFF, now)
        elif step == Step.READY:
            if not s.armed:
                log.warning("%s (%d) disarmed while waiting", s.name, s.sysid)
                self._set_step(s, task, Step.ARM, now)
            elif not self._in_guided(s):
                log.warning("%s (%d) left %s", s.name, s.sysid, d.mode_name(d.guided))
                self._set_step(s, task, Step.MODE, now)

    def _loss_action_set(self, s: VehicleState, task: _Task, d: ap.Dialect, now: float) -> bool:
        """Whether the vehicle has confirmed its setpoint-loss action (PARAM_VALUE read back);
        until then a PARAM_SET goes out every PARAM_RETRY s, trying the older name after
        PARAM_TRIES. A vehicle whose action cannot be confirmed is never armed: losing the
        GCS would send it home across the others."""
        action = self.gcs.setpoint_loss
        for name, values in d.loss_params:
            if s.params.get(name) == values[action]:
                log.info("%s (%d): setpoint loss -> %s (%s = %d)", s.name, s.sysid, action,
                         name, values[action])  # fmt: skip
                return True
        if now >= task.next_try:
            task.next_try = now + PARAM_RETRY
            if task.param_tries == PARAM_TRIES * len(d.loss_params):
                log.error(
                    "%s (%d): cannot set its setpoint-loss action (%s not confirmed); it will "
                    "not be armed", s.name, s.sysid, " or ".join(n for n, _ in d.loss_params),
                )  # fmt: skip
            name, values = d.loss_params[
                min(task.param_tries // PARAM_TRIES, len(d.loss_params) - 1)
            ]
            task.param_tries += 1
            self._params_out.append(
                (s.sysid, ap.param_set(s.sysid, name, values[action], d.flavour))
            )
        return False

    def _leaving_ground(self, s: VehicleState, task: _Task) -> bool:
        """Armed and climbing out: a third of the takeoff altitude above where it was armed,
        or telling so (EXTENDED_SYS_STATE taking off or in the air)."""
        if s.landed_state in (mavlink.MAV_LANDED_STATE_TAKEOFF, mavlink.MAV_LANDED_STATE_IN_AIR):
            return True
        if s.local_pos is None or task.ground_z is None:
            return False
        return task.ground_z - float(s.local_pos[2]) > s.vehicle.takeoff_altitude / 3.0

    def _climbed(self, s: VehicleState, task: _Task) -> bool:
        if s.local_pos is None or task.ground_z is None:
            return False
        climbed = task.ground_z - float(s.local_pos[2])
        return (
            climbed >= CLIMB_DONE * s.vehicle.takeoff_altitude and abs(float(s.local_vel[2])) < 0.3
        )

    def _formation(self, now: float, setpoint_due: bool) -> list[Outgoing]:
        t_rel = self._t_rel(now)
        if t_rel >= self.mission.flight_duration and self.paused_since is None:
            self.end_reason = "flight complete"
            self._set_phase(Phase.END, now, f"{self.mission.end_action} ({self.end_reason})")
            return self._end(now, True)
        leader = self.fleet.leader
        self._watch_for_losses(now)
        self._keep_landing(now)
        out = self._bring_back(now, setpoint_due)
        if not setpoint_due:
            return out
        ms = self._ms(now)
        self._leader_climb = 0.0  # unless the leader is flown by velocity below
        if self.paused_since is not None:  # the operator's hold: nobody moves
            if not self.external_leader and leader.sysid not in self.operator_landed:
                out.append((leader.sysid, ap.velocity_setpoint(leader.sysid, ms, np.zeros(3))))
            return out + self._hold_followers(now)
        if (
            self.profile is not None
            and self._leader_start is not None
            and leader.sysid not in self.operator_landed
        ):
            # the scripted leader flies the profile from where the formation started: by
            # velocity on ArduCopter (its altitude held), by position + velocity on PX4
            c = self.profile.at(t_rel)
            pos = self._leader_start.copy()
            pos[:2] += self.profile.path(t_rel)
            vel = np.array([c.vel[0], c.vel[1], 0.0])
            acc = np.array([c.acc[0], c.acc[1], 0.0])
            acc = drag.feedforward(acc, vel, self._drag(leader))
            if self._dialect(leader).holds_path:
                self._leader_climb = self._climb(leader, now, pos)
                vel[2] += self._leader_climb
                setpoint = ap.velocity_setpoint(leader.sysid, ms, vel, acc, hold_yaw=False)
            else:
                setpoint = ap.trajectory_setpoint(leader.sysid, ms, pos, vel, acc)
            out.append((leader.sysid, setpoint))
            self._leader_cmd = vel
        why = self._out_of_hand(leader, now)
        if why == "stale" and self._may_coast(leader, now):
            if not self._leader_stale:
                log.warning(
                    "leader is stale: followers fly on its script for up to %.1f s",
                    self.gcs.leader_coast,
                )
                self._leader_stale = self._coasting = True
            out += self._cycle(now, self._scripted_leader(leader, now))
        elif why is not None:
            if not self._leader_stale or self._coasting:
                log.warning("leader is %s: followers hold", why)
                self._leader_stale, self._coasting = True, False
            out += self._hold_followers(now)
        elif now - self._last_cycle > self.gcs.stale_timeout:
            # no cycle for a while (each failed, or none ran): never re-send an old command
            out += self._hold_followers(now)
        elif now - self._last_cycle > 2.5 / self.gcs.rate:
            # leader telemetry slower than the setpoint rate: keep the followers' stream alive
            out += self._keep_alive(now)
        return out

    def _climb(self, leader: VehicleState, now: float, pos: np.ndarray) -> float:
        """The vertical velocity a scripted leader flown by velocity gets to hold the
        script's altitude (local NED down, m/s): LEADER_ALTITUDE_GAIN x its height off
        ``pos``'s (its sample brought to ``now``), at most LEADER_CLIMB_MAX; none while its
        telemetry is stale.

        Across the ground none: ArduCopter integrates the velocity into a position target
        of its own, so it flies the script's path from where it is. A correction from the
        GCS as well, on positions that come late and noisy, flew the formation worse in
        gusts (turn peak 0.15 m against 0.11) and chased the lag of every start from a
        hover."""
        if leader.local_pos is None or not leader.fresh(now, self.gcs.stale_timeout):
            return 0.0
        down = leader.local_pos[2] + leader.local_vel[2] * _age(leader, now)
        gain = LEADER_ALTITUDE_GAIN * (pos[2] - down)
        return min(max(float(gain), -LEADER_CLIMB_MAX), LEADER_CLIMB_MAX)

    def _bring_back(self, now: float, setpoint_due: bool) -> list[Outgoing]:
        """A follower that rebooted in flight (its time went back: on the ground, disarmed,
        its streams gone) is brought up again the way it was at first (streams, loss
        action, mode, arm, takeoff) and rejoins the formation once ready, its integrator
        reset; until then it gets no formation setpoint (one would cancel its takeoff).
        A follower merely disarmed (a pilot's kill switch) is never re-armed."""
        out: list[Outgoing] = []
        for s in self.fleet.vehicles.values():
            task = self.tasks[s.sysid]
            self._request_origin(s, task, now)  # a rebooted vehicle's origin, afresh
            # heard, but no positions: a rebooted autopilot has forgotten its streams
            # (ArduCopter then sends HEARTBEAT only); the next one shows its new time
            heard_only = s.heard(now) and not s.fresh(now, self.gcs.stale_timeout)
            if heard_only and now >= task.streams_next and not self.commands.busy(s.sysid):
                task.streams_next = now + STREAM_RETRY
                self._request_streams(s)
        for f in self.followers:
            task = self.tasks[f.sysid]
            if f.sysid in self.operator_landed:
                continue  # the operator landed it: never brought up again
            if f.reboots > task.reboots:
                log.warning("%s (%d) rebooted: bringing it up again to rejoin", f.name, f.sysid)
                self.tasks[f.sysid] = task = _Task(reboots=f.reboots, since=now)
                self._rejoining.add(f.sysid)
                self._follower_out.pop(f.sysid, None)
            if f.sysid not in self._rejoining:
                continue
            self._sequence(f, task, now)
            if setpoint_due and task.target is not None:
                out.append((f.sysid, ap.position_setpoint(f.sysid, self._ms(now), task.target)))
            if _ready(f, task):
                self._rejoining.discard(f.sysid)
                self.rejoined.add(f.name)
                self.lost.discard(f.name)
                log.info("%s (%d) rejoined the formation", f.name, f.sysid)
        out += self._params_out
        self._params_out = []
        return out

    def _may_coast(self, leader: VehicleState, now: float) -> bool:
        """Whether the followers may fly on a stale leader's script: this GCS flies it
        along one, and its last sample is no more than ``gcs.leader_coast`` s past stale."""
        return (
            self.profile is not None
            and self._leader_start is not None
            and leader.sample_at is not None
            and leader.common_pos is not None
            and now - leader.sample_at <= self.gcs.stale_timeout + self.gcs.leader_coast
        )

    def _scripted_leader(self, leader: VehicleState, now: float) -> formation.Leader:
        """A stale scripted leader's state at ``now``: its last sample moved on along the
        script's path since, at the script's velocity; its time runs on from the sample."""
        assert self.profile is not None and leader.sample_at is not None
        pos = leader.common_pos.copy()
        pos[:2] += self.profile.path(self._t_rel(now)) - self.profile.path(
            self._t_rel(leader.sample_at)
        )
        c = self.profile.at(self._t_rel(now))
        vel = np.array([c.vel[0], c.vel[1], 0.0])
        return formation.Leader(leader.boot_time + now - leader.sample_at, pos, vel, leader.yaw)

    def _watch_for_losses(self, now: float) -> None:
        """Name a vehicle lost once it has been out of the GCS's hands for LOST_AFTER s."""
        for s in self.fleet.vehicles.values():
            why = None if s.sysid in self.operator_landed else self._out_of_hand(s, now)
            if why == "disarmed" and self.external_leader and s.vehicle.is_leader:
                why = None  # a leader flown by someone else is only watched
            if why is None:
                self._trouble_since.pop(s.sysid, None)
                continue
            since = self._trouble_since.setdefault(s.sysid, now)
            if now - since >= LOST_AFTER and s.name not in self.lost:
                self.lost.add(s.name)
                log.warning("%s (%d) lost: %s for %.1f s", s.name, s.sysid, why, now - since)

    def _hold_altitude(self, s: VehicleState) -> float:
        """Vertical speed that keeps a vehicle at its takeoff altitude, m/s (NED, down +)."""
        task = self.tasks[s.sysid]
        if s.local_pos is None or task.ground_z is None:
            return 0.0
        target = task.ground_z - s.vehicle.takeoff_altitude
        v = self.params.vertical_kp * (target - float(s.local_pos[2]))
        return float(np.clip(v, -self.params.max_climb, self.params.max_climb))

    # ---- the operator's controls ------------------------------------------------------------
    def operate(self, action: str, sysid: int | None, now: float) -> str:
        """The operator's ``action`` (OPERATOR_ACTIONS) on every vehicle or on ``sysid``;
        returns what was done. Raises OperatorError when it cannot be taken now."""
        if action not in OPERATOR_ACTIONS:
            raise OperatorError(f"unknown action {action!r}; one of {', '.join(OPERATOR_ACTIONS)}")
        if self.phase in (Phase.DONE, Phase.FAILED):
            raise OperatorError(f"{action}: the flight is over ({self.phase.value})")
        s = None
        if sysid is not None:
            s = self.fleet.vehicles.get(sysid)
            if s is None:
                raise OperatorError(f"{action}: sysid {sysid} is not a mission vehicle")
            if action in ("resume", "abort"):
                raise OperatorError(f"{action} is for the whole fleet, not one vehicle")
        if action == "abort" or (action == "land" and s is None):
            if self.phase == Phase.END:
                raise OperatorError(f"{action}: the flight is already ending ({self.end_action})")
            self.end_action = "hold" if action == "abort" else "land"
            self.end_reason = "operator: " + ("abort to hold" if action == "abort" else "land all")
            self._set_phase(Phase.END, now, f"{self.end_action} ({self.end_reason})")
            return f"every vehicle to its {self.end_action} mode; the flight ends"
        if self.phase != Phase.FORMATION:
            raise OperatorError(f"{action}: the formation is not flying ({self.phase.value})")
        if action == "land":
            assert s is not None
            if self.external_leader and s.vehicle.is_leader:
                raise OperatorError(f"land: {s.name} ({s.sysid}) is flown by someone else")
            self.operator_landed.add(s.sysid)
            self.held.discard(s.sysid)
            self._rejoining.discard(s.sysid)
            self._land(s, now)
            return f"{s.name} ({s.sysid}) lands and leaves the formation"
        if action == "hold" and (s is None or s.vehicle.is_leader):
            if self.paused_since is not None:
                return "already holding"
            self.paused_since = now
            return "every vehicle holds (zero velocity); resume flies the formation on"
        if action == "hold":
            assert s is not None
            self.held.add(s.sysid)
            return f"{s.name} ({s.sysid}) holds, out of the formation until resume"
        return self._resume(now)

    def _land(self, s: VehicleState, now: float) -> None:
        """Ask an operator-landed vehicle for its land mode (again every MODE_RETRY s while
        it is armed and not in it)."""
        d = self._dialect(s)
        self._land_next[s.sysid] = now + MODE_RETRY
        self.commands.submit(s.sysid, d.set_mode(s.sysid, d.land), "mode " + d.mode_name(d.land))

    def _keep_landing(self, now: float) -> None:
        for sysid in self.operator_landed:
            s = self.fleet.vehicles[sysid]
            due = now >= self._land_next.get(sysid, 0.0) and not self.commands.busy(sysid)
            if due and s.armed and s.custom_mode != self._dialect(s).land:
                self._land(s, now)

    def _resume(self, now: float) -> str:
        """The formation flown on after the operator's holds: the held followers back
        in it, and after a hold of all, the script's clock on from where it stopped and
        its path from where the leader is; the law restarts."""
        done = []
        if self.held:
            done.append(", ".join(self.fleet.vehicles[k].name for k in sorted(self.held)))
            self.held.clear()
        if self.paused_since is not None:
            held_for = now - self.paused_since
            assert self.formation_start is not None
            self.formation_start += held_for
            leader = self.fleet.leader
            if self.profile is not None and self._leader_start is not None:
                z = self._leader_start[2]
                self._leader_start = leader.local_pos.copy()
                self._leader_start[:2] -= self.profile.path(self._t_rel(now))
                self._leader_start[2] = z
            self.paused_since = None
            self.law_state = formation.LawState()
            done.append(f"the formation, after {held_for:.1f} s")
        if not done:
            return "nothing to resume"
        return "resumed: " + "; ".join(done)

    # ---- ending -------------------------------------------------------------------------
    def shutdown(self, now: float) -> list[Outgoing]:
        """Leave every vehicle holding (zero velocity, then the autopilot's hold mode)."""
        if self.phase in (Phase.END, Phase.DONE):
            return self._end(now, True)
        self.end_reason = "shutdown"
        self.end_action = "hold"
        self._set_phase(Phase.END, now, "shutdown: every vehicle holds")
        return self._end(now, True)

    def _end(self, now: float, setpoint_due: bool) -> list[Outgoing]:
        action = self.end_action
        out: list[Outgoing] = []
        flying = [s for s in self._commanded() if s.armed]
        ask = now >= self._end_next_try
        if ask:
            self._end_next_try = now + MODE_RETRY
        ms = self._ms(now)
        settled = True
        for s in flying:
            d = self._dialect(s)
            mode = d.land if action == "land" or s.sysid in self.operator_landed else d.hold
            if s.custom_mode != mode:
                settled = False
                if setpoint_due:  # zero velocity until the hold mode takes over
                    out.append((s.sysid, ap.velocity_setpoint(s.sysid, ms, np.zeros(3))))
                if ask:
                    label = "mode " + d.mode_name(mode)
                    self.commands.submit(s.sysid, d.set_mode(s.sysid, mode), label)
            elif mode == d.land:
                settled = False  # landed once disarmed
        if settled or now - self.phase_since > END_TIMEOUT:
            if not settled:
                log.warning("end action not confirmed by every vehicle after %g s", END_TIMEOUT)
            self._set_phase(Phase.FAILED if self.failed else Phase.DONE, now, self.end_reason)
        return out

    # ---- reporting ----------------------------------------------------------------------
    def status(self, now: float) -> list[str]:
        """The phase, then one line per vehicle (name, sysid, flavour, mode, armed, step,
        slot error), or for more than STATUS_ROWS vehicles how many are in each state."""
        lines = [f"[{now:7.1f} s] {self.phase.value}" + self._progress(now)]
        errors = {f.sysid: e for f, e in zip(self.followers, self.last_errors, strict=True)}
        vehicles = list(self.fleet.vehicles.values())
        if len(vehicles) > STATUS_ROWS:
            return lines + self._counts(vehicles, errors, now)
        for s in vehicles:
            d = self._dialect(s)
            mode = d.mode_name(s.custom_mode) if s.heartbeat_at is not None else "-"
            err = errors.get(s.sysid)
            err_txt = f"{err:5.2f} m" if err is not None and math.isfinite(err) else "   -   "
            fresh = "" if s.fresh(now, self.gcs.stale_timeout) else " stale"
            fresh += " late" if self.tasks[s.sysid].late else ""
            lines.append(
                f"  {s.name:<10} {s.sysid:>3} {s.flavour or '?':<9} {mode:<12} "
                f"{'ARMED' if s.armed else 'disarmed':<8} {self.tasks[s.sysid].step.value:<9} "
                f"{err_txt}{fresh}"
            )
        return lines

    def _counts(
        self, vehicles: list[VehicleState], errors: dict[int, float], now: float
    ) -> list[str]:
        """Status lines for a large fleet: vehicles per step and per mode, how many are
        armed, heard and fresh, commands in flight, and the three worst slot errors."""

        def tally(values: list[str]) -> str:
            return ", ".join(f"{k} {n}" for k, n in sorted(Counter(values).items()))

        heard = [s for s in vehicles if s.heartbeat_at is not None]
        modes = [self._dialect(s).mode_name(s.custom_mode) for s in heard]
        stale = sum(not s.fresh(now, self.gcs.stale_timeout) for s in heard)
        late = sum(self.tasks[s.sysid].late for s in heard)
        worst = sorted(
            ((e, sysid) for sysid, e in errors.items() if math.isfinite(e)), reverse=True
        )[:3]
        names = {s.sysid: s.name for s in vehicles}
        return [
            f"  steps: {tally([self.tasks[s.sysid].step.value for s in vehicles])}",
            f"  modes: {tally(modes) or '-'}",
            f"  heard {len(heard)}/{len(vehicles)}, armed {sum(s.armed for s in vehicles)}, "
            f"stale {stale}, late {late}, commands in flight {self.commands.in_flight}",
            "  worst: " + (", ".join(f"{names[k]} {e:.2f} m" for e, k in worst) or "-"),
        ]

    def _progress(self, now: float) -> str:
        if self.phase != Phase.FORMATION:
            return ""
        t_rel = self._t_rel(now)
        label = self.profile.at(t_rel).label if self.profile is not None else "external leader"
        worst = np.nanmax(self.last_errors) if np.isfinite(self.last_errors).any() else math.nan
        return f"  t+{t_rel:5.1f}/{self.mission.flight_duration:g} s  {label}  worst {worst:.2f} m"

    def summary(self) -> dict:
        """Result of the flight: phase reached, why it ended, the formation figures."""
        return {
            "phase": self.phase.value,
            "end_reason": self.end_reason,
            # GCS seconds from its start to the formation phase: connect and bring-up
            "bring_up": (
                self.formation_start - self._start
                if self.formation_start is not None and self._start is not None
                else None
            ),
            "formation": self.metrics.summary(),
            "lost": sorted(self.lost),
            "attached": sorted(self.attached),
            "rejoined": sorted(self.rejoined),
            "late": sorted(self.late),
            "cycle_errors": self.cycle_errors,
            "tick_errors": self.tick_errors,
            "avoidance": {
                "cycles": self.avoiding_cycles,
                "commands_changed": {
                    f.name: int(n) for f, n in zip(self.followers, self.avoided, strict=True)
                },
                "reassignments": self.reassignments,
                "slots": {
                    f.name: self.followers[k].name
                    for f, k in zip(self.followers, self._slot_of, strict=True)
                },
            },
            "vehicles": {
                s.name: {
                    "sysid": s.sysid,
                    "flavour": s.flavour,
                    "rejected": s.rejected,
                    "suspect_heartbeats": s.suspect_heartbeats,
                    "position_updates": s.position_updates,
                    # s; None: it never answered the GCS's TIMESYNC
                    "round_trip_max": (
                        round(s.round_trip_max, 3) if s.round_trip is not None else None
                    ),
                    "drag": round(s.drag.k, 3),
                }
                for s in self.fleet.vehicles.values()
            },
            "strangers": dict(self.fleet.strangers),
            "other_components": {
                f"{a}/{b}": n for (a, b), n in self.fleet.other_components.items()
            },
        }
