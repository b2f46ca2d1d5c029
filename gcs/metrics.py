"""Formation figures: time to form, slot error per phase and per follower, separation.

``FlightMetrics`` takes one sample per control cycle (time since the
formation phase started, the leader's profile segment, every follower's slot
error, every vehicle's position) and summarises them the way the paper and
the issue state their figures:

* **time to form**: the first time every follower is within ``tolerance``
  (0.3 m) of its slot and stays there for ``hold`` (3 s);
* **kept** figures (``rms``, ``peak`` per phase and per follower): from the
  moment the formation is formed (keeping it, not forming it); ``rms_all``
  and ``peak_all`` cover every sample. flights/tlog_figures.py recomputes the
  same figures from the tlog's telemetry alone;
* **minimum separation** between any two vehicles, leader included, over the
  whole formation phase;
* **mean ground speed** of every vehicle per phase (paper Fig. 11: in a turn
  the outer followers fly faster than the leader, the inner ones slower).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

#: A follower is "in its slot" within this distance, m (the issue's 0.3 m).
FORM_TOLERANCE = 0.3
#: ... and formed once every follower has stayed in its slot this long, s.
FORM_HOLD = 3.0
#: Up to this many vehicles, the closest pair is found among every pair; above, by a tree.
FEW = 48


class _Errors:
    """Running squared sum, count and peak of the finite slot errors of M followers, m:
    O(M) memory however long the flight."""

    def __init__(self, m: int) -> None:
        self.sq = np.zeros(m)
        self.n = np.zeros(m, dtype=np.int64)
        self.peak = np.full(m, -math.inf)

    def add(self, errors: np.ndarray) -> None:
        ok = np.isfinite(errors)
        e = np.where(ok, errors, 0.0)
        self.sq += e * e
        self.n += ok
        self.peak = np.maximum(self.peak, np.where(ok, errors, -math.inf))

    def rms(self, i: int | None = None) -> float | None:
        """Over every follower (``i`` None) or follower ``i``; None with no sample."""
        sq, n = (self.sq.sum(), self.n.sum()) if i is None else (self.sq[i], self.n[i])
        return float(math.sqrt(sq / n)) if n else None

    def max(self, i: int | None = None) -> float | None:
        n = self.n.sum() if i is None else self.n[i]
        return float(self.peak.max() if i is None else self.peak[i]) if n else None


@dataclass
class _Phase:
    """One leader segment's running figures: all samples, the kept ones, mean speeds."""

    label: str
    start: float
    end: float
    all: _Errors
    kept: _Errors
    speed_sum: np.ndarray
    speed_n: np.ndarray


