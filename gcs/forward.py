"""Forwarding: the mission vehicles' traffic relayed to other ground software, as
MAVProxy's ``--out`` and mavlink-router do, and what they send relayed back.

``python -m gcs MISSION --forward URL`` (repeatable) opens one more link per URL,
towards QGroundControl, MAVProxy, MAVSDK or a logger: ``udpout:HOST:PORT`` sends to
a program listening there (QGroundControl listens on UDP 14550: not on a machine where
the GCS itself listens there), ``tcpin:HOST:PORT`` and ``udpin:HOST:PORT`` wait for
programs to connect. Every frame heard from a
mission vehicle goes to every peer of every forward, byte for byte (signed frames
stay signed). The GCS's own frames do not: the peers see the vehicles, not a second
ground station.

What the peers send is never a vehicle's business by default (**read-only**): only
requests that read go through, to the vehicle they name (every mission vehicle for
target 0) — parameters, the mission, one message (MAV_CMD_REQUEST_MESSAGE, the
autopilot's capabilities, its protocol version). Anything else addressed to a mission
vehicle (a mode, arming, a setpoint, a parameter set, a stream rate, which would change
what the formation's telemetry looks like) is dropped and counted, and logged once per
peer and message type. With ``commands=True`` (``--forward-commands``) everything but a
HEARTBEAT goes through: the operator then shares the vehicles with the formation. A
peer's HEARTBEAT never does either way, so a vehicle's GCS-loss failsafe still sees
when this GCS is gone. What is relayed to a vehicle is recorded in the tlog.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass

from gcs.link import Link, make_link
from mission.wire import Message, mavlink

log = logging.getLogger("gcs.forward")

#: Messages a read-only peer may send a vehicle: they ask, they change nothing.
READS = frozenset(
    {
        "PARAM_REQUEST_LIST",
        "PARAM_REQUEST_READ",
        "MISSION_REQUEST_LIST",
        "MISSION_REQUEST_INT",
        "MISSION_REQUEST",
        "MISSION_ACK",  # ends a mission download
    }
)
#: Commands (COMMAND_LONG / COMMAND_INT) a read-only peer may send: requests for data.
READ_COMMANDS = frozenset(
    {
        mavlink.MAV_CMD_REQUEST_MESSAGE,
        mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,
        mavlink.MAV_CMD_REQUEST_PROTOCOL_VERSION,
    }
)


@dataclass
class ForwardStats:
    """One forward's counters (frames)."""

    out: int = 0  # vehicle frames sent to its peers (one per peer)
    heard: int = 0  # frames heard from its peers
    relayed: int = 0  # of those, sent on to a vehicle
    dropped: int = 0  # addressed to a mission vehicle, refused (read-only)
    heartbeats: int = 0  # the peers' own HEARTBEATs (never relayed)
    not_for_vehicles: int = 0  # no target, or a target not in the mission


class Forwarder:
    """The forward links and their rule. ``vehicles`` are the mission's sysids;
    ``to_vehicle(sysid, frame)`` sends a frame on towards a vehicle (False if it has no
    route yet); ``record(frame)`` puts what was relayed in the tlog."""

    def __init__(
        self,
        urls: Iterable[str],
        vehicles: Iterable[int],
        to_vehicle: Callable[[int, bytes], bool],
        *,
        commands: bool = False,
        record: Callable[[bytes], None] | None = None,
    ) -> None:
        self.vehicles = frozenset(vehicles)
        self.commands = commands
        self._to_vehicle = to_vehicle
        self._record = record
        self.links: list[Link] = [
            make_link(url, self.on_peer_message) for url in dict.fromkeys(urls)
        ]
        self.stats = {id(link): ForwardStats() for link in self.links}
        self._warned: set[tuple[str, int, str]] = set()

    async def open(self) -> None:
        for link in self.links:
            await link.open()
            log.info("forwarding to %s (%s)", link.name, self._mode)

    @property
    def _mode(self) -> str:
        return "their commands relayed" if self.commands else "read-only"

    def relay(self, msg: Message, frame: bytes) -> None:
        """A frame heard from a vehicle: to every peer of every forward, if a mission
        vehicle sent it."""
        if msg.get_srcSystem() not in self.vehicles:
            return
        for link in self.links:
            self.stats[id(link)].out += link.broadcast(frame)

    def on_peer_message(self, link: Link, msg: Message, frame: bytes) -> None:
        """What a forward's peer sent: on to the vehicle(s) it names, or not (the rule
        above)."""
        stats = self.stats[id(link)]
        stats.heard += 1
        kind = msg.get_type()
        if kind == "HEARTBEAT":
            stats.heartbeats += 1
            return
        target = getattr(msg, "target_system", None)
        if target is None or (target != 0 and target not in self.vehicles):
            stats.not_for_vehicles += 1
            return
        if not (self.commands or self._reads(msg)):
            stats.dropped += 1
            key = (link.name, msg.get_srcSystem(), kind)
            if key not in self._warned:
                self._warned.add(key)
                log.warning(
                    "%s: %s from sysid %d to %s dropped (read-only; --forward-commands "
                    "lets it through)",
                    link.name, kind, msg.get_srcSystem(),
                    "every vehicle" if target == 0 else f"sysid {target}",
                )  # fmt: skip
            return
        targets = sorted(self.vehicles) if target == 0 else [target]
        sent = sum(self._to_vehicle(t, frame) for t in targets)
        if sent:
            stats.relayed += 1
            if self._record is not None:
                self._record(frame)
        else:
            stats.not_for_vehicles += 1

    @staticmethod
    def _reads(msg: Message) -> bool:
        kind = msg.get_type()
        if kind in ("COMMAND_LONG", "COMMAND_INT"):
            return msg.command in READ_COMMANDS
        return kind in READS

    def summary(self) -> dict[str, dict[str, int]]:
        """Each forward's counters, by its name."""
        return {link.name: asdict(self.stats[id(link)]) for link in self.links}

    def close(self) -> None:
        for link in self.links:
            link.close()
