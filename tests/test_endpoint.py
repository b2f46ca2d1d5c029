"""The vehicle's MAVLink face (vehicle_sim/endpoint.py), message by message, in process.

Frames go in and come out as bytes (the conftest ``Gcs`` encodes and decodes
them with pymavlink); rates are measured with the messages' own
``time_boot_ms`` on the simulation clock. The second half feeds the endpoint
hostile datagrams (hypothesis) and checks that each is survived, counted, and
that the vehicle still answers afterwards.
"""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from conftest import GCS_COMPID, GCS_SYSID, NAN, Gcs, make_sim
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v10 import ardupilotmega as mavlink1
from pymavlink.generator import mavcrc

from mission import geo
from mission.geo import Geodetic
from mission.model import DEFAULT_REFERENCE
from mission.wire import MAX_DATAGRAM_BYTES, Counters, Message, mavlink
from vehicle_sim.autopilot import PX4, ArduCopter

M = mavlink
ACCEPTED = M.MAV_RESULT_ACCEPTED
FAILED = M.MAV_RESULT_FAILED
UNSUPPORTED = M.MAV_RESULT_UNSUPPORTED
FAST = {"estimate_delay": 1.0, "mode_override_time": 0.5}
VEL_ONLY = 0b110111000111

# ---- byte-level fixtures: frames as they are on the wire ----------------------------------------
#: COMMAND_LONG from 255/190 to 1/1: MAV_CMD_REQUEST_MESSAGE (512) param1 = 148
#: (AUTOPILOT_VERSION), MAVLink 2 (payload 32 bytes after trailing-zero truncation).
REQUEST_VERSION_V2 = bytes.fromhex(
    "fd20000000ffbe4c00000000144300000000000000000000000000000000000000000000000000020101632f"
)
#: The same command as a MAVLink 1 frame (full 33-byte payload).
REQUEST_VERSION_V1 = bytes.fromhex(
    "fe2100ffbe4c0000144300000000000000000000000000000000000000000000000000020101003226"
)
#: HEARTBEAT of a GCS (type 6, autopilot 8 INVALID) from 255/190.
GCS_HEARTBEAT = bytes.fromhex("fd09000000ffbe0000000000000006080000035c2b")


def booted(flavour: str = "ardupilot", n: int = 1, **options: float) -> Gcs:
    return Gcs(make_sim(flavour, n, **{**FAST, **options}))


def ready(flavour: str = "ardupilot", n: int = 1, **options: float) -> Gcs:
    """Booted and past the position estimate."""
    g = booted(flavour, n, **options)
    g.run(1.2)
    return g


def of_type(msgs: list[Message], kind: str) -> list[Message]:
    return [m for m in msgs if m.get_type() == kind]


def one(msgs: list[Message], kind: str) -> Message:
    (m,) = of_type(msgs, kind)
    return m


def stamps(g: Gcs, kind: str, since: float, index: int = 0) -> np.ndarray:
    """time_boot_ms of a streamed message after ``since``, s."""
    return np.array([r[2].time_boot_ms / 1000.0 for r in g.messages(kind, index, since)])


def rate(t: np.ndarray) -> float:
    """Mean rate of a run of timestamps, Hz."""
    return (len(t) - 1) / (t[-1] - t[0])


def fly(g: Gcs, altitude: float = 4.0) -> None:
    """ArduCopter: GUIDED, arm, take off, hover."""
    assert g.command(M.MAV_CMD_DO_SET_MODE, 1, ArduCopter.GUIDED).result == ACCEPTED
    assert g.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == ACCEPTED
    assert g.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, altitude).result == ACCEPTED
    g.run(9.0)  # SITL: spool-up 2.8 s, then the climb


# ---- byte level ---------------------------------------------------------------------------------
def test_literal_request_message_frame_is_answered_from_sysid_component_1():
    g = ready()
    replies, valid = g.sim.deliver(0, REQUEST_VERSION_V2)
    assert valid
    assert [f[0] for f in replies] == [0xFD, 0xFD], "MAVLink 2 out"
    frames = {f[7] | f[8] << 8 | f[9] << 16: f for f in replies}
    assert set(frames) == {M.MAVLINK_MSG_ID_AUTOPILOT_VERSION, M.MAVLINK_MSG_ID_COMMAND_ACK}
    for f in replies:
        assert (f[5], f[6]) == (1, 1)  # sysid, compid in the header
    ack_frame = frames[M.MAVLINK_MSG_ID_COMMAND_ACK]
    command, result = struct.unpack_from("<HB", ack_frame, 10)
    assert (command, result) == (M.MAV_CMD_REQUEST_MESSAGE, ACCEPTED)


def test_literal_mavlink1_frame_is_decoded_counted_and_answered():
    g = ready()
    ep = g.sim.endpoints[0]
    replies = g.send_raw(REQUEST_VERSION_V1)
    assert ep.counters.mavlink1 == 1
    assert one(replies, "COMMAND_ACK").result == ACCEPTED
    assert one(replies, "AUTOPILOT_VERSION")


