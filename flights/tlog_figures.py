"""Formation figures recomputed from a tlog's telemetry alone, independently of the GCS.

The ground station computes its own figures from its own picture of the
vehicles (gcs/metrics.py). This module is the referee: it reads the tlog
with pymavlink's ``mavutil`` (not the project's reader), takes each mission
vehicle's LOCAL_POSITION_NED and GPS_GLOBAL_ORIGIN, and works out from those
only:

* **sample instants**: each vehicle's ``time_boot_ms`` mapped onto the tlog's
  clock by the lower envelope of (received − boot time) over a few seconds,
  so datagrams that arrived late or bunched are put back where they were
  taken (a vehicle clock that drifts, like a lockstep PX4 under load, is
  followed too);
* **the common frame**: every vehicle's local position plus its origin's
  offset from the leader's origin, by ArduPilot's own flat-earth scaling
  (``Location::get_distance_NE``: 1e-7° of latitude is 0.011131884502 m); the
  origin is the vehicle's newest GPS_GLOBAL_ORIGIN as the formation starts,
  else its newest HOME_POSITION less home's local position (PX4's first home,
  before its EKF has an origin, is provisional);
* **the slots**: the leader's course from its own reported velocity, averaged
  over COURSE_WINDOW s around each instant (an EKF's velocity on a simulated GPS
  is noisy sample by sample), frozen below the mission's
  ``course_freeze_speed`` and trusted again above ``course_trust_speed`` (at
  the start, its heading), smoothed with the mission's ``course_tau``, less and
  less as the leader slows to the freeze speed, forwards and backwards (see
  ``_course``); slot i at p_L + R(ψ) s_i, slot down added to the leader's;
  with the mission's ``formation.reassign`` each instant's optimal matching of
  followers to slots (``_assigned``);
* **the formation phase**: from the first velocity setpoint the GCS sent to a
  follower to the end of the leader profile, cut into the profile's segments.

Figures: time to form (every follower within ``tolerance`` of its slot and
staying there ``hold`` s), RMS and peak error per segment once formed, the
minimum distance between any two vehicles over the whole phase, and mean
ground speeds per segment. Errors are 3-D distances to the slot point, m.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pymavlink import mavutil
from scipy.optimize import linear_sum_assignment

from mission.model import Mission
from mission.profile import LeaderProfile

#: ArduPilot's LOCATION_SCALING_FACTOR: metres per 1e-7 degree of latitude.
_SCALE = 0.011131884502145034
#: A follower is in its slot within this, m; formed once all stay in for HOLD s.
TOLERANCE = 0.3
HOLD = 3.0
#: Grid the figures are sampled on, Hz.
GRID_RATE = 50.0
#: Window of the lower envelope that maps vehicle time onto the tlog clock, s.
ENVELOPE_WINDOW = 4.0
#: The pace (vehicle seconds per tlog second) is taken over windows this long, s.
PACE_WINDOW = 5.0
#: The leader's velocity is averaged over this window, centred, for its course, s.
COURSE_WINDOW = 0.5
# SET_POSITION_TARGET_LOCAL_NED type_mask: velocity used (a formation setpoint, where
# takeoff and the OFFBOARD prestream send positions only)
_IGNORE_VEL = 0b111 << 3


class TlogFiguresError(ValueError):
    """The tlog lacks what the figures need (a vehicle's positions or origin, the phase)."""


@dataclass
class Track:
    """One vehicle's LOCAL_POSITION_NED samples: own frame, m and m/s; ``t`` on the tlog
    clock (s since the tlog's first record), placed at the instant each was taken."""

    sysid: int
    t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    pos: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    vel: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    #: Each sample's own time (``time_boot_ms``), s.
    boot: np.ndarray = field(default_factory=lambda: np.zeros(0))
    origin: tuple[float, float, float] | None = None  # lat deg, lon deg, alt m
    #: What ``origin`` came from: "GPS_GLOBAL_ORIGIN" or "HOME_POSITION".
    origin_source: str | None = None
    yaw: list[tuple[float, float]] = field(default_factory=list)  # (received t, rad)
    #: Largest correction of a sample's instant over its arrival time, s.
    max_delay: float = 0.0
    #: Its 99th percentile, s (a loaded machine's one stall shows in the largest only).
    p99_delay: float = 0.0


@dataclass
class Tlog:
    """What the figures need of a tlog."""

    tracks: dict[int, Track]
    #: Tlog time of the first velocity setpoint the GCS sent to a follower, s.
    formation_start: float | None
    t0: float  # Unix time of the first record, s
    path: str = ""  # where it was read from


def read_tlog(path: str | Path, sysids: list[int], followers: list[int], gcs_sysid: int = 255):
    """The mission vehicles' tracks and the formation's start from a tlog (mavutil)."""
    conn = mavutil.mavlink_connection(str(path), dialect="ardupilotmega", robust_parsing=True)
    raw: dict[int, list[tuple[float, float, tuple, tuple]]] = {s: [] for s in sysids}
    tracks = {s: Track(s) for s in sysids}
    # each vehicle's newest GPS_GLOBAL_ORIGIN, and home-derived origin, as the formation
    # starts (or the first after it)
    reported: dict[int, tuple[float, float, float]] = {}
    homes: dict[int, tuple[float, float, float]] = {}
    # after a reboot (time_boot_ms back by more than 5 s) the first origin reported since
    # (its EKF may have set a new one; _place_samples keeps only the newest boot's samples),
    # else the one before
    reported_before: dict[int, tuple[float, float, float]] = {}
    homes_before: dict[int, tuple[float, float, float]] = {}
    booted: dict[int, float] = {}
    t0 = None
    start = None
    types = ["LOCAL_POSITION_NED", "GPS_GLOBAL_ORIGIN", "HOME_POSITION", "ATTITUDE",
             "SET_POSITION_TARGET_LOCAL_NED"]  # fmt: skip
    while True:
        msg = conn.recv_match(type=types)
        if msg is None:
            break
        stamp = msg._timestamp
        if t0 is None:
            t0 = stamp
        src, comp = msg.get_srcSystem(), msg.get_srcComponent()
        kind = msg.get_type()
        if kind == "SET_POSITION_TARGET_LOCAL_NED":
            if (
                src == gcs_sysid
                and start is None
                and msg.target_system in followers
                and not msg.type_mask & _IGNORE_VEL
            ):
                start = stamp - t0
            continue
        if src not in tracks or comp != 1:
            continue
        tr = tracks[src]
        if kind == "LOCAL_POSITION_NED":
            boot = msg.time_boot_ms / 1000.0
            if src in booted and boot < booted[src] - 5.0:
                for now, old in ((reported, reported_before), (homes, homes_before)):
                    if src in now:
                        old[src] = now.pop(src)
            booted[src] = boot
            raw[src].append(
                (stamp - t0, msg.time_boot_ms / 1000.0, (msg.x, msg.y, msg.z),
                 (msg.vx, msg.vy, msg.vz))
            )  # fmt: skip
        elif kind == "GPS_GLOBAL_ORIGIN" and (start is None or src not in reported):
            reported[src] = (msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3)
        elif kind == "HOME_POSITION" and (start is None or src not in homes):
            # origin = home moved back by home's own local position
            lat, lon = msg.latitude * 1e-7, msg.longitude * 1e-7
            dlat = -msg.x / (_SCALE * 1e7)
            dlon = -msg.y / (_SCALE * 1e7 * math.cos(math.radians(lat)))
            homes[src] = (lat + dlat, lon + dlon, msg.altitude * 1e-3 + msg.z)
        elif kind == "ATTITUDE":
            tr.yaw.append((stamp - t0, msg.yaw))
    for now, old in ((reported, reported_before), (homes, homes_before)):
        for sysid, origin in old.items():
            now.setdefault(sysid, origin)
    for sysid, rows in raw.items():
        _place_samples(tracks[sysid], rows)
        tr = tracks[sysid]
        if sysid in reported:
            tr.origin, tr.origin_source = reported[sysid], "GPS_GLOBAL_ORIGIN"
        elif sysid in homes:
            tr.origin, tr.origin_source = homes[sysid], "HOME_POSITION"
    return Tlog(tracks, start, t0 or 0.0, str(path))


def read_flight(path: str | Path, mission: Mission, gcs_sysid: int | None = None) -> Tlog:
    """``read_tlog`` for ``mission``'s vehicles and GCS (its own sysid unless given)."""
    return read_tlog(
        path,
        [v.sysid for v in mission.vehicles],
        [v.sysid for v in mission.followers],
        mission.gcs.sysid if gcs_sysid is None else gcs_sysid,
    )


def _place_samples(tr: Track, rows: list) -> None:
    """Samples in vehicle-time order, each at the instant it was taken on the tlog clock."""
    if not rows:
        return
    recv = np.array([r[0] for r in rows])
    boot = np.array([r[1] for r in rows])
    pos = np.array([r[2] for r in rows], dtype=float)
    vel = np.array([r[3] for r in rows], dtype=float)
    # keep the newest run of boot time (after a reboot) and drop repeats
    restart = np.flatnonzero(np.diff(boot) < -5.0)
    first = restart[-1] + 1 if len(restart) else 0
    recv, boot, pos, vel = recv[first:], boot[first:], pos[first:], vel[first:]
    order = np.argsort(boot, kind="stable")
    recv, boot, pos, vel = recv[order], boot[order], pos[order], vel[order]
    keep = np.concatenate(([True], np.diff(boot) > 0))
    recv, boot, pos, vel = recv[keep], boot[keep], pos[keep], vel[keep]
    lag = recv - boot
    envelope = np.empty_like(lag)
    lo = 0
    hi = 0
    n = len(boot)
    # centred moving minimum over ENVELOPE_WINDOW of vehicle time
    half = ENVELOPE_WINDOW / 2.0
    window: deque[int] = deque()
    for k in range(n):
        while hi < n and boot[hi] <= boot[k] + half:
            while window and lag[window[-1]] >= lag[hi]:
                window.pop()
            window.append(hi)
            hi += 1
        while boot[lo] < boot[k] - half:
            lo += 1
        while window[0] < lo:
            window.popleft()
        envelope[k] = lag[window[0]]
    tr.t = boot + envelope
    tr.pos, tr.vel, tr.boot = pos, vel, boot
    delay = recv - tr.t
    tr.max_delay = float(np.max(delay))
    tr.p99_delay = float(np.quantile(delay, 0.99))


def _offset(reference: tuple[float, float, float], origin: tuple[float, float, float]):
    """NED offset of ``origin`` from ``reference`` (ArduPilot's flat-earth scaling), m."""
    dn = (origin[0] - reference[0]) * 1e7 * _SCALE
    de = (origin[1] - reference[1]) * 1e7 * _SCALE * math.cos(math.radians(reference[0]))
    return np.array([dn, de, reference[2] - origin[2]])


def interp(t: np.ndarray, times: np.ndarray, values: np.ndarray) -> np.ndarray:
    """``values`` (T', K) taken at ``times`` (T',) interpolated at ``t`` (T,), column by
    column; NaN outside."""
    out = np.empty((len(t), values.shape[1]))
    for k in range(values.shape[1]):
        out[:, k] = np.interp(t, times, values[:, k], left=math.nan, right=math.nan)
    return out


def figures(
    source: str | Path | Tlog,
    mission: Mission,
    *,
    tolerance: float = TOLERANCE,
    hold: float = HOLD,
    gcs_sysid: int | None = None,
    formed: float | None = None,
) -> dict:
    """The formation figures of a scripted-leader flight, from its tlog alone (see module doc):
    ``source`` is the tlog's path, or the tlog as :func:`read_flight` read it (to count
    its figures more than one way without reading it again).

    Returns ``time_to_form`` (s after the formation phase starts, None if never),
    ``phases`` (label, start, end, rms, peak, rms_all, peak_all, mean_speed),
    ``min_separation`` (distance, t, between), ``max_error_kept`` and
    ``followers`` (rms, peak once formed), ``origin_sources`` (what each vehicle's origin
    came from), ``paces`` (each vehicle's :func:`pace` over the phase) and ``pace`` (the
    slowest). The figures "once formed" count from ``formed`` (s into the phase) where it
    is given, to compare them with another count's over the same samples, else from the
    tlog's own time to form. Raises TlogFiguresError when a vehicle
    has no positions or no origin, or the phase never started.
    """
    leader_v = mission.leader_vehicle
    log = source if isinstance(source, Tlog) else read_flight(source, mission, gcs_sysid)
    path = log.path
    if log.formation_start is None:
        raise TlogFiguresError(f"{path}: the GCS never sent a follower a velocity setpoint")
    for v in mission.vehicles:
        tr = log.tracks[v.sysid]
        if len(tr.t) < 2:
            raise TlogFiguresError(f"{path}: no LOCAL_POSITION_NED from {v.name} ({v.sysid})")
        if tr.origin is None:
            raise TlogFiguresError(f"{path}: no GPS_GLOBAL_ORIGIN from {v.name} ({v.sysid})")
    ref = log.tracks[leader_v.sysid].origin
    start = log.formation_start
    t = start + np.arange(0.0, mission.flight_duration, 1.0 / GRID_RATE)
    common = {}
    vels = {}
    for v in mission.vehicles:
        tr = log.tracks[v.sysid]
        common[v.sysid] = interp(t, tr.t, tr.pos) + _offset(ref, tr.origin)
        vels[v.sysid] = interp(t, tr.t, tr.vel)
    yaw = [y for (ty, y) in log.tracks[leader_v.sysid].yaw if ty <= t[0]]
    out = track_figures(
        t - start, common, vels, yaw[-1] if yaw else mission.leader.heading, mission,
        tolerance=tolerance, hold=hold, formed=formed,
    )  # fmt: skip
    out["formation_start"] = start
    out["max_sample_delay"] = max(tr.max_delay for tr in log.tracks.values())
    out["p99_sample_delay"] = max(tr.p99_delay for tr in log.tracks.values())
    out["origin_sources"] = {v.name: log.tracks[v.sysid].origin_source for v in mission.vehicles}
    paces = {v.name: pace(log.tracks[v.sysid], t[0], t[-1]) for v in mission.vehicles}
    out["pace"] = min(paces.values()) if paces else None
    out["paces"] = paces
    return out


def pace(tr: Track, lo: float, hi: float, window: float = PACE_WINDOW) -> float:
    """How fast the vehicle's clock ran against the tlog's (the GCS's time) between tlog
    times ``lo`` and ``hi``: its own seconds per tlog second over the slowest ``window``
    (1.0 when it kept up; a simulator that cannot keep up with the speedup it was asked
    for runs below 1, and every timeout the GCS counts then comes early for it)."""
    sel = (tr.t >= lo) & (tr.t <= hi)
    t, boot = tr.t[sel], tr.boot[sel]
    if len(t) < 2:
        return 1.0
    whole = float((boot[-1] - boot[0]) / (t[-1] - t[0]))
    if t[-1] - t[0] < window:
        return whole
    # windows every quarter window, the last ending at the last sample; a window whose
    # samples span less than half of it (a gap in the telemetry) says nothing
    begin = np.append(np.arange(t[0], t[-1] - window, window / 4.0), t[-1] - window)
    i0 = np.searchsorted(t, begin)
    i1 = np.searchsorted(t, begin + window, side="right") - 1
    ok = (i1 > i0) & (t[i1] - t[i0] >= window / 2.0)
    if not ok.any():
        return whole
    return float(np.min((boot[i1[ok]] - boot[i0[ok]]) / (t[i1[ok]] - t[i0[ok]])))


def track_figures(
    rel: np.ndarray,
    common: dict[int, np.ndarray],
    vels: dict[int, np.ndarray],
    heading: float,
    mission: Mission,
    *,
    tolerance: float = TOLERANCE,
    hold: float = HOLD,
    formed: float | None = None,
) -> dict:
    """The formation figures of vehicles' tracks on a grid of GRID_RATE.

    ``rel`` (T,) s into the formation phase; ``common[sysid]`` (T, 3) positions in
    the common frame, NED m, and ``vels[sysid]`` (T, 3) velocities, NED m/s (NaN
    where unknown); ``heading`` the leader's yaw as the phase starts, rad (its frame
    until its course is trusted); ``formed`` as in :func:`figures`. Returns the keys of
    :func:`figures` but ``max_sample_delay``, ``p99_sample_delay``, ``origin_sources``
    and the paces.
    """
    leader_v = mission.leader_vehicle
    followers = list(mission.followers)
    sysids = [v.sysid for v in mission.vehicles]
    lpos, lvel = common[leader_v.sysid], vels[leader_v.sysid]
    course = _course(len(rel), lvel, heading, mission)
    slots = np.array([v.slot for v in followers], dtype=float)
    c, s = np.cos(course), np.sin(course)
    where = np.stack([common[v.sysid] for v in followers], axis=1)  # (T, M, 3)
    targets = np.empty_like(where)
    for i, (f, r, d) in enumerate(slots):
        targets[:, i] = np.stack([lpos[:, 0] + c * f - s * r, lpos[:, 1] + s * f + c * r,
                                  lpos[:, 2] + d], axis=1)  # fmt: skip
    if mission.formation.reassign:
        targets = _assigned(where, targets)
    err = np.linalg.norm(targets - where, axis=2)
    found = _time_to_form(rel, err, tolerance, hold)
    since = found if formed is None else formed
    after = rel >= since if since is not None else np.zeros(len(rel), dtype=bool)
    names = [v.name for v in mission.vehicles]
    speeds = np.stack([np.hypot(vels[s_][:, 0], vels[s_][:, 1]) for s_ in sysids], axis=1)
    phases = []
    profile = LeaderProfile(mission.leader)
    for k, (a, b, label) in enumerate(profile.labels()):
        rows = (rel >= a) & (rel < b)
        if not rows.any():
            continue
        kept = rows & after
        phases.append(
            {
                "segment": k,
                "label": label,
                "start": a,
                "end": b,
                "rms": _rms(err[kept]),
                "peak": _peak(err[kept]),
                "rms_all": _rms(err[rows]),
                "peak_all": _peak(err[rows]),
                "mean_speed": {n: _mean(speeds[rows, j]) for j, n in enumerate(names)},
            }
        )
    positions = np.stack([common[s_] for s_ in sysids], axis=1)  # (T, N, 3)
    diff = positions[:, :, None, :] - positions[:, None, :, :]
    dist = np.linalg.norm(diff, axis=3)
    n = len(sysids)
    dist[:, np.arange(n), np.arange(n)] = math.inf
    dist = np.where(np.isfinite(dist), dist, math.inf)
    k = int(np.argmin(dist.min(axis=(1, 2))))
    i, j = np.unravel_index(int(np.argmin(dist[k])), (n, n))
    return {
        "time_to_form": found,
        "max_error_kept": _peak(err[after]),
        "phases": phases,
        "followers": {
            v.name: {"rms": _rms(err[after, q]), "peak": _peak(err[after, q])}
            for q, v in enumerate(followers)
        },
        "min_separation": {
            "distance": float(dist[k, i, j]),
            "t": float(rel[k]),
            "between": [names[i], names[j]],
        },
    }


def _assigned(where: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """``targets`` (T, M, 3) reordered at each instant so that follower i's is the slot
    the optimal assignment (least sum of horizontal distances) gives it then: with
    ``formation.reassign`` the slots are anyone's, and a formation is formed when every
    slot has a follower in it (the followers not heard then get none). The GCS hands
    them out at assembly and after a reversal (gcs/safety.py); once formed the two
    agree."""
    out = np.full_like(targets, math.nan)
    for k in range(len(where)):
        known = np.flatnonzero(np.all(np.isfinite(where[k]), axis=1))  # heard then
        if not len(known) or not np.all(np.isfinite(targets[k])):
            continue
        cost = np.linalg.norm(where[k, known, None, :2] - targets[k, None, :, :2], axis=2)
        rows, cols = linear_sum_assignment(cost)
        out[k, known[rows]] = targets[k, cols]
    return out


def _course(count: int, lvel: np.ndarray, heading: float, mission: Mission) -> np.ndarray:
    """The leader's course on the grid, as the mission defines the formation's frame.

    The direction of its velocity averaged over COURSE_WINDOW, centred; trusted
    above ``course_trust_speed`` and frozen below ``course_freeze_speed``
    (hysteresis; before it is first trusted, its heading); smoothed, from the first
    trusted sample on (as the GCS's law, gcs/formation.py), with time
    constant ``course_tau`` / w, where w = ((v − freeze)/(trust − freeze))² below the
    trust speed (1 above), forwards and then backwards in time, so a steady turn
    is not delayed.
    """
    p = mission.formation
    width = max(round(COURSE_WINDOW * GRID_RATE), 1)
    kernel = np.ones(width) / width
    lvel = np.stack(
        [np.convolve(np.nan_to_num(lvel[:, k]), kernel, mode="same") for k in (0, 1)], axis=1
    )
    speed = np.hypot(lvel[:, 0], lvel[:, 1])
    measured = np.arctan2(lvel[:, 1], lvel[:, 0])
    span = p.course_trust_speed - p.course_freeze_speed
    weight = np.clip((speed - p.course_freeze_speed) / span, 0.0, 1.0) ** 2
    step = weight / GRID_RATE
    gain = np.ones(count) if p.course_tau == 0 else step / (p.course_tau + step)
    psi = heading
    forward = np.empty(count)
    trusted = np.zeros(count, dtype=bool)
    was = False
    for k in range(count):
        now = speed[k] >= p.course_freeze_speed if was else speed[k] > p.course_trust_speed
        if now:
            turn = _wrap(measured[k] - psi)
            flip = p.reassign and abs(turn) >= p.reassign_turn and speed[k] > p.course_trust_speed
            psi += turn if flip else turn * gain[k]
        forward[k] = psi
        trusted[k] = was = now
    course = forward.copy()
    for k in range(count - 2, -1, -1):
        back = _wrap(forward[k] - course[k + 1])
        if trusted[k] and trusted[k + 1] and not (p.reassign and abs(back) >= p.reassign_turn):
            course[k] = course[k + 1] + back * gain[k]
    return course


def _wrap(angle: float) -> float:
    """``angle`` in [−π, π), rad."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def _time_to_form(rel: np.ndarray, err: np.ndarray, tolerance: float, hold: float):
    inside = np.all(np.nan_to_num(err, nan=math.inf) <= tolerance, axis=1)
    begin = None
    for k in range(len(rel)):
        if not inside[k]:
            begin = None
            continue
        if begin is None:
            begin = k
        if rel[k] - rel[begin] >= hold:
            return float(rel[begin])
    return None


def _rms(x: np.ndarray) -> float | None:
    x = x[np.isfinite(x)]
    return float(np.sqrt(np.mean(x * x))) if x.size else None


def _peak(x: np.ndarray) -> float | None:
    x = x[np.isfinite(x)]
    return float(np.max(x)) if x.size else None


def _mean(x: np.ndarray) -> float | None:
    x = x[np.isfinite(x)]
    return float(np.mean(x)) if x.size else None
