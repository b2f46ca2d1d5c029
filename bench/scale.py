"""Fleets of 5 to 254 vehicles, live at 1x: our simulator and the GCS as two processes over
loopback UDP, as a user runs them.

For each fleet size N a block mission is written (the leader, then N - 1 followers in rows
of 16 behind it, 2 m apart, the leader at 2 m/s through a gentle 60 degree turn; with
``--minutes M`` the straight-and-turn loop repeats for M minutes). ``python -m gcs`` listens
on a free port, ``python -m vehicle_sim --mission`` sends to it, both at 1x, and this script
samples both processes' CPU time and RSS from /proc every second. Printed per N:

* bring-up: GCS seconds from its start to the formation phase (connect, streams, arm,
  takeoff, climb), and the time to form from there (the GCS's summary);
* whether the whole mission was flown (the GCS's end phase) and who was lost;
* the GCS control cycle's p50, p99 and max, measured inside the live run (from the
  leader's position received to every follower's setpoint encoded: summary ``cycle``);
* each process's CPU in fractions of a core over the run, and its RSS at the start of the
  formation and at the end;
* how far the simulator ran behind real time (its own histogram of frame lateness, at
  most 0.1 s), and the wall time it let go beyond that (it then runs slow, as SITL does);
* how many times a follower went stale in the GCS's eyes, and how many datagrams the
  operating system dropped unread at the GCS's socket (its receive buffer full).

The baseline is the first N (5 by default) in the same run: the GCS's CPU per vehicle
against it shows what grows faster than the fleet. Run::

    .venv/bin/python bench/scale.py [--counts 5,25,50,100,254] [--minutes M] [--rate HZ]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parent.parent
WIDTH = 16  # followers per row
SPACING = 2.0  # m
TICK = os.sysconf("SC_CLK_TCK")


def block_mission(n: int, minutes: float | None = None, rate: float | None = None) -> dict:
    """The leader and ``n - 1`` followers in rows of WIDTH behind it, as a mission dict;
    ``rate``: the GCS's setpoint and telemetry rates, Hz (None: the mission defaults)."""
    vehicles = [{"name": "leader", "sysid": 1, "role": "leader", "start": [0.0, 0.0, -5.0]}]
    for i in range(n - 1):
        row, col = divmod(i, WIDTH)
        slot = [-SPACING * (row + 1), SPACING * (col - (min(n - 1, WIDTH) - 1) / 2), 0.0]
        vehicles.append(
            {"name": f"f{i + 2}", "sysid": i + 2, "role": "follower", "slot": slot,
             "start": [slot[0], slot[1], -5.0]}
        )  # fmt: skip
    loop = [
        {"type": "constant", "duration": 20.0, "label": "straight"},
        {"type": "turn", "duration": 30.0, "rate": 2.0, "ramp": 2.0, "label": "turn"},
    ]
    loops = 1 if minutes is None else max(1, round(minutes * 60.0 / 50.0))
    segments = [
        {"type": "accelerate", "duration": 4.0, "forward": 0.5, "label": "accelerate"},
        *loop * loops,
        {"type": "constant", "duration": 10.0, "label": "straight"},
        {"type": "accelerate", "duration": 4.0, "forward": -0.5, "label": "decelerate"},
        {"type": "hold", "duration": 5.0, "label": "hold"},
    ]
    return {
        "name": f"block_{n}",
        "description": f"{n} vehicles in rows of {WIDTH}, {SPACING:g} m apart (bench/scale.py)",
        "end_action": "hold",
        "vehicles": vehicles,
        "formation": {"min_spacing": 1.0, "reassign": False},
        "leader": {"mode": "scripted", "heading": 0.0, "segments": segments},
        **({"gcs": {"rate": rate, "telemetry_rate": rate}} if rate is not None else {}),
    }


