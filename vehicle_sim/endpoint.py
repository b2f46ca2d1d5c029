"""The MAVLink face of a simulated vehicle, and the only socket code on the vehicle side.

``Endpoint`` is the protocol, without I/O: ``receive(datagram, t)`` decodes
what a ground station sent and answers it (COMMAND_ACK, PARAM_VALUE, ...);
``poll(t)`` returns the telemetry due at ``t`` and the messages the
autopilot's events ask for. It speaks MAVLink 2 from (sysid, component 1),
streams like the flavour it imitates (an ArduCopter sends only HEARTBEAT
until asked; PX4 streams by default), and drops and counts whatever it
cannot use.

``VehicleSocket`` carries one endpoint over UDP with asyncio:
``udpout:HOST:PORT`` sends to that address and also answers whoever talks
to it; ``udpin:HOST:PORT`` listens and answers whoever talks to it.
"""

from __future__ import annotations

import asyncio
import math
import struct
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from mission import geo
from mission.connection import Connection
from mission.geo import Geodetic
from mission.wire import Counters, FrameDecoder, FrameEncoder, Message, Packed, Signing, mavlink
from vehicle_sim.autopilot import (
    ACCEPTED,
    DENIED,
    FAILED,
    PX4,
    UNSUPPORTED,
    Autopilot,
    HomeSet,
    OriginSet,
    StatusText,
    euler_of,
)
from vehicle_sim.environment import TelemetryNoise

COMPONENT = mavlink.MAV_COMP_ID_AUTOPILOT1
_ATTITUDE = mavlink.MAVLink_attitude_message
_LOCAL = mavlink.MAVLink_local_position_ned_message
_GLOBAL = mavlink.MAVLink_global_position_int_message
_FORCE_DISARM = 21196

# ArduPilot REQUEST_DATA_STREAM groups -> the messages of ours they contain
_STREAM_GROUPS = {
    mavlink.MAV_DATA_STREAM_EXTENDED_STATUS: (
        mavlink.MAVLINK_MSG_ID_SYS_STATUS,
        mavlink.MAVLINK_MSG_ID_GPS_RAW_INT,
        mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
    ),
    mavlink.MAV_DATA_STREAM_POSITION: (
        mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
        mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
    ),
    mavlink.MAV_DATA_STREAM_EXTRA1: (mavlink.MAVLINK_MSG_ID_ATTITUDE,),
    mavlink.MAV_DATA_STREAM_EXTRA2: (mavlink.MAVLINK_MSG_ID_VFR_HUD,),
}

# Default stream rates, Hz. ArduCopter: only HEARTBEAT until a GCS asks.
_DEFAULT_RATES = {
    "ardupilot": {mavlink.MAVLINK_MSG_ID_HEARTBEAT: 1.0},
    "px4": {
        mavlink.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
        mavlink.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
        mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 2.0,
        mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: 2.0,
        mavlink.MAVLINK_MSG_ID_VFR_HUD: 4.0,
        mavlink.MAVLINK_MSG_ID_ATTITUDE: 25.0,
        mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 25.0,
        mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 25.0,
        mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: 25.0,
        mavlink.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
    },
}

_SENSORS = (
    mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mavlink.MAV_SYS_STATUS_SENSOR_GPS
    | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | mavlink.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | mavlink.MAV_SYS_STATUS_AHRS
    | mavlink.MAV_SYS_STATUS_GEOFENCE
    | mavlink.MAV_SYS_STATUS_SENSOR_BATTERY
    | mavlink.MAV_SYS_STATUS_PREARM_CHECK
)
_NEED_ESTIMATE = (
    mavlink.MAV_SYS_STATUS_SENSOR_GPS
    | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | mavlink.MAV_SYS_STATUS_PREARM_CHECK
)

_FTP_NAK = 129
_FTP_ERR_FAIL = 1


@dataclass
class _RecentCommand:
    key: tuple
    t: float
    result: int


