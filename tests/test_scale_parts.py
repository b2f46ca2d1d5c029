"""The parts made fast for 254-vehicle fleets, each against the slow, plain way it replaced:
MAVLink framing against pymavlink's, every follower's setpoint packed at once against one
message built at a time, the flight figures' running aggregates against every
sample kept, the minimum separation against every pair, the safety filter's exact
closest approach against its samples, and the simulator's lateness histogram."""

from __future__ import annotations

import math
import random

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gcs import safety
from gcs.metrics import FORM_HOLD, FORM_TOLERANCE, FlightMetrics, min_separation
from mission import wire
from mission.wire import FrameDecoder, FrameEncoder, decode_plain, mavlink, x25_crc
from vehicle_sim.simulator import LagMeter


def _random_message(cls: type, rnd: random.Random) -> wire.Message:
    """An instance of a number-only message type with random (or zero) fields."""
    args = []
    for ftype in cls.fieldtypes:
        bits = int("".join(c for c in ftype if c.isdigit()) or 32)
        if ftype.startswith(("float", "double")):
            args.append(rnd.choice([0.0, rnd.uniform(-1e4, 1e4)]))
        elif ftype.startswith("int"):
            args.append(rnd.choice([0, rnd.randrange(-(2 ** (bits - 1)), 2 ** (bits - 1))]))
        else:
            args.append(rnd.choice([0, rnd.randrange(0, 2**bits)]))
    return cls(*args)


@given(st.binary(max_size=64))
def test_the_checksum_is_pymavlinks(data):
    assert x25_crc(data) == mavlink.x25crc(data).crc


def test_frames_are_byte_for_byte_pymavlinks():
    rnd = random.Random(1)
    ours, theirs = FrameEncoder(7, 1), mavlink.MAVLink(None, 7, 1)
    messages = [_random_message(p.cls, rnd) for p in wire._PLAIN.values()]
    messages += [
        mavlink.MAVLink_statustext_message(6, b"hello"),  # text, and a field named "id"
        mavlink.MAVLink_param_set_message(1, 1, b"FS_GCS_ENABLE", 3.0, 9),
        mavlink.MAVLink_heartbeat_message(0, 0, 0, 0, 0, 0),  # all zeros: one byte kept
    ]
    for _ in range(2):  # the sequence wraps round
        for msg in messages:
            assert ours.encode(msg) == bytes(msg.pack(theirs))
            theirs.seq = (theirs.seq + 1) % 256


def test_packed_payloads_frame_as_their_messages_do_signed_or_not():
    """A stream producer's Packed payload (the simulator's 25 Hz streams) is framed byte for
    byte as its message object is, and signed the same way."""
    rnd = random.Random(3)
    kinds = (
        mavlink.MAVLink_attitude_message,
        mavlink.MAVLink_local_position_ned_message,
        mavlink.MAVLink_global_position_int_message,
    )
    for signing in (None, wire.Signing(bytes(range(32)))):
        packed_enc, plain_enc = FrameEncoder(3, 1, signing), FrameEncoder(3, 1, signing)
        for _ in range(300):  # the sequence wraps round
            msg = _random_message(rnd.choice(kinds), rnd)
            values = (getattr(msg, f) for f in msg.ordered_fieldnames)
            packed = wire.Packed(type(msg), type(msg).unpacker.pack(*values))
            a, b = packed_enc.encode(packed), plain_enc.encode(msg)
            if signing is None:
                assert a == b
            else:  # the same but for the signature's timestamp (and so the signature)
                assert a[:-13] == b[:-13] and len(a) == len(b)
                checker = FrameDecoder(signing=wire.Signing(signing.key))
                decoded = [m for m, _ in checker.feed(a)]  # the signature holds
                assert [type(m) for m in decoded] == [type(msg)]
                assert packed.message().to_dict() == decoded[0].to_dict()


_FLOATS = st.floats(-1e4, 1e4)  # float64, rounded to float32 on the wire
_ROW = st.tuples(
    st.integers(1, 255),
    st.tuples(_FLOATS, _FLOATS, _FLOATS),  # velocity
    st.none() | st.tuples(_FLOATS, _FLOATS, _FLOATS),  # acceleration
    st.none() | st.floats(-math.pi, math.pi) | st.just(math.inf),  # yaw (inf: none)
    st.none() | st.tuples(_FLOATS, _FLOATS, _FLOATS),  # position
)


