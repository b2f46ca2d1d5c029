"""The safety filter and slot assignment (gcs/safety.py): closed cases, properties, and
point-mass vehicles with a velocity lag flying the worst cases under it."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gcs.safety import Limits, assign, filter_commands

# d_s = min_separation 0.7 + margin 0.2; the defaults of mission/model.py
LIMITS = Limits(separation=0.9, horizon=1.5, reach=4.0, reaction=0.7, brake=2.0)


def run_filter(pos, vel, rows, cmd, active=None):
    pos, vel = np.asarray(pos, float), np.asarray(vel, float)
    active = np.ones(len(rows), bool) if active is None else np.asarray(active)
    return filter_commands(pos, vel, np.asarray(rows), np.asarray(cmd, float), active, LIMITS)


def stop_speed(gap: float) -> float:
    """v with v τ + v²/2a = gap, by numpy's polynomial roots (independent of the module)."""
    a, tau = LIMITS.brake, LIMITS.reaction
    if gap <= 0:
        return gap / tau
    return float(max(np.roots([1 / (2 * a), tau, -gap]).real))


PAPER_V = np.array([[0, 0, -3], [-1, -1, -3], [-2, -2, -3], [-1, 1, -3], [-2, 2, -3]], float)


def test_a_formation_in_its_slots_is_left_alone():
    """The paper's V moving north at 2 m/s, everyone in their slots (1.4 m apart or more),
    the law's corrections in the commands."""
    vel = np.tile([2.0, 0.0, 0.0], (5, 1))
    cmd = np.tile([2.0, 0.0], (4, 1)) + np.random.default_rng(0).normal(0, 0.05, (4, 2))
    out = run_filter(PAPER_V, vel, [1, 2, 3, 4], cmd)
    assert not out.changed.any()
    np.testing.assert_array_equal(out.vel, cmd)


def test_a_formation_turning_as_one_is_left_alone():
    """The V turning at 0.35 rad/s: each slot moves at v_L + ω × r, and the commands swing
    across at once where a figure-eight changes loops (ω −0.35 rad/s): no pair closes."""
    for now, then in ((0.35, 0.35), (0.35, -0.35)):
        rel = PAPER_V[:, :2]
        vel = np.zeros((5, 3))
        vel[:, 0] = 2.0 - now * rel[:, 1]
        vel[:, 1] = now * rel[:, 0]
        cmd = np.stack([2.0 - then * rel[1:, 1], then * rel[1:, 0]], axis=1)
        out = run_filter(PAPER_V, vel, [1, 2, 3, 4], cmd)
        assert not out.changed.any(), (now, then)


def test_a_follower_in_its_moving_slot_keeps_clear_of_a_vehicle_stopped_in_its_way():
    """The formation flies north at 2 m/s; a follower held (zero velocity, not filtered)
    is stopped 1.6 m ahead of the one in the slot behind it. That one is in its slot
    (``way`` 0): judged in the formation's frame it flies on with the slot, onto the
    stopped one, and is slowed; judged at rest it would stop at once and fly on
    unchanged into it."""
    pos = [[20.0, 0, -3], [1.6, 0, -3], [0.0, 0, -3]]
    vel = [[2.0, 0, 0], [0.0, 0, 0], [2.0, 0, 0]]
    args = (np.asarray(pos, float), np.asarray(vel, float), np.array([1, 2]),
            np.array([[0.0, 0.0], [2.0, 0.0]]), np.array([False, True]), LIMITS,
            np.array([np.inf, 0.0]))  # fmt: skip
    at_rest = filter_commands(*args)
    moving = filter_commands(*args, frame=np.array([2.0, 0.0]))
    assert not at_rest.changed[1]
    assert moving.changed[1]
    # it closes on the stopped one no faster than it can stop within the gap
    assert moving.vel[1, 0] <= stop_speed(1.6 - LIMITS.separation) + 1e-6


def test_a_follower_flying_at_the_hovering_leader_closes_no_faster_than_it_can_stop():
    pos = [[0, 0, -3], [-2.0, 0, -3]]
    out = run_filter(pos, [[0, 0, 0], [1.5, 0, 0]], [1], [[3.0, 0.0]])
    # it may close the 1.1 m gap at the speed it can stop from within it; blocked, it is
    # offered half what it lost again to its right (east) and goes round
    allowed = stop_speed(2.0 - 0.9)
    np.testing.assert_allclose(out.vel[0, 0], allowed, atol=1e-9)
    np.testing.assert_allclose(out.vel[0, 1], 0.5 * (3.0 - allowed), atol=1e-9)
    assert out.changed[0] and out.nearest[0] == 2.0


