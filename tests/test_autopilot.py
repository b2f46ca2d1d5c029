"""Autopilot mode logic of both flavours, in process, on the simulation clock.

Every test drives a ``Simulator`` through real MAVLink 2 frames (the
conftest ``Gcs``) and reads what a ground station would read back: COMMAND_ACK,
STATUSTEXT, HEARTBEAT and the telemetry's own ``time_boot_ms``. Nothing here
sleeps or reads the wall clock.
"""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from conftest import NAN, Gcs, make_sim

from mission import geo
from mission.geo import Geodetic
from mission.model import DEFAULT_REFERENCE
from mission.wire import Message, mavlink
from vehicle_sim.autopilot import PX4, ArduCopter, Options, px4_mode
from vehicle_sim.simulator import Simulator, VehicleSpec

M = mavlink
ACCEPTED = M.MAV_RESULT_ACCEPTED
FAILED = M.MAV_RESULT_FAILED
DENIED = M.MAV_RESULT_DENIED
ARMED_FLAG = M.MAV_MODE_FLAG_SAFETY_ARMED
HOME_AMSL = DEFAULT_REFERENCE.alt  # m, the ground under the default reference

# SET_POSITION_TARGET_LOCAL_NED type masks (bits set = ignored)
IGN_POS, IGN_VEL, IGN_ACC, IGN_YAW, IGN_RATE = 0b111, 0b111 << 3, 0b111 << 6, 1 << 10, 1 << 11
VEL_ONLY = IGN_POS | IGN_ACC | IGN_YAW | IGN_RATE
POS_ONLY = IGN_VEL | IGN_ACC | IGN_YAW | IGN_RATE
POS_VEL = IGN_ACC | IGN_YAW | IGN_RATE

FAST = {"estimate_delay": 1.0, "mode_override_time": 0.5}


# ---- helpers ------------------------------------------------------------------------------------
def booted(flavour: str, **options: float) -> Gcs:
    """One vehicle, its position and attitude streamed at 25 Hz (as a GCS would ask)."""
    g = Gcs(make_sim(flavour, **{**FAST, **options}))
    for msg_id in (M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, M.MAVLINK_MSG_ID_ATTITUDE):
        assert g.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 40_000).result == ACCEPTED
    return g


def target(
    frame: int = M.MAV_FRAME_LOCAL_NED,
    mask: int = VEL_ONLY,
    pos: tuple[float, float, float] = (0.0, 0.0, 0.0),
    vel: tuple[float, float, float] = (0.0, 0.0, 0.0),
    acc: tuple[float, float, float] = (0.0, 0.0, 0.0),
    yaw: float = 0.0,
    yaw_rate: float = 0.0,
    sysid: int = 1,
) -> Message:
    return M.MAVLink_set_position_target_local_ned_message(
        0, sysid, 1, frame, mask, *pos, *vel, *acc, yaw, yaw_rate
    )


def stream(g: Gcs, msg: Message, seconds: float, hz: float = 10.0) -> None:
    """Send ``msg`` at ``hz`` for ``seconds`` of simulation time."""
    g.run_while(seconds, lambda t: g.send(msg), 1.0 / hz)


def lpn(g: Gcs, since: float = -1.0) -> list[Message]:
    """LOCAL_POSITION_NED received after ``since`` s (vehicle 0)."""
    return [r[2] for r in g.messages("LOCAL_POSITION_NED", 0, since)]


def last(g: Gcs, kind: str) -> Message:
    return g.messages(kind)[-1][2]


def boot_s(msg: Message) -> float:
    """The message's own timestamp, s since boot."""
    return msg.time_boot_ms / 1000.0


def wait_estimate(g: Gcs) -> None:
    g.run(max(0.0, g.sim.autopilots[0].options.estimate_delay + 0.1 - g.t))


def hover(g: Gcs, altitude: float = 5.0) -> None:
    """Take off to ``altitude`` m above home in the flavour's guided mode (GUIDED / OFFBOARD).

    PX4 is left in OFFBOARD holding a zero velocity: keep streaming setpoints.
    """
    wait_estimate(g)
    px4 = isinstance(g.sim.autopilots[0], PX4)
    if not px4:
        assert g.command(M.MAV_CMD_DO_SET_MODE, 1, ArduCopter.GUIDED).result == ACCEPTED
    assert g.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == ACCEPTED
    p7 = HOME_AMSL + altitude if px4 else altitude
    assert g.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, NAN, NAN, NAN, p7).result == ACCEPTED
    g.run_until(lambda r: r[2].get_type() == "LOCAL_POSITION_NED" and r[2].z < -altitude + 0.1, 15)
    g.run(1.0)
    if px4:
        stream(g, target(), 1.2)
        assert g.command(M.MAV_CMD_DO_SET_MODE, 1, 6).result == ACCEPTED


