"""gcs.fleet: what the ground station believes about each vehicle, from what it hears.

Messages are real MAVLink 2 frames (mission.wire.FrameEncoder from the vehicle's
sysid and component) decoded again, so field types and float32 rounding are the
wire's. The common-frame tests model vehicles the way the simulator (and a SITL
instance) does: each has its own local origin, publishes it as GPS_GLOBAL_ORIGIN
(degE7, mm) and reports LOCAL_POSITION_NED relative to it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gcs.fleet import (
    MAX_LATE,
    MAX_POSITION,
    MAX_SPEED,
    MIN_LATE,
    REBOOT_JUMP,
    SLIP_CONFIRM,
    Fleet,
    VehicleState,
)
from mission import geo
from mission.geo import Geodetic
from mission.loader import load_mission
from mission.model import DEFAULT_REFERENCE, Gcs, Mission, Vehicle
from mission.wire import FrameDecoder, FrameEncoder, Message, mavlink

REF = DEFAULT_REFERENCE  # CMAC, like ArduPilot SITL
NAN = math.nan
INF = math.inf


# ---- building missions and messages ------------------------------------------------------------
def make_mission(
    origins: Sequence[tuple[float, float, float] | None] = (None, None, None),
    reference: Geodetic | None = REF,
) -> Mission:
    """A leader (sysid 1) and followers (sysids 2, 3, ...); ``origins`` are the overrides."""
    vehicles = [Vehicle("leader", 1, "leader", origin=origins[0])]
    for i, origin in enumerate(origins[1:]):
        vehicles.append(
            Vehicle(f"f{i + 1}", i + 2, "follower", slot=(-2.0, 2.0 * i - 1.0, 0.0), origin=origin)
        )
    return Mission("test", None, tuple(vehicles), gcs=Gcs(), reference=reference)


def wire(msg: Message, sysid: int, compid: int = mavlink.MAV_COMP_ID_AUTOPILOT1) -> Message:
    """``msg`` as it arrives: encoded from (sysid, compid), then decoded."""
    decoded = FrameDecoder().feed(FrameEncoder(sysid, compid).encode(msg))
    assert len(decoded) == 1
    return decoded[0][0]


def heartbeat(
    autopilot: int = mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
    base_mode: int = 89,
    custom_mode: int = 4,
    kind: int = mavlink.MAV_TYPE_QUADROTOR,
) -> Message:
    return mavlink.MAVLink_heartbeat_message(kind, autopilot, base_mode, custom_mode, 4, 3)


def local_position(t_ms: int, pos: Sequence[float], vel: Sequence[float] = (0, 0, 0)) -> Message:
    return mavlink.MAVLink_local_position_ned_message(t_ms, *pos, *vel)


def attitude(yaw: float, roll: float = 0.0, pitch: float = 0.0) -> Message:
    return mavlink.MAVLink_attitude_message(1000, roll, pitch, yaw, 0.0, 0.0, 0.0)


def gps_origin(point: Geodetic) -> Message:
    return mavlink.MAVLink_gps_global_origin_message(*point.to_mavlink(), 0)


def gps_origin_raw(lat_e7: int, lon_e7: int, alt_mm: int) -> Message:
    return mavlink.MAVLink_gps_global_origin_message(lat_e7, lon_e7, alt_mm, 0)


def home_position(point: Geodetic, local: Sequence[float]) -> Message:
    return mavlink.MAVLink_home_position_message(
        *point.to_mavlink(), *local, (1.0, 0.0, 0.0, 0.0), 0.0, 0.0, 0.0, 0
    )


def snapped(reference: Geodetic, ned: Sequence[float]) -> np.ndarray:
    """The NED point nearest ``ned`` whose geodetic position MAVLink can carry exactly
    (degE7, mm): where a real autopilot's origin is, since it stores it in those units."""
    point = Geodetic(*geo.geodetic_of(reference, np.asarray(ned, dtype=float)))
    return geo.ned_of(reference, Geodetic.from_mavlink(*point.to_mavlink()))


class SimVehicle:
    """A vehicle as the simulator models it: world frame NED about ``world_ref``, its own
    local origin at ``origin`` (world NED, m); it reports positions relative to it."""

    def __init__(self, sysid: int, origin: Sequence[float], world_ref: Geodetic = REF) -> None:
        self.sysid = sysid
        self.world_ref = world_ref
        self.origin = np.asarray(origin, dtype=float)
        self.t_ms = 1000

    @property
    def origin_point(self) -> Geodetic:
        return Geodetic(*geo.geodetic_of(self.world_ref, self.origin))

    def gps_origin(self) -> Message:
        return wire(gps_origin(self.origin_point), self.sysid)

    def home(self, home_world: Sequence[float]) -> Message:
        point = Geodetic(*geo.geodetic_of(self.world_ref, np.asarray(home_world, dtype=float)))
        return wire(home_position(point, np.asarray(home_world) - self.origin), self.sysid)

    def at(self, world: Sequence[float], vel: Sequence[float] = (0, 0, 0)) -> Message:
        """LOCAL_POSITION_NED of the vehicle at ``world`` (world NED, m), a new sample."""
        self.t_ms += 50
        return wire(local_position(self.t_ms, np.asarray(world) - self.origin, vel), self.sysid)


