"""The paper's quadrotor model (vehicle_sim/physics.py): equilibria, closed forms, eqs. (1)-(4)."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vehicle_sim import physics
from vehicle_sim.physics import QuadParams, allocation_matrix

P = QuadParams()


def run(state, throttle, frames=("x",), steps=1000, dt=0.001, drag=None, wind=None):
    """Integrate with constant throttle; returns the final state and landed flags."""
    state = np.array(state, dtype=float)
    n = state.shape[0]
    alloc = np.stack([allocation_matrix(P, f) for f in frames] * (n // len(frames)))
    landed = np.zeros(n, dtype=np.bool_)
    thr = np.broadcast_to(np.asarray(throttle, dtype=float), (n, 4)).copy()
    drag = physics.airframe_drag(n, P) if drag is None else np.full(n, drag)
    wind = np.zeros((n, 3)) if wind is None else np.tile(wind, (n, 1)).astype(float)
    for _ in range(steps):
        physics.rk4_step(state, thr, alloc, P.as_array(), drag, wind, dt, landed)
    return state, landed


def airborne(n=1, z=-10.0, omega=0.0):
    s = physics.initial_state(np.tile([0.0, 0.0, z], (n, 1)), np.zeros(n))
    s[:, physics.OMEGA] = omega
    return s


def test_table2_defaults():
    assert (P.mass, P.arm, P.inertia) == (1.15, 0.177, (0.0109, 0.0109, 0.021))
    assert (P.c_t, P.c_m, P.k_drag) == (1.57e-5, 7.5e-7, 0.0013)


def test_hover_equilibrium_four_ct_omega_squared_is_mg():
    w = P.hover_omega
    assert 4 * P.c_t * w**2 == pytest.approx(P.mass * P.g, rel=1e-12)
    assert 0.45 < P.hover_throttle < 0.55  # DESIGN: motor constants give hover near 0.5
    s, _ = run(airborne(omega=w), P.hover_throttle, steps=2000)
    assert np.allclose(s[0, physics.POS], [0, 0, -10], atol=1e-9)
    assert np.allclose(s[0, physics.VEL], 0, atol=1e-9)
    assert np.allclose(s[0, physics.OMEGA], w, rtol=1e-9)


def test_allocation_matrices_are_the_papers_eqs_2_and_3():
    ct, cm, d = P.c_t, P.c_m, P.arm
    plus = np.array(
        [[ct, ct, ct, ct], [0, -d * ct, 0, d * ct], [d * ct, 0, -d * ct, 0], [cm, -cm, cm, -cm]]
    )
    h = math.sqrt(2) / 2 * d * ct
    cross = np.array([[ct, ct, ct, ct], [h, -h, -h, h], [h, h, -h, -h], [cm, -cm, cm, -cm]])
    assert np.array_equal(allocation_matrix(P, "+"), plus)
    assert np.array_equal(allocation_matrix(P, "x"), cross)
    for a in (plus, cross):
        assert np.allclose(np.linalg.inv(a) @ a, np.eye(4), atol=1e-9)
    with pytest.raises(ValueError, match="unknown frame"):
        allocation_matrix(P, "h")


@given(st.lists(st.floats(0.0, 1.0e6), min_size=4, max_size=4), st.sampled_from(["x", "+"]))
def test_mixer_inverts_allocation(w2, frame):
    a = allocation_matrix(P, frame)
    assert np.allclose(np.linalg.inv(a) @ (a @ np.array(w2)), w2, rtol=1e-7, atol=1e-3)


def test_free_fall_matches_closed_form_with_drag():
    t = 1.0
    s, _ = run(airborne(z=-100.0), 0.0, steps=1000)
    k, g = P.k_drag, P.g
    v = g / k * (1 - math.exp(-k * t))
    z = -100.0 + g / k * (t - (1 - math.exp(-k * t)) / k)
    assert s[0, 5] == pytest.approx(v, rel=1e-9)
    assert s[0, 2] == pytest.approx(z, rel=1e-9)


def test_horizontal_drag_decays_exponentially():
    s0 = airborne(z=-100.0, omega=P.hover_omega)
    s0[0, 3] = 10.0
    s, _ = run(s0, P.hover_throttle, steps=3000)
    assert s[0, 3] == pytest.approx(10.0 * math.exp(-P.k_drag * 3.0), rel=1e-9)


def test_drag_acts_on_the_velocity_through_the_air():
    """In a steady wind w a level vehicle at hover thrust is carried towards w's velocity,
    v(t) = w (1 − e^(−k t)) horizontally (a draggy airframe: k = 0.15 /s)."""
    s0 = airborne(z=-100.0, omega=P.hover_omega)
    s, _ = run(s0, P.hover_throttle, steps=4000, drag=0.15, wind=(3.0, -2.0, 0.0))
    gain = 1.0 - math.exp(-0.15 * 4.0)
    assert s[0, 3] == pytest.approx(3.0 * gain, rel=1e-9)
    assert s[0, 4] == pytest.approx(-2.0 * gain, rel=1e-9)


def test_motor_lag_is_first_order_with_tm():
    s, _ = run(airborne(z=-1000.0), 1.0, steps=20)  # one time constant
    w_max = P.c_r + P.omega_b
    assert s[0, 13] == pytest.approx(w_max * (1 - math.exp(-1)), rel=1e-6)


def test_rotor_speed_is_saturated_at_zero():
    s, _ = run(airborne(omega=300.0), 0.0, steps=500)
    assert np.all(s[0, physics.OMEGA] >= 0.0)
    assert np.all(s[0, physics.OMEGA] < 1.0)


@pytest.mark.parametrize(
    ("frame", "rotor", "axis", "sign"),
    [
        ("+", 3, 0, +1),  # rotor 4 (left) faster: roll right (+p)
        ("+", 1, 0, -1),  # rotor 2 (right) faster: roll left
        ("+", 0, 1, +1),  # rotor 1 (front) faster: pitch up (+q)
        ("x", 0, 0, +1),  # front-left: roll right and pitch up
        ("x", 0, 1, +1),
        ("x", 2, 0, -1),  # back-right: roll left and pitch down
        ("x", 2, 1, -1),
    ],
)
def test_torque_signs_follow_frd(frame, rotor, axis, sign):
    s0 = airborne(omega=P.hover_omega)
    thr = np.full(4, P.hover_throttle)
    thr[rotor] += 0.05
    s, _ = run(s0, thr, frames=(frame,), steps=50)
    assert np.sign(s[0, physics.RATES][axis]) == sign


def test_yaw_torque_sign():
    s0 = airborne(omega=P.hover_omega)
    thr = np.full(4, P.hover_throttle)
    thr[[0, 2]] += 0.02
    thr[[1, 3]] -= 0.02
    s, _ = run(s0, thr, steps=100)
    assert s[0, 12] > 0  # rotors 1 and 3 give +τz


def test_attitude_quaternion_stays_unit_and_integrates_rates():
    s0 = airborne(omega=P.hover_omega)
    s0[0, 12] = 0.5  # yaw rate, no torque about z at hover
    s, _ = run(s0, P.hover_throttle, steps=2000)
    assert np.linalg.norm(s[0, physics.QUAT]) == pytest.approx(1.0, abs=1e-12)
    yaw = physics.euler_angles(s)[0, 2]
    assert yaw == pytest.approx(1.0, abs=1e-9)


def test_ground_contact_rests_and_never_sinks():
    s0 = physics.initial_state(np.array([[0.0, 0.0, 0.0]]), np.array([0.3]))
    s, landed = run(s0, 0.0, steps=500)
    assert landed[0] and s[0, 2] == 0.0
    # dropped from 2 m with rotors off
    s, landed = run(airborne(z=-2.0), 0.0, steps=2000)
    assert s[0, 2] == 0.0 and landed[0]
    assert np.allclose(s[0, physics.VEL], 0.0)


def test_full_throttle_lifts_off_the_ground():
    s0 = physics.initial_state(np.array([[0.0, 0.0, 0.0]]), np.array([0.0]))
    s, landed = run(s0, 1.0, steps=500)
    assert not landed[0] and s[0, 2] < -0.5


def test_integration_error_shrinks_like_rk4():
    s0 = airborne(omega=P.hover_omega)
    thr = np.array([0.52, 0.47, 0.51, 0.49])
    ref, _ = run(s0, thr, steps=4000, dt=0.00025)
    errs = []
    for dt in (0.002, 0.001):
        s, _ = run(s0, thr, steps=round(1.0 / dt), dt=dt)
        errs.append(np.abs(s[0, :13] - ref[0, :13]).max())
    assert errs[1] < errs[0] / 8  # fourth order: halving dt cuts error ~16x


@settings(max_examples=10, deadline=None)
@given(st.integers(2, 40), st.integers(0, 2**31 - 1))
def test_batch_equals_one_at_a_time(n, seed):
    rng = np.random.default_rng(seed)
    s0 = airborne(n, omega=P.hover_omega)
    s0[:, physics.POS] += rng.normal(size=(n, 3))
    thr = rng.uniform(0.4, 0.6, size=(n, 4))
    frames = tuple(rng.choice(["x", "+"], size=n))
    alloc = np.stack([allocation_matrix(P, f) for f in frames])
    batch = s0.copy()
    landed = np.zeros(n, dtype=np.bool_)
    for _ in range(200):
        physics.rk4_step(
            batch, thr, alloc, P.as_array(), physics.airframe_drag(len(batch), P),
            np.zeros((n, 3)), 0.001, landed,
        )  # fmt: skip
    for i in range(n):
        one = s0[i : i + 1].copy()
        for _ in range(200):
            physics.rk4_step(
                one,
                thr[i : i + 1],
                alloc[i : i + 1],
                P.as_array(),
                physics.airframe_drag(1, P),
                np.zeros((1, 3)),
                0.001,
                landed[:1],
            )
        assert np.array_equal(one[0], batch[i])


def test_euler_angles_of_known_rotation():
    s = physics.initial_state(np.zeros((1, 3)), np.array([1.2]))
    assert np.allclose(physics.euler_angles(s), [[0.0, 0.0, 1.2]])
