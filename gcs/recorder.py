"""Recording: every packet the GCS receives and sends, and the formation's figures.

``Recorder`` writes a standard .tlog: each record is the time as 8 bytes of
big-endian microseconds since the Unix epoch (a received frame's: when it
arrived, Link.arrived; a sent one's: when it was sent), then the raw MAVLink frame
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
import os
import struct
from pathlib import Path

FLUSH_EVERY = 1.0  # s of GCS time (the live station also flushes every wall second)
_BUFFER_LIMIT = 64 * 1024  # bytes kept before a write


class Recorder:
    """Appends (time, frame) records to a tlog; ``now`` is GCS time, ``epoch`` its Unix start.

    Records are buffered and written whole (one ``os.write`` of complete
    records), so a process killed at any moment leaves a file that ends on a
    record boundary, at most a second (or 64 KiB) behind. With ``max_bytes``
    the log is rotated: ``name.tlog``, then ``name.1.tlog``, ``name.2.tlog``...
    """

    def __init__(self, path: str | Path, epoch: float, max_bytes: int | None = None) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.epoch = epoch
        self.max_bytes = max_bytes
        self.records = 0
        self.files = [self.path]
        self._buffer = bytearray()
        self._written = 0
        self._fd: int | None = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        self._flushed_at = 0.0

    def write(self, frame: bytes, now: float) -> None:
        if self._fd is None:
            return
        usec = round((self.epoch + now) * 1e6)
        self._buffer += struct.pack(">Q", usec)
        self._buffer += frame
        self.records += 1
        if now - self._flushed_at >= FLUSH_EVERY or len(self._buffer) >= _BUFFER_LIMIT:
            self.flush(now)

    def flush(self, now: float | None = None) -> None:
        """Write the buffered records (whole) to the file."""
        if self._fd is None:
            return
        if now is not None:
            self._flushed_at = now
        if not self._buffer:
            return
        if (
            self.max_bytes is not None
            and self._written
            and self._written + len(self._buffer) > self.max_bytes
        ):
            self._rotate()
        os.write(self._fd, self._buffer)
        self._written += len(self._buffer)
        self._buffer.clear()

    def _rotate(self) -> None:
        os.close(self._fd)
        path = self.path.with_name(f"{self.path.stem}.{len(self.files)}{self.path.suffix}")
        self.files.append(path)
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        self._written = 0

    def close(self) -> None:
        if self._fd is not None:
            self.flush()
            os.close(self._fd)
            self._fd = None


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
