"""Links from the ground station to vehicles: the only GCS code that touches sockets.

Connection strings are the ones a MAVProxy/mavutil user knows
(mission/connection.py parses them):

* ``udpin:HOST:PORT`` listens; one port serves many vehicles. Each sysid is
  answered at the address it was first heard from, never broadcast (unlike
  mavutil's udpin, which sends every packet to every peer). A sysid heard
  from a second address is counted as a conflict and its packets from there
  dropped, however long the first address has been silent: nobody takes a
  vehicle's place by waiting out its link. Only the operator moves it
  (``move``, logged; a vehicle that restarted on a new port), or, with
  signing on, a correctly signed new frame from the new address.
* ``udpout:HOST:PORT`` sends to one address (a vehicle or a router).
* ``tcp:HOST:PORT`` connects out (ArduPilot SITL's 5760) and reconnects;
  ``tcpin:HOST:PORT`` accepts connections.
* ``DEVICE:BAUD`` is a serial port (a telemetry radio), via pyserial.

Every link decodes with mission.wire's FrameDecoder, so garbage is dropped
and counted per link, never fatal. Received messages go to one callback,
``on_message(link, message, frame)``; an exception raised by the callback is
logged and counted (``stats.callback_errors``), never allowed to stop the link.
A UDP link says when the datagram being delivered arrived (``arrived``, from
its kernel receive time on Linux), so the GCS takes it as heard when it came,
not when a busy GCS got round to reading it.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import ipaddress
import logging
import math
import os
import socket
import struct
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

from mission.connection import Connection, parse_connection
from mission.wire import Counters, FrameDecoder, Message, Signing

if sys.platform == "linux":
    import fcntl

log = logging.getLogger("gcs.link")

OnMessage = Callable[["Link", Message, bytes], None]

#: Seconds between reconnection attempts of TCP and serial links.
RECONNECT_EVERY = 1.0
#: Seconds a TCP connection attempt may take before it is abandoned and retried.
CONNECT_TIMEOUT = 5.0
#: Bytes a stream link (TCP, serial) may hold unsent; frames beyond are dropped
#: and counted (a peer that stopped reading must not grow the GCS's memory).
MAX_TX_BUFFER = 64 * 1024
#: Bytes a UDP link asks the operating system to hold for it unread (Linux grants up to
#: net.core.rmem_max). 254 vehicles send about 11 000 messages a second: Linux's default
#: 208 KiB holds a few hundred datagrams (each costs a kernel buffer of about 1 KiB), and
#: a GCS busy for a few tens of milliseconds lost whole rows of followers' positions.
#: Not more: what the buffer holds comes late, and with 4 MiB (8 MiB as Linux counts it)
#: an overloaded GCS read its vehicles over a second late and found every one late.
RECEIVE_BUFFER = 1024 * 1024
#: Where Linux lists its UDP sockets, with the datagrams each dropped unread (buffer full).
PROC_UDP = ("/proc/net/udp", "/proc/net/udp6")
#: Linux's ioctl for the kernel's receive time of the datagram last read from a socket
#: (a struct timespec of Unix time; the first call turns the stamping on).
SIOCGSTAMPNS = 0x8907
_TIMESPEC = struct.Struct("@ll")
_NO_TIMESPEC = bytes(_TIMESPEC.size)  # the ioctl's buffer, filled in its answer
#: A datagram is taken to have waited at most this long unread, wall s (RECEIVE_BUFFER holds
#: about 1000 datagrams: two seconds of five vehicles, a tenth of one of 254); a longer wait
#: is a step of the wall clock between its stamp and its reading, or a GCS stalled so long
#: that its vehicles are stale either way.
MAX_WAIT = 5.0


@dataclass
class LinkStats:
    """A link's counters: what came in (``rx``) and what went out."""

    rx: Counters = field(default_factory=Counters)
    sent: int = 0
    sent_bytes: int = 0
    unroutable: int = 0  # frames for a sysid this link has no address for
    address_conflicts: int = 0  # packets from a second address for a pinned sysid
    tx_dropped: int = 0  # frames not sent because the peer is not draining its stream
    callback_errors: int = 0  # messages whose on_message callback raised
    #: datagrams the operating system dropped before the GCS read them (its receive
    #: buffer full: a GCS too busy to read; UDP on Linux, read from PROC_UDP)
    os_dropped: int = 0

    def as_dict(self) -> dict[str, int]:
        d = self.rx.as_dict()
        d.update(
            sent=self.sent,
            sent_bytes=self.sent_bytes,
            unroutable=self.unroutable,
            address_conflicts=self.address_conflicts,
            tx_dropped=self.tx_dropped,
            callback_errors=self.callback_errors,
            os_dropped=self.os_dropped,
        )
        return d


