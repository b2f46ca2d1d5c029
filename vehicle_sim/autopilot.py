"""Autopilot mode logic of one simulated vehicle, in two flavours.

``ArduCopter`` and ``PX4`` reproduce what a ground station meets on the real
autopilots (DESIGN.md, "Talking like an autopilot"): their mode numbers,
arming rules, takeoff, landing, hold, and how they treat streamed
SET_POSITION_TARGET_LOCAL_NED setpoints and their loss. Each autopilot owns
one row of the batched ``Vehicles`` arrays and writes that row's setpoint and
mode bits; the inner loops (control.py) do the flying.

Nothing here reads a clock: every call takes ``t``, seconds since the
vehicle booted, on the simulation clock. Nothing here touches MAVLink
framing either: endpoint.py decodes messages and calls these methods with
plain numbers, and turns ``events`` (status texts, origin/home set) into
messages.

Positions given to and returned by an autopilot are in the vehicle's own
local NED frame (origin: its EKF origin), as on a real autopilot; the world
frame of ``Vehicles`` is reached by adding ``origin``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from vehicle_sim import control as C
from vehicle_sim.control import ControlParams
from vehicle_sim.physics import QUAT
from vehicle_sim.vehicles import Vehicles

ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
DENIED = mavlink.MAV_RESULT_DENIED
TEMPORARILY_REJECTED = mavlink.MAV_RESULT_TEMPORARILY_REJECTED
FAILED = mavlink.MAV_RESULT_FAILED
UNSUPPORTED = mavlink.MAV_RESULT_UNSUPPORTED

# SET_POSITION_TARGET type_mask bits
_IGNORE_POS = 0b111
_IGNORE_VEL = 0b111 << 3
_IGNORE_ACC = 0b111 << 6
_IGNORE_YAW = 1 << 10
_IGNORE_YAW_RATE = 1 << 11

#: Setpoints beyond these are refused as absurd, never flown.
MAX_SETPOINT_DISTANCE = 10_000.0  # m from the origin
MAX_SETPOINT_SPEED = 50.0  # m/s
MAX_SETPOINT_ACCEL = 50.0  # m/s²
MAX_SETPOINT_YAW_RATE = 10.0  # rad/s

SUPPORTED_FRAMES = (
    mavlink.MAV_FRAME_LOCAL_NED,
    mavlink.MAV_FRAME_LOCAL_OFFSET_NED,
    mavlink.MAV_FRAME_BODY_NED,
    mavlink.MAV_FRAME_BODY_OFFSET_NED,
)


def euler_of(w: float, x: float, y: float, z: float) -> tuple[float, float, float]:
    """Roll, pitch, yaw (rad, ZYX) of one attitude quaternion (w, x, y, z), body FRD -> NED.

    The same formulas as ``physics.euler_angles``, in scalar math: telemetry
    asks for one vehicle at a time, where the numpy version costs tens of
    microseconds per call whatever the fleet size.
    """
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = math.asin(min(max(2.0 * (w * y - z * x), -1.0), 1.0))
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw


@dataclass
class StatusText:
    """A STATUSTEXT to send (severity: MAV_SEVERITY_*)."""

    severity: int
    text: str


@dataclass
class OriginSet:
    """The EKF origin became known: send GPS_GLOBAL_ORIGIN unsolicited."""


@dataclass
class HomeSet:
    """Home was set: send HOME_POSITION unsolicited."""


Event = StatusText | OriginSet | HomeSet


@dataclass
class Param:
    """One autopilot parameter; ``kind`` is a MAV_PARAM_TYPE_*."""

    value: float
    kind: int = mavlink.MAV_PARAM_TYPE_REAL32
    writable: bool = True


@dataclass
class Setpoint:
    """An accepted position target, converted to the world frame (NED, SI)."""

    t: float
    pos: np.ndarray | None
    vel: np.ndarray | None
    acc: np.ndarray | None
    yaw: float | None
    yaw_rate: float | None
    # for the POSITION_TARGET_LOCAL_NED echo: the mask as received, and the target
    # converted to the local NED frame (x, y, z, vx, vy, vz, afx, afy, afz, yaw,
    # yaw_rate; 0 where the mask ignores a field), as ArduCopter and PX4 report it
    type_mask: int = 0
    local: tuple[float, ...] = ()


@dataclass
class Options:
    """Simulation options of one autopilot (not MAVLink parameters)."""

    #: Seconds after boot before the position estimate is ready (arming and
    #: LOCAL_POSITION_NED wait for it).
    estimate_delay: float = 5.0
    #: ArduCopter only: seconds after boot at which the initial flight mode
    #: (STABILIZE) is applied, overriding a mode set before (0: never).
    mode_override_time: float = 3.0
    #: The simulation's speedup. PX4's SITL start-up script sets COM_OF_LOSS_T to it
    #: (1 s of setpoint loss per unit of speedup, in flight seconds); ours does the same.
    speedup: float = 1.0


@dataclass
class _Flight:
    """What the vehicle is doing, flavour-independent."""

    armed: bool = False
    armed_at: float = 0.0
    taking_off: bool = False
    takeoff_z: float = 0.0  # world NED z target
    takeoff_at: float = 0.0  # when the climb was asked for, s
    takeoff_ground: float = 0.0  # world NED z it climbs from
    landing: bool = False
    landed_since: float | None = 0.0
    hold_pos: np.ndarray = field(default_factory=lambda: np.zeros(3))
    hold_yaw: float = 0.0
    setpoint: Setpoint | None = None


class Autopilot:
    """Logic both flavours share (arming, takeoff, land, hold, setpoints), for row ``index``."""

    flavour = ""
    mav_autopilot = 0
    #: Linear drag of the airframe the real stack's simulator flies, 1/s (physics.py).
    airframe_drag = 0.0013
    #: A takeoff climbs after this many seconds (motor spool-up, the stack's own ramp) on
    #: a target that rises from the ground with this acceleration (m/s²) up to this
    #: vertical speed (m/s), and slows down at the same rate to stop at the altitude.
    takeoff_delay = 0.0
    takeoff_accel = 1.5
    takeoff_speed = 2.5

    def __init__(
        self,
        vehicles: Vehicles,
        index: int,
        sysid: int,
        origin: np.ndarray,
        options: Options | None = None,
        control_params: ControlParams | None = None,
    ) -> None:
        self.v = vehicles
        self.i = index
        self.sysid = sysid
        # this vehicle's setpoint row (a view) and the fleet's landed flags: the arrays
        # are allocated once by Vehicles and updated in place
        self._row = vehicles.setpoint[index]
        self._landed = vehicles.landed
        #: World NED position of this vehicle's local origin (its EKF origin), m.
        self.origin = np.asarray(origin, dtype=float).copy()
        #: World NED position of home (where it booted), m.
        self.home = vehicles.pos[index].copy()
        self.options = options or Options()
        self.control_params = control_params or self.default_control_params()
        vehicles.set_control_params(index, self.control_params)
        vehicles.set_drag(index, self.airframe_drag)
        self.flight = _Flight()
        self.flight.hold_pos = self.home.copy()
        self.flight.hold_yaw = self.yaw
        self.events: list[Event] = []
        self.estimate_ready = False
        self.origin_locked = False
        self.home_set = False
        self.params: dict[str, Param] = self.default_params()
        self.mode = self.initial_mode()
        self.setpoints_received = 0
        self.setpoints_rejected = 0

    # ---- flavour hooks -------------------------------------------------
    def default_control_params(self) -> ControlParams:
        return ControlParams()

    def default_params(self) -> dict[str, Param]:
        return {}

    def initial_mode(self) -> int:
        raise NotImplementedError

    def mode_name(self) -> str:
        raise NotImplementedError

    def mode_behaviour(self) -> str:
        """One of "manual", "hold", "guided", "land", "takeoff"."""
        raise NotImplementedError

    def set_mode(self, t: float, custom_mode: int) -> int:
        """Switch flight mode; returns a MAV_RESULT."""
        raise NotImplementedError

    #: The flavour's landing mode, the mode a takeoff runs in, and the mode that flies
    #: setpoints; whether entering that mode keeps the setpoints already streamed (PX4
    #: OFFBOARD) or starts from a hold where it is (ArduCopter GUIDED).
    land_mode = -1
    takeoff_mode = -1
    setpoint_mode = -1
    keeps_setpoints_on_entry = False

    def _enter(self, t: float, custom_mode: int) -> None:
        """Switch to a mode already accepted: landing, takeoff and hold follow from it."""
        old = self.mode
        self.mode = custom_mode
        f = self.flight
        if custom_mode == self.land_mode:
            if self.armed and not self.landed:
                self.start_land(t)
        else:
            f.landing = False
        if custom_mode != self.takeoff_mode:
            f.taking_off = False
        if custom_mode == self.setpoint_mode and self.keeps_setpoints_on_entry:
            self.v.mode[self.i] |= C.RESET_REF
        elif old != custom_mode:
            self.hold_here()

    def heartbeat_base_mode(self) -> int:
        raise NotImplementedError

    # ---- state seen by telemetry ------------------------------------------
    @property
    def armed(self) -> bool:
        return self.flight.armed

    @property
    def landed(self) -> bool:
        return bool(self._landed[self.i])

    @property
    def local_position(self) -> np.ndarray:
        """Position in the vehicle's local NED frame, m."""
        return self.v.pos[self.i] - self.origin

    @property
    def velocity(self) -> np.ndarray:
        """Velocity, NED, m/s."""
        return self.v.vel[self.i].copy()

    @property
    def yaw(self) -> float:
        """Heading (ZYX yaw), rad, from north towards east."""
        return euler_of(*self.v.state[self.i, QUAT].tolist())[2]

    @property
    def setpoint(self) -> Setpoint | None:
        return self.flight.setpoint

    def landed_state(self) -> int:
        """MAV_LANDED_STATE_*."""
        if self.landed and not self.flight.taking_off:
            return mavlink.MAV_LANDED_STATE_ON_GROUND
        if self.flight.taking_off:
            return mavlink.MAV_LANDED_STATE_TAKEOFF
        if self.flight.landing:
            return mavlink.MAV_LANDED_STATE_LANDING
        return mavlink.MAV_LANDED_STATE_IN_AIR

    def system_status(self) -> int:
        if self.armed and not (self.landed and not self.flight.taking_off):
            return mavlink.MAV_STATE_ACTIVE
        return mavlink.MAV_STATE_STANDBY

    def text(self, severity: int, text: str) -> None:
        self.events.append(StatusText(severity, text))

    # ---- commands ----------------------------------------------------------
    def prearm_failure(self, t: float) -> str | None:
        """Why arming is refused now, or None."""
        if not self.estimate_ready:
            return "PreArm: Need Position Estimate"
        return None

    def arm(self, t: float, arm: bool, force: bool = False) -> int:
        """MAV_CMD_COMPONENT_ARM_DISARM: returns a MAV_RESULT."""
        f = self.flight
        if arm:
            if f.armed:
                return ACCEPTED
            why = None if force else self.prearm_failure(t)
            if why is not None:
                self.text(mavlink.MAV_SEVERITY_CRITICAL, why)
                return FAILED
            f.armed = True
            f.armed_at = t
            f.landed_since = t
            f.hold_pos = self.v.pos[self.i].copy()
            f.hold_yaw = self.yaw
            self._set_home(t)
            return ACCEPTED
        if not f.armed:
            return ACCEPTED
        if not self.landed and not force:
            self.text(mavlink.MAV_SEVERITY_CRITICAL, "Disarm: vehicle is flying (force with 21196)")
            return FAILED
        self._disarm(t, "Disarming motors")
        return ACCEPTED

    def _disarm(self, t: float, why: str) -> None:
        f = self.flight
        f.armed = False
        f.taking_off = False
        f.landing = False
        self.text(mavlink.MAV_SEVERITY_INFO, why)

    def _set_home(self, t: float) -> None:
        self.home = self.v.pos[self.i].copy()
        self.home_set = True
        self.events.append(HomeSet())

    def takeoff(self, t: float, altitude: float) -> int:
        """Climb to ``altitude`` m above home. Returns a MAV_RESULT."""
        f = self.flight
        if not f.armed or not self.landed or not math.isfinite(altitude) or altitude <= 0:
            return FAILED
        f.taking_off = True
        f.landing = False
        f.takeoff_z = self.home[2] - altitude
        f.takeoff_at = t
        f.takeoff_ground = float(self.v.pos[self.i, 2])
        f.hold_pos = self.v.pos[self.i].copy()
        f.hold_pos[2] = f.takeoff_z
        f.setpoint = None
        return ACCEPTED

    def start_land(self, t: float) -> None:
        f = self.flight
        f.landing = True
        f.taking_off = False
        f.hold_pos = self.v.pos[self.i].copy()

    #: Hold by flying to a braking point in position mode (PX4) rather than by
    #: braking the shaped velocity reference to zero (ArduCopter).
    hold_by_position = False

    def hold_here(self) -> None:
        """Brake and hold where the vehicle can stop."""
        f = self.flight
        pos = self.v.pos[self.i]
        vel = self.v.vel[self.i]
        a = max(self.control_params.accel_max_xy, 0.5)
        f.hold_pos = pos + vel * np.linalg.norm(vel) / (2.0 * a)
        f.hold_pos[2] = pos[2]
        f.hold_yaw = self.yaw
        f.setpoint = None
        self.v.mode[self.i] |= C.RESET_REF

    def set_gps_origin(self, t: float, origin_world: np.ndarray) -> bool:
        """SET_GPS_GLOBAL_ORIGIN: honoured only before the estimate is ready."""
        if self.origin_locked:
            return False
        self.origin = np.asarray(origin_world, dtype=float).copy()
        return True

    # ---- setpoints -----------------------------------------------------------
    def accepts_setpoints(self) -> bool:
        """Whether setpoints are stored now (they are flown only in the guided behaviour)."""
        return True

    def position_target(
        self,
        t: float,
        frame: int,
        type_mask: int,
        pos: tuple[float, float, float],
        vel: tuple[float, float, float],
        acc: tuple[float, float, float],
        yaw: float,
        yaw_rate: float,
    ) -> bool:
        """SET_POSITION_TARGET_LOCAL_NED; returns False if refused (counted by the caller)."""
        if frame not in SUPPORTED_FRAMES or not self.accepts_setpoints():
            self.setpoints_rejected += 1
            return False
        use_pos = type_mask & _IGNORE_POS != _IGNORE_POS
        use_vel = type_mask & _IGNORE_VEL != _IGNORE_VEL
        use_acc = type_mask & _IGNORE_ACC != _IGNORE_ACC
        use_yaw = not type_mask & _IGNORE_YAW
        use_rate = not type_mask & _IGNORE_YAW_RATE
        values = [
            *(pos if use_pos else ()),
            *(vel if use_vel else ()),
            *(acc if use_acc else ()),
            *((yaw,) if use_yaw else ()),
            *((yaw_rate,) if use_rate else ()),
        ]
        if not (use_pos or use_vel or use_acc) or not all(math.isfinite(x) for x in values):
            self.setpoints_rejected += 1
            return False
        if (
            (use_pos and max(abs(x) for x in pos) > MAX_SETPOINT_DISTANCE)
            or (use_vel and math.hypot(*vel) > MAX_SETPOINT_SPEED)
            or (use_acc and math.hypot(*acc) > MAX_SETPOINT_ACCEL)
            or (use_rate and abs(yaw_rate) > MAX_SETPOINT_YAW_RATE)
        ):
            self.setpoints_rejected += 1
            return False
        p = np.array(pos, dtype=float)
        v = np.array(vel, dtype=float)
        a = np.array(acc, dtype=float)
        yaw_now = self.yaw
        body = frame in (mavlink.MAV_FRAME_BODY_NED, mavlink.MAV_FRAME_BODY_OFFSET_NED)
        if body:
            c, s = math.cos(yaw_now), math.sin(yaw_now)
            rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
            p, v, a = rot @ p, rot @ v, rot @ a
        if frame == mavlink.MAV_FRAME_LOCAL_NED:
            world_pos = p + self.origin
        else:
            world_pos = p + self.v.pos[self.i]
        yaw_target = None
        if use_yaw:
            yaw_target = yaw + yaw_now if body else yaw
        self.flight.setpoint = Setpoint(
            t=t,
            pos=world_pos if use_pos else None,
            vel=v if use_vel else None,
            acc=a if use_acc else None,
            yaw=yaw_target,
            yaw_rate=yaw_rate if use_rate and not use_yaw else None,
            type_mask=type_mask,
            local=(
                *((world_pos - self.origin).tolist() if use_pos else (0.0, 0.0, 0.0)),
                *(v.tolist() if use_vel else (0.0, 0.0, 0.0)),
                *(a.tolist() if use_acc else (0.0, 0.0, 0.0)),
                yaw_target if yaw_target is not None else 0.0,
                yaw_rate if use_rate else 0.0,
            ),
        )
        self.setpoints_received += 1
        if self.flight.taking_off:
            self.flight.taking_off = False  # a new guided target ends the takeoff
        return True

    def setpoint_stale(self, t: float) -> bool:
        """Whether the current setpoint has timed out (flavour rule)."""
        return False

    def moving_target(self, sp: Setpoint, t: float) -> np.ndarray | None:
        """Where a setpoint's position target is at ``t`` (flavour rule), world NED."""
        return sp.pos

    def update_setpoint_watchdog(self, t: float, dt: float) -> None:
        """Flavour hook run every frame (``dt`` s) before the controller row is written."""

    # ---- the frame update -------------------------------------------------------
    def update(self, t: float, dt: float) -> None:
        """Advance mode logic by a frame of ``dt`` s ending at ``t``; writes the vehicle's row."""
        if not self.estimate_ready and t >= self.options.estimate_delay:
            self.estimate_ready = True
            self.origin_locked = True
            self.events.append(OriginSet())
            self.text(mavlink.MAV_SEVERITY_INFO, "EKF3 IMU0 is using GPS")
        self.update_setpoint_watchdog(t, dt)
        f = self.flight
        landed = self.landed
        if f.armed:
            if landed and not f.taking_off:
                if f.landed_since is None:
                    f.landed_since = t
            else:
                f.landed_since = None
            if f.taking_off and not landed and self.v.pos[self.i, 2] <= f.takeoff_z + 0.05:
                self.takeoff_complete(t)
            self.check_auto_disarm(t)
        self._write_row(t, dt, landed)

    def takeoff_complete(self, t: float) -> None:
        f = self.flight
        f.taking_off = False
        f.hold_yaw = self.yaw

    def check_auto_disarm(self, t: float) -> None:
        f = self.flight
        if f.landed_since is None:
            return
        if f.landing and t - f.landed_since >= self.land_disarm_delay():
            self._disarm(t, "Landed: disarming")
        elif not f.landing and t - f.landed_since >= self.disarm_delay():
            self._disarm(t, "Disarming: not flown after arming")

    def disarm_delay(self) -> float:
        return 10.0

    def land_disarm_delay(self) -> float:
        return 1.0

    def land_speed(self) -> float:
        return 0.5

    def yaw_free(self, sp: Setpoint) -> tuple[float | None, float | None]:
        """Yaw target and yaw rate when a setpoint gives neither (flavour rule)."""
        return self.flight.hold_yaw, None

    def _write_row(self, t: float, dt: float, landed: bool) -> None:
        f = self.flight
        i = self.i
        row = self._row
        mode = self.v.mode
        bits = int(mode[i]) & C.RESET_REF
        if not f.armed:
            mode[i] = bits
            return
        behaviour = self.mode_behaviour()
        if f.taking_off:
            behaviour = "takeoff"
        elif f.landing:
            behaviour = "land"
        climbing = behaviour == "takeoff" and t - f.takeoff_at >= self.takeoff_delay
        wants_air = climbing or (behaviour == "guided" and self.can_leave_ground_on_setpoints())
        if landed and not wants_air:
            mode[i] = bits | C.ARMED
            row[C.SP_POS] = self.v.pos[i]
            row[C.SP_VEL] = 0.0
            row[C.SP_ACC] = 0.0
            return
        bits |= C.ARMED | C.FLY
        row[C.SP_ACC] = 0.0
        row[C.SP_YAW] = f.hold_yaw
        if behaviour == "takeoff":
            climbed, rate, accel = self._takeoff_profile(
                t - f.takeoff_at - self.takeoff_delay, f.takeoff_ground - f.takeoff_z
            )
            row[C.SP_POS] = f.hold_pos
            row[2] = f.takeoff_ground - climbed
            row[C.SP_VEL] = 0.0
            row[5] = -rate
            row[8] = -accel
            bits |= C.POS_Z
        elif behaviour == "land":
            row[C.SP_VEL] = (0.0, 0.0, self.land_speed())
            row[C.SP_POS] = f.hold_pos
            bits |= C.POS_XY
        elif behaviour == "guided" and f.setpoint is not None and not self.setpoint_stale(t):
            bits |= self._write_setpoint(f.setpoint, row, t, dt)
        elif self.hold_by_position:  # hold, manual (no sticks), guided without a setpoint
            row[C.SP_POS] = f.hold_pos
            row[C.SP_VEL] = 0.0
            bits |= C.POS_XY | C.POS_Z
        else:
            row[C.SP_VEL] = 0.0
        mode[i] = bits

    def can_leave_ground_on_setpoints(self) -> bool:
        """Whether setpoints alone can lift the vehicle off (PX4 offboard: yes)."""
        return False

    def _takeoff_profile(self, tau: float, height: float) -> tuple[float, float, float]:
        """Height (m), climb rate (m/s) and its acceleration (m/s²) of the rising takeoff
        target ``tau`` s into a climb of ``height`` m: a trapezoid (or triangle) of
        takeoff_accel and takeoff_speed."""
        a = self.takeoff_accel
        v = min(self.takeoff_speed, math.sqrt(a * max(height, 0.0)))
        if tau <= 0.0 or v <= 0.0:
            return 0.0, 0.0, 0.0
        t_ramp = v / a
        total = 2.0 * t_ramp + (height - v * t_ramp) / v
        if tau >= total:
            return height, 0.0, 0.0
        if tau < t_ramp:
            return 0.5 * a * tau * tau, a * tau, a
        left = total - tau
        if left < t_ramp:
            return height - 0.5 * a * left * left, a * left, -a
        return 0.5 * v * t_ramp + v * (tau - t_ramp), v, 0.0

    def _write_setpoint(self, sp: Setpoint, row: np.ndarray, t: float, dt: float) -> int:
        bits = 0
        vel = sp.vel if sp.vel is not None else np.zeros(3)
        if sp.pos is not None:
            row[C.SP_POS] = self.moving_target(sp, t)
            bits |= C.POS_XY | C.POS_Z
        elif sp.vel is None and sp.acc is not None:
            # acceleration only: integrate it into the velocity target
            vel = row[C.SP_VEL] + sp.acc * dt
        row[C.SP_VEL] = vel
        row[C.SP_ACC] = sp.acc if sp.acc is not None else 0.0
        yaw, rate = (sp.yaw, sp.yaw_rate)
        if yaw is None and rate is None:
            yaw, rate = self.yaw_free(sp)
        if rate is not None:
            row[C.SP_YAW_RATE] = rate
            if not int(self.v.mode[self.i]) & C.YAW_RATE:
                bits |= C.RESET_REF
            bits |= C.YAW_RATE
        else:
            row[C.SP_YAW] = yaw
            self.flight.hold_yaw = yaw
        return bits


