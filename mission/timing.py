"""A fixed histogram of durations, for timings measured inside long live runs.

Both sides use it: the simulator for how late its frames ran against the wall clock, the
ground station for how long its control cycles took. Fixed bins, so memory does not grow
however long the flight; quantiles are read to the bin above (and never past the maximum,
which is kept exactly).
"""

from __future__ import annotations

import numpy as np


class Histogram:
    """Durations, s, counted in ``bins`` bins of ``width`` s; longer ones in the last."""

    def __init__(self, width: float, bins: int) -> None:
        self.width = width
        self.counts = np.zeros(bins + 1, dtype=np.int64)
        self.max = 0.0

    def add(self, duration: float) -> None:
        duration = max(duration, 0.0)
        self.max = max(self.max, duration)
        self.counts[min(int(duration / self.width), len(self.counts) - 1)] += 1

    @property
    def count(self) -> int:
        return int(self.counts.sum())

    def quantile(self, q: float) -> float:
        """The ``q`` quantile, s (to the bin above; 0 with nothing counted)."""
        n = self.count
        if not n:
            return 0.0
        i = int(np.searchsorted(np.cumsum(self.counts), q * n))
        return min((i + 1) * self.width, self.max)

    def as_dict(self) -> dict[str, float]:
        """p50, p99 and max in milliseconds, and the count (JSON-ready)."""
        return {
            "p50_ms": self.quantile(0.5) * 1e3,
            "p99_ms": self.quantile(0.99) * 1e3,
            "max_ms": self.max * 1e3,
            "count": self.count,
        }
