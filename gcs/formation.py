"""The paper's formation law (§3), with its typos resolved: pure, vectorized over followers.

numpy in, numpy out: no sockets, no clocks, no asyncio. ``step`` takes the
leader's and followers' states in the common NED frame and the law's state,
and returns the followers' velocity commands and the new state. Time comes
only from the leader's own timestamps, so the same input always gives the
same output, live, sped up or in replay.

With ψ_L the leader's course, R(ψ) = [[cos ψ, −sin ψ], [sin ψ, cos ψ]]
mapping (forward, right) to (north, east), J = [[0, −1], [1, 0]] and s_i the
slot (forward, right) of follower i (DESIGN.md, "The formation law"):

1. expected position    p_i* = p_L + R(ψ_L) s_i            (eq. 6; the paper's
   printed X row has a sign error and is not a rotation)
2. leader-frame error   e_i = R(ψ_L)ᵀ (p_i* − p_i)          (eq. 7)
3. command              v_i = R(ψ_L) (K_p e_i + K_i ∫e_i dt) + dp_i*/dt   (eqs. 9-10)
   feedforward          dp_i*/dt = v_L + ψ̇_L R(ψ_L) J s_i
4. altitude             v_z = k_z (z_L + slot_down − z_i) + v_L,z; yaw held or = ψ_L
5. what a real controller needs: horizontal speed and acceleration limits,
   the PI correction capped at the speed v a vehicle can stop from within |e|
   if it reacts after ``response_time`` τ and then brakes at ``approach_accel``
   a (|e| = v τ + v²/2a; the error is taken ``lead_time`` ahead, item 7, so τ less
   that), so a follower far from its slot arrives without overshooting,
   anti-windup (integration only within ``integrator_zone`` of the slot, none
   while the speed limit holds the command, and a bound), integrator reset when a
   follower (re)joins, non-finite input refused; optionally (``velocity_integrator``,
   for vehicles with no velocity integrator of their own) each follower's velocity
   shortfall, NED, integrated against a first-order model of its response
   (``velocity_lag``, the acceleration fed forward) and added to the command, bounded,
   frozen while the speed limit holds the command or another filter overrides it
   (:func:`overridden`); the acceleration limit only shapes
   the command (noisy positions trip it cycle after cycle: it must not also drop the
   acceleration feedforward and the integral, which let the followers slide outwards
   in a turn);
6. the course is trusted above ``course_trust_speed`` and frozen below
   ``course_freeze_speed`` (hysteresis); at start it is the leader's yaw; the
   formation's frame follows it at most ``course_max_rate`` (a hand-flown
   leader can reverse at once, which would jump every slot across) — except,
   with ``reassign``, a turn of ``reassign_turn`` or more at a speed above the
   trust speed (a reversal), taken at once as the slots are handed to the
   nearest followers (gcs/safety.py); filtered
   with ``course_tau``, and less and less as the leader slows towards the
   freeze speed (:func:`course_weight`), where its velocity's direction is
   mostly noise or wind; speeds here are the leader's filtered
   (``estimate_tau``), so one noisy sample does not re-trust a leader at rest;
7. beyond the paper: the slot's acceleration
   d²p_i*/dt² = a_L + ψ̈ R J s_i − ψ̇² R s_i as an acceleration feedforward,
   and a prediction of every state ``lead_time`` ahead (leader and followers
   alike, so a steady formation is unchanged): the error the PI acts on is then
   e + (v_slot − v_i) τ, a damping of the follower's velocity relative to its
   slot, which a vehicle whose velocity lags its command (ArduCopter's 0.9 s
   rise) needs not to overshoot its slot as it arrives; ``error`` is always
   against the slot now;
8. a follower only just unseen (its telemetry stopped or came late;
   ``Followers.coasting``) is given its slot's motion alone, dp_i*/dt (and its
   acceleration), no correction and no integration, rather than zero: one
   stopping in a moving formation would put itself in the way of those behind it.

ψ̇_L is the filtered rate of change of the measured course, ψ̈ the filtered
rate of change of ψ̇, a_L the filtered derivative of the leader's velocity
(time constant ``estimate_tau`` for each).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from mission.model import Formation

J = np.array([[0.0, -1.0], [1.0, 0.0]])


class FormationInputError(ValueError):
    """The leader's state handed to the law is not finite, or the inputs do not fit together."""