def arm_flagged(hb: Message) -> bool:
    return bool(hb.base_mode & ARMED_FLAG)


# ---- both flavours: boot, arming ----------------------------------------------------------------
def test_boots_landed_and_disarmed(flavour):
    g = booted(flavour)
    g.run(2.0)
    hb = g.heartbeat()
    assert not arm_flagged(hb)
    assert hb.system_status == M.MAV_STATE_STANDBY
    (state,) = [
        m
        for m in g.command_replies(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE)
        if m.get_type() == "EXTENDED_SYS_STATE"
    ]
    assert state.landed_state == M.MAV_LANDED_STATE_ON_GROUND
    assert abs(last(g, "LOCAL_POSITION_NED").z) < 0.01
    assert g.sim.autopilots[0].landed


def test_arming_refused_until_estimate_ready_then_accepted(flavour):
    g = booted(flavour, estimate_delay=6.0)
    g.run(1.0)
    for _ in range(3):  # a GCS retries; each try is refused with a reason
        ack = g.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        assert ack.result == FAILED
        g.run(1.0)
    why = {"ardupilot": "PreArm", "px4": "Arming denied"}[flavour]
    assert sum(why in text for text in g.texts()) == 3
    assert not arm_flagged(g.heartbeat())
    assert not lpn(g), "LOCAL_POSITION_NED appears only once the estimate is ready"
    g.run(6.1 - g.t)
    assert g.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == ACCEPTED
    assert arm_flagged(g.heartbeat())
    assert lpn(g)


def test_disarm_in_air_refused_unless_forced(flavour):
    g = booted(flavour)
    hover(g, 4.0)
    keep = target()
    assert g.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0).result == FAILED
    stream(g, keep, 1.0)
    assert arm_flagged(g.heartbeat())
    assert lpn(g)[-1].z < -3.5, "still flying"
    assert g.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196).result == ACCEPTED
    t0 = g.t
    g.run(0.5)
    assert not g.sim.autopilots[0].armed
    assert lpn(g)[-1].vz > 1.5, "motors off: it falls"
    assert not arm_flagged(g.heartbeat())
    assert g.t - t0 < 2.0


def test_self_disarm_about_10_s_after_arming_on_the_ground(flavour):
    g = booted(flavour)
    g.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_HEARTBEAT, 100_000)
    wait_estimate(g)
    if flavour == "ardupilot":
        g.command(M.MAV_CMD_DO_SET_MODE, 1, ArduCopter.GUIDED)
    assert g.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == ACCEPTED
    t_arm = g.t
    g.run(12.0)
    beats = [(r[0] - t_arm, arm_flagged(r[2])) for r in g.messages("HEARTBEAT", 0, t_arm)]
    disarmed_at = next(t for t, armed in beats if not armed)
    assert all(armed for t, armed in beats if t < disarmed_at)
    assert 9.5 <= disarmed_at <= 10.5
    assert not any(armed for t, armed in beats if t > disarmed_at)


# ---- ArduCopter ---------------------------------------------------------------------------------
def test_ardupilot_takeoff_param7_is_relative_altitude_and_reached():
    g = booted("ardupilot")
    wait_estimate(g)
    assert g.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 10).result == FAILED  # STABILIZE
    assert g.command(M.MAV_CMD_DO_SET_MODE, 1, ArduCopter.GUIDED).result == ACCEPTED
    assert g.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 10).result == FAILED  # disarmed
    assert g.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == ACCEPTED
    t0 = g.t
    assert g.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 10).result == ACCEPTED
    g.run(12.0)
    track = [(boot_s(m) - t0, -m.z) for m in lpn(g, t0)]
    reached = next(t for t, alt in track if alt > 9.5)
    assert 3.0 < reached < 9.0  # DESIGN: 10 m in about 7 s on SITL
    assert max(alt for _, alt in track) < 10.3
    assert all(abs(alt - 10.0) < 0.2 for t, alt in track if t > reached + 2.0)
    hb = g.heartbeat()
    assert hb.custom_mode == ArduCopter.GUIDED
    assert hb.system_status == M.MAV_STATE_ACTIVE


