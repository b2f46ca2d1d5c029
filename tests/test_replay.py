"""Recording and replay (gcs/recorder.py, gcs/replay.py): tlogs, offline replay, UDP replay."""

import asyncio
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from conftest import SHARED_TLOGS, needs_tlogs, setpoints
from pace import live
from pymavlink import mavutil

from gcs.recorder import Recorder
from gcs.replay import TlogReport, read_tlog, replay_offline, replay_udp, vehicle_sysids
from mission.loader import load_mission
from mission.wire import FrameDecoder, FrameEncoder, mavlink

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT / "tests" / "data"
SHORT = DATA / "short_flight.tlog"
GOLDEN = DATA / "short_flight.replay.tlog"
SHORT_YAML = DATA / "short_flight.yaml"
SHORT_MISSION = load_mission(SHORT_YAML)
PAPER = load_mission(ROOT / "mission" / "paper_table3.yaml")
TLOGS = SHARED_TLOGS or Path("/nonexistent")
PUBLIC = sorted(TLOGS.glob("*.tlog")) or [pytest.param(None, marks=needs_tlogs)]


# ---- offline replay ---------------------------------------------------------------------
def test_offline_replay_is_deterministic_and_matches_the_golden_output(tmp_path):
    a, b = tmp_path / "a.tlog", tmp_path / "b.tlog"
    summary, report = replay_offline(SHORT, SHORT_MISSION, a)
    replay_offline(SHORT, SHORT_MISSION, b)
    assert report.complete and summary["phase"] == "done"
    assert a.read_bytes() == b.read_bytes()
    assert a.read_bytes() == GOLDEN.read_bytes(), (
        "offline replay output changed: if the GCS's commands are meant to change, "
        "regenerate with tests/data/make_short_flight.py"
    )


def test_replayed_setpoints_match_the_recorded_flight():
    # Tolerance: follower setpoints come from control cycles run on the same
    # leader samples at the same log times, so they are the same up to the last
    # bit of a float32 (the log's clock starts at its first record, the flight's
    # a frame earlier: sums of times round differently). The zero-velocity
    # setpoints of the end (until the hold mode is confirmed) and the leader's
    # come from supervisor ticks, which replay can only place on the log's
    # record times: one more or less at the end, the leader's within 0.02 m/s.
    recorded = setpoints(SHORT)
    replayed = setpoints(GOLDEN)
    assert set(recorded) == set(replayed) == {1, 2, 3}
    for sysid in (2, 3):
        a, b = recorded[sysid], replayed[sysid]
        assert abs(len(a) - len(b)) <= 1 and len(a) > 100
        flying = int(np.flatnonzero(np.any(a[:, 1:] != 0.0, axis=1))[-1]) + 1
        assert np.allclose(a[:flying, 1:], b[:flying, 1:], rtol=0, atol=1e-5)
        assert np.all(b[flying:, 1:] == 0.0)
    a, b = recorded[1], replayed[1]
    assert abs(len(a) - len(b)) <= 2
    # the profile's end: a tick either side of it commands motion or the stop
    end = a[int(np.flatnonzero(np.all(a[:, 1:] == 0.0, axis=1) & (a[:, 0] > a[10, 0]))[0]), 0]
    for usec, *vel in a:  # each recorded leader setpoint has a replayed one within 60 ms
        if abs(usec - end) <= 60_000:
            continue
        k = int(np.argmin(np.abs(b[:, 0] - usec)))
        assert abs(b[k, 0] - usec) <= 60_000
        assert np.abs(b[k, 1:] - vel).max() <= 0.02


