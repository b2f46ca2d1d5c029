"""gcs.link over real sockets: UDP and TCP on 127.0.0.1 (ports chosen at bind time) and a
serial port on a real pseudo-terminal pair opened by pyserial.

Peers are plain sockets (or the pty's master side) speaking hand-made MAVLink 2
frames from mission.wire.FrameEncoder, so each test says exactly what went on
the wire. Every asyncio test runs under ``run``, which fails the test if
anything raised inside the event loop (a callback, a protocol method).
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import socket
import sys
import time
import tty
from collections.abc import Awaitable, Callable

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from gcs import link as link_mod
from gcs.link import (
    Link,
    LinkStats,
    SerialLink,
    TcpLink,
    UdpInLink,
    UdpOutLink,
    make_link,
)
from mission.connection import Connection, ConnectionStringError, parse_connection
from mission.wire import MAX_DATAGRAM_BYTES, FrameDecoder, FrameEncoder, Message, mavlink

LOOPBACK = "127.0.0.1"


# ---- helpers ---------------------------------------------------------------------------------
def run(body: Callable[[], Awaitable[object]], timeout: float = 10.0) -> object:
    """Run ``body()`` in a fresh event loop; fail if anything raised inside the loop."""
    errors: list[dict] = []

    async def main() -> object:
        asyncio.get_running_loop().set_exception_handler(lambda _loop, ctx: errors.append(ctx))
        return await asyncio.wait_for(body(), timeout)

    result = asyncio.run(main())
    assert not errors, f"exceptions inside the event loop: {errors}"
    return result


async def until(pred: Callable[[], bool], what: str, timeout: float = 3.0) -> None:
    """Poll ``pred`` every millisecond until it holds; fail after ``timeout`` s."""
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout
    while not pred():
        if loop.time() > end:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        await asyncio.sleep(0.001)


def heartbeat(sysid: int, compid: int = 1) -> bytes:
    """An ArduCopter HEARTBEAT (GUIDED, armed) from (sysid, compid), MAVLink 2."""
    msg = mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 89 | 128, 4, 4, 3
    )
    return FrameEncoder(sysid, compid).encode(msg)


def statustext(sysid: int, text: str) -> bytes:
    msg = mavlink.MAVLink_statustext_message(mavlink.MAV_SEVERITY_INFO, text.encode())
    return FrameEncoder(sysid, 1).encode(msg)


_GCS = FrameEncoder(255, mavlink.MAV_COMP_ID_MISSIONPLANNER)


def command_to(target: int, tag: float) -> bytes:
    """A COMMAND_LONG from the GCS to ``target``; ``tag`` (param1) tells frames apart."""
    msg = mavlink.MAVLink_command_long_message(
        target, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0, tag, 0, 0, 0, 0, 0, 0
    )
    return _GCS.encode(msg)


def decode(data: bytes) -> list[Message]:
    return [m for m, _ in FrameDecoder(stream=True).feed(data)]


def tags(datagrams: list[bytes]) -> list[tuple[int, float]]:
    """(target_system, tag) of every COMMAND_LONG in ``datagrams``."""
    return [
        (m.target_system, m.param1)
        for d in datagrams
        for m in decode(d)
        if m.get_type() == "COMMAND_LONG"
    ]


class Inbox:
    """An ``on_message`` callback that keeps everything it is given."""

    def __init__(self) -> None:
        self.items: list[tuple[Link, Message, bytes]] = []

    def __call__(self, link: Link, msg: Message, frame: bytes) -> None:
        self.items.append((link, msg, frame))

    def sources(self, link: Link | None = None) -> list[int]:
        return [m.get_srcSystem() for lk, m, _ in self.items if link is None or lk is link]

    def count(self, sysid: int, kind: str | None = None) -> int:
        return sum(
            1
            for _, m, _ in self.items
            if m.get_srcSystem() == sysid and (kind is None or m.get_type() == kind)
        )


class Peer(asyncio.DatagramProtocol):
    """A UDP socket on 127.0.0.1 standing in for a vehicle (or a router of several)."""

    def __init__(self) -> None:
        self.received: list[bytes] = []
        self.sources: list[tuple[str, int]] = []
        self.transport: asyncio.DatagramTransport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self.received.append(data)
        self.sources.append(addr[:2])

    @property
    def address(self) -> tuple[str, int]:
        return self.transport.get_extra_info("sockname")[:2]

    def send(self, data: bytes, to: tuple[str, int]) -> None:
        self.transport.sendto(data, to)

    def close(self) -> None:
        self.transport.close()


async def open_peer(port: int = 0) -> Peer:
    _, peer = await asyncio.get_running_loop().create_datagram_endpoint(
        Peer, local_addr=(LOOPBACK, port)
    )
    return peer


async def open_udpin(inbox: Inbox) -> UdpInLink:
    link = make_link(f"udpin:{LOOPBACK}:0", inbox)
    assert isinstance(link, UdpInLink)
    await link.open()
    return link


# ---- udpin: one port, many vehicles ------------------------------------------------------------
def test_udpin_answers_each_sysid_at_its_own_address_never_broadcast() -> None:
    async def body() -> None:
        inbox = Inbox()
        link = await open_udpin(inbox)
        peers = {sysid: await open_peer() for sysid in (1, 2, 3)}
        for sysid, peer in peers.items():
            peer.send(heartbeat(sysid), link.local_address)
        await until(lambda: sorted(inbox.sources()) == [1, 2, 3], "a heartbeat from each")
        for sysid, peer in peers.items():
            assert link.address_of(sysid) == peer.address
        assert link.sysids == {1, 2, 3}
        port = link.local_address[1]
        assert port != 0 and link.name == f"udpin:{LOOPBACK}:{port}"  # the port it got

        # A frame for vehicle 2 first, then one marker each for 1 and 3: loopback keeps
        # each socket's order, so a broadcast copy would reach 1 and 3 before their marker.
        assert link.send(2, command_to(2, 22.0))
        assert link.send(1, command_to(1, 11.0))
        assert link.send(3, command_to(3, 33.0))
        await until(lambda: all(p.received for p in peers.values()), "every vehicle's frame")
        assert tags(peers[1].received) == [(1, 11.0)]
        assert tags(peers[2].received) == [(2, 22.0)]
        assert tags(peers[3].received) == [(3, 33.0)]
        assert all(src == link.local_address for p in peers.values() for src in p.sources)
        assert link.stats.sent == 3
        assert link.stats.sent_bytes == sum(len(d) for p in peers.values() for d in p.received)

        # a sysid never heard has no address: not sent anywhere, counted
        assert not link.send(9, command_to(9, 99.0))
        assert link.stats.unroutable == 1
        assert link.address_of(9) is None
        link.close()
        for p in peers.values():
            p.close()

    run(body)


def test_a_broadcast_reaches_every_peer_once_on_udpin_and_tcpin() -> None:
    """What a forward to other ground software does (gcs/forward.py): one frame to every
    address that has spoken on a udpin link (two sysids behind one address get it once),
    and to every connection of a tcpin link."""

    async def body() -> None:
        inbox = Inbox()
        link = await open_udpin(inbox)
        peers = [await open_peer() for _ in range(2)]
        peers[0].send(heartbeat(7), link.local_address)
        peers[0].send(heartbeat(8), link.local_address)
        peers[1].send(heartbeat(9), link.local_address)
        await until(lambda: sorted(inbox.sources()) == [7, 8, 9], "three heartbeats")
        assert link.broadcast(command_to(1, 42.0)) == 2
        await until(lambda: all(p.received for p in peers), "the broadcast")
        await asyncio.sleep(0.05)
        assert [tags(p.received) for p in peers] == [[(1, 42.0)], [(1, 42.0)]]
        link.close()
        for p in peers:
            p.close()

        tcp = make_link(f"tcpin:{LOOPBACK}:0", inbox)
        await tcp.open()
        assert tcp.name == f"tcpin:{LOOPBACK}:{tcp.local_address[1]}"  # the port it got
        clients = [await asyncio.open_connection(*tcp.local_address) for _ in range(2)]
        await until(lambda: tcp.connections == 2, "two connections")
        assert tcp.broadcast(command_to(1, 43.0)) == 2
        for reader, _ in clients:
            data = await reader.readexactly(len(command_to(1, 0.0)))
            assert tags([data]) == [(1, 43.0)]
        tcp.close()
        for _, writer in clients:
            writer.close()

    run(body)


def test_udpin_two_vehicles_behind_one_address_both_work() -> None:
    async def body() -> None:
        inbox = Inbox()
        link = await open_udpin(inbox)
        router = await open_peer()
        other = await open_peer()
        # a router forwards two vehicles from one socket, even packed in one datagram
        router.send(heartbeat(4) + heartbeat(5), link.local_address)
        other.send(heartbeat(6), link.local_address)
        await until(lambda: sorted(inbox.sources()) == [4, 5, 6], "three vehicles")
        assert link.address_of(4) == link.address_of(5) == router.address
        assert link.send(5, command_to(5, 5.0))
        assert link.send(4, command_to(4, 4.0))
        await until(lambda: len(router.received) == 2, "both frames at the router")
        assert tags(router.received) == [(5, 5.0), (4, 4.0)]
        assert other.received == []
        assert link.stats.address_conflicts == 0
        assert link.stats.rx.rejected == 0
        link.close()
        router.close()
        other.close()

    run(body)


def test_udpin_sysid_stays_pinned_however_long_its_address_is_silent(
    caplog: pytest.LogCaptureFixture,
) -> None:
    """A sysid is bound to the address it was first heard from for the whole flight: a
    second address claiming it is refused and counted, even after the first has gone
    quiet (a spoofer waiting out a link drop must not take the leader). Only the
    operator's logged ``move`` re-binds it, to the address the claim came from."""

    async def body() -> None:
        inbox = Inbox()
        link = await open_udpin(inbox)
        first, second = await open_peer(), await open_peer()
        stats = link.stats

        first.send(heartbeat(7), link.local_address)
        await until(lambda: inbox.count(7) == 1, "the first address's heartbeat")
        second.send(heartbeat(7), link.local_address)
        await until(lambda: stats.address_conflicts == 1, "the conflict")
        assert stats.rx.rejected == 1
        assert stats.rx.packets == 2  # it decoded, then was refused
        assert inbox.count(7) == 1  # never handed on
        assert link.address_of(7) == first.address  # the pin did not move
        assert link.claims() == {7: second.address}

        # the first address goes quiet; the second keeps claiming: still refused (the
        # link keeps no clock: how long the silence lasts makes no difference)
        await asyncio.sleep(0.5)
        second.send(statustext(7, "I am the leader now"), link.local_address)
        await until(lambda: stats.address_conflicts == 2, "the second conflict")
        assert inbox.count(7, "STATUSTEXT") == 0
        assert link.address_of(7) == first.address
        assert link.send(7, command_to(7, 1.0))
        await until(lambda: first.received, "the frame at the pinned address")
        assert second.received == []

        # the operator moves it: logged, and the claimant is now the vehicle
        with pytest.raises(KeyError):
            link.move(9)  # nobody claimed sysid 9
        with caplog.at_level("WARNING", logger="gcs.link"):
            assert link.move(7) == second.address
        assert "operator moved sysid 7" in caplog.text
        assert link.claims() == {}
        heard = inbox.count(7)
        second.send(statustext(7, "restarted on a new port"), link.local_address)
        await until(lambda: inbox.count(7) == heard + 1, "the moved vehicle's message")
        assert link.send(7, command_to(7, 2.0))
        await until(lambda: second.received, "the frame at the new address")
        assert tags(second.received) == [(7, 2.0)]
        assert len(first.received) == 1

        # the old address is now the intruder
        first.send(heartbeat(7), link.local_address)
        await until(lambda: stats.address_conflicts == 3, "the old address refused")
        assert link.address_of(7) == second.address
        assert inbox.count(7) == heard + 1
        link.close()
        first.close()
        second.close()

    run(body)


