"""A private loopback for a flight: this process, and what it starts, in a network namespace.

Real SITL stacks bind fixed ports by instance number (ArduPilot 5501 + 10 N,
PX4 14540 + N, 18570 + N, ...) and PX4's GCS link sends to UDP 14550. Two
fleets on one machine, or a fleet beside a user's QGroundControl, would
collide. As root, ``enter_private_loopback()`` moves the calling process into
a new network namespace (``unshare(CLONE_NEWNET)``) whose only interface is
its own loopback, brought up here: every child started afterwards inherits
it, sees nothing of the host's network, and vanishes with it. It must be
called while the process has a single thread (namespaces are per thread).
"""

from __future__ import annotations

import ctypes
import fcntl
import os
import socket
import struct

CLONE_NEWNET = 0x40000000
_SIOCGIFFLAGS = 0x8913
_SIOCSIFFLAGS = 0x8914
_IFF_UP = 0x1


class NamespaceError(OSError):
    """The private network namespace could not be made."""


def can_unshare() -> bool:
    """Whether this process may make a network namespace (root)."""
    return os.geteuid() == 0


def enter_private_loopback() -> None:
    """Move this process into a new network namespace with only ``lo``, and bring ``lo`` up."""
    libc = ctypes.CDLL("libc.so.6", use_errno=True)
    if libc.unshare(CLONE_NEWNET) != 0:
        err = ctypes.get_errno()
        raise NamespaceError(err, f"unshare(CLONE_NEWNET) failed: {os.strerror(err)}")
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        req = struct.pack("16sH14x", b"lo", 0)
        flags = struct.unpack("16sH14x", fcntl.ioctl(s, _SIOCGIFFLAGS, req))[1]
        fcntl.ioctl(s, _SIOCSIFFLAGS, struct.pack("16sH14x", b"lo", flags | _IFF_UP))
