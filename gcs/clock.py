"""The GCS clock: seconds since the GCS started, wall time x speedup live.

Everything in the GCS core takes ``now`` from one of these (or, in replay,
from the log's own timestamps), never from ``time`` directly. ``epoch`` is
the Unix time the clock started at; tlog timestamps are ``epoch + now``, so a
log recorded at ``--speedup K`` replays on the clock the GCS flew on.
"""

from __future__ import annotations

import time


class WallClock:
    """Wall time times ``speedup``, from the moment it is made."""

    def __init__(self, speedup: float = 1.0) -> None:
        if not speedup > 0:
            raise ValueError(f"speedup must be positive, got {speedup}")
        self.speedup = speedup
        self.epoch = time.time()
        self._t0 = time.monotonic()

    def now(self) -> float:
        """GCS time, s."""
        return (time.monotonic() - self._t0) * self.speedup

    def at(self, monotonic: float) -> float:
        """GCS time of the instant ``monotonic`` (``time.monotonic()``, s)."""
        return (monotonic - self._t0) * self.speedup

    def wall_delay(self, gcs_seconds: float) -> float:
        """Wall seconds that ``gcs_seconds`` of GCS time take."""
        return gcs_seconds / self.speedup


class ManualClock:
    """A clock that moves only when told (offline runs and tests)."""

    def __init__(self, start: float = 0.0, epoch: float = 1.7e9) -> None:
        self.t = start
        self.epoch = epoch

    def now(self) -> float:
        return self.t
