"""The formation law (gcs/formation.py) against closed forms and invariants."""

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gcs import formation as law
from gcs.formation import Followers, FormationInputError, LawState, Leader
from mission.model import Formation, Gains

#: the law without the prediction (lead_time's own tests say what it adds)
P = Formation(lead_time=0.0)
#: the paper's law: the course followed at once (no rate limit, no filter)
FREE = replace(P, course_max_rate=100.0, course_tau=0.0)
SLOTS = np.array([[-1.0, -1.0, 0.0], [-2.0, -2.0, 0.0], [-1.0, 1.0, 0.0], [-2.0, 2.0, 0.0]])


def on_slots(leader_pos, course, slots=SLOTS):
    """Follower positions exactly on their slots for a leader at leader_pos with this course."""
    r = law.rotation(course)
    pos = np.empty((len(slots), 3))
    pos[:, :2] = leader_pos[:2] + slots[:, :2] @ r.T
    pos[:, 2] = leader_pos[2] + slots[:, 2]
    return pos


def followers(pos, vel=None, slots=SLOTS, fresh=True):
    n = len(slots)
    vel = np.zeros((n, 3)) if vel is None else vel
    return Followers(pos, vel, slots, np.full(n, fresh))


def run_steady_turn(speed, radius, seconds=20.0, rate_hz=20.0, params=FREE):
    """A leader on a right turn (clockwise seen from above); followers kept on their slots."""
    omega = speed / radius
    state = LawState()
    cmd = None
    for k in range(int(seconds * rate_hz) + 1):
        t = k / rate_hz
        psi = omega * t
        lp = np.array([radius * math.sin(psi), radius * (1 - math.cos(psi)), -3.0])
        lv = np.array([speed * math.cos(psi), speed * math.sin(psi), 0.0])
        f = followers(on_slots(lp, psi))
        cmd, state = law.step(params, state, Leader(t, lp, lv, psi), f)
    return cmd, state, omega


def test_an_old_leader_sample_is_turned_on_to_the_cycle_instant():
    """A sample taken ``age`` before the cycle (a stalled link): the law brings it along the
    leader's arc to the cycle instant, position and course, so the slots and errors are
    those of one instant, not of a leader ``age`` behind on its turn."""
    speed, radius, age = 2.0, 10.0, 0.7
    _, state, omega = run_steady_turn(speed, radius)
    t = state.t
    psi = omega * t
    lp = np.array([radius * math.sin(psi), radius * (1 - math.cos(psi)), -3.0])
    lv = np.array([speed * math.cos(psi), speed * math.sin(psi), 0.0])
    later = omega * (t + age)
    now_pos = np.array([radius * math.sin(later), radius * (1 - math.cos(later)), -3.0])
    f = followers(on_slots(now_pos, later))
    cmd, after = law.step(FREE, state, Leader(t, lp, lv, psi, age=age), f)
    assert np.allclose(cmd.leader_pos, now_pos, atol=1e-9)
    assert cmd.course == pytest.approx(law.wrap(later), abs=1e-9)
    assert np.allclose(cmd.slot_pos, on_slots(now_pos, later), atol=1e-9)
    assert np.allclose(cmd.error, 0.0, atol=1e-9)
    assert after.course == pytest.approx(state.course)  # the state stays at the sample's
    with pytest.raises(FormationInputError):
        law.step(FREE, state, Leader(t, lp, lv, psi, age=-0.1), f)


def test_zero_error_command_is_the_feedforward():
    lv = np.array([2.0, 0.5, 0.0])
    lp = np.array([10.0, 5.0, -3.0])
    course = math.atan2(lv[1], lv[0])
    state = LawState()
    for k in range(3):
        t = 0.05 * k
        cmd, state = law.step(
            P, state, Leader(t, lp + lv * t, lv, course), followers(on_slots(lp + lv * t, course))
        )
    assert np.allclose(cmd.error, 0.0, atol=1e-12)
    assert np.allclose(cmd.vel, lv, atol=1e-12)  # straight flight: dp*/dt = v_L
    assert np.allclose(cmd.acc, 0.0, atol=1e-12)


@pytest.mark.parametrize(("speed", "radius"), [(2.0, 10.0), (1.5, 5.0), (3.0, 30.0), (1.2, 1.5)])
def test_steady_right_turn_matches_the_closed_form(speed, radius):
    cmd, state, omega = run_steady_turn(speed, radius)
    assert state.course_rate == pytest.approx(omega, rel=1e-9)
    f, r = SLOTS[:, 0], SLOTS[:, 1]
    expected = speed * np.sqrt((1 - r / radius) ** 2 + (f / radius) ** 2)
    got = np.linalg.norm(cmd.vel[:, :2], axis=1)
    assert np.allclose(got, expected, rtol=1e-9)
    if radius > 2 * np.abs(r).max():
        # the outer (left, r < 0) followers are faster than the leader, the inner slower (Fig. 11)
        assert np.all(got[r < 0] > speed) and np.all(got[r > 0] < speed)