def rotation(psi: float) -> np.ndarray:
    """R(ψ): (forward, right) -> (north, east), shape (2, 2)."""
    c, s = math.cos(psi), math.sin(psi)
    return np.array([[c, -s], [s, c]])


def wrap(angle: float) -> float:
    """Angle wrapped to (−π, π], rad."""
    return math.atan2(math.sin(angle), math.cos(angle))


@dataclass(frozen=True)
class Leader:
    """The leader's state: common frame NED, m and m/s; ``t`` its own timestamp, s.

    ``pos``, ``vel`` and ``t`` are the sample's, taken ``age`` s (≥ 0) before the
    cycle instant; the law brings position, velocity and course to that instant
    along the arc its course rate describes, so slots and errors are those of one
    instant however late the sample came.
    """

    t: float
    pos: np.ndarray  # (3,)
    vel: np.ndarray  # (3,)
    yaw: float  # rad, used for the course until the leader moves
    age: float = 0.0  # s


@dataclass(frozen=True)
class LeaderPlan:
    """What the leader has been told to do now, when the GCS flies it (a scripted profile):
    velocity (3,) m/s and acceleration (3,) m/s², NED, and its course rate (rad/s) and
    course acceleration (rad/s²). Fed forward instead of the same figures estimated from
    the leader's telemetry, the followers are commanded together with the leader, so they
    lag their commands as it lags its own."""

    vel: np.ndarray
    acc: np.ndarray
    course_rate: float
    course_accel: float


@dataclass(frozen=True)
class Followers:
    """The followers' states, common frame NED: ``pos`` and ``vel`` (M, 3), ``slots`` (M, 3).

    ``fresh`` (M,) says which followers have current telemetry; the others
    get no command and their integrators reset when they come back, but for those
    ``coasting`` (M,; default none): only just unseen (telemetry stopped or late), they
    are given their slot's own motion (the leader's velocity and turn fed forward, no
    correction), so that a follower stopping in a moving formation does not put
    itself in the way of the others.
    """

    pos: np.ndarray
    vel: np.ndarray
    slots: np.ndarray
    fresh: np.ndarray
    coasting: np.ndarray | None = None


@dataclass(frozen=True)
class LawState:
    """What the law remembers between steps (all arrays copied, never shared)."""

    started: bool = False
    t: float = 0.0
    course: float = 0.0  # rad
    course_trusted: bool = False
    course_rate: float = 0.0  # rad/s
    course_accel: float = 0.0  # rad/s²
    leader_speed: float = 0.0  # m/s, horizontal, filtered (estimate_tau)
    leader_vel: np.ndarray | None = None  # (3,) last leader velocity
    leader_acc: np.ndarray | None = None  # (3,) filtered leader acceleration
    integral: np.ndarray | None = None  # (M, 2) ∫e dt, leader frame, m·s
    last_cmd: np.ndarray | None = None  # (M, 2) last horizontal command, m/s
    vel_bias: np.ndarray | None = None  # (M, 2) velocity integrator's output, NED, m/s
    vel_expected: np.ndarray | None = None  # (M, 2) what its input says they should fly, m/s
    last_acc: np.ndarray | None = None  # (M, 2) last horizontal acceleration feedforward, m/s²
    active: np.ndarray | None = None  # (M,) followers commanded at the last step


