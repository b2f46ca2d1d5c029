"""Fidelity of the simulator: the same probes on our vehicles and on the real stacks.

    .venv/bin/python bench/fidelity.py [--record] [--only ardupilot|px4] [--recorded]

For each autopilot it starts one fresh vehicle per probe (flights/probes.py):
our simulator in that flavour, and the real stack (ArduCopter SITL at 4x,
PX4 SIH at 2x, our simulator at the same speedup: PX4's start-up script scales
COM_OF_LOSS_T with it; as root, on a private loopback), and prints the figures
side by side. With ``--recorded`` the real stacks' figures come from
bench/fidelity_real.json instead of a new run. A dynamic figure is marked
``ok`` within 15 % (or within a small absolute margin for figures near zero), a
protocol behaviour ``same`` or ``DIFFERS``; the README lists every difference
and why. With ``--record`` the real stacks' figures are written to
bench/fidelity_real.json, which tests/test_fidelity.py checks our simulator
against.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from flights import netns, probes
from flights.fleets import StackNotFound

HERE = Path(__file__).resolve().parent
RECORD = HERE / "fidelity_real.json"
STACKS = {"ardupilot": ("arducopter-sitl", 4.0), "px4": ("px4-sih", 2.0)}
#: Relative tolerance of a dynamic figure, and absolute floors for figures near zero.
TOLERANCE = 0.15
FLOORS = {"overshoot": 0.02, "pull_back": 0.05}
DYNAMIC = ("t63", "speed_after_2s", "speed_after_8s", "overshoot", "peak_accel",
           "stop_distance", "pull_back", "takeoff_time", "takeoff_altitude",
           "velocity_kept", "position_velocity_kept")  # fmt: skip
LABELS = {
    "t63": "velocity step 0→2 m/s: 63 % reached, s",
    "speed_after_2s": "… speed after 2 s, m/s",
    "speed_after_8s": "… speed after 8 s, m/s",
    "overshoot": "… overshoot (fraction)",
    "peak_accel": "… peak acceleration, m/s²",
    "stop_distance": "… distance to stop from 2 m/s, m",
    "pull_back": "… pulled back after stopping, m",
    "takeoff_time": "NAV_TAKEOFF: 95 % of the altitude after, s",
    "takeoff_altitude": "NAV_TAKEOFF: altitude reached, m (param7 3 m / NaN on PX4)",
    "boot_mode": "boot mode (custom_mode)",
    "default_streams": "streams before any request",
    "arm_before_ready": "arming while the estimate settles",
    "setpoint_mode_without_setpoint": "GUIDED / OFFBOARD without a setpoint (first ACK)",
    "set_mode_acks": "… every ACK of that DO_SET_MODE",
    "setpoint_mode_after_one_setpoint": "OFFBOARD after one setpoint",
    "takeoff_ack": "NAV_TAKEOFF ACK",
    "velocity_kept": "velocity setpoint lost: kept for, s",
    "velocity_modes": "… modes after",
    "position_velocity_kept": "position + velocity target lost: kept for, s",
    "position_velocity_modes": "… modes after",
}


def measure(kind: str, speedup: float, flavour: str) -> dict:
    """Every probe on one kind of vehicle; a flat dict of figures."""
    out: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        step = probes.velocity_step(kind, Path(tmp) / "step", speedup, flavour)
        out.update(step)
        out.update(probes.protocol(kind, Path(tmp) / "protocol", speedup, flavour))
        loss = probes.setpoint_loss(kind, Path(tmp) / "loss", speedup, flavour)
    for what in ("velocity", "position_velocity"):
        out[f"{what}_kept"] = loss[what]["kept_for"]
        out[f"{what}_modes"] = loss[what]["modes"]
    return out


def compare(key: str, real, ours) -> str:
    if key in DYNAMIC:
        if real is None or ours is None or not (math.isfinite(real) and math.isfinite(ours)):
            return "-"
        gap = abs(ours - real)
        ok = gap <= max(TOLERANCE * abs(real), FLOORS.get(key, 0.0))
        rel = f"{(ours - real) / real:+.0%}" if real else f"{ours - real:+.3f}"
        return f"{rel} {'ok' if ok else 'OUT'}"
    if key == "default_streams" and real != ours:
        # ours streams a subset of what real PX4 does: all a GCS needs, not its diagnostics
        return "subset" if set(ours) < set(real) else "DIFFERS"
    return "same" if real == ours else "DIFFERS"


def show(flavour: str, real: dict, ours: dict) -> None:
    kind, speedup = STACKS[flavour]
    print(f"\n### {flavour}: our simulator vs {kind} (real at {speedup:g}x)\n")
    print("| figure | real | ours | |")
    print("|---|---|---|---|")
    for key, label in LABELS.items():
        if key not in real and key not in ours:
            continue
        r, o = real.get(key), ours.get(key)
        print(f"| {label} | {_fmt(r)} | {_fmt(o)} | {compare(key, r, o)} |")


def _fmt(x) -> str:
    if isinstance(x, float):
        return f"{x:.3g}"
    if isinstance(x, list) and len(x) > 6:
        return f"{len(x)} messages"
    return str(x)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--record", action="store_true", help="write bench/fidelity_real.json")
    p.add_argument("--only", choices=sorted(STACKS), help="one autopilot only")
    p.add_argument("--recorded", action="store_true", help="the real stacks' recorded figures")
    args = p.parse_args()
    if netns.can_unshare():
        netns.enter_private_loopback()
    recorded = json.loads(RECORD.read_text()) if RECORD.exists() else {}
    for flavour in [args.only] if args.only else sorted(STACKS):
        kind, speedup = STACKS[flavour]
        if args.recorded:
            real = recorded.get(flavour, {})
        else:
            try:
                real = measure(kind, speedup, flavour)
            except StackNotFound as err:
                print(f"{flavour}: {err}; using the recorded figures")
                real = recorded.get(flavour, {})
            else:
                recorded[flavour] = real
        ours = measure("sim", speedup, flavour)
        show(flavour, real, ours)
    if args.record:
        RECORD.write_text(json.dumps(recorded, indent=2, sort_keys=True) + "\n")
        print(f"\nrecorded {RECORD}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