class Link:
    """Base of all links: decoding, counters and the message callback."""

    def __init__(
        self, connection: Connection, on_message: OnMessage, signing: Signing | None = None
    ) -> None:
        self.connection = connection
        self.on_message = on_message
        self.stats = LinkStats()
        self.sysids: set[int] = set()  # vehicles heard on this link
        #: When the datagram being delivered arrived, monotonic s (``time.monotonic``), from
        #: its kernel receive time (UDP on Linux); None where the link cannot say (taken
        #: as heard when read). A GCS busy with a control cycle leaves the rest of a burst
        #: queued: the vehicles' samples are placed by when they arrived, not by when they
        #: were read. One datagram's frames all arrived at once.
        self.arrived: float | None = None
        #: MAVLink 2 signing: only correctly signed, new frames are handed on
        self.signing = signing

    def _decoder_for(self, stream: bool) -> FrameDecoder:
        return FrameDecoder(stream=stream, counters=self.stats.rx, signing=self.signing)

    @property
    def name(self) -> str:
        return str(self.connection)

    async def open(self) -> None:
        raise NotImplementedError

    def send(self, sysid: int, frame: bytes) -> bool:
        """Send one frame to vehicle ``sysid``; False if it could not be routed."""
        raise NotImplementedError

    def broadcast(self, frame: bytes) -> int:
        """Send one frame to every peer of the link (a forward to other ground software);
        returns how many it went to."""
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError

    def _deliver(self, decoder: FrameDecoder, data: bytes, accept: Callable[[int], bool]) -> None:
        for msg, frame in decoder.feed(data):
            sysid = msg.get_srcSystem()
            if not accept(sysid):
                continue
            self.sysids.add(sysid)
            try:
                self.on_message(self, msg, frame)
            except Exception:  # the layer above must not take the link down with it
                self.stats.callback_errors += 1
                log.exception(
                    "%s: on_message failed on %s from %d", self.name, msg.get_type(), sysid
                )

    def counters(self, max_age: float = 0.0) -> dict[str, int]:
        """The link's counters (``stats``, JSON-ready); what the OS is asked for
        (``os_dropped``) read again if older than ``max_age`` wall s."""
        return self.stats.as_dict()

    def _count_sent(self, frame: bytes) -> None:
        self.stats.sent += 1
        self.stats.sent_bytes += len(frame)


def _os_drops(inode: int | None) -> int:
    """Datagrams the operating system dropped unread on the UDP socket ``inode`` (0
    where it does not say: not Linux, or the socket is gone)."""
    if inode is None:
        return 0
    key = str(inode)
    for path in PROC_UDP:
        with contextlib.suppress(OSError), open(path) as table:
            next(table)  # the header
            for line in table:
                cols = line.split()
                if len(cols) > 12 and cols[9] == key:
                    return int(cols[12])
    return 0


class _DatagramLink(Link, asyncio.DatagramProtocol):
    """What both UDP links share: one socket, a per-datagram decoder, closing."""

    def __init__(
        self, connection: Connection, on_message: OnMessage, signing: Signing | None = None
    ) -> None:
        super().__init__(connection, on_message, signing)
        self._decoder = self._decoder_for(stream=False)
        self.transport: asyncio.DatagramTransport | None = None
        self._inode: int | None = None  # its socket's, to find it in PROC_UDP
        self._drops_read_at = -math.inf  # when os_dropped was last read, monotonic s
        self._fd: int | None = None  # its socket's, for the receive times (Linux only)

    @property
    def local_address(self) -> tuple[str, int]:
        assert self.transport is not None
        return self.transport.get_extra_info("sockname")[:2]

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]
        sock = transport.get_extra_info("socket")
        if sock is not None:
            with contextlib.suppress(OSError):  # a system that will not: its default
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER)
            self._inode = os.fstat(sock.fileno()).st_ino
            if sys.platform == "linux":
                self._fd = sock.fileno()
                try:  # the first call turns the stamping on (ENOENT: nothing read yet)
                    fcntl.ioctl(self._fd, SIOCGSTAMPNS, _NO_TIMESPEC)
                except OSError as err:
                    if err.errno != errno.ENOENT:  # a kernel without it (gVisor, WSL1)
                        self._fd = None

    def _stamp(self) -> None:
        """Set ``arrived`` for the datagram just read."""
        if self._fd is None:
            return
        try:
            sec, nsec = _TIMESPEC.unpack(fcntl.ioctl(self._fd, SIOCGSTAMPNS, _NO_TIMESPEC))
        except OSError:
            self.arrived = None
            return
        waited = min(max(time.time() - (sec + nsec * 1e-9), 0.0), MAX_WAIT)
        self.arrived = time.monotonic() - waited

    def counters(self, max_age: float = 0.0) -> dict[str, int]:
        # reading PROC_UDP takes about 1 ms with 255 sockets in it: not at every web push
        if time.monotonic() - self._drops_read_at >= max_age:
            self.stats.os_dropped = max(self.stats.os_dropped, _os_drops(self._inode))
            self._drops_read_at = time.monotonic()
        return super().counters()

    def error_received(self, exc: Exception) -> None:
        pass  # ICMP errors from peers that went away: they show as staleness

    def close(self) -> None:
        if self.transport is not None:
            self.transport.close()


