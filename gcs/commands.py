"""COMMAND_LONGs to the fleet and their ACKs: paced, retried, given up.

One command at a time per vehicle (a COMMAND_ACK names only the command id), at most
COMMAND_WINDOW waiting over the whole fleet (254 vehicles are brought up in waves),
each re-sent until acknowledged after twice the wait of the last. The manager
(gcs/manager.py) submits them and reads their results; the clock is its (GCS s).
"""

from __future__ import annotations

import logging
from collections import deque
from dataclasses import dataclass

from mission.wire import Message, Packed, mavlink

log = logging.getLogger("gcs.manager")

#: What the GCS sends: (target sysid, or 0 for every link, and the message or its packed form).
Outgoing = tuple[int, Message | Packed]

#: Seconds before an unacknowledged command is first sent again.
COMMAND_RETRY = 1.0
#: Give up re-sending one command after this many tries (the step retries it later).
COMMAND_TRIES = 5
#: Each retry waits twice as long as the last, up to this, s (a busy vehicle or link is
#: not flooded): a command is given up about 15 s after it was first sent.
COMMAND_BACKOFF_MAX = 4.0
#: At most this many commands (mode changes aside) wait for their ACKs at once, over the
#: whole fleet: 254 vehicles are brought up in waves, not with 1500 COMMAND_LONGs at once.
COMMAND_WINDOW = 32
#: Which commands get a place in the window first (by their label's first word).
_URGENCY = {"takeoff": 0, "arm": 1, "mode": 2}


@dataclass
class _Pending:
    msg: Message
    label: str
    sent_at: float | None = None
    tries: int = 0


class Commands:
    """COMMAND_LONGs in flight: one at a time per vehicle (ACKs carry only the command id),
    at most COMMAND_WINDOW over the fleet besides mode changes (which never wait: a hold or
    a land must not queue behind stream requests); re-sent until acknowledged, each retry
    after twice the wait of the last (COMMAND_RETRY, 2, 4, 4 s), COMMAND_TRIES times at
    most."""

    def __init__(self, window: int = COMMAND_WINDOW) -> None:
        self._queues: dict[int, deque[_Pending]] = {}
        self.window = window
        #: Last result per (sysid, label): (MAV_RESULT, GCS time).
        self.results: dict[tuple[int, str], tuple[int, float]] = {}

    def submit(self, sysid: int, msg: Message, label: str) -> None:
        q = self._queues.setdefault(sysid, deque())
        if any(p.label == label for p in q):
            return
        q.append(_Pending(msg, label))

    def busy(self, sysid: int, label: str | None = None) -> bool:
        q = self._queues.get(sysid, ())
        return any(label is None or p.label == label for p in q)

    @property
    def in_flight(self) -> int:
        """Commands sent and not yet acknowledged (nor given up)."""
        return sum(1 for q in self._queues.values() if q and q[0].sent_at is not None)

    def on_ack(self, sysid: int, msg: Message, now: float) -> str | None:
        q = self._queues.get(sysid)
        if not q or q[0].msg.command != msg.command or q[0].sent_at is None:
            return None
        if msg.result == mavlink.MAV_RESULT_IN_PROGRESS:
            q[0].sent_at = now  # keep waiting, do not re-send
            return None
        head = q.popleft()
        self.results[(sysid, head.label)] = (msg.result, now)
        if msg.result != mavlink.MAV_RESULT_ACCEPTED:
            log.info("%d: %s -> %s", sysid, head.label, result_name(msg.result))
        return head.label

    def tick(self, now: float) -> list[Outgoing]:
        out: list[Outgoing] = []
        free = self.window - self.in_flight
        heads = [(sysid, q) for sysid, q in self._queues.items() if q]
        # a place in the window goes first to what a vehicle must have now: an armed
        # vehicle's takeoff before its auto-disarm, then arming and modes, then the rest
        heads.sort(key=lambda h: _URGENCY.get(h[1][0].label.split(" ")[0], len(_URGENCY)))
        for sysid, q in heads:
            head = q[0]
            if head.sent_at is None:
                # a mode change (hold, land, guided) never waits: the others take turns
                if not head.label.startswith("mode "):
                    if free <= 0:
                        continue  # waits for a place in the window
                    free -= 1
            elif now - head.sent_at < _backoff(head.tries):
                continue
            if head.tries >= COMMAND_TRIES:
                log.warning("%d: %s not acknowledged after %d tries", sysid, head.label, head.tries)
                self.results[(sysid, head.label)] = (-1, now)
                q.popleft()
                continue
            if head.tries:
                log.info("%d: %s: no ACK, retry %d", sysid, head.label, head.tries)
            head.tries += 1
            head.sent_at = now
            out.append((sysid, head.msg))
        return out

    def result(self, sysid: int, label: str) -> int | None:
        r = self.results.get((sysid, label))
        return r[0] if r else None

    def forget(self, sysid: int, label: str) -> None:
        self.results.pop((sysid, label), None)


def _backoff(tries: int) -> float:
    """How long a command sent ``tries`` times waits for its ACK before it is sent again, s."""
    return min(COMMAND_RETRY * 2 ** (tries - 1), COMMAND_BACKOFF_MAX)


def result_name(result: int) -> str:
    """MAV_RESULT's name for ``result`` (``result N`` for one MAVLink does not define)."""
    entry = mavlink.enums["MAV_RESULT"].get(result)
    return entry.name if entry is not None else f"result {result}"
