"""What the operator's web view shows, as plain JSON-ready data (gcs/web.py sends it).

Positions are in the mission's common NED frame, metres (``[north, east, down]``),
headings in degrees clockwise from north, times in GCS (flight) seconds. ``state``
is the view of one instant: the phase and its progress, a row per vehicle (name,
sysid, autopilot, mode, armed, what it is doing, slot error, telemetry age,
position, heading, velocity, where its slot is), the link counters. ``hello`` is
what a page needs once: the vehicles, the scripted leader's planned path, and the
last minute of tracks and slot errors, so a page opened mid-flight has its past.
No I/O here: the manager is read, never changed.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any

import numpy as np

from gcs import autopilots as ap
from gcs.fleet import VehicleState
from gcs.manager import Manager, Phase, Step
from gcs.metrics import min_separation

#: The history a page gets when it opens: this long, one sample this often, s.
HISTORY = 60.0
HISTORY_EVERY = 0.5
#: The planned path is drawn from points this far apart in time, s.
PATH_EVERY = 0.5


def _values(a: np.ndarray) -> list[float | None]:
    """``a`` rounded to the centimetre, None where unknown (NaN)."""
    return [None if x != x else x for x in np.round(a, 2).tolist()]


def _rows(a: np.ndarray) -> list[list[float] | None]:
    """Each row of ``a`` rounded to the centimetre as a list, None where unknown (NaN)."""
    known = np.isfinite(a).all(axis=1)
    return [r if ok else None for r, ok in zip(np.round(a, 2).tolist(), known, strict=True)]


class Snapshots:
    """The view of one flight's manager, instant by instant, with its recent past."""

    def __init__(self, manager: Manager) -> None:
        self.m = manager
        self._history: deque[tuple[float, dict[int, list[float]], list[float | None]]] = deque(
            maxlen=int(HISTORY / HISTORY_EVERY)
        )
        self._next_sample = -math.inf
        self._path_key: tuple | None = None
        self._path: list[list[float]] | None = None
        self.path_version = 0

    # ---- one instant ------------------------------------------------------------------------
    def state(self, now: float, links: dict[str, dict[str, int]]) -> dict[str, Any]:
        """The view at GCS time ``now``; ``links``: each link's counters by its name."""
        m = self.m
        # slots and errors only of followers flying the formation now (a hold flies none)
        flying = [
            (i, f) for i, f in enumerate(m.followers)
            if m.phase == Phase.FORMATION and m.paused_since is None
            and f.sysid not in m.held and f.sysid not in m.operator_landed
        ]  # fmt: skip
        states = list(m.fleet.vehicles.values())
        row = {s.sysid: k for k, s in enumerate(states)}
        # every vector of every vehicle rounded at once: (N, 3) arrays, NaN where unknown
        n = len(states)
        pos, vel, slot = (
            np.full((n, 3), math.nan),
            np.full((n, 2), math.nan),
            np.full((n, 3), math.nan),
        )
        err, age, yaw = np.full(n, math.nan), np.full(n, math.nan), np.zeros(n)
        for k, s in enumerate(states):
            if s.common_pos is not None:
                pos[k] = s.common_pos
            if s.local_vel is not None:
                vel[k] = s.local_vel[:2]
            if s.sample_at is not None:
                age[k] = s.age(now)
            yaw[k] = s.yaw
        for i, f in flying:
            err[row[f.sysid]] = m.last_errors[i]
            if m.last_command is not None:
                slot[row[f.sysid]] = m.last_command.slot_pos[i]
        columns = zip(
            _rows(pos), _rows(vel), _rows(slot), _values(err), _values(age),
            np.round(np.degrees(yaw), 1).tolist(), strict=True,
        )  # fmt: skip
        vehicles = [self._vehicle(s, now, *c) for s, c in zip(states, columns, strict=True)]
        known = [v["pos"] for v in vehicles if v["pos"] is not None]
        closest = min_separation(np.array(known))[0] if len(known) > 1 else math.nan
        self.sample(now)
        return {
            "type": "state",
            "t": round(now, 2),
            **self._progress(now),
            "vehicles": vehicles,
            "closest": None if math.isnan(closest) else round(closest, 2),
            "links": links,
            "avoidance": {"cycles": m.avoiding_cycles, "reassignments": m.reassignments},
            "path_version": self._update_path(),
        }

    def sample(self, now: float) -> None:
        """Keep the recent past (for a page opened later): positions and slot errors every
        HISTORY_EVERY s, with or without a page open."""
        if now < self._next_sample:
            return
        self._next_sample = now + HISTORY_EVERY
        m = self.m
        flying = m.phase == Phase.FORMATION and m.paused_since is None
        positions = {
            s.sysid: [round(float(s.common_pos[0]), 2), round(float(s.common_pos[1]), 2)]
            for s in m.fleet.vehicles.values()
            if s.common_pos is not None and np.all(np.isfinite(s.common_pos))
        }
        errors = [
            round(float(e), 2)
            if flying and math.isfinite(e) and f.sysid not in m.held | m.operator_landed
            else None
            for f, e in zip(m.followers, m.last_errors, strict=True)
        ]
        self._history.append((round(now, 2), positions, errors))

    def _progress(self, now: float) -> dict[str, Any]:
        m = self.m
        out: dict[str, Any] = {
            "phase": m.phase.value,
            "paused": m.paused_since is not None,
            "end_reason": m.end_reason,
            "progress": None,
        }
        if m.phase == Phase.FORMATION and m.formation_start is not None:
            t_rel = m.paused_since if m.paused_since is not None else now
            t = min(max(t_rel - m.formation_start, 0.0), m.mission.flight_duration)
            label = m.profile.at(t).label if m.profile is not None else "external leader"
            out["progress"] = {
                "t": round(t, 1),
                "duration": m.mission.flight_duration,
                "label": label,
            }
        return out

    def _vehicle(
        self,
        s: VehicleState,
        now: float,
        pos: list[float] | None,
        vel: list[float] | None,
        slot: list[float] | None,
        error: float | None,
        age: float | None,
        yaw: float,
    ) -> dict[str, Any]:
        return {
            "sysid": s.sysid,
            "name": s.name,
            "role": s.vehicle.role,
            "autopilot": s.flavour or "?",
            "mode": self._mode(s),
            "armed": s.armed,
            "state": self._doing(s, now),
            "error": error,
            "age": age,
            "pos": pos,
            "yaw": yaw,
            "vel": vel,
            "slot": slot,
        }

    @staticmethod
    def _mode(s: VehicleState) -> str | None:
        if s.heartbeat_at is None:
            return None
        return ap.dialect_for(s.flavour).mode_name(s.custom_mode)

    def _doing(self, s: VehicleState, now: float) -> str:
        """What the vehicle is doing, as the operator reads it."""
        m = self.m
        if s.name in m.lost:
            return "lost"
        if s.sysid in m.operator_landed:
            return "landing (operator)"
        if s.heartbeat_at is None:
            return "not heard"
        if s.sample_at is not None and not s.fresh(now, m.gcs.stale_timeout):
            return "stale"
        if m.phase == Phase.FORMATION:
            if m.paused_since is not None or s.sysid in m.held:
                return "holding (operator)"
            if m.tasks[s.sysid].step == Step.READY:
                return "leading" if s.vehicle.is_leader else "in formation"
        if m.phase in (Phase.END, Phase.DONE):
            return m.end_action
        return m.tasks[s.sysid].step.value

    # ---- once per page ----------------------------------------------------------------------
    def hello(self, now: float) -> dict[str, Any]:
        """What a page needs once: the mission, the planned path, the recent past."""
        m = self.m
        tracks: dict[int, list[list[float]]] = {}
        for _, positions, _ in self._history:
            for sysid, ne in positions.items():
                tracks.setdefault(sysid, []).append(ne)
        return {
            "type": "hello",
            "t": round(now, 2),
            "mission": m.mission.name,
            "duration": m.mission.flight_duration,
            "vehicles": [
                {"sysid": v.sysid, "name": v.name, "role": v.role} for v in m.mission.vehicles
            ],
            "followers": [f.sysid for f in m.followers],
            "path": self.path(),
            "path_version": self._update_path(),
            "tracks": tracks,
            "errors": [[t, *e] for t, _, e in self._history],
            "reference": None
            if m.mission.reference is None
            else {"lat": m.mission.reference.lat, "lon": m.mission.reference.lon},
        }

    def path(self) -> list[list[float]] | None:
        """The scripted leader's planned path, [north, east] points, once the formation
        has started (None before, and for an external leader)."""
        self._update_path()
        return self._path

    def _update_path(self) -> int:
        """Recompute the path when its anchor moved (the start, a resume); its version."""
        m = self.m
        leader = m.fleet.leader
        start = m.leader_start
        if m.profile is None or start is None or leader.origin_offset is None:
            return self.path_version
        key = (m.formation_start, tuple(start), tuple(leader.origin_offset))
        if key != self._path_key:
            self._path_key = key
            offset = start[:2] + leader.origin_offset[:2]
            times = np.arange(0.0, m.mission.flight_duration + PATH_EVERY / 2, PATH_EVERY)
            points = [offset + m.profile.path(float(t)) for t in times]
            self._path = [[round(float(n), 2), round(float(e), 2)] for n, e in points]
            self.path_version += 1
        return self.path_version