def test_two_followers_head_on_each_give_way_and_both_keep_right():
    pos = [[10, 10, -3], [0, 0, -3], [0, 2.0, -3]]  # follower 1 flies east, 2 west
    vel = [[0, 0, 0], [0, 1.0, 0], [0, -1.0, 0]]
    out = run_filter(pos, vel, [1, 2], [[0, 2.0], [0, -2.0]])
    # each closes on the other, as it flies now (1 m/s), at no more than half the speed
    # one can stop from within the gap: here each must open
    half = 0.5 * stop_speed(2.0 - 0.9)
    np.testing.assert_allclose(out.vel[:, 1], [half - 1.0, 1.0 - half], atol=1e-9)
    # blocked, each sidesteps to its own right with half what it lost: east-bound to the
    # south, west-bound to the north, and they pass
    lost = 2.0 - (half - 1.0)
    np.testing.assert_allclose(out.vel[:, 0], [-0.5 * lost, 0.5 * lost], atol=1e-9)


def test_a_follower_boxed_in_gets_the_least_bad_command():
    """Pushed from both sides inside d_s: no command meets both, the least broken wins;
    flying on along the gap between them breaks neither worse, so it is let be (not a
    dash to one side for a little more room from the other)."""
    pos = [[0, 0, -3], [0, 0.5, -3], [0, -0.5, -3]]
    out = run_filter(pos, np.zeros((3, 3)), [0], [[1.0, 0.0]])
    np.testing.assert_allclose(out.vel[0], [1.0, 0.0], atol=1e-9)
    # one of them nearer: the least broken is away from it, no faster than it must
    pos = [[0, 0, -3], [0, 0.3, -3], [0, -0.6, -3]]
    out = run_filter(pos, np.zeros((3, 3)), [0], [[1.0, 0.0]])
    assert out.changed[0] and out.vel[0, 1] < 0.0
    assert np.all(np.isfinite(out.vel)) and np.hypot(*out.vel[0]) < 2.0


def test_a_follower_squeezed_front_and_back_is_not_sent_off_sideways_beyond_max_speed():
    """One ahead hovering and one behind closing at 2 m/s, both 1.3 m off and 1 cm to the
    side: no command keeps both limits but one far out to the side (the two limits'
    lines meet tens of m/s away: without a speed limit, 67 m/s west). Within max_speed
    none does, so it gets the least bad one: 1 m/s on, midway between the two limits,
    not a dash sideways (measured in a dense block: 37 m/s east, cut down to 5 m/s, into
    the next column)."""
    limits = Limits(**{**LIMITS.__dict__, "max_speed": 5.0})
    pos = np.array([[0.0, 0, -3], [1.3, 0.01, -3], [-1.3, 0.01, -3]])
    vel = np.array([[0.0, 0, 0], [0.0, 0, 0], [2.0, 0, 0]])
    out = filter_commands(pos, vel, np.array([0]), np.array([[1.0, 0.0]]), np.ones(1, bool),
                          limits)  # fmt: skip
    np.testing.assert_allclose(out.vel[0], [1.0, 0.0], atol=1e-6)


def test_vehicles_far_apart_vertically_or_unknown_or_inactive_do_not_count():
    pos = [[0, 0, -3], [-1.0, 0, -6], [np.nan, np.nan, np.nan]]
    out = run_filter(pos, np.zeros((3, 3)), [1, 2], [[3.0, 0.0], [1.0, 0.0]])
    assert not out.changed.any()
    out = run_filter([[0, 0, -3], [-1.0, 0, -3]], np.zeros((2, 3)), [1], [[3.0, 0.0]], [False])
    assert not out.changed.any()


def nearest_approach(rel_pos, rel_vel, horizon):
    """The nearest a pair comes in ``horizon`` s flying on, exactly (as the filter judges
    it; independent of the module): the offset r + w t at its least, t in [0, horizon]."""
    ww = float(rel_vel @ rel_vel)
    t = 0.0 if ww == 0.0 else min(max(-float(rel_pos @ rel_vel) / ww, 0.0), horizon)
    return float(np.linalg.norm(rel_pos + rel_vel * t))


