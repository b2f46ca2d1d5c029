"""MAVLink on the wire, shared by the simulated vehicles and the ground station.

Framing, CRC and encode/decode are pymavlink's generated ``ardupilotmega``
dialect (MAVLink 2; it includes ``common``). What this module adds is a frame
splitter that never raises: every byte that arrives is either part of a
decoded frame or counted as something dropped (garbage between frames, a
truncated or oversized datagram, a bad CRC, an unknown message id), so a link
survives anything and the counts say what it survived.

Datagram links (UDP) decode each datagram on its own: a frame cut off at the
end of a datagram is dropped, never glued to the next one. Stream links (TCP,
serial) keep the undecoded tail for the next read.
"""

from __future__ import annotations

import binascii
import hashlib
import re
import struct
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

STX_V1 = 0xFE
STX_V2 = 0xFD
_IFLAG_SIGNED = 0x01
_SIGNATURE_LEN = 13
#: Largest datagram accepted; anything bigger is dropped whole and counted.
#: A MAVLink 2 frame is at most 280 bytes; senders pack several per datagram
#: up to the path MTU, never near this.
MAX_DATAGRAM_BYTES = 4096
#: A stream buffer that grows past this without yielding a frame is reset.
_MAX_STREAM_TAIL = 4 * 280

Message = mavlink.MAVLink_message


@dataclass
class Counters:
    """What one link (or one vehicle endpoint) received, and what it dropped.

    ``packets`` are frames that decoded; everything else is dropped and
    counted by reason. ``rejected`` is for frames that decoded but that the
    layer above refused (wrong target, non-finite values, a sysid not in the
    mission, a sysid from a second address).
    """

    packets: int = 0
    bytes: int = 0
    mavlink1: int = 0
    bad_crc: int = 0
    unknown_id: int = 0
    malformed: int = 0
    truncated: int = 0
    oversized: int = 0
    garbage_bytes: int = 0
    rejected: int = 0
    #: With signing on (``Signing``): frames refused for carrying no signature, a wrong
    #: one, a timestamp not after their stream's last (a replay), or a new stream's
    #: timestamp more than a minute old.
    unsigned: int = 0
    bad_signature: int = 0
    replayed: int = 0
    stale_timestamp: int = 0

    @property
    def dropped(self) -> int:
        """Frames or datagrams lost for any reason (garbage bytes not included)."""
        return (
            self.bad_crc
            + self.unknown_id
            + self.malformed
            + self.truncated
            + self.oversized
            + self.rejected
            + self.unsigned
            + self.bad_signature
            + self.replayed
            + self.stale_timestamp
        )

    def as_dict(self) -> dict[str, int]:
        d = asdict(self)
        d["dropped"] = self.dropped
        return d


def frame_length(buf: bytes | bytearray, i: int) -> int | None:
    """Length in bytes of the frame starting at ``buf[i]`` (a STX byte).

    Returns None when the header itself is incomplete or declares invalid
    incompatibility flags (so it cannot be a frame start).
    """
    n = len(buf) - i
    if buf[i] == STX_V1:
        if n < 2:
            return None
        return 6 + buf[i + 1] + 2
    if n < 3:
        return None
    flags = buf[i + 2]
    if flags & ~_IFLAG_SIGNED:
        return None
    return 10 + buf[i + 1] + 2 + (_SIGNATURE_LEN if flags & _IFLAG_SIGNED else 0)


class SigningKeyError(ValueError):
    """A signing key file that cannot be read or holds no usable key."""


#: MAVLink 2 signing timestamps count 10 µs units from 2015-01-01 00:00 UTC.
SIGNING_EPOCH = 1420070400.0
#: A stream not heard before is accepted if its timestamp is at most this old, 10 µs
#: units (one minute, as the MAVLink signing specification and pymavlink say).
NEW_STREAM_AGE = 6_000_000


def signing_timestamp(unix_time: float | None = None) -> int:
    """The signing timestamp of ``unix_time`` (default: now), 10 µs units since 2015."""
    t = time.time() if unix_time is None else unix_time
    return max(int((t - SIGNING_EPOCH) * 100_000), 0)


def signing_key(path: str | Path) -> bytes:
    """The 32-byte secret key in ``path``: 32 raw bytes, 64 hex digits, or a passphrase
    (any other text, one line), hashed with SHA-256 as MAVProxy's ``signing setup``
    does. Raises SigningKeyError naming the file."""
    try:
        data = Path(path).read_bytes()
    except OSError as err:
        raise SigningKeyError(f"{path}: cannot read the signing key: {err.strerror}") from None
    if len(data) == 32:
        return data
    try:
        text = data.decode("utf-8").strip()
    except UnicodeDecodeError:
        raise SigningKeyError(
            f"{path}: not a signing key: {len(data)} bytes that are not text "
            "(a key is 32 raw bytes, 64 hex digits or a passphrase)"
        ) from None
    if not text:
        raise SigningKeyError(f"{path}: the signing key file is empty")
    if len(text) == 64:
        try:
            return bytes.fromhex(text)
        except ValueError:
            pass
    return hashlib.sha256(text.encode("utf-8")).digest()