def test_ardupilot_velocity_setpoints_are_obeyed():
    g = booted("ardupilot")
    hover(g)
    t0 = g.t
    stream(g, target(vel=(2.0, -1.0, 0.0)), 6.0)
    late = [m for m in lpn(g, t0) if boot_s(m) > t0 + 3.0]
    assert np.allclose([late[-1].vx, late[-1].vy], [2.0, -1.0], atol=0.05)
    assert all(abs(m.vx - 2.0) < 0.1 and abs(m.vy + 1.0) < 0.1 for m in late)
    assert all(abs(m.z + 5.0) < 0.2 for m in late), "altitude holds"
    # with the yaw bits ignored the nose turns to the direction of travel
    assert last(g, "ATTITUDE").yaw == pytest.approx(math.atan2(-1.0, 2.0), abs=0.05)


def test_ardupilot_guid_timeout_holds_the_velocity_3_s_then_brakes_and_stays_guided():
    g = booted("ardupilot")
    hover(g)
    sp = target(vel=(1.5, 0.0, 0.0))
    stream(g, sp, 4.0)
    g.send(sp)
    t_last = g.t  # the last setpoint
    g.run(8.0)
    speed = [(boot_s(m) - t_last, math.hypot(m.vx, m.vy)) for m in lpn(g, t_last)]
    assert all(abs(v - 1.5) < 0.05 for t, v in speed if t < 2.9), "held for GUID_TIMEOUT"
    assert all(v > 0.3 for t, v in speed if t < 3.5), "then brakes, not stops dead"
    assert all(v < 0.1 for t, v in speed if t > 5.0), "near zero 1.5-2 s after the timeout"
    assert g.heartbeat().custom_mode == ArduCopter.GUIDED
    # and it holds there
    x = lpn(g)[-1].x
    g.run(3.0)
    assert abs(lpn(g)[-1].x - x) < 0.1


def test_ardupilot_guid_timeout_of_a_position_and_velocity_target_stops_where_it_had_got():
    """Real ArduCopter SITL (a leader when the GCS was killed, tests/test_real_stacks.py):
    the target moves on at its velocity for GUID_TIMEOUT, then the velocity is zeroed and
    the position target stays there: the vehicle stops at it (it overshot by 1.3 m and
    flew back), not a braking distance beyond."""
    g = booted("ardupilot")
    hover(g)
    x0, t0 = lpn(g)[-1].x, g.t
    mask = 0b110111000000  # position and velocity, no acceleration, no yaw

    def send(t: float) -> None:
        g.send(target(mask=mask, pos=(x0 + 1.5 * (t - t0), 0.0, -5.0), vel=(1.5, 0.0, 0.0)))

    g.run_while(4.0, send, 0.1)
    send(g.t)
    t_last, x_last = g.t, x0 + 1.5 * (g.t - t0)
    g.run(10.0)
    speed = [(boot_s(m) - t_last, math.hypot(m.vx, m.vy)) for m in lpn(g, t_last)]
    assert all(abs(v - 1.5) < 0.1 for t, v in speed if 0.5 < t < 2.9), "held for GUID_TIMEOUT"
    assert lpn(g)[-1].x == pytest.approx(x_last + 1.5 * 3.0, abs=0.3)
    assert g.heartbeat().custom_mode == ArduCopter.GUIDED


def test_ardupilot_with_the_yaw_ignored_faces_its_own_velocity_not_the_setpoints():
    """ArduCopter's look-ahead yaw: a velocity step from 2 m/s north to 2 m/s south leaves
    the nose north while the vehicle brakes, and turns it south once it flies south."""
    g = booted("ardupilot")
    hover(g)
    free = VEL_ONLY | IGN_YAW | IGN_RATE
    stream(g, target(mask=free, vel=(2.0, 0.0, 0.0)), 5.0)
    assert last(g, "ATTITUDE").yaw == pytest.approx(0.0, abs=0.05)
    stream(g, target(mask=free, vel=(-2.0, 0.0, 0.0)), 0.3)
    assert lpn(g)[-1].vx > 1.0 and abs(last(g, "ATTITUDE").yaw) < 0.1  # still braking
    stream(g, target(mask=free, vel=(-2.0, 0.0, 0.0)), 5.0)
    assert abs(last(g, "ATTITUDE").yaw) == pytest.approx(math.pi, abs=0.05)


def test_ardupilot_guid_timeout_is_the_parameter():
    g = booted("ardupilot")
    g.send(M.MAVLink_param_set_message(1, 1, b"GUID_TIMEOUT", 1.0, M.MAV_PARAM_TYPE_REAL32))
    hover(g)
    sp = target(vel=(1.0, 0.0, 0.0))
    stream(g, sp, 3.0)
    g.send(sp)
    t_last = g.t
    g.run(4.0)
    speed = [(boot_s(m) - t_last, m.vx) for m in lpn(g, t_last)]
    assert all(v > 0.95 for t, v in speed if t < 0.95)
    assert all(v < 0.1 for t, v in speed if t > 3.0)


