"""How the ground station speaks to each autopilot flavour.

The flavour comes from the vehicle's HEARTBEAT (``autopilot`` field). Each
``Dialect`` knows that autopilot's mode numbers, how to ask for a mode, how
it takes off, and whether it needs setpoints streaming before it accepts
the setpoint-driven mode:

* **ArduCopter**: GUIDED (4) flies setpoints; takeoff by MAV_CMD_NAV_TAKEOFF
  with a relative altitude; hold is LOITER (5); LAND (9).
* **PX4**: OFFBOARD (main mode 6) flies setpoints and is accepted once a
  recent setpoint has arrived (the GCS streams half a second first); its
  offboard-loss action is set to hold (or land) before it arms; takeoff is an
  OFFBOARD position setpoint above the vehicle; hold is AUTO.LOITER;
  AUTO.LAND. It takes a setpoint's acceleration as pure feedforward.

Messages are built here and sent by the manager; nothing here keeps state.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field

import numpy as np

from mission.wire import Message, Packed, mavlink, pack_rows, row_dtype

# SET_POSITION_TARGET_LOCAL_NED type_mask bits
IGNORE_POS = 0b111
IGNORE_VEL = 0b111 << 3
IGNORE_ACC = 0b111 << 6
IGNORE_YAW = 1 << 10
IGNORE_YAW_RATE = 1 << 11

ARDUCOPTER_MODES = {
    0: "STABILIZE", 1: "ACRO", 2: "ALT_HOLD", 3: "AUTO", 4: "GUIDED", 5: "LOITER", 6: "RTL",
    7: "CIRCLE", 9: "LAND", 11: "DRIFT", 13: "SPORT", 15: "AUTOTUNE", 16: "POSHOLD",
    17: "BRAKE", 18: "THROW", 20: "GUIDED_NOGPS", 21: "SMART_RTL",
}  # fmt: skip


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """PX4's custom_mode: main mode in byte 2, sub mode in byte 3."""
    return (main << 16) | (sub << 24)


PX4_MAIN = {
    1: "MANUAL",
    2: "ALTCTL",
    3: "POSCTL",
    4: "AUTO",
    5: "ACRO",
    6: "OFFBOARD",
    7: "STABILIZED",
}
PX4_AUTO = {1: "READY", 2: "TAKEOFF", 3: "LOITER", 4: "MISSION", 5: "RTL", 6: "LAND", 8: "FOLLOW"}


@dataclass(frozen=True)
class Dialect:
    """One autopilot flavour's vocabulary, as custom_mode numbers and commands."""

    flavour: str
    guided: int
    hold: int
    land: int
    #: Seconds of streamed setpoints before the guided mode is asked for.
    prestream: float
    #: True: take off with MAV_CMD_NAV_TAKEOFF; False: with a position setpoint.
    takeoff_by_command: bool
    #: True: a setpoint's acceleration is pure feedforward to the velocity controller
    #: (PX4), so the GCS adds drag × velocity to it; False: it is the derivative of the
    #: velocity target, integrated into it (ArduCopter GUIDED).
    acceleration_feedforward: bool = False
    #: True: a velocity setpoint is integrated into a position target of the autopilot's
    #: own (ArduCopter GUIDED), so a scripted leader is flown by velocity like its followers
    #: and, when setpoints stop, stops as they do; False: the velocity is flown as it is
    #: (PX4), and a scripted leader is flown by position + velocity target (flown by
    #: velocity, steered to its path by the GCS on its estimate, PX4 SIH's formation
    #: once reached 3.3 m RMS). Its followers' velocity setpoints then carry a position
    #: target too, where each is (half a cycle on): in flight it asks nothing of the
    #: velocity, and when setpoints stop (PX4 keeps the last one for COM_OF_LOSS_T, then
    #: holds) every vehicle slows towards its last target alike, where followers flown
    #: by velocity alone coasted on at full speed and one came within 0.58 m of its
    #: leader on PX4 SIH.
    holds_path: bool = True
    #: The parameter that says what the vehicle does when setpoints stop, and its values
    #: for "hold" and "land", newest name first (empty: the autopilot has none to set).
    loss_params: tuple[tuple[str, dict[str, int]], ...] = field(default=())

    def mode_name(self, custom_mode: int) -> str:
        if self.flavour == "px4":
            main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
            name = PX4_MAIN.get(main, f"MAIN{main}")
            return f"{name}.{PX4_AUTO.get(sub, sub)}" if main == 4 else name
        return ARDUCOPTER_MODES.get(custom_mode, f"MODE{custom_mode}")

    def set_mode(self, target: int, custom_mode: int) -> Message:
        """MAV_CMD_DO_SET_MODE for ``custom_mode`` (acknowledged by both autopilots)."""
        if self.flavour == "px4":
            params = (custom_mode >> 16 & 0xFF, custom_mode >> 24 & 0xFF)
        else:
            params = (custom_mode, 0)
        return command_long(
            target,
            mavlink.MAV_CMD_DO_SET_MODE,
            mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
            *params,
        )

    def takeoff(self, target: int, altitude: float, home_amsl: float | None) -> Message:
        """MAV_CMD_NAV_TAKEOFF to ``altitude`` m above home (PX4 takes it AMSL)."""
        if self.flavour == "px4":
            alt = home_amsl + altitude if home_amsl is not None else math.nan
            return command_long(target, mavlink.MAV_CMD_NAV_TAKEOFF, *([math.nan] * 6), alt)
        return command_long(target, mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, 0, 0, altitude)