def test_inner_follower_reverses_in_a_tight_turn():
    slots = np.array([[0.0, 3.0, 0.0]])  # 3 m right of a leader turning right on a 2 m radius
    speed, radius = 1.5, 2.0
    omega = speed / radius
    state = LawState()
    for k in range(401):
        t = k / 20
        psi = omega * t
        lp = np.array([radius * math.sin(psi), radius * (1 - math.cos(psi)), -3.0])
        lv = np.array([speed * math.cos(psi), speed * math.sin(psi), 0.0])
        cmd, state = law.step(
            P, state, Leader(t, lp, lv, psi), followers(on_slots(lp, psi, slots), slots=slots)
        )
    along = cmd.vel[0, :2] @ lv[:2] / speed
    assert along < 0  # moves backwards along the leader's course
    assert np.linalg.norm(cmd.vel[0, :2]) == pytest.approx(speed * abs(1 - 3 / radius), rel=1e-9)


def test_turn_acceleration_feedforward_is_centripetal():
    speed, radius = 2.0, 10.0
    cmd, _, omega = run_steady_turn(speed, radius, seconds=30)
    # slot acceleration magnitude ω²·|distance from the turn centre|
    f, r = SLOTS[:, 0], SLOTS[:, 1]
    expected = omega**2 * np.sqrt((radius - r) ** 2 + f**2)
    assert np.allclose(np.linalg.norm(cmd.acc[:, :2], axis=1), expected, rtol=0.02)


def test_error_is_in_the_leader_frame():
    lp = np.array([0.0, 0.0, -3.0])
    lv = np.array([0.0, 2.0, 0.0])  # flying east: forward = east, right = south
    pos = on_slots(lp, math.pi / 2)
    pos[0, :2] += [0.0, -0.5]  # 0.5 m west of its slot: slot is 0.5 m ahead
    pos[1, :2] += [0.3, 0.0]  # 0.3 m north of its slot: slot is 0.3 m to the right
    cmd, _ = law.step(P, LawState(), Leader(0.0, lp, lv, math.pi / 2), followers(pos))
    assert cmd.error[0] == pytest.approx([0.5, 0.0], abs=1e-12)
    assert cmd.error[1] == pytest.approx([0.0, 0.3], abs=1e-12)


def scene(data):
    rng = np.random.default_rng(data)
    lp = rng.uniform(-50, 50, 3)
    lv = np.append(rng.uniform(-4, 4, 2), rng.uniform(-0.5, 0.5))
    pos = on_slots(lp, math.atan2(lv[1], lv[0])) + rng.normal(0, 2, (4, 3))
    vel = rng.normal(0, 1, (4, 3))
    return lp, lv, pos, vel


def rot3(theta):
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def run_scene(lp, lv, pos, vel, yaw, steps=5):
    state = LawState()
    out = []
    for k in range(steps):
        t = 0.05 * k
        cmd, state = law.step(
            P, state, Leader(t, lp + lv * t, lv, yaw), followers(pos + vel * t, vel)
        )
        out.append(cmd)
    return out


@settings(max_examples=60, deadline=None)
@given(
    st.integers(0, 2**32 - 1),
    st.floats(-math.pi, math.pi),
    st.floats(-1e3, 1e3),
    st.floats(-1e3, 1e3),
)
def test_rotation_and_translation_invariance(seed, theta, dx, dy):
    lp, lv, pos, vel = scene(seed)
    yaw = 0.3
    base = run_scene(lp, lv, pos, vel, yaw)
    rm = rot3(theta)
    shift = np.array([dx, dy, 0.0])
    moved = run_scene(rm @ lp + shift, rm @ lv, pos @ rm.T + shift, vel @ rm.T, yaw + theta)
    for a, b in zip(base, moved, strict=True):
        assert np.allclose(b.vel, a.vel @ rm.T, atol=1e-7)
        assert np.allclose(b.acc, a.acc @ rm.T, atol=1e-7)
        assert np.allclose(b.error, a.error, atol=1e-7)


def test_speed_is_saturated_and_acceleration_limited():
    lp = np.array([0.0, 0.0, -3.0])
    lv = np.zeros(3)
    pos = on_slots(lp, 0.0) + np.array([100.0, 0.0, 0.0])
    state = LawState()
    prev = np.zeros((4, 3))
    for k in range(200):
        cmd, state = law.step(P, state, Leader(0.05 * k, lp, lv, 0.0), followers(pos))
        horizontal = np.linalg.norm(cmd.vel[:, :2], axis=1)
        assert np.all(horizontal <= P.max_speed + 1e-9)
        if k:
            assert np.all(
                np.linalg.norm(cmd.vel[:, :2] - prev[:, :2], axis=1) <= P.max_accel * 0.05 + 1e-9
            )
        prev = cmd.vel
    assert np.allclose(horizontal, P.max_speed)
    assert np.all(cmd.saturated)


