"""Recording: every packet the GCS receives and sends, and the formation's figures.

``Recorder`` writes a standard .tlog: each record is the time as 8 bytes of
big-endian microseconds since the Unix epoch, then the raw MAVLink frame
unchanged; pymavlink's ``mavutil``, ``mavlogdump.py`` and MAVExplorer read
it. It is flushed at least once a second of GCS time and on close, so a crash
loses at most the last second.

``CycleCsv`` writes one row per vehicle per control cycle (telemetry.csv):
time, position and velocity in the common frame, commanded velocity, slot
and slot error.
"""

from __future__ import annotations

import csv
import math
import struct
from pathlib import Path
from typing import BinaryIO

FLUSH_EVERY = 1.0  # s of GCS time


class Recorder:
    """Appends (time, frame) records to a tlog; ``now`` is GCS time, ``epoch`` its Unix start."""

    def __init__(self, path: str | Path, epoch: float) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.epoch = epoch
        self.records = 0
        self._file: BinaryIO | None = open(self.path, "wb")  # noqa: SIM115 (closed in close())
        self._flushed_at = 0.0

    def write(self, frame: bytes, now: float) -> None:
        if self._file is None:
            return
        usec = round((self.epoch + now) * 1e6)
        self._file.write(struct.pack(">Q", usec) + frame)
        self.records += 1
        if now - self._flushed_at >= FLUSH_EVERY:
            self.flush(now)

    def flush(self, now: float | None = None) -> None:
        if self._file is not None:
            self._file.flush()
            if now is not None:
                self._flushed_at = now

    def close(self) -> None:
        if self._file is not None:
            self._file.flush()
            self._file.close()
            self._file = None


CSV_COLUMNS = (
    "t", "gcs_time", "sysid", "name", "role", "segment", "label",
    "north", "east", "down", "v_north", "v_east", "v_down",
    "cmd_north", "cmd_east", "cmd_down", "slot_north", "slot_east", "slot_down", "error",
)  # fmt: skip


class CycleCsv:
    """telemetry.csv: a row per vehicle per control cycle (gcs.manager.Cycle); m, m/s, s."""

    def __init__(self, path: str | Path, names: dict[int, tuple[str, str]]) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._names = names  # sysid -> (name, role)
        self._file = open(self.path, "w", newline="")  # noqa: SIM115 (closed in close())
        self._csv = csv.writer(self._file)
        self._csv.writerow(CSV_COLUMNS)
        self.rows = 0

    def write(self, cycle) -> None:
        for k, sysid in enumerate(cycle.sysids):
            name, role = self._names[sysid]
            values = (
                *cycle.pos[k], *cycle.vel[k], *cycle.command[k], *cycle.slot[k], cycle.error[k]
            )  # fmt: skip
            self._csv.writerow(
                (
                    f"{cycle.t:.3f}", f"{cycle.now:.3f}", sysid, name, role, cycle.segment,
                    cycle.label, *("" if math.isnan(x) else f"{x:.4f}" for x in values),
                )
            )  # fmt: skip
            self.rows += 1

    def close(self) -> None:
        if not self._file.closed:
            self._file.close()
