"""mission.connection: MAVProxy/mavutil connection strings."""

from __future__ import annotations

import pickle

import pytest
from hypothesis import given
from hypothesis import strategies as st

from mission.connection import (
    ACCEPTED_FORMS,
    DEFAULT_BAUD,
    Connection,
    ConnectionStringError,
    parse_connection,
    same_endpoint,
)

ACCEPTED = [
    # text, expected, canonical str
    ("udpin:0.0.0.0:14550", Connection("udpin", "0.0.0.0", 14550), "udpin:0.0.0.0:14550"),
    ("udpin:127.0.0.1:0", Connection("udpin", "127.0.0.1", 0), "udpin:127.0.0.1:0"),
    ("udp:127.0.0.1:14550", Connection("udpin", "127.0.0.1", 14550), "udpin:127.0.0.1:14550"),
    ("udpout:10.0.0.2:14550", Connection("udpout", "10.0.0.2", 14550), "udpout:10.0.0.2:14550"),
    ("udpout:localhost:1", Connection("udpout", "localhost", 1), "udpout:localhost:1"),
    ("tcp:127.0.0.1:5760", Connection("tcp", "127.0.0.1", 5760), "tcp:127.0.0.1:5760"),
    ("tcp:sitl.example.org:65535", Connection("tcp", "sitl.example.org", 65535), None),
    ("tcpin:0.0.0.0:5760", Connection("tcpin", "0.0.0.0", 5760), "tcpin:0.0.0.0:5760"),
    ("tcpin:0.0.0.0:0", Connection("tcpin", "0.0.0.0", 0), "tcpin:0.0.0.0:0"),
    ("udpin:[::]:14550", Connection("udpin", "::", 14550), "udpin:[::]:14550"),
    ("udpout:[fe80::1%eth0]:14550", Connection("udpout", "fe80::1%eth0", 14550), None),
    ("UDPIN:0.0.0.0:14550", Connection("udpin", "0.0.0.0", 14550), "udpin:0.0.0.0:14550"),
    ("  tcp:127.0.0.1:5760\n", Connection("tcp", "127.0.0.1", 5760), "tcp:127.0.0.1:5760"),
    ("/dev/ttyUSB0", Connection("serial", device="/dev/ttyUSB0", baud=57600), "/dev/ttyUSB0:57600"),
    ("/dev/ttyUSB0:115200", Connection("serial", device="/dev/ttyUSB0", baud=115200), None),
    (
        "/dev/ttyACM0,921600",
        Connection("serial", device="/dev/ttyACM0", baud=921600),
        "/dev/ttyACM0:921600",
    ),
    ("COM3", Connection("serial", device="COM3", baud=DEFAULT_BAUD), "COM3:57600"),
    ("COM12:57600", Connection("serial", device="COM12", baud=57600), "COM12:57600"),
    ("com4,115200", Connection("serial", device="COM4", baud=115200), "COM4:115200"),
    (
        "/dev/serial/by-path/pci-0000:00:14.0-usb-0:2:1.0",
        Connection("serial", device="/dev/serial/by-path/pci-0000:00:14.0-usb-0:2:1.0", baud=57600),
        "/dev/serial/by-path/pci-0000:00:14.0-usb-0:2:1.0:57600",
    ),
    (
        "/dev/serial/by-path/pci-0000:00:14.0-usb-0:2:1.0,115200",
        Connection(
            "serial", device="/dev/serial/by-path/pci-0000:00:14.0-usb-0:2:1.0", baud=115200
        ),
        "/dev/serial/by-path/pci-0000:00:14.0-usb-0:2:1.0:115200",
    ),
]


@pytest.mark.parametrize(("text", "expected", "canonical"), ACCEPTED)
def test_accepted_forms(text: str, expected: Connection, canonical: str | None) -> None:
    c = parse_connection(text)
    assert c == expected
    assert str(c) == (canonical if canonical is not None else text)
    assert parse_connection(str(c)) == c


def test_properties() -> None:
    c = parse_connection("udpin:0.0.0.0:14550")
    assert c.is_network and c.listens and not c.is_serial
    assert c.address == ("0.0.0.0", 14550)
    s = parse_connection("/dev/ttyUSB0")
    assert s.is_serial and not s.is_network and not s.listens
    with pytest.raises(ValueError):
        _ = s.address
    assert not parse_connection("tcp:127.0.0.1:5760").listens


