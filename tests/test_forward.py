"""Forwarding to other ground software (gcs/forward.py, ``python -m gcs --forward``).

The rule first (what a peer may send a vehicle), then a live flight of the paper's
five vehicles over loopback UDP with two forwards: a pymavlink listener on a
``udpout`` forward and MAVProxy connected to a ``tcpin`` one. They see every vehicle;
a read-only forward passes a parameter read and drops a parameter set and a LAND
command (the formation flies on); ``--forward-commands`` lets the set through.
"""

from __future__ import annotations

import contextlib
import json
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import PYTHON, GcsProcess, start_sim
from pace import live, stretch
from pymavlink import mavutil

from gcs.forward import Forwarder
from mission.wire import FrameDecoder, FrameEncoder, mavlink

ROOT = Path(__file__).resolve().parent.parent
PAPER = ROOT / "mission" / "paper_table3.yaml"
PAIR = ROOT / "mission" / "pair_straight.yaml"
SPEEDUP = live(5.0)
QGC = 255  # a peer's sysid: QGroundControl's and MAVProxy's default, also our GCS's


# ---- the rule ----------------------------------------------------------------------------------
def rule(commands: bool) -> tuple[Forwarder, list[tuple[int, str]]]:
    """A Forwarder for vehicles 1..5 with one (unopened) forward; what it would send on
    to vehicles is collected as (sysid, message type)."""
    sent: list[tuple[int, str]] = []
    decoder = FrameDecoder()

    def to_vehicle(sysid: int, frame: bytes) -> bool:
        sent.extend((sysid, m.get_type()) for m, _ in decoder.feed(frame))
        return True

    return Forwarder(["udpout:127.0.0.1:9"], range(1, 6), to_vehicle, commands=commands), sent


def heard(fwd: Forwarder, msg) -> None:
    frame = FrameEncoder(QGC, 190).encode(msg)
    decoded = next(m for m, _ in FrameDecoder().feed(frame))
    fwd.on_peer_message(fwd.links[0], decoded, frame)


READ = mavlink.MAVLink_param_request_read_message(3, 1, b"LAND_SPEED", -1)
WRITES = [
    mavlink.MAVLink_param_set_message(3, 1, b"LAND_SPEED", 60.0, mavlink.MAV_PARAM_TYPE_INT16),
    mavlink.MAVLink_command_long_message(2, 1, mavlink.MAV_CMD_NAV_LAND, 0, 0, 0, 0, 0, 0, 0, 0),
    mavlink.MAVLink_set_mode_message(4, 1, 6),
    mavlink.MAVLink_request_data_stream_message(5, 1, 0, 10, 1),  # would change the streams
    mavlink.MAVLink_set_position_target_local_ned_message(
        0, 2, 1, 1, 0b110111000111, 0, 0, 0, 5.0, 0, 0, 0, 0, 0, 0, 0
    ),
]
HEARTBEAT = mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)


def test_read_only_passes_reads_to_the_vehicle_named_and_drops_everything_else():
    fwd, sent = rule(commands=False)
    heard(fwd, READ)
    heard(fwd, mavlink.MAVLink_param_request_list_message(0, 0))  # target 0: every vehicle
    heard(fwd, mavlink.MAVLink_command_long_message(
        1, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0, 242, 0, 0, 0, 0, 0, 0))  # fmt: skip
    for msg in WRITES:
        heard(fwd, msg)
    heard(fwd, HEARTBEAT)
    heard(fwd, mavlink.MAVLink_param_request_read_message(9, 1, b"X", -1))  # not a vehicle
    assert sent == [
        (3, "PARAM_REQUEST_READ"),
        *[(s, "PARAM_REQUEST_LIST") for s in range(1, 6)],
        (1, "COMMAND_LONG"),
    ]
    stats = fwd.summary()["udpout:127.0.0.1:9"]
    assert stats["relayed"] == 3 and stats["dropped"] == len(WRITES)
    assert stats["heartbeats"] == 1 and stats["not_for_vehicles"] == 1