def test_anti_windup_integrator_does_not_grow_while_saturated():
    lp = np.array([0.0, 0.0, -3.0])
    pos = on_slots(lp, 0.0) + np.array([50.0, 0.0, 0.0])
    state = LawState()
    for k in range(400):
        _, state = law.step(P, state, Leader(0.05 * k, lp, np.zeros(3), 0.0), followers(pos))
    assert np.all(np.abs(state.integral) < 1e-9)


def test_integrator_is_bounded():
    p = replace(
        P, forward=Gains(0.05, 0.5), lateral=Gains(0.05, 0.5), max_speed=50.0, max_accel=50.0
    )
    lp = np.array([0.0, 0.0, -3.0])
    pos = on_slots(lp, 0.0) + np.array([0.4, 0.0, 0.0])  # within integrator_zone
    state = LawState()
    for k in range(2000):
        _, state = law.step(p, state, Leader(0.05 * k, lp, np.zeros(3), 0.0), followers(pos))
    assert np.allclose(np.abs(state.integral[:, 0]), p.integrator_limit)


def test_integration_only_near_the_slot_but_unwinding_anywhere():
    """Forming from far away winds nothing up; an integral held when the error grows
    beyond the zone still unwinds (integrates where that reduces it)."""
    p = replace(P, max_accel=1e3)  # no saturation to stop the integration
    lp = np.array([0.0, 0.0, -3.0])
    far = on_slots(lp, 0.0) - np.array([1.0, 0.0, 0.0])  # 1 m behind: error +1 m
    near = on_slots(lp, 0.0) - np.array([0.3, 0.0, 0.0])
    state = LawState()
    for k in range(100):
        _, state = law.step(p, state, Leader(0.05 * k, lp, np.zeros(3), 0.0), followers(far))
    assert np.all(state.integral == 0.0)
    for k in range(100, 200):
        _, state = law.step(p, state, Leader(0.05 * k, lp, np.zeros(3), 0.0), followers(near))
    held = state.integral.copy()
    assert np.all(held[:, 0] > 1.0)
    ahead = on_slots(lp, 0.0) + np.array([1.0, 0.0, 0.0])  # overshot: error -1 m
    _, state = law.step(p, state, Leader(10.0, lp, np.zeros(3), 0.0), followers(ahead))
    assert np.allclose(state.integral[:, 0], held[:, 0] - 0.05)


@pytest.mark.parametrize("dist", [0.2, 1.0, 4.0, 20.0])
def test_approach_speed_lets_a_lagging_vehicle_stop(dist):
    """Far from its slot a follower closes no faster than v with d = v τ + v²/2a: a vehicle
    that reacts after τ and brakes at a stops on its slot."""
    p = replace(P, max_accel=1e3, max_speed=1e3)
    lp = np.array([0.0, 0.0, -3.0])
    pos = on_slots(lp, 0.0) + np.array([dist, 0.0, 0.0])
    cmd, _ = law.step(p, LawState(), Leader(0.0, lp, np.zeros(3), 0.0), followers(pos))
    a, tau = p.approach_accel, p.response_time
    speed = np.linalg.norm(cmd.vel[:, :2], axis=1)
    limit = math.sqrt((a * tau) ** 2 + 2 * a * dist) - a * tau
    assert np.all(speed <= limit + 1e-9)
    assert np.allclose(speed, min(limit, p.forward.kp * dist))
    assert speed[0] * tau + speed[0] ** 2 / (2 * a) <= dist + 1e-9


def test_approach_speed_counts_the_lead_in_the_reaction():
    """With the state taken lead_time ahead, the cap's reaction time is response_time less
    that: a follower at rest far from its slot closes at v with d = v (τ − lead) + v²/2a."""
    p = replace(P, max_accel=1e3, max_speed=1e3, lead_time=0.2)
    lp = np.array([0.0, 0.0, -3.0])
    pos = on_slots(lp, 0.0) + np.array([3.0, 0.0, 0.0])
    cmd, _ = law.step(p, LawState(), Leader(0.0, lp, np.zeros(3), 0.0), followers(pos))
    a, tau = p.approach_accel, p.response_time - p.lead_time
    limit = math.sqrt((a * tau) ** 2 + 2 * a * 3.0) - a * tau
    assert np.allclose(np.linalg.norm(cmd.vel[:, :2], axis=1), limit)


def _approach(p: Formation, lag: float) -> tuple[float, float]:
    """A follower 3 m behind its slot (leader hovering), flown by a vehicle whose velocity
    follows its command as a first-order lag of ``lag`` s, accelerating at most 2.5 m/s²:
    (how far it overshoots its slot, m; when it first came within 0.3 m of it, s)."""
    lp = np.array([0.0, 0.0, -3.0])
    slots = np.array([[-2.0, 0.0, 0.0]])
    pos, vel = np.array([[-5.0, 0.0, -3.0]]), np.zeros((1, 3))
    state, dt, worst, reached = LawState(), 0.05, 0.0, math.inf
    for k in range(300):
        f = Followers(pos.copy(), vel.copy(), slots, np.array([True]))
        cmd, state = law.step(p, state, Leader(k * dt, lp, np.zeros(3), 0.0), f)
        dv = (cmd.vel - vel) * dt / lag
        dv *= min(1.0, 2.5 * dt / max(np.linalg.norm(dv[0, :2]), 1e-12))
        vel, pos = vel + dv, pos + (vel + dv) * dt
        ahead = pos[0, 0] + 2.0
        reached = min(reached, k * dt) if ahead > -0.3 else reached
        worst = max(worst, ahead)
    return worst, reached