@dataclass
class Sampled:
    """One process's CPU time (s) and RSS (bytes), sampled."""

    pid: int
    times: list[float] = field(default_factory=list)
    cpu: list[float] = field(default_factory=list)
    rss: list[int] = field(default_factory=list)

    def sample(self, now: float) -> None:
        try:
            stat = Path(f"/proc/{self.pid}/stat").read_text().rsplit(")", 1)[1].split()
            status = Path(f"/proc/{self.pid}/status").read_text()
        except OSError:
            return
        rss = re.search(r"VmRSS:\s+(\d+)", status)
        if rss is None:  # exiting: no memory left to count
            return
        self.times.append(now)
        self.cpu.append((int(stat[11]) + int(stat[12])) / TICK)
        self.rss.append(int(rss.group(1)) * 1024)

    def cores(self) -> float:
        """Mean CPU over the samples, in fractions of one core."""
        if len(self.times) < 2:
            return float("nan")
        return (self.cpu[-1] - self.cpu[0]) / (self.times[-1] - self.times[0])

    def rss_at(self, t: float) -> int:
        """RSS at the first sample at or after ``t``."""
        return next((r for s, r in zip(self.times, self.rss, strict=True) if s >= t), self.rss[-1])


def fly(
    n: int,
    minutes: float | None,
    workdir: Path,
    speedup: float = 1.0,
    tlog: bool = False,
    rate: float | None = None,
) -> dict:
    """One live flight of a block of ``n``; returns its figures. With ``tlog`` the GCS
    records ``gcs_N.tlog`` in ``workdir`` (it then also writes every packet)."""
    mission = workdir / f"block_{n}.yaml"
    mission.write_text(yaml.safe_dump(block_mission(n, minutes, rate), sort_keys=False))
    summary_path = workdir / f"summary_{n}.json"
    gcs_log = open(workdir / f"gcs_{n}.log", "w")  # noqa: SIM115 (the child's)
    gcs = subprocess.Popen(
        [sys.executable, "-m", "gcs", str(mission), "--listen", "udpin:127.0.0.1:0",
         "--summary", str(summary_path), "--quiet", "--speedup", f"{speedup:g}",
         *(["--tlog", str(workdir / f"gcs_{n}.tlog")] if tlog else [])],
        cwd=ROOT, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True,
    )  # fmt: skip
    port = None
    for line in gcs.stderr:
        gcs_log.write(line)
        found = re.search(r"listening on udpin:127\.0\.0\.1:(\d+)", line)
        if found:
            port = int(found.group(1))
            break
    if port is None:
        raise RuntimeError(f"the GCS did not listen: see {gcs_log.name}")
    sim_log = open(workdir / f"vehicles_{n}.log", "w")  # noqa: SIM115
    sim = subprocess.Popen(
        [sys.executable, "-m", "vehicle_sim", "--mission", str(mission),
         "--connect", f"udpout:127.0.0.1:{port}", "--speedup", f"{speedup:g}"],
        cwd=ROOT, stdout=sim_log, stderr=subprocess.STDOUT,
    )  # fmt: skip
    procs = {"gcs": Sampled(gcs.pid), "sim": Sampled(sim.pid)}
    t0 = time.monotonic()
    formation_at: list[float] = []

    def drain() -> None:  # the GCS's log, and when its formation phase began
        for line in gcs.stderr:
            gcs_log.write(line)
            if not formation_at and "phase formation" in line:
                formation_at.append(time.monotonic() - t0)

    reader = threading.Thread(target=drain, daemon=True)
    reader.start()
    try:
        while gcs.poll() is None:
            for proc in procs.values():
                proc.sample(time.monotonic() - t0)
            if sim.poll() is not None:
                raise RuntimeError(f"the simulator exited: see {sim_log.name}")
            time.sleep(1.0)
    finally:
        if gcs.poll() is None:
            gcs.kill()
        reader.join(5.0)
        gcs_log.close()
        sim.send_signal(signal.SIGINT)
        try:
            sim.wait(15)
        except subprocess.TimeoutExpired:
            sim.kill()
        sim_log.close()
    summary = json.loads(summary_path.read_text())
    lag = re.search(
        r"p99 (\d+) ms, max (\d+) ms over \d+ frames, slipped ([\d.]+) s",
        Path(sim_log.name).read_text(),
    )  # the simulator's last line
    f = summary["formation"]
    start = formation_at[0] if formation_at else 0.0
    return {
        "n": n,
        "phase": summary["phase"],
        "lost": len(summary["lost"]),
        "bring_up": summary.get("bring_up"),
        "time_to_form": f.get("time_to_form"),
        "peak_kept": f.get("max_error_kept"),
        "closest": (f.get("min_separation") or {}).get("distance"),
        "cycle": summary.get("cycle", {}),
        "gcs_cores": procs["gcs"].cores() / speedup,  # per flight second
        "sim_cores": procs["sim"].cores() / speedup,
        "gcs_rss": (procs["gcs"].rss_at(start), procs["gcs"].rss[-1]),
        "sim_rss": (procs["sim"].rss_at(start), procs["sim"].rss[-1]),
        "sim_lag": (int(lag.group(1)), int(lag.group(2))) if lag else None,
        "sim_slipped": float(lag.group(3)) if lag else None,
        "stale": Path(gcs_log.name).read_text().count(" is stale"),
        "os_dropped": sum(c.get("os_dropped", 0) for c in summary.get("links", {}).values()),
        "flight_s": f.get("duration"),
    }


