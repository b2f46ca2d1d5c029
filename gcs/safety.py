"""Keeping vehicles apart: a safety filter on the followers' commands, and slot assignment.

Pure, like the law: numpy in, numpy out, no I/O, no clock. Horizontal only (NED north,
east; m, m/s): vehicles nearer than the separation vertically count as level.

**The filter** is a control barrier function on each pair's distance d, acting only on
pairs on a collision course. Follower i's command v_i is changed as little as possible
(least squares) so that, with n the unit vector from vehicle j to i and g = d − d_s,

    n · v_i ≥ n · v_j − w · v_stop(g)

with v_j as reported: i closes on j, as j flies now, no faster than w · v_stop(g).
v_stop(g) is the speed a vehicle can close a gap g at and still stop within it,
reacting after ``reaction`` s and braking at ``brake`` m/s² (v τ + v²/2a = g; for a
pair already inside d_s, g/τ < 0: it must open). w is ½ against another follower this
filter steers and 1 against the leader or a vehicle it does not command. Each of a
pair acts as if the other kept its velocity, since vehicles answer their commands a
response time late: both give way, and the pair never closes faster than v_stop(g)
(measured: sharing the change instead, as ORCA does, let two followers meeting head on
come within 0.30 m on the simulator). Where i's reported velocity already breaks a
limit, by e, the limit on its command is raised by e too: the command leads the
vehicle's lag (a jerk-limited autopilot goes on accelerating the way it was for half a
second; followed to the letter, the limit leaves the vehicle ever that much too fast,
and in a ring of ten crossing through its centre two came within 0.07 m on the
simulator). No safe
changed command is faster than ``top_speed``: the nearest point of the limits inside
that circle (outside it, scaled down to it afterwards, a command would leave the
limits; boxed in, inside the 16-gon within it).

A pair counts when it is inside d_s, or would come within d_s, flying as below, before
it could stop at v_stop (within max(``horizon``, g / v_stop(g)) s): as it flies now; as
it is about to (a follower its command, a scripted leader its plan, anyone else as
reported); or turning from the first to the second, the way a vehicle answers a new
command (a first-order lag of ``reaction`` s). A follower flies on only as far as its
slot, where it will stop. Pairs are looked for as far as the fastest closing in sight
could bring one in that time (``reach`` at least). Each follower judges its courses on
the other followers flying their commands, and where the filter changed some, once
more on the changed ones too: a follower blocked in another's way flies slower than
asked, and a pair counts if either puts it on a course, so that neither counts on the
other giving way. A formation in its slots, turning as one or not, has no such pair and
flies untouched, and so do the paper's followers as they form (they pass 1 m apart).

A filtered command that lost more than half its speed along the way asked for is
offered half the loss again to its right (and filtered once more): two followers
meeting head on both sidestep to their right and pass, and one blocked by a vehicle
hovering in its way goes round it, instead of waiting nose to nose. Followers still stuck
against each other (their filtered commands under a quarter of the speed asked for, of
0.3 m/s or more: a
ring crossing through its centre closes in to a circle at the separation, each sidestep
blocked by the next) back off from those of them numbered before it at 0.3 m/s, kept
from every vehicle in range (not only those on its first course), so the first goes on
and the ring opens one by one.

**Assignment**: which follower flies which slot, chosen to minimise the sum of
horizontal distances (``scipy.optimize.linear_sum_assignment``): at assembly, and
when the formation's frame has turned far (a course reversal turns every slot round
the leader; handing the left slots to the followers now on the left keeps them from
sweeping through each other). With the sum of distances (not of their squares) no
two followers' straight ways to their slots cross: two that crossed could swap slots
and both go shorter (the triangle inequality). After a reversal each follower then
passes the leader on its own side, at its own lateral offset.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment, linprog
from scipy.spatial import cKDTree

#: Above this many vehicles (or pairs) a k-d tree finds the pairs and the exact closest
#: approach screens them; below, the plain ways are cheaper.
MANY = 48
#: A command that lost more than this fraction of its speed is blocked ...
BLOCKED = 0.5
#: ... and is offered this fraction of the loss again, to its right.
GIVE_BACK = 0.5
#: A filtered command below this fraction of the speed asked for is stuck ...
STUCK = 0.25
#: ... and followers stuck against each other back off from the first of them this fast,
#: m/s.
GIVE_WAY_SPEED = 0.3


@dataclass(frozen=True)
class Filtered:
    """The safe commands (M, 2) m/s, which followers' commands were changed (M,), and
    the smallest horizontal distance to another vehicle each follower has now (M,), m."""

    vel: np.ndarray
    changed: np.ndarray
    nearest: np.ndarray


@dataclass(frozen=True)
class Limits:
    """What the filter keeps: ``separation`` d_s, m; ``horizon`` how far ahead a pair's
    course is judged, s; ``reach`` the horizontal range others count from, m;
    ``reaction`` and ``brake`` the vehicles' response time, s (also the lag they turn
    to a new command with), and braking, m/s²; ``top_speed`` the fastest a follower may
    be sent, m/s (no changed command is faster). ``horizon`` and ``reach`` are the least:
    a pair is judged for as long as it needs to stop, from as far as it could close."""

    separation: float
    horizon: float
    reach: float
    reaction: float
    brake: float
    top_speed: float = math.inf


def filter_commands(
    pos: np.ndarray,
    vel: np.ndarray,
    rows: np.ndarray,
    cmd: np.ndarray,
    active: np.ndarray,
    limits: Limits,
    way: np.ndarray | None = None,
    planned: np.ndarray | None = None,
) -> Filtered:
    """Filter the commands ``cmd`` (M, 2) of the followers at ``rows`` (M,) of ``pos`` and
    ``vel`` (N, 3) (every vehicle, common frame NED; NaN rows are unknown). Only
    ``active`` (M,) followers are filtered (and count as commanded); the others keep
    their command. ``way`` (M,): how far each follower is from its slot, where it will
    stop, m (default: it flies on). ``planned`` (N, 2): what the others not filtered
    here are about to fly, where known (a scripted leader's plan; NaN: as reported).

    Each follower judges its courses on the others flying their commands; where the
    filter changed some of those, once more on the changed ones too (a follower blocked
    in another's way flies slower than asked, and the other must know; a pair counts if
    either way puts it on a course, so neither counts on the other giving way)."""
    cmd = np.asarray(cmd, dtype=float)
    first, judged = _filter(pos, vel, rows, cmd, active, limits, way, planned, (cmd,))
    if not first.changed.any():
        return first
    views = (cmd, first.vel)
    return _filter(pos, vel, rows, cmd, active, limits, way, planned, views, judged)[0]


def _filter(
    pos: np.ndarray,
    vel: np.ndarray,
    rows: np.ndarray,
    cmd: np.ndarray,
    active: np.ndarray,
    limits: Limits,
    way: np.ndarray | None,
    planned: np.ndarray | None,
    views: tuple[np.ndarray, ...],
    judged: _Judged | None = None,
) -> tuple[Filtered, _Judged]:
    """One pass of ``filter_commands``, each follower's courses judged on the other
    followers flying each of ``views`` (M, 2) in turn (and the rest ``planned``).
    ``judged``: what the first pass returned next to its result (the same pairs are not
    judged again, nor a follower with no more pairs on a course solved again)."""
    out = cmd.copy()
    m = len(rows)
    changed = np.zeros(m, dtype=bool)
    nearest = np.full(m, math.inf)
    known = np.all(np.isfinite(pos), axis=1) & np.all(np.isfinite(vel), axis=1)
    commanded = np.zeros(len(pos), dtype=bool)
    commanded[rows[active]] = True
    intent = vel[:, :2].copy()  # what each is about to fly
    if planned is not None:
        known_plan = np.all(np.isfinite(planned), axis=1)
        intent[known_plan] = planned[known_plan]
    seen = []  # what each is about to fly as the others see it, one per view
    for view in views:
        theirs = intent.copy()
        theirs[rows[active]] = view[active]
        seen.append(theirs)
    intent[rows[active]] = cmd[active]
    ahead = np.full(len(pos), math.inf)  # how far each flies on before it stops
    if way is not None:
        ahead[rows[active]] = np.asarray(way, dtype=float)[active]
    now_for = _time_to_go(ahead, vel[:, :2])
    then_for = _time_to_go(ahead, intent)
    seen_for = [_time_to_go(ahead, theirs) for theirs in seen]
    d_s = limits.separation
    h = limits.horizon
    top = limits.top_speed
    # a pair counts while it would come within d_s before it could stop at the closing
    # speed allowed (each flying as below; the configured horizon at least), so from as
    # far as the fastest closing (no more than twice the widest spread of velocities
    # about their mean) could bring it in that time. Not quite: once one of a pair has
    # stopped at its slot the other closes at its own speed, which beyond ``reach`` is
    # not looked for (keeping it, 254 followers in their slots took 3 times as long)
    ways_of = np.concatenate([vel[known, :2], intent[known], *(x[known] for x in seen)])
    spread = 0.0
    if len(ways_of):
        spread = 2.0 * float(np.max(np.hypot(*(ways_of - ways_of.mean(axis=0)).T)))
    reach = max(
        limits.reach,
        d_s + max(spread * h, _stop_gap(spread, limits.reaction, limits.brake)),
    )
    ks, js, dist, rel = _neighbours(pos, rows, active & known[rows], known, limits, reach)
    np.minimum.at(nearest, ks, dist)
    i = rows[ks]
    # and each pair only as far as its own closing could: no faster than the largest
    # difference of the velocities its two fly (a turn's lies between its ends')
    closing = np.hypot(*(vel[js, :2] - vel[i, :2]).T)
    for theirs in seen:
        closing = np.maximum(closing, np.hypot(*(theirs[js] - intent[i]).T))
    gap = dist - d_s
    keep = (dist > 1e-6) & (  # a vehicle at the very same point gives no direction
        (dist <= limits.reach)  # backing off (below) keeps clear of every one in range
        | (gap <= closing * h)
        | (gap <= _stop_gap(closing, limits.reaction, limits.brake))
    )
    ks, js, dist, rel, i = ks[keep], js[keep], dist[keep], rel[keep], i[keep]
    course = dist <= d_s
    same = judged is not None and np.array_equal(judged.ks, ks) and np.array_equal(judged.js, js)
    if same:
        course |= judged.course
    gap = dist - d_s
    with np.errstate(divide="ignore", invalid="ignore"):
        ahead_for = np.fmax(h, gap / _stop_speed(gap, limits.reaction, limits.brake))
    lag = limits.reaction
    ways = [((vel[i, :2], vel[i, :2], now_for[i]), (vel[js, :2], vel[js, :2], now_for[js]))]
    for theirs, their_time in zip(seen, seen_for, strict=True):
        ways += [
            ((intent[i], intent[i], then_for[i]), (theirs[js], theirs[js], their_time[js])),
            ((vel[i, :2], intent[i], then_for[i]), (vel[js, :2], theirs[js], their_time[js])),
        ]
    # a later view differs from the first only where the other's command does
    differs = [np.ones(len(ks), dtype=bool)] * 3 + [
        np.any(theirs[js] != seen[0][js], axis=1) for theirs in seen[1:] for _ in range(2)
    ]
    for w, (mine, theirs) in enumerate(ways):
        if same and w < 3:
            continue  # judged in the first pass
        idx = np.flatnonzero(~course & differs[w])
        mine = tuple(x[idx] for x in mine)
        theirs = tuple(x[idx] for x in theirs)
        if len(ks) > MANY:
            # the exact closest approach flying straight on at the end velocities bounds
            # the sampled one from below, less how far the turn to them strays from that
            # (|end − start| × lag (1 − e^(−t/lag)) each, t as long as it flies): only
            # the pairs it puts inside the separation are sampled
            horizon = ahead_for[idx]
            stray = sum(
                np.hypot(*(x[1] - x[0]).T) * _turned(np.minimum(horizon, x[2]), lag)
                for x in (mine, theirs)
            )
            near = (
                _closest_exact(rel[idx], mine[1], mine[2], theirs[1], theirs[2], horizon) - stray
                < d_s
            )
            idx = idx[near]
            mine, theirs = tuple(x[near] for x in mine), tuple(x[near] for x in theirs)
        course[idx] = _closest(rel[idx], mine, theirs, ahead_for[idx], lag) < d_s
    grew = np.ones(m, dtype=bool)  # followers with pairs on a course the first pass had not
    if same:
        grew[:] = False
        grew[ks[course & ~judged.course]] = True
    first_view = _Judged(ks, js, course.copy(), {}) if judged is None else judged
    every = ks, js, dist, rel  # in range: what backing off (below) is kept from
    ks, js, dist, rel = ks[course], js[course], dist[course], rel[course]
    stuck = np.zeros(m, dtype=bool)
    stuck_on: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # the others, their normals
    for k in np.unique(ks):
        if not grew[k]:
            safe, stuck[k], stuck_on[k] = judged.solved[k]
            if abs(safe[0] - cmd[k, 0]) > 1e-9 or abs(safe[1] - cmd[k, 1]) > 1e-9:
                out[k] = safe
                changed[k] = True
            continue
        pair = ks == k
        j = js[pair]
        normals, bounds = _pair_limits(
            j, dist[pair], rel[pair], vel, commanded, limits, vel[rows[k], :2]
        )
        safe = _closest_feasible(cmd[k], normals, bounds, top)
        speed = math.hypot(cmd[k, 0], cmd[k, 1])
        if speed > 1e-9:
            heading = cmd[k] / speed
            lost = speed - float(safe @ heading)
            if lost > BLOCKED * speed:
                right = np.array([-heading[1], heading[0]])  # north, east: to its right
                aside = _closest_feasible(cmd[k] + GIVE_BACK * lost * right, normals, bounds, top)
                # boxed in, the sidestep must not break the limits worse
                worst = min(float(np.min(normals @ safe - bounds)), 0.0)
                if float(np.min(normals @ aside - bounds)) >= worst - 1e-12:
                    safe = aside
            # stuck: it can get on neither forward nor aside (asking for more than backing
            # off would give)
            stuck[k] = speed >= GIVE_WAY_SPEED and math.hypot(*safe) < STUCK * speed
        stuck_on[k] = (j, normals)
        if judged is None:
            first_view.solved[k] = (safe, stuck[k], stuck_on[k])
        if abs(safe[0] - cmd[k, 0]) > 1e-9 or abs(safe[1] - cmd[k, 1]) > 1e-9:
            out[k] = safe
            changed[k] = True
    # a deadlock (a ring of followers crossing through its centre stops nose to nose, each
    # stuck against the next): each backs off from those of them numbered before it, so
    # the first goes on and the ring opens one by one
    k_of = np.full(len(pos), -1)
    k_of[rows] = np.arange(m)
    for k in np.flatnonzero(stuck):
        j, normals = stuck_on[k]
        first = k_of[j]
        before = (first >= 0) & (first < k) & stuck[np.maximum(first, 0)]
        if not before.any():
            continue
        away = normals[before].sum(axis=0)
        size = math.hypot(away[0], away[1])
        if size < 1e-9:
            continue
        pair = every[0] == k
        n_all, bounds = _pair_limits(
            every[1][pair], every[2][pair], every[3][pair], vel, commanded, limits,
            vel[rows[k], :2],
        )  # fmt: skip
        back = _closest_feasible(GIVE_WAY_SPEED * away / size, n_all, bounds, top)
        # boxed in, backing off must not break the limits worse than staying
        if (
            float(np.min(n_all @ back - bounds))
            >= min(float(np.min(n_all @ out[k] - bounds)), 0.0) - 1e-12
        ):
            out[k] = back
            changed[k] = True
    return Filtered(out, changed, nearest), first_view


@dataclass(frozen=True)
class _Judged:
    """What the first pass found: the pairs it judged (k (P,), j (P,)), which of them were
    on a course (P,), and each follower's solution then (its safe command, whether it
    was stuck, and the others and normals it was kept from), by follower row k."""

    ks: np.ndarray
    js: np.ndarray
    course: np.ndarray
    solved: dict[int, tuple[np.ndarray, bool, tuple[np.ndarray, np.ndarray]]]


def _pair_limits(
    j: np.ndarray,
    dist: np.ndarray,
    rel: np.ndarray,
    vel: np.ndarray,
    commanded: np.ndarray,
    limits: Limits,
    flying: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """One follower's limits against the vehicles ``j`` (P,) at ``dist`` (P,) m and offset
    ``rel`` (P, 2) from it: rows n (unit, from each to it) and b with n · v ≥ b for its
    velocity v (see the module doc). Where the velocity it is ``flying`` (2,) now breaks
    a limit, the limit is raised by as much (its command leads the vehicle's lag)."""
    normals = -rel / dist[:, None]
    allowed = _stop_speed(dist - limits.separation, limits.reaction, limits.brake)
    share = np.where(commanded[j], 0.5, 1.0)
    bounds = np.einsum("ij,ij->i", normals, vel[j, :2]) - share * allowed
    return normals, bounds + np.maximum(bounds - normals @ flying, 0.0)


def _neighbours(
    pos: np.ndarray,
    rows: np.ndarray,
    filtered: np.ndarray,
    known: np.ndarray,
    limits: Limits,
    reach: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Every (follower k, other vehicle j) pair that counts for the filter: k ``filtered``
    (M,), j known, horizontally nearer than ``reach`` m and vertically than the
    separation. Returns k (P,), j (P,), the horizontal distance (P,), m, and the offset
    from k's vehicle to j (P, 2), m. Found with a k-d tree: O(N log N), not O(N²)."""
    empty = np.zeros(0, dtype=int)
    others = np.flatnonzero(known)
    mine = np.flatnonzero(filtered)
    if not len(mine) or len(others) < 2:
        return empty, empty, np.zeros(0), np.zeros((0, 2))
    if len(others) > MANY:
        near = cKDTree(pos[others, :2]).query_pairs(reach, output_type="ndarray")
    else:  # a few: every pair at once is cheaper than a tree
        gap = pos[others, None, :2] - pos[None, others, :2]
        near = np.argwhere(np.triu(np.hypot(gap[..., 0], gap[..., 1]) <= reach, 1))
    pairs = others[near]
    a, b = np.concatenate([pairs, pairs[:, ::-1]]).T  # both ways round
    k_of = np.full(len(pos), -1)
    k_of[rows[mine]] = mine
    mine_first = k_of[a] >= 0
    ks, js = k_of[a[mine_first]], b[mine_first]
    i = rows[ks]
    rel = pos[js, :2] - pos[i, :2]  # from k's vehicle to each other
    dist = np.hypot(rel[:, 0], rel[:, 1])
    keep = (js != i) & (dist < reach) & (np.abs(pos[js, 2] - pos[i, 2]) < limits.separation)
    order = np.lexsort((js, ks))  # by follower, then by vehicle: as they are numbered
    order = order[keep[order]]
    return ks[order], js[order], dist[order], rel[order]


def _time_to_go(ahead: np.ndarray, vel: np.ndarray) -> np.ndarray:
    """How long each vehicle flies ``ahead`` m at its velocity (N, 2), s (inf: on and on)."""
    speed = np.hypot(vel[:, 0], vel[:, 1])
    with np.errstate(divide="ignore", invalid="ignore"):
        t = ahead / speed
    return np.where(np.isnan(t), math.inf, t)


#: Instants the way a pair is about to fly is judged at, as fractions of the horizon.
_SAMPLES = np.linspace(0.0, 1.0, 31)


def _closest(
    rel_pos: np.ndarray,
    mine: tuple[np.ndarray, np.ndarray, np.ndarray],
    theirs: tuple[np.ndarray, np.ndarray, np.ndarray],
    horizon: float | np.ndarray,
    lag: float = 0.0,
) -> np.ndarray:
    """How near each pair comes within ``horizon`` s (one, or one per pair), m; ``rel_pos``
    (P, 2) from the first of each pair to the second. Each of the two flies a way
    ``(start, end, until)``: from velocity ``start`` (P, 2) it turns to ``end`` (P, 2)
    with a first-order ``lag`` s (a vehicle answering a new command), and stops where it
    is after ``until`` (P,) s."""
    t = np.broadcast_to(np.asarray(horizon, dtype=float), (len(rel_pos),))[:, None] * _SAMPLES
    gap = rel_pos[:, None, :] + _flown(*theirs, t, lag) - _flown(*mine, t, lag)  # (P, S, 2)
    return np.min(np.hypot(gap[..., 0], gap[..., 1]), axis=1, initial=math.inf)


def _flown(
    start: np.ndarray, end: np.ndarray, until: np.ndarray, t: np.ndarray, lag: float
) -> np.ndarray:
    """Where each of P vehicles is at the instants ``t`` (P, S) s, from where it is now
    (P, S, 2), m: flying at ``start`` (P, 2) m/s and turning to ``end`` with a first-order
    ``lag`` s, stopped after ``until`` (P,) s. The velocity at t' is end + (start − end)
    e^(−t'/lag): so far, start · r + end · (t' − r), with r = lag (1 − e^(−t'/lag))."""
    flying = np.minimum(t, until[:, None])[:, :, None]  # (P, S, 1)
    turned = _turned(flying, lag)
    return start[:, None, :] * turned + end[:, None, :] * (flying - turned)


def _turned(t: np.ndarray, lag: float) -> np.ndarray:
    """r = lag (1 − e^(−t/lag)) for the times ``t`` s: how much of a velocity change a
    first-order ``lag`` s has not yet made, integrated over t (0 with no lag), s."""
    return lag * -np.expm1(-t / lag) if lag > 0.0 else np.zeros_like(t)


def _closest_exact(
    rel_pos: np.ndarray,
    mine: np.ndarray,
    my_times: np.ndarray,
    theirs: np.ndarray,
    their_times: np.ndarray,
    horizon: float | np.ndarray,
) -> np.ndarray:
    """``_closest`` of straight ways (each flying one velocity) over the whole horizon, not
    at its samples (so never larger), m: each
    pair's offset moves linearly between the instants either stops, so its least norm
    on each of those (at most three) pieces is a projection."""
    t1 = np.minimum(np.minimum(my_times, their_times), horizon)
    t2 = np.minimum(np.maximum(my_times, their_times), horizon)
    best = np.full(len(rel_pos), math.inf)
    start = rel_pos.astype(float)
    end = np.broadcast_to(horizon, t2.shape)
    for t_from, t_to in ((np.zeros_like(t1), t1), (t1, t2), (t2, end)):
        flying_me = (my_times > t_from)[:, None]
        flying_them = (their_times > t_from)[:, None]
        w = np.where(flying_them, theirs, 0.0) - np.where(flying_me, mine, 0.0)  # (P, 2)
        span = np.maximum(t_to - t_from, 0.0)
        ww = np.einsum("ij,ij->i", w, w)
        with np.errstate(divide="ignore", invalid="ignore"):
            tau = np.where(ww > 0.0, -np.einsum("ij,ij->i", start, w) / ww, 0.0)
        tau = np.clip(tau, 0.0, span)
        at = start + tau[:, None] * w
        best = np.minimum(best, np.hypot(at[:, 0], at[:, 1]))
        start = start + span[:, None] * w
    return best


def _stop_gap(speed: float | np.ndarray, reaction: float, brake: float) -> float | np.ndarray:
    """The gap a vehicle closing at ``speed`` m/s needs to stop within (the inverse of
    ``_stop_speed``), m."""
    return speed * reaction + speed * speed / (2.0 * brake)


def _stop_speed(gap: np.ndarray, reaction: float, brake: float) -> np.ndarray:
    """The speed a vehicle can close each ``gap`` (m) at and still stop within it, reacting
    after ``reaction`` s and braking at ``brake`` m/s²; a negative gap (too close
    already) gives a negative one, gap / reaction: the speed to open at."""
    closing = brake * (np.sqrt(reaction * reaction + 2.0 * np.maximum(gap, 0.0) / brake) - reaction)
    return np.where(gap <= 0.0, gap / reaction, closing)


def _closest_feasible(
    v: np.ndarray, normals: np.ndarray, bounds: np.ndarray, top: float = math.inf
) -> np.ndarray:
    """The 2-vector closest to ``v`` with normals @ x ≥ bounds (rows, unit normals) and no
    faster than ``top``; where no vector meets them all (a vehicle boxed in), the one
    within ``top`` (within the 16-gon inside it) that breaks the worst of them least.

    The nearest point of a convex set of half-planes and a disc is ``v`` itself, or on
    one line (its foot), two (their vertex), the circle (``v`` scaled to it) or a line
    and the circle (where they cross): every such candidate at once, the nearest that
    meets them all."""
    v = np.asarray(v, dtype=float)
    speed = math.hypot(v[0], v[1])
    if speed <= top and np.all(normals @ v >= bounds - 1e-12):
        return v
    along = normals @ v
    candidates = [v[None, :] * min(1.0, top / speed if speed > 0.0 else 1.0)]
    candidates.append(v + np.maximum(bounds - along, 0.0)[:, None] * normals)
    a, b = _pairs_of(len(bounds))
    det = normals[a, 0] * normals[b, 1] - normals[a, 1] * normals[b, 0]
    crossing = np.abs(det) > 1e-9
    a, b, det = a[crossing], b[crossing], det[crossing]
    candidates.append(
        np.column_stack(
            [
                (bounds[a] * normals[b, 1] - bounds[b] * normals[a, 1]) / det,
                (normals[a, 0] * bounds[b] - normals[b, 0] * bounds[a]) / det,
            ]
        )
    )
    if math.isfinite(top):
        on = np.abs(bounds) <= top
        foot = bounds[on, None] * normals[on]
        tangent = np.column_stack([-normals[on, 1], normals[on, 0]])
        half = np.sqrt(top * top - bounds[on] ** 2)[:, None] * tangent
        candidates += [foot + half, foot - half]
    cands = np.concatenate(candidates)
    ok = (np.min(cands @ normals.T - bounds, axis=1) >= -1e-9) & (
        np.hypot(cands[:, 0], cands[:, 1]) <= top * (1.0 + 1e-9)
    )
    if ok.any():
        near = cands[ok]
        return near[np.argmin(np.hypot(*(near - v).T))]
    # boxed in: maximise the smallest slack t (normals @ x − t ≥ bounds), a small LP, x
    # within the polygon of ``_SIDES`` sides inside the circle of radius ``top``
    k = len(bounds)
    rows = np.column_stack([-normals, np.ones(k)])
    limit = -bounds
    if math.isfinite(top):
        rows = np.vstack([rows, np.column_stack([_SIDES, np.zeros(len(_SIDES))])])
        limit = np.concatenate([limit, np.full(len(_SIDES), top * math.cos(math.pi / len(_SIDES)))])
    lp = linprog(
        c=[0.0, 0.0, -1.0], A_ub=rows, b_ub=limit, bounds=[(None, None)] * 3, method="highs"
    )
    return lp.x[:2] if lp.status == 0 else candidates[0][0]


@functools.cache
def _pairs_of(k: int) -> tuple[np.ndarray, np.ndarray]:
    """Every pair (a < b) of k rows, as two index arrays."""
    return np.triu_indices(k, 1)


#: The outward normals of the polygon a boxed-in vehicle's speed is kept within.
_SIDES = np.column_stack([np.cos(np.arange(16) * math.pi / 8), np.sin(np.arange(16) * math.pi / 8)])


def assign(pos: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """The slot each follower should fly: ``perm[i]`` is the row of ``targets`` (M, 2+)
    for follower ``pos[i]`` (M, 2+), minimising the sum of horizontal distances.
    Followers with unknown (NaN) positions keep their own slot where it is free."""
    p = np.asarray(pos, dtype=float)[:, :2]
    t = np.asarray(targets, dtype=float)[:, :2]
    cost = np.linalg.norm(p[:, None, :] - t[None, :, :], axis=2)
    unknown = ~np.all(np.isfinite(p), axis=1)
    # an unknown follower costs the same anywhere but a little less at its own slot
    cost[unknown] = 1e6
    cost[unknown, np.flatnonzero(unknown)] = 0.0
    rows, cols = linear_sum_assignment(cost)
    perm = np.empty(len(p), dtype=int)
    perm[rows] = cols
    return perm