@dataclass
class Signing:
    """MAVLink 2 message signing with one secret key.

    An encoder given it signs every frame (pymavlink's packing; timestamps from the
    wall clock, never going back); a decoder given it accepts only frames whose signature is right
    and whose timestamp is after the last one of the same stream (link id, sysid,
    compid), a new stream's at most a minute old. The signature is checked
    before the timestamp is believed, so a forged frame cannot move a stream's
    timestamp on and lock its genuine frames out (pymavlink's own check does).
    """

    key: bytes
    link_id: int = 0
    streams: dict[tuple[int, int, int], int] = field(default_factory=dict)
    _last_sent: int = 0

    def __post_init__(self) -> None:
        if len(self.key) != 32:
            raise SigningKeyError(f"a signing key is 32 bytes, got {len(self.key)}")

    def next_timestamp(self) -> int:
        """The timestamp for the next frame sent: now, and after the last one."""
        self._last_sent = max(signing_timestamp(), self._last_sent + 1)
        return self._last_sent

    def check(self, frame: bytes, counters: Counters) -> bool:
        """Whether a received frame is correctly signed and new; counts the refusals."""
        if frame[0] != STX_V2 or not frame[2] & _IFLAG_SIGNED:
            counters.unsigned += 1
            return False
        if hashlib.sha256(self.key + frame[:-6]).digest()[:6] != frame[-6:]:
            counters.bad_signature += 1
            return False
        link_id = frame[-13]
        stamp = int.from_bytes(frame[-12:-6], "little")
        stream = (link_id, frame[5], frame[6])
        last = self.streams.get(stream)
        if last is not None and stamp <= last:
            counters.replayed += 1
            return False
        if last is None and stamp + NEW_STREAM_AGE < max(signing_timestamp(), self._newest()):
            counters.stale_timestamp += 1
            return False
        self.streams[stream] = stamp
        return True

    def _newest(self) -> int:
        return max(self.streams.values(), default=0)


@dataclass(frozen=True)
class _Plain:
    """A message type whose fields are all numbers (no array, no text): decoded here."""

    cls: type
    unpacker: struct.Struct
    orders: tuple[int, ...]
    crc_extra: int


def _plain_types() -> dict[int, _Plain]:
    plain = {}
    for msg_id, cls in mavlink.mavlink_map.items():
        if all(n == 1 for n in cls.lengths) and "char" not in cls.fieldtypes:
            plain[msg_id] = _Plain(cls, cls.unpacker, tuple(cls.orders), cls.crc_extra)
    return plain


_PLAIN = _plain_types()


def decode_plain(frame: bytes) -> Message | None:
    """Decode a MAVLink 2 frame of a type with only number fields (the telemetry and the
    commands that make up nearly all traffic) as pymavlink's ``MAVLink.decode`` does, at
    a third of its cost; None for any other frame (MAVLink 1, arrays, text), which
    pymavlink decodes. ``frame`` is one whole frame (``frame_length`` long). Raises
    MAVError on a bad checksum, as pymavlink does. A signature is not checked here
    (``Signing.check``)."""
    if frame[0] != STX_V2:
        return None
    msg_id = frame[7] | frame[8] << 8 | frame[9] << 16
    plain = _PLAIN.get(msg_id)
    if plain is None:
        return None
    mlen = frame[1]
    end = 10 + mlen
    crc = frame[end] | frame[end + 1] << 8
    if x25_crc(frame[1:end] + bytes((plain.crc_extra,))) != crc:
        raise mavlink.MAVError(f"invalid MAVLink CRC in msgID {msg_id}")
    size = plain.unpacker.size
    payload = frame[10:end]
    if mlen < size:
        payload += bytes(size - mlen)  # MAVLink 2 trims trailing zeros
    values = plain.unpacker.unpack(payload[:size])
    msg = plain.cls(*[values[k] for k in plain.orders])
    msg._signed = False
    msg._msgbuf = bytearray(frame)
    msg._payload = frame[6 : len(frame) - 2 - (_SIGNATURE_LEN if frame[2] & _IFLAG_SIGNED else 0)]
    msg._crc = crc
    msg._header = mavlink.MAVLink_header(
        msg_id, frame[2], frame[3], mlen, frame[4], frame[5], frame[6]
    )
    return msg


