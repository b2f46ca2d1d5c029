"""The operator's console (gcs/console.py) on a real ``python -m gcs`` over loopback UDP.

Two sockets claim the leader's sysid: the GCS keeps the first, whatever the
second says and however long the first is quiet; the operator's ``move`` (typed
on the GCS's standard input) is the one way to re-bind it, and it is logged.
"""

from __future__ import annotations

import select
import socket
import subprocess
import sys
import time
from pathlib import Path

from mission.wire import FrameDecoder, FrameEncoder, mavlink

ROOT = Path(__file__).resolve().parent.parent
PAIR = ROOT / "mission" / "pair_straight.yaml"


def heartbeat(sysid: int) -> bytes:
    msg = mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 3, 3
    )
    return FrameEncoder(sysid, 1).encode(msg)


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def peer() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.setblocking(False)
    return s


def heard_from_gcs(sock: socket.socket, seconds: float, gcs: tuple[str, int]) -> list[str]:
    """Message types the GCS sent to ``sock`` within ``seconds``, heartbeating to it."""
    decoder, kinds = FrameDecoder(), []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        sock.sendto(heartbeat(1), gcs)
        if select.select([sock], [], [], 0.2)[0]:
            data, _ = sock.recvfrom(65536)
            kinds += [m.get_type() for m, _ in decoder.feed(data)]
    return kinds


def drain(sock: socket.socket) -> None:
    while select.select([sock], [], [], 0.0)[0]:
        sock.recvfrom(65536)


def test_the_operator_moves_a_claimed_sysid_and_nothing_else_does() -> None:
    port = free_udp_port()
    gcs_addr = ("127.0.0.1", port)
    proc = subprocess.Popen(
        [sys.executable, "-m", "gcs", str(PAIR), "--listen", f"udpin:127.0.0.1:{port}",
         "--quiet"],
        cwd=ROOT, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        text=True,
    )  # fmt: skip
    first, second = peer(), peer()
    a, b = first.getsockname()[1], second.getsockname()[1]
    started = []
    try:
        for line in proc.stderr:  # the GCS binds its port (2.4 s of imports on a slow day)
            started.append(line)
            if "listening on" in line:
                break
        assert "HEARTBEAT" in heard_from_gcs(first, 2.0, gcs_addr)
        # the claimant talks; the first goes quiet for 3 s: nothing comes its way
        assert heard_from_gcs(second, 3.0, gcs_addr) == []
        drain(first)
        proc.stdin.write("claims\nmove 7\nmove 1\n")
        proc.stdin.flush()
        assert "HEARTBEAT" in heard_from_gcs(second, 2.5, gcs_addr)
        assert heard_from_gcs(first, 1.5, gcs_addr) == []  # the old address is refused
        proc.stdin.write("stop\n")
        proc.stdin.flush()
        _, err = proc.communicate(timeout=20)
        err = "".join(started) + err
    finally:
        proc.kill()
        first.close()
        second.close()
    assert f"sysid 1 claimed from 127.0.0.1:{b} (pinned to 127.0.0.1:{a})" in err
    assert f"-> sysid 1 claimed from 127.0.0.1:{b} on" in err
    assert "-> move: nobody else claims sysid 7" in err
    assert f"operator moved sysid 1 from 127.0.0.1:{a} to 127.0.0.1:{b}" in err
    assert "operator: stop" in err


def test_the_operator_reboots_only_a_disarmed_mission_vehicle() -> None:
    """``reboot SYSID``: the manager sends MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN once, to a
    mission vehicle that is disarmed; an armed one, a stranger or a bad sysid is refused."""
    import asyncio

    from gcs.console import Console
    from gcs.manager import Manager
    from mission.loader import load_mission

    manager = Manager(load_mission(Path(__file__).resolve().parent.parent / "mission"
                                   / "pair_straight.yaml"))  # fmt: skip
    console = Console([], asyncio.Event(), manager.request_reboot)
    assert console.handle("reboot 2") == "reboot sent to follower (2)"
    (sent,) = manager.tick(0.0)[-1:]
    assert sent[0] == 2 and sent[1].command == mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN
    assert not [m for _, m in manager.tick(0.1) if m.get_type() == "COMMAND_LONG"]  # once
    manager.fleet.vehicles[1].base_mode = mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert console.handle("reboot 1") == "reboot: leader (1) is armed; disarm it first"
    assert console.handle("reboot 9") == "reboot: sysid 9 is not a mission vehicle"
    assert console.handle("reboot x") == "reboot: 'x' is not a sysid (1-255)"


def test_the_operator_controls_are_typed_as_the_web_view_clicks_them() -> None:
    """``hold``, ``land SYSID``, ``resume``, ``abort`` go to Manager.operate; a control
    that cannot be taken now is answered with why, never raised."""
    import asyncio

    from gcs.console import Console
    from gcs.manager import Manager, Phase
    from mission.loader import load_mission

    manager = Manager(load_mission(PAIR))
    console = Console([], asyncio.Event(), operate=lambda a, s: manager.operate(a, s, 0.0))
    assert console.handle("hold") == "hold: the formation is not flying (connect)"
    # before the formation a landed vehicle would be brought up again: refused
    assert console.handle("land 2") == "land: the formation is not flying (connect)"
    manager.phase = Phase.FORMATION
    assert console.handle("land 2") == "follower (2) lands and leaves the formation"
    (sent,) = [m for _, m in manager.commands.tick(0.0) if m.get_type() == "COMMAND_LONG"]
    assert sent.command == mavlink.MAV_CMD_DO_SET_MODE and sent.param2 == 9  # LAND
    assert console.handle("resume 2") == "resume is for the whole fleet, not one vehicle"
    assert console.handle("land x") == "land: 'x' is not a sysid (1-255)"
    assert console.handle("abort") == "every vehicle to its hold mode; the flight ends"