@settings(max_examples=60, deadline=None)
@given(st.lists(_ROW, min_size=1, max_size=12), st.integers(0, 2**32 - 1))
def test_every_followers_setpoint_packed_at_once_is_byte_for_byte_the_one_built_alone(rows, ms):
    """The GCS packs every follower's SET_POSITION_TARGET_LOCAL_NED in one go
    (``ap.velocity_setpoints``, NaN standing for "none"); each frame is the one the
    per-message builder gives, whatever is given or left out."""
    from gcs import autopilots as ap

    def arr(values):
        return np.array([v if v is not None else (math.nan,) * 3 for v in values], dtype=float)

    targets = np.array([r[0] for r in rows])
    vel, acc, pos = arr([r[1] for r in rows]), arr([r[2] for r in rows]), arr([r[4] for r in rows])
    yaw = np.array([math.nan if r[3] is None else r[3] for r in rows])
    packed_enc, plain_enc = FrameEncoder(255, 190), FrameEncoder(255, 190)
    at_once = ap.velocity_setpoints(targets, ms, vel, acc, yaw, pos)
    for row, packed in zip(rows, at_once, strict=True):
        target, v, a, y, p = row
        alone = ap.velocity_setpoint(
            target, ms, np.array(v), None if a is None else np.array(a), y,
            pos=None if p is None else np.array(p),
        )  # fmt: skip
        assert packed_enc.encode(packed) == plain_enc.encode(alone)
        assert packed.get_type() == alone.get_type()


def test_a_row_is_only_made_of_a_message_of_scalar_fields():
    assert wire.row_dtype(mavlink.MAVLink_local_position_ned_message).itemsize == 28
    with pytest.raises(ValueError, match="STATUSTEXT has array or string fields"):
        wire.row_dtype(mavlink.MAVLink_statustext_message)


def test_number_only_frames_decode_as_pymavlink_decodes_them():
    rnd = random.Random(2)
    encoder, theirs = FrameEncoder(9, 2), mavlink.MAVLink(None)
    assert len(wire._PLAIN) > 100
    for p in wire._PLAIN.values():
        frame = encoder.encode(_random_message(p.cls, rnd))
        a, b = decode_plain(frame), theirs.decode(bytearray(frame))
        assert a.to_dict() == b.to_dict()
        assert (a.get_srcSystem(), a.get_srcComponent(), a.get_seq(), a.get_msgId()) == (
            b.get_srcSystem(), b.get_srcComponent(), b.get_seq(), b.get_msgId()
        )  # fmt: skip
        assert (bytes(a.get_msgbuf()), bytes(a.get_payload()), a.get_crc()) == (
            bytes(b.get_msgbuf()), bytes(b.get_payload()), b.get_crc()
        )  # fmt: skip
        if len(frame) > 12:
            bad = bytearray(frame)
            bad[10] ^= 0x5A
            with pytest.raises(mavlink.MAVError):
                decode_plain(bytes(bad))
    text = encoder.encode(mavlink.MAVLink_statustext_message(6, b"hi"))
    assert decode_plain(text) is None  # text: pymavlink's


@settings(max_examples=300)
@given(st.binary(max_size=300))
def test_the_decoder_with_the_fast_path_survives_any_bytes(data):
    dec = FrameDecoder()
    got = dec.feed(b"\xfd" + data)
    assert dec.counters.packets == len(got)


def _slow_figures(samples, followers: int) -> dict:
    """Time to form and every phase's RMS from every sample kept (the old way)."""
    t = np.array([s[0] for s in samples])
    seg = np.array([s[1] for s in samples])
    err = np.array([s[2] for s in samples]).reshape(len(samples), followers)
    inside = np.all(np.nan_to_num(err, nan=math.inf) <= FORM_TOLERANCE, axis=1)
    formed, start = None, None
    for k in range(len(t)):
        start = (start if start is not None else k) if inside[k] else None
        if start is not None and t[k] - t[start] >= FORM_HOLD:
            formed = float(t[start])
            break
    after = t >= (formed if formed is not None else math.inf)
    rms = {}
    for s in sorted(set(seg)):
        e = err[(seg == s) & after]
        e = e[np.isfinite(e)]
        rms[int(s)] = float(np.sqrt(np.mean(e * e))) if e.size else None
    return {"time_to_form": formed, "rms": rms}


@pytest.mark.parametrize("seed", range(6))
def test_running_figures_equal_the_figures_of_every_sample(seed):
    rng = np.random.default_rng(seed)
    m = 4
    fm = FlightMetrics([f"f{i}" for i in range(m)], ["leader", *[f"f{i}" for i in range(m)]])
    samples, segment = [], 0
    for k in range(600):
        segment += rng.random() < 0.01
        err = np.abs(rng.normal(0.0, 0.05 if k > 100 else 0.5, m))
        if rng.random() < 0.03 and not 100 < k < 300:  # unknown now and then
            err[rng.integers(m)] = math.nan
        samples.append((0.05 * k, segment, err))
        pos = rng.normal(0.0, 3.0, (m + 1, 3))
        fm.add(0.05 * k, segment, f"s{segment}", err, pos, np.ones(m + 1))
    slow = _slow_figures(samples, m)
    got = fm.summary()
    assert got["time_to_form"] == slow["time_to_form"]
    assert got["time_to_form"] is not None
    for phase in got["phases"]:
        want = slow["rms"][phase["segment"]]
        assert phase["rms"] == (want if want is None else pytest.approx(want, rel=1e-12))
    assert any(p["rms"] is not None for p in got["phases"])