@dataclass(frozen=True)
class Command:
    """What the law asks of each follower, and the figures behind it.

    ``vel`` (M, 3) m/s and ``acc`` (M, 3) m/s² are NED; rows of followers
    without fresh telemetry are zero and ``valid`` is False for them.
    ``yaw`` (M,) rad, NaN for "hold your yaw". ``slot_pos`` (M, 3) are the
    expected positions p_i* (common frame NED) and ``error`` (M, 2) the
    leader-frame errors e_i (forward, right), m. ``saturated`` (M,): the speed limit
    holds the command back (it then carries no acceleration feedforward).
    """

    vel: np.ndarray
    acc: np.ndarray
    yaw: np.ndarray
    slot_pos: np.ndarray
    error: np.ndarray
    valid: np.ndarray
    saturated: np.ndarray
    course: float
    course_rate: float
    leader_pos: np.ndarray  # (3,) the leader's position at the cycle instant


def _along_arc(
    pos: np.ndarray, vel: np.ndarray, rate: float, age: float
) -> tuple[np.ndarray, np.ndarray]:
    """Position (3,) m and velocity (3,) m/s NED ``age`` s on, the horizontal velocity
    turning at ``rate`` rad/s (positive: to the right) and the vertical held."""
    turn = rate * age
    if abs(turn) < 1e-9:
        return pos + vel * age, vel.copy()
    h = vel[:2]
    along, across = math.sin(turn) / rate, (1.0 - math.cos(turn)) / rate
    new_pos = pos.copy()
    new_pos[:2] += along * h + across * (J @ h)
    new_pos[2] += vel[2] * age
    new_vel = vel.copy()
    new_vel[:2] = rotation(turn) @ h
    return new_pos, new_vel


def slot_positions(leader_pos: np.ndarray, r: np.ndarray, slots: np.ndarray) -> np.ndarray:
    """Expected positions p_i* = p_L + R s_i (horizontal), z_L + slot down, (M, 3)."""
    out = np.empty((len(slots), 3))
    out[:, :2] = leader_pos[:2] + slots[:, :2] @ r.T
    out[:, 2] = leader_pos[2] + slots[:, 2]
    return out


def course_weight(p: Formation, speed: float) -> float:
    """How far the leader's velocity direction is trusted as its course at ``speed``
    (m/s, ground): 1 at or above ``course_trust_speed``, falling as
    ((speed − freeze) / (trust − freeze))² to 0 at ``course_freeze_speed``. A
    direction's noise grows as 1/speed, so a leader slowing to a stop (in wind, or on
    an EKF's noisy velocity) leaves the formation's frame where it flew, not where
    its last few centimetres pointed."""
    span = p.course_trust_speed - p.course_freeze_speed
    if span <= 0 or speed >= p.course_trust_speed:
        return 1.0
    return max(0.0, (speed - p.course_freeze_speed) / span) ** 2


def _update_course(
    p: Formation, st: LawState, leader: Leader, dt: float, plan_rate: float | None
) -> LawState:
    """Course hysteresis, course rate and leader acceleration estimates.

    While trusted, the course is a complementary filter of the measured one: it turns
    at the known course rate (the plan's, else the estimate) and is pulled towards
    the leader's velocity direction with time constant ``course_tau`` divided by
    :func:`course_weight`, so a noisy velocity (an EKF on a simulated GPS) does not
    swing the slots, and a steady turn is followed without lag.
    """
    v = np.asarray(leader.vel, dtype=float)
    measured_speed = math.hypot(v[0], v[1])
    if not st.started:
        return replace(
            st,
            started=True,
            t=leader.t,
            course=wrap(leader.yaw),
            course_trusted=measured_speed > p.course_trust_speed,
            leader_speed=measured_speed,
            course_rate=0.0,
            course_accel=0.0,
            leader_vel=v.copy(),
            leader_acc=np.zeros(3),
        )
    alpha = dt / (p.estimate_tau + dt) if dt > 0 else 0.0
    acc = st.leader_acc.copy()
    if dt > 0:
        acc += alpha * ((v - st.leader_vel) / dt - acc)
    # trust by the filtered speed: one noisy sample of a leader at rest must not re-trust
    # its course
    speed = st.leader_speed + alpha * (measured_speed - st.leader_speed)
    trusted = st.course_trusted
    if trusted and speed < p.course_freeze_speed:
        trusted = False
    elif not trusted and speed > p.course_trust_speed:
        trusted = True
    course, rate, rate_acc = st.course, st.course_rate, st.course_accel
    measured = wrap(math.atan2(v[1], v[0]) - st.course)
    if (
        trusted
        and p.reassign
        and abs(measured) >= p.reassign_turn
        and min(speed, measured_speed) > p.course_trust_speed
    ):
        # a reversal: the frame flips at once (sweeping it round at course_max_rate would
        # drag every slot through the others); the manager hands the slots to the nearest
        # followers, so the left ones stay left
        course, rate, rate_acc = wrap(st.course + measured), 0.0, 0.0
    elif trusted:
        turn = measured
        if dt > 0:  # the first trusted sample too: a noisy direction must not jump the slots
            weight = course_weight(p, speed)
            # the plan's course rate is known; an estimated one is trusted as the course is
            ahead = (plan_rate if plan_rate is not None else st.course_rate * weight) * dt
            gain = 1.0 if p.course_tau == 0 else weight * dt / (p.course_tau + weight * dt)
            turn = ahead + wrap(turn - ahead) * gain
        limit = p.course_max_rate * dt
        course = wrap(st.course + min(max(turn, -limit), limit))
        if st.course_trusted and dt > 0:
            rate += alpha * (wrap(course - st.course) / dt - rate)
            rate_acc += alpha * ((rate - st.course_rate) / dt - rate_acc)
    else:
        rate = rate_acc = 0.0
    return replace(
        st,
        t=leader.t,
        course=course,
        course_trusted=trusted,
        course_rate=rate,
        course_accel=rate_acc,
        leader_speed=speed,
        leader_vel=v.copy(),
        leader_acc=acc,
    )


