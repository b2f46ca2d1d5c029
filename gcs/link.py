"""Links from the ground station to vehicles: the only GCS code that touches sockets.

Connection strings are the ones a MAVProxy/mavutil user knows
(mission/connection.py parses them):

* ``udpin:HOST:PORT`` listens; one port serves many vehicles. Each sysid is
  answered at the address it was first heard from, never broadcast (unlike
  mavutil's udpin, which sends every packet to every peer). A sysid heard
  from a second address is counted as a conflict and its packets from there
  dropped; it is re-pinned only after its first address has been silent for
  ``REPIN_AFTER`` seconds (a vehicle that restarted on a new port).
* ``udpout:HOST:PORT`` sends to one address (a vehicle or a router).
* ``tcp:HOST:PORT`` connects out (ArduPilot SITL's 5760) and reconnects;
  ``tcpin:HOST:PORT`` accepts connections.
* ``DEVICE:BAUD`` is a serial port (a telemetry radio), via pyserial.

Every link decodes with mission.wire's FrameDecoder, so garbage is dropped
and counted per link, never fatal. Received messages go to one callback,
``on_message(link, message, frame)``.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
from collections.abc import Callable
from dataclasses import dataclass, field

from mission.connection import Connection, parse_connection
from mission.wire import Counters, FrameDecoder, Message

log = logging.getLogger("gcs.link")

OnMessage = Callable[["Link", Message, bytes], None]

#: Seconds a pinned sysid address must be silent before another may take it.
REPIN_AFTER = 10.0
#: Seconds between reconnection attempts of TCP and serial links.
RECONNECT_EVERY = 1.0


@dataclass
class LinkStats:
    """A link's counters: what came in (``rx``) and what went out."""

    rx: Counters = field(default_factory=Counters)
    sent: int = 0
    sent_bytes: int = 0
    unroutable: int = 0  # frames for a sysid this link has no address for
    address_conflicts: int = 0  # packets from a second address for a pinned sysid

    def as_dict(self) -> dict[str, int]:
        d = self.rx.as_dict()
        d.update(
            sent=self.sent,
            sent_bytes=self.sent_bytes,
            unroutable=self.unroutable,
            address_conflicts=self.address_conflicts,
        )
        return d


class Link:
    """Base of all links: decoding, counters and the message callback."""

    def __init__(self, connection: Connection, on_message: OnMessage) -> None:
        self.connection = connection
        self.on_message = on_message
        self.stats = LinkStats()
        self.sysids: set[int] = set()  # vehicles heard on this link

    @property
    def name(self) -> str:
        return str(self.connection)

    async def open(self) -> None:
        raise NotImplementedError

    def send(self, sysid: int, frame: bytes) -> bool:
        """Send one frame to vehicle ``sysid``; False if it could not be routed."""
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError

    def _deliver(self, decoder: FrameDecoder, data: bytes, accept: Callable[[int], bool]) -> None:
        for msg, frame in decoder.feed(data):
            sysid = msg.get_srcSystem()
            if not accept(sysid):
                continue
            self.sysids.add(sysid)
            self.on_message(self, msg, frame)

    def _count_sent(self, frame: bytes) -> None:
        self.stats.sent += 1
        self.stats.sent_bytes += len(frame)


@dataclass
class _Pin:
    addr: tuple[str, int]
    last: float