def test_a_gcs_heartbeat_is_taken_quietly():
    g = ready()
    ep = g.sim.endpoints[0]
    assert g.send_raw(GCS_HEARTBEAT) == []
    assert ep.counters.packets == 1 and ep.counters.dropped == 0


def test_garbage_around_a_frame_does_not_hide_it():
    g = ready()
    ep = g.sim.endpoints[0]
    datagram = b"\x00\xfd\x07junk" + REQUEST_VERSION_V2 + b"\xfe\x01trailing" + REQUEST_VERSION_V1
    replies = g.send_raw(datagram)
    assert len(of_type(replies, "COMMAND_ACK")) == 2
    assert ep.counters.garbage_bytes > 0


# ---- HEARTBEAT ----------------------------------------------------------------------------------
def test_ardupilot_heartbeat_fields():
    g = ready("ardupilot")
    (_, _, hb), *_ = g.messages("HEARTBEAT")
    assert (hb.get_srcSystem(), hb.get_srcComponent()) == (1, 1)
    assert (hb.type, hb.autopilot, hb.mavlink_version) == (2, 3, 3)
    assert (hb.base_mode, hb.custom_mode, hb.system_status) == (81, 0, 3)
    g.command(M.MAV_CMD_DO_SET_MODE, 1, ArduCopter.GUIDED)
    hb = g.heartbeat()
    assert (hb.base_mode, hb.custom_mode, hb.system_status) == (89, 4, 3)
    g.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    hb = g.heartbeat()
    assert (hb.base_mode, hb.system_status) == (89 + 128, 3), "armed, on the ground"
    g.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 3)
    g.run(5.0)
    hb = g.heartbeat()
    assert (hb.base_mode, hb.system_status) == (217, 4), "flying"


def test_px4_heartbeat_fields():
    g = ready("px4")
    hb = g.heartbeat()
    assert (hb.get_srcSystem(), hb.get_srcComponent()) == (1, 1)
    assert (hb.type, hb.autopilot) == (M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4)
    assert hb.custom_mode == PX4.AUTO_LOITER and hb.system_status == M.MAV_STATE_STANDBY
    assert hb.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    g.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert g.heartbeat().base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED


# ---- streams ------------------------------------------------------------------------------------
def test_ardupilot_sends_only_heartbeat_until_asked():
    g = booted("ardupilot")
    g.run(8.0)
    kinds = {r[2].get_type() for r in g.log}
    # the unsolicited ones are events: the origin once set, and status texts
    assert kinds <= {"HEARTBEAT", "STATUSTEXT", "GPS_GLOBAL_ORIGIN"}
    assert len(g.messages("GPS_GLOBAL_ORIGIN")) == 1
    beats = [r[0] for r in g.messages("HEARTBEAT")]
    assert len(beats) == 9  # t = 0.01, 1, 2, ..., 8
    assert np.allclose(np.diff(beats[1:]), 1.0)


def test_ardupilot_request_data_stream_position_gives_both_positions_at_10_hz():
    g = ready("ardupilot")
    g.send(M.MAVLink_request_data_stream_message(1, 1, M.MAV_DATA_STREAM_POSITION, 10, 1))
    t0 = g.t
    g.run(5.0)
    for kind in ("GLOBAL_POSITION_INT", "LOCAL_POSITION_NED"):
        t = stamps(g, kind, t0)
        assert len(t) == 51  # t0 + 0.01, then every 0.1 s to t0 + 5
        assert np.allclose(np.diff(t[1:]), 0.1)
    assert not g.messages("ATTITUDE") and not g.messages("POSITION_TARGET_LOCAL_NED")
    g.send(M.MAVLink_request_data_stream_message(1, 1, M.MAV_DATA_STREAM_POSITION, 10, 0))
    t1 = g.t
    g.run(2.0)
    assert not g.messages("LOCAL_POSITION_NED", since=t1)


@pytest.mark.parametrize(
    ("group", "kinds"),
    [
        (M.MAV_DATA_STREAM_EXTENDED_STATUS, {"SYS_STATUS", "GPS_RAW_INT", "EXTENDED_SYS_STATE"}),
        (M.MAV_DATA_STREAM_EXTRA1, {"ATTITUDE"}),
        (M.MAV_DATA_STREAM_EXTRA2, {"VFR_HUD"}),
    ],
)
def test_ardupilot_stream_groups(group, kinds):
    g = ready("ardupilot")
    g.send(M.MAVLink_request_data_stream_message(1, 1, group, 4, 1))
    t0 = g.t
    g.run(3.0)
    got = {r[2].get_type() for r in g.log if r[0] > t0} - {"HEARTBEAT", "STATUSTEXT"}
    assert got == kinds


