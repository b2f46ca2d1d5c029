"""Command line: ``python -m vehicle_sim`` starts simulated quadrotors on UDP.

Examples::

    python -m vehicle_sim                          # one ArduCopter-like vehicle
    python -m vehicle_sim --count 5 --flavour px4  # five PX4-like vehicles, sysids 1..5
    python -m vehicle_sim --mission mission/paper_table3.yaml --speedup 5
    python -m vehicle_sim --connect udpin:127.0.0.1:0   # listen on a free port (printed)

Once every socket is bound it prints one line per vehicle, which tools that
start it can wait for and parse::

    vehicle_sim: sysid 1 udpin:127.0.0.1:40123
    vehicle_sim: sysid 1 udpout:127.0.0.1:14550 from 0.0.0.0:53211
"""

from __future__ import annotations

import os
import signal
import sys
from types import FrameType


def _stop_now(signum: int, frame: FrameType | None) -> None:
    """SIGINT/SIGTERM before the event loop runs (importing, compiling): a clean exit, now."""
    os.write(sys.stdout.fileno(), b"vehicle_sim: stopped while starting\n")
    raise SystemExit(0)


if __name__ == "__main__":  # before the heavy imports below, which take a while
    for _sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(_sig, _stop_now)

import argparse  # noqa: E402
import asyncio  # noqa: E402
import time  # noqa: E402
from dataclasses import replace  # noqa: E402

from mission.connection import ConnectionStringError, parse_connection  # noqa: E402
from mission.model import DEFAULT_REFERENCE, Environment  # noqa: E402
from mission.wire import SigningKeyError, signing_key  # noqa: E402
from vehicle_sim.autopilot import Options  # noqa: E402
from vehicle_sim.endpoint import VehicleSocket  # noqa: E402
from vehicle_sim.environment import describe  # noqa: E402
from vehicle_sim.simulator import Simulator, line_specs, mission_specs  # noqa: E402


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m vehicle_sim",
        description=(
            "Simulated quadrotors (the paper's model) that speak MAVLink 2 like ArduCopter or "
            "PX4, one UDP socket per vehicle. Each vehicle boots landed and disarmed at its "
            "start point, which is also its local origin (like SITL instances). Once its "
            "sockets are bound it prints one line per vehicle: 'vehicle_sim: sysid S "
            "udpin:HOST:PORT' or 'vehicle_sim: sysid S udpout:HOST:PORT from HOST:PORT'. "
            "Stop with Ctrl-C (SIGINT) or SIGTERM (exit status 0)."
        ),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--count", type=int, default=1, help="number of vehicles (without --mission)")
    p.add_argument(
        "--sysid",
        type=int,
        default=1,
        help="MAVLink system id of the first vehicle; vehicle i gets SYSID+i",
    )
    p.add_argument(
        "--flavour",
        choices=["ardupilot", "px4"],
        default=None,
        help="autopilot to imitate (default: ardupilot, or each vehicle's flavour in the mission)",
    )
    p.add_argument(
        "--frame",
        choices=["x", "+"],
        default="x",
        help="airframe: 'x' (paper eq. 3) or '+' (eq. 2)",
    )
    p.add_argument(
        "--connect",
        default=None,
        metavar="URL",
        help=(
            "udpout:HOST:PORT sends to a GCS there (every vehicle from its own socket) and "
            "answers whoever talks to it; udpin:HOST:PORT listens, vehicle i on PORT+i (PORT 0: "
            "each vehicle on a free port, printed at start). Default: udpout:127.0.0.1:14550, "
            "or with --mission the mirror of each vehicle's (or the GCS's) link"
        ),
    )
    p.add_argument(
        "--speedup",
        type=float,
        default=1.0,
        help="run physics and every clock K times faster than real time",
    )
    p.add_argument(
        "--mission",
        metavar="FILE",
        help="take vehicles, sysids, starts and flavours from a mission file",
    )
    p.add_argument(
        "--sysids",
        metavar="LIST",
        help="with --mission: simulate only these vehicles (comma-separated sysids), e.g. "
        "the followers of a leader that is real or replayed",
    )
    p.add_argument("--wind", type=float, metavar="M/S",
                   help="steady wind speed, instead of the mission's environment.wind")  # fmt: skip
    p.add_argument("--wind-dir", type=float, metavar="DEG",
                   help="where the wind blows from, degrees clockwise from north")  # fmt: skip
    p.add_argument("--gusts", type=float, metavar="M/S",
                   help="Dryden gusts, standard deviation (environment.py)")  # fmt: skip
    p.add_argument(
        "--estimate-delay",
        type=float,
        default=Options.estimate_delay,
        metavar="S",
        help="simulated seconds after boot until the position estimate is ready (arming waits)",
    )
    p.add_argument(
        "--duration", type=float, default=None, metavar="S", help="stop after S simulated seconds"
    )
    p.add_argument(
        "--signing-key",
        metavar="FILE",
        help="MAVLink 2 signing: sign everything sent, accept only signed frames; the key is "
        "32 raw bytes, 64 hex digits or a passphrase (SHA-256, as MAVProxy's signing setup)",
    )
    return p