# ---------------------------------------------------------------------------
class ArduCopter(Autopilot):
    """ArduCopter 4.x as a GCS meets it (DESIGN's list, measured on SITL)."""

    flavour = "ardupilot"
    mav_autopilot = mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA

    STABILIZE, ALT_HOLD, AUTO, GUIDED, LOITER, RTL, LAND, POSHOLD, BRAKE = (
        0,
        2,
        3,
        4,
        5,
        6,
        9,
        16,
        17,
    )
    MODES: ClassVar[dict[int, str]] = {
        0: "STABILIZE",
        2: "ALT_HOLD",
        4: "GUIDED",
        5: "LOITER",
        9: "LAND",
        16: "POSHOLD",
        17: "BRAKE",
    }
    _BEHAVIOUR: ClassVar[dict[int, str]] = {
        0: "manual",
        2: "hold",
        4: "guided",
        5: "hold",
        9: "land",
        16: "hold",
        17: "hold",
    }
    _NEEDS_POSITION = (4, 5, 16, 17)
    land_mode = LAND
    takeoff_mode = setpoint_mode = GUIDED  # NAV_TAKEOFF climbs in GUIDED
    # Measured on ArduCopter SITL 4.7 (bench/fidelity.py): its "quad" airframe, a climb
    # that starts about 2.8 s after NAV_TAKEOFF (spool-up) and reaches 3 m 6 s after it
    airframe_drag = 0.15
    takeoff_delay = 2.8
    takeoff_accel = 0.8
    takeoff_speed = 2.4

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._override_done = self.options.mode_override_time <= 0

    def default_control_params(self) -> ControlParams:
        # GUIDED velocity control as measured on SITL: jerk/acceleration-limited shaping,
        # the position controller on the shaped target, PSC_VELXY_P 2 / I 1, attitude
        # input shaping (bench/fidelity.py fits them to the real step response)
        return ControlParams(
            pos_kp_xy=1.0, vel_kp_xy=2.0, vel_ki_xy=1.0, accel_tc=0.05, jerk_max_xy=4.0
        )

    def default_params(self) -> dict[str, Param]:
        i16 = mavlink.MAV_PARAM_TYPE_INT16
        i8 = mavlink.MAV_PARAM_TYPE_INT8
        cp = self.control_params
        return {
            "SYSID_THISMAV": Param(self.sysid, i16, writable=False),
            "GUID_TIMEOUT": Param(3.0),
            "DISARM_DELAY": Param(10, i8),
            "LAND_SPEED": Param(50, i16),
            "WPNAV_SPEED": Param(cp.speed_max_xy * 100),
            "WPNAV_SPEED_UP": Param(cp.speed_max_up * 100),
            "WPNAV_SPEED_DN": Param(cp.speed_max_down * 100),
            "WPNAV_ACCEL": Param(cp.accel_max_xy * 100),
            "PSC_JERK_XY": Param(cp.jerk_max_xy),
            "ANGLE_MAX": Param(round(math.degrees(cp.tilt_max) * 100), i16),
            "FRAME_CLASS": Param(1, i8, writable=False),
            "FRAME_TYPE": Param(1 if self.v.frames[self.i] == "x" else 0, i8, writable=False),
            "ARMING_CHECK": Param(1, i16),
        }

    def initial_mode(self) -> int:
        return self.STABILIZE

    def mode_name(self) -> str:
        return self.MODES.get(self.mode, str(self.mode))

    def mode_behaviour(self) -> str:
        return self._BEHAVIOUR[self.mode]

    def set_mode(self, t: float, custom_mode: int) -> int:
        if custom_mode not in self.MODES:
            self.text(
                mavlink.MAV_SEVERITY_WARNING,
                f"Flight mode change failed: unknown mode {custom_mode}",
            )
            return FAILED
        # disarmed, ArduCopter lets any mode in (the arming checks catch it later)
        if self.armed and custom_mode in self._NEEDS_POSITION and not self.estimate_ready:
            self.text(
                mavlink.MAV_SEVERITY_WARNING,
                f"Mode change to {self.MODES[custom_mode]} failed: requires position",
            )
            return FAILED
        self._enter(t, custom_mode)
        return ACCEPTED

    def update(self, t: float, dt: float) -> None:
        if not self._override_done and t >= self.options.mode_override_time:
            self._override_done = True
            if self.mode != self.STABILIZE:
                self._enter(t, self.STABILIZE)  # the initial flight mode wins
        super().update(t, dt)

    def accepts_setpoints(self) -> bool:
        return self.mode == self.GUIDED and self.armed

    def setpoint_stale(self, t: float) -> bool:
        sp = self.flight.setpoint
        if sp is None:
            return True
        if sp.pos is not None and sp.vel is None and sp.acc is None:
            return False  # a position target alone does not time out
        return t - sp.t > self.params["GUID_TIMEOUT"].value

    def update_setpoint_watchdog(self, t: float, dt: float) -> None:
        # GUID_TIMEOUT over a velocity target: brake to a hover and stay in GUIDED (the
        # target is dropped, as ArduCopter zeroes it); over a position + velocity target
        # the velocity is zeroed and the position target stays where it had moved on to
        sp = self.flight.setpoint
        if (
            sp is not None
            and self.mode == self.GUIDED
            and not self.flight.taking_off
            and self.setpoint_stale(t)
        ):
            if sp.pos is not None and sp.vel is not None:
                timeout = self.params["GUID_TIMEOUT"].value
                self._position_target(self.moving_target(sp, sp.t + timeout), t)
            else:
                self.hold_here()

    def _position_target(self, target: np.ndarray, t: float) -> None:
        """A position target alone (world NED, m), as GUIDED holds one: it never times out."""
        mask = _IGNORE_VEL | _IGNORE_ACC | _IGNORE_YAW | _IGNORE_YAW_RATE
        local = (*(target - self.origin).tolist(), *(0.0,) * 8)
        self.flight.setpoint = Setpoint(t, target, None, None, None, None, mask, local)

    def moving_target(self, sp: Setpoint, t: float) -> np.ndarray | None:
        # ArduCopter moves a position + velocity target on at its velocity
        if sp.pos is None or sp.vel is None:
            return sp.pos
        return sp.pos + sp.vel * (t - sp.t)

    def takeoff(self, t: float, altitude: float) -> int:
        if self.mode != self.GUIDED:
            return FAILED
        return super().takeoff(t, altitude)

    def takeoff_complete(self, t: float) -> None:
        super().takeoff_complete(t)
        if self.mode == self.GUIDED:
            # GUIDED goes on holding the takeoff target as a position target (it
            # does not time out), so the vehicle settles at the altitude asked for
            target = self.flight.hold_pos.copy()
            target[2] = self.flight.takeoff_z
            self._position_target(target, t)

    def heartbeat_base_mode(self) -> int:
        base = (
            mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
            | mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        )
        if self.mode in (self.GUIDED, self.LOITER, self.POSHOLD, self.BRAKE):
            base |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
        if self.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        return base

    def disarm_delay(self) -> float:
        return float(self.params["DISARM_DELAY"].value)

    def land_speed(self) -> float:
        return self.params["LAND_SPEED"].value / 100.0

    def yaw_free(self, sp: Setpoint) -> tuple[float | None, float | None]:
        # ArduCopter with the yaw bits ignored turns the nose to its direction of travel:
        # its own velocity above 1 m/s, not the setpoint's (look-ahead yaw), so a reversal
        # does not spin it round before it has slowed
        v = self.v.vel[self.i]
        if math.hypot(v[0], v[1]) > 1.0:
            self.flight.hold_yaw = math.atan2(v[1], v[0])
        return self.flight.hold_yaw, None