def test_replay_cli_writes_the_commands_and_reports(tmp_path):
    out = tmp_path / "out.tlog"
    proc = subprocess.run(
        [sys.executable, "-m", "gcs.replay", str(SHORT), "--mission", str(SHORT_YAML),
         "--out", str(out)],
        cwd=ROOT, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert "read to the end" in proc.stdout and "time to form" in proc.stdout
    assert out.read_bytes() == GOLDEN.read_bytes()


@needs_tlogs
def test_a_log_without_some_mission_vehicles_runs_to_the_end_and_names_them():
    log = TLOGS / "arducopter-sitl-baseline_wlichon.tlog"
    summary, report = replay_offline(log, PAPER)
    assert report.complete
    assert summary["phase"] == "connect"  # waited for the others to the end
    assert summary["never_heard"] == [f"follower{i} (sysid {i + 1})" for i in range(1, 5)]
    assert summary["vehicles"]["leader"]["flavour"] == "ardupilot"


@pytest.mark.parametrize("log", PUBLIC, ids=lambda p: p.name.split("_")[0] if p else "none")
def test_public_logs_replay_offline_with_every_odd_packet_counted(log):
    summary, report = replay_offline(log, PAPER)
    counts = summary["links"]["tlog"]
    assert counts["packets"] > 1000
    assert report.records > 1000
    name = log.name
    if "dronekit" in name:
        assert counts["bad_crc"] > 1000  # msgid 142 changed definition since
        assert summary["mavlink1"] == counts["packets"]  # a MAVLink 1 log
        assert summary["strangers"].get(51, 0) > 1000  # the radio, sysid 51
    if "badcrc" in name:
        assert counts["bad_crc"] > 1500  # untrimmed DISTANCE_SENSOR payloads
        assert summary["other_components"]  # components 194, 100 of sysid 1
    if "spoofed" in name:
        assert 0 < summary["mavlink1"] < counts["packets"]  # v1 and v2 mixed
        leader = summary["vehicles"]["leader"]
        assert leader["suspect_heartbeats"] == summary["mavlink1"] > 3000  # all spoofs caught
        assert leader["flavour"] == "ardupilot"
    assert summary["gcs_frames_skipped"] > 0


def test_truncated_tlog_is_read_as_far_as_possible(tmp_path):
    data = SHORT.read_bytes()
    cut = tmp_path / "cut.tlog"
    cut.write_bytes(data[: len(data) // 2 + 7])
    report = TlogReport(str(cut))
    records = list(read_tlog(cut, report))
    assert 0 < len(records) < sum(1 for _ in read_tlog(SHORT))
    assert report.stopped_at is not None and not report.complete
    assert f"stopped at byte {report.stopped_at}" in report.message()
    assert "cut off" in report.message()
    summary, _ = replay_offline(cut, SHORT_MISSION)
    assert "stopped at byte" in summary["tlog"]["message"]


def test_corrupted_tlog_skips_the_damage_and_says_where(tmp_path):
    data = bytearray(SHORT.read_bytes())
    at = 40_000
    data[at : at + 300] = os.urandom(300)
    bad = tmp_path / "bad.tlog"
    bad.write_bytes(bytes(data))
    report = TlogReport(str(bad))
    records = list(read_tlog(bad, report))
    total = sum(1 for _ in read_tlog(SHORT))
    assert 0.97 * total < len(records) < total  # lost only around the damage
    assert report.skipped_bytes > 0 and at - 300 <= report.first_skip_at <= at + 300
    assert "unreadable bytes skipped" in report.message()
    proc = subprocess.run(
        [sys.executable, "-m", "gcs.replay", str(bad), "--mission", str(SHORT_YAML)],
        cwd=ROOT, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert proc.returncode == 1 and "unreadable bytes skipped" in proc.stdout


def test_empty_and_missing_tlogs(tmp_path):
    empty = tmp_path / "empty.tlog"
    empty.write_bytes(b"")
    summary, report = replay_offline(empty, SHORT_MISSION)
    assert report.records == 0 and summary["never_heard"]
    proc = subprocess.run(
        [sys.executable, "-m", "gcs.replay", str(tmp_path / "nope.tlog"), "--mission", "x"],
        cwd=ROOT, capture_output=True, text=True, timeout=30,
    )  # fmt: skip
    assert proc.returncode == 2 and "no such file" in proc.stderr


# ---- recording ----------------------------------------------------------------------------
def test_recorded_tlog_reads_with_mavutil_and_mavlogdump():
    ours = sum(1 for _ in read_tlog(SHORT))
    conn = mavutil.mavlink_connection(str(SHORT))
    theirs = 0
    while conn.recv_msg() is not None:
        theirs += 1
    assert theirs == ours
    dump = Path(sys.executable).with_name("mavlogdump.py")
    proc = subprocess.run(
        [sys.executable, str(dump), "--types", "SET_POSITION_TARGET_LOCAL_NED", str(SHORT)],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert proc.returncode == 0
    lines = [x for x in proc.stdout.splitlines() if "SET_POSITION_TARGET_LOCAL_NED" in x]
    assert len(lines) == sum(len(v) for v in setpoints(SHORT).values())


def frames(n):
    enc = FrameEncoder(1, 1)
    return [enc.encode(mavlink.MAVLink_heartbeat_message(2, 3, 81, 0, 3, 3)) for _ in range(n)]


def test_recorder_flushes_whole_records_each_second(tmp_path):
    path = tmp_path / "r.tlog"
    rec = Recorder(path, epoch=1.7e9)
    for k, frame in enumerate(frames(50)):
        rec.write(frame, now=k * 0.05)  # 2.5 s of GCS time
    # everything up to the last flush (at 2.0 s) is on disk, in whole records
    on_disk = list(read_tlog(path))
    assert len(on_disk) >= 40
    assert path.stat().st_size % (8 + len(frames(1)[0])) == 0
    rec.close()
    assert len(list(read_tlog(path))) == 50
    assert next(read_tlog(path)).usec == 1_700_000_000_000_000


def test_recorder_rotates_by_size(tmp_path):
    path = tmp_path / "r.tlog"
    rec = Recorder(path, epoch=0.0, max_bytes=2000)
    for k, frame in enumerate(frames(400)):
        rec.write(frame, now=k * 0.01)
    rec.close()
    assert len(rec.files) > 3
    assert all(p.stat().st_size <= 2000 + 64 * 1024 for p in rec.files)
    assert sum(len(list(read_tlog(p))) for p in rec.files) == 400


def test_sigkill_leaves_a_readable_tlog(tmp_path):
    path = tmp_path / "k.tlog"
    code = (
        "import time\n"
        "from gcs.recorder import Recorder\n"
        "from mission.wire import FrameEncoder, mavlink\n"
        f"rec = Recorder({str(path)!r}, epoch=0.0)\n"
        "enc = FrameEncoder(1, 1)\n"
        "t0 = time.monotonic()\n"
        "while True:\n"
        "    hb = mavlink.MAVLink_heartbeat_message(2, 3, 81, 0, 3, 3)\n"
        "    rec.write(enc.encode(hb), time.monotonic() - t0)\n"
        "    time.sleep(0.001)\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", code], cwd=ROOT)
    time.sleep(2.5)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    report = TlogReport(str(path))
    records = list(read_tlog(path, report))
    assert report.complete and len(records) > 500


# ---- UDP replay --------------------------------------------------------------------------
def test_udp_replay_keeps_the_recorded_pace_and_one_socket_per_sysid():
    listener = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    listener.bind(("127.0.0.1", 0))
    listener.settimeout(0.2)
    port = listener.getsockname()[1]
    arrivals = []

    def listen(stop):
        while not stop:
            try:
                data, addr = listener.recvfrom(4096)
            except TimeoutError:
                continue
            arrivals.append((time.monotonic(), data, addr))

    import threading

    stop_flag = []
    thread = threading.Thread(target=listen, args=(stop_flag,), daemon=True)
    thread.start()
    started = time.monotonic()
    stats, _ = asyncio.run(replay_udp(SHORT, f"udpout:127.0.0.1:{port}", start=5.0, end=8.0))
    stop_flag.append(True)
    thread.join()
    listener.close()
    result = stats.as_dict()
    assert abs(result["pacing_error_mean_ms"]) < 3.0
    assert sum(stats.sent.values()) == len(arrivals) > 200
    # the 3 s window takes 3 s at 1x
    assert arrivals[-1][0] - arrivals[0][0] == pytest.approx(3.0, abs=0.2)
    assert time.monotonic() - started < 6.0
    # each vehicle from its own socket
    by_sysid = {}
    for _, data, addr in arrivals:
        for msg, _ in FrameDecoder().feed(data):
            by_sysid.setdefault(msg.get_srcSystem(), set()).add(addr)
    assert set(by_sysid) == {1, 2, 3}
    assert all(len(a) == 1 for a in by_sysid.values())
    assert len({next(iter(a)) for a in by_sysid.values()}) == 3


def test_vehicle_sysids_leave_out_ground_stations():
    assert vehicle_sysids(SHORT) == [1, 2, 3]


@needs_tlogs
def test_vehicle_sysids_of_a_real_log():
    assert vehicle_sysids(TLOGS / "arducopter-real-flight_dronekit.tlog") == [1, 51]


def test_udp_replay_refuses_a_listening_target():
    with pytest.raises(ValueError, match="udpout"):
        asyncio.run(replay_udp(SHORT, "udpin:127.0.0.1:14550"))


@pytest.mark.parametrize("log", PUBLIC, ids=lambda p: p.name.split("_")[0] if p else "none")
def test_public_logs_replayed_over_udp_to_a_live_gcs_are_counted(log):
    """Each public log's vehicle side (its first 120 s), played at 30x to a live GCS on the
    paper's mission:
    nothing raises, and its odd packets show in the GCS's summary."""

    from flights.fleets import free_udp_port
    from gcs.station import run_live

    port = free_udp_port()
    speed = live(30.0)
    # the replay reads the whole log before it sends (seconds for the largest on a slow
    # machine): the GCS waits for it longer than the mission's 120 flight s (4 s here)
    mission = replace(PAPER, gcs=replace(PAPER.gcs, connect_timeout=1800.0))

    async def both():
        stop = asyncio.Event()
        gcs = asyncio.create_task(
            run_live(
                mission, links=[f"udpin:127.0.0.1:{port}"], speedup=speed, stop=stop, status=None
            )
        )
        await asyncio.sleep(0.3)
        stats, _ = await replay_udp(log, f"udpout:127.0.0.1:{port}", speed=speed, end=120.0)
        stop.set()
        return await gcs, stats

    summary, stats = asyncio.run(both())
    assert sum(stats.sent.values()) > 1000
    link = summary["links"][f"udpin:127.0.0.1:{port}"]
    leader = summary["vehicles"]["leader"]
    assert link["packets"] > 1000, link
    assert leader["flavour"] in ("ardupilot", "other")
    name = log.name
    if "dronekit" in name:
        assert link["mavlink1"] == link["packets"]  # a MAVLink 1 vehicle
        assert summary["strangers"].get("51", summary["strangers"].get(51, 0)) > 100  # its radio
    if "badcrc" in name:
        assert link["bad_crc"] > 100  # the companion computer's untrimmed payloads
        assert summary["other_components"]
    if "spoofed" in name:
        assert leader["suspect_heartbeats"] > 1000 and 0 < link["mavlink1"] < link["packets"]
    # the mission's followers never come: the GCS waits and, past its connect timeout,
    # says whom it missed; stopped before that, it shuts down cleanly: done, or still in
    # its end phase when its wall-clock grace ran out (the replayed leader, its log over,
    # never confirms a hold; END_TIMEOUT's 30 flight s outlast that grace below 10x)
    if summary["phase"] == "failed":
        assert "follower1 (sysid 2)" in summary["end_reason"]
    else:
        assert summary["phase"] in ("done", "end") and summary["end_reason"] == "shutdown"


def test_a_vehicle_first_heard_minutes_into_a_log_is_replayed_from_there(tmp_path):
    """Issue 11: a log whose vehicles first appear 200 s in (another system's heartbeats
    before them) failed offline replay with "never heard from leader ... within 120 s".
    The GCS's clock now starts at the first frame from a mission vehicle: the flight
    replays as it does without the lead-in."""
    mission = load_mission(SHORT_YAML)
    late = tmp_path / "late.tlog"
    enc = FrameEncoder(77, 1)  # a stranger, not in the mission
    hb = mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, 3, 0, 0, 4, 3)
    epoch = next(read_tlog(SHORT)).usec / 1e6 - 200.0
    rec = Recorder(late, epoch)
    for k in range(200):
        rec.write(enc.encode(hb), float(k))
    for r in read_tlog(SHORT):
        rec.write(r.frame, r.usec / 1e6 - epoch)
    rec.close()
    plain, _ = replay_offline(SHORT, mission)
    delayed, _ = replay_offline(late, mission)
    assert delayed["never_heard"] == [] and delayed["phase"] == plain["phase"]
    assert delayed["formation"]["time_to_form"] == pytest.approx(
        plain["formation"]["time_to_form"], abs=0.05
    )
