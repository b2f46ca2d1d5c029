"""Regenerate the replay regression data in tests/data/ (run from the repository root).

    .venv/bin/python tests/data/make_short_flight.py

short_flight.tlog is the GCS's recording of short_flight.yaml flown offline on
the simulator (estimate ready after 2 s, so the log stays small);
short_flight.replay.tlog is what offline replay of it sends, the golden
output the tests compare byte for byte. Regenerate both only when a change to
the GCS is meant to change its commands, and say so in the commit.
"""

from pathlib import Path

from flights.run import fly_offline
from gcs.replay import replay_offline
from mission.loader import load_mission
from vehicle_sim.autopilot import Options

HERE = Path(__file__).resolve().parent

if __name__ == "__main__":
    mission = load_mission(HERE / "short_flight.yaml")
    result = fly_offline(
        mission,
        tlog=HERE / "short_flight.tlog",
        options=Options(estimate_delay=2.0, mode_override_time=1.0),
    )
    print(
        "recorded:", result.summary["phase"], (HERE / "short_flight.tlog").stat().st_size, "bytes"
    )
    summary, report = replay_offline(
        HERE / "short_flight.tlog", mission, HERE / "short_flight.replay.tlog"
    )
    print(
        "replayed:", report.message(), (HERE / "short_flight.replay.tlog").stat().st_size, "bytes"
    )