class UdpInLink(Link, asyncio.DatagramProtocol):
    """Listens on HOST:PORT; answers each sysid at its own learned address."""

    def __init__(self, connection: Connection, on_message: OnMessage) -> None:
        super().__init__(connection, on_message)
        self._decoder = FrameDecoder(counters=self.stats.rx)
        self._pins: dict[int, _Pin] = {}
        self._warned: set[int] = set()
        self.transport: asyncio.DatagramTransport | None = None

    async def open(self) -> None:
        loop = asyncio.get_running_loop()
        await loop.create_datagram_endpoint(lambda: self, local_addr=self.connection.address)

    @property
    def local_address(self) -> tuple[str, int]:
        assert self.transport is not None
        return self.transport.get_extra_info("sockname")[:2]

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]

    def error_received(self, exc: Exception) -> None:
        pass  # ICMP errors from vehicles that went away: they show as staleness

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        addr = addr[:2]
        now = asyncio.get_running_loop().time()

        def accept(sysid: int) -> bool:
            pin = self._pins.get(sysid)
            if pin is None:
                self._pins[sysid] = _Pin(addr, now)
                return True
            if pin.addr == addr:
                pin.last = now
                return True
            if now - pin.last > REPIN_AFTER:
                log.warning(
                    "%s: sysid %d moved from %s:%d to %s:%d after %.0f s of silence",
                    self.name, sysid, *pin.addr, *addr, now - pin.last,
                )  # fmt: skip
                self._pins[sysid] = _Pin(addr, now)
                return True
            self.stats.address_conflicts += 1
            self.stats.rx.rejected += 1
            if sysid not in self._warned:
                self._warned.add(sysid)
                log.warning(
                    "%s: sysid %d also heard from %s:%d (pinned to %s:%d); dropping those packets",
                    self.name, sysid, *addr, *pin.addr,
                )  # fmt: skip
            return False

        self._deliver(self._decoder, data, accept)

    def address_of(self, sysid: int) -> tuple[str, int] | None:
        pin = self._pins.get(sysid)
        return pin.addr if pin else None

    def send(self, sysid: int, frame: bytes) -> bool:
        pin = self._pins.get(sysid)
        if pin is None or self.transport is None:
            self.stats.unroutable += 1
            return False
        self.transport.sendto(frame, pin.addr)
        self._count_sent(frame)
        return True

    def close(self) -> None:
        if self.transport is not None:
            self.transport.close()


class UdpOutLink(Link, asyncio.DatagramProtocol):
    """Sends everything to HOST:PORT and listens for the answers on its own socket."""

    def __init__(self, connection: Connection, on_message: OnMessage) -> None:
        super().__init__(connection, on_message)
        self._decoder = FrameDecoder(counters=self.stats.rx)
        self.transport: asyncio.DatagramTransport | None = None

    async def open(self) -> None:
        loop = asyncio.get_running_loop()
        await loop.create_datagram_endpoint(lambda: self, local_addr=("0.0.0.0", 0))

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]

    def error_received(self, exc: Exception) -> None:
        pass

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self._deliver(self._decoder, data, lambda sysid: True)

    def send(self, sysid: int, frame: bytes) -> bool:
        if self.transport is None:
            self.stats.unroutable += 1
            return False
        self.transport.sendto(frame, self.connection.address)
        self._count_sent(frame)
        return True

    def close(self) -> None:
        if self.transport is not None:
            self.transport.close()


