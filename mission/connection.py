"""Connection strings: how the ground station (or a simulated vehicle) reaches a MAVLink peer.

The accepted strings are the ones a MAVProxy / pymavlink ``mavutil`` user
already knows:

==========================  ===================================================
``udpin:HOST:PORT``         listen for UDP on HOST:PORT (port 0: any free port)
``udp:HOST:PORT``           the same as ``udpin`` (as in ``mavutil``; note that
                            MAVProxy's ``--out udp:`` means ``udpout``)
``udpout:HOST:PORT``        send UDP to HOST:PORT (port 1..65535)
``tcp:HOST:PORT``           connect out over TCP, e.g. ArduPilot SITL's 5760
``tcpin:HOST:PORT``         listen for one TCP peer on HOST:PORT (0: any port)
``DEVICE:BAUD``             a serial port; DEVICE is ``/dev/...`` or ``COMn``
``DEVICE,BAUD``             the same (MAVProxy's ``--master=/dev/ttyUSB0,57600``)
``DEVICE``                  a serial port at 57600 baud (telemetry radios)
==========================  ===================================================

HOST is a host name, an IPv4 address, or an IPv6 address in brackets
(``udpin:[::]:14550``). The scheme is case-insensitive; ``str()`` of a parsed
:class:`Connection` gives the canonical string (``udp:`` becomes ``udpin:``,
serial ports are written ``DEVICE:BAUD``), and parsing that gives the same
connection back.

Linux device paths may themselves contain colons
(``/dev/serial/by-path/pci-0000:00:14.0-usb-0:2:1.0``): in ``DEVICE:BAUD`` the
part after the last colon is the baud rate only when it is all digits;
otherwise the whole string is the device. ``DEVICE,BAUD`` is never ambiguous.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

#: Network kinds, and which of them listen (bind) rather than connect out.
NETWORK_KINDS = ("udpin", "udpout", "tcp", "tcpin")
LISTEN_KINDS = ("udpin", "tcpin")
KINDS = (*NETWORK_KINDS, "serial")
#: Baud rate of a serial port given without one (SiK telemetry radios), bit/s.
DEFAULT_BAUD = 57600

#: The scheme aliases accepted in front of HOST:PORT.
_SCHEMES = {"udpin": "udpin", "udp": "udpin", "udpout": "udpout", "tcp": "tcp", "tcpin": "tcpin"}
#: What the peer of a connection uses to reach it (see Connection.mirrored).
_MIRROR = {"udpin": "udpout", "udpout": "udpin", "tcp": "tcpin", "tcpin": "tcp"}
#: Wildcard bind addresses and the loopback address a mirrored peer sends to.
_WILDCARD_TO_LOOPBACK = {"0.0.0.0": "127.0.0.1", "::": "::1"}

ACCEPTED_FORMS = (
    "udpin:HOST:PORT, udp:HOST:PORT (same as udpin), udpout:HOST:PORT, "
    "tcp:HOST:PORT, tcpin:HOST:PORT, or a serial port DEVICE:BAUD, DEVICE,BAUD "
    f"or DEVICE (baud {DEFAULT_BAUD}) where DEVICE is /dev/... or COMn"
)

#: The accepted forms' outline as a regular expression (for the mission's JSON Schema:
#: editors flag a string that cannot be a connection; parse_connection has the last word).
CONNECTION_PATTERN = (
    r"^(?:(?:[Uu][Dd][Pp](?:[Ii][Nn]|[Oo][Uu][Tt])?|[Tt][Cc][Pp](?:[Ii][Nn])?):.+:[0-9]+"
    r"|/dev/.+|[Cc][Oo][Mm][0-9]+(?:[:,][0-9]+)?)$"
)

_HOSTNAME_LABEL = re.compile(r"^(?!-)[A-Za-z0-9-]{1,63}(?<!-)$")
_IPV4_LIKE = re.compile(r"^[0-9.]+$")
_IPV6 = re.compile(r"^[0-9A-Fa-f:.]+(%[A-Za-z0-9_.-]+)?$")
_COM = re.compile(r"^COM([0-9]+)$", re.IGNORECASE)
_DIGITS = re.compile(r"^[0-9]+$")


class ConnectionStringError(ValueError):
    """A connection string that is not one of the accepted forms.

    ``text`` is the string as given, ``problem`` what is wrong with it; the
    message quotes the string, says what is wrong and lists the accepted forms.
    """

    def __init__(self, text: object, problem: str) -> None:
        self.text = text
        self.problem = problem
        shown = (
            repr(text) if not isinstance(text, str) or len(text) <= 80 else repr(text[:60]) + "..."
        )
        super().__init__(f"connection string {shown}: {problem}; accepted forms: {ACCEPTED_FORMS}")

    def __reduce__(self) -> tuple[type[ConnectionStringError], tuple[object, str]]:
        return type(self), (self.text, self.problem)


@dataclass(frozen=True)
class Connection:
    """A parsed connection string.

    ``kind`` is one of ``udpin``, ``udpout``, ``tcp``, ``tcpin``, ``serial``.
    Network kinds have ``host`` (name or address, IPv6 without brackets) and
    ``port`` (0..65535; 0 only when listening, meaning any free port); serial
    has ``device`` (``/dev/...`` or ``COMn``) and ``baud`` (bit/s).
    """

    kind: str
    host: str | None = None
    port: int | None = None
    device: str | None = None
    baud: int | None = None

    @property
    def is_serial(self) -> bool:
        return self.kind == "serial"

    @property
    def is_network(self) -> bool:
        return self.kind in NETWORK_KINDS

    @property
    def listens(self) -> bool:
        """True when this side binds and waits for the peer (``udpin``, ``tcpin``)."""
        return self.kind in LISTEN_KINDS

    @property
    def address(self) -> tuple[str, int]:
        """(host, port) of a network connection, as the socket API takes it."""
        if self.host is None or self.port is None:
            raise ValueError(f"{self} is not a network connection")
        return self.host, self.port

    def __str__(self) -> str:
        if self.kind == "serial":
            return f"{self.device}:{self.baud}"
        host = f"[{self.host}]" if self.host is not None and ":" in self.host else self.host
        return f"{self.kind}:{host}:{self.port}"

    def mirrored(self) -> Connection:
        """The connection the peer uses to reach this one (the simulator's side of a GCS link).

        ``udpin`` <-> ``udpout`` and ``tcp`` <-> ``tcpin`` on the same host and
        port; a serial port mirrors to itself (the other end of the cable is
        not ours to name). A listener bound to the wildcard address
        (``0.0.0.0`` or ``::``) is reached at the loopback address
        (``127.0.0.1`` / ``::1``): sending to a wildcard is not portable.

        Raises ConnectionStringError for a listener on port 0: the port is
        chosen when the socket binds, so the peer cannot know it in advance.
        """
        if self.kind == "serial":
            return self
        if self.listens and self.port == 0:
            raise ConnectionStringError(
                str(self),
                "a listener on port 0 (any free port) cannot be mirrored: "
                "the peer cannot know the port before the socket is bound",
            )
        host = self.host
        if self.listens and host in _WILDCARD_TO_LOOPBACK:
            host = _WILDCARD_TO_LOOPBACK[host]
        return Connection(_MIRROR[self.kind], host=host, port=self.port)


def _local(host: str) -> bool:
    return host in _WILDCARD_TO_LOOPBACK or host in ("localhost", "::1") or host.startswith("127.")


def same_endpoint(a: Connection, b: Connection) -> bool:
    """Whether ``a`` and ``b`` name the same port on this machine or the same serial device:
    the same transport (UDP or TCP, separate port spaces) and port (not 0), on one host or
    on two local ones (a wildcard, loopback or ``localhost``). A GCS forwarding to one of
    its own links would hear its own relay, or fail to bind the port twice."""
    if a.kind == "serial" or b.kind == "serial":
        return a.kind == b.kind and a.device == b.device
    if a.kind[:3] != b.kind[:3] or not a.port or a.port != b.port:
        return False
    if a.host is None or b.host is None:
        return False
    return a.host == b.host or (_local(a.host) and _local(b.host))


def parse_connection(text: str) -> Connection:
    """Parse a MAVProxy/mavutil-style connection string (see the module docstring).

    Surrounding whitespace is ignored. Raises ConnectionStringError (a
    ValueError) for anything else, never another exception.
    """
    if not isinstance(text, str):
        raise ConnectionStringError(text, f"must be a string, not {type(text).__name__}")
    s = text.strip()
    if not s:
        raise ConnectionStringError(text, "is empty")
    if any(c.isspace() for c in s) or not s.isprintable():
        raise ConnectionStringError(text, "contains whitespace or control characters")
    scheme, sep, rest = s.partition(":")
    kind = _SCHEMES.get(scheme.lower()) if sep else None
    if kind is not None:
        return _parse_network(text, kind, rest)
    if s.startswith("/dev/") or _COM.match(s.split(",")[0].split(":")[0]):
        return _parse_serial(text, s)
    if sep and re.fullmatch(r"[A-Za-z][A-Za-z0-9+.-]*", scheme):
        raise ConnectionStringError(text, f"unknown scheme {scheme + ':'!r}")
    raise ConnectionStringError(text, "not a network address or a serial device")


def _parse_network(text: str, kind: str, rest: str) -> Connection:
    """HOST:PORT after the scheme; ``[v6]:PORT`` for IPv6."""
    if rest.startswith("["):
        close = rest.find("]")
        if close < 0:
            raise ConnectionStringError(text, "IPv6 address has no closing ']'")
        host, after = rest[1:close], rest[close + 1 :]
        if not after.startswith(":"):
            raise ConnectionStringError(text, "missing ':PORT' after the host")
        port_text = after[1:]
        if not host or not _IPV6.match(host) or ":" not in host:
            raise ConnectionStringError(text, f"{host!r} is not an IPv6 address")
    else:
        host, sep, port_text = rest.rpartition(":")
        if not sep:
            raise ConnectionStringError(text, "needs HOST:PORT after the scheme (port missing)")
        if ":" in host:
            raise ConnectionStringError(
                text, "too many ':' (write an IPv6 host in brackets, e.g. [::1]:14550)"
            )
        _check_host(text, host)
    if not port_text:
        raise ConnectionStringError(text, "port missing")
    if not _DIGITS.match(port_text):
        raise ConnectionStringError(text, f"port {port_text!r} is not a whole number")
    low = 0 if kind in LISTEN_KINDS else 1
    port = int(port_text) if len(port_text) <= 6 else None
    if port is None or not low <= port <= 65535:
        why = "" if low == 0 or port != 0 else " (port 0 is only for listening: udpin/tcpin)"
        shown = port if port is not None else _short(port_text)
        raise ConnectionStringError(text, f"port {shown} is out of range {low}..65535{why}")
    return Connection(kind, host=host, port=port)


def _short(digits: str) -> str:
    """A long run of digits, shortened for a message."""
    return digits if len(digits) <= 12 else f"{digits[:6]}...({len(digits)} digits)"


def _check_host(text: str, host: str) -> None:
    """A host name (RFC 1123) or a dotted IPv4 address."""
    if not host:
        raise ConnectionStringError(text, "host is empty (use 0.0.0.0 to listen on all addresses)")
    if _IPV4_LIKE.match(host):
        parts = host.split(".")
        if len(parts) != 4 or not all(p and len(p) <= 3 and int(p) <= 255 for p in parts):
            raise ConnectionStringError(text, f"{host!r} is not an IPv4 address")
        return
    name = host[:-1] if host.endswith(".") else host
    if len(name) > 253 or not all(_HOSTNAME_LABEL.match(label) for label in name.split(".")):
        raise ConnectionStringError(text, f"{host!r} is not a host name or IPv4 address")


def _parse_serial(text: str, s: str) -> Connection:
    """DEVICE, DEVICE:BAUD or DEVICE,BAUD."""
    if "," in s:
        device, _, baud_text = s.rpartition(",")
        if "," in device:
            raise ConnectionStringError(text, "more than one ',' (write DEVICE,BAUD)")
    elif _COM.match(s.split(":")[0]):
        device, sep, baud_text = s.partition(":")
        if sep and not baud_text:
            raise ConnectionStringError(text, "baud rate missing after ':'")
        baud_text = baud_text if sep else ""
    else:
        head, sep, tail = s.rpartition(":")
        device, baud_text = (head, tail) if sep and _DIGITS.match(tail) else (s, "")
        if sep and not tail:
            raise ConnectionStringError(text, "baud rate missing after ':'")
    com = _COM.match(device)
    if com:
        if int(com.group(1)[:6]) == 0:
            raise ConnectionStringError(text, f"{device!r}: COM port numbers start at 1")
        device = f"COM{int(com.group(1))}"
    elif not device.startswith("/dev/") or device == "/dev/" or device.endswith("/"):
        raise ConnectionStringError(text, f"{device!r} is not a serial device (/dev/... or COMn)")
    if baud_text == "" and ("," in s or (com and ":" in s)):
        raise ConnectionStringError(text, "baud rate missing")
    if baud_text == "":
        return Connection("serial", device=device, baud=DEFAULT_BAUD)
    if not _DIGITS.match(baud_text):
        raise ConnectionStringError(text, f"baud rate {baud_text!r} is not a whole number")
    baud = int(baud_text) if len(baud_text) <= 9 else None
    if baud is None or not 1 <= baud <= 20_000_000:
        shown = baud if baud is not None else _short(baud_text)
        raise ConnectionStringError(text, f"baud rate {shown} is out of range 1..20000000")
    return Connection("serial", device=device, baud=baud)
