"""Fly a mission in one process, without sockets, as fast as the CPU allows.

The same physics, autopilot, endpoint, law and manager code as a live flight:
the simulated vehicles and the ground station still exchange encoded MAVLink
frames, through an in-process transport, on one simulated clock. Usage::

    python -m mission.run MISSION --offline [--out DIR]
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass

from gcs.clock import ManualClock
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
    tlog: str | None = None,
    limit: float | None = None,
    options: Options | None = None,
    on_frame=None,
    keep=None,
    stop_when=None,
    after: float = 0.0,
) -> OfflineResult:
    """Fly ``mission`` on simulated vehicles in process; returns the GCS summary.

    ``limit`` caps simulated seconds (default: the flight plus five minutes).
    ``on_frame(sim, station)`` is called after every 10 ms frame.
    ``keep(t, sysid, frame)``, when given, decides whether a vehicle's frame
    reaches the GCS (fault injection: a link that drops out).
    ``stop_when(sim, station)`` returning True acts like Ctrl-C on a live GCS:
    it shuts down (every vehicle left holding) and stops when done.
    ``after`` s more are simulated once the GCS has stopped (nobody commanding).
    """
    clock = ManualClock(epoch=OFFLINE_EPOCH)
    sim = Simulator(
        mission_specs(mission, None, flavour),
        mission.reference or DEFAULT_REFERENCE,
        options=options,
        epoch=OFFLINE_EPOCH,
    )
    station = GroundStation(mission, Recorder(tlog, clock.epoch) if tlog else None)
    decoder = FrameDecoder()
    index = {spec.sysid: i for i, spec in enumerate(sim.specs)}
    limit = limit if limit is not None else mission.flight_duration + 300.0

    def to_vehicles(frames: list[tuple[int, bytes]]) -> None:
        pending = frames
        while pending:
            replies: list[tuple[int, bytes]] = []
            for sysid, frame in pending:
                i = index.get(sysid)
                if i is None:
                    continue
                answers, _ = sim.deliver(i, frame)
                for answer in answers:
                    for msg, raw in decoder.feed(answer):
                        replies += station.receive(msg, raw, clock.t)
            pending = replies

    stopping = False
    try:
        while not station.done and sim.t < limit:
            if stop_when is not None and not stopping and stop_when(sim, station):
                stopping = True
                to_vehicles(station.shutdown(clock.t))
            out = sim.step_frame()
            clock.t = sim.t
            for i, frame in out:
                if keep is not None and not keep(sim.t, sim.specs[i].sysid, frame):
                    continue
                for msg, raw in decoder.feed(frame):
                    to_vehicles(station.receive(msg, raw, clock.t))
            to_vehicles(station.tick(clock.t))
            if on_frame is not None:
                on_frame(sim, station)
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


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m mission.run", description=__doc__.split("\n\n")[0])
    p.add_argument("mission")
    p.add_argument("--offline", action="store_true", required=True, help="fly in one process")
    p.add_argument("--flavour", choices=["ardupilot", "px4"], default=None)
    p.add_argument("--tlog", default=None)
    args = p.parse_args(argv)
    from gcs.station import format_summary
    from mission.loader import MissionError, load_mission

    try:
        mission = load_mission(args.mission)
    except MissionError as err:
        print(err, file=sys.stderr)
        return 2
    result = fly_offline(mission, flavour=args.flavour, tlog=args.tlog)
    print(format_summary(result.summary))
    return 0 if result.summary["phase"] == "done" else 1


if __name__ == "__main__":
    sys.exit(main())