def test_with_commands_everything_but_a_heartbeat_goes_through():
    fwd, sent = rule(commands=True)
    for msg in WRITES:
        heard(fwd, msg)
    heard(fwd, HEARTBEAT)  # never: a vehicle's GCS-loss failsafe must see this GCS go
    assert sent == [
        (3, "PARAM_SET"),
        (2, "COMMAND_LONG"),
        (4, "SET_MODE"),
        (5, "REQUEST_DATA_STREAM"),
        (2, "SET_POSITION_TARGET_LOCAL_NED"),
    ]
    assert fwd.summary()["udpout:127.0.0.1:9"]["dropped"] == 0


# ---- live --------------------------------------------------------------------------------------
class Listener:
    """A pymavlink udpin connection on a free port, read on a thread: every message by
    (sysid, type), the LOCAL_POSITION_NED tracks by sysid."""

    def __init__(self) -> None:
        self.conn = mavutil.mavlink_connection(
            "udpin:127.0.0.1:0", source_system=QGC, source_component=190
        )
        self.port = self.conn.port.getsockname()[1]
        self.seen: dict[tuple[int, str], int] = {}
        self.tracks: dict[int, list[tuple[float, float]]] = {}
        self.params: list[tuple[int, str, float]] = []
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self.stop.is_set():
            msg = self.conn.recv_match(blocking=True, timeout=0.2)
            if msg is None or msg.get_type() == "BAD_DATA":
                continue
            key = (msg.get_srcSystem(), msg.get_type())
            self.seen[key] = self.seen.get(key, 0) + 1
            if key[1] == "LOCAL_POSITION_NED":
                self.tracks.setdefault(key[0], []).append((msg.x, msg.y))
            elif key[1] == "PARAM_VALUE":
                self.params.append((key[0], msg.param_id, msg.param_value))

    def param(self, sysid: int, name: str, timeout: float = 5.0) -> float:
        """Ask ``sysid`` for a parameter (through the forward) and wait for its answer."""
        before = len(self.params)
        end = time.monotonic() + stretch(timeout)
        while time.monotonic() < end:
            self.conn.mav.param_request_read_send(sysid, 1, name.encode(), -1)
            time.sleep(0.3)
            for s, pid, value in self.params[before:]:
                if s == sysid and pid == name:
                    return value
        raise AssertionError(f"no PARAM_VALUE {name} from sysid {sysid}")

    def close(self) -> None:
        self.stop.set()
        self.thread.join(2)
        self.conn.close()


@pytest.mark.parametrize(
    ("listen", "forward"),
    [
        ([], "udpout:127.0.0.1:14550"),  # the mission's own link
        (["--listen", "udpin:0.0.0.0:14600"], "udpout:127.0.0.1:14600"),
        (["--listen", "tcpin:127.0.0.1:14600"], "tcpin:localhost:14600"),
    ],
)
def test_a_forward_to_the_gcs_own_link_is_refused(capsys, listen, forward):
    """The GCS would hear its own relay (or could not bind the port twice): exit 2, saying
    which link, before anything is opened."""
    from gcs.__main__ import main

    assert main([str(PAPER), *listen, "--forward", forward]) == 2
    err = capsys.readouterr().err
    assert f"--forward {forward}: that is the GCS's own link" in err, err


pexpect = pytest.importorskip("pexpect")
MAVPROXY = Path(PYTHON).parent / "mavproxy.py"


