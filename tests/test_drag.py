"""The drag estimate (gcs/drag.py): from a vehicle's lean at speed, on its own clock."""

import math

import numpy as np
import pytest

from gcs import formation as law
from gcs.drag import DragEstimate, G, feedforward, specific_force
from mission.model import Formation


def attitude_for(force: np.ndarray, yaw: float = 0.0) -> tuple[float, float, float]:
    """Roll, pitch and yaw of a vehicle whose thrust gives this horizontal specific force."""
    # rotate the force into the yaw frame: forward (pitch down) and right (roll right)
    c, s = math.cos(yaw), math.sin(yaw)
    fwd = c * force[0] + s * force[1]
    right = -s * force[0] + c * force[1]
    pitch = -math.atan2(fwd, G)
    roll = math.atan2(right * math.cos(pitch), G)
    return roll, pitch, yaw


@pytest.mark.parametrize("yaw", [0.0, 1.0, -2.5])
def test_specific_force_inverts_the_lean(yaw):
    force = np.array([1.2, -0.7])
    assert specific_force(*attitude_for(force, yaw)) == pytest.approx(force, abs=1e-9)


def fly(
    est: DragEstimate,
    k: float,
    wind: np.ndarray,
    course: float,
    speed: float,
    t0: float,
    seconds: float,
    rate: float = 20.0,
    turn: float = 0.0,
) -> float:
    """Feed samples of a vehicle with drag k in ``wind``, flying at ``speed`` on ``course``
    (turning at ``turn`` rad/s); returns the time reached."""
    t = t0
    for _ in range(int(seconds * rate)):
        psi = course + turn * (t - t0)
        vel = speed * np.array([math.cos(psi), math.sin(psi)])
        acc = turn * speed * np.array([-math.sin(psi), math.cos(psi)])
        force = acc + k * (vel - wind)
        est.attitude(t, *attitude_for(force, yaw=0.3))
        est.velocity(t, vel)
        t += 1.0 / rate
    return t


@pytest.mark.parametrize("k", [0.15, 0.5, 1.0])
def test_drag_is_learnt_in_calm_air(k):
    est = DragEstimate()
    fly(est, k, np.zeros(2), 0.4, 2.0, 0.0, 10.0)
    assert est.k == pytest.approx(k, rel=0.05)


def test_wind_is_told_from_drag_once_the_course_changes():
    est = DragEstimate()
    wind = np.array([3.0, 1.0])
    t = fly(est, 0.8, wind, 0.0, 2.0, 0.0, 20.0, turn=0.3)
    t = fly(est, 0.8, wind, 1.0, 2.5, t, 20.0, turn=-0.2)
    assert est.k == pytest.approx(0.8, rel=0.1)


def test_hovering_teaches_nothing_and_the_ground_breaks_windows():
    est = DragEstimate()
    fly(est, 1.0, np.zeros(2), 0.0, 0.0, 0.0, 20.0)
    assert est.k == 0.0
    learnt = est.samples
    for k in range(40):
        est.attitude(20.0 + 0.05 * k, 0.0, -0.2, 0.0)
        est.velocity(20.0 + 0.05 * k, np.array([2.0, 0.0]), flying=False)
    assert est.samples == learnt and est.k == 0.0


def test_non_finite_and_steep_samples_are_ignored():
    est = DragEstimate()
    est.attitude(0.0, math.nan, 0.0, 0.0)
    est.attitude(0.1, 0.0, -1.2, 0.0)  # 69 degrees: not the model's regime
    est.velocity(0.2, np.array([math.nan, 0.0]))
    assert est.samples == 0 and est.k == 0.0


def test_drag_is_fed_forward_on_the_commanded_velocity():
    """What the GCS sends a PX4 follower: the law's acceleration plus drag x velocity."""
    slots = np.array([[-2.0, -2.0, 0.0], [-2.0, 2.0, 0.0], [-4.0, -4.0, 0.0], [-4.0, 4.0, 0.0]])
    lp = np.array([0.0, 0.0, -3.0])
    lv = np.array([2.0, 0.0, 0.0])
    f = law.Followers(lp + slots, np.tile(lv, (4, 1)), slots, np.ones(4, bool))
    cmd, _ = law.step(Formation(), law.LawState(), law.Leader(0.0, lp, lv, 0.0), f)
    drag = np.array([0.0, 0.5, 1.0, 2.0])
    acc = feedforward(cmd.acc, cmd.vel, drag)
    assert np.allclose(acc[:, 0], drag * cmd.vel[:, 0])
    assert np.allclose(acc[:, 1], 0.0)
    assert np.array_equal(acc[:, 2], cmd.acc[:, 2])
