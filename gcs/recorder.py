"""Recording: every packet the GCS receives and sends, as a standard .tlog.

Each record is the time as 8 bytes of big-endian microseconds since the Unix
epoch, then the raw MAVLink frame unchanged; pymavlink's ``mavutil``,
``mavlogdump.py`` and MAVExplorer read it. The file is flushed at least once a
second of GCS time and on close, so a crash loses at most the last second.
"""

from __future__ import annotations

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