def test_the_lead_damps_a_lagging_follower_as_it_arrives():
    """The default lead_time adds e' = (v_slot − v) τ to the error: a vehicle whose
    velocity lags its command by 0.6 s (ArduCopter's takes about 0.9 s to 63 %) arrives
    as soon as without it, and overshoots its slot by much less (the formation's first
    leg on real ArduCopter: 0.25 m over, 0.077 m RMS without it)."""
    undamped, reached0 = _approach(P, 0.6)
    damped, reached = _approach(Formation(), 0.6)
    assert Formation().lead_time > 0.0
    assert undamped > 0.15
    assert damped < 0.12
    assert abs(reached - reached0) <= 0.1


def test_a_plan_is_fed_forward_instead_of_the_measured_leader():
    """A scripted leader's commanded motion (the plan) is what the followers are sent, so
    they lag their commands as the leader lags its own; errors still come from telemetry."""
    lp = np.array([0.0, 0.0, -3.0])
    lagging = np.array([1.0, 0.0, 0.0])  # the leader has not reached its commanded 2 m/s yet
    plan = law.LeaderPlan(np.array([2.0, 0.0, 0.0]), np.array([0.5, 0.0, 0.0]), 0.2, 0.1)
    f = followers(on_slots(lp, 0.0))
    cmd, _ = law.step(FREE, LawState(), Leader(0.0, lp, lagging, 0.0), f, plan)
    r = law.rotation(0.0)
    rj = SLOTS[:, :2] @ (r @ law.J).T
    assert np.allclose(cmd.vel[:, :2], plan.vel[:2] + 0.2 * rj)
    expected_acc = plan.acc[:2] + 0.1 * rj - 0.04 * (SLOTS[:, :2] @ r.T)
    assert np.allclose(cmd.acc[:, :2], expected_acc)
    assert np.allclose(cmd.error, 0.0)
    measured, _ = law.step(FREE, LawState(), Leader(0.0, lp, lagging, 0.0), f)
    assert np.allclose(measured.vel[:, :2], lagging[:2])


def test_integrator_resets_when_a_follower_rejoins():
    lp = np.array([0.0, 0.0, -3.0])
    pos = on_slots(lp, 0.0) + np.array([0.4, 0.0, 0.0])
    state = LawState()
    for k in range(100):
        _, state = law.step(P, state, Leader(0.05 * k, lp, np.zeros(3), 0.0), followers(pos))
    assert np.all(np.abs(state.integral[:, 0]) > 0.1)
    gone = Followers(pos, np.zeros((4, 3)), SLOTS, np.array([True, False, True, True]))
    cmd, state = law.step(P, state, Leader(5.0, lp, np.zeros(3), 0.0), gone)
    assert not cmd.valid[1] and np.all(cmd.vel[1] == 0.0)
    cmd, state = law.step(P, state, Leader(5.05, lp, np.zeros(3), 0.0), followers(pos))
    assert abs(state.integral[1, 0]) <= 0.4 * 0.05  # reset: at most one step's worth
    assert abs(state.integral[0, 0]) > 0.1


def test_a_coasting_follower_flies_its_slots_motion_without_correction():
    """A follower whose telemetry only just stopped (``coasting``) is given its slot's
    motion, v_L + ψ̇ R J s_i, whatever its last position said (in a turn an outer slot
    goes faster than the leader)."""
    speed, radius = 2.0, 10.0
    _, state, omega = run_steady_turn(speed, radius, seconds=5.0)
    t = 5.0 + 0.05
    psi = omega * t
    lp = np.array([radius * math.sin(psi), radius * (1 - math.cos(psi)), -3.0])
    lv = np.array([speed * math.cos(psi), speed * math.sin(psi), 0.0])
    pos = on_slots(lp, psi)
    pos[1] += [3.0, -2.0, 0.0]  # where it last said it was: no correction towards the slot
    fresh = np.array([True, False, True, True])
    coasting = np.array([False, True, False, False])
    cmd, _ = law.step(
        FREE,
        state,
        Leader(t, lp, lv, psi),
        Followers(pos, np.zeros((4, 3)), SLOTS, fresh, coasting),
    )
    r = law.rotation(cmd.course)
    slot_motion = lv[:2] + cmd.course_rate * (SLOTS[1, :2] @ (r @ law.J).T)
    assert cmd.valid[1] and not cmd.saturated[1]
    np.testing.assert_allclose(cmd.vel[1, :2], slot_motion, atol=1e-9)
    assert cmd.vel[1, 2] == pytest.approx(lv[2])
    assert np.hypot(*cmd.vel[1, :2]) > speed  # the outer slot of a right turn (left)
    # not coasting: no command at all
    cmd, _ = law.step(
        FREE, state, Leader(t, lp, lv, psi), Followers(pos, np.zeros((4, 3)), SLOTS, fresh)
    )
    assert not cmd.valid[1] and np.all(cmd.vel[1] == 0.0)