class FlightMetrics:
    """Slot errors (m) and positions (common frame NED, m) sampled during the formation
    phase, kept as running figures: memory does not grow with the flight's length (a
    254-vehicle hour is the same few kilobytes as a minute). Only the samples since the
    formation last came inside the tolerance are held, until it is formed (at most
    ``hold`` s of them), since they are kept figures once it is."""

    def __init__(
        self,
        followers: list[str],
        vehicles: list[str],
        tolerance: float = FORM_TOLERANCE,
        hold: float = FORM_HOLD,
    ) -> None:
        self.followers = followers
        self.vehicles = vehicles
        self.tolerance = tolerance
        self.hold = hold
        self.samples = 0
        self.first_t = math.nan
        self.last_t = math.nan
        self.formed_at: float | None = None
        self._run: list[tuple[int, np.ndarray]] = []  # since coming inside, until formed
        self._run_start = math.nan
        self._phases: dict[int, _Phase] = {}
        m = len(followers)
        self._kept = _Errors(m)
        self._all = _Errors(m)
        self.min_sep = math.inf
        self.min_sep_t = math.nan
        self.min_pair = (-1, -1)

    def add(
        self,
        t: float,
        segment: int,
        label: str,
        errors: np.ndarray,
        positions: np.ndarray,
        speeds: np.ndarray,
    ) -> None:
        """One sample: errors (M,) m, NaN where unknown; positions (N, 3) and ground speeds
        (N,) m/s of every vehicle, NaN where unknown."""
        errors = np.asarray(errors, dtype=float)
        speeds = np.asarray(speeds, dtype=float)
        if not self.samples:
            self.first_t = t
        self.samples += 1
        self.last_t = t
        phase = self._phases.get(segment)
        if phase is None:
            m, n = len(self.followers), len(self.vehicles)
            phase = _Phase(label, t, t, _Errors(m), _Errors(m), np.zeros(n), np.zeros(n, int))
            self._phases[segment] = phase
        phase.end = t
        phase.all.add(errors)
        self._all.add(errors)
        ok = np.isfinite(speeds)
        phase.speed_sum += np.where(ok, speeds, 0.0)
        phase.speed_n += ok
        self._keep(t, segment, errors)
        sep, pair = min_separation(positions)
        if sep < self.min_sep:
            self.min_sep, self.min_sep_t, self.min_pair = sep, t, pair

    def _keep(self, t: float, segment: int, errors: np.ndarray) -> None:
        """Kept figures: from the first instant every follower came within the tolerance
        and stayed there ``hold`` s (the time to form) on."""
        if self.formed_at is not None:
            self._keep_sample(segment, errors)
            return
        if not np.all(np.nan_to_num(errors, nan=math.inf) <= self.tolerance):
            self._run.clear()
            return
        if not self._run:
            self._run_start = t
        self._run.append((segment, errors.copy()))
        if t - self._run_start >= self.hold:
            self.formed_at = self._run_start
            for seg, e in self._run:
                self._keep_sample(seg, e)
            self._run.clear()

    def _keep_sample(self, segment: int, errors: np.ndarray) -> None:
        self._kept.add(errors)
        self._phases[segment].kept.add(errors)

    def time_to_form(self) -> float | None:
        """First time every follower is within tolerance and stays so for ``hold`` s, s."""
        return self.formed_at

    def summary(self) -> dict:
        """The figures as plain data (JSON-ready)."""
        if not self.samples:
            return {"samples": 0}
        formed = self.formed_at
        out: dict = {
            "samples": self.samples,
            "duration": float(self.last_t - self.first_t),
            "time_to_form": formed,
            "kept_from": formed,
            "max_error_kept": self._kept.max(),
        }
        phases = []
        for s in sorted(self._phases):
            p = self._phases[s]
            with np.errstate(invalid="ignore", divide="ignore"):
                mean = p.speed_sum / p.speed_n
            phases.append(
                {
                    "segment": s,
                    "label": p.label,
                    "start": float(p.start),
                    "end": float(p.end),
                    "rms": p.kept.rms(),
                    "peak": p.kept.max(),
                    "rms_all": p.all.rms(),
                    "peak_all": p.all.max(),
                    "mean_speed": {
                        name: float(mean[i]) if p.speed_n[i] else None
                        for i, name in enumerate(self.vehicles)
                    },
                }
            )
        out["phases"] = phases
        out["followers"] = {
            name: {
                "rms": self._kept.rms(i),
                "peak": self._kept.max(i),
                "peak_all": self._all.max(i),
            }
            for i, name in enumerate(self.followers)
        }
        if math.isfinite(self.min_sep):
            i, j = self.min_pair
            out["min_separation"] = {
                "distance": float(self.min_sep),
                "t": float(self.min_sep_t),
                "between": [self.vehicles[i], self.vehicles[j]],
            }
        else:
            out["min_separation"] = None
        return out


def min_separation(positions: np.ndarray) -> tuple[float, tuple[int, int]]:
    """Smallest distance between two known positions (rows with NaN are skipped), m, and
    the pair (the lower row first). Above FEW vehicles, each one's nearest neighbour from a
    k-d tree: O(N log N), not the O(N²) of every pair."""
    p = np.asarray(positions, dtype=float)
    known = np.flatnonzero(np.all(np.isfinite(p), axis=1))
    if len(known) < 2:
        return math.nan, (-1, -1)
    q = p[known]
    if len(q) <= FEW:  # every pair at once, cheaper than a tree for a few
        gap = q[:, None, :] - q[None, :, :]
        d2 = np.einsum("ijk,ijk->ij", gap, gap)
        np.fill_diagonal(d2, math.inf)
        a, b = np.unravel_index(int(np.argmin(d2)), d2.shape)
        i, j = sorted((int(known[a]), int(known[b])))
        return float(np.linalg.norm(p[i] - p[j])), (i, j)
    dist, idx = cKDTree(q).query(q, k=2)
    # the first neighbour is the point itself, unless another one sits exactly on it
    other = np.where(idx[:, 0] == np.arange(len(q)), idx[:, 1], idx[:, 0])
    a = int(np.argmin(dist[:, 1]))
    i, j = sorted((int(known[a]), int(known[other[a]])))
    return float(np.linalg.norm(p[i] - p[j])), (i, j)