class FrameDecoder:
    """Splits bytes into MAVLink 1/2 frames and decodes them, counting losses.

    ``feed`` returns ``(message, raw_frame)`` pairs in arrival order. It does
    not raise on any input.
    """

    def __init__(
        self,
        *,
        stream: bool = False,
        counters: Counters | None = None,
        signing: Signing | None = None,
    ) -> None:
        self.stream = stream
        self.counters = counters if counters is not None else Counters()
        #: with a Signing, only correctly signed new frames are returned
        self.signing = signing
        self._mav = mavlink.MAVLink(None)
        self._tail = bytearray()

    def feed(self, data: bytes | bytearray) -> list[tuple[Message, bytes]]:
        c = self.counters
        c.bytes += len(data)
        if not self.stream:
            if len(data) > MAX_DATAGRAM_BYTES:
                c.oversized += 1
                return []
            return self._scan(bytes(data), final=True)[0]
        self._tail += data
        out, used = self._scan(bytes(self._tail), final=False)
        del self._tail[:used]
        if len(self._tail) > _MAX_STREAM_TAIL:
            c.garbage_bytes += len(self._tail)
            self._tail.clear()
        return out

    def _scan(self, buf: bytes, *, final: bool) -> tuple[list[tuple[Message, bytes]], int]:
        """Decode frames in ``buf``; returns them and how many bytes were consumed.

        With ``final`` False (streams) an incomplete frame at the end is left
        unconsumed for the next call; with ``final`` True it is dropped.
        """
        c = self.counters
        out: list[tuple[Message, bytes]] = []
        i = 0
        n = len(buf)
        while i < n:
            b = buf[i]
            if b != STX_V1 and b != STX_V2:
                j = i + 1
                while j < n and buf[j] != STX_V1 and buf[j] != STX_V2:
                    j += 1
                c.garbage_bytes += j - i
                i = j
                continue
            length = frame_length(buf, i)
            if length is None:
                if not final and n - i < 3:
                    return out, i  # header incomplete: wait for more bytes
                c.garbage_bytes += 1
                i += 1
                continue
            if i + length > n:
                if not final:
                    return out, i
                c.truncated += 1
                c.garbage_bytes += 1
                i += 1
                continue
            frame = buf[i : i + length]
            msg = self._decode(frame)
            if msg is None:
                # A bad frame whose declared length lands on another frame
                # start (or the end) was probably only corrupted inside:
                # skip all of it. Otherwise the length byte itself may be
                # wrong, so resynchronise on the next byte.
                end = i + length
                if end == n or buf[end] in (STX_V1, STX_V2):
                    i = end
                else:
                    i += 1
                continue
            out.append((msg, frame))
            i += length
        return out, n

    def _decode(self, frame: bytes) -> Message | None:
        c = self.counters
        try:
            msg = decode_plain(frame)
            if msg is None:
                msg = self._mav.decode(bytearray(frame))
        except mavlink.MAVError as err:
            if "CRC" in err.message:
                c.bad_crc += 1
            else:
                c.malformed += 1
            return None
        except Exception:  # pymavlink can fail in odd ways on hostile input
            c.malformed += 1
            return None
        if isinstance(msg, mavlink.MAVLink_unknown):
            c.unknown_id += 1
            return None
        if self.signing is not None and not self.signing.check(frame, c):
            return None
        c.packets += 1
        if frame[0] == STX_V1:
            c.mavlink1 += 1
        return msg


#: Each byte's bits reversed: MAVLink's CRC (X.25, CRC-16/MCRF4XX: reflected, polynomial
#: 0x1021, start 0xFFFF) is the bit-reversal of binascii's CRC-CCITT (the same polynomial, not
#: reflected) over bit-reversed bytes, which runs in C.
_REVERSED = bytes(int(f"{i:08b}"[::-1], 2) for i in range(256))
_HEADER_V2 = struct.Struct("<BBBBBBBHB")


def x25_crc(data: bytes) -> int:
    """MAVLink's X.25 checksum of ``data`` (pymavlink's ``x25crc(data).crc``)."""
    c = binascii.crc_hqx(data.translate(_REVERSED), 0xFFFF)
    return (_REVERSED[c & 0xFF] << 8) | _REVERSED[c >> 8]


def _payload_only(mav: Any, crc_extra: int, payload: bytes, force_mavlink1: bool = False) -> bytes:
    return payload


