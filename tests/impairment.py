"""An impairing UDP relay for fault-injection tests over loopback.

Vehicles send to the relay's ``port``; the relay forwards each datagram to the
GCS from an upstream socket of its own per vehicle address (so the GCS still
sees one address per vehicle), and the GCS's answers back to that vehicle.
Each way, each datagram may be lost, duplicated, delayed by ``delay`` s plus a
uniform ``jitter`` (datagrams overtake each other: reordering), and the
datagrams of one sysid can be dropped for a while (``drop``) or held up
(``hold_up``). ``impair`` may be changed in flight. Seeded, but
thread timing on a live flight is not reproducible: assert figures, not
bytes. It also keeps the leader's frames as they passed (for replays).
"""

from __future__ import annotations

import heapq
import random
import select
import socket
import threading
import time
from dataclasses import dataclass

from mission.wire import FrameDecoder


def bound() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    return s


@dataclass(frozen=True)
class Impairment:
    """What one direction of the relay does to each datagram."""

    loss: float = 0.0  # probability it is lost
    duplicate: float = 0.0  # probability it is sent twice
    delay: float = 0.0  # s
    jitter: float = 0.0  # s, uniform extra delay in [0, jitter)


class Relay(threading.Thread):
    """Vehicles -> relay -> GCS and back (see the module doc); ``stop`` ends it."""

    def __init__(
        self,
        gcs: tuple[str, int],
        up: Impairment = Impairment(),
        down: Impairment = Impairment(),
        seed: int = 0,
    ) -> None:
        super().__init__(daemon=True)
        self.gcs = gcs
        self.impair = {"up": up, "down": down}
        self.rng = random.Random(seed)
        self.down = bound()
        self.up: dict[tuple[str, int], socket.socket] = {}
        self.leader_frames: list[bytes] = []
        self.leader_up: socket.socket | None = None
        self.leader_addr: tuple[str, int] | None = None
        self.stop = threading.Event()
        self.counts = {"up": 0, "down": 0, "lost": 0, "duplicated": 0, "dropped": 0}
        self._drops: list[tuple[int, float, float]] = []  # sysid, from, until (monotonic)
        self._holdups: list[tuple[int, float, float, float]] = []  # sysid, s, from, until
        self._decoder = FrameDecoder()
        self._queue: list[tuple[float, int, socket.socket, bytes, tuple[str, int]]] = []
        self._n = 0

    @property
    def port(self) -> int:
        return self.down.getsockname()[1]

    def drop(self, sysid: int, seconds: float) -> None:
        """From now, drop every datagram from ``sysid`` for ``seconds`` (wall time)."""
        now = time.monotonic()
        self._drops.append((sysid, now, now + seconds))

    def hold_up(self, sysid: int, delay: float, seconds: float) -> None:
        """From now, for ``seconds`` (wall time), delay every datagram from ``sysid`` by
        ``delay`` s more (a radio's queue: its telemetry and its answers come late)."""
        now = time.monotonic()
        self._holdups.append((sysid, delay, now, now + seconds))

    def _senders(self, data: bytes) -> set[int]:
        """The sysids a vehicle's datagram speaks for (the leader's frames are kept)."""
        senders = set()
        for msg, frame in self._decoder.feed(data):
            senders.add(msg.get_srcSystem())
            if msg.get_srcSystem() == 1:
                self.leader_frames.append(frame)
        return senders

    def _send(
        self, way: str, sock: socket.socket, data: bytes, to: tuple[str, int], extra: float = 0.0
    ) -> None:
        imp = self.impair[way]
        self.counts[way] += 1
        if self.rng.random() < imp.loss:
            self.counts["lost"] += 1
            return
        copies = 2 if self.rng.random() < imp.duplicate else 1
        self.counts["duplicated"] += copies - 1
        for _ in range(copies):
            due = time.monotonic() + imp.delay + extra + self.rng.random() * imp.jitter
            self._n += 1
            heapq.heappush(self._queue, (due, self._n, sock, data, to))

    def run(self) -> None:
        while not self.stop.is_set():
            now = time.monotonic()
            while self._queue and self._queue[0][0] <= now:
                _, _, sock, data, to = heapq.heappop(self._queue)
                sock.sendto(data, to)
            wait = min(0.005, max(0.0, self._queue[0][0] - now)) if self._queue else 0.005
            socks = [self.down, *self.up.values()]
            for s in select.select(socks, [], [], wait)[0]:
                data, addr = s.recvfrom(65536)
                if s is self.down:
                    up = self.up.get(addr)
                    if up is None:
                        up = self.up[addr] = bound()
                    senders = self._senders(data)
                    if 1 in senders:
                        self.leader_up, self.leader_addr = up, addr
                    now = time.monotonic()
                    if any(a <= now < b and i in senders for i, a, b in self._drops):
                        self.counts["dropped"] += 1
                        continue
                    extra = sum(d for i, d, a, b in self._holdups if a <= now < b and i in senders)
                    self._send("up", up, data, self.gcs, extra)
                else:
                    vehicle = next(a for a, u in self.up.items() if u is s)
                    self._send("down", self.down, data, vehicle)
