"""What the ground station knows about each vehicle, from what it hears.

Vehicles are pinned to the mission by sysid: a sysid the mission does not
name is counted and ignored, never given a slot. State comes from the
autopilot component's messages (HEARTBEAT, LOCAL_POSITION_NED,
GPS_GLOBAL_ORIGIN, HOME_POSITION, EXTENDED_SYS_STATE, COMMAND_ACK,
STATUSTEXT); other components of the same system are counted, not used.

Frames: ``local_pos`` is in the vehicle's own LOCAL_POSITION_NED frame
(origin: its EKF origin). ``common_pos`` adds the offset of that origin in
the common frame, from the mission's ``origin`` override when given, else
from GPS_GLOBAL_ORIGIN (until one arrives, the newest HOME_POSITION minus
home's local position: PX4 reports a provisional home, at local 0, before its
EKF has an origin, so an early home can be metres off). The common frame's
origin is the mission's ``reference``, or the leader's own origin when the
mission gives none.

Non-finite or absurd telemetry is rejected and counted, never stored.
"""

from __future__ import annotations

import math
import struct
from collections import Counter, deque
from dataclasses import dataclass, field

import numpy as np

from gcs.drag import DragEstimate
from gcs.position_filter import PositionFilter
from mission import geo
from mission.geo import Geodetic
from mission.model import Mission, Vehicle
from mission.wire import Message, mavlink

#: Telemetry beyond these is rejected as absurd.
MAX_POSITION = 1.0e5  # m from the vehicle's origin
MAX_SPEED = 100.0  # m/s
MAX_ANGLE = 2.0 * math.pi  # rad, |roll|, |pitch|, |yaw| of ATTITUDE (MAVLink: -pi..pi)
#: A LOCAL_POSITION_NED whose time_boot_ms is this much older than the newest
#: one means the vehicle rebooted; a smaller step back is a reordered or
#: duplicated sample and is ignored (counted in ``out_of_order``), s.
REBOOT_JUMP = 5.0
#: How fast a vehicle's clock may fall behind the GCS's beyond the rate measured
#: (a lockstep simulator under load runs a few per cent slow) and its samples
#: still be placed by the lower envelope of their delays, s per s.
CLOCK_DRIFT = 0.05
#: The rate a vehicle's clock falls behind is the slope of the least delays of
#: periods this long (s), over the last DRIFT_PERIODS of them: long enough that
#: a loaded machine's bursts (late, then caught up) do not read as drift.
DRIFT_PERIOD = 5.0
DRIFT_PERIODS = 4
#: A sample is taken to be at most this much older than its arrival, s ...
MAX_LATE = 0.5
#: ... and, once the vehicle answers the GCS's TIMESYNC, its samples have come later than
#: the longest round trip any mission vehicle took in the last ROUND_TRIP_WINDOW s (the
#: way back, which no sample beats; at least MIN_LATE: a loaded machine's scheduling) for
#: SLIP_CONFIRM s of GCS time on end, at most that: its own clock has fallen behind (a
#: lockstep SITL starved of CPU runs slow and lets the time go), and its samples are its
#: world's now, not a queue's backlog. The bound is the fleet's, not each vehicle's own:
#: vehicles that share a clock (one simulator) then slip together and stay placed
#: together, where each one's own round trips, scattered by the load, would place the
#: leader and a follower a tenth of a second apart and misread the formation by that
#: much of their speed. Vehicles on links of their own (radios) are then all bounded by
#: the slowest one's way back: the cautious side. A bunch held up and delivered at once
#: (a stall the once-a-second TIMESYNC did not see) comes within milliseconds, its newest
#: sample on time, and stays placed where it was taken.
ROUND_TRIP_WINDOW = 3
MIN_LATE = 0.1
SLIP_CONFIRM = 0.25
#: The GCS's last TIMESYNC requests whose answers it takes (one a second: answers
#: later than this many seconds are not matched, and leave the last round trip).
TIMESYNCS_KEPT = 30

FLAVOUR_OF_AUTOPILOT = {
    mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA: "ardupilot",
    mavlink.MAV_AUTOPILOT_PX4: "px4",
}


