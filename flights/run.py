"""Fly a mission in one process, without sockets, as fast as the CPU allows.

The same physics, autopilot, endpoint, law and manager code as a live flight:
the simulated vehicles and the ground station still exchange encoded MAVLink
frames, through an in-process transport, on one simulated clock. Usage::

    python -m flights.run MISSION --offline [--out DIR] [--flavour F]

With ``--out`` it writes the same run folder as ``scripts/demo`` (gcs.tlog,
telemetry.csv, metrics.json, the plots, report.md; flights/report.py).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from gcs.clock import ManualClock
from gcs.manager import BROADCAST
from gcs.recorder import Recorder
from gcs.station import GroundStation
from mission.model import DEFAULT_REFERENCE, Mission
from mission.wire import FrameDecoder
from vehicle_sim.autopilot import Options
from vehicle_sim.simulator import Simulator, mission_specs

#: Unix time the offline clock starts at (fixed, so runs are reproducible).
OFFLINE_EPOCH = 1_767_225_600.0  # 2026-01-01T00:00:00Z


@dataclass
class OfflineResult:
    summary: dict
    simulator: Simulator
    station: GroundStation
    sim_time: float


def fly_offline(
    mission: Mission,
    *,
    flavour: str | None = None,
    tlog: str | Path | None = None,
    csv: str | Path | None = None,
    limit: float | None = None,
    options: Options | None = None,
    on_frame=None,
    keep=None,
    stop_when=None,
    after: float = 0.0,
    restart: tuple[float, float] | None = None,
) -> OfflineResult:
    """Fly ``mission`` on simulated vehicles in process; returns the GCS summary.

    ``limit`` caps simulated seconds (default: the flight plus five minutes).
    ``on_frame(sim, station)`` is called after every 10 ms frame.
    ``keep(t, sysid, frame)``, when given, decides whether a vehicle's frame (its
    telemetry, or its answer to a command) reaches the GCS (fault injection: a link
    that drops out).
    ``stop_when(sim, station)`` returning True acts like Ctrl-C on a live GCS:
    it shuts down (every vehicle left holding) and stops when done.
    ``after`` s more are simulated once the GCS has stopped (nobody commanding).
    ``restart`` (at, gap): the GCS dies ``at`` s into the formation (nothing more is
    sent; like SIGKILL) and a new one starts ``gap`` s later against the flying fleet
    (it records nothing); the result is the new GCS's. ``on_frame`` sees the dead one
    in between.
    """
    clock = ManualClock(epoch=OFFLINE_EPOCH)
    sim = Simulator(
        mission_specs(mission, None, flavour),
        mission.reference or DEFAULT_REFERENCE,
        options=options,
        epoch=OFFLINE_EPOCH,
        environment=mission.environment,
    )
    station = GroundStation(mission, Recorder(tlog, clock.epoch) if tlog else None, csv)
    decoder = FrameDecoder()
    index = {spec.sysid: i for i, spec in enumerate(sim.specs)}
    limit = limit if limit is not None else mission.flight_duration + 300.0

    def to_vehicles(frames: list[tuple[int, bytes]]) -> None:
        pending = frames
        while pending:
            replies: list[tuple[int, bytes]] = []
            for sysid, frame in pending:
                to = range(sim.n) if sysid == BROADCAST else [index.get(sysid)]
                for i in to:
                    if i is None:
                        continue
                    answers, _ = sim.deliver(i, frame)
                    for answer in answers:
                        if keep is not None and not keep(sim.t, sim.specs[i].sysid, answer):
                            continue
                        for msg, raw in decoder.feed(answer):
                            replies += station.receive(msg, raw, clock.t)
            pending = replies

    stopping = False
    dead_since: float | None = None
    try:
        while not station.done and sim.t < limit:
            if restart is not None and dead_since is None and restart[0] >= 0.0:
                m = station.manager
                if m.formation_start is not None and sim.t - m.formation_start >= restart[0]:
                    dead_since = sim.t
                    station.close()
            alive = dead_since is None  # else the vehicles fly on, heard by nobody
            if alive and stop_when is not None and not stopping and stop_when(sim, station):
                stopping = True
                to_vehicles(station.shutdown(clock.t))
            out = sim.step_frame()
            clock.t = sim.t
            if alive:
                for i, frame in out:
                    if keep is not None and not keep(sim.t, sim.specs[i].sysid, frame):
                        continue
                    for msg, raw in decoder.feed(frame):
                        to_vehicles(station.receive(msg, raw, clock.t))
                to_vehicles(station.tick(clock.t))
            if on_frame is not None:
                on_frame(sim, station)
            if not alive and sim.t - dead_since >= restart[1]:
                station = GroundStation(mission)
                dead_since, restart = None, None
        if not station.done:
            to_vehicles(station.shutdown(clock.t))
        end = sim.t + after
        while sim.t < end - 1e-9:
            sim.step_frame()
            if on_frame is not None:
                on_frame(sim, station)
    finally:
        station.close()
    summary = station.manager.summary()
    summary["links"] = {"in-process": {**decoder.counters.as_dict(), "sent": 0}}
    return OfflineResult(summary, sim, station, sim.t)


ROOT = Path(__file__).resolve().parent.parent
SINGLE_VEHICLE = ROOT / "mission" / "single_vehicle.yaml"


def complete_run_folder(run_dir: Path, summary: dict, mission: Mission, command: str) -> dict:
    """Add the single-vehicle flight (Fig. 7, flown offline), metrics.json, plots, report.md."""
    from flights.report import write_report
    from mission.loader import load_mission

    (run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    single = load_mission(SINGLE_VEHICLE)
    single_dir = run_dir / "single_vehicle"
    single_dir.mkdir(parents=True, exist_ok=True)
    fly_offline(single, tlog=single_dir / "gcs.tlog", csv=single_dir / "telemetry.csv")
    return write_report(run_dir, summary, mission, command=command, single=(single_dir, single))


def print_table(metrics: dict, out=sys.stdout) -> None:
    """The "paper vs. this run" table, as text."""
    from flights.report import paper_table

    rows = [("figure", "paper", "this run"), *paper_table(metrics)]
    widths = [max(len(r[k]) for r in rows) for k in range(3)]
    for i, row in enumerate(rows):
        print("  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)), file=out)
        if i == 0:
            print("  ".join("-" * w for w in widths), file=out)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m flights.run", description=__doc__.split("\n\n")[0])
    p.add_argument("mission")
    p.add_argument("--offline", action="store_true", required=True, help="fly in one process")
    p.add_argument("--flavour", choices=["ardupilot", "px4"], default=None)
    p.add_argument("--out", metavar="DIR", help="write a run folder (report, plots, tlog, csv)")
    p.add_argument("--tlog", default=None, help="tlog path (without --out)")
    args = p.parse_args(argv)
    from gcs.station import format_summary
    from mission.loader import MissionError, load_mission

    try:
        mission = load_mission(args.mission)
    except MissionError as err:
        print(err, file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    tlog = out / "gcs.tlog" if out else args.tlog
    started = time.perf_counter()
    result = fly_offline(
        mission, flavour=args.flavour, tlog=tlog, csv=out / "telemetry.csv" if out else None
    )
    wall = time.perf_counter() - started
    print(format_summary(result.summary))
    print(
        f"{result.sim_time:.1f} s of flight in {wall:.1f} s: "
        f"{result.sim_time / wall:.0f}x real time"
    )
    if out is not None:
        command = "python -m flights.run " + " ".join(argv if argv is not None else sys.argv[1:])
        metrics = complete_run_folder(out, result.summary, mission, command)
        print_table(metrics)
        print(f"report: {out / 'report.md'}")
    return 0 if result.summary["phase"] == "done" else 1


if __name__ == "__main__":
    sys.exit(main())
