"""The demo's pipeline end to end: the run folder offline and over UDP; the README's commands."""

import csv
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from pace import live, stretch

from flights.report import PLOTS
from gcs.metrics import FlightMetrics
from gcs.replay import read_tlog
from mission import geo
from mission.loader import load_mission
from mission.model import DEFAULT_REFERENCE
from mission.wire import FrameDecoder

ROOT = Path(__file__).resolve().parent.parent
SHORT = ROOT / "tests" / "data" / "short_flight.yaml"
FILES = ("gcs.tlog", "telemetry.csv", "metrics.json", "report.md", *PLOTS)


def run(*args, timeout=180.0):
    proc = subprocess.run(
        [sys.executable, *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=stretch(timeout),
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return proc


@pytest.fixture(scope="module")
def offline_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("offline")
    proc = run("-m", "flights.run", str(SHORT), "--offline", "--out", str(out))
    return out, proc


@pytest.fixture(scope="module")
def udp_run(tmp_path_factory):
    runs = tmp_path_factory.mktemp("runs")
    proc = run(
        "-m",
        "flights.demo",
        "--mission",
        str(SHORT),
        "--speedup",
        f"{live(8):g}",
        "--runs",
        str(runs),
    )
    return (runs / "latest").resolve(), proc


def check_folder(folder: Path) -> None:
    for name in FILES:
        assert (folder / name).is_file() and (folder / name).stat().st_size > 0, name
    assert (folder / "single_vehicle" / "telemetry.csv").is_file()
    import matplotlib.image as mpimg

    for name in PLOTS:
        data = (folder / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n"
        image = mpimg.imread(folder / name)
        assert image.shape[0] > 300 and image.shape[1] > 300
        assert np.std(image[..., :3]) > 0.05  # not a blank canvas
    report = (folder / "report.md").read_text()
    assert "Paper vs. this run" in report and "about 7 s" in report
    for name in PLOTS:
        assert f"]({name})" in report


def rows(folder: Path) -> list[dict]:
    with open(folder / "telemetry.csv", newline="") as f:
        return list(csv.DictReader(f))


def tlog_messages(folder: Path):
    decoder = FrameDecoder()
    for rec in read_tlog(folder / "gcs.tlog"):
        for msg, _ in decoder.feed(rec.frame):
            yield rec.usec, msg


def check_agreement(folder: Path) -> None:
    """telemetry.csv and metrics.json against what gcs.tlog says was received and sent."""
    mission = load_mission(SHORT)
    table = rows(folder)
    metrics = json.loads((folder / "metrics.json").read_text())
    sent: dict[int, list[np.ndarray]] = {}
    local: dict[int, list[np.ndarray]] = {}
    origins = {}
    for _, msg in tlog_messages(folder):
        kind = msg.get_type()
        if kind == "SET_POSITION_TARGET_LOCAL_NED" and msg.get_srcSystem() == 255:
            sent.setdefault(msg.target_system, []).append(np.array([msg.vx, msg.vy, msg.vz]))
        elif kind == "LOCAL_POSITION_NED":
            local.setdefault(msg.get_srcSystem(), []).append(np.array([msg.x, msg.y, msg.z]))
        elif kind == "GPS_GLOBAL_ORIGIN":
            origins[msg.get_srcSystem()] = geo.Geodetic.from_mavlink(
                msg.latitude, msg.longitude, msg.altitude
            )
    followers = [r for r in table if r["role"] == "follower" and r["error"] != ""]
    assert len(followers) > 200
    # 1. every control cycle sends each follower one setpoint and writes one row: the
    #    CSV's commands are a contiguous run of the setpoints the tlog shows were sent.
    #    Between slow leader samples the GCS re-sends the last setpoint unchanged (its
    #    keep-alive, gcs/manager.py), which writes no row: repeats are one setpoint
    for f in mission.followers:
        cmds = [
            np.array([float(r["cmd_north"]), float(r["cmd_east"]), float(r["cmd_down"])])
            for r in followers
            if int(r["sysid"]) == f.sysid
        ]
        seq = _distinct(sent[f.sysid])
        start = next(k for k, v in enumerate(seq) if np.allclose(v, cmds[0], atol=1e-4))
        got = np.array(seq[start : start + len(cmds)])
        assert np.allclose(got, np.array(cmds), atol=1e-4)  # CSV keeps 4 decimals
    # 2. positions are the tlog's LOCAL_POSITION_NED moved into the common frame
    reference = mission.reference or origins[1]  # no reference: the leader's origin
    for r in followers[::25]:
        sysid = int(r["sysid"])
        offset = geo.ned_of(reference, origins[sysid])
        csv_pos = np.array([float(r["north"]), float(r["east"]), float(r["down"])])
        nearest = min(np.linalg.norm(p + offset - csv_pos) for p in local[sysid])
        assert nearest < 0.15  # the CSV brings samples to the cycle time: at most one apart
    # 3. the figures in metrics.json come from the CSV's errors
    fm = FlightMetrics([v.name for v in mission.followers], [v.name for v in mission.vehicles])
    by_t: dict[str, dict] = {}
    for r in table:
        by_t.setdefault(r["gcs_time"], {})[r["name"]] = r
    for _, group in sorted(by_t.items(), key=lambda kv: float(kv[0])):
        any_row = next(iter(group.values()))
        errors = [float(group[f.name]["error"] or "nan") for f in mission.followers]
        pos = [
            [float(group[v.name][k] or "nan") for k in ("north", "east", "down")]
            for v in mission.vehicles
        ]
        vel = [
            np.hypot(
                float(group[v.name]["v_north"] or "nan"), float(group[v.name]["v_east"] or "nan")
            )
            for v in mission.vehicles
        ]
        fm.add(float(any_row["t"]), int(any_row["segment"]), any_row["label"], errors, pos, vel)
    again = fm.summary()
    assert again["time_to_form"] == pytest.approx(metrics["time_to_form"], abs=1e-3)
    for a, b in zip(again["phases"], metrics["phases"], strict=True):
        assert a["label"] == b["label"]
        assert a["rms_all"] == pytest.approx(b["rms_all"], rel=1e-3, abs=1e-4)


def _distinct(vectors: list[np.ndarray]) -> list[np.ndarray]:
    """``vectors`` with each run of exact repeats (a keep-alive re-sends the very same
    message) kept once. Not to the CSV's 4 decimals: two cycles' commands 1e-4 apart
    would collapse in one count and not in the other (a clean-clone failure)."""
    out: list[np.ndarray] = []
    for v in vectors:
        if not out or not np.array_equal(v, out[-1]):
            out.append(v)
    return out


def test_offline_run_folder_has_every_file(offline_run):
    folder, proc = offline_run
    check_folder(folder)
    assert "report:" in proc.stdout and "x real time" in proc.stdout


def test_offline_csv_and_metrics_agree_with_the_tlog(offline_run):
    check_agreement(offline_run[0])


def test_udp_demo_run_folder_has_every_file(udp_run):
    folder, proc = udp_run
    check_folder(folder)
    assert "about 7 s" in proc.stdout and "report:" in proc.stdout
    assert (folder / "gcs.log").is_file() and (folder / "vehicles.log").is_file()


def test_udp_csv_and_metrics_agree_with_the_tlog(udp_run):
    check_agreement(udp_run[0])


def test_single_vehicle_figures_in_the_metrics(offline_run):
    metrics = json.loads((offline_run[0] / "metrics.json").read_text())
    sv = metrics["single_vehicle"]
    assert sv["tracking_error_max"] < 0.3  # paper Fig. 7: "approximately coincident"
    assert sv["altitude_deviation_in_turns_max"] < 0.1  # "so small that can be ignored"


def test_readme_commands_are_the_ones_ci_runs():
    readme = (ROOT / "README.md").read_text()
    quick = readme.split("## Quick start", 1)[1].split("```", 2)[1]
    commands = [line.split("#")[0].strip() for line in quick.strip().splitlines()]
    assert commands == ["scripts/demo", "scripts/test"]
    ci = (ROOT / ".ci" / "run").read_text()
    assert re.search(r"^exec scripts/test$", ci, re.M)
    assert "scripts/demo" not in ci  # CI runs the tests, the demo is the user's
    for script in ("scripts/demo", "scripts/test", ".ci/run"):
        assert (ROOT / script).stat().st_mode & 0o111


def test_default_reference_is_where_sitl_puts_its_vehicles():
    assert DEFAULT_REFERENCE.lat == pytest.approx(-35.3632, abs=1e-3)


def test_without_matplotlib_the_run_folder_is_written_and_says_why_there_are_no_plots(tmp_path):
    """Issue 11: it used to end in a bare ModuleNotFoundError traceback. A matplotlib that
    cannot be imported is put first on the path (as if it were not installed)."""
    fake = tmp_path / "no_matplotlib" / "matplotlib"
    fake.mkdir(parents=True)
    (fake / "__init__.py").write_text(
        "raise ModuleNotFoundError(\"No module named 'matplotlib'\")\n"
    )
    out = tmp_path / "run"
    proc = subprocess.run(
        [sys.executable, "-m", "flights.run", str(SHORT), "--offline", "--out", str(out)],
        cwd=ROOT, capture_output=True, text=True, timeout=stretch(180),
        env={**os.environ, "PYTHONPATH": str(fake.parent)},
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr
    assert "no plots: matplotlib is not installed" in proc.stderr
    for name in ("gcs.tlog", "telemetry.csv", "metrics.json", "report.md"):
        assert (out / name).stat().st_size > 0, name
    assert not any((out / name).exists() for name in PLOTS)
    report = (out / "report.md").read_text()
    assert "formation-gcs[report]" in report and "![" not in report