def test_ardupilot_mode_set_in_the_first_seconds_is_overridden_and_heartbeat_shows_it():
    g = booted("ardupilot", mode_override_time=3.0, estimate_delay=5.0)
    g.run(0.5)
    assert g.command(M.MAV_CMD_DO_SET_MODE, 1, ArduCopter.GUIDED).result == ACCEPTED
    hb = g.heartbeat()
    assert (hb.custom_mode, hb.base_mode) == (ArduCopter.GUIDED, 89)
    g.run(3.0 - g.t)
    hb = g.heartbeat()
    assert (hb.custom_mode, hb.base_mode) == (ArduCopter.STABILIZE, 81)
    # a GCS that confirms from HEARTBEAT and retries gets its mode
    assert g.command(M.MAV_CMD_DO_SET_MODE, 1, ArduCopter.GUIDED).result == ACCEPTED
    g.run(5.0)
    beats = g.messages("HEARTBEAT", 0, g.t - 4.5)
    assert beats and all(r[2].custom_mode == ArduCopter.GUIDED for r in beats)


def test_ardupilot_do_set_mode_is_acknowledged_set_mode_is_not():
    g = booted("ardupilot")
    wait_estimate(g)
    ack = g.command(M.MAV_CMD_DO_SET_MODE, 1, ArduCopter.LOITER)
    assert ack.result == ACCEPTED
    assert g.heartbeat().custom_mode == ArduCopter.LOITER
    t0 = g.t
    replies = g.send(M.MAVLink_set_mode_message(1, 1, ArduCopter.GUIDED))
    assert not [m for m in replies if m.get_type() == "COMMAND_ACK"]
    g.run(2.0)
    assert not g.messages("COMMAND_ACK", since=t0 - 0.001)
    assert g.heartbeat().custom_mode == ArduCopter.GUIDED
    assert g.command(M.MAV_CMD_DO_SET_MODE, 1, 99).result == FAILED  # no such mode


@pytest.mark.parametrize("how", ["DO_SET_MODE", "NAV_LAND"])
def test_ardupilot_land_lands_and_disarms(how):
    g = booted("ardupilot")
    hover(g, 5.0)
    t0 = g.t
    if how == "DO_SET_MODE":
        assert g.command(M.MAV_CMD_DO_SET_MODE, 1, ArduCopter.LAND).result == ACCEPTED
    else:
        assert g.command(M.MAV_CMD_NAV_LAND, 0, 0, 0, NAN, NAN, NAN, 0).result == ACCEPTED
    assert g.heartbeat().custom_mode == ArduCopter.LAND
    g.run(16.0)
    track = lpn(g, t0)
    descent = [m.vz for m in track if -4.0 < m.z < -1.0]
    assert descent and all(abs(vz - 0.5) < 0.05 for vz in descent), "LAND_SPEED 50 cm/s"
    assert abs(track[-1].z) < 0.05
    assert not arm_flagged(g.heartbeat())
    assert any("disarm" in text.lower() for text in g.texts(t0))


# ---- PX4 ----------------------------------------------------------------------------------------
def test_px4_custom_mode_encoding_main_mode_byte_2_sub_mode_byte_3():
    assert px4_mode(6) == PX4.OFFBOARD == 0x00060000
    assert px4_mode(4, 3) == PX4.AUTO_LOITER == 0x03040000
    assert px4_mode(4, 2) == PX4.AUTO_TAKEOFF == 0x02040000
    assert PX4.POSCTL == 0x00030000 and PX4.AUTO_LAND == 0x06040000
    g = booted("px4")
    wait_estimate(g)
    assert g.heartbeat().custom_mode == PX4.AUTO_LOITER  # real PX4 SIH boots in Hold
    assert g.command(M.MAV_CMD_DO_SET_MODE, 1, 4, 3).result == ACCEPTED  # HOLD
    assert g.heartbeat().custom_mode == 0x03040000
    assert g.command(M.MAV_CMD_DO_SET_MODE, 1, 3).result == ACCEPTED  # POSCTL
    assert g.heartbeat().custom_mode == 0x00030000
    assert g.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == ACCEPTED
    assert g.command(M.MAV_CMD_NAV_TAKEOFF, NAN, 0, 0, NAN, NAN, NAN, NAN).result == ACCEPTED
    assert g.heartbeat().custom_mode == 0x02040000  # AUTO.TAKEOFF while climbing
    g.run(10.0)
    assert g.heartbeat().custom_mode == 0x03040000  # then AUTO.LOITER