# ---- bad input: dropped and counted per link, never raised ---------------------------------------
def _bad_crc() -> bytes:
    frame = bytearray(heartbeat(8))
    frame[-1] ^= 0xFF
    return bytes(frame)


def _unknown_id() -> bytes:
    frame = bytearray(heartbeat(8))
    frame[7:10] = b"\xbb\xbb\x0b"  # message id 0x0BBBBB: in no dialect
    return bytes(frame)


BAD_DATAGRAMS = {
    "bad_crc": _bad_crc(),
    "truncated": heartbeat(8)[:-3],
    "oversized": heartbeat(8) * (MAX_DATAGRAM_BYTES // len(heartbeat(8)) + 1),
    "unknown_id": _unknown_id(),
}


@pytest.mark.parametrize("kind", sorted(BAD_DATAGRAMS))
def test_udpin_bad_datagram_is_dropped_and_counted_on_its_link(kind: str) -> None:
    async def body() -> None:
        inbox = Inbox()
        link = await open_udpin(inbox)
        bystander = await open_udpin(inbox)
        peer = await open_peer()
        peer.send(BAD_DATAGRAMS[kind], link.local_address)
        peer.send(heartbeat(8), link.local_address)  # valid traffic still flows after
        await until(lambda: inbox.count(8) == 1, "the valid heartbeat")
        rx = link.stats.rx
        assert getattr(rx, kind) == 1
        assert rx.dropped == 1
        assert rx.packets == 1
        losses = ("bad_crc", "unknown_id", "malformed", "truncated", "oversized", "rejected")
        assert {k: getattr(rx, k) for k in losses} == {k: int(k == kind) for k in losses}
        assert link.stats.as_dict()[kind] == 1
        assert bystander.stats == LinkStats()  # counts are per link
        for lk in (link, bystander):
            lk.close()
        peer.close()

    run(body)


@pytest.mark.skipif(not os.path.exists(link_mod.PROC_UDP[0]), reason="Linux's /proc/net/udp")
def test_udpin_holds_a_burst_and_counts_what_the_os_dropped_unread() -> None:
    """A UDP link asks the OS for a receive buffer of RECEIVE_BUFFER (as far as
    net.core.rmem_max grants it); datagrams the OS drops because the GCS did not read
    them in time (its buffer full) are counted on the link (``os_dropped``), read from
    /proc/net/udp, instead of vanishing."""

    async def body() -> None:
        inbox = Inbox()
        link = await open_udpin(inbox)
        sock = link.transport.get_extra_info("socket")
        with open("/proc/sys/net/core/rmem_max") as f:
            granted = min(link_mod.RECEIVE_BUFFER, int(f.read()))
        assert sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF) >= granted
        assert link.counters()["os_dropped"] == 0
        # the event loop does not run while this sends: nothing is read, the buffer fills
        raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        frame = heartbeat(8)
        sent = 3 * link_mod.RECEIVE_BUFFER // 256
        for _ in range(sent):
            raw.sendto(frame, link.local_address)
        raw.close()
        dropped = link.counters()["os_dropped"]
        assert 0 < dropped < sent
        await until(lambda: inbox.count(8) == sent - dropped, "every datagram kept")
        assert link.counters()["os_dropped"] == dropped
        link.close()

    run(body, timeout=30.0)