def test_position_target_is_in_no_stream_group_only_by_interval():
    g = ready("ardupilot")
    g.send(M.MAVLink_request_data_stream_message(1, 1, M.MAV_DATA_STREAM_ALL, 10, 1))
    fly(g)
    sp = M.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, M.MAV_FRAME_LOCAL_NED, VEL_ONLY, 0, 0, 0, 0.5, 0, 0, 0, 0, 0, 0, 0
    )
    g.send(sp)
    g.run(1.0)
    assert not g.messages("POSITION_TARGET_LOCAL_NED")
    ack = g.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, 85, 200_000)
    assert ack.result == ACCEPTED
    t0 = g.t
    g.run_while(3.0, lambda t: g.send(sp), 0.1)
    t = stamps(g, "POSITION_TARGET_LOCAL_NED", t0)
    assert len(t) == 16 and np.allclose(np.diff(t[1:]), 0.2)
    echo = g.messages("POSITION_TARGET_LOCAL_NED")[-1][2]
    assert (echo.type_mask, echo.vx, echo.coordinate_frame) == (VEL_ONLY, 0.5, 1)


@pytest.mark.parametrize(
    ("kind", "msg_id", "interval_us", "hz"),
    [
        ("ATTITUDE", 30, 20_000, 50.0),
        ("LOCAL_POSITION_NED", 32, 250_000, 4.0),
        ("GLOBAL_POSITION_INT", 33, 33_333, 30.0),
        ("SYS_STATUS", 1, 500_000, 2.0),
        ("HEARTBEAT", 0, 200_000, 5.0),
    ],
)
def test_set_message_interval_gives_exact_rates(flavour, kind, msg_id, interval_us, hz):
    g = ready(flavour)
    assert g.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, interval_us).result == ACCEPTED
    t0 = g.t
    g.run(4.0)
    if kind in ("SYS_STATUS", "HEARTBEAT"):  # no time_boot_ms: the simulation time they came at
        t = np.array([r[0] for r in g.messages(kind, 0, t0)])
    else:
        t = stamps(g, kind, t0)
    assert rate(t) == pytest.approx(hz, rel=0.01)
    assert len(t) == pytest.approx(4.0 * hz, abs=1)
    assert g.sim.endpoints[0].stream_rate(msg_id) == pytest.approx(hz, rel=1e-4)


def test_set_message_interval_minus_one_stops_and_zero_restores_the_default():
    g = ready("px4")
    assert g.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, 30, -1).result == ACCEPTED
    t0 = g.t
    g.run(1.0)
    assert not g.messages("ATTITUDE", since=t0)
    assert g.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, 30, 0).result == ACCEPTED
    t1 = g.t
    g.run(2.0)
    assert rate(stamps(g, "ATTITUDE", t1)) == pytest.approx(25.0, rel=0.01)
    unknown = g.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, 9999, 100_000)
    assert unknown.result != ACCEPTED


def test_px4_streams_by_default_at_25_hz_and_ignores_request_data_stream():
    g = booted("px4")
    g.send(M.MAVLink_request_data_stream_message(1, 1, M.MAV_DATA_STREAM_ALL, 2, 1))
    g.run(1.5)
    t0 = g.t
    g.run(4.0)
    for kind in ("ATTITUDE", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT"):
        t = stamps(g, kind, t0)
        assert len(t) == 100 and np.allclose(np.diff(t), 0.04), kind
    assert len(g.messages("HEARTBEAT", since=t0)) == 4
    assert len(g.messages("SYS_STATUS", since=t0)) == 4
    assert g.messages("EXTENDED_SYS_STATE", since=t0) and g.messages("HOME_POSITION", since=t0)


# ---- requests -----------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("msg_id", "kind"),
    [(49, "GPS_GLOBAL_ORIGIN"), (242, "HOME_POSITION"), (148, "AUTOPILOT_VERSION")],
)
def test_request_message(flavour, msg_id, kind):
    g = ready(flavour)
    replies = g.command_replies(M.MAV_CMD_REQUEST_MESSAGE, msg_id)
    assert one(replies, "COMMAND_ACK").result == ACCEPTED
    msg = one(replies, kind)
    assert (msg.get_srcSystem(), msg.get_srcComponent()) == (1, 1)
    if kind != "AUTOPILOT_VERSION":
        here = Geodetic(*geo.geodetic_of(DEFAULT_REFERENCE, np.zeros(3))).to_mavlink()
        assert (msg.latitude, msg.longitude, msg.altitude) == here


def test_home_position_before_the_estimate_fails_and_is_answered_after(flavour):
    g = booted(flavour, estimate_delay=3.0)
    g.run(0.5)
    # MAVProxy asks with MAV_CMD_GET_HOME_POSITION every 2 s until answered
    replies = g.command_replies(M.MAV_CMD_GET_HOME_POSITION)
    assert one(replies, "COMMAND_ACK").result == FAILED
    assert not of_type(replies, "HOME_POSITION")
    g.run(3.0)
    replies = g.command_replies(M.MAV_CMD_GET_HOME_POSITION)
    assert one(replies, "COMMAND_ACK").result == ACCEPTED
    home = one(replies, "HOME_POSITION")
    assert (home.x, home.y, home.z) == (0.0, 0.0, 0.0)


