"""The demo: the paper's five-quadrotor formation flown live, and its report.

``python -m flights.demo`` (what ``scripts/demo`` runs) flies
``mission/paper_table3.yaml`` for real: the simulated vehicles and the GCS as
two processes on loopback UDP, at ``--speedup`` (default 2, about 40 s of
wall time for the whole profile), showing one progress line a second. It
writes ``runs/<timestamp>/`` (and points ``runs/latest`` at it): gcs.tlog,
telemetry.csv, metrics.json, the plots and report.md (flights/report.py),
with the single-vehicle flight for Fig. 7 in ``single_vehicle/``. It ends by
printing the "paper vs. this run" table and the report's path, and exits
non-zero if the formation did not form.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from flights.fly import fly, vehicle_args, web_args, wind_of
from flights.run import ROOT, complete_run_folder, print_table
from gcs.web import DEFAULT_ADDRESS
from mission.loader import load_mission

PAPER = ROOT / "mission" / "paper_table3.yaml"


def new_run_folder(runs: Path) -> Path:
    """runs/<timestamp>/, with runs/latest pointing at it."""
    run = runs / time.strftime("%Y%m%d-%H%M%S")
    k = 1
    while run.exists():
        run = runs / f"{time.strftime('%Y%m%d-%H%M%S')}-{k}"
        k += 1
    run.mkdir(parents=True)
    latest = runs / "latest"
    if latest.is_symlink() or latest.exists():
        latest.unlink()
    latest.symlink_to(run.name)
    return run


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="scripts/demo", description=__doc__.split("\n\n")[0])
    p.add_argument("--mission", default=str(PAPER), help="mission file")
    p.add_argument("--speedup", type=float, default=2.0, help="flight clock speed")
    vehicle_args(p)
    p.add_argument("--duration", type=float, help="formation phase length, flight seconds")
    p.add_argument("--runs", default=str(ROOT / "runs"), help="where run folders go")
    p.add_argument("--web", default=DEFAULT_ADDRESS, metavar="HOST:PORT|off",
                   help="the GCS's live web view (another port if that one is taken; the URL "
                   "is printed)")  # fmt: skip
    args = p.parse_args(argv)
    mission = load_mission(args.mission)
    run = new_run_folder(Path(args.runs).absolute())
    print(f"demo: flying {mission.name} live over UDP at {args.speedup:g}x; run folder {run}")
    gcs_args = ["--tlog", str(run / "gcs.tlog"), "--csv", str(run / "telemetry.csv"),
                "--summary", str(run / "summary.json"), "--progress"]  # fmt: skip
    if args.duration is not None:
        gcs_args += ["--duration", str(args.duration)]
    gcs_args += web_args(args.web)
    status = fly(os.path.abspath(args.mission), vehicles=args.vehicles, speedup=args.speedup,
                 flavour=args.flavour, wind=wind_of(args, mission), gcs_args=gcs_args,
                 logs=run)  # fmt: skip
    summary_path = run / "summary.json"
    if not summary_path.exists():
        print(
            f"demo: the flight did not finish (GCS status {status}); logs in {run}", file=sys.stderr
        )
        return 1
    summary = json.loads(summary_path.read_text())
    command = "scripts/demo " + " ".join(argv if argv is not None else sys.argv[1:])
    metrics = complete_run_folder(run, summary, mission, command.strip())
    print()
    print_table(metrics)
    print(f"\nreport: {run / 'report.md'}")
    formed = metrics.get("time_to_form") is not None and summary.get("phase") == "done"
    if not formed:
        print("demo: the formation did not form", file=sys.stderr)
    return 0 if formed else 1


if __name__ == "__main__":
    sys.exit(main())