@pytest.mark.parametrize("age", [None, 1.1, 3.0], ids=["no-setpoint", "1.1s-old", "3s-old"])
def test_px4_offboard_refused_without_a_setpoint_younger_than_com_of_loss_t(age):
    """Real PX4 SIH: DO_SET_MODE OFFBOARD is answered ACCEPTED, then TEMPORARILY_REJECTED
    when no setpoint younger than COM_OF_LOSS_T (1 s) has arrived."""
    g = booted("px4")
    wait_estimate(g)
    g.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    if age is not None:
        g.send(target())
        g.run(age)
    replies = g.command_replies(M.MAV_CMD_DO_SET_MODE, 1, 6)
    acks = [m.result for m in replies if m.get_type() == "COMMAND_ACK"]
    assert acks == [ACCEPTED, M.MAV_RESULT_TEMPORARILY_REJECTED]
    assert g.heartbeat().custom_mode == PX4.AUTO_LOITER
    assert any("Offboard" in text for text in g.texts())


def test_px4_offboard_accepted_after_one_recent_setpoint():
    g = booted("px4")
    wait_estimate(g)
    g.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    g.send(target())
    g.run(0.5)
    replies = g.command_replies(M.MAV_CMD_DO_SET_MODE, 1, 6)
    assert [m.result for m in replies if m.get_type() == "COMMAND_ACK"] == [ACCEPTED, ACCEPTED]
    assert g.sim.autopilots[0].mode == PX4.OFFBOARD
    g.send(target())
    hb = g.heartbeat()
    assert hb.custom_mode == 0x00060000


def _lose_setpoints(g: Gcs) -> float:
    """Fly 1 m/s north in OFFBOARD, then stop sending; returns when the last one went."""
    sp = target(vel=(1.0, 0.0, 0.0))
    stream(g, sp, 3.0)
    g.send(sp)
    t_last = g.t
    g.run(0.9)
    assert g.sim.autopilots[0].mode == PX4.OFFBOARD, "COM_OF_LOSS_T is 1.0 s"
    g.run(0.2)
    assert g.sim.autopilots[0].mode != PX4.OFFBOARD
    assert any("Failsafe" in text for text in g.texts(t_last))
    return t_last


def test_px4_setpoint_loss_without_rc_returns_home_by_default():
    """COM_OBL_RC_ACT 0 (position mode) needs sticks: with none PX4 falls back to Return,
    flies home at about 3 m/s and lands there."""
    g = booted("px4")
    hover(g, 4.0)
    stream(g, target(vel=(3.0, 0.0, 0.0)), 4.0)  # away from home first
    t_last = _lose_setpoints(g)
    ap = g.sim.autopilots[0]
    assert ap.mode == PX4.AUTO_RTL
    g.run(8.0)
    speeds = [math.hypot(m.vx, m.vy) for m in lpn(g, t_last + 2.0)]
    assert 2.5 < max(speeds) < 3.3
    g.run(20.0)
    assert ap.mode in (PX4.AUTO_LAND,) or not ap.armed
    assert np.hypot(*(ap.v.pos[0, :2] - ap.home[:2])) < 0.6


@pytest.mark.parametrize(("action", "mode"), [(5, PX4.AUTO_LOITER), (4, PX4.AUTO_LAND)])
def test_px4_setpoint_loss_takes_the_offboard_loss_action_set(action, mode):
    g = booted("px4")
    g.send(M.MAVLink_param_set_message(1, 1, b"COM_OBL_RC_ACT", action_float(action), 6))
    hover(g, 4.0)
    t_last = _lose_setpoints(g)
    assert g.sim.autopilots[0].mode == mode
    g.run(8.0)
    hb = g.heartbeat()
    assert hb.custom_mode == mode
    if mode == PX4.AUTO_LOITER:
        assert arm_flagged(hb)
        track = lpn(g, t_last + 6.0)
        assert all(math.hypot(m.vx, m.vy) < 0.1 for m in track), "holding (SIH creeps)"
        assert max(m.x for m in track) - min(m.x for m in track) < 0.15
        assert all(abs(m.z + 4.0) < 0.2 for m in track)
        # it does not go back to OFFBOARD by itself when setpoints return
        stream(g, target(vel=(1.0, 0.0, 0.0)), 2.0)
        assert g.sim.autopilots[0].mode != PX4.OFFBOARD


def action_float(value: int) -> float:
    """An INT32 parameter value as PX4 carries it in PARAM_SET's float (its bytes)."""
    return struct.unpack("<f", struct.pack("<i", value))[0]