class TcpLink(Link):
    """``tcp:HOST:PORT`` connects out and keeps reconnecting; ``tcpin`` accepts connections."""

    def __init__(self, connection: Connection, on_message: OnMessage) -> None:
        super().__init__(connection, on_message)
        self._writers: dict[int, asyncio.StreamWriter] = {}  # sysid -> its connection
        self._all: list[asyncio.StreamWriter] = []
        self._tasks: set[asyncio.Task] = set()
        self._server: asyncio.AbstractServer | None = None
        self._closed = False

    async def open(self) -> None:
        if self.connection.kind == "tcpin":
            self._server = await asyncio.start_server(self._serve, *self.connection.address)
        else:
            self._spawn(self._connect_forever())

    def _spawn(self, coro) -> None:
        task = asyncio.get_running_loop().create_task(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def _connect_forever(self) -> None:
        while not self._closed:
            try:
                reader, writer = await asyncio.open_connection(*self.connection.address)
            except OSError as err:
                log.debug("%s: connect failed (%s); retrying", self.name, err)
                await asyncio.sleep(RECONNECT_EVERY)
                continue
            log.info("%s: connected", self.name)
            await self._serve(reader, writer)
            if not self._closed:
                log.warning("%s: connection lost; reconnecting", self.name)
                await asyncio.sleep(RECONNECT_EVERY)

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        decoder = FrameDecoder(stream=True, counters=self.stats.rx)
        self._all.append(writer)

        def accept(sysid: int) -> bool:
            self._writers[sysid] = writer
            return True

        try:
            while not self._closed:
                data = await reader.read(4096)
                if not data:
                    break
                self._deliver(decoder, data, accept)
        except OSError:
            pass
        finally:
            self._all.remove(writer)
            for sysid in [s for s, w in self._writers.items() if w is writer]:
                del self._writers[sysid]
            writer.close()

    def send(self, sysid: int, frame: bytes) -> bool:
        writer = self._writers.get(sysid)
        if writer is None and self.connection.kind == "tcp" and self._all:
            writer = self._all[0]
        if writer is None or writer.is_closing():
            self.stats.unroutable += 1
            return False
        writer.write(frame)
        self._count_sent(frame)
        return True

    def close(self) -> None:
        self._closed = True
        if self._server is not None:
            self._server.close()
        for writer in list(self._all):
            writer.close()
        for task in list(self._tasks):
            task.cancel()


class SerialLink(Link):
    """``DEVICE:BAUD``: a serial port (telemetry radio), read through the event loop."""

    def __init__(self, connection: Connection, on_message: OnMessage) -> None:
        super().__init__(connection, on_message)
        self._decoder = FrameDecoder(stream=True, counters=self.stats.rx)
        self._port = None
        self._closed = False
        self._task: asyncio.Task | None = None

    async def open(self) -> None:
        self._task = asyncio.get_running_loop().create_task(self._keep_open())

    async def _keep_open(self) -> None:
        import serial  # pyserial

        loop = asyncio.get_running_loop()
        while not self._closed:
            if self._port is None:
                try:
                    self._port = serial.Serial(
                        self.connection.device, self.connection.baud, timeout=0, write_timeout=0
                    )
                    loop.add_reader(self._port.fileno(), self._readable)
                    log.info("%s: open", self.name)
                except (OSError, serial.SerialException) as err:
                    log.debug("%s: cannot open (%s); retrying", self.name, err)
                    self._port = None
            await asyncio.sleep(RECONNECT_EVERY)

    def _readable(self) -> None:
        try:
            data = os.read(self._port.fileno(), 4096)
        except OSError:
            data = b""
        if not data:
            self._drop_port()
            return
        self._deliver(self._decoder, data, lambda sysid: True)

    def _drop_port(self) -> None:
        if self._port is not None:
            asyncio.get_running_loop().remove_reader(self._port.fileno())
            self._port.close()
            self._port = None
            log.warning("%s: port closed; reopening", self.name)

    def send(self, sysid: int, frame: bytes) -> bool:
        if self._port is None:
            self.stats.unroutable += 1
            return False
        try:
            self._port.write(frame)
        except Exception:  # pyserial raises several types for a vanished port
            self._drop_port()
            self.stats.unroutable += 1
            return False
        self._count_sent(frame)
        return True

    def close(self) -> None:
        self._closed = True
        if self._port is not None:
            with contextlib.suppress(RuntimeError):
                asyncio.get_running_loop().remove_reader(self._port.fileno())
            self._port.close()
            self._port = None
        if self._task is not None:
            self._task.cancel()


_KINDS: dict[str, type[Link]] = {
    "udpin": UdpInLink,
    "udpout": UdpOutLink,
    "tcp": TcpLink,
    "tcpin": TcpLink,
    "serial": SerialLink,
}


def make_link(connection: Connection | str, on_message: OnMessage) -> Link:
    """A link (not yet open) for a connection string or a parsed Connection."""
    if isinstance(connection, str):
        connection = parse_connection(connection)
    return _KINDS[connection.kind](connection, on_message)