def overridden(st: LawState, before: LawState, which: np.ndarray, vel: np.ndarray) -> LawState:
    """The state after a step (``st``; ``before`` it) whose commands to the followers
    ``which`` (M,) were overridden after the law (the safety filter, gcs/safety.py): they
    fly another command, so their velocity integrator learns nothing from the step and its
    model of them starts again from their velocity ``vel`` (M, 3) NED."""
    if st.vel_bias is None or st.vel_expected is None or not np.any(which):
        return st
    bias, expected = st.vel_bias.copy(), st.vel_expected.copy()
    bias[which] = 0.0 if before.vel_bias is None else before.vel_bias[which]
    expected[which] = vel[which, :2]
    return replace(st, vel_bias=bias, vel_expected=expected)


def step(
    p: Formation,
    st: LawState,
    leader: Leader,
    followers: Followers,
    plan: LeaderPlan | None = None,
) -> tuple[Command, LawState]:
    """One control cycle of the law for M followers; returns their commands and the new state.

    Raises FormationInputError if the leader's state is not finite or the
    follower arrays do not have the shapes (M, 3) / (M,). Followers whose
    state is not finite are treated as not fresh.
    """
    lpos = np.asarray(leader.pos, dtype=float)
    lvel = np.asarray(leader.vel, dtype=float)
    if (
        lpos.shape != (3,)
        or lvel.shape != (3,)
        or not np.all(np.isfinite(lpos))
        or not np.all(np.isfinite(lvel))
        or not math.isfinite(leader.t)
        or not math.isfinite(leader.yaw)
        or not (leader.age >= 0.0 and math.isfinite(leader.age))
    ):
        raise FormationInputError(
            f"leader state is not finite: pos {lpos}, vel {lvel}, t {leader.t}, age {leader.age}"
        )
    pos = np.asarray(followers.pos, dtype=float)
    vel = np.asarray(followers.vel, dtype=float)
    slots = np.asarray(followers.slots, dtype=float)
    m = slots.shape[0]
    if pos.shape != (m, 3) or vel.shape != (m, 3) or slots.shape != (m, 3):
        raise FormationInputError(
            f"follower arrays must be (M, 3): pos {pos.shape}, vel {vel.shape}, slots {slots.shape}"
        )
    fresh = np.asarray(followers.fresh, dtype=bool).reshape(m)
    fresh = fresh & np.all(np.isfinite(pos), axis=1) & np.all(np.isfinite(vel), axis=1)
    coast = np.zeros(m, dtype=bool) if followers.coasting is None else followers.coasting
    coast = np.asarray(coast, dtype=bool).reshape(m) & ~fresh
    dt = leader.t - st.t if st.started else 0.0
    if dt < 0:
        raise FormationInputError(f"leader time went backwards: {st.t} -> {leader.t}")

    st = _update_course(p, st, leader, dt, plan.course_rate if plan is not None else None)
    integral = np.zeros((m, 2)) if st.integral is None else st.integral.copy()
    last_cmd = np.zeros((m, 2)) if st.last_cmd is None else st.last_cmd.copy()
    active = np.zeros(m, dtype=bool) if st.active is None else st.active
    # (re)join: integrator reset, command starts from the follower's velocity
    joined = fresh & ~active
    integral[joined] = 0.0
    last_cmd[joined] = vel[joined, :2]
    integrating = p.velocity_integrator > 0.0  # off: no work, no state
    if integrating:
        bias = np.zeros((m, 2)) if st.vel_bias is None else st.vel_bias.copy()
        bias[joined] = 0.0
        expected = vel[:, :2].copy() if st.vel_expected is None else st.vel_expected.copy()
        expected[joined] = vel[joined, :2]
        bias_trial = bias
    if integrating and dt > 0:
        # the velocity the follower fell short of: what the law's last command (without
        # this integrator's own part) should have brought by now, through a lag of
        # velocity_lag, against its report; a long gap takes no more than the whole of it
        last_acc = np.zeros((m, 2)) if st.last_acc is None else st.last_acc
        lag = dt / (p.velocity_lag + dt)
        expected += last_acc * dt + lag * (last_cmd - bias - expected)
        gain = 1.0 - math.exp(-p.velocity_integrator * dt)
        bias_trial = bias + gain * (expected - vel[:, :2])
        norm = np.hypot(bias_trial[:, 0], bias_trial[:, 1])
        big = norm > p.velocity_integrator_limit
        bias_trial[big] *= (p.velocity_integrator_limit / norm[big])[:, None]

    s = slots[:, :2]
    # the sample brought to the cycle instant, turning at the course rate
    age = leader.age
    rate_now = st.course_rate + st.course_accel * age
    course = wrap(st.course + st.course_rate * age + 0.5 * st.course_accel * age * age)
    lpos, lvel = _along_arc(lpos, lvel, st.course_rate, age)
    slot_pos = slot_positions(lpos, rotation(course), slots)  # p_i* = p_L + R s_i, now
    # leader prediction over the known lag (item 7); without it the same as now
    acc_l = st.leader_acc
    tau = p.lead_time
    rate = rate_now + st.course_accel * tau
    psi = course + rate_now * tau + 0.5 * st.course_accel * tau * tau
    lp = lpos + lvel * tau + 0.5 * acc_l * tau * tau
    lv = lvel + acc_l * tau
    r = rotation(psi)
    aim = slot_positions(lp, r, slots) if tau > 0 else slot_pos
    ahead = pos[:, :2] + vel[:, :2] * tau
    err = (aim[:, :2] - ahead) @ r  # e_i = Rᵀ (p_i* − p_i), rows
    err[~fresh] = 0.0
    error_now = (slot_pos[:, :2] - pos[:, :2]) @ rotation(course)
    error_now[~fresh] = 0.0

    kp = np.array([p.forward.kp, p.lateral.kp])
    ki = np.array([p.forward.ki, p.lateral.ki])
    if plan is not None:
        f_vel, f_acc, f_rate, f_racc = plan.vel, plan.acc, plan.course_rate, plan.course_accel
    else:
        f_vel, f_acc, f_rate, f_racc = lv, acc_l, rate, st.course_accel
    ff = f_vel[:2] + f_rate * (s @ (r @ J).T)  # v_L + ψ̇ R J s_i
    # conditional integration: near the slot, or where it unwinds the integral (forming
    # from afar winds nothing up, and an integral held over a large error still unwinds)
    dist = np.hypot(err[:, 0], err[:, 1])
    near = (dist < p.integrator_zone)[:, None]
    trial = integral + err * dt * (near | (err * integral < 0.0))
    np.clip(trial, -p.integrator_limit, p.integrator_limit, out=trial)
    correction = kp * err + ki * trial  # leader frame
    size = np.hypot(correction[:, 0], correction[:, 1])
    # approach: no faster than a vehicle that reacts after response_time and then brakes
    # at approach_accel can stop from, d = v τ + v²/2a; the error is already taken
    # lead_time ahead, at the follower's own velocity, so that much of the reaction is in it
    a, tau_r = p.approach_accel, max(p.response_time - tau, 0.0)
    cap = np.sqrt((a * tau_r) ** 2 + 2.0 * a * dist) - a * tau_r
    capped = size > cap
    correction[capped] *= (cap[capped] / size[capped])[:, None]
    cmd = correction @ r.T + ff
    if integrating:
        cmd += bias_trial

    # saturation: speed, then acceleration (rate of change of the command)
    speed = np.linalg.norm(cmd, axis=1)
    over = speed > p.max_speed
    cmd[over] *= (p.max_speed / speed[over])[:, None]
    if dt > 0:
        change = cmd - last_cmd
        step_norm = np.linalg.norm(change, axis=1)
        limit = p.max_accel * dt
        fast = step_norm > limit
        cmd[fast] = last_cmd[fast] + change[fast] * (limit / step_norm[fast])[:, None]
    # anti-windup: no integration while the speed limit holds the command
    integral = np.where((over | ~fresh)[:, None], integral, trial)
    learnt: dict[str, np.ndarray] = {}
    if integrating:
        learnt = {
            "vel_bias": np.where((over | ~fresh)[:, None], bias, bias_trial),
            "vel_expected": expected,
        }

    vz = p.vertical_kp * (aim[:, 2] - pos[:, 2] - vel[:, 2] * tau) + lv[2]
    np.clip(vz, -p.max_climb, p.max_climb, out=vz)

    vel_cmd = np.zeros((m, 3))
    vel_cmd[:, :2] = cmd
    vel_cmd[:, 2] = vz
    acc_cmd = np.zeros((m, 3))
    if p.accel_feedforward:
        # a_L + ψ̈ R J s_i − ψ̇² R s_i
        acc_cmd[:, :2] = f_acc[:2] + f_racc * (s @ (r @ J).T) - f_rate * f_rate * (s @ r.T)
        acc_cmd[over] = 0.0
    vel_cmd[~fresh] = 0.0
    acc_cmd[~fresh] = 0.0
    coast_capped = np.zeros(m, dtype=bool)
    if coast.any():
        # the slot's own motion, no correction: v_L + ψ̇ R J s_i, no faster than max_speed
        drift = ff[coast]
        speed = np.hypot(drift[:, 0], drift[:, 1])
        fast = speed > p.max_speed
        drift[fast] *= (p.max_speed / speed[fast])[:, None]
        vel_cmd[coast, :2] = drift
        vel_cmd[coast, 2] = lv[2]
        if p.accel_feedforward:
            acc_cmd[coast, :2] = (
                f_acc[:2] + f_racc * (s[coast] @ (r @ J).T) - f_rate * f_rate * (s[coast] @ r.T)
            )
        coast_capped[np.flatnonzero(coast)[fast]] = True
        acc_cmd[coast_capped] = 0.0
    yaw = np.full(m, psi if p.yaw == "course" else math.nan)
    last_cmd = np.where(fresh[:, None], cmd, last_cmd)
    if integrating:
        learnt["last_acc"] = acc_cmd[:, :2].copy()
    new_state = replace(st, integral=integral, last_cmd=last_cmd, active=fresh.copy(), **learnt)
    command = Command(
        vel=vel_cmd,
        acc=acc_cmd,
        yaw=yaw,
        slot_pos=slot_pos,
        error=error_now,
        valid=fresh | coast,
        saturated=(over & fresh) | coast_capped,
        course=psi,
        course_rate=rate,
        leader_pos=lpos,
    )
    return command, new_state