ARDUCOPTER = Dialect("ardupilot", guided=4, hold=5, land=9, prestream=0.0, takeoff_by_command=True)
PX4 = Dialect(
    "px4",
    guided=px4_custom_mode(6),
    hold=px4_custom_mode(4, 3),
    land=px4_custom_mode(4, 6),
    prestream=0.5,
    takeoff_by_command=False,
    acceleration_feedforward=True,
    holds_path=False,
    # v1.14+: COM_OBL_RC_ACT (5 Hold, 4 Land; 0 Position needs sticks, so with no RC it
    # ends in Return); before: COM_OBL_ACT (1 Hold, 0 Land)
    loss_params=(
        ("COM_OBL_RC_ACT", {"hold": 5, "land": 4}),
        ("COM_OBL_ACT", {"hold": 1, "land": 0}),
    ),
)
DIALECTS = {"ardupilot": ARDUCOPTER, "px4": PX4}


def dialect_for(flavour: str | None) -> Dialect:
    """The dialect of a flavour seen in HEARTBEAT; unknown autopilots get ArduCopter's."""
    return DIALECTS.get(flavour or "", ARDUCOPTER)


def command_long(target: int, command: int, *params: float, confirmation: int = 0) -> Message:
    """COMMAND_LONG to (target, component 1); missing params are 0."""
    p = [*params, *([0.0] * (7 - len(params)))]
    return mavlink.MAVLink_command_long_message(
        target, mavlink.MAV_COMP_ID_AUTOPILOT1, command, confirmation, *p
    )


def arm(target: int, armed: bool = True) -> Message:
    return command_long(target, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0 if armed else 0.0)


def reboot(target: int) -> Message:
    """MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN: restart the autopilot (param1 1)."""
    return command_long(target, mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1.0)


def message_interval(target: int, msg_id: int, rate_hz: float) -> Message:
    """MAV_CMD_SET_MESSAGE_INTERVAL (rate 0: stop the stream)."""
    interval = 1e6 / rate_hz if rate_hz > 0 else -1.0
    return command_long(target, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, interval)


def request_message(target: int, msg_id: int) -> Message:
    return command_long(target, mavlink.MAV_CMD_REQUEST_MESSAGE, msg_id)


def _position_target(
    target: int,
    time_boot_ms: int,
    mask: int,
    pos: np.ndarray | None = None,
    vel: np.ndarray | None = None,
    acc: np.ndarray | None = None,
    yaw: float = 0.0,
    yaw_rate: float = 0.0,
) -> Message:
    """SET_POSITION_TARGET_LOCAL_NED in the vehicle's local NED frame; absent fields are 0."""
    zero = (0.0, 0.0, 0.0)
    return mavlink.MAVLink_set_position_target_local_ned_message(
        time_boot_ms,
        target,
        mavlink.MAV_COMP_ID_AUTOPILOT1,
        mavlink.MAV_FRAME_LOCAL_NED,
        mask,
        *(zero if pos is None else (float(x) for x in pos)),
        *(zero if vel is None else (float(x) for x in vel)),
        *(zero if acc is None else (float(x) for x in acc)),
        yaw,
        yaw_rate,
    )