# ---------------------------------------------------------------------------
def px4_mode(main: int, sub: int = 0) -> int:
    """PX4 custom_mode: main mode in byte 2, sub mode in byte 3."""
    return (main << 16) | (sub << 24)


class PX4(Autopilot):
    """PX4 as a GCS meets it (measured on PX4 v1.17-dev SIH, bench/fidelity.py).

    Boots in AUTO.LOITER; OFFBOARD is accepted once a setpoint younger than
    COM_OF_LOSS_T has arrived; when setpoints stop it keeps the last one for
    COM_OF_LOSS_T, then takes the offboard-loss action COM_OBL_RC_ACT (with no
    RC, position mode is unavailable and the default 0 ends in Return: it flies
    home at about 3 m/s and lands; 4 lands, 5 holds). Its velocity loop and the
    SIH airframe's drag give the slow creep of a real PX4 SIH velocity step.
    """

    flavour = "px4"
    mav_autopilot = mavlink.MAV_AUTOPILOT_PX4
    hold_by_position = True
    airframe_drag = 1.0  # SIH_KDV 1 N/(m/s) on SIH_MASS 1 kg
    takeoff_delay = 3.3  # AUTO.TAKEOFF's spool-up and MPC_TKO_RAMP_T
    takeoff_accel = 1.0
    takeoff_speed = 0.75
    #: Return mode's horizontal speed, m/s.
    return_speed = 3.0

    MANUAL = px4_mode(1)
    ALTCTL = px4_mode(2)
    POSCTL = px4_mode(3)
    AUTO_TAKEOFF = px4_mode(4, 2)
    AUTO_LOITER = px4_mode(4, 3)
    AUTO_RTL = px4_mode(4, 5)
    AUTO_LAND = px4_mode(4, 6)
    OFFBOARD = px4_mode(6)
    STABILIZED = px4_mode(7)
    MODES: ClassVar[dict[int, str]] = {
        MANUAL: "MANUAL",
        ALTCTL: "ALTCTL",
        POSCTL: "POSCTL",
        AUTO_TAKEOFF: "AUTO.TAKEOFF",
        AUTO_LOITER: "AUTO.LOITER",
        AUTO_RTL: "AUTO.RTL",
        AUTO_LAND: "AUTO.LAND",
        OFFBOARD: "OFFBOARD",
        STABILIZED: "STABILIZED",
    }
    _BEHAVIOUR: ClassVar[dict[int, str]] = {
        MANUAL: "manual",
        STABILIZED: "manual",
        ALTCTL: "hold",
        POSCTL: "hold",
        AUTO_LOITER: "hold",
        AUTO_RTL: "return",
        AUTO_TAKEOFF: "takeoff",
        AUTO_LAND: "land",
        OFFBOARD: "guided",
    }
    _NEEDS_POSITION = (POSCTL, AUTO_LOITER, AUTO_RTL, AUTO_TAKEOFF, AUTO_LAND, OFFBOARD)
    #: COM_OBL_RC_ACT -> the mode it ends in with no RC (position, altitude and
    #: stabilized modes need sticks, so PX4 falls back to Return).
    _OFFBOARD_LOSS: ClassVar[dict[int, int]] = {
        0: AUTO_RTL, 1: AUTO_RTL, 2: AUTO_RTL, 3: AUTO_RTL, 4: AUTO_LAND, 5: AUTO_LOITER,
    }  # fmt: skip
    land_mode = AUTO_LAND
    takeoff_mode = AUTO_TAKEOFF
    setpoint_mode = OFFBOARD
    keeps_setpoints_on_entry = True

    def default_control_params(self) -> ControlParams:
        # offboard velocity setpoints go straight into PX4's velocity PID (MPC_XY_VEL_P_ACC
        # 1.8, _I_ACC 0.4, _D_ACC 0.2, integrating always; MPC_XY_P 0.95; MPC_Z_VEL_P_ACC
        # 4, _I_ACC 2), no shaping
        return ControlParams(
            pos_kp_xy=0.95, vel_kp_xy=1.8, vel_ki_xy=0.4, vel_kd_xy=0.2, vel_i_zone=1.0e9,
            vel_i_max=10.0, vel_kp_z=4.0, vel_ki_z=2.0, accel_tc=0.1, jerk_max_xy=0.0,
            jerk_max_z=0.0, accel_max_xy=3.0, speed_max_up=3.0, speed_max_down=1.5,
        )  # fmt: skip

    def default_params(self) -> dict[str, Param]:
        i32 = mavlink.MAV_PARAM_TYPE_INT32
        cp = self.control_params
        return {
            "MAV_SYS_ID": Param(self.sysid, i32, writable=False),
            "COM_OF_LOSS_T": Param(1.0 * self.options.speedup),
            "COM_OBL_RC_ACT": Param(0, i32),
            "COM_DISARM_PRFLT": Param(10.0),
            "COM_DISARM_LAND": Param(2.0),
            "MIS_TAKEOFF_ALT": Param(2.5),
            "MPC_XY_VEL_MAX": Param(cp.speed_max_xy),
            "MPC_Z_VEL_MAX_UP": Param(cp.speed_max_up),
            "MPC_ACC_HOR": Param(cp.accel_max_xy),
            "MPC_LAND_SPEED": Param(0.7),
            "CAL_ACC0_ID": Param(1311244, i32, writable=False),
        }

    def initial_mode(self) -> int:
        return self.AUTO_LOITER

    def prearm_failure(self, t: float) -> str | None:
        if not self.estimate_ready:
            return "Arming denied: Resolve system health failures first"
        return None

    def mode_name(self) -> str:
        return self.MODES.get(self.mode, hex(self.mode))

    def mode_behaviour(self) -> str:
        return self._BEHAVIOUR[self.mode]

    def offboard_signal(self, t: float) -> bool:
        """Whether a setpoint younger than COM_OF_LOSS_T has arrived."""
        sp = self.flight.setpoint
        return sp is not None and t - sp.t <= self.params["COM_OF_LOSS_T"].value

    def set_mode(self, t: float, custom_mode: int) -> int:
        if custom_mode not in self.MODES:
            return UNSUPPORTED
        if custom_mode in self._NEEDS_POSITION and not self.estimate_ready:
            self.text(
                mavlink.MAV_SEVERITY_CRITICAL, "Switching to mode failed: no position estimate"
            )
            return DENIED
        if custom_mode == self.OFFBOARD and not self.offboard_signal(t):
            self.text(
                mavlink.MAV_SEVERITY_CRITICAL, "Switching to Offboard is currently not available"
            )
            return TEMPORARILY_REJECTED
        if custom_mode == self.AUTO_TAKEOFF:
            return self.takeoff(t, self.params["MIS_TAKEOFF_ALT"].value)
        self._enter(t, custom_mode)
        return ACCEPTED

    def takeoff(self, t: float, altitude: float) -> int:
        result = super().takeoff(t, altitude)
        if result == ACCEPTED:
            self.mode = self.AUTO_TAKEOFF
        return result

    def takeoff_complete(self, t: float) -> None:
        super().takeoff_complete(t)
        self._enter(t, self.AUTO_LOITER)

    def update_setpoint_watchdog(self, t: float, dt: float) -> None:
        if self.mode == self.OFFBOARD and not self.offboard_signal(t):
            action = int(self.params["COM_OBL_RC_ACT"].value)
            self.text(mavlink.MAV_SEVERITY_CRITICAL, "Failsafe activated: no offboard")
            if action in (6, 7):
                self._disarm(t, "Failsafe: disarming")
                return
            self._enter(t, self._OFFBOARD_LOSS.get(action, self.AUTO_RTL))
        if self.mode == self.AUTO_RTL:
            self._return_home(t, dt)

    def _return_home(self, t: float, dt: float) -> None:
        """Return: a hold point that moves towards home at return_speed, then land there."""
        f = self.flight
        pos = self.v.pos[self.i]
        home = self.home[:2]
        gap = home - f.hold_pos[:2]
        dist = float(np.hypot(*gap))
        step = self.return_speed * dt
        if dist > step:
            f.hold_pos[:2] += gap * (step / dist)
        else:
            f.hold_pos[:2] = home
            if float(np.hypot(*(pos[:2] - home))) < 0.5:
                self._enter(t, self.AUTO_LAND)

    def can_leave_ground_on_setpoints(self) -> bool:
        sp = self.flight.setpoint
        if sp is None:
            return False
        if sp.pos is not None:
            return sp.pos[2] < self.v.pos[self.i, 2] - 0.1
        return sp.vel is not None and sp.vel[2] < -0.1

    def heartbeat_base_mode(self) -> int:
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.mode in (self.MANUAL, self.STABILIZED, self.ALTCTL, self.POSCTL):
            base |= mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        base |= mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
        if self.mode in (self.POSCTL, self.OFFBOARD) or self.mode >> 16 & 0xFF == 4:
            base |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
        if self.mode >> 16 & 0xFF == 4:
            base |= mavlink.MAV_MODE_FLAG_AUTO_ENABLED
        if self.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        return base

    def disarm_delay(self) -> float:
        return float(self.params["COM_DISARM_PRFLT"].value)

    def land_disarm_delay(self) -> float:
        return float(self.params["COM_DISARM_LAND"].value)

    def land_speed(self) -> float:
        return float(self.params["MPC_LAND_SPEED"].value)


FLAVOURS: dict[str, type[Autopilot]] = {"ardupilot": ArduCopter, "px4": PX4}