@settings(max_examples=200, deadline=None)
@given(
    st.lists(
        st.tuples(st.floats(-5, 5), st.floats(-5, 5), st.floats(-2, 2), st.floats(-2, 2)),
        min_size=2, max_size=6,
    ),
    st.lists(st.tuples(st.floats(-4, 4), st.floats(-4, 4)), min_size=6, max_size=6),
)  # fmt: skip
def test_no_pair_on_a_collision_course_no_change_and_every_limit_kept(vehicles, wanted):
    """Where no pair of a follower's is inside d_s or on its way there within the horizon
    (on the velocities reported, or the ones about to be commanded), its command is
    untouched. Where its command is changed, it keeps every pair's closing limit
    whenever a command on a 0.1 m/s grid can, and is never worse than asked when none
    can."""
    pos = np.array([[x, y, -3.0] for x, y, _, _ in vehicles])
    vel = np.array([[vx, vy, 0.0] for _, _, vx, vy in vehicles])
    n = len(pos)
    rows = np.arange(1, n)
    cmd = np.array(wanted[: n - 1], float)
    out = run_filter(pos, vel, rows, cmd)
    intent = vel[:, :2].copy()
    intent[rows] = cmd
    grid = np.stack(np.meshgrid(np.linspace(-8, 8, 161), np.linspace(-8, 8, 161)), -1)
    grid = grid.reshape(-1, 2)
    for k, i in enumerate(rows):
        normals, bounds = [], []
        for j in range(n):
            rel = pos[j, :2] - pos[i, :2]
            d = float(np.hypot(*rel))
            if j == i or d >= LIMITS.reach or d <= 1e-6:
                continue
            on_course = (
                d <= 0.9
                or min(
                    nearest_approach(rel, vel[j, :2] - vel[i, :2], LIMITS.horizon),
                    nearest_approach(rel, intent[j] - intent[i], LIMITS.horizon),
                )
                < 0.9
            )
            if on_course:
                normals.append(-rel / d)
                w = 0.5 if j in rows else 1.0
                bounds.append(normals[-1] @ vel[j, :2] - w * stop_speed(d - 0.9))
        if not normals:
            assert not out.changed[k]
            continue
        a, b = np.array(normals), np.array(bounds)
        if np.any(np.all(grid @ a.T - b >= -1e-9, axis=1)):
            assert np.all(a @ out.vel[k] >= b - 1e-6), a @ out.vel[k] - b
        else:  # boxed in: never worse than the command asked for
            assert (a @ out.vel[k] - b).min() >= (a @ cmd[k] - b).min() - 1e-9


@settings(max_examples=40, deadline=None)
@given(st.integers(50, 90), st.integers(0, 2**32 - 1))
def test_a_large_fleet_is_filtered_as_every_pair_judged_in_turn_would_be(n, seed):
    """Above MANY vehicles the pairs come from a k-d tree and are screened (by how far each
    can fly, then by the exact closest approach) before they are sampled: the commands
    are the same as with every pair found and sampled the plain way."""
    import gcs.safety as safety

    rng = np.random.default_rng(seed)
    side = math.sqrt(n) * 1.6  # crowded: most have neighbours in reach
    pos = np.column_stack([rng.uniform(0, side, (n, 2)), rng.choice([-3.0, -3.5, -8.0], n)])
    pos[rng.random(n) < 0.05] = np.nan
    vel = np.column_stack([rng.normal(0, 1.0, (n, 2)), np.zeros(n)])
    rows = np.arange(1, n)
    cmd = rng.normal(0, 1.5, (n - 1, 2))
    active = rng.random(n - 1) < 0.9
    way = np.where(rng.random(n - 1) < 0.5, rng.uniform(0, 3, n - 1), math.inf)
    frame = rng.normal(0, 1.0, 2)
    args = (pos, vel, rows, cmd, active, LIMITS, way, None, frame)
    fast = filter_commands(*args)
    plain = safety.MANY
    try:
        safety.MANY = 10**9
        slow = filter_commands(*args)
    finally:
        safety.MANY = plain
    np.testing.assert_array_equal(fast.changed, slow.changed)
    np.testing.assert_allclose(fast.vel, slow.vel, atol=1e-9)
    np.testing.assert_allclose(fast.nearest, slow.nearest, atol=1e-12)


def test_assignment_hands_each_slot_to_the_nearest_follower():
    pos = np.array([[0.0, 1.0], [0.0, -1.0], [5.0, 5.0]])
    slots = np.array([[0.0, -1.0], [0.0, 1.0], [5.0, 5.2]])
    np.testing.assert_array_equal(assign(pos, slots), [1, 0, 2])
    unknown = np.array([[np.nan, np.nan], [0.0, -1.0], [0.0, 1.0]])
    np.testing.assert_array_equal(assign(unknown, np.array([[9, 9], [0, 1], [0, -1]])), [0, 2, 1])


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(*[st.floats(-10, 10)] * 4), min_size=2, max_size=7))
def test_no_two_followers_would_both_go_shorter_by_swapping_slots(points):
    """The sum of distances is least, so no swap shortens it: two ways that crossed could
    swap ends and both go shorter (the triangle inequality), so none cross."""
    pos = np.array([p[:2] for p in points])
    targets = np.array([p[2:] for p in points])
    perm = assign(pos, targets)
    assert sorted(perm) == list(range(len(pos)))

    def way(a, b):
        return float(np.linalg.norm(pos[a] - targets[perm[b]]))

    for a in range(len(pos)):
        for b in range(a + 1, len(pos)):
            assert way(a, a) + way(b, b) <= way(a, b) + way(b, a) + 1e-9