@pytest.mark.skipif(sys.platform != "linux", reason="Linux's SIOCGSTAMPNS")
@pytest.mark.parametrize("kind", ["udpin", "udpout"])
def test_a_udp_link_says_when_a_datagram_arrived(kind: str) -> None:
    """A burst that arrives while the GCS is busy (a control cycle) waits at the OS; the
    link hands each datagram on with ``arrived``, its kernel receive time on the monotonic
    clock, so its vehicle's sample is placed as it came, not as late as it was read (the
    very first datagram too: the stamping is on from the start). One read at once arrived
    just before; a wait past MAX_WAIT (a step of the wall clock) counts as MAX_WAIT."""

    async def body() -> None:
        seen: list[tuple[float, float]] = []  # (arrived, read), monotonic s

        def on_message(link: Link, msg: Message, frame: bytes) -> None:
            seen.append((link.arrived, time.monotonic()))

        vehicle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        vehicle.bind((LOOPBACK, 0))
        name = (
            f"udpin:{LOOPBACK}:0"
            if kind == "udpin"
            else f"udpout:{LOOPBACK}:{vehicle.getsockname()[1]}"
        )
        link = make_link(name, on_message)
        await link.open()
        sent = time.monotonic()
        for _ in range(3):  # the loop busy 0.3 s while these arrive
            vehicle.sendto(heartbeat(8), link.local_address)
        time.sleep(0.3)
        await until(lambda: len(seen) == 3, "the burst")
        for arrived, read in seen:
            assert sent <= arrived <= sent + 0.1 and read - arrived >= 0.28, seen
        vehicle.sendto(heartbeat(8), link.local_address)
        await until(lambda: len(seen) == 4, "one more")
        arrived, read = seen[3]
        assert 0.0 <= read - arrived < 0.2
        real = time.time
        link_mod.time.time = lambda: real() + 3600.0  # the wall clock stepped an hour on
        try:
            vehicle.sendto(heartbeat(8), link.local_address)
            await until(lambda: len(seen) == 5, "after the step")
        finally:
            link_mod.time.time = real
        arrived, read = seen[4]
        assert read - arrived == pytest.approx(link_mod.MAX_WAIT, abs=0.2)
        vehicle.close()
        link.close()

    run(body, timeout=30.0)


