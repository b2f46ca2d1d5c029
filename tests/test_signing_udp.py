"""A signed flight over loopback UDP: ``vehicle_sim --signing-key`` and ``gcs --signing-key``
with a relay between them (tests/impairment.py, here impairing nothing) that records the
leader's frames, and a forger.

The forger claims the leader before the vehicles exist (unsigned, and signed with a
wrong key), replays genuine leader frames through the leader's own path in flight,
and sends the leader an unsigned force-disarm. Each is refused and counted; the
formation flies as if none of it happened.
"""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import time
from pathlib import Path

from conftest import GcsProcess, start_sim
from impairment import Relay, bound
from pace import live, stretch

from mission.wire import FrameEncoder, Signing, mavlink

ROOT = Path(__file__).resolve().parent.parent
PAIR = ROOT / "mission" / "pair_straight.yaml"
PASSPHRASE = "formation-gcs test key"
SPEEDUP = live(5)


def test_a_signed_flight_refuses_forgeries_replays_and_unsigned_commands(tmp_path: Path) -> None:
    key_file = tmp_path / "fleet.key"
    key_file.write_text(PASSPHRASE + "\n")
    summary = tmp_path / "summary.json"
    gcs_run = GcsProcess(PAIR, "--speedup", f"{SPEEDUP:g}", "--signing-key", str(key_file),
                         "--summary", str(summary), "--quiet")  # fmt: skip
    gcs, gcs_addr = gcs_run.proc, ("127.0.0.1", gcs_run.port)
    relay = Relay(gcs_addr)
    relay.start()
    forger = bound()
    sim = None
    try:
        unsigned, wrong_key = FrameEncoder(1, 1), FrameEncoder(1, 1, Signing(bytes(32)))
        far = mavlink.MAVLink_local_position_ned_message(1000, 50.0, 50.0, -3.0, 0, 0, 0)
        hb = mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 217, 4, 4, 3
        )
        for _ in range(10):  # the forger claims the leader first
            for enc in (unsigned, wrong_key):
                forger.sendto(enc.encode(hb) + enc.encode(far), gcs_addr)
            time.sleep(0.02)
        sim = start_sim(
            "--mission", str(PAIR), "--connect", f"udpout:127.0.0.1:{relay.port}",
            "--speedup", f"{SPEEDUP:g}", "--estimate-delay", "2", "--signing-key", str(key_file),
        )  # fmt: skip
        deadline = time.monotonic() + stretch(60)
        while len(relay.leader_frames) < 200 and time.monotonic() < deadline:
            time.sleep(0.1)
        gcs_run.wait_for("phase formation")
        assert relay.leader_up is not None and relay.leader_addr is not None
        # genuine leader frames again, along the leader's own path: replays
        for frame in relay.leader_frames[100:120]:
            relay.leader_up.sendto(frame, gcs_addr)
        # an unsigned force-disarm to the leader, along the GCS's path to it
        disarm = mavlink.MAVLink_command_long_message(
            1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196, 0, 0, 0, 0, 0
        )
        for _ in range(5):
            relay.down.sendto(FrameEncoder(255, 190).encode(disarm), relay.leader_addr)
        _, err = gcs.communicate(timeout=stretch(90))
    finally:
        relay.stop.set()
        gcs.kill()
        if sim is not None:
            sim.terminate()
            sim.communicate(timeout=stretch(10))
        forger.close()
    err = "".join(gcs_run.lines) + err
    assert gcs.returncode == 0, err[-3000:]
    result = json.loads(summary.read_text())
    assert result["phase"] == "done" and result["lost"] == []
    assert result["formation"]["time_to_form"] is not None
    signing = result["signing"]
    assert signing["unsigned"] >= 20  # the forger's first claims
    assert signing["bad_signature"] >= 20  # and those signed with the wrong key
    assert signing["replayed"] >= 20  # every replayed frame
    assert signing["packets"] > 1000  # the vehicles' own, all signed
    assert result["strangers"] == {} or 1 not in result["strangers"]
    assert "moved" not in err  # nobody took the leader's pin


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def install(key: Path, port: int, *extra: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "gcs.signing", str(key), f"udpin:127.0.0.1:{port}",
         "--sysids", "3", "--timeout", "8", *extra],
        cwd=ROOT, capture_output=True, text=True, timeout=30,
    )  # fmt: skip


def test_a_key_is_installed_with_setup_signing_and_changed_only_with_the_old_one(
    tmp_path: Path,
) -> None:
    first, second = tmp_path / "first.key", tmp_path / "second.key"
    first.write_text("first passphrase\n")
    second.write_text("second passphrase\n")
    port = free_port()
    sim = start_sim(
        "--sysid", "3", "--connect", f"udpout:127.0.0.1:{port}", "--estimate-delay", "1"
    )  # fmt: skip
    try:
        done = install(first, port)
        assert done.returncode == 0, done.stderr
        assert "1 vehicle(s) sign with the key" in done.stdout
        # now only a signed SETUP_SIGNING is heard: an unsigned one changes nothing
        refused = install(second, port)
        assert refused.returncode == 1 and "not signing with the key: [3]" in refused.stderr
        changed = install(second, port, "--old-key", str(first))
        assert changed.returncode == 0, changed.stderr
    finally:
        sim.terminate()
        sim.communicate(timeout=10)