@dataclass
class VehicleState:
    """One mission vehicle as the GCS sees it. Times are on the GCS clock, s."""

    vehicle: Vehicle
    flavour: str | None = None
    heartbeat_at: float | None = None
    base_mode: int = 0
    custom_mode: int = 0
    system_status: int = 0
    landed_state: int = mavlink.MAV_LANDED_STATE_UNDEFINED
    #: LOCAL_POSITION_NED: own frame, m and m/s (the position smoothed when the mission
    #: sets formation.position_filter); the vehicle's time_boot_ms in s.
    local_pos: np.ndarray | None = None
    local_vel: np.ndarray | None = None
    boot_time: float | None = None
    #: When the newest sample arrived, and when it was taken, on the GCS clock (s).
    position_at: float | None = None
    sample_at: float | None = None
    #: How long the newest sample waited at the OS before the GCS read it, GCS s: a GCS
    #: behind in its reading is late itself, and does not count that against the vehicle
    #: (``fresh``: up to the staleness timeout again; further behind, it holds), though it
    #: brings the sample forward by all of its age.
    queued: float = 0.0
    #: GCS time minus vehicle time of its least delayed samples (their lower
    #: envelope, allowed to rise CLOCK_DRIFT s more than ``clock_drift`` per s of the
    #: vehicle's own time, so a bunch after a stall is placed where it was taken, and
    #: never more than MAX_LATE below the newest sample's, or the fleet's ``max_late`` once its
    #: clock is seen to have fallen behind), s.
    clock_offset: float | None = None
    #: How fast the vehicle's clock falls behind the GCS's, measured, s per s of the
    #: vehicle's time; from the least delay of the current DRIFT_PERIOD (since
    #: ``least_since``) and of the last DRIFT_PERIODS ones (``leasts``: (vehicle time
    #: at its end, least delay), s).
    clock_drift: float = 0.0
    least_delay: float = 0.0
    least_since: float = 0.0
    leasts: deque[tuple[float, float]] = field(
        default_factory=lambda: deque(maxlen=DRIFT_PERIODS + 1)
    )
    yaw: float = 0.0
    #: Its airframe's linear drag, estimated in flight from ATTITUDE and LOCAL_POSITION_NED
    #: (gcs/drag.py).
    drag: DragEstimate = field(default_factory=DragEstimate)
    #: Its reported position smoothed with its velocity (off unless the mission's
    #: ``formation.position_filter`` is set; gcs/position_filter.py).
    position_filter: PositionFilter = field(default_factory=PositionFilter)
    origin: Geodetic | None = None
    #: Whether ``origin`` is the vehicle's own GPS_GLOBAL_ORIGIN (else from its home).
    origin_reported: bool = False
    home: Geodetic | None = None
    #: Offset of the vehicle's local origin in the common frame, NED m.
    origin_offset: np.ndarray | None = None
    acks: dict[int, tuple[int, float]] = field(default_factory=dict)
    #: Parameters it has reported (PARAM_VALUE), decoded: name -> value.
    params: dict[str, float] = field(default_factory=dict)
    texts: deque[tuple[float, int, str]] = field(default_factory=lambda: deque(maxlen=20))
    rejected: int = 0
    #: HEARTBEATs that contradict what the vehicle said it is (rejected, counted here too).
    suspect_heartbeats: int = 0
    #: (MAV_TYPE, MAV_AUTOPILOT) from its first genuine HEARTBEAT.
    identity: tuple[int, int] | None = None
    position_updates: int = 0
    #: Times its time_boot_ms went back by more than REBOOT_JUMP (it rebooted).
    reboots: int = 0
    #: LOCAL_POSITION_NED samples ignored as duplicates or older than the newest.
    out_of_order: int = 0
    #: The last TIMESYNC round trip (the GCS's request to the vehicle's answer to it,
    #: GCS s; None until one is answered), and the longest so far. The telemetry is as
    #: late as the way back, which the round trip bounds.
    round_trip: float | None = None
    round_trip_max: float = 0.0
    #: Since when (GCS s) its samples have come later than the fleet's ``max_late``
    #: allows; None: not.
    slipping_since: float | None = None
    #: The ts1 of the newest request answered (an older one's answer, overtaken, is old
    #: news), ns.
    answered: int = -1

    @property
    def sysid(self) -> int:
        return self.vehicle.sysid

    @property
    def name(self) -> str:
        return self.vehicle.name

    @property
    def armed(self) -> bool:
        return bool(self.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)

    @property
    def common_pos(self) -> np.ndarray | None:
        """Position in the common frame, NED m (None until position and origin are known)."""
        if self.local_pos is None or self.origin_offset is None:
            return None
        return self.local_pos + self.origin_offset

    def fresh(self, now: float, timeout: float) -> bool:
        """Whether its position is known in the common frame and was taken less than
        ``timeout`` s ago, less the time the GCS left it unread (``queued``, at most
        ``timeout``: a GCS that far behind holds its followers)."""
        until = self.stale_at(timeout)
        return until is not None and self.origin_offset is not None and now <= until

    def stale_at(self, timeout: float) -> float | None:
        """When it goes (went) stale if nothing newer comes, GCS s (None: no sample)."""
        if self.sample_at is None:
            return None
        return self.sample_at + min(self.queued, timeout) + timeout

    def age(self, now: float) -> float:
        """How long ago its newest position sample was taken, s (0 if none)."""
        return max(now - self.sample_at, 0.0) if self.sample_at is not None else 0.0

    def heard(self, now: float, timeout: float = 3.0) -> bool:
        return self.heartbeat_at is not None and now - self.heartbeat_at <= timeout