def test_autopilot_version_capabilities(flavour):
    g = ready(flavour)
    for request in (
        (M.MAV_CMD_REQUEST_MESSAGE, 148),
        (M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1),
    ):
        replies = g.command_replies(*request)
        assert one(replies, "COMMAND_ACK").result == ACCEPTED
        caps = one(replies, "AUTOPILOT_VERSION").capabilities
        for bit in (
            M.MAV_PROTOCOL_CAPABILITY_MAVLINK2,
            M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED,
            M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT,
        ):
            assert caps & bit
        bytewise = bool(caps & M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE)
        assert bytewise == (flavour == "px4")
        assert bool(caps & M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT) == (flavour == "ardupilot")


def test_timesync_is_answered():
    g = ready()
    replies = g.send(M.MAVLink_timesync_message(0, 123_456_789))
    sync = one(replies, "TIMESYNC")
    assert sync.ts1 == 123_456_789
    assert sync.tc1 == pytest.approx(g.t * 1e9, abs=1e7)
    assert g.send(M.MAVLink_timesync_message(5, 6)) == [], "an answer is not answered"


def test_unknown_command_is_unsupported(flavour):
    g = ready(flavour)
    assert g.command(M.MAV_CMD_USER_1).result == UNSUPPORTED
    replies = g.send(
        M.MAVLink_command_int_message(1, 1, 0, M.MAV_CMD_USER_2, 0, 0, 0, 0, 0, 0, 0, 0, 0)
    )
    assert one(replies, "COMMAND_ACK").result == UNSUPPORTED


def test_commands_to_component_0_and_broadcast_are_answered(flavour):
    g = ready(flavour)
    for system, component in ((1, 0), (0, 0), (0, 1)):
        msg = M.MAVLink_command_long_message(
            system, component, M.MAV_CMD_REQUEST_MESSAGE, 0, 148, *[NAN] * 6
        )
        assert one(g.send(msg), "COMMAND_ACK").result == ACCEPTED


def test_command_ack_is_addressed_to_the_sender():
    g = ready()
    ack = g.command(M.MAV_CMD_REQUEST_MESSAGE, 148)
    assert (ack.target_system, ack.target_component) == (GCS_SYSID, GCS_COMPID)


def test_ftp_is_answered_with_a_nak_mavproxy_understands():
    g = ready()
    # MAVProxy's first FTP request: OpenFileRO (opcode 4) of @PARAM/param.pck, seq 7, session 0
    name = b"@PARAM/param.pck?withdefaults=1"
    request = struct.pack("<HBBBBBBI", 7, 0, 4, len(name), 0, 0, 0, 0) + name
    replies = g.send(
        M.MAVLink_file_transfer_protocol_message(0, 1, 1, list(request.ljust(251, b"\0")))
    )
    ftp = one(replies, "FILE_TRANSFER_PROTOCOL")
    assert (ftp.target_system, ftp.target_component) == (GCS_SYSID, GCS_COMPID)
    payload = bytes(ftp.payload)
    seq, session, opcode, size, req_opcode, _, _, offset = struct.unpack_from("<HBBBBBBI", payload)
    assert (seq, session, opcode, size, req_opcode, offset) == (8, 0, 129, 1, 4, 0)
    assert payload[12] == 1  # ERR_Fail: MAVProxy gives up on FTP and fetches PARAM_VALUEs


def test_mission_request_list_gets_an_empty_mission():
    g = ready()
    replies = g.send(M.MAVLink_mission_request_list_message(1, 1, 0))
    assert one(replies, "MISSION_COUNT").count == 0


# ---- parameters ---------------------------------------------------------------------------------
SYSID_PARAM = {"ardupilot": "SYSID_THISMAV", "px4": "MAV_SYS_ID"}


def as_int32(value: float) -> int:
    """An INT32 parameter sent bytewise in PARAM_VALUE's float (PX4)."""
    return struct.unpack("<i", struct.pack("<f", value))[0]


def as_float_bytes(value: int) -> float:
    return struct.unpack("<f", struct.pack("<i", value))[0]


def test_param_request_list(flavour):
    g = ready(flavour)
    values = of_type(g.send(M.MAVLink_param_request_list_message(1, 1)), "PARAM_VALUE")
    count = values[0].param_count
    assert len(values) == count >= 5
    assert sorted(v.param_index for v in values) == list(range(count))
    by_name = {v.param_id: v for v in values}
    sysid = by_name[SYSID_PARAM[flavour]]
    if flavour == "px4":
        assert sysid.param_type == M.MAV_PARAM_TYPE_INT32
        assert as_int32(sysid.param_value) == 1, "INT32 bytewise in the float"
    else:
        assert sysid.param_value == 1.0