def main(argv: list[str] | None = None) -> int:
    """Run the simulator until SIGINT or SIGTERM (or --duration); returns the exit status."""
    for sig in (signal.SIGINT, signal.SIGTERM):  # until the event loop takes them over
        signal.signal(sig, _stop_now)
    args = parser().parse_args(argv)
    try:
        connect = parse_connection(args.connect) if args.connect else None
    except ConnectionStringError as err:
        print(f"vehicle_sim: --connect: {err}", file=sys.stderr)
        return 2
    if connect is not None and connect.kind not in ("udpin", "udpout"):
        print(
            f"vehicle_sim: --connect: a simulated vehicle speaks udpin or udpout, not {connect}",
            file=sys.stderr,
        )
        return 2
    if not args.speedup > 0:
        print("vehicle_sim: --speedup must be positive", file=sys.stderr)
        return 2
    try:
        key = signing_key(args.signing_key) if args.signing_key else None
    except SigningKeyError as err:
        print(f"vehicle_sim: --signing-key: {err}", file=sys.stderr)
        return 2
    reference = DEFAULT_REFERENCE
    environment = None
    if args.mission:
        from mission.loader import MissionError, load_mission

        try:
            mission = load_mission(args.mission)
        except MissionError as err:
            print(f"vehicle_sim: {err}", file=sys.stderr)
            return 2
        specs = mission_specs(mission, connect, args.flavour)
        if args.sysids:
            try:
                wanted = {int(x) for x in args.sysids.split(",")}
            except ValueError:
                print(
                    f"vehicle_sim: --sysids: not a list of integers: {args.sysids!r}",
                    file=sys.stderr,
                )
                return 2
            unknown = wanted - {s.sysid for s in specs}
            if unknown:
                print(
                    f"vehicle_sim: --sysids: not in the mission: {sorted(unknown)}", file=sys.stderr
                )
                return 2
            specs = [s for s in specs if s.sysid in wanted]
        reference = mission.reference or DEFAULT_REFERENCE
        environment = mission.environment
    else:
        if not args.sysid >= 1 or args.sysid + args.count - 1 > 254 or args.count < 1:
            print("vehicle_sim: sysids must lie in 1..254", file=sys.stderr)
            return 2
        specs = line_specs(
            args.count,
            args.sysid,
            args.flavour or "ardupilot",
            args.frame,
            connect or parse_connection("udpout:127.0.0.1:14550"),
        )
    try:
        environment = _with_wind(environment or Environment(), args)
    except ValueError as err:
        print(f"vehicle_sim: {err}", file=sys.stderr)
        return 2
    sim = Simulator(
        specs,
        reference,
        options=Options(estimate_delay=args.estimate_delay, speedup=args.speedup),
        epoch=time.time(),
        signing_key=key,
        environment=environment,
    )
    links = sorted({str(s.connection) for s in specs})
    print(
        f"vehicle_sim: {len(specs)} vehicle(s) sysid {specs[0].sysid}..{specs[-1].sysid}, "
        f"{', '.join(sorted({s.flavour for s in specs}))}, {', '.join(links)}, "
        f"speedup {args.speedup:g}{', signed' if key is not None else ''}",
        flush=True,
    )
    if not environment.calm:
        print(f"vehicle_sim: environment: {describe(environment)}", flush=True)
    return asyncio.run(_run(sim, args.speedup, args.duration))


def _with_wind(env: Environment, args: argparse.Namespace) -> Environment:
    """``env`` with the wind the command line gives instead (each flag replaces its part)."""
    for flag, value, hi in (("--wind", args.wind, 20.0), ("--gusts", args.gusts, 10.0)):
        if value is not None and not 0.0 <= value <= hi:
            raise ValueError(f"{flag} must be 0..{hi:g} m/s, got {value:g}")
    wind = env.wind.replaced(args.wind, args.wind_dir, args.gusts)
    return replace(env, wind=wind)


async def _run(sim: Simulator, speedup: float, duration: float | None) -> int:
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    await sim.run(speedup, stop, duration, on_open=lambda socks: _report(sim, socks))
    lost = ""
    if sim.link is not None:
        lost = f"; datagrams lost {sim.link.lost_up} sent, {sim.link.lost_down} received"
    print(f"vehicle_sim: stopped at t = {sim.t:.1f} s{lost}; {sim.lag.describe()}", flush=True)
    return 0


def _report(sim: Simulator, sockets: list[VehicleSocket]) -> None:
    """One line per vehicle: its sysid and where it listens or sends."""
    for spec, sock in zip(sim.specs, sockets, strict=True):
        host, port = sock.local_address
        conn = sock.connection
        if conn.kind == "udpin":
            print(f"vehicle_sim: sysid {spec.sysid} udpin:{host}:{port}")
        else:
            print(f"vehicle_sim: sysid {spec.sysid} {conn} from {host}:{port}")
    sys.stdout.flush()


if __name__ == "__main__":
    sys.exit(main())