class Endpoint:
    """MAVLink 2 protocol of one simulated vehicle (sysid, component 1), without I/O.

    ``t`` everywhere is seconds since boot on the simulation clock;
    ``epoch`` is the Unix time at boot, for the messages that carry one.
    """

    def __init__(
        self,
        autopilot: Autopilot,
        reference: Geodetic,
        *,
        epoch: float = 0.0,
        signing: Signing | None = None,
        noise: TelemetryNoise | None = None,
    ) -> None:
        """``noise``: errors added to the position and velocity this vehicle reports
        (vehicle_sim/environment.py); None: it reports the truth."""
        self.ap = autopilot
        self.noise = noise
        #: Set by MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN; the simulator restarts the vehicle.
        self.reboot_requested = False
        self.sysid = autopilot.sysid
        self.reference = reference
        self.epoch = epoch
        self.counters = Counters()
        self._decoder = FrameDecoder(counters=self.counters)
        self._encoder = FrameEncoder(self.sysid, COMPONENT)
        self._use_signing(signing)
        self._intervals: dict[int, float] = {
            msg_id: 1.0 / hz for msg_id, hz in _DEFAULT_RATES[autopilot.flavour].items()
        }
        self._due: dict[int, float] = dict.fromkeys(self._intervals, 0.0)
        #: Earliest time anything in _due is due (poll skips the scan before it).
        self._next_due = 0.0
        # The vehicle's state row as a list, taken once per poll (None: read it afresh).
        self._snap: list[float] | None = None
        self._plane = geo.TangentPlane(reference)
        self._pending: list[Message | Packed] = []
        self._recent: list[_RecentCommand] = []
        self._producers: dict[int, Callable[[float], Message | Packed | None]] = {
            mavlink.MAVLINK_MSG_ID_HEARTBEAT: self._heartbeat,
            mavlink.MAVLINK_MSG_ID_SYS_STATUS: self._sys_status,
            mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self._extended_sys_state,
            mavlink.MAVLINK_MSG_ID_ATTITUDE: self._attitude,
            mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self._local_position,
            mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self._global_position,
            mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: self._gps_raw,
            mavlink.MAVLINK_MSG_ID_VFR_HUD: self._vfr_hud,
            mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: self._position_target,
            mavlink.MAVLINK_MSG_ID_HOME_POSITION: self._home_position,
            mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: self._gps_origin,
            mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self._autopilot_version,
        }
        self._handlers: dict[str, Callable[[Message, float], None]] = {
            "COMMAND_LONG": self._on_command_long,
            "COMMAND_INT": self._on_command_int,
            "SET_MODE": self._on_set_mode,
            "SET_POSITION_TARGET_LOCAL_NED": self._on_position_target,
            "REQUEST_DATA_STREAM": self._on_request_data_stream,
            "PARAM_REQUEST_LIST": self._on_param_request_list,
            "PARAM_REQUEST_READ": self._on_param_request_read,
            "PARAM_SET": self._on_param_set,
            "SETUP_SIGNING": self._on_setup_signing,
            "TIMESYNC": self._on_timesync,
            "SET_GPS_GLOBAL_ORIGIN": self._on_set_gps_origin,
            "FILE_TRANSFER_PROTOCOL": self._on_ftp,
            "MISSION_REQUEST_LIST": self._on_mission_request_list,
        }

    # ---- I/O-free interface ---------------------------------------------------
    def _use_signing(self, signing: Signing | None) -> None:
        """Sign everything sent and accept only signed frames (None: neither)."""
        self.signing = signing
        self._decoder.signing = signing
        self._encoder = FrameEncoder(self.sysid, COMPONENT, signing)

    def _on_setup_signing(self, msg: Message, t: float) -> None:
        """SETUP_SIGNING installs a key (all zero with timestamp 0: signing off), as
        ArduPilot does, but never in flight. Once a key is in, only a signed SETUP_SIGNING
        can change it (the decoder refuses the rest)."""
        if self.ap.armed:
            self._queue_text(mavlink.MAV_SEVERITY_WARNING, "Signing cannot be set up while armed")
            return
        key = bytes(msg.secret_key)
        if not any(key) and msg.initial_timestamp == 0:
            self._use_signing(None)
            self._queue_text(mavlink.MAV_SEVERITY_INFO, "Signing off")
            return
        self._use_signing(Signing(key))
        self._queue_text(mavlink.MAV_SEVERITY_INFO, "Signing key installed")

    def receive(self, data: bytes, t: float) -> list[bytes]:
        """Handle one datagram from a ground station; returns the frames to send back."""
        for msg, _ in self._decoder.feed(data):
            handler = self._handlers.get(msg.get_type())
            if handler is None:
                continue
            if not self._for_me(msg):
                self.counters.rejected += 1
                continue
            handler(msg, t)
        return self._flush()

    def poll(self, t: float) -> list[bytes]:
        """Frames due at ``t``: streamed telemetry and what autopilot events call for."""
        if self.ap.events:
            for event in self.ap.events:
                if isinstance(event, StatusText):
                    self._queue_text(event.severity, event.text)
                elif isinstance(event, OriginSet):
                    self._queue_produced(mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN, t)
                elif isinstance(event, HomeSet):
                    self._queue_produced(mavlink.MAVLINK_MSG_ID_HOME_POSITION, t)
            self.ap.events.clear()
        if t + 1e-9 >= self._next_due:
            # one read of the state row for every message due now
            self._snap = self.ap.v.state[self.ap.i].tolist()
            if self.noise is not None:
                self._snap = self.noise.perturb(self._snap, t)
            try:
                next_due = math.inf
                for msg_id, interval in self._intervals.items():
                    due = self._due.get(msg_id, 0.0)
                    if t + 1e-9 >= due:
                        self._queue_produced(msg_id, t)
                        due = due + interval if t - due < interval else t + interval
                        self._due[msg_id] = due
                    next_due = min(next_due, due)
                self._next_due = next_due
            finally:
                self._snap = None
        return self._flush() if self._pending else []

    def _schedule(self, msg_id: int, interval: float | None, t: float) -> None:
        """Stream ``msg_id`` every ``interval`` s from ``t`` on (None: stop streaming it)."""
        if interval is None:
            self._intervals.pop(msg_id, None)
            return
        self._intervals[msg_id] = interval
        self._due[msg_id] = t
        self._next_due = min(self._next_due, t)

    def stream_rate(self, msg_id: int) -> float:
        """Current stream rate of a message, Hz (0: not streamed)."""
        interval = self._intervals.get(msg_id)
        return 1.0 / interval if interval else 0.0

    # ---- plumbing -----------------------------------------------------------------
    def _for_me(self, msg: Message) -> bool:
        target = getattr(msg, "target_system", 0)
        if target not in (0, self.sysid):
            return False
        comp = getattr(msg, "target_component", 0)
        return comp in (0, COMPONENT)

    def _queue(self, msg: Message | Packed) -> None:
        self._pending.append(msg)

    def _queue_produced(self, msg_id: int, t: float) -> bool:
        msg = self._producers[msg_id](t)
        if msg is None:
            return False
        self._queue(msg)
        return True

    def _queue_text(self, severity: int, text: str) -> None:
        self._queue(mavlink.MAVLink_statustext_message(severity, text.encode()[:50]))

    def _flush(self) -> list[bytes]:
        out = [self._encoder.encode(m) for m in self._pending]
        self._pending.clear()
        return out

    def _ack(self, msg: Message, command: int, result: int) -> None:
        self._queue(
            mavlink.MAVLink_command_ack_message(
                command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
            )
        )

    # ---- telemetry producers -------------------------------------------------------
    def _ms(self, t: float) -> int:
        """time_boot_ms of ``t``: rounded, not truncated (8.03 s * 1000 is 8029.999...)."""
        return round(t * 1000.0) & 0xFFFFFFFF

    def _usec(self, t: float) -> int:
        return int((self.epoch + t) * 1e6)

    def _heartbeat(self, t: float) -> Message:
        ap = self.ap
        return mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_QUADROTOR,
            ap.mav_autopilot,
            ap.heartbeat_base_mode(),
            ap.mode,
            ap.system_status(),
            3,
        )

    def _sys_status(self, t: float) -> Message:
        health = _SENSORS if self.ap.estimate_ready else _SENSORS & ~_NEED_ESTIMATE
        if self.ap.prearm_failure(t) is not None:
            health &= ~mavlink.MAV_SYS_STATUS_PREARM_CHECK
        return mavlink.MAVLink_sys_status_message(
            _SENSORS,
            _SENSORS,
            health,
            200,
            12600,
            1000 if self.ap.armed else 50,
            95,
            0,
            0,
            0,
            0,
            0,
            0,
        )

    def _extended_sys_state(self, t: float) -> Message:
        return mavlink.MAVLink_extended_sys_state_message(
            mavlink.MAV_VTOL_STATE_UNDEFINED, self.ap.landed_state()
        )

    def _state(self) -> list[float]:
        """The vehicle's physics state row (physics.py's layout) as floats."""
        if self._snap is not None:
            return self._snap
        return self.ap.v.state[self.ap.i].tolist()

    # the streams of 25 Hz are packed straight into payloads (mission.wire.Packed)
    def _attitude(self, t: float) -> Packed:
        s = self._state()
        roll, pitch, yaw = euler_of(*s[6:10])
        return Packed(_ATTITUDE, _ATTITUDE.unpacker.pack(self._ms(t), roll, pitch, yaw, *s[10:13]))

    def _local_position(self, t: float) -> Packed | None:
        if not self.ap.estimate_ready:
            return None
        s = self._state()
        ox, oy, oz = self.ap.origin.tolist()
        payload = _LOCAL.unpacker.pack(
            self._ms(t), s[0] - ox, s[1] - oy, s[2] - oz, s[3], s[4], s[5]
        )
        return Packed(_LOCAL, payload)

    def _geodetic(self, world: np.ndarray | list[float]) -> Geodetic:
        """Geodetic point of a world NED position (geo.geodetic_of, in scalar math)."""
        return Geodetic(*self._plane.geodetic(float(world[0]), float(world[1]), float(world[2])))

    def _global_position(self, t: float) -> Packed | None:
        if not self.ap.estimate_ready:
            return None
        # the arithmetic of _geodetic(...).to_mavlink() and euler_of, inlined: this is
        # the most frequent message of a streaming fleet
        x, y, z, vx, vy, vz, w, qx, qy, qz = self._state()[:10]
        lat, lon, alt = self._plane.geodetic(x, y, z)
        yaw = math.atan2(2.0 * (w * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
        payload = _GLOBAL.unpacker.pack(
            self._ms(t),
            round(lat * 1e7),
            round(lon * 1e7),
            round(alt * 1e3),
            round((float(self.ap.home[2]) - z) * 1000.0),
            min(max(round(vx * 100.0), -32768), 32767),
            min(max(round(vy * 100.0), -32768), 32767),
            min(max(round(vz * 100.0), -32768), 32767),
            round(math.degrees(yaw) % 360.0 * 100.0) % 36000,
        )
        return Packed(_GLOBAL, payload)

    def _gps_raw(self, t: float) -> Message:
        ap = self.ap
        ready = ap.estimate_ready
        s = self._state()
        lat, lon, alt = self._geodetic(s).to_mavlink() if ready else (0, 0, 0)
        vel = s[3:6]
        speed = math.hypot(vel[0], vel[1])
        cog = math.degrees(math.atan2(vel[1], vel[0])) % 360.0
        return mavlink.MAVLink_gps_raw_int_message(
            self._usec(t),
            mavlink.GPS_FIX_TYPE_3D_FIX if ready else mavlink.GPS_FIX_TYPE_NO_FIX,
            lat,
            lon,
            alt,
            80,
            120,
            round(speed * 100.0),
            round(cog * 100.0) % 36000,
            12 if ready else 0,
        )

    def _vfr_hud(self, t: float) -> Message:
        ap = self.ap
        s = self._state()
        vel = s[3:6]
        yaw = math.degrees(euler_of(*s[6:10])[2]) % 360.0
        throttle = round(100.0 * float(np.mean(ap.v.throttle[ap.i])))
        alt = self.reference.alt - s[2]
        speed = math.hypot(vel[0], vel[1])
        return mavlink.MAVLink_vfr_hud_message(
            speed, speed, round(yaw) % 360, throttle, alt, -vel[2]
        )

    def _position_target(self, t: float) -> Message | None:
        sp = self.ap.setpoint
        if sp is None:
            return None
        return mavlink.MAVLink_position_target_local_ned_message(
            self._ms(t), mavlink.MAV_FRAME_LOCAL_NED, sp.type_mask, *sp.local
        )

    def _home_position(self, t: float) -> Message | None:
        ap = self.ap
        if not ap.estimate_ready:
            return None
        lat, lon, alt = self._geodetic(ap.home).to_mavlink()
        x, y, z = ap.home - ap.origin
        return mavlink.MAVLink_home_position_message(
            lat, lon, alt, x, y, z, (1.0, 0.0, 0.0, 0.0), 0.0, 0.0, 0.0, self._usec(t)
        )

    def _gps_origin(self, t: float) -> Message | None:
        if not self.ap.origin_locked:
            return None
        lat, lon, alt = self._geodetic(self.ap.origin).to_mavlink()
        return mavlink.MAVLink_gps_global_origin_message(lat, lon, alt, self._usec(t))

    def _autopilot_version(self, t: float) -> Message:
        caps = (
            mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
            | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
            | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
            | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
        )
        if isinstance(self.ap, PX4):
            caps |= mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
            version = (1 << 24) | (14 << 16) | (0 << 8) | 0xFF
        else:
            caps |= mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
            version = (4 << 24) | (5 << 16) | (7 << 8) | 0xFF
        return mavlink.MAVLink_autopilot_version_message(
            caps,
            version,
            0,
            0,
            0,
            [0] * 8,
            [0] * 8,
            [0] * 8,
            0x1209,
            0x5740,
            0xF0C5 << 16 | self.sysid,
        )

    # ---- commands ---------------------------------------------------------------------
    def _on_command_long(self, msg: Message, t: float) -> None:
        params = (
            msg.param1,
            msg.param2,
            msg.param3,
            msg.param4,
            msg.param5,
            msg.param6,
            msg.param7,
        )
        key = (msg.get_srcSystem(), msg.command, tuple(0.0 if math.isnan(p) else p for p in params))
        # a resend (confirmation > 0) of a command just handled: acknowledge, act once
        self._recent = [r for r in self._recent if t - r.t < 3.0]
        if msg.confirmation > 0:
            for r in self._recent:
                if r.key == key:
                    self._ack(msg, msg.command, r.result)
                    return
        result = self._command(msg, msg.command, params, t)
        self._recent.append(_RecentCommand(key, t, result))
        self._answer(msg, msg.command, result)

    def _on_command_int(self, msg: Message, t: float) -> None:
        if msg.command == mavlink.MAV_CMD_NAV_TAKEOFF:
            if msg.frame in (mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_INT):
                result = self.ap.takeoff(t, msg.z - self._home_amsl())
            elif msg.frame in (
                mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
            ):
                result = self.ap.takeoff(t, msg.z)
            else:
                result = UNSUPPORTED
        else:
            params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.x, msg.y, msg.z)
            result = self._command(msg, msg.command, params, t)
        self._answer(msg, msg.command, result)

    def _answer(self, msg: Message, command: int, result: int) -> None:
        """COMMAND_ACK with the result; PX4 answers a mode change twice (ACCEPTED at once,
        then the result), as real PX4 does."""
        if isinstance(self.ap, PX4) and command == mavlink.MAV_CMD_DO_SET_MODE:
            self._ack(msg, command, ACCEPTED)
        self._ack(msg, command, result)

    def _home_amsl(self) -> float:
        return self.reference.alt - float(self.ap.home[2])

    def _command(self, msg: Message, command: int, p: tuple[float, ...], t: float) -> int:
        ap = self.ap
        if command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            if not math.isfinite(p[0]):
                return DENIED
            return ap.arm(t, p[0] > 0.5, force=abs(p[1] - _FORCE_DISARM) < 0.5)
        if command == mavlink.MAV_CMD_NAV_TAKEOFF:
            return ap.takeoff(t, self._takeoff_altitude(p[6]))
        if command == mavlink.MAV_CMD_NAV_LAND:
            return ap.set_mode(t, ap.LAND if hasattr(ap, "LAND") else ap.AUTO_LAND)
        if command == mavlink.MAV_CMD_DO_SET_MODE:
            mode = self._custom_mode_from(p[1], p[2])
            return FAILED if mode is None else ap.set_mode(t, mode)
        if command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            return self._set_interval(p[0], p[1], t)
        if command in (mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAV_CMD_GET_HOME_POSITION):
            msg_id = mavlink.MAVLINK_MSG_ID_HOME_POSITION
            if command == mavlink.MAV_CMD_REQUEST_MESSAGE:
                if not math.isfinite(p[0]):
                    return DENIED
                msg_id = int(p[0])
            if msg_id not in self._producers:
                return UNSUPPORTED
            return ACCEPTED if self._queue_produced(msg_id, t) else FAILED
        if command == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._queue_produced(mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, t)
            return ACCEPTED
        if command == mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN:
            return self._reboot(p[0])
        return UNSUPPORTED

    def _reboot(self, what: float) -> int:
        """Param1 1: restart the autopilot, after the ACK (``reboot_requested``, which the
        simulator acts on); refused while armed (ArduCopter SITL 4.7 answers FAILED)."""
        if what != 1.0:
            return UNSUPPORTED
        if self.ap.armed:
            return FAILED
        self.reboot_requested = True
        return ACCEPTED

    def _takeoff_altitude(self, p7: float) -> float:
        """Takeoff altitude above home, m: ArduCopter takes it relative, PX4 AMSL (NaN: default)."""
        if isinstance(self.ap, PX4):
            if not math.isfinite(p7):
                return float(self.ap.params["MIS_TAKEOFF_ALT"].value)
            return p7 - self._home_amsl()
        return p7

    def _custom_mode_from(self, main: float, sub: float) -> int | None:
        if not math.isfinite(main):
            return None
        if isinstance(self.ap, PX4):
            return (int(main) << 16) | ((int(sub) if math.isfinite(sub) else 0) << 24)
        return int(main)

    def _set_interval(self, msg_id_f: float, interval_us: float, t: float) -> int:
        if not (math.isfinite(msg_id_f) and math.isfinite(interval_us)):
            return DENIED
        msg_id = int(msg_id_f)
        if msg_id not in self._producers:
            return FAILED
        if interval_us < 0:
            self._schedule(msg_id, None, t)
        elif interval_us == 0:
            default = _DEFAULT_RATES[self.ap.flavour].get(msg_id)
            self._schedule(msg_id, 1.0 / default if default else None, t)
        else:
            self._schedule(msg_id, max(interval_us * 1e-6, 0.001), t)
        return ACCEPTED

    def _on_request_data_stream(self, msg: Message, t: float) -> None:
        if isinstance(self.ap, PX4):
            return  # PX4 ignores the legacy stream requests
        if msg.req_stream_id == mavlink.MAV_DATA_STREAM_ALL:
            groups = list(_STREAM_GROUPS.values())
        else:
            groups = [_STREAM_GROUPS.get(msg.req_stream_id, ())]
        for group in groups:
            for msg_id in group:
                if msg.start_stop and msg.req_message_rate > 0:
                    self._schedule(msg_id, 1.0 / msg.req_message_rate, t)
                else:
                    self._schedule(msg_id, None, t)

    def _on_set_mode(self, msg: Message, t: float) -> None:
        self.ap.set_mode(t, msg.custom_mode)  # no COMMAND_ACK, as on ArduCopter

    def _on_position_target(self, msg: Message, t: float) -> None:
        ok = self.ap.position_target(
            t,
            msg.coordinate_frame,
            msg.type_mask,
            (msg.x, msg.y, msg.z),
            (msg.vx, msg.vy, msg.vz),
            (msg.afx, msg.afy, msg.afz),
            msg.yaw,
            msg.yaw_rate,
        )
        if not ok:
            self.counters.rejected += 1

    def _on_set_gps_origin(self, msg: Message, t: float) -> None:
        point = Geodetic.from_mavlink(msg.latitude, msg.longitude, msg.altitude)
        if self.ap.set_gps_origin(t, geo.ned_of(self.reference, point)):
            self._queue_text(mavlink.MAV_SEVERITY_INFO, "GPS origin set")

    def _on_timesync(self, msg: Message, t: float) -> None:
        if msg.tc1 == 0:
            self._queue(mavlink.MAVLink_timesync_message(int(t * 1e9), msg.ts1))

    def _on_ftp(self, msg: Message, t: float) -> None:
        # No MAVLink FTP here: answer every request with a NAK so clients
        # (MAVProxy fetches parameters by FTP first) fall back at once.
        req = bytes(msg.payload)
        seq = struct.unpack_from("<H", req, 0)[0]
        head = struct.pack("<HBBBBBBI", (seq + 1) & 0xFFFF, req[2], _FTP_NAK, 1, req[3], 0, 0, 0)
        payload = head + bytes([_FTP_ERR_FAIL]) + bytes(251 - len(head) - 1)
        self._queue(
            mavlink.MAVLink_file_transfer_protocol_message(
                0, msg.get_srcSystem(), msg.get_srcComponent(), list(payload)
            )
        )

    def _on_mission_request_list(self, msg: Message, t: float) -> None:
        self._queue(
            mavlink.MAVLink_mission_count_message(
                msg.get_srcSystem(), msg.get_srcComponent(), 0, msg.mission_type
            )
        )

    # ---- parameters ------------------------------------------------------------------
    def _param_message(self, name: str, index: int) -> Message:
        p = self.ap.params[name]
        value = float(p.value)
        if isinstance(self.ap, PX4) and p.kind == mavlink.MAV_PARAM_TYPE_INT32:
            # PX4 sends integers bytewise inside the float field
            value = struct.unpack("<f", struct.pack("<i", int(p.value)))[0]
        return mavlink.MAVLink_param_value_message(
            name.encode(), value, p.kind, len(self.ap.params), index
        )

    def _on_param_request_list(self, msg: Message, t: float) -> None:
        for index, name in enumerate(self.ap.params):
            self._queue(self._param_message(name, index))

    def _on_param_request_read(self, msg: Message, t: float) -> None:
        names = list(self.ap.params)
        pid = _param_id(msg.param_id)
        if msg.param_index >= 0:
            if msg.param_index < len(names):
                self._queue(self._param_message(names[msg.param_index], msg.param_index))
        elif pid in self.ap.params:
            self._queue(self._param_message(pid, names.index(pid)))

    def _on_param_set(self, msg: Message, t: float) -> None:
        name = _param_id(msg.param_id)
        p = self.ap.params.get(name)
        if p is None:
            return
        value = msg.param_value
        if isinstance(self.ap, PX4) and p.kind == mavlink.MAV_PARAM_TYPE_INT32:
            value = struct.unpack("<i", struct.pack("<f", value))[0]
        if p.writable and math.isfinite(value):
            p.value = value
        else:
            self.counters.rejected += 1
        self._queue(self._param_message(name, list(self.ap.params).index(name)))


def _param_id(raw: str | bytes) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    return raw.rstrip("\x00")


#: Largest datagram a vehicle sends, bytes: several frames under a 1500-byte path MTU.
DATAGRAM_BYTES = 1200


class VehicleSocket(asyncio.DatagramProtocol):
    """One vehicle's UDP socket: ``udpout`` (send to a GCS) or ``udpin`` (listen).

    Datagrams go to ``on_datagram(data)``, which returns the frames to send
    back and whether the datagram held any MAVLink; ``send`` sends frames to
    every peer: the udpout target and whoever has sent this socket MAVLink.
    """

    #: Peers remembered besides the udpout target (the oldest is forgotten first).
    MAX_PEERS = 8

    def __init__(
        self, connection: Connection, on_datagram: Callable[[bytes], tuple[list[bytes], bool]]
    ) -> None:
        if connection.kind not in ("udpin", "udpout"):
            raise ValueError(f"a simulated vehicle speaks udpin or udpout, not {connection}")
        self.connection = connection
        self.on_datagram = on_datagram
        self.peers: list[tuple[str, int]] = []
        if connection.kind == "udpout":
            self.peers.append((connection.host, connection.port))
        self.transport: asyncio.DatagramTransport | None = None

    async def open(self) -> VehicleSocket:
        loop = asyncio.get_running_loop()
        if self.connection.kind == "udpout":
            await loop.create_datagram_endpoint(lambda: self, local_addr=("0.0.0.0", 0))
        else:
            await loop.create_datagram_endpoint(
                lambda: self, local_addr=(self.connection.host, self.connection.port)
            )
        return self

    @property
    def local_address(self) -> tuple[str, int]:
        assert self.transport is not None
        return self.transport.get_extra_info("sockname")[:2]

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        replies, valid = self.on_datagram(data)
        addr = addr[:2]
        if valid and addr not in self.peers:
            self.peers.append(addr)
            fixed = 1 if self.connection.kind == "udpout" else 0
            if len(self.peers) > self.MAX_PEERS + fixed:
                del self.peers[fixed]
        self.send(replies)

    def error_received(self, exc: Exception) -> None:
        pass  # e.g. ICMP port unreachable while no GCS listens yet: keep going

    def send(self, frames: list[bytes]) -> None:
        """Send ``frames`` to every peer, as few datagrams as fit in DATAGRAM_BYTES each
        (as ArduPilot packs its UDP output)."""
        if self.transport is None or not frames:
            return
        datagrams: list[bytes] = []
        batch = b""
        for frame in frames:
            if batch and len(batch) + len(frame) > DATAGRAM_BYTES:
                datagrams.append(batch)
                batch = b""
            batch += frame
        datagrams.append(batch)
        for peer in self.peers:
            for datagram in datagrams:
                self.transport.sendto(datagram, peer)

    def close(self) -> None:
        if self.transport is not None:
            self.transport.close()