def _fmt(x: float | None, spec: str = ".1f") -> str:
    return "-" if x is None else format(x, spec)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--counts", default="5,25,50,100,254", help="fleet sizes, comma separated")
    p.add_argument("--minutes", type=float, help="fly the loop this long (RSS flatness)")
    p.add_argument("--keep", metavar="DIR", help="keep missions, logs and summaries here")
    p.add_argument("--tlog", action="store_true",
                   help="the GCS records a tlog per flight (its writes cost the GCS CPU: "
                   "not comparable with runs without)")  # fmt: skip
    p.add_argument("--speedup", type=float, default=1.0,
                   help="both processes' clock (below 1: a machine too slow for the fleet at 1x; "
                   "CPU is then given per flight second)")  # fmt: skip
    p.add_argument(
        "--rate",
        type=float,
        help="the GCS's setpoint and telemetry rates, Hz (default: the mission's, 20)",
    )
    args = p.parse_args(argv)
    counts = [int(c) for c in args.counts.split(",")]
    workdir = Path(args.keep or tempfile.mkdtemp(prefix="formation-scale-"))
    workdir.mkdir(parents=True, exist_ok=True)
    rates = f"{args.rate:g} Hz" if args.rate is not None else "20 Hz"
    print(
        f"live at {args.speedup:g}x, setpoints and telemetry at {rates}, GCS and simulator "
        f"as two processes over loopback UDP; {os.cpu_count()} cores; logs in {workdir}"
    )
    print(
        f"{'N':>4} {'bring-up':>9} {'to form':>8} {'flown':>6} {'lost':>4} {'peak m':>6} "
        f"{'closest m':>9} "
        f"{'cycle p50/p99/max ms':>21} {'GCS core':>8} {'/veh x':>6} {'sim core':>8} "
        f"{'GCS RSS MB':>11} {'sim RSS MB':>11} {'sim late p99/max ms':>19} "
        f"{'slipped s':>9} {'stale':>5} {'OS dropped':>10}"
    )
    base = None
    for n in counts:
        r = fly(n, args.minutes, workdir, args.speedup, args.tlog, args.rate)
        per_vehicle = r["gcs_cores"] / n
        base = base if base is not None else per_vehicle
        c = r["cycle"]
        cycle = f"{c.get('p50_ms', 0):.2f}/{c.get('p99_ms', 0):.2f}/{c.get('max_ms', 0):.1f}"
        g0, g1 = (x / 2**20 for x in r["gcs_rss"])
        s0, s1 = (x / 2**20 for x in r["sim_rss"])
        lag = f"{r['sim_lag'][0]}/{r['sim_lag'][1]}" if r["sim_lag"] else "-"
        print(
            f"{n:>4} {_fmt(r['bring_up']):>8}s {_fmt(r['time_to_form']):>7}s "
            f"{'yes' if r['phase'] == 'done' else r['phase']:>6} {r['lost']:>4} "
            f"{_fmt(r['peak_kept'], '.2f'):>6} {_fmt(r['closest'], '.2f'):>9} {cycle:>21} "
            f"{r['gcs_cores']:>8.2f} {per_vehicle / base:>6.2f} {r['sim_cores']:>8.2f} "
            f"{g0:>5.0f}->{g1:<5.0f} {s0:>5.0f}->{s1:<5.0f} {lag:>19} "
            f"{_fmt(r['sim_slipped'], '.2f'):>9} {r['stale']:>5} {r['os_dropped']:>10}",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