ERRORS = [
    ("", "is empty"),
    ("   ", "is empty"),
    ("udpin", "not a network address or a serial device"),
    ("14550", "not a network address or a serial device"),
    ("localhost:14550", "unknown scheme 'localhost:'"),
    ("udpbcast:0.0.0.0:14550", "unknown scheme 'udpbcast:'"),
    ("serial:/dev/ttyUSB0", "unknown scheme 'serial:'"),
    ("udpin:0.0.0.0", "port missing"),
    ("udpin:0.0.0.0:", "port missing"),
    ("udpout:127.0.0.1", "port missing"),
    ("tcp:127.0.0.1:", "port missing"),
    ("udpin::14550", "host is empty"),
    ("tcp::5760", "host is empty"),
    ("udpout:127.0.0.1:0", "port 0 is out of range 1..65535 (port 0 is only for listening"),
    ("tcp:127.0.0.1:0", "port 0 is out of range 1..65535"),
    ("udpin:0.0.0.0:65536", "port 65536 is out of range 0..65535"),
    ("tcp:127.0.0.1:99999999999999999999", "out of range"),
    ("udpin:0.0.0.0:-1", "port '-1' is not a whole number"),
    ("udpin:0.0.0.0:port", "port 'port' is not a whole number"),
    ("udpin:0.0.0.0:14550.5", "is not a whole number"),
    ("udpin:256.0.0.1:14550", "'256.0.0.1' is not an IPv4 address"),
    ("udpin:1.2.3:14550", "'1.2.3' is not an IPv4 address"),
    ("udpin:-bad-.host:14550", "is not a host name or IPv4 address"),
    ("udpin:a_b:14550", "is not a host name"),
    ("udpin:::1:14550", "too many ':'"),
    ("udpin:[::1:14550", "no closing ']'"),
    ("udpin:[::1]14550", "missing ':PORT'"),
    ("udpin:[zz]:14550", "is not an IPv6 address"),
    ("udpin:0.0.0.0 :14550", "whitespace"),
    ("udpin:0.0.0.0:14550\x00", "control characters"),
    ("/dev/", "is not a serial device"),
    ("/dev/ttyUSB0:0", "baud rate 0 is out of range"),
    ("/dev/ttyUSB0:", "baud rate missing"),
    ("/dev/ttyUSB0,", "baud rate missing"),
    ("/dev/ttyUSB0,fast", "baud rate 'fast' is not a whole number"),
    ("/dev/ttyUSB0,57600,8N1", "more than one ','"),
    ("/dev/ttyUSB0,99999999999", "out of range"),
    ("COM0", "COM port numbers start at 1"),
    ("COM3:", "baud rate missing"),
    ("COM3,", "baud rate missing"),
    ("COM3:x", "baud rate 'x' is not a whole number"),
    ("COM3:57600:1", "is not a whole number"),
    ("ttyUSB0:57600", "unknown scheme"),
]


@pytest.mark.parametrize(("text", "fragment"), ERRORS)
def test_errors(text: str, fragment: str) -> None:
    with pytest.raises(ConnectionStringError) as info:
        parse_connection(text)
    err = info.value
    assert isinstance(err, ValueError)
    assert fragment in err.problem
    message = str(err)
    assert repr(text) in message  # quotes the string as given
    assert err.problem in message  # says what is wrong
    assert message.endswith(f"accepted forms: {ACCEPTED_FORMS}")  # shows the forms
    for form in ("udpin:HOST:PORT", "udpout:HOST:PORT", "tcp:HOST:PORT", "DEVICE:BAUD"):
        assert form in message


def test_not_a_string() -> None:
    with pytest.raises(ConnectionStringError, match="must be a string, not int"):
        parse_connection(14550)  # type: ignore[arg-type]


def test_long_string_is_shortened_in_message() -> None:
    with pytest.raises(ConnectionStringError) as info:
        parse_connection("x" * 500)
    assert len(str(info.value)) < 500


def test_error_pickles() -> None:
    err = ConnectionStringError("udpin:x", "port missing")
    again = pickle.loads(pickle.dumps(err))
    assert isinstance(again, ConnectionStringError)
    assert (again.text, again.problem, str(again)) == (err.text, err.problem, str(err))


