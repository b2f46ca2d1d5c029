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
from dataclasses import dataclass, field

import numpy as np

#: A follower is "in its slot" within this distance, m (the issue's 0.3 m).
FORM_TOLERANCE = 0.3
#: ... and formed once every follower has stayed in its slot this long, s.
FORM_HOLD = 3.0


@dataclass
class FlightMetrics:
    """Slot errors (m) and positions (common frame NED, m) sampled during the formation phase."""

    followers: list[str]
    vehicles: list[str]
    tolerance: float = FORM_TOLERANCE
    hold: float = FORM_HOLD
    t: list[float] = field(default_factory=list)
    segment: list[int] = field(default_factory=list)
    label: list[str] = field(default_factory=list)
    errors: list[np.ndarray] = field(default_factory=list)
    min_sep: list[float] = field(default_factory=list)
    min_pair: list[tuple[int, int]] = field(default_factory=list)
    speeds: list[np.ndarray] = field(default_factory=list)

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
        self.t.append(t)
        self.speeds.append(np.asarray(speeds, dtype=float).copy())
        self.segment.append(segment)
        self.label.append(label)
        self.errors.append(np.asarray(errors, dtype=float).copy())
        sep, pair = min_separation(positions)
        self.min_sep.append(sep)
        self.min_pair.append(pair)

    def time_to_form(self) -> float | None:
        """First time every follower is within tolerance and stays so for ``hold`` s, s."""
        if not self.t:
            return None
        t = np.array(self.t)
        inside = np.all(
            np.nan_to_num(np.array(self.errors), nan=math.inf) <= self.tolerance, axis=1
        )
        start = None
        for k in range(len(t)):
            if not inside[k]:
                start = None
                continue
            if start is None:
                start = k
            if t[k] - t[start] >= self.hold:
                return float(t[start])
        return None

    def summary(self) -> dict:
        """The figures as plain data (JSON-ready)."""
        if not self.t:
            return {"samples": 0}
        t = np.array(self.t)
        err = np.array(self.errors)
        formed = self.time_to_form()
        kept_from = formed if formed is not None else math.inf
        out: dict = {
            "samples": len(t),
            "duration": float(t[-1] - t[0]),
            "time_to_form": formed,
            "kept_from": kept_from if formed is not None else None,
        }
        after = t >= kept_from
        out["max_error_kept"] = _peak(err[after]) if after.any() else None
        phases = []
        seg = np.array(self.segment)
        speeds = np.array(self.speeds)
        for s in sorted(set(self.segment)):
            rows = seg == s
            label = self.label[int(np.argmax(rows))]
            settled = rows & after
            phases.append(
                {
                    "segment": s,
                    "label": label,
                    "start": float(t[rows][0]),
                    "end": float(t[rows][-1]),
                    "rms": _rms(err[settled]) if settled.any() else None,
                    "peak": _peak(err[settled]) if settled.any() else None,
                    "rms_all": _rms(err[rows]),
                    "peak_all": _peak(err[rows]),
                    "mean_speed": {
                        name: _mean(speeds[rows, i]) for i, name in enumerate(self.vehicles)
                    },
                }
            )
        out["phases"] = phases
        out["followers"] = {
            name: {
                "rms": _rms(err[after, i]) if after.any() else None,
                "peak": _peak(err[after, i]) if after.any() else None,
                "peak_all": _peak(err[:, i]),
            }
            for i, name in enumerate(self.followers)
        }
        k = int(np.nanargmin(self.min_sep)) if np.isfinite(self.min_sep).any() else None
        if k is not None:
            i, j = self.min_pair[k]
            out["min_separation"] = {
                "distance": float(self.min_sep[k]),
                "t": float(t[k]),
                "between": [self.vehicles[i], self.vehicles[j]],
            }
        else:
            out["min_separation"] = None
        return out


def min_separation(positions: np.ndarray) -> tuple[float, tuple[int, int]]:
    """Smallest distance between two known positions (rows with NaN are skipped), m.

    Squared distances come from one matrix product on centred positions (fast
    for hundreds of vehicles); the winning pair's distance is then recomputed
    exactly.
    """
    p = np.asarray(positions, dtype=float)
    known = np.flatnonzero(np.all(np.isfinite(p), axis=1))
    if len(known) < 2:
        return math.nan, (-1, -1)
    q = p[known] - p[known].mean(axis=0)
    sq = np.einsum("ij,ij->i", q, q)
    d2 = sq[:, None] + sq[None, :] - 2.0 * (q @ q.T)
    np.fill_diagonal(d2, math.inf)
    a, b = np.unravel_index(int(np.argmin(d2)), d2.shape)
    i, j = int(known[a]), int(known[b])
    return float(np.linalg.norm(p[i] - p[j])), (i, j)


def _rms(x: np.ndarray) -> float | None:
    x = x[np.isfinite(x)]
    return float(np.sqrt(np.mean(x * x))) if x.size else None


def _mean(x: np.ndarray) -> float | None:
    x = x[np.isfinite(x)]
    return float(np.mean(x)) if x.size else None


def _peak(x: np.ndarray) -> float | None:
    x = x[np.isfinite(x)]
    return float(np.max(x)) if x.size else None
