"""Formation figures of an in-process flight from the simulator's truth.

With telemetry noise (a mission's ``environment.noise``) the vehicles'
reports, and so the GCS's own figures and a tlog's, carry the noise; the
formation actually flown is the simulator's. ``TruthRecorder`` is an
``on_frame`` hook for ``flights.run.fly_offline`` that keeps every vehicle's
true position and velocity each 10 ms frame; ``figures`` puts them on the
grid of flights/tlog_figures.py and computes the same figures
(``track_figures``), so a noisy flight and a tlog are judged alike.
"""

from __future__ import annotations

import numpy as np

from flights.tlog_figures import GRID_RATE, interp, track_figures
from mission.model import Mission


class TruthRecorder:
    """on_frame(sim, station) hook: true states (world NED, the common frame) per frame."""

    def __init__(self) -> None:
        self.t: list[float] = []
        self.pos: list[np.ndarray] = []
        self.vel: list[np.ndarray] = []
        self.sysids: list[int] = []
        #: Simulation time the GCS's formation phase started at, s (None: not yet).
        self.start: float | None = None
        self.heading = 0.0

    def __call__(self, sim, station) -> None:
        if not self.sysids:
            self.sysids = [s.sysid for s in sim.specs]
        self.t.append(sim.t)
        self.pos.append(sim.vehicles.pos.copy())
        self.vel.append(sim.vehicles.vel.copy())
        m = station.manager
        if self.start is None and m.formation_start is not None:
            self.start = m.formation_start
            leader = sim.index_of(m.mission.leader_vehicle.sysid)
            self.heading = float(sim.vehicles.euler()[leader, 2])

    def figures(self, mission: Mission) -> dict:
        """The formation figures of the true flight (flights/tlog_figures.py's keys)."""
        if self.start is None:
            raise ValueError("the formation phase never started")
        t = np.array(self.t)
        pos, vel = np.array(self.pos), np.array(self.vel)  # (T, N, 3)
        rel = np.arange(0.0, mission.flight_duration, 1.0 / GRID_RATE)
        grid = self.start + rel
        common, vels = {}, {}
        for j, sysid in enumerate(self.sysids):
            common[sysid] = interp(grid, t, pos[:, j])
            vels[sysid] = interp(grid, t, vel[:, j])
        out = track_figures(rel, common, vels, self.heading, mission)
        out["formation_start"] = self.start
        return out