def test_the_figures_do_not_grow_with_the_flight():
    fm = FlightMetrics(["f"], ["leader", "f"])
    pos = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    for k in range(20_000):  # 1000 s at 20 Hz
        fm.add(0.05 * k, k // 5000, "x", np.array([0.01]), pos, np.ones(2))
    assert not fm._run  # formed: nothing held
    assert fm.summary()["samples"] == 20_000


@given(
    st.integers(2, 60).flatmap(
        lambda n: st.lists(
            st.tuples(*[st.floats(-50, 50, allow_nan=False)] * 3), min_size=n, max_size=n
        )
    ),
    st.integers(0, 3),
)
def test_minimum_separation_is_the_closest_pair(points, duplicates):
    p = np.array(points)
    p[: min(duplicates, len(p) - 1)] = p[-1]  # some on the very same point
    p[0] = math.nan if duplicates == 3 else p[0]
    d, (i, j) = min_separation(p)
    known = np.flatnonzero(np.all(np.isfinite(p), axis=1))
    if len(known) < 2:
        assert math.isnan(d)
        return
    brute = min(np.linalg.norm(p[a] - p[b]) for x, a in enumerate(known) for b in known[x + 1 :])
    assert d == pytest.approx(brute, abs=1e-9)
    assert i < j and np.linalg.norm(p[i] - p[j]) == pytest.approx(d, abs=1e-12)


_vec = st.tuples(st.floats(-5, 5), st.floats(-5, 5))


@settings(max_examples=300)
@given(_vec, _vec, _vec, st.floats(0, 3), st.floats(0, 3), st.floats(0.1, 3))
def test_the_closest_approach_is_exact(rel, mine, theirs, t1, t2, h):
    """Against 3001 instants over the horizon (the filter judges on it: sampled at 31, a
    fast crossing passed unseen between two of them)."""
    args = (np.array([rel]), np.array([mine]), np.array([t1]), np.array([theirs]), np.array([t2]))
    exact = safety._closest_exact(*args, h)[0]
    fine = np.linspace(0.0, h, 3001)
    me = np.minimum(fine, t1)[:, None] * mine
    them = np.minimum(fine, t2)[:, None] * theirs
    assert exact == pytest.approx(np.min(np.linalg.norm(np.array(rel) + them - me, axis=1)),
                                  abs=5e-3)  # fmt: skip


def test_a_block_of_254_flying_in_its_slots_is_left_alone():
    w, n = 16, 254
    pos = np.array([[-2.0 * (i // w), 2.0 * (i % w - 7.5), -5.0] for i in range(n)])
    vel = np.tile([2.0, 0.0, 0.0], (n, 1))
    rows = np.arange(1, n)
    cmd = np.tile([2.0, 0.0], (n - 1, 1))
    limits = safety.Limits(separation=0.9, horizon=1.5, reach=4.0, reaction=0.5, brake=2.0)
    out = safety.filter_commands(pos, vel, rows, cmd, np.ones(n - 1, bool), limits)
    assert not out.changed.any()
    assert np.allclose(out.nearest, 2.0)
    vel[5, :2] = [0.0, 3.0]  # one turns into its neighbour
    out = safety.filter_commands(pos, vel, rows, cmd, np.ones(n - 1, bool), limits)
    assert out.changed.any() and out.changed.sum() <= 4


def test_the_lateness_histogram():
    lag = LagMeter()
    assert lag.quantile(0.99) == 0.0
    for late in [0.0] * 98 + [0.0105, 0.2]:
        lag.add(late)
    assert lag.count == 100 and lag.max == 0.2
    assert lag.quantile(0.5) == pytest.approx(0.001)
    assert lag.quantile(0.99) == pytest.approx(0.011)
    assert "max 200 ms" in lag.describe()
    lag.add(99.0)  # past the last bin: counted there, the max exact
    assert lag.max == 99.0 and lag.count == 101


def test_the_gust_field_made_before_a_live_clock_starts_is_the_same_field():
    from mission.model import Environment, Wind
    from vehicle_sim.environment import atmosphere

    env = Environment(wind=Wind(speed=3.0, direction=math.radians(270.0), gusts=0.6), seed=4)
    pos = np.random.default_rng(0).normal(0.0, 5.0, (5, 3))
    plain, prepared = atmosphere(env, 5, 0.01), atmosphere(env, 5, 0.01)
    prepared.prepare(pos)  # the first minute of the frozen field, made now
    assert len(prepared.series.samples) > 1000
    for _ in range(300):
        assert np.array_equal(plain.sample(pos), prepared.sample(pos))