class UdpInLink(_DatagramLink):
    """Listens on HOST:PORT; answers each sysid at the address it was first heard from."""

    Address = tuple[str, int]

    def __init__(
        self, connection: Connection, on_message: OnMessage, signing: Signing | None = None
    ) -> None:
        super().__init__(connection, on_message, signing)
        self._pins: dict[int, UdpInLink.Address] = {}
        #: the newest second address each pinned sysid was claimed from
        self._claims: dict[int, UdpInLink.Address] = {}

    async def open(self) -> None:
        loop = asyncio.get_running_loop()
        await loop.create_datagram_endpoint(lambda: self, local_addr=self.connection.address)
        if self.connection.port == 0:  # any free port: the name says which one it got
            self.connection = replace(self.connection, port=self.local_address[1])

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self._stamp()
        addr = addr[:2]

        def accept(sysid: int) -> bool:
            pinned = self._pins.setdefault(sysid, addr)
            if pinned == addr:
                return True
            if self.signing is not None:  # signed and new: only a key holder sent it
                log.warning(
                    "%s: sysid %d moved from %s:%d to %s:%d (a signed frame)",
                    self.name, sysid, *pinned, *addr,
                )  # fmt: skip
                self._pins[sysid] = addr
                self._claims.pop(sysid, None)
                return True
            self.stats.address_conflicts += 1
            self.stats.rx.rejected += 1
            if self._claims.get(sysid) != addr:
                self._claims[sysid] = addr
                log.warning(
                    "%s: sysid %d claimed from %s:%d (pinned to %s:%d); dropping those packets"
                    " (the operator can move it there)",
                    self.name, sysid, *addr, *pinned,
                )  # fmt: skip
            return False

        self._deliver(self._decoder, data, accept)

    def address_of(self, sysid: int) -> Address | None:
        return self._pins.get(sysid)

    def claims(self) -> dict[int, Address]:
        """Pinned sysids also claimed from another address: sysid -> the newest such."""
        return dict(self._claims)

    def move(self, sysid: int) -> Address:
        """The operator's command: pin ``sysid`` to the address it was last claimed from
        (a vehicle restarted on a new port). Logged; raises KeyError if none claimed it."""
        addr = self._claims.pop(sysid)
        log.warning(
            "%s: operator moved sysid %d from %s:%d to %s:%d",
            self.name, sysid, *self._pins[sysid], *addr,
        )  # fmt: skip
        self._pins[sysid] = addr
        return addr

    def send(self, sysid: int, frame: bytes) -> bool:
        addr = self._pins.get(sysid)
        if addr is None or self.transport is None:
            self.stats.unroutable += 1
            return False
        self.transport.sendto(frame, addr)
        self._count_sent(frame)
        return True

    def broadcast(self, frame: bytes) -> int:
        """To every address a sysid is pinned to (each peer that has spoken), once."""
        if self.transport is None:
            return 0
        peers = set(self._pins.values())
        for addr in peers:
            self.transport.sendto(frame, addr)
            self._count_sent(frame)
        return len(peers)


