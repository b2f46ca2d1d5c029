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
come within 0.30 m on the simulator).

A pair counts when it is inside d_s, or would be within ``horizon`` s flying on as it
flies now, or as it is about to (a follower its command, a scripted leader its plan,
anyone else as reported); a follower flies on only as far as its slot, where it will
stop — in the formation's own frame, moving at the leader's velocity: courses are
judged relative to it, so a follower in a moving slot flies on past a vehicle stopped
in its way, and two followers in their slots stay put. A formation in its slots,
turning as one or not, has no such pair and flies untouched, and so do the paper's
followers as they form (they pass 1 m apart).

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

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment, linprog
from scipy.spatial import cKDTree

#: Above this many vehicles a k-d tree finds the pairs in range; below, every pair at once
#: is cheaper.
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
    ``reaction`` and ``brake`` the vehicles' response time, s, and braking, m/s²;
    ``max_speed`` the fastest a filtered command may be, m/s (a command is looked for
    within it, not found beyond it and cut down)."""

    separation: float
    horizon: float
    reach: float
    reaction: float
    brake: float
    max_speed: float = math.inf


def filter_commands(
    pos: np.ndarray,
    vel: np.ndarray,
    rows: np.ndarray,
    cmd: np.ndarray,
    active: np.ndarray,
    limits: Limits,
    way: np.ndarray | None = None,
    planned: np.ndarray | None = None,
    frame: np.ndarray | None = None,
) -> Filtered:
    """Filter the commands ``cmd`` (M, 2) of the followers at ``rows`` (M,) of ``pos`` and
    ``vel`` (N, 3) (every vehicle, common frame NED; NaN rows are unknown). Only
    ``active`` (M,) followers are filtered (and count as commanded); the others keep
    their command. ``way`` (M,): how far each follower is from its slot, where it will
    stop, m (default: it flies on). ``planned`` (N, 2): what the others not filtered
    here are about to fly, where known (a scripted leader's plan; NaN: as reported).
    ``frame`` (2,): the velocity of the frame the slots are still in (the leader's),
    m/s, which courses are judged relative to (default: at rest)."""
    cmd = np.asarray(cmd, dtype=float)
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
    intent[rows[active]] = cmd[active]
    ahead = np.full(len(pos), math.inf)  # how far each flies on before it stops
    if way is not None:
        ahead[rows[active]] = np.asarray(way, dtype=float)[active]
    moving = np.zeros(2) if frame is None else np.nan_to_num(np.asarray(frame, dtype=float))
    now_rel, then_rel = vel[:, :2] - moving, intent - moving
    now_for = _time_to_go(ahead, now_rel)
    then_for = _time_to_go(ahead, then_rel)
    d_s = limits.separation
    h = limits.horizon
    k_of = np.full(len(pos), -1)  # each vehicle's row in cmd, if it is filtered here
    filtered = active & known[rows]
    k_of[rows[filtered]] = np.flatnonzero(filtered)
    a, b, dist, rel = _neighbours(pos, k_of >= 0, known, limits)
    ka, kb = k_of[a], k_of[b]
    for k, near in ((ka, ka >= 0), (kb, kb >= 0)):
        np.minimum.at(nearest, k[near], dist[near])
    apart = dist > 1e-6  # a vehicle at the very same point gives no direction
    a, b, ka, kb, dist, rel = a[apart], b[apart], ka[apart], kb[apart], dist[apart], rel[apart]
    # how near a pair comes is the same seen from either of the two (the offset only
    # changes sign; in exact arithmetic): each pair is judged once, from its first
    # vehicle's side where that one is filtered, else from the second's
    first = ka >= 0
    ui, uj = np.where(first, a, b), np.where(first, b, a)
    urel = np.where(first[:, None], rel, -rel)
    judged = dist <= d_s
    # each pair as it flies now and as it is about to, at once: rows [now; then]
    mine = np.concatenate([now_rel[ui], then_rel[ui]])
    theirs = np.concatenate([now_rel[uj], then_rel[uj]])
    my_time = np.concatenate([now_for[ui], then_for[ui]])
    their_time = np.concatenate([now_for[uj], then_for[uj]])
    # neither flies further than its speed for its time: a pair that cannot close the gap
    # to the separation even head-on is let be (a formation in its slots is most of them);
    # the rest are judged on their exact closest approach (sampled at instants, a fast
    # crossing passed unseen between two of them)
    travel = np.minimum(my_time, h) * np.hypot(mine[:, 0], mine[:, 1])
    travel += np.minimum(their_time, h) * np.hypot(theirs[:, 0], theirs[:, 1])
    near = np.flatnonzero((dist - travel.reshape(2, -1) < d_s) & ~judged)  # rows [now; then]
    closes = np.zeros(2 * len(a), dtype=bool)
    closes[near] = (
        _closest_exact(
            urel[near % len(a)], mine[near], my_time[near], theirs[near], their_time[near], h
        )
        < d_s
    )
    judged |= closes.reshape(2, -1).any(axis=0)
    ks, js, dist_k, rel_k = _each_way(judged, a, b, ka, kb, dist, rel, len(pos))
    stuck = np.zeros(m, dtype=bool)
    stuck_on: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # the others, their normals
    for k in np.unique(ks):
        pair = ks == k
        j = js[pair]
        normals, bounds = _pair_limits(j, dist_k[pair], rel_k[pair], vel, commanded, limits)
        safe = _closest_feasible(cmd[k], normals, bounds, limits.max_speed)
        speed = math.hypot(cmd[k, 0], cmd[k, 1])
        if speed > 1e-9:
            heading = cmd[k] / speed
            lost = speed - float(safe @ heading)
            if lost > BLOCKED * speed:
                right = np.array([-heading[1], heading[0]])  # north, east: to its right
                aside = _closest_feasible(
                    cmd[k] + GIVE_BACK * lost * right, normals, bounds, limits.max_speed
                )
                # boxed in, the sidestep must not break the limits worse
                worst = min(float(np.min(normals @ safe - bounds)), 0.0)
                if float(np.min(normals @ aside - bounds)) >= worst - 1e-12:
                    safe = aside
            # stuck: it can get on neither forward nor aside (asking for more than backing
            # off would give)
            stuck[k] = speed >= GIVE_WAY_SPEED and math.hypot(*safe) < STUCK * speed
        stuck_on[k] = (j, normals)
        if not np.allclose(safe, cmd[k], atol=1e-9):
            out[k] = safe
            changed[k] = True
    # a deadlock (a ring of followers crossing through its centre stops nose to nose, each
    # stuck against the next): each backs off from those of them numbered before it, so
    # the first goes on and the ring opens one by one
    every = None  # every pair in range, each way: what backing off is kept from
    row_of = np.full(len(pos), -1)  # each vehicle's row in cmd, filtered or not
    row_of[rows] = np.arange(m)
    for k in np.flatnonzero(stuck):
        j, normals = stuck_on[k]
        first = row_of[j]
        before = (first >= 0) & (first < k) & stuck[np.maximum(first, 0)]
        if not before.any():
            continue
        away = normals[before].sum(axis=0)
        size = math.hypot(away[0], away[1])
        if size < 1e-9:
            continue
        if every is None:
            every = _each_way(np.ones(len(a), dtype=bool), a, b, ka, kb, dist, rel, len(pos))
        pair = every[0] == k
        n_all, bounds = _pair_limits(
            every[1][pair], every[2][pair], every[3][pair], vel, commanded, limits
        )
        back = _closest_feasible(GIVE_WAY_SPEED * away / size, n_all, bounds, limits.max_speed)
        # boxed in, backing off must not break the limits worse than staying
        if (
            float(np.min(n_all @ back - bounds))
            >= min(float(np.min(n_all @ out[k] - bounds)), 0.0) - 1e-12
        ):
            out[k] = back
            changed[k] = True
    return Filtered(out, changed, nearest)


def _pair_limits(
    j: np.ndarray,
    dist: np.ndarray,
    rel: np.ndarray,
    vel: np.ndarray,
    commanded: np.ndarray,
    limits: Limits,
) -> tuple[np.ndarray, np.ndarray]:
    """One follower's limits against the vehicles ``j`` (P,) at ``dist`` (P,) m and offset
    ``rel`` (P, 2) from it: rows n (unit, from each to it) and b with n · v ≥ b for its
    velocity v (see the module doc)."""
    normals = -rel / dist[:, None]
    allowed = _stop_speed(dist - limits.separation, limits.reaction, limits.brake)
    share = np.where(commanded[j], 0.5, 1.0)
    return normals, np.einsum("ij,ij->i", normals, vel[j, :2]) - share * allowed


def _neighbours(
    pos: np.ndarray, filtered: np.ndarray, known: np.ndarray, limits: Limits
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Every pair of known vehicles a < b (rows of ``pos``), one or both ``filtered``
    (N,), horizontally nearer than ``reach`` and vertically than the separation, in no
    order (``_each_way`` orders them). Returns a (P,), b (P,), the horizontal distance
    (P,), m, and the offset from a to b (P, 2), m. Found with a k-d tree: O(N log N),
    not O(N²)."""
    empty = np.zeros(0, dtype=int)
    others = np.flatnonzero(known)
    if not filtered.any() or len(others) < 2:
        return empty, empty, np.zeros(0), np.zeros((0, 2))
    if len(others) > MANY:
        near = cKDTree(pos[others, :2]).query_pairs(limits.reach, output_type="ndarray")
    else:  # a few: every pair at once is cheaper than a tree
        gap = pos[others, None, :2] - pos[None, others, :2]
        near = np.argwhere(np.triu(np.hypot(gap[..., 0], gap[..., 1]) <= limits.reach, 1))
    a, b = others[near].T  # a < b, as both ways find them
    rel = pos[b, :2] - pos[a, :2]
    dist = np.hypot(rel[:, 0], rel[:, 1])
    keep = (filtered[a] | filtered[b]) & (dist < limits.reach)
    keep &= np.abs(pos[b, 2] - pos[a, 2]) < limits.separation
    return a[keep], b[keep], dist[keep], rel[keep]


def _each_way(
    which: np.ndarray,
    a: np.ndarray,
    b: np.ndarray,
    ka: np.ndarray,
    kb: np.ndarray,
    dist: np.ndarray,
    rel: np.ndarray,
    n: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The pairs ``which`` (P,) of ``_neighbours`` (of ``n`` vehicles) seen from each
    filtered vehicle of them (``ka``, ``kb``: its row in the commands, or -1): follower
    k (Q,), the other vehicle j (Q,), their distance (Q,), m, and the offset from k's
    vehicle to j (Q, 2), m, in order of (k, j)."""
    from_a, from_b = which & (ka >= 0), which & (kb >= 0)
    ks = np.concatenate([ka[from_a], kb[from_b]])
    js = np.concatenate([b[from_a], a[from_b]])
    order = np.argsort(ks * n + js)
    d = np.concatenate([dist[from_a], dist[from_b]])
    r = np.concatenate([rel[from_a], -rel[from_b]])
    return ks[order], js[order], d[order], r[order]


def _time_to_go(ahead: np.ndarray, vel: np.ndarray) -> np.ndarray:
    """How long each vehicle flies ``ahead`` m at its velocity (N, 2), s (inf: on and on)."""
    speed = np.hypot(vel[:, 0], vel[:, 1])
    with np.errstate(divide="ignore", invalid="ignore"):
        t = ahead / speed
    return np.where(np.isnan(t), math.inf, t)


def _closest_exact(
    rel_pos: np.ndarray,
    mine: np.ndarray,
    my_times: np.ndarray,
    theirs: np.ndarray,
    their_times: np.ndarray,
    horizon: float,
) -> np.ndarray:
    """How near each pair comes within ``horizon`` s if each flies its velocity (``mine``,
    ``theirs`` (P, 2)) for its time (``my_times``, ``their_times`` (P,), s; then stops where
    it is), m; ``rel_pos`` (P, 2) from the first of each pair to the second. Exact: the
    pair's offset moves linearly between the instants either stops, so its least norm on
    each of those (at most three) pieces is a projection."""
    t1 = np.minimum(np.minimum(my_times, their_times), horizon)
    t2 = np.minimum(np.maximum(my_times, their_times), horizon)
    best = np.full(len(rel_pos), math.inf)
    start = rel_pos.astype(float)
    for t_from, t_to in ((np.zeros_like(t1), t1), (t1, t2), (t2, np.full_like(t2, horizon))):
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


def _stop_speed(gap: np.ndarray, reaction: float, brake: float) -> np.ndarray:
    """The speed a vehicle can close each ``gap`` (m) at and still stop within it, reacting
    after ``reaction`` s and braking at ``brake`` m/s²; a negative gap (too close
    already) gives a negative one, gap / reaction: the speed to open at."""
    closing = brake * (np.sqrt(reaction * reaction + 2.0 * np.maximum(gap, 0.0) / brake) - reaction)
    return np.where(gap <= 0.0, gap / reaction, closing)


#: Sides of the polygon (inscribed in the max_speed circle) a filtered command is kept in.
_SIDES = 16
_SIDE_NORMALS = -np.column_stack(
    [
        np.cos(np.arange(_SIDES) * 2 * math.pi / _SIDES),
        np.sin(np.arange(_SIDES) * 2 * math.pi / _SIDES),
    ]
)
#: Boxed in, each m/s of change from the command asked for costs this much slack (m/s):
#: the least bad command is not bought with a dash far to the side for a little more.
_CHANGE_COST = 0.1


def _closest_feasible(
    v: np.ndarray, normals: np.ndarray, bounds: np.ndarray, max_speed: float = math.inf
) -> np.ndarray:
    """The 2-vector closest to ``v`` with normals @ x ≥ bounds (rows) and no faster than
    ``max_speed`` (within the inscribed polygon of _SIDES sides); where no vector meets
    them all (a vehicle boxed in), the one that breaks the worst of them least, less
    _CHANGE_COST for each m/s it is changed by (in each axis), within the speed."""
    if np.all(normals @ v >= bounds - 1e-12) and math.hypot(v[0], v[1]) <= max_speed:
        return v
    k = len(bounds)
    nrm, bnd = normals, bounds
    if math.isfinite(max_speed):  # the speed limit as half-planes too: -u · x ≥ -s cos(π/K)
        nrm = np.vstack([normals, _SIDE_NORMALS])
        bnd = np.concatenate([bounds, np.full(_SIDES, -max_speed * math.cos(math.pi / _SIDES))])
    # the least change is v itself, a projection onto one limit, or a corner of two
    projections = v + np.maximum(bnd - nrm @ v, 0.0)[:, None] * nrm
    a, b = np.triu_indices(len(bnd), 1)
    det = nrm[a, 0] * nrm[b, 1] - nrm[a, 1] * nrm[b, 0]
    two = np.abs(det) > 1e-9
    a, b, det = a[two], b[two], det[two]
    corners = np.column_stack(
        [
            (bnd[a] * nrm[b, 1] - bnd[b] * nrm[a, 1]) / det,
            (nrm[a, 0] * bnd[b] - nrm[b, 0] * bnd[a]) / det,
        ]
    )
    cands = np.vstack([projections, corners])
    ok = np.min(cands @ nrm.T - bnd, axis=1) >= -1e-9
    if ok.any():
        return cands[np.flatnonzero(ok)[np.argmin(np.linalg.norm(cands[ok] - v, axis=1))]]
    # boxed in: maximise the smallest slack t (normals @ x − t ≥ bounds) less the change
    # (x, y, t, |x − v_x|, |y − v_y|), a small LP; the speed limit kept exactly
    sides = len(bnd) - k
    a_ub = np.vstack(
        [
            np.column_stack([-normals, np.ones(k), np.zeros((k, 2))]),
            np.column_stack([-nrm[k:], np.zeros((sides, 3))]),
            [
                [1.0, 0, 0, -1.0, 0],
                [-1.0, 0, 0, -1.0, 0],
                [0, 1.0, 0, 0, -1.0],
                [0, -1.0, 0, 0, -1.0],
            ],
        ]
    )
    b_ub = np.concatenate([-bounds, -bnd[k:], [v[0], -v[0], v[1], -v[1]]])
    lp = linprog(
        c=[0.0, 0.0, -1.0, _CHANGE_COST, _CHANGE_COST],
        A_ub=a_ub,
        b_ub=b_ub,
        bounds=[(None, None)] * 3 + [(0, None)] * 2,
        method="highs",
    )
    return lp.x[:2] if lp.status == 0 else v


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
