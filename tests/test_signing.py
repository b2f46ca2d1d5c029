"""MAVLink 2 signing (mission.wire.Signing): keys, signed frames, and what a signed
decoder refuses, each counted: unsigned, forged, replayed, stale."""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mission.wire import (
    NEW_STREAM_AGE,
    FrameDecoder,
    FrameEncoder,
    Signing,
    SigningKeyError,
    mavlink,
    signing_key,
    signing_timestamp,
)

KEY = bytes(range(32))


def heartbeat() -> mavlink.MAVLink_heartbeat_message:
    return mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 3, 3
    )


def signed_at(stamp: int, key: bytes = KEY) -> bytes:
    """A heartbeat from (1, 1) signed with ``key`` at timestamp ``stamp`` (pymavlink)."""
    mav = mavlink.MAVLink(None, 1, 1)
    mav.signing.secret_key, mav.signing.sign_outgoing, mav.signing.timestamp = key, True, stamp
    return bytes(heartbeat().pack(mav))


def test_keys_from_raw_bytes_hex_and_a_passphrase_hashed_as_mavproxy_does(tmp_path: Path) -> None:
    raw = tmp_path / "raw.key"
    raw.write_bytes(KEY)
    assert signing_key(raw) == KEY
    hexed = tmp_path / "hex.key"
    hexed.write_text(KEY.hex() + "\n")
    assert signing_key(hexed) == KEY
    phrase = tmp_path / "phrase.key"
    phrase.write_text("correct horse battery staple\n")
    assert signing_key(phrase) == hashlib.sha256(b"correct horse battery staple").digest()
    empty = tmp_path / "empty.key"
    empty.write_text("  \n")
    with pytest.raises(SigningKeyError, match=r"empty\.key: the signing key file is empty"):
        signing_key(empty)
    with pytest.raises(SigningKeyError, match=r"missing\.key: cannot read"):
        signing_key(tmp_path / "missing.key")
    binary = tmp_path / "binary.key"
    binary.write_bytes(b"\xff\xfe" * 20)
    with pytest.raises(SigningKeyError, match="not a signing key: 40 bytes"):
        signing_key(binary)


def test_a_signed_frame_is_accepted_once_and_pymavlink_agrees_it_is_signed() -> None:
    frame = FrameEncoder(1, 1, Signing(KEY)).encode(heartbeat())
    assert frame[2] & 0x01  # the signed flag
    mav = mavlink.MAVLink(None)
    mav.signing.secret_key = KEY
    assert mav.decode(bytearray(frame)).get_type() == "HEARTBEAT"  # pymavlink checks it
    dec = FrameDecoder(signing=Signing(KEY))
    assert [m.get_type() for m, _ in dec.feed(frame)] == ["HEARTBEAT"]
    assert dec.feed(frame) == []  # the same frame again: a replay
    assert dec.counters.replayed == 1 and dec.counters.dropped == 1


def test_a_signed_decoder_refuses_unsigned_forged_and_stale_frames() -> None:
    dec = FrameDecoder(signing=Signing(KEY))
    c = dec.counters
    assert dec.feed(FrameEncoder(1, 1).encode(heartbeat())) == []
    assert c.unsigned == 1
    assert dec.feed(FrameEncoder(1, 1, Signing(bytes(32))).encode(heartbeat())) == []
    assert c.bad_signature == 1
    assert dec.feed(signed_at(signing_timestamp() - 2 * NEW_STREAM_AGE)) == []  # 2 min old
    assert c.stale_timestamp == 1
    assert c.packets == 0 and c.dropped == 3


def test_a_forged_frame_with_a_future_timestamp_does_not_lock_out_the_genuine_stream() -> None:
    """pymavlink's own check believes a frame's timestamp before its signature: one forged
    frame stamped far ahead would make every genuine frame after it a 'replay'."""
    genuine = FrameEncoder(1, 1, Signing(KEY))
    dec = FrameDecoder(signing=Signing(KEY))
    assert len(dec.feed(genuine.encode(heartbeat()))) == 1
    assert dec.feed(signed_at(signing_timestamp() + 10**12, key=bytes(32))) == []
    assert dec.counters.bad_signature == 1
    assert len(dec.feed(genuine.encode(heartbeat()))) == 1  # still heard


def test_streams_are_told_apart_by_link_sysid_and_compid() -> None:
    dec = FrameDecoder(signing=Signing(KEY))
    for sysid, compid, link_id in ((1, 1, 0), (2, 1, 0), (1, 2, 0), (1, 1, 1)):
        frame = FrameEncoder(sysid, compid, Signing(KEY, link_id=link_id)).encode(heartbeat())
        assert len(dec.feed(frame)) == 1
    assert dec.counters.packets == 4 and dec.counters.dropped == 0


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=600))
def test_a_signed_decoder_never_raises_and_counts_everything(data: bytes) -> None:
    dec = FrameDecoder(signing=Signing(KEY))
    dec.feed(data)
    assert dec.counters.packets == 0  # nobody without the key makes a frame it accepts
