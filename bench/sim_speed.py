"""How fast the simulated fleet runs: real-time factors on one core, for N vehicles.

Three measurements per fleet size N, all at 1 kHz physics (1 ms RK4 steps),
in 10 ms frames, in this one process (no sockets, no threads):

``kernel``
    the baseline: the paper's rigid-body model alone (``physics.rk4_step``
    in a compiled loop, hover throttle, no controller);
``physics+control``
    ``Vehicles.step``: the inner loops and the physics, every vehicle flying
    (armed, position hold);
``+telemetry``
    the whole ``Simulator``: autopilot mode logic every frame, and every
    vehicle's px4-flavour endpoint streaming its defaults (ATTITUDE,
    LOCAL_POSITION_NED and GLOBAL_POSITION_INT at 25 Hz, HEARTBEAT, SYS_STATUS,
    EXTENDED_SYS_STATE, GPS_RAW_INT, VFR_HUD, HOME_POSITION), every frame
    encoded as MAVLink 2 bytes and then dropped instead of sent.

The real-time factor is simulated seconds per wall-clock second (1.0: real
time; higher is faster). Targets (issue 2): 255 vehicles >= 1x and 5 vehicles
>= 100x with telemetry. Run::

    .venv/bin/python bench/sim_speed.py [--counts 1,5,50,255] [--wall 1.0]
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Callable

import numpy as np
from numba import njit

from mission.model import DEFAULT_REFERENCE
from vehicle_sim import control, physics
from vehicle_sim.autopilot import Options
from vehicle_sim.simulator import FRAME_DT, Simulator, VehicleSpec
from vehicle_sim.vehicles import Vehicles

PHYSICS_DT = 0.001  # s, 1 kHz
STEPS_PER_FRAME = round(FRAME_DT / PHYSICS_DT)
TARGETS = {255: 1.0, 5: 100.0}  # N: real-time factor with telemetry


@njit(cache=True)
def _kernel_frames(state, throttle, alloc, qp, drag, wind, dt, landed, n_steps):
    for _ in range(n_steps):
        physics.rk4_step(state, throttle, alloc, qp, drag, wind, dt, landed)


def real_time_factor(frame: Callable[[], object], min_wall: float) -> tuple[float, float]:
    """Run ``frame`` (one 10 ms frame) until ``min_wall`` s have passed.

    Returns (real-time factor, simulated seconds run).
    """
    frame()  # warm: compiled code, caches
    frames = 0
    wall0 = time.perf_counter()
    batch = 1
    while (wall := time.perf_counter() - wall0) < min_wall:
        for _ in range(batch):
            frame()
        frames += batch
        batch = min(batch * 2, 1000)
    simulated = frames * FRAME_DT
    return simulated / wall, simulated


def hovering(n: int) -> Vehicles:
    """N vehicles 3 m up, 2 m apart, armed and holding position."""
    pos = np.column_stack([np.zeros(n), 2.0 * np.arange(n), np.full(n, -3.0)])
    v = Vehicles(pos, dt=PHYSICS_DT)
    v.state[:, physics.OMEGA] = v.params.hover_omega
    v.mode[:] = control.ARMED | control.FLY | control.POS_XY | control.POS_Z
    v.landed[:] = False
    return v


def bench_kernel(n: int, min_wall: float) -> float:
    v = hovering(n)
    throttle = np.full((n, 4), v.params.hover_throttle)
    landed = np.zeros(n, dtype=np.bool_)

    def frame() -> None:
        _kernel_frames(
            v.state, throttle, v.alloc, v.qp, v.drag, v.wind, PHYSICS_DT, landed, STEPS_PER_FRAME
        )

    return real_time_factor(frame, min_wall)[0]


def bench_control(n: int, min_wall: float) -> float:
    v = hovering(n)
    return real_time_factor(lambda: v.step(STEPS_PER_FRAME), min_wall)[0]


def flying_simulator(n: int) -> Simulator:
    """N px4-flavour vehicles, taken off to 3 m and hovering (AUTO.LOITER)."""
    specs = [VehicleSpec(i + 1, (0.0, 2.0 * i, 0.0), "px4") for i in range(n)]
    sim = Simulator(specs, DEFAULT_REFERENCE, options=Options(estimate_delay=0.0))
    sim.advance_to(0.1)
    for ap in sim.autopilots:
        ap.arm(sim.t, True)
        ap.takeoff(sim.t, 3.0)
    sim.advance_to(6.0)
    return sim


def bench_telemetry(n: int, min_wall: float) -> tuple[float, float, float]:
    """Real-time factor, and the frames and bytes encoded per simulated second per vehicle."""
    sim = flying_simulator(n)
    count = [0, 0]

    def frame() -> None:
        out = sim.step_frame()
        count[0] += len(out)
        count[1] += sum(len(f) for _, f in out)

    rtf, simulated = real_time_factor(frame, min_wall)
    per = simulated + FRAME_DT  # the warm-up frame is counted too
    return rtf, count[0] / per / n, count[1] / per / n


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--counts", default="1,5,50,255", help="fleet sizes, comma separated")
    p.add_argument(
        "--wall", type=float, default=1.0, help="wall-clock seconds per measurement (min)"
    )
    args = p.parse_args(argv)
    counts = [int(c) for c in args.counts.split(",")]
    print(
        f"real-time factor (simulated s / wall s), one core, {1 / PHYSICS_DT:.0f} Hz physics, "
        f"{FRAME_DT * 1000:.0f} ms frames; numpy {np.__version__}, Python {sys.version.split()[0]}"
    )
    head = (
        f"{'N':>4} {'kernel':>10} {'phys+ctrl':>10} {'+telemetry':>11} "
        f"{'ctrl/kernel':>11} {'telem/ctrl':>10} {'msgs/s/veh':>10} {'B/s/veh':>8}  target"
    )
    print(head)
    print("-" * len(head))
    ok = True
    for n in counts:
        kernel = bench_kernel(n, args.wall)
        ctrl = bench_control(n, args.wall)
        telem, msgs, nbytes = bench_telemetry(n, args.wall)
        target = TARGETS.get(n)
        verdict = ""
        if target is not None:
            met = telem >= target
            ok &= met
            verdict = f">= {target:g}x {'met' if met else 'MISSED'}"
        print(
            f"{n:>4} {kernel:>9.1f}x {ctrl:>9.1f}x {telem:>10.1f}x "
            f"{ctrl / kernel:>11.2f} {telem / ctrl:>10.2f} {msgs:>10.1f} {nbytes:>8.0f}  {verdict}"
        )
        sys.stdout.flush()
    assert all(math.isfinite(x) for x in (kernel, ctrl, telem))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