def velocity_setpoint(
    target: int,
    time_boot_ms: int,
    vel: np.ndarray,
    acc: np.ndarray | None = None,
    yaw: float | None = None,
    hold_yaw: bool = True,
    pos: np.ndarray | None = None,
) -> Message:
    """SET_POSITION_TARGET_LOCAL_NED with a velocity (NED, m/s) and optional acceleration.

    ``yaw`` (rad) when given; else with ``hold_yaw`` a zero yaw rate (keep the
    heading), else neither (ArduCopter then faces the direction of travel). ``pos``
    (local NED, m), when given, is sent as the position target the velocity is flown
    from (``Dialect.holds_path``; the GCS packs those in one go, ``velocity_setpoints``,
    and this is what each of its rows must be).
    """
    mask = (IGNORE_POS if pos is None else 0) | (IGNORE_ACC if acc is None else 0)
    if yaw is not None and math.isfinite(yaw):
        return _position_target(
            target, time_boot_ms, mask | IGNORE_YAW_RATE, pos=pos, vel=vel, acc=acc, yaw=yaw
        )
    mask |= IGNORE_YAW if hold_yaw else IGNORE_YAW | IGNORE_YAW_RATE
    return _position_target(target, time_boot_ms, mask, pos=pos, vel=vel, acc=acc)


_TARGET = mavlink.MAVLink_set_position_target_local_ned_message
_TARGET_ROW = row_dtype(_TARGET)


def velocity_setpoints(
    targets: np.ndarray,
    time_boot_ms: int,
    vel: np.ndarray,
    acc: np.ndarray,
    yaw: np.ndarray,
    pos: np.ndarray,
) -> list[Packed]:
    """``velocity_setpoint`` for N vehicles at once, packed (``mission.wire.Packed``): row
    i, byte for byte, is ``velocity_setpoint(targets[i], time_boot_ms, vel[i], acc[i],
    yaw[i], pos=pos[i])``, where a row of ``acc`` or ``pos`` with a value not finite in it,
    or a ``yaw`` not finite, stands for None (the heading then held). ``targets`` (N,)
    sysids; ``vel``, ``acc``, ``pos`` (N, 3), local NED (m/s, m/s², m); ``yaw`` (N,),
    rad."""
    n = len(targets)
    rows = np.zeros(n, _TARGET_ROW)
    rows["time_boot_ms"] = time_boot_ms
    rows["target_system"] = targets
    rows["target_component"] = mavlink.MAV_COMP_ID_AUTOPILOT1
    rows["coordinate_frame"] = mavlink.MAV_FRAME_LOCAL_NED
    mask = np.zeros(n, dtype=np.uint16)
    for names, values, ignore in (
        ("xyz", pos, IGNORE_POS),
        (("afx", "afy", "afz"), acc, IGNORE_ACC),
    ):
        given = np.isfinite(values).all(axis=1)
        mask[~given] |= ignore
        for k, name in enumerate(names):
            rows[name] = np.where(given, values[:, k], 0.0)
    for k, name in enumerate(("vx", "vy", "vz")):
        rows[name] = vel[:, k]
    has_yaw = np.isfinite(yaw)
    rows["yaw"] = np.where(has_yaw, yaw, 0.0)
    mask |= np.where(has_yaw, IGNORE_YAW_RATE, IGNORE_YAW).astype(np.uint16)
    rows["type_mask"] = mask
    return pack_rows(_TARGET, rows)


def trajectory_setpoint(
    target: int, time_boot_ms: int, pos: np.ndarray, vel: np.ndarray, acc: np.ndarray
) -> Message:
    """SET_POSITION_TARGET_LOCAL_NED with position (local NED, m), velocity and acceleration
    feedforward; yaw bits ignored."""
    mask = IGNORE_YAW | IGNORE_YAW_RATE
    return _position_target(target, time_boot_ms, mask, pos=pos, vel=vel, acc=acc)


def position_setpoint(target: int, time_boot_ms: int, pos: np.ndarray) -> Message:
    """SET_POSITION_TARGET_LOCAL_NED with a position (the vehicle's local NED, m), yaw held."""
    return _position_target(target, time_boot_ms, IGNORE_VEL | IGNORE_ACC | IGNORE_YAW, pos=pos)


def param_set(target: int, name: str, value: float, flavour: str) -> Message:
    """PARAM_SET of an integer parameter (PX4 takes integers bytewise in the float field)."""
    raw = struct.unpack("<f", struct.pack("<i", int(value)))[0] if flavour == "px4" else value
    return mavlink.MAVLink_param_set_message(
        target, mavlink.MAV_COMP_ID_AUTOPILOT1, name.encode(), raw, mavlink.MAV_PARAM_TYPE_INT32
    )


def timesync(ts1: int) -> Message:
    """A TIMESYNC request (tc1 0): the autopilot answers with its own time in tc1 and
    ``ts1`` (ns) as sent, so the answer's arrival gives the round trip."""
    return mavlink.MAVLink_timesync_message(0, ts1)


def heartbeat() -> Message:
    """The GCS's own HEARTBEAT (type GCS)."""
    return mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE, 3
    )