def test_after_a_reversal_each_follower_keeps_its_side_and_its_depth_order():
    """The V's followers 1.5 and 4.5 m behind the leader on one side, their slots now as
    far ahead: least squares would send each across the other's way (1.5 -> 4.5 ahead,
    4.5 -> 1.5: both 6 m); least distance sends each straight past the leader."""
    pos = np.array([[-1.5, 1.5], [-4.5, 4.5]])
    slots = np.array([[1.5, 1.5], [4.5, 4.5]])
    np.testing.assert_array_equal(assign(pos, slots), [0, 1])


def fly_point_masses(start, goals, seconds=20.0, dt=0.05, lag=0.5, speed=3.0):
    """Followers (rows 1..) fly straight at their goals at up to ``speed`` through the filter;
    each vehicle's velocity follows its command with a first-order lag. Row 0 hovers."""
    pos = np.array(start, float)
    vel = np.zeros_like(pos)
    rows = np.arange(1, len(pos))
    closest = math.inf
    for _ in range(int(seconds / dt)):
        to_goal = np.asarray(goals, float)[:, :2] - pos[rows, :2]
        dist = np.linalg.norm(to_goal, axis=1, keepdims=True)
        cmd = to_goal / np.maximum(dist, 1e-9) * np.minimum(speed, dist)
        out = run_filter(pos, vel, rows, cmd)
        vel[rows, :2] += (out.vel - vel[rows, :2]) * dt / lag
        pos += vel * dt
        d = np.linalg.norm(pos[:, None, :2] - pos[None, :, :2], axis=2)
        np.fill_diagonal(d, math.inf)
        closest = min(closest, float(d.min()))
    return np.linalg.norm(pos[rows, :2] - np.asarray(goals, float)[:, :2], axis=1), closest


def test_followers_that_must_cross_each_other_and_the_leader_keep_apart():
    """Four followers each starting on the opposite side of a hovering leader from its goal:
    every straight way goes through the leader and two others."""
    start = [[0, 0, -3], [3, 0, -3], [-3, 0, -3], [0, 3, -3], [0, -3, -3]]
    goals = [[-3, 0, -3], [3, 0, -3], [0, -3, -3], [0, 3, -3]]
    for lag in (0.3, 0.6):
        miss, closest = fly_point_masses(start, goals, lag=lag)
        assert closest >= 0.7, (lag, closest)
        assert np.all(miss < 0.1), (lag, miss)


def test_the_papers_followers_swapping_sides_keep_apart():
    """mission/paper_crossing.yaml's starts and slots, as point masses."""
    start = [[0, 0, -3], [-1, 2, -3], [-2.5, 3.5, -3], [-1, -2, -3], [-2.5, -3.5, -3]]
    goals = [[-1, -1, -3], [-2, -2, -3], [-1, 1, -3], [-2, 2, -3]]
    for lag in (0.3, 0.6):
        miss, closest = fly_point_masses(start, goals, seconds=25.0, lag=lag)
        assert closest >= 0.7, (lag, closest)
        assert np.all(miss < 0.1), (lag, miss)


@pytest.mark.parametrize(("count", "radius"), [(6, 2.0), (8, 2.0), (8, 4.0), (12, 4.0)])
def test_a_ring_of_followers_crossing_through_its_centre_does_not_deadlock(count, radius):
    """Followers on a circle, each bound for the point opposite: every way goes through the
    centre. They used to close in to a ring at the separation and stop there nose to nose,
    each stuck against the next (its sidestep to the right blocked by its neighbour); now
    each backs off from those stuck against it numbered before it, and they pass through
    one by one."""
    ang = 2.0 * math.pi * np.arange(count) / count
    ring = np.column_stack([radius * np.cos(ang), radius * np.sin(ang), np.full(count, -3.0)])
    start = [[30.0, 30.0, -3.0], *ring.tolist()]  # the leader far away
    for lag in (0.3, 0.6):
        miss, closest = fly_point_masses(start, (-ring).tolist(), seconds=40.0, lag=lag)
        assert closest >= 0.7, (lag, closest)
        assert np.all(miss < 0.1), (lag, miss)