def fly_lagging_followers(p, shortfall, start_offset=(0.0, 0.0), seconds=30.0, lag=0.5):
    """Followers that fly their command through a first-order lag of ``lag`` s, short by
    ``shortfall`` (NED m/s; a wind their own velocity loop cannot hold off without an
    integrator), behind a leader flying north at 2 m/s; 20 Hz. Returns the last command,
    the law state and the largest |bias| seen."""
    rate = 20.0
    dt = 1.0 / rate
    lv = np.array([2.0, 0.0, 0.0])
    pos = on_slots(np.array([0.0, 0.0, -3.0]), 0.0) + np.array([*start_offset, 0.0])
    vel = np.tile(lv, (len(SLOTS), 1))
    short = np.array([*shortfall, 0.0])
    state, biggest, cmd = LawState(), 0.0, None
    for k in range(int(seconds * rate)):
        t = k * dt
        lp = np.array([2.0 * t, 0.0, -3.0])
        cmd, state = law.step(p, state, Leader(t, lp, lv, 0.0), followers(pos, vel.copy()))
        if state.vel_bias is not None:
            biggest = max(biggest, float(np.max(np.hypot(*state.vel_bias.T))))
        for _ in range(10):  # the vehicles, at 200 Hz
            vel += (cmd.vel - short - vel) * (dt / 10) / lag
            pos += vel * dt / 10
    return cmd, state, biggest


def test_the_velocity_integrator_holds_off_a_wind_the_vehicles_cannot():
    """A vehicle with no velocity integrator of its own falls short of its command by what
    the wind's drag takes (here 1.5 m/s across): the law's own integral (0.2 m/s at most)
    leaves it far off its slot; ``velocity_integrator`` learns the shortfall and adds it."""
    short = (0.0, 1.5)
    cmd, _, _ = fly_lagging_followers(P, short)
    assert np.all(np.abs(cmd.error[:, 1]) > 0.5)  # without it: metres... at least 0.5 m
    on = replace(P, velocity_integrator=0.5)
    cmd, state, _ = fly_lagging_followers(on, short)
    assert np.all(np.hypot(*cmd.error.T) < 0.02), cmd.error
    assert np.allclose(state.vel_bias, short, atol=0.02)


def test_the_velocity_integrator_takes_a_vehicles_lag_for_no_shortfall():
    """Closing 3 m on its slot, a vehicle lags its command as ``velocity_lag`` says: that is
    not a shortfall, and nothing is learnt (a step's lag integrated would be an overshoot)."""
    on = replace(P, velocity_integrator=0.5)
    cmd, _, biggest = fly_lagging_followers(on, (0.0, 0.0), start_offset=(-3.0, 2.0))
    assert biggest < 0.05, biggest
    assert np.all(np.hypot(*cmd.error.T) < 0.01)


def test_the_velocity_integrator_is_bounded_and_starts_afresh_on_rejoining():
    on = replace(P, velocity_integrator=2.0, velocity_integrator_limit=1.0)
    _, state, biggest = fly_lagging_followers(on, (3.0, 4.0), seconds=20.0)
    assert biggest <= 1.0 + 1e-9
    assert np.allclose(np.hypot(*state.vel_bias.T), 1.0)
    t = state.t + 0.05
    lp = np.array([2.0 * t, 0.0, -3.0])
    pos = on_slots(lp, 0.0)
    gone = Followers(pos, np.zeros((4, 3)), SLOTS, np.array([True, False, True, True]))
    _, state = law.step(on, state, Leader(t, lp, np.array([2.0, 0, 0]), 0.0), gone)
    _, state = law.step(on, state, Leader(t + 0.05, lp, np.array([2.0, 0, 0]), 0.0),
                        followers(pos))  # fmt: skip
    assert np.allclose(state.vel_bias[1], 0.0)
    assert np.allclose(np.hypot(*state.vel_bias[0]), 1.0)