def test_param_request_read_by_name_and_by_index(flavour):
    g = ready(flavour)
    name = SYSID_PARAM[flavour]
    by_name = one(
        g.send(M.MAVLink_param_request_read_message(1, 1, name.encode(), -1)), "PARAM_VALUE"
    )
    assert by_name.param_id == name
    by_index = one(
        g.send(M.MAVLink_param_request_read_message(1, 1, b"", by_name.param_index)), "PARAM_VALUE"
    )
    assert by_index.param_id == name and by_index.param_value == by_name.param_value
    assert g.send(M.MAVLink_param_request_read_message(1, 1, b"NO_SUCH_PARAM", -1)) == []
    assert g.send(M.MAVLink_param_request_read_message(1, 1, b"", 999)) == []


def test_param_set_ardupilot():
    g = ready("ardupilot")
    set_ = M.MAVLink_param_set_message(1, 1, b"GUID_TIMEOUT", 5.0, M.MAV_PARAM_TYPE_REAL32)
    echo = one(g.send(set_), "PARAM_VALUE")
    assert (echo.param_id, echo.param_value) == ("GUID_TIMEOUT", 5.0)
    assert g.sim.autopilots[0].params["GUID_TIMEOUT"].value == 5.0
    ep = g.sim.endpoints[0]
    rejected = ep.counters.rejected
    ro = M.MAVLink_param_set_message(1, 1, b"SYSID_THISMAV", 7.0, M.MAV_PARAM_TYPE_INT16)
    assert one(g.send(ro), "PARAM_VALUE").param_value == 1.0, "read-only: the old value back"
    nan = M.MAVLink_param_set_message(1, 1, b"GUID_TIMEOUT", NAN, M.MAV_PARAM_TYPE_REAL32)
    assert one(g.send(nan), "PARAM_VALUE").param_value == 5.0
    assert ep.counters.rejected == rejected + 2


def test_param_set_px4_int32_is_bytewise():
    g = ready("px4")
    value = as_float_bytes(3)
    set_ = M.MAVLink_param_set_message(1, 1, b"COM_OBL_RC_ACT", value, M.MAV_PARAM_TYPE_INT32)
    echo = one(g.send(set_), "PARAM_VALUE")
    assert echo.param_type == M.MAV_PARAM_TYPE_INT32 and as_int32(echo.param_value) == 3
    assert g.sim.autopilots[0].params["COM_OBL_RC_ACT"].value == 3
    real = M.MAVLink_param_set_message(1, 1, b"COM_OF_LOSS_T", 2.0, M.MAV_PARAM_TYPE_REAL32)
    assert one(g.send(real), "PARAM_VALUE").param_value == 2.0


# ---- health, landed state -----------------------------------------------------------------------
def sys_status(g: Gcs) -> Message:
    return one(g.command_replies(M.MAV_CMD_REQUEST_MESSAGE, 1), "SYS_STATUS")


def test_sys_status_health_bits(flavour):
    g = booted(flavour, estimate_delay=2.0)
    g.run(0.5)
    early = sys_status(g)
    for field in ("onboard_control_sensors_present", "onboard_control_sensors_enabled"):
        assert getattr(early, field) & M.MAV_SYS_STATUS_GEOFENCE, "else MAVProxy: fence breach"
    assert early.onboard_control_sensors_health & M.MAV_SYS_STATUS_GEOFENCE
    assert not early.onboard_control_sensors_health & M.MAV_SYS_STATUS_PREARM_CHECK
    g.run(2.0)
    later = sys_status(g)
    assert later.onboard_control_sensors_health & M.MAV_SYS_STATUS_PREARM_CHECK  # MAVSDK health
    assert later.onboard_control_sensors_health & M.MAV_SYS_STATUS_SENSOR_GPS
    assert later.onboard_control_sensors_health == later.onboard_control_sensors_present


def test_extended_sys_state_follows_the_flight():
    g = ready("ardupilot")
    g.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, 245, 100_000)
    g.run(0.5)
    fly(g)
    g.command(M.MAV_CMD_DO_SET_MODE, 1, ArduCopter.LAND)
    g.run(14.0)
    states = [r[2].landed_state for r in g.messages("EXTENDED_SYS_STATE")]
    seen = [s for i, s in enumerate(states) if i == 0 or states[i - 1] != s]
    assert seen == [
        M.MAV_LANDED_STATE_ON_GROUND,
        M.MAV_LANDED_STATE_TAKEOFF,
        M.MAV_LANDED_STATE_IN_AIR,
        M.MAV_LANDED_STATE_LANDING,
        M.MAV_LANDED_STATE_ON_GROUND,
    ]


# ---- frames and origins -------------------------------------------------------------------------
GROUNDS = [(0.0, 0.0, 0.0), (10.0, -5.0, 0.0), (-3.0, 7.0, 0.0)]