# ---- heartbeats, strangers, other components -----------------------------------------------------
@pytest.mark.parametrize(
    ("autopilot", "flavour"),
    [
        (mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, "ardupilot"),
        (mavlink.MAV_AUTOPILOT_PX4, "px4"),
        (mavlink.MAV_AUTOPILOT_GENERIC, "other"),
    ],  # MAV_AUTOPILOT_INVALID from component 1 is a spoof: see the test at the end
)
def test_flavour_mode_and_armed_come_from_heartbeat(autopilot: int, flavour: str) -> None:
    fleet = Fleet(make_mission())
    state = fleet.handle(wire(heartbeat(autopilot, 89 | 128, 4), 2), now=10.0)
    assert state is fleet.vehicles[2]
    assert state.flavour == flavour
    assert state.custom_mode == 4
    assert state.armed
    assert state.heartbeat_at == 10.0
    assert state.heard(12.0) and not state.heard(13.5)
    fleet.handle(wire(heartbeat(autopilot, 89, 5), 2), now=11.0)
    assert not state.armed and state.custom_mode == 5
    assert fleet.vehicles[1].flavour is None  # the others are untouched


def test_heartbeat_of_a_gcs_or_companion_speaking_as_the_system_is_not_the_autopilot() -> None:
    fleet = Fleet(make_mission())
    for kind in (mavlink.MAV_TYPE_GCS, mavlink.MAV_TYPE_ONBOARD_CONTROLLER):
        fleet.handle(wire(heartbeat(mavlink.MAV_AUTOPILOT_INVALID, 0, 0, kind), 2), now=1.0)
    state = fleet.vehicles[2]
    assert state.flavour is None and state.heartbeat_at is None and state.rejected == 0


def test_a_sysid_not_in_the_mission_is_counted_and_never_becomes_a_vehicle() -> None:
    fleet = Fleet(make_mission())
    for msg in (heartbeat(), local_position(1000, (1, 2, -3)), gps_origin(REF)):
        assert fleet.handle(wire(msg, 99), now=1.0) is None
    assert fleet.strangers == {99: 3}
    assert 99 not in fleet.vehicles
    assert sorted(fleet.vehicles) == [1, 2, 3]
    assert all(s.flavour is None and s.local_pos is None for s in fleet.vehicles.values())


def test_other_components_of_a_mission_system_are_counted_not_used() -> None:
    fleet = Fleet(make_mission())
    gimbal, companion = mavlink.MAV_COMP_ID_GIMBAL, mavlink.MAV_COMP_ID_ONBOARD_COMPUTER
    fleet.handle(wire(heartbeat(), 2, gimbal), now=1.0)
    fleet.handle(wire(local_position(1000, (5, 5, -5)), 2, gimbal), now=1.0)
    fleet.handle(wire(gps_origin(REF), 2, companion), now=1.0)
    assert fleet.other_components == {(2, gimbal): 2, (2, companion): 1}
    state = fleet.vehicles[2]
    assert state.flavour is None and state.local_pos is None and state.origin is None
    assert not fleet.strangers


def test_acks_and_texts_are_kept() -> None:
    fleet = Fleet(make_mission())
    ack = mavlink.MAVLink_command_ack_message(
        mavlink.MAV_CMD_COMPONENT_ARM_DISARM, mavlink.MAV_RESULT_FAILED
    )
    fleet.handle(wire(ack, 1), now=2.0)
    text = mavlink.MAVLink_statustext_message(mavlink.MAV_SEVERITY_CRITICAL, b"PreArm: Need Pos")
    fleet.handle(wire(text, 1), now=2.5)
    state = fleet.vehicles[1]
    assert state.acks[mavlink.MAV_CMD_COMPONENT_ARM_DISARM] == (mavlink.MAV_RESULT_FAILED, 2.0)
    assert state.texts[-1] == (2.5, mavlink.MAV_SEVERITY_CRITICAL, "PreArm: Need Pos")


