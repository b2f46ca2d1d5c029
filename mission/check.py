"""Check mission files without flying them: ``python -m mission.check FILE...``.

Each file is read and validated exactly as ``python -m gcs`` and ``python -m
vehicle_sim`` would read it (mission/loader.py): every problem is printed as
``{file}: {key}: {problem}``, one per line, on standard error; a good file prints
one line on standard output saying what it flies. The exit status is 0 when every
file is good, 1 when any is not.
"""

from __future__ import annotations

import argparse
import sys

from mission.loader import MissionError, load_mission
from mission.model import Mission


def summary(mission: Mission) -> str:
    """One line on what a good mission flies."""
    leader = mission.leader_vehicle
    how = "scripted" if mission.leader.mode == "scripted" else "external"
    followers = len(mission.followers)
    return (
        f"{leader.name} ({how}) and {followers} follower{'' if followers == 1 else 's'}, "
        f"{mission.flight_duration:.1f} s of formation"
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m mission.check", description="Check mission files without flying."
    )
    parser.add_argument("files", nargs="+", metavar="FILE", help="mission YAML files")
    args = parser.parse_args(argv)
    bad = 0
    for path in args.files:
        try:
            mission = load_mission(path)
        except MissionError as e:
            bad += 1
            print(e, file=sys.stderr)
            continue
        print(f"{path}: ok: {summary(mission)}")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