def test_each_vehicle_local_origin_is_its_own_start_point():
    g = Gcs(make_sim("px4", 3, grounds=GROUNDS, **FAST))
    g.run(2.0)
    origins = []
    for i, ground in enumerate(GROUNDS):
        x, y, z = (lambda m: (m.x, m.y, m.z))(g.messages("LOCAL_POSITION_NED", i)[-1][2])
        assert (x, y, z) == pytest.approx((0.0, 0.0, 0.0), abs=1e-6)
        (origin,) = [r[2] for r in g.messages("GPS_GLOBAL_ORIGIN", i)]
        want = Geodetic(*geo.geodetic_of(DEFAULT_REFERENCE, np.array(ground))).to_mavlink()
        assert (origin.latitude, origin.longitude, origin.altitude) == want
        origins.append(want)
    assert len(set(origins)) == 3


def test_global_position_is_consistent_with_the_origin_and_local_position(flavour):
    g = Gcs(make_sim(flavour, 3, grounds=GROUNDS, **FAST))
    for i in range(3):
        for msg_id in (32, 33, 30):
            g.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 100_000, index=i)
    g.run(1.2)
    # fly vehicle 1 somewhere so the check is not only at the origin
    if flavour == "ardupilot":
        g.command(M.MAV_CMD_DO_SET_MODE, 1, ArduCopter.GUIDED, index=1)
    g.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, index=1)
    p7 = 3.0 if flavour == "ardupilot" else DEFAULT_REFERENCE.alt + 3.0
    g.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, NAN, NAN, NAN, p7, index=1)
    g.run(9.0)
    sp = M.MAVLink_set_position_target_local_ned_message(
        0, 2, 1, M.MAV_FRAME_LOCAL_NED, VEL_ONLY, 0, 0, 0, 1.5, -1.0, 0, 0, 0, 0, 0, 0
    )
    g.run_while(1.5, lambda t: g.send(sp, 1), 0.1)
    if flavour == "px4":
        g.command(M.MAV_CMD_DO_SET_MODE, 1, 6, index=1)
    g.run_while(3.0, lambda t: g.send(sp, 1), 0.1)
    for i in range(3):
        origin_msg = g.messages("GPS_GLOBAL_ORIGIN", i)[-1][2]
        origin = geo.ned_of(
            DEFAULT_REFERENCE,
            Geodetic.from_mavlink(origin_msg.latitude, origin_msg.longitude, origin_msg.altitude),
        )
        pairs = 0
        local = {r[2].time_boot_ms: r[2] for r in g.messages("LOCAL_POSITION_NED", i)}
        for _, _, gpi in g.messages("GLOBAL_POSITION_INT", i):
            lpn = local.get(gpi.time_boot_ms)
            if lpn is None:
                continue
            pairs += 1
            world = geo.ned_of(DEFAULT_REFERENCE, Geodetic.from_mavlink(gpi.lat, gpi.lon, gpi.alt))
            assert world - origin == pytest.approx([lpn.x, lpn.y, lpn.z], abs=0.02)
            assert gpi.relative_alt / 1000.0 == pytest.approx(-lpn.z, abs=0.002)
            assert (gpi.vx, gpi.vy, gpi.vz) == pytest.approx(
                (lpn.vx * 100, lpn.vy * 100, lpn.vz * 100), abs=0.6
            )
        assert pairs > 30
    moved = g.messages("LOCAL_POSITION_NED", 1)[-1][2]
    assert moved.x > 2.0 and moved.y < -1.0 and moved.z < -2.5
    att = g.messages("ATTITUDE", 1)[-1][2]
    gpi = g.messages("GLOBAL_POSITION_INT", 1)[-1][2]
    assert gpi.hdg / 100.0 == pytest.approx(math.degrees(att.yaw) % 360.0, abs=0.5)


# ---- hostile input ------------------------------------------------------------------------------
SAMPLES = [
    M.MAVLink_command_long_message(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0),
    M.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, 1, VEL_ONLY, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0, 0
    ),
    M.MAVLink_param_set_message(1, 1, b"GUID_TIMEOUT", 3.0, M.MAV_PARAM_TYPE_REAL32),
    M.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3),
    M.MAVLink_request_data_stream_message(1, 1, 0, 10, 1),
]


def frames_of(msgs: list[Message]) -> list[bytes]:
    enc = mavlink.MAVLink(None, GCS_SYSID, GCS_COMPID)
    return [bytes(m.pack(enc)) for m in msgs]


REAL_FRAMES = frames_of(SAMPLES)

CounterSnapshot = dict[str, int]


def snap(c: Counters) -> CounterSnapshot:
    return c.as_dict()


def delta(before: CounterSnapshot, c: Counters) -> CounterSnapshot:
    return {k: v - before[k] for k, v in c.as_dict().items()}


def still_answers(g: Gcs) -> None:
    ack = g.command(M.MAV_CMD_REQUEST_MESSAGE, 148)
    assert ack.result == ACCEPTED
    g.run(0.05)