@pytest.mark.parametrize(("param7", "altitude"), [(HOME_AMSL + 4.0, 4.0), (NAN, 2.5)])
def test_px4_takeoff_param7_is_amsl_and_nan_means_mis_takeoff_alt(param7, altitude):
    g = booted("px4")
    wait_estimate(g)
    g.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    ack = g.command(M.MAV_CMD_NAV_TAKEOFF, NAN, 0, 0, NAN, NAN, NAN, param7)
    assert ack.result == ACCEPTED
    g.run(10.0)
    assert lpn(g)[-1].z == pytest.approx(-altitude, abs=0.1)
    gpi = g.command_replies(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT)
    (pos,) = [m for m in gpi if m.get_type() == "GLOBAL_POSITION_INT"]
    assert pos.alt / 1000.0 == pytest.approx(HOME_AMSL + altitude, abs=0.1)
    assert pos.relative_alt / 1000.0 == pytest.approx(altitude, abs=0.1)


def test_px4_offboard_setpoints_take_off_from_the_ground():
    g = booted("px4")
    wait_estimate(g)
    assert g.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == ACCEPTED
    climb = target(mask=POS_ONLY, pos=(0.0, 0.0, -3.0))
    stream(g, climb, 1.2)
    assert g.command(M.MAV_CMD_DO_SET_MODE, 1, 6).result == ACCEPTED
    stream(g, climb, 8.0)
    assert lpn(g)[-1].z == pytest.approx(-3.0, abs=0.1)
    assert g.heartbeat().system_status == M.MAV_STATE_ACTIVE


# ---- both: setpoints ----------------------------------------------------------------------------
def assert_flies_velocity(g: Gcs, m: Message, expected: tuple[float, float, float]) -> None:
    """ArduCopter reaches a velocity setpoint within seconds; PX4 SIH's velocity loop fights
    its airframe's drag with a slow integrator and is at 75-90 % of a horizontal setpoint a
    few seconds in (real SIH: 1.48 m/s of 2 after 2 s, 1.66 after 4 s), vertical on target."""
    if isinstance(g.sim.autopilots[0], PX4):
        for got, want in ((m.vx, expected[0]), (m.vy, expected[1])):
            assert abs(got - 0.82 * want) <= 0.08 * abs(want) + 0.05, (got, want)
        assert m.vz == pytest.approx(expected[2], abs=0.05)
    else:
        assert (m.vx, m.vy, m.vz) == pytest.approx(expected, abs=0.05)


def test_velocity_only_setpoint(flavour):
    g = booted(flavour)
    hover(g)
    t0 = g.t
    stream(g, target(vel=(1.0, 1.0, -0.5)), 4.0)
    m = lpn(g)[-1]
    assert_flies_velocity(g, m, (1.0, 1.0, -0.5))
    assert boot_s(m) - t0 > 3.5


def test_position_only_setpoint_flies_there_and_holds(flavour):
    g = booted(flavour)
    hover(g)
    stream(g, target(mask=POS_ONLY, pos=(6.0, -3.0, -7.0)), 12.0)
    m = lpn(g)[-1]
    assert (m.x, m.y, m.z) == pytest.approx((6.0, -3.0, -7.0), abs=0.1)
    assert math.hypot(m.vx, m.vy) < 0.1


def test_position_and_velocity_setpoint_tracks_a_moving_target(flavour):
    g = booted(flavour)
    hover(g)
    t0 = g.t
    x0 = lpn(g)[-1].x

    def moving(t: float) -> None:
        x = x0 + 1.0 * (t - t0)
        g.send(target(mask=POS_VEL, pos=(x, 0.0, -5.0), vel=(1.0, 0.0, 0.0)))

    g.run_while(8.0, moving, 0.1)
    m = lpn(g)[-1]
    assert m.vx == pytest.approx(1.0, abs=0.05)
    assert m.x == pytest.approx(x0 + (boot_s(m) - t0), abs=0.3)


def test_yaw_setpoint_turns_the_nose(flavour):
    g = booted(flavour)
    hover(g)
    stream(g, target(mask=VEL_ONLY & ~IGN_YAW, yaw=math.radians(120)), 5.0)
    assert last(g, "ATTITUDE").yaw == pytest.approx(math.radians(120), abs=0.03)


