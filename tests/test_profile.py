"""The scripted leader profile (mission/profile.py): closed forms of its motion and course rate."""

import math

import numpy as np
import pytest

from mission.model import Leader, Segment
from mission.profile import LeaderProfile


def profile(*segments: Segment) -> LeaderProfile:
    return LeaderProfile(Leader(segments=segments))


def test_a_turn_rotates_the_velocity_at_its_rate():
    p = profile(
        Segment("constant", 2.0, velocity=(2.0, 0.0)),
        Segment("turn", 10.0, rate=math.radians(12)),
    )
    for t in (3.0, 6.0, 11.0):
        c = p.at(t)
        angle = math.radians(12) * (t - 2.0)
        assert c.vel == pytest.approx(2.0 * np.array([math.cos(angle), math.sin(angle)]))
        assert p.course_rate(t) == pytest.approx(math.radians(12))
    assert p.course_rate(1.0) == 0.0


def test_course_rate_of_a_lateral_acceleration():
    p = profile(
        Segment("constant", 1.0, velocity=(2.0, 0.0)), Segment("accelerate", 4.0, accel=(0.0, 0.5))
    )
    c = p.at(3.0)
    assert p.course_rate(3.0) == pytest.approx(
        (c.vel[0] * c.acc[1] - c.vel[1] * c.acc[0]) / float(c.vel @ c.vel)
    )


def test_smoothed_course_rate_keeps_a_ramp_and_spreads_a_step():
    """The centred average leaves a linearly changing rate as it is and turns a step (a turn
    entered at once) into a ramp across the entry, half before and half after."""
    w = math.radians(12)
    ramped = profile(
        Segment("constant", 2.0, velocity=(2.0, 0.0)), Segment("turn", 10.0, rate=w, ramp=2.0)
    )
    for t in (2.7, 3.0, 3.3, 6.0):
        rate, accel = ramped.smoothed_course_rate(t, 0.3)
        assert rate == pytest.approx(ramped.course_rate(t), abs=1e-9)
        expected_accel = w / 2.0 if t < 4.0 else 0.0
        assert accel == pytest.approx(expected_accel, abs=1e-9)
    stepped = profile(Segment("constant", 2.0, velocity=(2.0, 0.0)), Segment("turn", 10.0, rate=w))
    assert stepped.smoothed_course_rate(2.0, 0.3)[0] == pytest.approx(w / 2, rel=0.1)
    assert stepped.smoothed_course_rate(1.6, 0.3) == (0.0, 0.0)
    assert stepped.smoothed_course_rate(2.4, 0.3)[0] == pytest.approx(w)
    assert stepped.smoothed_course_rate(2.0, 0.3)[1] == pytest.approx(w / 0.6)
    assert stepped.smoothed_course_rate(5.0, 0.0) == (pytest.approx(w), 0.0)