class UdpOutLink(_DatagramLink):
    """Sends everything to HOST:PORT and listens for the answers on its own socket.

    The host is resolved once, when the link opens (never a name lookup per
    packet). The socket is bound to an ephemeral port on the loopback address
    when the target is on the loopback, else on the wildcard address of the
    target's family (IPv4 or IPv6).
    """

    def __init__(
        self, connection: Connection, on_message: OnMessage, signing: Signing | None = None
    ) -> None:
        super().__init__(connection, on_message, signing)
        self.target: tuple[str, int] | None = None  # resolved (address, port)

    async def open(self) -> None:
        loop = asyncio.get_running_loop()
        host, port = self.connection.address
        infos = await loop.getaddrinfo(host, port, type=socket.SOCK_DGRAM)
        family, _, _, _, sockaddr = infos[0]
        self.target = sockaddr[:2]
        loopback = ipaddress.ip_address(sockaddr[0].split("%")[0]).is_loopback
        if family == socket.AF_INET6:
            local = ("::1" if loopback else "::", 0)
        else:
            local = ("127.0.0.1" if loopback else "0.0.0.0", 0)
        await loop.create_datagram_endpoint(lambda: self, local_addr=local, family=family)

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self._stamp()
        self._deliver(self._decoder, data, lambda sysid: True)

    def send(self, sysid: int, frame: bytes) -> bool:
        if self.transport is None or self.target is None:
            self.stats.unroutable += 1
            return False
        self.transport.sendto(frame, self.target)
        self._count_sent(frame)
        return True

    def broadcast(self, frame: bytes) -> int:
        return int(self.send(0, frame))