@pytest.mark.timeout(180)
def test_mavproxy_and_a_pymavlink_listener_watch_the_formation_read_only(tmp_path):
    if not MAVPROXY.exists():
        pytest.skip("mavproxy.py is not installed in this environment")
    listener = Listener()
    summary = tmp_path / "summary.json"
    gcs = GcsProcess(PAPER, "--speedup", f"{SPEEDUP:g}", "--duration", "30", "--quiet",
                     "--summary", str(summary), "--tlog", str(tmp_path / "gcs.tlog"),
                     "--forward", f"udpout:127.0.0.1:{listener.port}",
                     "--forward", "tcpin:127.0.0.1:0")  # fmt: skip
    tcp = int(gcs.wait_for(r"forwarding to tcpin:127\.0\.0\.1:(\d+)").group(1))
    sim = start_sim("--mission", str(PAPER), "--connect", f"udpout:127.0.0.1:{gcs.port}",
                    "--speedup", f"{SPEEDUP:g}", "--estimate-delay", "2")  # fmt: skip
    child = pexpect.spawn(
        PYTHON, [str(MAVPROXY), f"--master=tcp:127.0.0.1:{tcp}", "--no-state"],
        cwd=tmp_path, encoding="utf-8", timeout=stretch(30), echo=False, dimensions=(50, 200),
    )  # fmt: skip
    child.logfile_read = (tmp_path / "mavproxy.txt").open("w")
    try:
        for sysid in range(1, 6):
            child.expect(rf"Detected vehicle {sysid}:1")
        gcs.wait_for("phase formation")
        time.sleep(2.0)
        land_speed = listener.param(3, "LAND_SPEED")  # a read: through
        listener.conn.mav.param_set_send(3, 1, b"LAND_SPEED", land_speed + 10,
                                         mavlink.MAV_PARAM_TYPE_INT16)  # fmt: skip
        listener.conn.mav.command_long_send(2, 1, mavlink.MAV_CMD_NAV_LAND, 0, 0, 0, 0, 0,
                                            0, 0, 0)  # fmt: skip
        time.sleep(1.0)
        assert listener.param(3, "LAND_SPEED") == land_speed  # the set was dropped
        child.sendline("status LOCAL_POSITION_NED")
        child.expect(r"LOCAL_POSITION_NED {[^}]*\bx : (-?[\d.e+-]+)")
        _, err = gcs.proc.communicate(timeout=stretch(90))
        gcs.lines.append(err)
        child.sendintr()
        # retrying the GCS's closed port, MAVProxy can miss a Ctrl-C: it is ended below
        with contextlib.suppress(pexpect.TIMEOUT):
            child.expect(pexpect.EOF, timeout=stretch(10))
    finally:
        child.logfile_read.close()
        if child.isalive():
            child.terminate(force=True)
        gcs.proc.kill()
        sim.terminate()
        sim.communicate(timeout=stretch(10))
        listener.close()
    log = "".join(gcs.lines)
    assert gcs.proc.returncode == 0, log[-3000:]
    result = json.loads(summary.read_text())
    assert result["phase"] == "done" and result["lost"] == [], log[-3000:]
    # every vehicle's HEARTBEAT and positions reached the listener, the GCS's own frames not
    for sysid in range(1, 6):
        assert listener.seen.get((sysid, "HEARTBEAT"), 0) >= 5, listener.seen
        track = np.array(listener.tracks[sysid])
        assert len(track) > 100 and np.ptp(track[:, 0]) > 10.0  # flying the mission's legs
    assert not any(s == QGC for s, _ in listener.seen), "the GCS's own frames were forwarded"
    udp, tcp_stats = (result["forward"][k] for k in
                      (f"udpout:127.0.0.1:{listener.port}", f"tcpin:127.0.0.1:{tcp}"))  # fmt: skip
    assert udp["dropped"] >= 2 and udp["relayed"] >= 2 and udp["out"] > 1000, udp
    assert tcp_stats["out"] > 1000 and tcp_stats["heartbeats"] > 0, tcp_stats
    assert "PARAM_SET from sysid 255 to sysid 3 dropped (read-only" in log
    assert "COMMAND_LONG from sysid 255 to sysid 2 dropped" in log
    # MAVProxy's stream-rate requests were dropped too: the formation's telemetry untouched
    assert tcp_stats["dropped"] > 0, tcp_stats


@pytest.mark.timeout(120)
def test_forward_commands_lets_a_peer_set_a_parameter(tmp_path):
    listener = Listener()
    gcs = GcsProcess(PAIR, "--speedup", f"{SPEEDUP:g}", "--duration", "8", "--quiet",
                     "--forward", f"udpout:127.0.0.1:{listener.port}",
                     "--forward-commands")  # fmt: skip
    sim = start_sim("--mission", str(PAIR), "--connect", f"udpout:127.0.0.1:{gcs.port}",
                    "--speedup", f"{SPEEDUP:g}", "--estimate-delay", "2")  # fmt: skip
    try:
        gcs.wait_for("phase formation")
        before = listener.param(2, "LAND_SPEED")
        listener.conn.mav.param_set_send(2, 1, b"LAND_SPEED", before + 10,
                                         mavlink.MAV_PARAM_TYPE_INT16)  # fmt: skip
        time.sleep(0.5)
        assert listener.param(2, "LAND_SPEED") == before + 10
        gcs.proc.communicate(timeout=stretch(60))
    finally:
        gcs.proc.kill()
        sim.terminate()
        sim.communicate(timeout=stretch(10))
        listener.close()