def test_udpin_mavlink1_and_2_mixed_are_both_taken_and_v1_counted() -> None:
    """MAVLink 1 is not garbage: telemetry radios set to protocol 1 send it. Taken, counted."""
    hb = mavlink.MAVLink_heartbeat_message(2, 3, 89, 4, 4, 3)
    v1 = bytes(hb.pack(mavlink.MAVLink(None, 11, 1), force_mavlink1=True))

    async def body() -> None:
        inbox = Inbox()
        link = await open_udpin(inbox)
        peer = await open_peer()
        peer.send(v1 + heartbeat(11), link.local_address)
        await until(lambda: inbox.count(11) == 2, "both heartbeats")
        assert [f[0] for _, _, f in inbox.items] == [0xFE, 0xFD]
        assert link.stats.rx.mavlink1 == 1
        assert link.stats.rx.packets == 2
        link.close()
        peer.close()

    run(body)


def test_garbage_between_frames_of_one_datagram_does_not_hide_them() -> None:
    async def body() -> None:
        inbox = Inbox()
        link = await open_udpin(inbox)
        peer = await open_peer()
        peer.send(b"\x00junk" + heartbeat(12) + b"\xfd\x01" + heartbeat(13), link.local_address)
        await until(lambda: sorted(inbox.sources()) == [12, 13], "both heartbeats")
        assert link.stats.rx.garbage_bytes >= 5
        link.close()
        peer.close()

    run(body)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    junk=st.lists(
        st.one_of(
            st.binary(min_size=1, max_size=600),
            # near-frames: a STX and a plausible header, then random bytes
            st.tuples(st.sampled_from([b"\xfd", b"\xfe"]), st.binary(max_size=300)).map(
                lambda t: t[0] + t[1]
            ),
        ),
        min_size=1,
        max_size=4,
    )
)
def test_udpin_random_datagrams_never_raise_and_traffic_flows(junk: list[bytes]) -> None:
    async def body() -> None:
        inbox = Inbox()
        link = await open_udpin(inbox)
        peer = await open_peer()
        for data in junk:
            peer.send(data, link.local_address)
        peer.send(heartbeat(42), link.local_address)
        await until(lambda: inbox.count(42) == 1, "the heartbeat after the junk")
        rx = link.stats.rx
        assert rx.bytes == sum(len(d) for d in junk) + len(heartbeat(42))
        assert rx.packets == len(inbox.items)  # whatever decoded was delivered, nothing else
        link.close()
        peer.close()

    run(body)