def test_a_command_overridden_after_the_law_teaches_the_velocity_integrator_nothing():
    """The safety filter sent follower 1 another command: it flew that, not the law's, so
    the step's shortfall is not learnt and the model of it starts again from its velocity;
    the others keep what they learnt."""
    on = replace(P, velocity_integrator=0.5)
    _, before, _ = fly_lagging_followers(on, (0.0, 1.0), seconds=5.0)
    t = before.t + 0.05
    lp = np.array([2.0 * t, 0.0, -3.0])
    vel = np.tile([1.0, 0.5, 0.0], (4, 1))
    _, after = law.step(on, before, Leader(t, lp, np.array([2.0, 0, 0]), 0.0),
                        followers(on_slots(lp, 0.0), vel))  # fmt: skip
    which = np.array([False, True, False, False])
    fixed = law.overridden(after, before, which, vel)
    assert np.array_equal(fixed.vel_bias[1], before.vel_bias[1])
    assert np.array_equal(fixed.vel_expected[1], vel[1, :2])
    assert np.array_equal(fixed.vel_bias[[0, 2, 3]], after.vel_bias[[0, 2, 3]])
    assert not np.array_equal(after.vel_bias[1], before.vel_bias[1])  # it would have learnt
    assert law.overridden(after, before, np.zeros(4, bool), vel) is after


def test_the_velocity_integrator_off_adds_nothing_whatever_its_state_holds():
    """Off (the default), the commands are the law's bit for bit, even from a state that
    holds a learnt shortfall (an integrator switched off)."""
    lp = np.array([0.0, 0.0, -3.0])
    pos = on_slots(lp, 0.0) + np.array([0.3, -0.2, 0.1])
    vel = np.tile([0.2, -0.0, 0.0], (4, 1))
    a = b = LawState()
    for k in range(50):
        leader = Leader(0.05 * k, lp + np.array([0.1 * k, 0, 0]), np.array([2.0, 0, 0]), 0.0)
        ca, a = law.step(P, a, leader, followers(pos, vel))
        b = replace(b, vel_bias=np.ones((4, 2)))
        cb, b = law.step(P, b, leader, followers(pos, vel))
        assert ca.vel.tobytes() == cb.vel.tobytes()


def test_course_is_frozen_at_low_speed_with_hysteresis():
    P = FREE
    lp = np.array([0.0, 0.0, -3.0])
    rng = np.random.default_rng(1)
    state = LawState()
    yaw = 0.7
    t = 0.0
    for _ in range(200):  # hovering leader, noisy velocity: the course must not move
        lv = np.append(rng.normal(0, 0.2, 2), 0.0)
        cmd, state = law.step(P, state, Leader(t, lp, lv, yaw), followers(on_slots(lp, yaw)))
        t += 0.05
        assert cmd.course == pytest.approx(yaw)
        assert cmd.course_rate == 0.0

    def hold(vel, steps=20):
        nonlocal state, t
        for _ in range(steps):
            cmd, state = law.step(P, state, Leader(t, lp, np.array(vel), yaw),
                                  followers(on_slots(lp, yaw)))  # fmt: skip
            t += 0.05
        return cmd.course

    # one sample above the trust speed does not make it trusted (the speed is filtered) ...
    assert hold([0.0, 1.5, 0.0], steps=1) == pytest.approx(yaw)
    assert hold([0.0, 0.2, 0.0]) == pytest.approx(yaw)
    # ... nor do speeds between the thresholds, held ...
    assert hold([0.0, 0.8, 0.0]) == pytest.approx(yaw)
    # ... above the trust speed it follows the velocity ...
    assert hold([0.0, 1.2, 0.0]) == pytest.approx(math.pi / 2)
    # ... and stays trusted down to the freeze speed
    assert hold([0.6, 0.0, 0.0]) == pytest.approx(0.0)
    # ... below which it is frozen
    assert hold([0.3, 0.0, 0.0]) == pytest.approx(0.0)
    assert hold([0.0, 0.4, 0.0]) == pytest.approx(0.0)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_leader_is_refused(bad):
    lp = np.array([0.0, bad, -3.0])
    with pytest.raises(FormationInputError, match="not finite"):
        law.step(
            P, LawState(), Leader(0.0, lp, np.zeros(3), 0.0), followers(on_slots(np.zeros(3), 0.0))
        )
    with pytest.raises(FormationInputError, match="not finite"):
        law.step(
            P,
            LawState(),
            Leader(bad, np.zeros(3), np.zeros(3), 0.0),
            followers(on_slots(np.zeros(3), 0.0)),
        )


def test_non_finite_follower_gets_no_command():
    pos = on_slots(np.zeros(3), 0.0)
    pos[2, 0] = math.nan
    cmd, _ = law.step(P, LawState(), Leader(0.0, np.zeros(3), np.zeros(3), 0.0), followers(pos))
    assert list(cmd.valid) == [True, True, False, True]
    assert np.all(cmd.vel[2] == 0.0) and np.all(np.isfinite(cmd.vel))


def test_time_going_backwards_is_refused():
    state = LawState()
    _, state = law.step(
        P, state, Leader(1.0, np.zeros(3), np.zeros(3), 0.0), followers(on_slots(np.zeros(3), 0.0))
    )
    with pytest.raises(FormationInputError, match="backwards"):
        law.step(
            P,
            state,
            Leader(0.5, np.zeros(3), np.zeros(3), 0.0),
            followers(on_slots(np.zeros(3), 0.0)),
        )