# ---- bad telemetry -------------------------------------------------------------------------------
BAD = {
    "position NaN": local_position(2000, (NAN, 0, -3)),
    "velocity inf": local_position(2000, (0, 0, -3), (INF, 0, 0)),
    "position absurd": local_position(2000, (2 * MAX_POSITION, 0, -3)),
    "speed absurd": local_position(2000, (0, 0, -3), (0, 1.5 * MAX_SPEED, 0)),
    "yaw NaN": attitude(NAN),
    "roll inf": attitude(0.3, roll=INF),
    "yaw absurd": attitude(100.0),
    "origin latitude out of range": gps_origin_raw(910_000_000, 1_491_652_370, 584_090),
    "origin longitude out of range": gps_origin_raw(-353_632_620, 1_810_000_000, 584_090),
    "origin at null island (unset)": gps_origin_raw(0, 0, 0),
    "origin altitude absurd": gps_origin_raw(-353_632_620, 1_491_652_370, 100_000_000),
    "home local NaN": home_position(REF, (NAN, 0, 0)),
    "home local absurd": home_position(REF, (0, 3 * MAX_POSITION, 0)),
    "home latitude out of range": mavlink.MAVLink_home_position_message(
        -910_000_000, 0, 0, 0, 0, 0, (1, 0, 0, 0), 0, 0, 0, 0
    ),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_non_finite_or_absurd_telemetry_is_rejected_and_counted(case: str) -> None:
    fleet = Fleet(make_mission())
    state = fleet.vehicles[2]
    fleet.handle(wire(local_position(1000, (1, 2, -3)), 2), now=1.0)
    fleet.handle(wire(attitude(0.5), 2), now=1.0)
    before = (state.local_pos.copy(), state.local_vel.copy(), state.yaw, state.position_at)

    fleet.handle(wire(BAD[case], 2), now=2.0)
    assert state.rejected == 1
    assert np.array_equal(state.local_pos, before[0])
    assert np.array_equal(state.local_vel, before[1])
    assert (state.yaw, state.position_at) == before[2:]
    assert state.origin is None and state.home is None and state.origin_offset is None
    assert fleet.reference == REF

    # the next good message is taken as usual
    fleet.handle(wire(local_position(3000, (4, 5, -6)), 2), now=3.0)
    fleet.handle(wire(gps_origin(REF), 2), now=3.0)
    np.testing.assert_allclose(state.common_pos, (4, 5, -6), atol=1e-6)
    assert state.rejected == 1


# ---- the common frame ----------------------------------------------------------------------------
ORIGINS = [(0.0, 0.0, 0.0), (3.0, -2.0, 0.0), (-42.0, 17.5, 1.2)]  # world NED, m
TRUTH = [(10.0, 0.0, -3.0), (9.0, -1.0, -3.0), (8.0, 1.0, -3.2)]


def sim_fleet(
    origins: Sequence[Sequence[float]], reference: Geodetic | None
) -> tuple[Fleet, list[SimVehicle]]:
    fleet = Fleet(make_mission([None] * len(origins), reference))
    sims = [SimVehicle(i + 1, snapped(REF, o)) for i, o in enumerate(origins)]
    return fleet, sims


def test_vehicles_with_their_own_origins_end_up_in_the_missions_reference_frame() -> None:
    fleet, sims = sim_fleet(ORIGINS, REF)
    for sim, truth in zip(sims, TRUTH, strict=True):
        state = fleet.vehicles[sim.sysid]
        fleet.handle(sim.at(truth), now=1.0)
        assert state.common_pos is None  # no origin yet: not placed
        assert not state.fresh(1.0, 0.5)
        fleet.handle(sim.gps_origin(), now=1.0)
        np.testing.assert_allclose(state.origin_offset, sim.origin, atol=1e-6)
        np.testing.assert_allclose(state.common_pos, truth, atol=1e-4)
        assert state.fresh(1.0, 0.5)
    # the local positions really were different frames
    local = [fleet.vehicles[s.sysid].local_pos for s in sims]
    assert np.ptp([p[0] for p in local]) > 40.0


def test_without_a_reference_the_common_frame_is_the_leaders_origin() -> None:
    fleet, sims = sim_fleet(ORIGINS[::-1], None)  # the leader's origin is 42 m off the world's
    leader_origin = sims[0].origin
    for sim, truth in zip(sims, TRUTH, strict=True):
        fleet.handle(sim.gps_origin(), now=1.0)
        fleet.handle(sim.at(truth), now=1.0)
    assert fleet.reference == Geodetic.from_mavlink(*sims[0].origin_point.to_mavlink())
    np.testing.assert_allclose(fleet.leader.origin_offset, 0.0, atol=1e-9)
    for sim, truth in zip(sims, TRUTH, strict=True):
        expected = np.asarray(truth) - leader_origin
        np.testing.assert_allclose(fleet.vehicles[sim.sysid].common_pos, expected, atol=1e-3)


def test_a_followers_origin_heard_before_the_leaders_is_placed_when_the_leaders_arrives() -> None:
    fleet, sims = sim_fleet(ORIGINS, None)
    leader, f1, f2 = sims
    for sim, truth in zip(sims, TRUTH, strict=True):
        fleet.handle(sim.at(truth), now=1.0)
    fleet.handle(f1.gps_origin(), now=1.0)
    fleet.handle(f2.gps_origin(), now=1.1)
    assert fleet.reference is None
    assert fleet.vehicles[2].origin is not None
    assert fleet.vehicles[2].common_pos is None  # no frame to put it in yet
    assert not fleet.vehicles[2].fresh(1.1, 0.5)

    fleet.handle(leader.gps_origin(), now=1.2)
    assert fleet.reference is not None
    for sim, truth in zip(sims, TRUTH, strict=True):
        expected = np.asarray(truth) - leader.origin
        np.testing.assert_allclose(fleet.vehicles[sim.sysid].common_pos, expected, atol=1e-3)


def test_origin_from_home_position_when_gps_global_origin_never_comes() -> None:
    fleet, sims = sim_fleet(ORIGINS, REF)
    homes = [np.add(o, (0.4, -0.3, 0.0)) for o in ORIGINS]  # armed a little off the origin
    for sim, home, truth in zip(sims, homes, TRUTH, strict=True):
        fleet.handle(sim.home(home), now=1.0)
        fleet.handle(sim.at(truth), now=1.0)
        state = fleet.vehicles[sim.sysid]
        assert state.home is not None
        # home's geodetic point is rounded to degE7 (about a cm): the origin inherits that
        np.testing.assert_allclose(state.origin_offset, sim.origin, atol=6e-3)
        np.testing.assert_allclose(state.common_pos, truth, atol=6e-3)
    # a GPS_GLOBAL_ORIGIN that does come later is the exact one and wins
    for sim, truth in zip(sims, TRUTH, strict=True):
        fleet.handle(sim.gps_origin(), now=2.0)
        np.testing.assert_allclose(fleet.vehicles[sim.sysid].common_pos, truth, atol=1e-4)
    # and a later HOME_POSITION (home reset at arming) does not move the origin again
    fleet.handle(sims[1].home(np.add(ORIGINS[1], (5.0, 5.0, 0.0))), now=3.0)
    np.testing.assert_allclose(fleet.vehicles[2].common_pos, TRUTH[1], atol=1e-4)


def test_a_provisional_home_is_replaced_by_the_next_until_the_origin_is_reported() -> None:
    """PX4 reports a home at local (0, 0, 0) from its first GPS fix, before its EKF has an
    origin (here 0.7 m off), then the real one: the newest home stands in for the origin
    until GPS_GLOBAL_ORIGIN arrives, and is not used after it."""
    fleet, sims = sim_fleet(ORIGINS, REF)
    sim, truth = sims[1], TRUTH[1]
    state = fleet.vehicles[sim.sysid]
    for s_, t_ in zip(sims, TRUTH, strict=True):
        if s_ is not sim:
            fleet.handle(s_.gps_origin(), now=0.5)
            fleet.handle(s_.at(t_), now=0.5)
    early = Geodetic(*geo.geodetic_of(REF, np.add(ORIGINS[1], (0.5, 0.5, -0.7))))
    fleet.handle(wire(home_position(early, (0.0, 0.0, 0.0)), sim.sysid), now=1.0)
    fleet.handle(sim.at(truth), now=1.0)
    assert np.linalg.norm(state.common_pos - truth) > 0.5  # the provisional home is off
    fleet.handle(sim.home(np.add(ORIGINS[1], (0.4, -0.3, 0.0))), now=2.0)
    np.testing.assert_allclose(state.common_pos, truth, atol=6e-3)
    assert not state.origin_reported
    fleet.handle(sim.gps_origin(), now=3.0)
    assert state.origin_reported
    fleet.handle(wire(home_position(early, (0.0, 0.0, 0.0)), sim.sysid), now=4.0)
    np.testing.assert_allclose(state.common_pos, truth, atol=1e-4)


def test_the_missions_origin_override_wins_over_gps_origins() -> None:
    override = (3.0, -2.0, 0.0)
    fleet = Fleet(make_mission([None, override, None], REF))
    state = fleet.vehicles[2]
    np.testing.assert_allclose(state.origin_offset, override)  # known before anything is heard
    far = Geodetic(*geo.geodetic_of(REF, np.array([500.0, 500.0, 0.0])))
    fleet.handle(wire(gps_origin(far), 2), now=1.0)
    fleet.handle(wire(home_position(far, (1.0, 1.0, 0.0)), 2), now=1.0)
    fleet.handle(wire(local_position(1000, (6.0, 1.0, -3.0)), 2), now=1.0)
    np.testing.assert_allclose(state.origin_offset, override)
    np.testing.assert_allclose(state.common_pos, (9.0, -1.0, -3.0), atol=1e-6)
    assert state.origin == Geodetic.from_mavlink(*far.to_mavlink())  # heard, kept, not used


def test_a_leader_origin_override_without_reference_places_the_others_consistently() -> None:
    """The leader's origin is at ``override`` in the common frame; a follower's GPS origin
    then lands at its own place in that frame."""
    override = (2.0, 1.0, 0.0)
    fleet = Fleet(make_mission([override, None], None))
    leader_world, follower_world = np.array(override), np.array([-10.0, 6.0, 0.0])
    lsim = SimVehicle(1, leader_world)  # exactly where the mission says
    fsim = SimVehicle(2, snapped(REF, follower_world))
    fleet.handle(fsim.gps_origin(), now=1.0)
    fleet.handle(lsim.gps_origin(), now=1.0)
    fleet.handle(lsim.at((12.0, 1.0, -3.0)), now=1.0)
    fleet.handle(fsim.at((10.0, 0.0, -3.0)), now=1.0)
    # world and common frame coincide here (the leader's origin is at override in both);
    # the follower inherits the degE7 rounding of the leader's published origin
    np.testing.assert_allclose(fleet.vehicles[1].common_pos, (12.0, 1.0, -3.0), atol=1e-5)
    np.testing.assert_allclose(fleet.vehicles[2].common_pos, (10.0, 0.0, -3.0), atol=6e-3)


def test_origin_quantisation_of_gps_global_origin_stays_within_a_few_mm() -> None:
    """An origin anywhere (not on the degE7 grid) is off by at most the rounding of its
    published latitude and longitude: 0.5e-7 deg, 5.6 mm north, 4.5 mm east at CMAC."""
    rng = np.random.default_rng(3)
    for _ in range(50):
        fleet = Fleet(make_mission([None, None], REF))
        origin = np.r_[rng.uniform(-50, 50, 2), rng.uniform(-5, 5)]
        sim = SimVehicle(2, origin)  # not snapped
        fleet.handle(sim.gps_origin(), now=1.0)
        fleet.handle(sim.at((0.0, 0.0, -3.0)), now=1.0)
        err = np.abs(fleet.vehicles[2].common_pos - (0.0, 0.0, -3.0))
        assert err[0] <= 5.6e-3 and err[1] <= 4.6e-3 and err[2] <= 0.6e-3, err


#: Latitudes and longitudes away from (0, 0), which MAVLink reserves for "no origin", and
#: from the antimeridian (mission.geo.geodetic_of does not wrap longitudes past +-180).
LATITUDES = st.floats(-60.0, 60.0).filter(lambda x: abs(x) > 0.01)
LONGITUDES = st.floats(-179.9, 179.9)


@settings(max_examples=150, deadline=None)
@given(
    lat=LATITUDES,
    lon=LONGITUDES,
    alt=st.floats(-100.0, 3000.0),
    with_reference=st.booleans(),
    data=st.data(),
)
def test_common_frame_is_consistent_under_random_origins_and_positions(
    lat: float, lon: float, alt: float, with_reference: bool, data: st.DataObject
) -> None:
    """Round trip through mission.geo and the wire: vehicles up to 1 km out, origins tens of
    metres apart, origins heard in any order; every common_pos is the truth within 2 mm."""
    world = Geodetic(lat, lon, alt)
    n = data.draw(st.integers(2, 5), label="vehicles")
    horizontal = st.floats(-50.0, 50.0)
    origins = [
        snapped(world, (data.draw(horizontal), data.draw(horizontal), data.draw(st.floats(-5, 5))))
        for _ in range(n)
    ]
    far = st.floats(-1000.0, 1000.0)
    truths = [
        np.array([data.draw(far), data.draw(far), data.draw(st.floats(-100.0, 0.0))])
        for _ in range(n)
    ]
    order = data.draw(st.permutations(range(n)), label="origin order")
    fleet = Fleet(make_mission([None] * n, world if with_reference else None))
    sims = [SimVehicle(i + 1, o, world) for i, o in enumerate(origins)]
    for i in range(n):
        fleet.handle(sims[i].at(truths[i]), now=1.0)
    for i in order:
        fleet.handle(sims[i].gps_origin(), now=1.0)
    frame_origin = np.zeros(3) if with_reference else origins[0]
    for i in range(n):
        state = fleet.vehicles[i + 1]
        assert state.fresh(1.0, 0.5)
        np.testing.assert_allclose(state.common_pos, truths[i] - frame_origin, atol=2e-3)


@settings(max_examples=150, deadline=None)
@given(
    lat=LATITUDES,
    lon=LONGITUDES,
    origin=st.tuples(st.floats(-30, 30), st.floats(-30, 30), st.floats(-5, 5)),
    truth=st.tuples(st.floats(-1000, 1000), st.floats(-1000, 1000), st.floats(-100, 0)),
)
def test_common_frame_for_an_autopilot_on_its_own_tangent_plane(
    lat: float, lon: float, origin: tuple, truth: tuple
) -> None:
    """A real autopilot measures local NED on the tangent plane at its own origin; the GCS
    adds origin offsets on the reference's. Over 1 km with origins up to 30 m apart, at
    |latitude| <= 60 deg, the two planes disagree by under a centimetre."""
    ref = Geodetic(lat, lon, 500.0)
    fleet = Fleet(make_mission([None, None], ref))
    o = Geodetic.from_mavlink(*Geodetic(*geo.geodetic_of(ref, np.array(origin))).to_mavlink())
    p = Geodetic(*geo.geodetic_of(ref, np.array(truth)))
    fleet.handle(wire(gps_origin(o), 2), now=1.0)
    fleet.handle(wire(local_position(1000, geo.ned_of(o, p)), 2), now=1.0)
    np.testing.assert_allclose(fleet.vehicles[2].common_pos, truth, atol=1e-2)


# ---- freshness, order, reboots -------------------------------------------------------------------
def test_fresh_needs_a_recent_position_and_a_known_origin() -> None:
    fleet, sims = sim_fleet(ORIGINS[:2], REF)
    state = fleet.vehicles[2]
    assert not state.fresh(0.0, 0.5)
    fleet.handle(sims[1].at(TRUTH[1]), now=10.0)
    assert not state.fresh(10.0, 0.5)  # no origin: not in the common frame
    fleet.handle(sims[1].gps_origin(), now=10.1)
    assert state.fresh(10.1, 0.5)
    assert state.fresh(10.5, 0.5)
    assert not state.fresh(10.51, 0.5)
    assert state.fresh(10.9, 1.0)
    # other messages do not refresh the position
    fleet.handle(wire(heartbeat(), 2), now=11.0)
    fleet.handle(wire(attitude(0.1), 2), now=11.0)
    assert not state.fresh(11.0, 0.5)
    sims[1].t_ms += 950  # its clock ran on with the GCS's
    fleet.handle(sims[1].at(TRUTH[1]), now=11.0)
    assert state.fresh(11.0, 0.5)


def test_samples_are_placed_when_they_were_taken() -> None:
    """Datagrams that arrive late or in a bunch are put back at the instant the vehicle took
    them (its time_boot_ms on the lower envelope of the delays), within MAX_LATE."""
    fleet = Fleet(make_mission())
    fleet.handle(wire(gps_origin(REF), 2), now=0.0)
    state = fleet.vehicles[2]
    for k in range(20):  # 20 Hz, 10 ms in transit
        fleet.handle(wire(local_position(1000 + 50 * k, (0, 0, -3)), 2), now=100.01 + 0.05 * k)
    assert state.sample_at == pytest.approx(100.96)
    # three samples held up and delivered together 0.2 s late
    for k in range(20, 23):
        fleet.handle(wire(local_position(1000 + 50 * k, (0, 0, -3)), 2), now=101.31)
        assert state.sample_at == pytest.approx(100.01 + 0.05 * k, abs=0.02)
    assert state.age(101.31) == pytest.approx(0.2, abs=0.02)
    assert state.fresh(101.31, 0.5)
    # a vehicle clock 3 % slower than the GCS's is followed, not taken for growing delays
    for k in range(23, 223):
        fleet.handle(
            wire(local_position(1000 + 50 * k, (0, 0, -3)), 2), now=101.31 + 0.0515 * (k - 22)
        )
    assert state.age(101.31 + 0.0515 * 200) < 0.02
    # a sample can be no older than MAX_LATE
    fleet.handle(wire(local_position(1000 + 50 * 223, (0, 0, -3)), 2), now=200.0)
    assert state.age(200.0) == pytest.approx(MAX_LATE)


def test_a_vehicle_clock_running_slow_is_measured_and_its_samples_stay_fresh() -> None:
    """A lockstep simulator under load (PX4 SIH) can run 5-10 % slower than asked: its
    delays then grow steadily, faster than CLOCK_DRIFT alone lets the envelope follow,
    and its samples would age into staleness. The rate is measured and followed."""
    fleet = Fleet(make_mission())
    fleet.handle(wire(gps_origin(REF), 2), now=0.0)
    state = fleet.vehicles[2]
    rng = np.random.default_rng(1)
    ages = []
    for k in range(1200):  # 60 s at 20 Hz of vehicle time, 12 % slow, 0-40 ms in transit
        now = 10.0 + 0.05 * k / 0.88 + rng.uniform(0.0, 0.04)
        fleet.handle(wire(local_position(1000 + 50 * k, (0, 0, -3)), 2), now=now)
        ages.append(state.age(now))
    assert state.clock_drift == pytest.approx(0.12 / 0.88, abs=0.02)
    assert max(ages[400:]) < 0.1
    assert state.fresh(now, 0.5)


def timesync(tc1: int, ts1: int, sysid: int = 2) -> Message:
    return wire(mavlink.MAVLink_timesync_message(tc1, ts1), sysid)


def test_an_answer_to_the_gcss_timesync_gives_the_round_trip() -> None:
    """An answer (tc1 set) to one of the GCS's requests gives the round trip in GCS
    seconds; the vehicle's own requests (tc1 0; PX4 asks ten a second), answers to
    requests this GCS never sent (another GCS on the link) and an answer overtaken by a
    newer request's leave it. None of these is rejected."""
    fleet = Fleet(make_mission())
    s = fleet.vehicles[2]
    first, second = fleet.timesync(10.0), fleet.timesync(11.0)
    fleet.handle(timesync(0, first), now=11.1)
    fleet.handle(timesync(123, 987_654_321), now=11.1)
    assert s.round_trip is None
    fleet.handle(timesync(5_000, second), now=11.25)
    assert s.round_trip == pytest.approx(0.25)
    fleet.handle(timesync(6_000, first), now=12.5)  # the older request's, come late
    assert s.round_trip == pytest.approx(0.25)
    third = fleet.timesync(12.0)
    fleet.handle(timesync(7_000, third), now=14.0)
    assert s.round_trip == pytest.approx(2.0) and s.round_trip_max == pytest.approx(2.0)
    fleet.handle(timesync(8_000, fleet.timesync(13.0)), now=13.01)
    assert s.round_trip == pytest.approx(0.01) and s.round_trip_max == pytest.approx(2.0)
    assert fleet.vehicles[3].round_trip is None  # each vehicle its own
    assert s.rejected == 0


@pytest.mark.parametrize("answers", [True, False], ids=["answers_timesync", "silent"])
def test_a_sample_is_taken_to_be_no_older_than_the_way_back(answers: bool) -> None:
    """A vehicle whose own clock falls 0.4 s behind at once (a lockstep SITL held up, which
    lets the time go and runs on from there) while it answers the GCS's TIMESYNC within
    0.02 s: the link cannot have held its samples longer than the way back, so once they
    have come that late for SLIP_CONFIRM s on end they are current, placed at most
    MIN_LATE before they arrive. Without an answer the same samples are taken to be
    about 0.4 s old (MAX_LATE bounds them), as a queue's backlog is. (A bunch delivered
    at once stays placed where it was taken: tests/test_manager.py's leader stall.)"""
    fleet = Fleet(make_mission())
    fleet.handle(wire(gps_origin(REF), 2), now=0.0)
    state = fleet.vehicles[2]
    for k in range(100):  # 5 s at 20 Hz, 10 ms in transit, answering each second
        now = 10.01 + 0.05 * k
        if answers and k % 20 == 0:
            fleet.handle(timesync(1, fleet.timesync(now - 0.02)), now=now)
        fleet.handle(wire(local_position(1000 + 50 * k, (0, 0, -3)), 2), now=now)
    assert state.age(now) < 0.02
    ages = []
    for k in range(100, 120):  # its clock 0.4 s behind from here on
        now = 10.41 + 0.05 * k
        if answers and k % 20 == 0:
            fleet.handle(timesync(1, fleet.timesync(now - 0.02)), now=now)
        fleet.handle(wire(local_position(1000 + 50 * k, (0, 0, -3)), 2), now=now)
        ages.append(state.age(now))
    assert ages[0] == pytest.approx(0.4, abs=0.01)  # at first a backlog, either way
    confirmed = 1 + math.ceil(SLIP_CONFIRM / 0.05)
    if answers:
        assert fleet.max_late == pytest.approx(MIN_LATE)
        assert max(ages[confirmed:]) <= MIN_LATE + 1e-9
    else:
        assert fleet.max_late == MAX_LATE
        assert min(ages[confirmed:]) > 0.3


def test_vehicles_that_slip_together_stay_placed_together() -> None:
    """A leader and a follower on one clock (one simulator) that falls 0.4 s behind at
    once, under a load that scatters their TIMESYNC answers: the leader's come back in
    0.02 s, the follower's in 0.3 s. Once the slip is confirmed both are taken to be the
    same age (the fleet's longest recent round trip), so the picture of the formation
    stays whole: placed by their own round trips, the two would sit 0.2 s apart and a
    2 m/s formation would be misread by 0.4 m. Three seconds after the slow answers the
    bound is back to MIN_LATE."""
    fleet = Fleet(make_mission())
    for sysid in (1, 2):
        fleet.handle(wire(gps_origin(REF), sysid), now=0.0)
    leader, follower = fleet.vehicles[1], fleet.vehicles[2]

    def step(k: int, now: float) -> None:
        if k % 20 == 0:
            fleet.handle(timesync(1, fleet.timesync(now - 0.02), sysid=1), now=now)
            fleet.handle(timesync(1, fleet.timesync(now - 0.3), sysid=2), now=now)
        for sysid in (1, 2):
            fleet.handle(wire(local_position(1000 + 50 * k, (0, 0, -3)), sysid), now=now)

    for k in range(100):  # 5 s at 20 Hz, 10 ms in transit
        step(k, 10.01 + 0.05 * k)
    assert fleet.max_late == pytest.approx(0.3)
    ages = []
    for k in range(100, 120):  # their clock 0.4 s behind from here on
        now = 10.41 + 0.05 * k
        step(k, now)
        ages.append((leader.age(now), follower.age(now)))
    confirmed = 1 + math.ceil(SLIP_CONFIRM / 0.05)
    for mine, theirs in ages[confirmed:]:
        assert mine == pytest.approx(theirs, abs=1e-9)
        assert mine <= 0.3 + 1e-9
    for k in range(120, 200):  # the follower's answers quick again
        now = 10.41 + 0.05 * k
        if k % 20 == 0:
            for sysid in (1, 2):
                fleet.handle(timesync(1, fleet.timesync(now - 0.02), sysid=sysid), now=now)
    assert fleet.max_late == pytest.approx(MIN_LATE)


def test_reordered_and_duplicate_positions_are_ignored() -> None:
    fleet = Fleet(make_mission())
    state = fleet.vehicles[2]
    fleet.handle(wire(local_position(5000, (5, 0, -3), (1, 0, 0)), 2), now=5.0)
    fleet.handle(wire(local_position(5100, (5.1, 0, -3), (1, 0, 0)), 2), now=5.1)
    assert state.position_updates == 2 and state.boot_time == 5.1
    for t_ms, x in ((5050, 5.05), (5100, 9.9), (4000, 4.0)):  # late, duplicate, late
        fleet.handle(wire(local_position(t_ms, (x, 0, -3), (1, 0, 0)), 2), now=5.2)
    np.testing.assert_allclose(state.local_pos, (5.1, 0, -3), atol=1e-6)
    assert state.position_at == 5.1
    assert state.position_updates == 2
    assert state.out_of_order == 3
    assert state.rejected == 0  # not bad data, only old
    fleet.handle(wire(local_position(5150, (5.15, 0, -3), (1, 0, 0)), 2), now=5.25)
    np.testing.assert_allclose(state.local_pos, (5.15, 0, -3), atol=1e-6)


def test_a_reboot_resets_the_vehicle_clock_and_is_accepted() -> None:
    fleet = Fleet(make_mission())
    state = fleet.vehicles[2]
    fleet.handle(wire(local_position(600_000, (5, 0, -3)), 2), now=100.0)
    fleet.handle(wire(local_position(2_000, (0, 0, 0)), 2), now=130.0)  # booted again
    assert state.boot_time == 2.0
    assert state.position_at == 130.0
    np.testing.assert_allclose(state.local_pos, (0, 0, 0))
    fleet.handle(wire(local_position(2_100, (0, 0, -0.1)), 2), now=130.1)
    assert state.boot_time == 2.1 and state.position_updates == 3
    assert state.out_of_order == 0

    # a step back by less than REBOOT_JUMP is a late sample; by more, a reboot
    t = 40_000
    fleet.handle(wire(local_position(t, (1, 0, 0)), 2), now=131.0)
    back = int(REBOOT_JUMP * 1000)
    fleet.handle(wire(local_position(t - back + 500, (2, 0, 0)), 2), now=132.0)
    assert state.boot_time == t / 1000.0 and state.out_of_order == 1
    fleet.handle(wire(local_position(t - back - 500, (3, 0, 0)), 2), now=133.0)
    assert state.boot_time == (t - back - 500) / 1000.0
    np.testing.assert_allclose(state.local_pos, (3, 0, 0))


def test_a_reboot_forgets_the_origin_until_the_new_one_is_reported() -> None:
    """A rebooted EKF may set its origin somewhere else (PX4 SIH: far enough to misplace a
    follower by half a metre): after a reboot the vehicle is not placed in the common
    frame until its GPS_GLOBAL_ORIGIN comes again; a mission override is kept."""
    fleet = Fleet(make_mission(origins=(None, (1.0, 2.0, 0.0), None)))
    for sysid in (2, 3):
        fleet.handle(wire(gps_origin(REF), sysid), now=1.0)
        fleet.handle(wire(local_position(600_000, (5, 0, -3)), sysid), now=100.0)
        fleet.handle(wire(local_position(2_000, (0, 0, 0)), sysid), now=130.0)  # rebooted
    overridden, reported = fleet.vehicles[2], fleet.vehicles[3]
    assert overridden.common_pos is not None  # the mission's origin stands
    assert reported.common_pos is None and not reported.origin_reported
    assert not reported.fresh(130.0, 0.5)
    moved = Geodetic(*geo.geodetic_of(REF, np.array([0.5, 0.0, 0.0])))
    fleet.handle(wire(gps_origin(moved), 3), now=130.2)
    np.testing.assert_allclose(reported.common_pos, snapped(REF, (0.5, 0, 0)), atol=0.02)


def test_leader_and_followers_follow_the_mission() -> None:
    fleet = Fleet(make_mission())
    assert fleet.leader.sysid == 1
    assert [f.sysid for f in fleet.followers] == [2, 3]
    assert isinstance(fleet.leader, VehicleState)
    assert fleet.leader.name == "leader"


def test_spoofed_heartbeats_are_rejected_and_counted():
    """MAVLink 1 heartbeats claiming the vehicle's (sysid, 1) as 'no autopilot' (seen in a
    public SITL log under a heartbeat flood) must not flip its mode or armed state."""
    mission = load_mission(Path(__file__).resolve().parent.parent / "mission" / "paper_table3.yaml")
    fleet = Fleet(mission)
    real = FrameEncoder(1, 1)
    genuine = mavlink.MAVLink_heartbeat_message(2, 3, 217, 4, 4, 3)
    for msg, _ in FrameDecoder().feed(real.encode(genuine)):
        fleet.handle(msg, 0.0)
    spoof = mavlink.MAVLink_heartbeat_message(0, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 4, 3)
    other = mavlink.MAVLink_heartbeat_message(2, mavlink.MAV_AUTOPILOT_PX4, 0, 0, 3, 3)
    for m in (spoof, other):
        for msg, _ in FrameDecoder().feed(real.encode(m)):
            fleet.handle(msg, 1.0)
    s = fleet.vehicles[1]
    assert s.armed and s.custom_mode == 4 and s.flavour == "ardupilot"
    assert s.suspect_heartbeats == 2 and s.rejected == 2


def test_the_fleets_round_trip_bound_holds_its_window_when_answers_come_out_of_order() -> None:
    """Answers heard on two links may come a little out of order: one stamped in an
    earlier second than the last counts in the newest second, so it pushes no slower
    answer of the last ROUND_TRIP_WINDOW seconds out of the bound."""
    fleet = Fleet(make_mission())
    answers = [(11.2, 0.3, 2), (12.1, 0.02, 3), (11.95, 0.02, 2), (12.4, 0.02, 3)]
    for now, trip, sysid in answers:
        fleet.handle(timesync(1, fleet.timesync(now - trip), sysid=sysid), now=now)
    assert fleet.max_late == pytest.approx(0.3)
    fleet.handle(timesync(1, fleet.timesync(14.98), sysid=2), now=15.0)
    assert fleet.max_late == pytest.approx(MIN_LATE)  # 11's answer out of the window