def payload_of(msg: Message) -> bytes:
    """A message's MAVLink 2 payload, its trailing zeros trimmed (one byte kept), as
    pymavlink packs it: its generated ``pack`` with the framing step left out."""
    msg._pack = _payload_only  # the generated pack() ends in self._pack(mav, crc, payload)
    try:
        payload = msg.pack(None)
    finally:
        del msg._pack
    return payload.rstrip(b"\0") or b"\0"


class Packed(NamedTuple):
    """A message already packed: its pymavlink class and its payload as the class's
    ``unpacker`` packs it (untrimmed). What a stream producer hands ``FrameEncoder``
    instead of a message object, which costs more to build than to send."""

    kind: type[Message]
    payload: bytes

    def message(self) -> Message:
        """The same message as a pymavlink object (a message of scalar fields, as the
        streams packed this way are; the payload is in wire order)."""
        values = self.kind.unpacker.unpack(self.payload)
        return self.kind(**dict(zip(self.kind.ordered_fieldnames, values, strict=True)))

    def get_type(self) -> str:
        """The message's name, as a pymavlink object's ``get_type()``."""
        return self.kind.msgname


#: struct's codes (as pymavlink's unpackers use them) as numpy's, little-endian.
_NUMPY_CODES = {"B": "u1", "b": "i1", "H": "<u2", "h": "<i2", "I": "<u4", "i": "<i4",
                "Q": "<u8", "q": "<i8", "f": "<f4", "d": "<f8"}  # fmt: skip


def row_dtype(kind: type[Message]) -> np.dtype:
    """A numpy record whose bytes are a ``kind`` payload as its unpacker packs it
    (untrimmed): one field per message field, named as it, in wire order. Only for
    messages of scalar fields (no arrays, no strings)."""
    fmt = kind.unpacker.format
    codes = re.findall(r"(\d*)([a-zA-Z])", fmt.lstrip("<"))
    if any(count or code not in _NUMPY_CODES for count, code in codes):
        raise ValueError(f"{kind.msgname} has array or string fields ({fmt}): not a row")
    dtype = np.dtype([(name, _NUMPY_CODES[code]) for name, (_, code)
                      in zip(kind.ordered_fieldnames, codes, strict=True)])  # fmt: skip
    if dtype.itemsize != kind.unpacker.size:
        raise ValueError(f"{kind.msgname}: a row of {dtype.itemsize} bytes for {fmt}")
    return dtype


def pack_rows(kind: type[Message], rows: np.ndarray) -> list[Packed]:
    """Each record of ``rows`` (``row_dtype(kind)``) as a Packed ``kind`` message."""
    data, size = rows.tobytes(), rows.dtype.itemsize
    return [Packed(kind, data[i : i + size]) for i in range(0, len(data), size)]


class FrameEncoder:
    """Packs messages as MAVLink 2 frames from one (sysid, compid), with its own sequence;
    signed when given a Signing.

    Unsigned frames are framed here (the header, and the checksum in C: ``x25_crc``),
    byte for byte as pymavlink frames them at a third of its cost; signed ones by pymavlink.
    """

    def __init__(self, sysid: int, compid: int, signing: Signing | None = None) -> None:
        self._mav = mavlink.MAVLink(None, sysid, compid)
        self.sysid = sysid
        self.compid = compid
        self.signing = signing
        if signing is not None:
            self._mav.signing.secret_key = signing.key
            self._mav.signing.link_id = signing.link_id
            self._mav.signing.sign_outgoing = True

    def encode(self, msg: Message | Packed) -> bytes:
        seq = self._mav.seq
        if self.signing is not None:
            if isinstance(msg, Packed):
                msg = msg.message()
            self._mav.signing.timestamp = self.signing.next_timestamp()
            frame = bytes(msg.pack(self._mav))
        else:
            if isinstance(msg, Packed):
                kind = msg.kind
                payload = msg.payload.rstrip(b"\0") or b"\0"
            else:
                kind = type(msg)  # not msg.id: STATUSTEXT has a field of that name
                payload = payload_of(msg)
            msg_id = kind.id
            head = _HEADER_V2.pack(
                STX_V2, len(payload), 0, 0, seq, self.sysid, self.compid, msg_id & 0xFFFF,
                msg_id >> 16,
            )  # fmt: skip
            crc = x25_crc(head[1:] + payload + bytes((kind.crc_extra,)))
            frame = head + payload + crc.to_bytes(2, "little")
        self._mav.seq = (seq + 1) % 256
        return frame


def source_of(msg: Message) -> tuple[int, int]:
    """(sysid, compid) of a decoded message."""
    return msg.get_srcSystem(), msg.get_srcComponent()


def fields(msg: Message) -> dict[str, Any]:
    """A decoded message's fields as a plain dict (for logs and tests)."""
    return msg.to_dict()