class TcpLink(Link):
    """``tcp:HOST:PORT`` connects out and keeps reconnecting; ``tcpin`` accepts connections.

    Each sysid is answered on the connection it was last heard on. A ``tcp``
    link has one connection, so a frame for a vehicle not heard yet goes out
    on it too (a SITL port that has not spoken yet). Frames for a peer whose
    unsent data exceeds ``MAX_TX_BUFFER`` are dropped and counted.
    """

    def __init__(
        self, connection: Connection, on_message: OnMessage, signing: Signing | None = None
    ) -> None:
        super().__init__(connection, on_message, signing)
        self._writers: dict[int, asyncio.StreamWriter] = {}  # sysid -> its connection
        self._all: list[asyncio.StreamWriter] = []
        self._tasks: set[asyncio.Task] = set()
        self._server: asyncio.AbstractServer | None = None
        self._closed = False
        #: Connections made (``tcp``: successful connects; ``tcpin``: accepted clients).
        self.connections = 0

    async def open(self) -> None:
        if self.connection.kind == "tcpin":
            self._server = await asyncio.start_server(self._client, *self.connection.address)
            if self.connection.port == 0:  # any free port: the name says which one it got
                self.connection = replace(self.connection, port=self.local_address[1])
        else:
            self._spawn(self._connect_forever())

    @property
    def local_address(self) -> tuple[str, int]:
        """Where a ``tcpin`` link listens (its bound address and port)."""
        assert self._server is not None and self._server.sockets, "not a listening tcpin link"
        return self._server.sockets[0].getsockname()[:2]

    @property
    def connected(self) -> bool:
        """Whether at least one TCP connection is up."""
        return any(not w.is_closing() for w in self._all)

    def _spawn(self, coro) -> None:
        task = asyncio.get_running_loop().create_task(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def _connect_forever(self) -> None:
        while not self._closed:
            try:
                reader, writer = await asyncio.wait_for(
                    asyncio.open_connection(*self.connection.address), CONNECT_TIMEOUT
                )
            except (OSError, TimeoutError) as err:
                log.debug("%s: connect failed (%s); retrying", self.name, err)
                await asyncio.sleep(RECONNECT_EVERY)
                continue
            log.info("%s: connected", self.name)
            await self._serve(reader, writer)
            if not self._closed:
                log.warning("%s: connection lost; reconnecting", self.name)
                await asyncio.sleep(RECONNECT_EVERY)

    async def _client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        """A ``tcpin`` connection. Python 3.11's start_server logs a spurious error for a
        handler task that ends cancelled (as at shutdown), so cancellation ends it quietly."""
        with contextlib.suppress(asyncio.CancelledError):
            await self._serve(reader, writer)

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        if self._closed:
            writer.close()
            return
        decoder = self._decoder_for(stream=True)
        self._all.append(writer)
        self.connections += 1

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
        return self._write(writer, frame)

    def broadcast(self, frame: bytes) -> int:
        """To every open connection (a peer that stopped reading is skipped, counted)."""
        return sum(self._write(w, frame) for w in list(self._all) if not w.is_closing())

    def _write(self, writer: asyncio.StreamWriter, frame: bytes) -> bool:
        if writer.transport.get_write_buffer_size() + len(frame) > MAX_TX_BUFFER:
            self.stats.tx_dropped += 1
            return False
        writer.write(frame)
        self._count_sent(frame)
        return True

    def close(self) -> None:
        """Close every connection: gracefully (what is queued still goes out), except a
        peer that stopped reading, whose connection is aborted."""
        self._closed = True
        if self._server is not None:
            self._server.close()
        for writer in list(self._all):
            if writer.transport.get_write_buffer_size() >= MAX_TX_BUFFER // 2:
                writer.transport.abort()
            else:
                writer.close()
        for task in list(self._tasks):
            task.cancel()


class SerialLink(Link):
    """``DEVICE:BAUD``: a serial port (telemetry radio), read and written through the event loop.

    The port is opened by pyserial (which sets the baud rate and raw mode) and
    then used as a non-blocking file descriptor: reads are fed to a stream
    decoder, and writes that the port cannot take at once are queued (up to
    ``MAX_TX_BUFFER`` bytes, whole frames only) and flushed when it is
    writable, so a frame is never cut. A port that fails or vanishes is
    closed and reopened every ``RECONNECT_EVERY`` s.
    """

    def __init__(
        self, connection: Connection, on_message: OnMessage, signing: Signing | None = None
    ) -> None:
        super().__init__(connection, on_message, signing)
        self._decoder = self._decoder_for(stream=True)
        self._port = None
        self._fd: int | None = None
        self._out = bytearray()
        self._closed = False
        self._task: asyncio.Task | None = None

    @property
    def is_open(self) -> bool:
        return self._port is not None

    async def open(self) -> None:
        """Open the port now if possible; keep (re)opening it in the background."""
        self._try_open()
        self._task = asyncio.get_running_loop().create_task(self._keep_open())

    def _try_open(self) -> None:
        import serial  # pyserial

        try:
            port = serial.Serial(
                self.connection.device, self.connection.baud, timeout=0, write_timeout=0
            )
        except (OSError, ValueError, serial.SerialException) as err:
            log.debug("%s: cannot open (%s); retrying", self.name, err)
            return
        self._port = port
        self._fd = port.fileno()
        self._decoder = self._decoder_for(stream=True)  # no stale tail
        asyncio.get_running_loop().add_reader(self._fd, self._readable)
        log.info("%s: open", self.name)

    async def _keep_open(self) -> None:
        while not self._closed:
            await asyncio.sleep(RECONNECT_EVERY)
            if self._port is None and not self._closed:
                self._try_open()

    def _readable(self) -> None:
        try:
            data = os.read(self._fd, 4096)
        except BlockingIOError:
            return
        except OSError:
            data = b""
        if not data:
            self._drop_port()
            return
        self._deliver(self._decoder, data, lambda sysid: True)

    def _writable(self) -> None:
        self._flush()

    def _flush(self) -> None:
        """Write as much of the queue as the port takes now; wait for writability for the rest."""
        if self._fd is None:
            return
        loop = asyncio.get_running_loop()
        try:
            n = os.write(self._fd, self._out) if self._out else 0
        except BlockingIOError:
            n = 0
        except OSError:
            self._drop_port()
            return
        del self._out[:n]
        if self._out:
            loop.add_writer(self._fd, self._writable)
        else:
            loop.remove_writer(self._fd)

    def _drop_port(self) -> None:
        if self._port is None:
            return
        loop = asyncio.get_running_loop()
        loop.remove_reader(self._fd)
        loop.remove_writer(self._fd)
        with contextlib.suppress(Exception):
            self._port.close()
        self._port = None
        self._fd = None
        self._out.clear()
        if not self._closed:
            log.warning("%s: port closed; reopening", self.name)

    def send(self, sysid: int, frame: bytes) -> bool:
        if self._port is None:
            self.stats.unroutable += 1
            return False
        if len(self._out) + len(frame) > MAX_TX_BUFFER:
            self.stats.tx_dropped += 1
            return False
        queued = bool(self._out)
        self._out += frame
        if not queued:
            self._flush()
            if self._port is None:  # the write failed: the port is gone
                self.stats.unroutable += 1
                return False
        self._count_sent(frame)
        return True

    def broadcast(self, frame: bytes) -> int:
        return int(self.send(0, frame))

    def close(self) -> None:
        self._closed = True
        with contextlib.suppress(RuntimeError):  # no running loop: nothing registered
            self._drop_port()
        if self._port is not None:  # the loop was gone: close the port anyway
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


def make_link(
    connection: Connection | str, on_message: OnMessage, signing: Signing | None = None
) -> Link:
    """A link (not yet open) for a connection string or a parsed Connection; with
    ``signing`` it hands on only correctly signed, new frames."""
    if isinstance(connection, str):
        connection = parse_connection(connection)
    return _KINDS[connection.kind](connection, on_message, signing)
