"""How fast a campaign flies: N paper-mission flights (one seed each, gusts on) through
``flights.campaign.run_campaign`` on local processes, and optionally on a local Ray instance.

The baseline is one such flight flown in this process first (``fly_offline``): the ideal
campaign time is N x that / workers, and the printed efficiency is ideal / measured (1.0:
the pool costs nothing). The issue's target: 100 flights within 5 minutes on this machine.
Run::

    .venv/bin/python bench/campaign_speed.py [--flights 100] [--workers 2] [--ray]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import yaml

from flights.campaign import load_campaign, run_campaign
from flights.run import fly_offline
from mission.loader import parse_mission

ROOT = Path(__file__).resolve().parent.parent
MISSION = ROOT / "mission" / "paper_table3.yaml"
TARGET_S = 300.0  # 100 flights


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--flights", type=int, default=100)
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    p.add_argument("--ray", action="store_true", help="also on a local Ray instance")
    args = p.parse_args(argv)
    base = yaml.safe_load(MISSION.read_text())
    base["environment"] = {"wind": {"speed": 2.0, "gusts": 0.4}, "seed": 0}
    started = time.perf_counter()
    fly_offline(parse_mission(base, MISSION), flavour="ardupilot")
    single = time.perf_counter() - started
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "campaign.yaml"
        path.write_text(yaml.safe_dump({
            "name": "speed", "mission": str(MISSION), "flavour": "ardupilot",
            "seeds": args.flights,
            "grid": {"environment.wind.speed": [2.0], "environment.wind.gusts": [0.4]},
        }))  # fmt: skip
        campaign = load_campaign(path)
        runs = [("processes", {"workers": args.workers})]
        if args.ray:
            runs.append(("ray (local)", {"ray_address": "local"}))
        ideal = args.flights * single / args.workers
        print(f"one paper flight in this process: {single:.1f} s; {args.flights} flights on "
              f"{args.workers} workers would take {ideal:.0f} s with no overhead")  # fmt: skip
        for name, how in runs:
            t0 = time.perf_counter()
            rows = run_campaign(campaign, **how)
            wall = time.perf_counter() - t0
            failed = sum(r["phase"] != "done" for r in rows)
            scaled = wall * 100 / args.flights
            print(
                f"{name:<12} {args.flights} flights in {wall:.0f} s ({60 * args.flights / wall:.1f}"
                f" a minute), {failed} not flown whole; efficiency {ideal / wall:.2f}; 100 "
                f"flights: {scaled:.0f} s ({'within' if scaled <= TARGET_S else 'over'} the "
                f"{TARGET_S:.0f} s target)"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