def test_an_exception_in_the_callback_is_counted_and_the_link_goes_on() -> None:
    async def body() -> None:
        seen: list[int] = []

        def on_message(link: Link, msg: Message, frame: bytes) -> None:
            seen.append(msg.get_srcSystem())
            if len(seen) == 1:
                raise RuntimeError("a bug upstairs")

        link = make_link(f"udpin:{LOOPBACK}:0", on_message)
        await link.open()
        peer = await open_peer()
        peer.send(heartbeat(1), link.local_address)
        peer.send(heartbeat(2), link.local_address)
        await until(lambda: len(seen) == 2, "both messages")
        assert link.stats.callback_errors == 1
        link.close()
        peer.close()

    run(body)


# ---- udpout --------------------------------------------------------------------------------------
def test_udpout_sends_to_its_target_and_hears_the_replies() -> None:
    async def body() -> None:
        inbox = Inbox()
        vehicle = await open_peer()
        link = make_link(f"udpout:{LOOPBACK}:{vehicle.address[1]}", inbox)
        assert isinstance(link, UdpOutLink)
        assert not link.send(1, command_to(1, 0.0))  # not open yet: counted, not raised
        assert link.stats.unroutable == 1
        await link.open()
        assert link.local_address[0] == LOOPBACK  # a loopback target: bound on the loopback
        # it sends before it has heard anything (the vehicle may be waiting for a GCS)
        assert link.send(1, command_to(1, 1.0))
        await until(lambda: vehicle.received, "the frame at the target")
        assert tags(vehicle.received) == [(1, 1.0)]
        assert vehicle.sources == [link.local_address]
        vehicle.send(heartbeat(1), vehicle.sources[0])
        await until(lambda: inbox.count(1) == 1, "the vehicle's reply")
        assert inbox.items[0][0] is link
        assert link.sysids == {1}
        assert link.stats.sent == 1
        link.close()
        vehicle.close()

    run(body)