def check_dropped_and_counted(g: Gcs, data: bytes, strict: bool = True) -> None:
    """Deliver ``data`` that holds no valid frame: nothing answered, and the drop counted.

    Not ``strict``: random bytes that happen to pass a CRC (1 in 65536) are a
    real message and exempt.
    """
    c = g.sim.endpoints[0].counters
    before = snap(c)
    replies = g.send_raw(data)
    d = delta(before, c)
    assert d["bytes"] == len(data)
    if not strict and d["packets"] > 0:
        return
    assert d["packets"] == 0
    assert replies == []
    if data:
        assert d["dropped"] + d["garbage_bytes"] > 0, d


HYPO = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def valid_looking(draw: st.DrawFn) -> bytes:
    v2 = draw(st.booleans())
    length = draw(st.integers(0, 255))
    body = draw(st.binary(min_size=length, max_size=length))
    if v2:
        flags = draw(st.sampled_from([0, 1]))
        msgid = draw(st.integers(0, 2**24 - 1))
        head = bytes([0xFD, length, flags, 0, 0, draw(st.integers(0, 255)), 190])
        head += msgid.to_bytes(3, "little")
        tail = draw(st.binary(min_size=2, max_size=2)) + (
            draw(st.binary(min_size=13, max_size=13)) if flags else b""
        )
    else:
        head = bytes([0xFE, length, 0, 255, 190, draw(st.integers(0, 255))])
        tail = draw(st.binary(min_size=2, max_size=2))
    cut = draw(st.integers(0, 3))  # sometimes short by a few bytes
    return (head + body + tail)[: len(head + body + tail) - cut]


@st.composite
def garbage_with_stx(draw: st.DrawFn) -> bytes:
    """One to three frame-like byte runs: a real STX and header, random body and CRC."""
    return b"".join(valid_looking(draw) for _ in range(draw(st.integers(1, 3))))


def test_random_bytes_are_dropped_and_counted(flavour):
    g = ready(flavour)

    @HYPO
    @given(st.binary(max_size=700))
    def check(data: bytes) -> None:
        check_dropped_and_counted(g, data, strict=False)

    check()
    still_answers(g)


def test_random_frames_with_valid_looking_headers_are_dropped_and_counted(flavour):
    g = ready(flavour)

    @HYPO
    @given(garbage_with_stx())
    def check(data: bytes) -> None:
        check_dropped_and_counted(g, data, strict=False)

    check()
    still_answers(g)