class Fleet:
    """The mission's vehicles, updated from decoded messages."""

    def __init__(self, mission: Mission) -> None:
        self.mission = mission
        self.reference: Geodetic | None = mission.reference
        self.vehicles: dict[int, VehicleState] = {
            v.sysid: VehicleState(v) for v in mission.vehicles
        }
        for state in self.vehicles.values():
            state.position_filter = PositionFilter(mission.formation.position_filter)
            if state.vehicle.origin is not None:
                state.origin_offset = np.array(state.vehicle.origin, dtype=float)
        #: Messages from systems the mission does not name, by sysid.
        self.strangers: Counter[int] = Counter()
        #: Messages from other components of mission systems, by (sysid, compid).
        self.other_components: Counter[tuple[int, int]] = Counter()
        #: The GCS's last TIMESYNC requests (their ts1, ns of GCS time).
        self._timesyncs: deque[int] = deque(maxlen=TIMESYNCS_KEPT)
        #: The longest round trip answered in each of the last ROUND_TRIP_WINDOW whole
        #: seconds of GCS time: (second, s), and what they bound a current sample's delay
        #: to (MAX_LATE until one is answered), s.
        self._round_trips: deque[tuple[int, float]] = deque(maxlen=ROUND_TRIP_WINDOW)
        self.max_late: float = MAX_LATE

    def timesync(self, now: float) -> int:
        """A TIMESYNC request's ts1 for GCS time ``now`` (s), kept to match answers."""
        ts1 = round(now * 1e9)
        self._timesyncs.append(ts1)
        return ts1

    @property
    def leader(self) -> VehicleState:
        return self.vehicles[self.mission.leader_vehicle.sysid]

    @property
    def followers(self) -> list[VehicleState]:
        return [self.vehicles[v.sysid] for v in self.mission.followers]

    def handle(self, msg: Message, now: float, heard: float | None = None) -> VehicleState | None:
        """Take in one message read at GCS time ``now`` that arrived at ``heard`` (if
        earlier: it waited at the OS while the GCS was busy; it is taken as heard then);
        returns the vehicle it updated, if any."""
        sysid, compid = msg.get_srcSystem(), msg.get_srcComponent()
        state = self.vehicles.get(sysid)
        if state is None:
            self.strangers[sysid] += 1
            return None
        if compid != mavlink.MAV_COMP_ID_AUTOPILOT1:
            self.other_components[(sysid, compid)] += 1
            return None
        kind = msg.get_type()
        handler = _HANDLERS.get(kind)
        if handler is None:
            return state
        at = now if heard is None else min(heard, now)
        updates = state.position_updates
        if not handler(self, state, msg, at):
            state.rejected += 1
        elif state.position_updates > updates:
            state.queued = now - at
        return state

    # ---- message handlers: return False to reject -------------------------------
    def _heartbeat(self, s: VehicleState, msg: Message, now: float) -> bool:
        if msg.type in (mavlink.MAV_TYPE_GCS, mavlink.MAV_TYPE_ONBOARD_CONTROLLER):
            return True  # another GCS or a companion computer speaking for the system
        # An autopilot never says it is no autopilot, and does not change what it is:
        # such heartbeats claiming the vehicle's (sysid, component 1) are spoofed.
        identity = (msg.type, msg.autopilot)
        if msg.autopilot == mavlink.MAV_AUTOPILOT_INVALID or (
            s.identity is not None and identity != s.identity
        ):
            s.suspect_heartbeats += 1
            return False
        s.identity = identity
        s.flavour = FLAVOUR_OF_AUTOPILOT.get(msg.autopilot, "other")
        s.heartbeat_at = now
        s.base_mode = msg.base_mode
        s.custom_mode = msg.custom_mode
        s.system_status = msg.system_status
        return True

    def _local_position(self, s: VehicleState, msg: Message, now: float) -> bool:
        x, y, z, vx, vy, vz = msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz
        # scalar checks: this runs for every position of every vehicle (5000/s at 254)
        if not all(map(math.isfinite, (x, y, z, vx, vy, vz))):
            return False
        if max(abs(x), abs(y), abs(z)) > MAX_POSITION or math.hypot(vx, vy, vz) > MAX_SPEED:
            return False
        pos = np.array([x, y, z])
        vel = np.array([vx, vy, vz])
        boot = msg.time_boot_ms / 1000.0
        if s.boot_time is not None and boot < s.boot_time - REBOOT_JUMP:
            s.boot_time = s.clock_offset = None  # the vehicle rebooted
            s.position_filter.reset()
            s.reboots += 1
            if s.vehicle.origin is None:
                # its EKF may have set a new origin: not placed until that one is known
                s.origin = s.home = s.origin_offset = None
                s.origin_reported = False
        if s.boot_time is not None and boot <= s.boot_time:
            s.out_of_order += 1
            return True  # a duplicate or reordered sample: keep the newer one
        # Where the sample sits on the GCS clock: datagrams that arrive late or in a
        # bunch (a loaded machine, a radio) are put back at the instant they were taken.
        lag = now - boot
        if s.clock_offset is None:
            s.clock_offset = s.least_delay = lag
            s.least_since, s.clock_drift, s.slipping_since = now, 0.0, None
            s.leasts.clear()
        else:
            s.least_delay = min(s.least_delay, lag)
            if now - s.least_since >= DRIFT_PERIOD:
                s.leasts.append((boot, s.least_delay))
                if len(s.leasts) >= 2:
                    (t0, d0), (t1, d1) = s.leasts[0], s.leasts[-1]
                    s.clock_drift = max((d1 - d0) / (t1 - t0), 0.0)
                s.least_delay, s.least_since = lag, now
            rise = (CLOCK_DRIFT + s.clock_drift) * (boot - s.boot_time)
            offset = s.clock_offset + rise
            floor = lag - MAX_LATE
            max_late = MAX_LATE if s.round_trip is None else self.max_late
            if lag - offset <= max_late:
                s.slipping_since = None
            elif s.slipping_since is None:
                s.slipping_since = now
            elif now - s.slipping_since >= SLIP_CONFIRM:  # its clock fell behind
                floor = lag - max_late
            s.clock_offset = max(min(offset, lag), floor)
        pos = s.position_filter.update(boot, pos, vel)
        s.local_pos, s.local_vel, s.boot_time = pos, vel, boot
        s.position_at = now
        s.sample_at = boot + s.clock_offset
        s.position_updates += 1
        flying = s.armed and s.landed_state in (
            mavlink.MAV_LANDED_STATE_IN_AIR,
            mavlink.MAV_LANDED_STATE_UNDEFINED,
        )
        s.drag.velocity(boot, vel, flying)
        return True

    def _timesync(self, s: VehicleState, msg: Message, now: float) -> bool:
        """An answer to one of the GCS's TIMESYNC requests gives the round trip; the
        vehicle's own requests (PX4 asks ten a second) and answers to another GCS on the
        link are let be, and so is the answer to a request older than one answered."""
        if (
            msg.tc1 != 0
            and msg.ts1 > s.answered
            and msg.ts1 in self._timesyncs
            and now >= msg.ts1 * 1e-9  # (a replayed log's answer to a later request)
        ):
            s.answered = msg.ts1
            s.round_trip = now - msg.ts1 * 1e-9
            s.round_trip_max = max(s.round_trip_max, s.round_trip)
            second = math.floor(now)
            if self._round_trips:  # answers heard on two links may come out of order
                second = max(second, self._round_trips[-1][0])
            if self._round_trips and self._round_trips[-1][0] == second:
                self._round_trips[-1] = (second, max(self._round_trips[-1][1], s.round_trip))
            else:
                self._round_trips.append((second, s.round_trip))
            recent = [r for t, r in self._round_trips if t > second - ROUND_TRIP_WINDOW]
            self.max_late = min(MAX_LATE, max(MIN_LATE, *recent))
        return True

    def _attitude(self, s: VehicleState, msg: Message, now: float) -> bool:
        angles = (msg.roll, msg.pitch, msg.yaw)
        if not all(math.isfinite(a) and abs(a) <= MAX_ANGLE for a in angles):
            return False
        s.yaw = msg.yaw
        s.drag.attitude(msg.time_boot_ms / 1000.0, *angles)
        return True

    def _origin(self, s: VehicleState, msg: Message, now: float) -> bool:
        point = Geodetic.from_mavlink(msg.latitude, msg.longitude, msg.altitude)
        if not _plausible(point):
            return False
        s.origin_reported = True
        self._set_origin(s, point)
        return True

    def _home(self, s: VehicleState, msg: Message, now: float) -> bool:
        home = Geodetic.from_mavlink(msg.latitude, msg.longitude, msg.altitude)
        local = np.array([msg.x, msg.y, msg.z])
        if (
            not _plausible(home)
            or not np.all(np.isfinite(local))
            or np.abs(local).max() > MAX_POSITION
        ):
            return False
        s.home = home
        if not s.origin_reported:
            # origin = home moved back by home's own local position, the newest home's
            lat, lon, alt = geo.geodetic_of(home, -local)
            self._set_origin(s, Geodetic(float(lat), float(lon), float(alt)))
        return True

    def _set_origin(self, s: VehicleState, point: Geodetic) -> None:
        s.origin = point
        if self.reference is None and s.vehicle.is_leader:
            # no mission reference: the common frame is anchored at the leader's origin
            # (which, with an origin override, sits at that offset in the common frame)
            if s.vehicle.origin is None:
                self.reference = point
            else:
                lat, lon, alt = geo.geodetic_of(point, -np.array(s.vehicle.origin, dtype=float))
                self.reference = Geodetic(float(lat), float(lon), float(alt))
            for other in self.vehicles.values():
                if other.origin is not None and other.vehicle.origin is None:
                    other.origin_offset = geo.ned_of(self.reference, other.origin)
        if s.vehicle.origin is None and self.reference is not None:
            s.origin_offset = geo.ned_of(self.reference, point)

    def _extended_sys_state(self, s: VehicleState, msg: Message, now: float) -> bool:
        s.landed_state = msg.landed_state
        return True

    def _ack(self, s: VehicleState, msg: Message, now: float) -> bool:
        s.acks[msg.command] = (msg.result, now)
        return True

    def _param(self, s: VehicleState, msg: Message, now: float) -> bool:
        name = (
            msg.param_id
            if isinstance(msg.param_id, str)
            else msg.param_id.decode("ascii", "replace")
        )
        value = decode_param(msg.param_value, msg.param_type, s.flavour)
        if not math.isfinite(value):
            return False
        s.params[name.rstrip("\x00")] = value
        return True

    def _text(self, s: VehicleState, msg: Message, now: float) -> bool:
        text = msg.text if isinstance(msg.text, str) else msg.text.decode("utf-8", "replace")
        s.texts.append((now, msg.severity, text.rstrip("\x00")))
        return True


