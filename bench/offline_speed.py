"""Real-time factor of the offline runner (flights.run.fly_offline) on the paper's mission.

Prints the flight seconds flown per wall second for the whole pipeline in one
process (physics, inner loops, autopilots, MAVLink endpoints, encode/decode
both ways, the GCS core), against a baseline measured in the same process:
the physics and inner loops alone (vehicle_sim.vehicles.Vehicles.step) for
the same vehicles and flight time. Target: >= 50x real time for five vehicles.

    .venv/bin/python bench/offline_speed.py [--repeat N]
"""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

import numpy as np

from flights.run import fly_offline
from mission.loader import load_mission
from vehicle_sim.vehicles import Vehicles

ROOT = Path(__file__).resolve().parent.parent


def best_of(n, fn):
    times = []
    for _ in range(n):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return min(times), out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--repeat", type=int, default=3)
    args = p.parse_args()
    logging.disable(logging.WARNING)
    rows = []
    for name in ("paper_table3", "seven_vee"):
        mission = load_mission(ROOT / "mission" / f"{name}.yaml")
        fly_offline(mission)  # warm up (numba kernels, imports)
        for flavour in ("ardupilot", "px4"):
            wall, result = best_of(
                args.repeat, lambda m=mission, f=flavour: fly_offline(m, flavour=f)
            )
            n = len(mission.vehicles)
            vehicles = Vehicles(np.zeros((n, 3)))
            steps = round(result.sim_time / vehicles.dt)
            base, _ = best_of(args.repeat, lambda v=vehicles, s=steps: v.step(s))
            rows.append((name, flavour, n, result.sim_time, wall, base))
    print(f"{'mission':<14}{'flavour':<11}{'N':>3}{'flight s':>10}{'wall s':>9}"
          f"{'x real time':>13}{'physics-only x':>16}{'ratio':>8}")  # fmt: skip
    for name, flavour, n, sim, wall, base in rows:
        print(f"{name:<14}{flavour:<11}{n:>3}{sim:>10.1f}{wall:>9.2f}{sim / wall:>13.0f}"
              f"{sim / base:>16.0f}{base / wall:>8.3f}")  # fmt: skip
    print(
        "ratio: physics-only wall time / whole-pipeline wall time (the share of the "
        "pipeline spent in physics and inner loops)"
    )


if __name__ == "__main__":
    main()