# ---- tcp / tcpin ---------------------------------------------------------------------------------
class TcpVehicle:
    """A TCP server speaking for vehicle ``sysid`` (as ArduPilot SITL's port 5760 does):
    it sends a HEARTBEAT on every connection and keeps what the GCS sends."""

    def __init__(self, sysid: int) -> None:
        self.sysid = sysid
        self.writers: list[asyncio.StreamWriter] = []
        self.received: list[Message] = []
        self.server: asyncio.AbstractServer | None = None

    async def start(self, port: int = 0) -> int:
        self.server = await asyncio.start_server(self._handle, LOOPBACK, port)
        return self.server.sockets[0].getsockname()[1]

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.writers.append(writer)
        decoder = FrameDecoder(stream=True)
        frame = heartbeat(self.sysid)
        # split across two writes: the link's stream decoder reassembles it
        writer.write(frame[:5])
        await writer.drain()
        await asyncio.sleep(0.005)
        writer.write(frame[5:])
        with contextlib.suppress(OSError):
            while data := await reader.read(4096):
                self.received.extend(m for m, _ in decoder.feed(data))
        writer.close()

    def drop_connections(self) -> None:
        for w in self.writers:
            w.close()

    async def stop(self) -> None:
        self.server.close()
        self.drop_connections()
        await self.server.wait_closed()