@pytest.mark.parametrize(
    ("text", "mirror"),
    [
        ("udpin:127.0.0.1:14550", "udpout:127.0.0.1:14550"),
        ("udpout:127.0.0.1:14550", "udpin:127.0.0.1:14550"),
        ("udpout:192.168.1.7:14551", "udpin:192.168.1.7:14551"),
        ("tcp:127.0.0.1:5760", "tcpin:127.0.0.1:5760"),
        ("tcpin:127.0.0.1:5760", "tcp:127.0.0.1:5760"),
        ("udpin:0.0.0.0:14550", "udpout:127.0.0.1:14550"),  # wildcard -> loopback
        ("tcpin:0.0.0.0:5760", "tcp:127.0.0.1:5760"),
        ("udpin:[::]:14550", "udpout:[::1]:14550"),
        ("/dev/ttyUSB0:115200", "/dev/ttyUSB0:115200"),
        ("COM3", "COM3:57600"),
    ],
)
def test_mirrored(text: str, mirror: str) -> None:
    c = parse_connection(text)
    assert str(c.mirrored()) == mirror
    if "0.0.0.0" not in text and "[::]" not in text:
        assert c.mirrored().mirrored() == c


@pytest.mark.parametrize("text", ["udpin:0.0.0.0:0", "tcpin:127.0.0.1:0"])
def test_mirrored_port_zero_refused(text: str) -> None:
    with pytest.raises(ConnectionStringError, match="cannot be mirrored"):
        parse_connection(text).mirrored()


@given(st.text(max_size=60))
def test_random_text_only_raises_connection_string_error(text: str) -> None:
    try:
        c = parse_connection(text)
    except ConnectionStringError:
        return
    assert parse_connection(str(c)) == c


_ALPHABET = "udpintcoTUDPINCOM/dev:,[]0123456789.-abcxyz%"


@given(st.text(alphabet=_ALPHABET, max_size=40))
def test_near_miss_text_only_raises_connection_string_error(text: str) -> None:
    try:
        c = parse_connection(text)
    except ConnectionStringError:
        return
    assert c.kind in ("udpin", "udpout", "tcp", "tcpin", "serial")
    assert parse_connection(str(c)) == c


_hosts = st.one_of(
    st.sampled_from(["localhost", "127.0.0.1", "0.0.0.0", "::", "::1", "fe80::1", "sitl-1.lan"]),
    st.tuples(*[st.integers(0, 255)] * 4).map(lambda t: ".".join(map(str, t))),
)


@given(
    st.sampled_from(["udpin", "udpout", "tcp", "tcpin"]),
    _hosts,
    st.integers(1, 65535),
)
def test_network_round_trip(kind: str, host: str, port: int) -> None:
    c = Connection(kind, host=host, port=port)
    assert parse_connection(str(c)) == c
    assert parse_connection(str(c.mirrored())) == c.mirrored()


@given(
    st.one_of(
        st.from_regex(r"/dev/[A-Za-z0-9_./:-]{1,30}", fullmatch=True).filter(
            lambda d: not d.endswith("/") and not d.endswith(":")
        ),
        st.integers(1, 256).map(lambda n: f"COM{n}"),
    ),
    st.integers(1, 4_000_000),
)
def test_serial_round_trip(device: str, baud: int) -> None:
    c = Connection("serial", device=device, baud=baud)
    assert parse_connection(str(c)) == c
    assert parse_connection(f"{device},{baud}") == c


@pytest.mark.parametrize(
    ("a", "b", "same"),
    [
        ("udpin:127.0.0.1:14550", "udpout:127.0.0.1:14550", True),
        ("udpin:0.0.0.0:14550", "udpout:127.0.0.1:14550", True),
        ("tcpin:localhost:5760", "tcp:[::1]:5760", True),
        ("tcpin:localhost:5760", "udpin:[::]:5760", False),  # TCP and UDP: two port spaces
        ("udpin:10.0.0.2:14550", "udpout:10.0.0.2:14550", True),
        ("udpin:127.0.0.1:14550", "udpout:127.0.0.1:14551", False),
        ("udpin:127.0.0.1:14550", "udpout:10.0.0.2:14550", False),  # another machine's port
        ("udpin:127.0.0.1:0", "tcpin:127.0.0.1:0", False),  # two free ports
        ("/dev/ttyUSB0:57600", "/dev/ttyUSB0,115200", True),
        ("/dev/ttyUSB0", "/dev/ttyUSB1", False),
        ("/dev/ttyUSB0", "udpin:127.0.0.1:14550", False),
    ],
)
def test_same_endpoint(a: str, b: str, same: bool) -> None:
    ca, cb = parse_connection(a), parse_connection(b)
    assert same_endpoint(ca, cb) is same and same_endpoint(cb, ca) is same