def test_same_input_gives_the_same_output():
    lp, lv, pos, vel = scene(7)
    a = run_scene(lp, lv, pos, vel, 0.1, steps=20)
    b = run_scene(lp, lv, pos, vel, 0.1, steps=20)
    for x, y in zip(a, b, strict=True):
        assert np.array_equal(x.vel, y.vel) and np.array_equal(x.acc, y.acc)


def test_altitude_channel_and_yaw_modes():
    lp = np.array([0.0, 0.0, -3.0])
    slots = SLOTS.copy()
    slots[0, 2] = -1.0  # 1 m above the leader
    pos = on_slots(lp, 0.0, slots)
    pos[0, 2] = -3.0
    f = Followers(pos, np.zeros((4, 3)), slots, np.ones(4, bool))
    cmd, _ = law.step(P, LawState(), Leader(0.0, lp, np.array([0.0, 0.0, -0.2]), 0.0), f)
    assert cmd.vel[0, 2] == pytest.approx(P.vertical_kp * -1.0 - 0.2)
    assert cmd.vel[1, 2] == pytest.approx(-0.2)
    assert np.all(np.isnan(cmd.yaw))
    cmd, _ = law.step(replace(P, yaw="course"), LawState(), Leader(0.0, lp, np.zeros(3), 0.4), f)
    assert np.allclose(cmd.yaw, 0.4)


def test_lead_time_predicts_everyone_so_a_steady_formation_is_unchanged():
    lp = np.zeros(3)
    lv = np.array([2.0, 0.0, 0.0])
    pos = on_slots(lp, 0.0)
    vel = np.tile(lv, (4, 1))
    plain, _ = law.step(P, LawState(), Leader(0.0, lp, lv, 0.0), followers(pos, vel))
    ahead, _ = law.step(
        replace(P, lead_time=0.2), LawState(), Leader(0.0, lp, lv, 0.0), followers(pos, vel)
    )
    assert np.allclose(ahead.vel, plain.vel) and np.allclose(ahead.error, 0.0)
    # a follower standing still while the leader moves is further behind 0.2 s from now
    still, _ = law.step(
        replace(P, lead_time=0.2), LawState(), Leader(0.0, lp, lv, 0.0), followers(pos)
    )
    assert np.all(still.vel[:, 0] > plain.vel[:, 0])
    assert np.allclose(still.slot_pos, on_slots(lp, 0.0))  # figures: against the slot now


def test_the_formation_frame_turns_no_faster_than_its_limit():
    """A hand-flown leader reversing at once swings the slots at course_max_rate, not at once."""
    P = replace(Formation(), course_tau=0.0, lead_time=0.0)
    lp = np.array([0.0, 0.0, -3.0])
    state = LawState()
    cmd, state = law.step(
        P, state, Leader(0.0, lp, np.array([3.0, 0.0, 0.0]), 0.0), followers(on_slots(lp, 0.0))
    )
    courses = []
    for k in range(1, 120):
        leader = Leader(0.05 * k, lp, np.array([-3.0, 0.1, 0.0]), 0.0)  # flying back now
        cmd, state = law.step(P, state, leader, followers(on_slots(lp, cmd.course)))
        courses.append(cmd.course)
    steps = np.abs(np.diff(np.unwrap(courses)))
    assert steps.max() <= P.course_max_rate * 0.05 + 1e-12
    assert courses[-1] == pytest.approx(math.atan2(0.1, -3.0), abs=1e-9)  # got there
    assert abs(cmd.course_rate) < 0.05  # and stopped turning


def test_a_command_held_back_only_by_the_acceleration_limit_keeps_its_feedforward():
    """Noisy positions (0.1 m, sample to sample) make K_p e jump by more than max_accel
    allows in a cycle. That limit shapes the command; it must not also drop the slot's
    acceleration feedforward or stop the integrator (it did: in a turn the followers then
    slid 0.3 m outwards). Only a speed-saturated command is "saturated"."""
    rng = np.random.default_rng(5)
    speed, omega = 2.5, math.radians(12)
    state = LawState()
    limited = 0
    for k in range(200):
        t = 0.05 * k
        psi = omega * t
        lv = speed * np.array([math.cos(psi), math.sin(psi), 0.0])
        lp = np.array([0.0, 0.0, -3.0])
        plan = law.LeaderPlan(lv, np.zeros(3), omega, 0.0)
        pos = on_slots(lp, psi) + rng.normal(0.0, 0.1, (4, 3))
        before = None if state.last_cmd is None else state.last_cmd.copy()
        cmd, state = law.step(P, state, Leader(t, lp, lv, 0.0), followers(pos), plan)
        if before is not None:
            step = np.linalg.norm(cmd.vel[:, :2] - before, axis=1)
            limited += int(np.sum(step >= P.max_accel * 0.05 - 1e-9))
        if k > 0:
            assert not cmd.saturated.any()
            centripetal = -(omega**2) * (SLOTS[:, :2] @ law.rotation(psi).T)
            assert np.allclose(cmd.acc[:, :2], centripetal, atol=1e-9)
    assert limited > 50  # the limit did act