def test_tcp_connects_survives_the_server_closing_and_reconnects(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(link_mod, "RECONNECT_EVERY", 0.02)

    async def body() -> None:
        inbox = Inbox()
        vehicle = TcpVehicle(1)
        port = await vehicle.start()
        link = make_link(f"tcp:{LOOPBACK}:{port}", inbox)
        assert isinstance(link, TcpLink)
        await link.open()
        await until(lambda: inbox.count(1, "HEARTBEAT") == 1, "the heartbeat over TCP")
        assert link.send(1, command_to(1, 1.0))
        await until(lambda: len(vehicle.received) == 1, "the command at the vehicle")
        assert vehicle.received[0].param1 == 1.0

        # the vehicle drops the connection: the link reconnects on its own
        vehicle.drop_connections()
        await until(lambda: inbox.count(1, "HEARTBEAT") == 2, "the heartbeat after reconnecting")
        assert link.connections == 2
        assert link.send(1, command_to(1, 2.0))
        await until(lambda: len(vehicle.received) == 2, "the command on the new connection")

        # the server goes away altogether: nothing to send to, attempts keep failing quietly
        await vehicle.stop()
        await until(lambda: not link.connected, "the link noticing")
        unroutable = link.stats.unroutable
        assert not link.send(1, command_to(1, 3.0))
        assert link.stats.unroutable == unroutable + 1
        await asyncio.sleep(0.1)  # several refused attempts

        # ...and comes back on the same port
        again = TcpVehicle(1)
        await again.start(port)
        await until(lambda: inbox.count(1, "HEARTBEAT") == 3, "the heartbeat from the new server")
        assert link.send(1, command_to(1, 4.0))
        await until(lambda: len(again.received) == 1, "the command at the new server")
        assert again.received[0].param1 == 4.0
        assert link.stats.rx.dropped == 0
        link.close()
        await again.stop()

    run(body)


def test_tcpin_accepts_clients_and_answers_each_on_its_own_connection() -> None:
    async def body() -> None:
        inbox = Inbox()
        link = make_link(f"tcpin:{LOOPBACK}:0", inbox)
        assert isinstance(link, TcpLink)
        await link.open()
        host, port = link.local_address
        assert host == LOOPBACK and port > 0
        clients = {}
        for sysid in (3, 4):
            reader, writer = await asyncio.open_connection(host, port)
            writer.write(heartbeat(sysid))
            clients[sysid] = (reader, writer)
        await until(lambda: sorted(inbox.sources()) == [3, 4], "both clients' heartbeats")
        assert link.connections == 2
        for sysid in (4, 3):
            assert link.send(sysid, command_to(sysid, float(sysid)))
        for sysid, (reader, _) in clients.items():
            data = await reader.readexactly(len(command_to(sysid, 0.0)))
            assert tags([data]) == [(sysid, float(sysid))]

        # a client that leaves can no longer be reached; the other still can
        clients[3][1].close()
        await until(lambda: not link.send(3, command_to(3, 0.0)), "client 3 gone")
        assert link.send(4, command_to(4, 5.0))
        data = await clients[4][0].readexactly(len(command_to(4, 0.0)))
        assert tags([data]) == [(4, 5.0)]
        link.close()
        clients[4][1].close()

    run(body)


def test_tcp_sends_to_a_peer_that_stopped_reading_are_bounded(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(link_mod, "MAX_TX_BUFFER", 4096)

    async def body() -> None:
        inbox = Inbox()
        link = make_link(f"tcpin:{LOOPBACK}:0", inbox)
        await link.open()
        _, writer = await asyncio.open_connection(*link.local_address)
        writer.write(heartbeat(3))
        await until(lambda: inbox.count(3) == 1, "the client's heartbeat")
        frame = command_to(3, 0.0)
        # the client never reads: the kernel buffers fill, then the link's own, then it drops
        for _ in range(100_000):
            link.send(3, frame)
            if link.stats.tx_dropped:
                break
        assert link.stats.tx_dropped == 1
        link.close()
        writer.close()

    run(body)


# ---- serial over a pseudo-terminal pair ----------------------------------------------------------
@contextlib.contextmanager
def pty_pair():
    """(master fd, slave device path) of a fresh pty pair in raw mode."""
    master, slave = os.openpty()
    tty.setraw(slave)
    os.set_blocking(master, False)
    try:
        yield master, os.ttyname(slave)
    finally:
        os.close(master)
        os.close(slave)


class PtyPeer:
    """The far end of a serial cable: the pty master, read through the event loop."""

    def __init__(self, master: int) -> None:
        self.master = master
        self.data = bytearray()
        asyncio.get_running_loop().add_reader(master, self._readable)

    def _readable(self) -> None:
        with contextlib.suppress(BlockingIOError):
            self.data += os.read(self.master, 65536)

    def write(self, data: bytes) -> None:
        os.write(self.master, data)

    def close(self) -> None:
        asyncio.get_running_loop().remove_reader(self.master)


def test_serial_frames_both_ways_and_split_frames_reassembled() -> None:
    with pty_pair() as (master, device):

        async def body() -> None:
            inbox = Inbox()
            link = make_link(f"{device}:57600", inbox)
            assert isinstance(link, SerialLink)
            assert link.connection == Connection("serial", device=device, baud=57600)
            await link.open()
            assert link.is_open  # opened at once, not a retry later
            peer = PtyPeer(master)
            rx = link.stats.rx

            # one frame cut in three, each piece read by the link on its own
            frame = heartbeat(21)
            pieces = (frame[:3], frame[3:12], frame[12:])
            for k, piece in enumerate(pieces):
                before = rx.bytes
                peer.write(piece)
                await until(lambda b=before: rx.bytes > b, "the link reading the piece")
                if k < len(pieces) - 1:
                    assert inbox.items == []
            assert inbox.count(21, "HEARTBEAT") == 1

            # several frames (and line noise) in one write, from two systems on one radio
            peer.write(b"\x55\xaa" + heartbeat(21) + statustext(22, "hello") + heartbeat(21))
            await until(lambda: len(inbox.items) == 4, "three more frames")
            assert inbox.sources() == [21, 21, 22, 21]
            assert rx.garbage_bytes == 2
            assert rx.dropped == 0

            # and the other way
            sent = [command_to(21, float(k)) for k in range(5)]
            for f in sent:
                assert link.send(21, f)
            await until(lambda: len(peer.data) >= sum(map(len, sent)), "frames at the far end")
            assert tags([bytes(peer.data)]) == [(21, float(k)) for k in range(5)]
            assert link.stats.sent == 5
            link.close()
            assert not link.is_open
            peer.close()

        run(body)


def test_serial_writes_never_cut_a_frame_when_the_port_is_full(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A slow radio: what the port cannot take now is queued whole, the excess dropped whole."""
    monkeypatch.setattr(link_mod, "MAX_TX_BUFFER", 8192)
    with pty_pair() as (master, device):

        async def body() -> None:
            link = make_link(f"{device}:57600", Inbox())
            await link.open()
            frames = [command_to(21, float(k)) for k in range(20_000)]
            accepted = [k for k, f in enumerate(frames) if link.send(21, f)]
            assert link.stats.tx_dropped > 0  # nobody read the far end for a while
            assert link.stats.sent == len(accepted)
            peer = PtyPeer(master)  # now the far end drains the port
            total = sum(len(frames[k]) for k in accepted)
            await until(lambda: len(peer.data) >= total, "every accepted frame", timeout=5.0)
            decoder = FrameDecoder(stream=True)
            got = [m.param1 for m, _ in decoder.feed(bytes(peer.data))]
            assert got == [float(k) for k in accepted]
            assert decoder.counters.garbage_bytes == 0
            assert decoder.counters.dropped == 0
            link.close()
            peer.close()

        run(body)


def test_serial_port_that_does_not_exist_is_retried_not_fatal(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(link_mod, "RECONNECT_EVERY", 0.02)

    async def body() -> None:
        link = make_link("/dev/formation-gcs-no-such-radio:57600", Inbox())
        await link.open()
        assert not link.is_open
        assert not link.send(1, command_to(1, 0.0))
        assert link.stats.unroutable == 1
        await asyncio.sleep(0.06)  # a few failed reopen attempts, silently
        link.close()

    run(body)


def test_serial_port_that_vanishes_is_closed_and_retried(monkeypatch: pytest.MonkeyPatch) -> None:
    """The radio is unplugged (the pty's far end closes): the link notices, stops sending,
    keeps trying to reopen, and nothing raises."""
    monkeypatch.setattr(link_mod, "RECONNECT_EVERY", 0.02)
    master, slave = os.openpty()
    tty.setraw(slave)
    device = os.ttyname(slave)

    async def body() -> None:
        inbox = Inbox()
        link = make_link(f"{device}:57600", inbox)
        await link.open()
        os.write(master, heartbeat(21))
        await until(lambda: inbox.count(21) == 1, "the heartbeat")
        os.close(master)
        os.close(slave)
        await until(lambda: not link.is_open, "the link dropping the port")
        assert not link.send(21, command_to(21, 0.0))
        assert link.stats.unroutable == 1
        await asyncio.sleep(0.06)  # reopen attempts fail quietly
        link.close()

    run(body)


# ---- several links, one callback -----------------------------------------------------------------
def test_several_links_at_once_deliver_to_one_callback() -> None:
    with pty_pair() as (master, device):

        async def body() -> None:
            inbox = Inbox()
            udpin = await open_udpin(inbox)
            vehicle = await open_peer()
            udpout = make_link(f"udpout:{LOOPBACK}:{vehicle.address[1]}", inbox)
            tcpin = make_link(f"tcpin:{LOOPBACK}:0", inbox)
            serial = make_link(f"{device}:115200", inbox)
            for lk in (udpout, tcpin, serial):
                await lk.open()
            radio = PtyPeer(master)

            udp_vehicle = await open_peer()
            udp_vehicle.send(heartbeat(1), udpin.local_address)
            udpout.send(2, command_to(2, 0.0))  # so the vehicle learns where to answer
            await until(lambda: vehicle.received, "udpout's frame")
            vehicle.send(heartbeat(2), vehicle.sources[0])
            _, writer = await asyncio.open_connection(*tcpin.local_address)
            writer.write(heartbeat(3))
            radio.write(heartbeat(4))

            await until(lambda: len(inbox.items) == 4, "one heartbeat on every link")
            by_link = {lk: sorted(inbox.sources(lk)) for lk in (udpin, udpout, tcpin, serial)}
            assert by_link == {udpin: [1], udpout: [2], tcpin: [3], serial: [4]}
            for lk in (udpin, udpout, tcpin, serial):
                assert lk.stats.rx.packets == 1
                lk.close()
            writer.close()
            radio.close()
            vehicle.close()
            udp_vehicle.close()

        run(body)


# ---- make_link -----------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("text", "cls", "kind"),
    [
        ("udpin:127.0.0.1:14550", UdpInLink, "udpin"),
        ("udp:0.0.0.0:14550", UdpInLink, "udpin"),
        ("UDPIN:[::1]:14550", UdpInLink, "udpin"),
        ("udpout:127.0.0.1:14550", UdpOutLink, "udpout"),
        ("udpout:localhost:14551", UdpOutLink, "udpout"),
        ("tcp:127.0.0.1:5760", TcpLink, "tcp"),
        ("tcpin:0.0.0.0:5760", TcpLink, "tcpin"),
        ("/dev/ttyUSB0:57600", SerialLink, "serial"),
        ("/dev/ttyACM0,115200", SerialLink, "serial"),
        ("/dev/ttyUSB1", SerialLink, "serial"),
        ("COM3:57600", SerialLink, "serial"),
    ],
)
def test_make_link_for_every_kind_of_connection_string(text: str, cls: type, kind: str) -> None:
    link = make_link(text, Inbox())
    assert type(link) is cls
    assert link.connection == parse_connection(text)
    assert link.connection.kind == kind
    assert link.name == str(parse_connection(text))
    again = make_link(parse_connection(text), Inbox())  # a parsed Connection works too
    assert type(again) is cls and again.connection == link.connection


@pytest.mark.parametrize(
    "text",
    ["udpin:127.0.0.1", "bogus:1.2.3.4:5", "", "udpout:127.0.0.1:0", "tcp:host:99999", "ttyUSB0"],
)
def test_make_link_refuses_an_unparsable_string_with_the_parser_message(text: str) -> None:
    with pytest.raises(ConnectionStringError) as expected:
        parse_connection(text)
    with pytest.raises(ConnectionStringError) as got:
        make_link(text, Inbox())
    assert str(got.value) == str(expected.value)
    assert repr(text) in str(got.value)
    assert "accepted forms" in str(got.value)