def test_bit_flipped_real_frames_fail_their_crc_and_are_counted(flavour):
    g = ready(flavour)

    @HYPO
    @given(st.sampled_from(REAL_FRAMES), st.data())
    def check(frame: bytes, data: st.DataObject) -> None:
        bit = data.draw(st.integers(8, 8 * len(frame) - 1))  # any bit after the STX
        flipped = bytearray(frame)
        flipped[bit // 8] ^= 1 << (bit % 8)
        check_dropped_and_counted(g, bytes(flipped))

    check()
    c = g.sim.endpoints[0].counters
    assert c.bad_crc > 0
    still_answers(g)


def test_truncated_frames_are_dropped_and_counted(flavour):
    g = ready(flavour)

    @HYPO
    @given(st.sampled_from(REAL_FRAMES), st.data())
    def check(frame: bytes, data: st.DataObject) -> None:
        check_dropped_and_counted(g, frame[: data.draw(st.integers(1, len(frame) - 1))])

    check()
    assert g.sim.endpoints[0].counters.truncated > 0
    still_answers(g)


def test_oversized_datagrams_are_dropped_whole_and_counted(flavour):
    g = ready(flavour)
    c = g.sim.endpoints[0].counters

    @settings(max_examples=20, deadline=None)
    @given(st.integers(MAX_DATAGRAM_BYTES + 1, 65_507))
    def check(size: int) -> None:
        before = c.oversized
        # even valid commands, if the datagram is too big
        data = (REQUEST_VERSION_V2 * (size // len(REQUEST_VERSION_V2) + 1))[:size]
        assert g.send_raw(data) == []
        assert c.oversized == before + 1

    check()
    still_answers(g)


def test_mavlink1_frames_are_understood(flavour):
    g = ready(flavour)
    c = g.sim.endpoints[0].counters
    enc = mavlink1.MAVLink(None, GCS_SYSID, GCS_COMPID)
    frame = mavlink1.MAVLink_param_request_read_message(1, 1, b"", 0).pack(enc)
    replies = g.send_raw(bytes(frame))
    assert one(replies, "PARAM_VALUE").param_index == 0
    assert c.mavlink1 == 1


def test_unknown_message_ids_are_counted():
    g = ready()
    c = g.sim.endpoints[0].counters

    @HYPO
    @given(st.integers(0, 2**24 - 1), st.binary(max_size=40))
    def check(msgid: int, payload: bytes) -> None:
        if msgid in mavlink.mavlink_map:
            return
        head = bytes([0xFD, len(payload), 0, 0, 0, GCS_SYSID, GCS_COMPID]) + msgid.to_bytes(
            3, "little"
        )
        crc = mavcrc.x25crc(head[1:] + payload).crc  # no CRC_EXTRA is known for it
        before = c.unknown_id
        assert g.send_raw(head + payload + struct.pack("<H", crc)) == []
        assert c.unknown_id == before + 1

    check()
    still_answers(g)


def test_wrong_target_sysid_or_component_is_rejected_and_counted(flavour):
    g = ready(flavour)
    c = g.sim.endpoints[0].counters

    @HYPO
    @given(st.integers(2, 255), st.integers(0, 255), st.booleans())
    def check(system: int, component: int, swap: bool) -> None:
        # a command for another vehicle, or for another component of this one
        sys_, comp = (1, component) if swap else (system, 1)
        if swap and component in (0, 1):
            return
        cmd = M.MAVLink_command_long_message(
            sys_, comp, M.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0
        )
        before = c.rejected
        assert g.send(cmd) == []
        assert c.rejected == before + 1

    check()
    still_answers(g)


floats = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True, width=32),
    st.sampled_from([NAN, math.inf, -math.inf, 1e30, -1e30, 0.0, 1.0, 21196.0]),
)


def test_nan_and_absurd_command_params_never_raise_and_are_acked(flavour):
    g = ready(flavour)
    commands = [
        M.MAV_CMD_COMPONENT_ARM_DISARM,
        M.MAV_CMD_NAV_TAKEOFF,
        M.MAV_CMD_NAV_LAND,
        M.MAV_CMD_DO_SET_MODE,
        M.MAV_CMD_SET_MESSAGE_INTERVAL,
        M.MAV_CMD_REQUEST_MESSAGE,
        M.MAV_CMD_GET_HOME_POSITION,
        M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,
        M.MAV_CMD_USER_1,
    ]

    @HYPO
    @given(st.sampled_from(commands), st.lists(floats, min_size=7, max_size=7), st.booleans())
    def check(command: int, params: list[float], as_int: bool) -> None:
        if as_int:
            x, y = (int(p) if math.isfinite(p) and abs(p) < 2**31 else 0 for p in params[4:6])
            msg = M.MAVLink_command_int_message(
                1,
                1,
                M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                command,
                0,
                0,
                *params[:4],
                x,
                y,
                params[6],
            )
        else:
            msg = M.MAVLink_command_long_message(1, 1, command, 0, *params)
        acks = of_type(g.send(msg), "COMMAND_ACK")
        twice = flavour == "px4" and command == M.MAV_CMD_DO_SET_MODE
        assert len(acks) == (2 if twice else 1) and acks[-1].command == command
        g.run(0.01)

    check()
    # whatever it was told, the vehicle is in a sane state and still answers
    assert all(math.isfinite(x) for x in g.sim.vehicles.state[0])
    still_answers(g)


def test_nan_and_absurd_setpoints_and_params_never_raise(flavour):
    g = ready(flavour)

    @HYPO
    @given(st.lists(floats, min_size=11, max_size=11), st.integers(0, 0xFFFF), st.integers(0, 25))
    def check(values: list[float], mask: int, frame: int) -> None:
        g.send(M.MAVLink_set_position_target_local_ned_message(0, 1, 1, frame, mask, *values))
        g.send(M.MAVLink_param_set_message(1, 1, b"GUID_TIMEOUT", values[0], 9))
        g.send(M.MAVLink_param_set_message(1, 1, b"COM_OF_LOSS_T", values[1], 9))
        g.run(0.01)

    check()
    assert all(math.isfinite(x) for x in g.sim.vehicles.state[0])
    assert all(math.isfinite(p.value) for p in g.sim.autopilots[0].params.values())
    still_answers(g)


@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
def test_a_reboot_is_refused_armed_and_restarts_a_disarmed_vehicle_from_time_zero(flavour):
    """MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN (param1 1): FAILED while armed, as ArduCopter SITL
    answers; disarmed, ACCEPTED, and the autopilot starts again: its clock from zero,
    position estimate not ready yet, in its boot mode, its parameters kept."""
    g = ready(flavour)
    g.sim.autopilots[0].flight.armed = True
    assert g.command(M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1).result == FAILED
    g.sim.autopilots[0].flight.armed = False
    before = dict(g.sim.autopilots[0].params)
    boot_mode = g.sim.autopilots[0].initial_mode()
    assert g.command(M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1).result == ACCEPTED
    g.run(0.5)
    ap = g.sim.autopilots[0]
    assert not ap.estimate_ready and ap.mode == boot_mode and ap.params == before
    attitude = mavlink.MAVLINK_MSG_ID_ATTITUDE
    assert g.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, attitude, 100_000).result == ACCEPTED
    g.run(0.3)
    (*_, last) = g.messages("ATTITUDE", 0, g.t - 0.2)
    assert last[2].time_boot_ms < 1000  # its clock started again
    assert g.command(M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 2).result == UNSUPPORTED