def test_the_first_trusted_direction_is_filtered_not_jumped_to():
    """A leader's velocity direction when it first reaches the trust speed is as noisy as
    any (PX4 SIH's EKF: 0.3 m/s at 1 m/s): the frame turns towards it over ``course_tau``
    like towards any later sample, not at once (which swung 3 m slots by 0.4 m)."""
    p = replace(P, course_tau=0.3, course_max_rate=10.0)  # the rate limit out of the way
    lp = np.array([0.0, 0.0, -3.0])
    state = LawState()
    t = 0.0
    _, state = law.step(p, state, Leader(t, lp, np.zeros(3), 0.0), followers(on_slots(lp, 0.0)))
    lv = 1.5 * np.array([math.cos(0.3), math.sin(0.3), 0.0])
    while not state.course_trusted:
        t += 0.02
        cmd, state = law.step(p, state, Leader(t, lp, lv, 0.0), followers(on_slots(lp, 0.0)))
    assert cmd.course == pytest.approx(0.3 * 0.02 / (0.3 + 0.02))
    for _ in range(100):
        t += 0.02
        cmd, state = law.step(p, state, Leader(t, lp, lv, 0.0), followers(on_slots(lp, 0.0)))
    assert cmd.course == pytest.approx(0.3, abs=0.01)  # the rate estimate overshoots a little


def test_the_course_filter_follows_a_turn_without_lag_and_smooths_a_noisy_velocity():
    """A leader in a steady right turn whose reported velocity direction is noisy (an EKF's,
    sample by sample): with the plan's course rate fed in, the course is the true one on
    average (no lag) and several times steadier than the raw direction."""
    rng = np.random.default_rng(3)
    speed, omega = 2.5, math.radians(12)
    state = LawState()
    errors, raw = [], []
    for k in range(600):
        t = 0.05 * k
        psi = omega * t
        noisy = psi + rng.normal(0.0, 0.1)
        lv = speed * np.array([math.cos(noisy), math.sin(noisy), 0.0])
        plan = law.LeaderPlan(speed * np.array([math.cos(psi), math.sin(psi), 0.0]),
                              np.zeros(3), omega, 0.0)  # fmt: skip
        lp = np.array([0.0, 0.0, -3.0])
        cmd, state = law.step(
            replace(P, course_tau=0.5), state, Leader(t, lp, lv, 0.0),
            followers(on_slots(lp, psi)), plan,
        )  # fmt: skip
        if k > 100:
            errors.append(law.wrap(cmd.course - psi))
            raw.append(noisy - psi)
    assert abs(np.mean(errors)) < 0.01  # no lag
    assert np.std(errors) < np.std(raw) / 3


def test_course_weight_falls_from_one_at_trust_speed_to_zero_at_freeze_speed():
    p = Formation(lead_time=0.0)  # trust 1.0 m/s, freeze 0.5 m/s
    assert law.course_weight(p, 2.0) == 1.0
    assert law.course_weight(p, 1.0) == 1.0
    assert law.course_weight(p, 0.75) == pytest.approx(0.25)
    assert law.course_weight(p, 0.5) == 0.0
    assert law.course_weight(p, 0.1) == 0.0


def test_a_leader_slowing_to_a_stop_leaves_the_frame_where_it_flew():
    """Decelerating from 2 m/s to a stop, the leader's velocity direction swings as it slows
    (20° at rest, 10° at the freeze speed: wind, an EKF): the frame stays within a few
    degrees of the course flown, while at full speed the same direction is followed."""
    lp = np.array([0.0, 0.0, -3.0])

    def fly(speeds):
        state = LawState()
        for k, v in enumerate(speeds):
            swing = math.radians(20.0) * max(0.0, 1.0 - v)  # grows as the leader slows
            lv = v * np.array([math.cos(swing), math.sin(swing), 0.0])
            cmd, state = law.step(P, state, Leader(0.05 * k, lp, lv, 0.0),
                                  followers(on_slots(lp, 0.0)))  # fmt: skip
        return cmd.course

    stopping = fly(np.concatenate([np.full(20, 2.0), np.linspace(2.0, 0.0, 100), np.zeros(20)]))
    assert abs(math.degrees(stopping)) < 5.0  # half the swing at the freeze speed
    # the same direction at speed (the swing of 0.55 m/s, flown at 1.5 m/s) is followed
    state = LawState()
    lv = 1.5 * np.array([math.cos(math.radians(9.0)), math.sin(math.radians(9.0)), 0.0])
    for k in range(60):
        cmd, state = law.step(P, state, Leader(0.05 * k, lp, lv, 0.0), followers(on_slots(lp, 0.0)))
    assert math.degrees(cmd.course) == pytest.approx(9.0, abs=0.1)