_INTEGER_TYPES = (
    mavlink.MAV_PARAM_TYPE_UINT8, mavlink.MAV_PARAM_TYPE_INT8, mavlink.MAV_PARAM_TYPE_UINT16,
    mavlink.MAV_PARAM_TYPE_INT16, mavlink.MAV_PARAM_TYPE_UINT32, mavlink.MAV_PARAM_TYPE_INT32,
)  # fmt: skip


def decode_param(raw: float, kind: int, flavour: str | None) -> float:
    """A PARAM_VALUE's value: PX4 carries integers bytewise in the float field (its
    parameter protocol's byte encoding), ArduPilot as their value."""
    if flavour == "px4" and kind in _INTEGER_TYPES:
        return float(struct.unpack("<i", struct.pack("<f", raw))[0])
    return float(raw)


def _plausible(point: Geodetic) -> bool:
    return (
        math.isfinite(point.lat)
        and math.isfinite(point.lon)
        and math.isfinite(point.alt)
        and -90.0 <= point.lat <= 90.0
        and -180.0 <= point.lon <= 180.0
        and -1000.0 < point.alt < 20000.0
        and not (point.lat == 0.0 and point.lon == 0.0)
    )


_HANDLERS = {
    "HEARTBEAT": Fleet._heartbeat,
    "LOCAL_POSITION_NED": Fleet._local_position,
    "ATTITUDE": Fleet._attitude,
    "GPS_GLOBAL_ORIGIN": Fleet._origin,
    "HOME_POSITION": Fleet._home,
    "EXTENDED_SYS_STATE": Fleet._extended_sys_state,
    "COMMAND_ACK": Fleet._ack,
    "STATUSTEXT": Fleet._text,
    "PARAM_VALUE": Fleet._param,
    "TIMESYNC": Fleet._timesync,
}
