"""Inner loops (vehicle_sim/control.py) in closed loop with the physics: the issue's figures."""

import math

import numpy as np
import pytest

from vehicle_sim import control as C
from vehicle_sim.control import ControlParams
from vehicle_sim.vehicles import Vehicles

RAW = ControlParams(jerk_max_xy=0.0, jerk_max_z=0.0)  # PX4-style, no shaping
SHAPED = ControlParams()  # ArduCopter-style jerk/accel limited reference


def hovering(cp=SHAPED, n=1, yaw=0.0, modes=C.POS_Z):
    v = Vehicles(np.tile([0.0, 0.0, -3.0], (n, 1)), np.full(n, yaw), control_params=cp)
    v.state[:, 13:17] = v.params.hover_omega
    v.mode[:] = C.ARMED | C.FLY | modes
    v.step(1000)
    return v


def step_response(cp, amplitude=1.0, seconds=4.0):
    v = hovering(cp)
    v.setpoint[:, 3] = amplitude
    speed = []
    for _ in range(int(seconds * 1000)):
        v.step(1)
        speed.append(v.vel[0, 0])
    return np.arange(1, len(speed) + 1) * 1e-3, np.array(speed) / amplitude, v


@pytest.mark.parametrize("cp", [RAW, SHAPED], ids=["raw", "ardupilot-shaped"])
def test_velocity_step_reaches_90_percent_in_1_5_s_with_little_overshoot(cp):
    t, s, _ = step_response(cp)
    t90 = t[np.argmax(s >= 0.9)]
    assert s.max() >= 0.9 and t90 <= 1.5
    assert s.max() <= 1.10
    assert abs(s[-1] - 1.0) < 0.01


def test_shaped_2_m_s_step_is_like_arducopter():
    # DESIGN: 63 % in about 0.9 s, < 3 % overshoot, peak acceleration about 2.5 m/s²
    t, s, _ = step_response(SHAPED, amplitude=2.0)
    t63 = t[np.argmax(s >= 0.63)]
    assert 0.6 <= t63 <= 1.1
    assert s.max() < 1.03
    accel = np.diff(s * 2.0) / 1e-3
    assert 2.0 <= accel.max() <= 3.2


def test_hover_holds_altitude_within_5_cm():
    v = hovering(modes=C.POS_Z | C.POS_XY)
    v.setpoint[:, C.SP_POS] = [0.0, 0.0, -3.0]
    z = []
    for _ in range(10000):
        v.step(1)
        z.append(v.pos[0, 2])
    assert np.max(np.abs(np.array(z) + 3.0)) < 0.05


def test_altitude_holds_during_a_horizontal_velocity_step():
    _, _, v = step_response(SHAPED, amplitude=2.0)
    assert abs(v.pos[0, 2] + 3.0) < 0.05


def path_with_turns(speed=1.5, leg=8.0, radius=3.0, dt=0.01, accel=1.0):
    """The §4.1 test path: accelerate from hover, then four legs joined by 90° turns.

    Yields (position, velocity, acceleration) in the horizontal plane (N, E).
    """
    p = np.zeros(2)
    psi = 0.0
    v = 0.0
    while v < speed:  # smooth start from hover
        v = min(speed, v + accel * dt)
        yield p.copy(), np.array([v, 0.0]), np.array([accel, 0.0])
        p[0] += v * dt
    for _ in range(4):
        for _ in range(round(leg / speed / dt)):
            d = np.array([math.cos(psi), math.sin(psi)])
            yield p.copy(), speed * d, np.zeros(2)
            p += speed * d * dt
        w = speed / radius
        for _ in range(round(math.pi / 2 / w / dt)):
            d = np.array([math.cos(psi), math.sin(psi)])
            n = np.array([-math.sin(psi), math.cos(psi)])
            yield p.copy(), speed * d, speed * w * n
            p += speed * d * dt
            psi += w * dt


def test_single_vehicle_trajectory_tracking_section_4_1():
    v = hovering(modes=C.POS_Z | C.POS_XY)
    v.setpoint[:, C.SP_POS] = [0.0, 0.0, -3.0]
    err, dz = [], []
    for p, vel, acc in path_with_turns():
        v.setpoint[0, 0:2] = p
        v.setpoint[0, 3:5] = vel
        v.setpoint[0, 6:8] = acc
        v.step(10)
        err.append(np.linalg.norm(v.pos[0, :2] - p))
        dz.append(abs(v.pos[0, 2] + 3.0))
    assert max(err) < 0.3
    assert max(dz) < 0.1  # paper Fig. 7: "so small that can be ignored"


def test_yaw_setpoint_and_yaw_rate():
    v = hovering()
    v.setpoint[:, C.SP_YAW] = math.radians(90)
    v.step(4000)
    assert v.euler()[0, 2] == pytest.approx(math.radians(90), abs=0.02)
    v.mode[:] |= C.YAW_RATE | C.RESET_REF
    v.setpoint[:, C.SP_YAW_RATE] = 0.5
    v.step(1000)
    v.step(2000)
    assert v.euler()[0, 2] == pytest.approx(math.radians(90) + 1.5, abs=0.1)


def test_absurd_velocity_is_bounded_by_tilt_and_throttle():
    cp = RAW
    v = hovering(cp)
    v.setpoint[:, 3] = 100.0
    tilt = []
    for _ in range(3000):
        v.step(1)
        roll, pitch, _ = v.euler()[0]
        tilt.append(math.acos(math.cos(roll) * math.cos(pitch)))
        assert np.all((v.throttle >= 0.0) & (v.throttle <= 1.0))
    assert max(tilt) <= cp.tilt_max + math.radians(3)
    assert abs(v.pos[0, 2] + 3.0) < 0.5


def test_disarmed_motors_stop_and_idle_spins():
    v = hovering()
    v.mode[:] = 0
    v.step(1)
    assert np.all(v.throttle == 0.0)
    v.mode[:] = C.ARMED
    v.step(1)
    assert np.allclose(v.throttle, SHAPED.idle_throttle)


def test_position_setpoint_is_reached_without_overshoot():
    v = hovering(RAW, modes=C.POS_Z | C.POS_XY)
    v.setpoint[:, C.SP_POS] = [5.0, -3.0, -6.0]
    track = []
    for _ in range(12000):
        v.step(1)
        track.append(v.pos[0].copy())
    track = np.array(track)
    assert np.allclose(track[-1], [5.0, -3.0, -6.0], atol=0.05)
    assert track[:, 0].max() < 5.25 and track[:, 2].min() > -6.25


def test_vehicles_are_independent_in_a_batch():
    v = hovering(n=3)
    v.setpoint[1, 3] = 1.0
    v.step(2000)
    assert abs(v.vel[1, 0] - 1.0) < 0.05
    assert np.allclose(v.vel[[0, 2]], 0.0, atol=1e-9)