def test_yaw_rate_setpoint_turns_at_that_rate(flavour):
    g = booted(flavour)
    hover(g)
    stream(g, target(mask=VEL_ONLY & ~IGN_RATE, yaw_rate=0.3), 2.0)
    t0 = g.t
    stream(g, target(mask=VEL_ONLY & ~IGN_RATE, yaw_rate=0.3), 3.0)
    att = [r[2] for r in g.messages("ATTITUDE", 0, t0)]
    turned = np.unwrap([a.yaw for a in att])
    rate = (turned[-1] - turned[0]) / (boot_s(att[-1]) - boot_s(att[0]))
    assert rate == pytest.approx(0.3, abs=0.02)


def yawed(flavour: str, yaw: float) -> Gcs:
    """A vehicle booted with its nose at ``yaw`` rad, at its start (0, 0, 0)."""
    spec = VehicleSpec(1, (0.0, 0.0, 0.0), flavour, yaw=yaw)
    g = Gcs(Simulator([spec], DEFAULT_REFERENCE, options=Options(**FAST)))
    for msg_id in (M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, M.MAVLINK_MSG_ID_ATTITUDE):
        g.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 40_000)
    return g


@pytest.mark.parametrize(
    ("frame", "mask", "pos", "vel", "expect_pos", "expect_vel"),
    [
        # LOCAL_NED: position from the vehicle's origin
        (M.MAV_FRAME_LOCAL_NED, POS_ONLY, (3.0, 4.0, -6.0), None, (3.0, 4.0, -6.0), None),
        # LOCAL_OFFSET_NED: position offset from where it is (hovering at 0, 0, -5)
        (M.MAV_FRAME_LOCAL_OFFSET_NED, POS_ONLY, (2.0, 0.0, -1.0), None, (2.0, 0.0, -6.0), None),
        # BODY_OFFSET_NED: the offset is rotated by the heading (nose east)
        (M.MAV_FRAME_BODY_OFFSET_NED, POS_ONLY, (2.0, 0.0, 0.0), None, (0.0, 2.0, -5.0), None),
        # BODY_NED velocity (MAVProxy's `velocity`): forward is east here
        (M.MAV_FRAME_BODY_NED, VEL_ONLY | IGN_YAW, None, (1.0, 0.0, 0.0), None, (0.0, 1.0, 0.0)),
        (M.MAV_FRAME_LOCAL_NED, VEL_ONLY, None, (1.0, 0.0, 0.0), None, (1.0, 0.0, 0.0)),
    ],
    ids=["LOCAL_NED", "LOCAL_OFFSET_NED", "BODY_OFFSET_NED", "BODY_NED-vel", "LOCAL_NED-vel"],
)
def test_setpoint_frames(flavour, frame, mask, pos, vel, expect_pos, expect_vel):
    g = yawed(flavour, math.pi / 2)
    hover(g)
    sp = target(frame, mask, pos or (0.0, 0.0, 0.0), vel or (0.0, 0.0, 0.0))
    g.send(sp)
    # the echo reports the target converted to the local NED frame, with the mask as sent
    replies = g.command_replies(M.MAV_CMD_REQUEST_MESSAGE, 85)
    (echo,) = [m for m in replies if m.get_type() == "POSITION_TARGET_LOCAL_NED"]
    assert (echo.coordinate_frame, echo.type_mask) == (M.MAV_FRAME_LOCAL_NED, mask)
    if expect_pos is not None:
        assert (echo.x, echo.y, echo.z) == pytest.approx(expect_pos, abs=0.15)
        # an offset is taken from where the vehicle was when it arrived: hold that target
        hold = target(M.MAV_FRAME_LOCAL_NED, POS_ONLY, (echo.x, echo.y, echo.z))
        stream(g, hold, 10.0)
        m = lpn(g)[-1]
        assert (m.x, m.y, m.z) == pytest.approx(expect_pos, abs=0.1)
    else:
        assert (echo.vx, echo.vy, echo.vz) == pytest.approx(expect_vel, abs=1e-6)
        stream(g, sp, 4.0)
        assert_flies_velocity(g, lpn(g)[-1], expect_vel)


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("vx", NAN),
        ("vy", math.inf),
        ("vz", -math.inf),
        ("vx", 1000.0),  # a PX4 vehicle was lost to vx = -1000
        ("x", 1e6),
        ("yaw_rate", 50.0),
        ("yaw", NAN),
        ("coordinate_frame", M.MAV_FRAME_GLOBAL_INT),
    ],
)
def test_non_finite_or_absurd_setpoints_are_refused_counted_and_never_flown(flavour, field, value):
    g = booted(flavour)
    hover(g)
    good = target(vel=(1.0, 0.0, 0.0))
    mask = {"x": POS_VEL, "yaw": VEL_ONLY & ~IGN_YAW, "yaw_rate": VEL_ONLY & ~IGN_RATE}
    bad = target(mask=mask.get(field, VEL_ONLY), vel=(1.0, 0.0, 0.0))
    setattr(bad, field, value)
    ap, ep = g.sim.autopilots[0], g.sim.endpoints[0]
    before, rejected = ap.setpoints_rejected, ep.counters.rejected
    t0 = g.t

    def both(t: float) -> None:
        g.send(good)
        g.send(bad)

    g.run_while(4.0, both, 0.1)
    assert ap.setpoints_rejected - before == 40
    assert ep.counters.rejected - rejected == 40
    track = lpn(g, t0)
    assert max(abs(m.vx) for m in track) < 1.1 and max(abs(m.vy) for m in track) < 0.05
    assert all(math.isfinite(m.x) for m in track)
    assert ap.setpoint.vel.tolist() == [1.0, 0.0, 0.0]


def test_nan_in_ignored_fields_is_fine(flavour):
    g = booted(flavour)
    hover(g)
    sp = target(vel=(0.0, 1.0, 0.0), pos=(NAN, NAN, NAN), acc=(NAN, NAN, NAN), yaw=NAN)
    rejected = g.sim.autopilots[0].setpoints_rejected
    stream(g, sp, 4.0)
    assert g.sim.autopilots[0].setpoints_rejected == rejected
    assert_flies_velocity(g, lpn(g)[-1], (0.0, 1.0, 0.0))


# ---- both: origin, duplicate commands -----------------------------------------------------------
def origin_message(g: Gcs) -> Message:
    (origin,) = [
        m
        for m in g.command_replies(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN)
        if m.get_type() == "GPS_GLOBAL_ORIGIN"
    ]
    return origin


def test_set_gps_global_origin_honoured_before_the_estimate_and_ignored_after(flavour):
    g = booted(flavour, estimate_delay=3.0)
    g.run(1.0)
    shared = Geodetic(*geo.geodetic_of(DEFAULT_REFERENCE, np.array([-10.0, 5.0, 0.0])))
    g.send(M.MAVLink_set_gps_global_origin_message(1, *shared.to_mavlink(), 0))
    g.run(2.5)
    # announced unsolicited when the estimate is ready, and on request
    (announced,) = [r[2] for r in g.messages("GPS_GLOBAL_ORIGIN")]
    assert (announced.latitude, announced.longitude) == shared.to_mavlink()[:2]
    assert origin_message(g).latitude == announced.latitude
    m = lpn(g)[-1]
    assert (m.x, m.y, m.z) == pytest.approx((10.0, -5.0, 0.0), abs=0.02)
    # once the estimate is ready the origin is locked
    other = Geodetic(*geo.geodetic_of(DEFAULT_REFERENCE, np.array([50.0, 50.0, 0.0])))
    g.send(M.MAVLink_set_gps_global_origin_message(1, *other.to_mavlink(), 0))
    g.run(1.0)
    assert origin_message(g).latitude == announced.latitude
    m = lpn(g)[-1]
    assert (m.x, m.y) == pytest.approx((10.0, -5.0), abs=0.02)


def test_same_command_resent_with_confirmation_is_acked_each_time_and_acted_on_once(flavour):
    g = booted(flavour)
    wait_estimate(g)
    if flavour == "ardupilot":
        g.command(M.MAV_CMD_DO_SET_MODE, 1, ArduCopter.GUIDED)
    g.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    p7 = 5.0 if flavour == "ardupilot" else HOME_AMSL + 5.0
    acks = []
    for confirmation in range(4):  # MAVSDK: 4 tries 0.5 s apart
        acks.append(
            g.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, NAN, NAN, NAN, p7, confirmation=confirmation)
        )
        g.run(0.5)
    assert [a.result for a in acks] == [ACCEPTED] * 4
    g.run(4.0)  # past the spool-up: climbing
    # acting again would have failed: it is no longer on the ground
    assert g.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, NAN, NAN, NAN, p7).result == FAILED
    # a requested message is sent once however often the request is resent
    version = M.MAVLINK_MSG_ID_AUTOPILOT_VERSION
    answers = []
    for confirmation in range(4):
        answers += g.command_replies(M.MAV_CMD_REQUEST_MESSAGE, version, confirmation=confirmation)
        g.run(0.5)
    kinds = [m.get_type() for m in answers]
    assert kinds.count("COMMAND_ACK") == 4 and kinds.count("AUTOPILOT_VERSION") == 1
    # a new request (confirmation 0) is a new command
    again = g.command_replies(M.MAV_CMD_REQUEST_MESSAGE, version)
    assert [m.get_type() for m in again].count("AUTOPILOT_VERSION") == 1
