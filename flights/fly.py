"""Fly a mission live: its vehicles (our simulator or real SITL stacks) and the ground station.

``python -m flights.fly MISSION [--vehicles sim|arducopter-sitl|px4-sih] [--speedup K]
[--flavour F] [--wind SPEED] ...`` (also ``scripts/fly``) starts the mission's
vehicles (flights/fleets.py: one ``vehicle_sim`` process, or one real
ArduCopter SITL or PX4 SIH instance per mission vehicle, each at its start
as its home, with its sysid and its own working directory), then
``python -m gcs MISSION`` listening where they send, both at the same speedup,
and waits for the GCS to finish.

Real stacks bind fixed ports by instance number: run as root, the launcher
puts itself and everything it starts on a private loopback (flights/netns.py)
first; otherwise it picks instance numbers that do not collide.

Ctrl-C, SIGTERM or the GCS ending stops everything in order: the GCS first
(it leaves every vehicle holding), then the vehicles, by pid. The children
run in their own sessions, so a terminal's Ctrl-C reaches only this
launcher, and die with it if it is killed (Linux parent-death signal): no
orphans.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from flights import netns
from flights.fleets import KINDS, ROOT, StackNotFound, die_with_parent, make_fleet
from gcs.signing import install as install_key
from gcs.web import DEFAULT_ADDRESS
from mission import wire
from mission.loader import MissionError, load_mission
from mission.model import Mission, Wind

#: Seconds to wait for the GCS to exit after SIGINT before it is killed.
STOP_GRACE = 10.0


def web_args(address: str) -> list[str]:
    """The GCS's arguments for a web view at ``address`` (``off``: none), falling back to
    another port when that one is taken."""
    return [] if address == "off" else ["--web", address, "--web-any-port"]


def start_gcs(args: list[str], log: Path | None = None) -> subprocess.Popen:
    """``python -m gcs ARGS`` as a child; its log lines to ``log`` (status stays on stdout)."""
    out = open(log, "w") if log is not None else None  # noqa: SIM115 (owned by the child)
    try:
        return subprocess.Popen(
            [sys.executable, "-m", "gcs", *args], cwd=ROOT, stderr=out, preexec_fn=die_with_parent
        )
    finally:
        if out is not None:
            out.close()


def stop(proc: subprocess.Popen, grace: float = STOP_GRACE) -> int:
    """SIGINT, then wait; kill if it does not exit in ``grace`` s. Returns the exit status."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(grace)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode


def fly(
    mission_path: str,
    *,
    vehicles: str = "sim",
    speedup: float = 1.0,
    flavour: str | None = None,
    wind: Wind | None = None,
    gcs_args: list[str] | None = None,
    logs: Path | None = None,
    private_network: bool | None = None,
    signing_key: Path | None = None,
) -> int:
    """Run vehicles and GCS until the GCS ends (or SIGINT/SIGTERM); returns the GCS's status.

    ``logs`` gets ``gcs.log`` and the vehicles' output (``vehicles.log``, or one
    working directory per real instance); without it they go to a temporary
    folder, removed afterwards. ``private_network`` (default: as root, for real
    stacks) enters a private network namespace first; it is irreversible for
    this process. ``signing_key`` (a key file, mission.wire.signing_key) signs the
    flight: our simulator gets it on its command line, each ArduCopter SITL instance
    over SETUP_SIGNING on its first serial port (a trusted link, gcs/signing.py)
    before the GCS starts with it. ``wind``: instead of the mission's (``wind_of``).
    """
    mission = load_mission(mission_path)
    if signing_key is not None and vehicles == "px4-sih":
        raise StackNotFound("--signing-key: signing PX4 SIH is not supported here yet")
    if private_network is None:
        private_network = vehicles != "sim" and netns.can_unshare()
    if private_network:
        netns.enter_private_loopback()
    scratch = None
    if logs is None:
        scratch = Path(tempfile.mkdtemp(prefix="formation-fly-"))
    workdir = logs if logs is not None else scratch
    fleet = make_fleet(
        vehicles, mission, mission_path, speedup=speedup, workdir=workdir, flavour=flavour,
        wind=wind, private_network=private_network,
        signing_key=signing_key if vehicles == "sim" else None,
    )  # fmt: skip
    stopping = False

    def on_signal(signum, frame):
        nonlocal stopping
        stopping = True

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    ground = None
    try:
        links = fleet.start()
        gcs = [mission_path, "--speedup", f"{speedup:g}", *(gcs_args or [])]
        if signing_key is not None:
            key = wire.signing_key(signing_key)
            if vehicles != "sim":
                sysids = {v.sysid for v in mission.vehicles}
                signed = asyncio.run(install_key(links[0], key, sysids, timeout=120.0))
                if signed != sysids:
                    print(f"fly: not signing: {sorted(sysids - signed)}", file=sys.stderr)
                    return 1
            gcs += ["--signing-key", str(signing_key)]
        for link in links:
            gcs += ["--listen", link]
        ground = start_gcs(gcs, logs / "gcs.log" if logs else None)
        while ground.poll() is None and not stopping:
            gone = fleet.exited()
            if gone:
                print(f"fly: vehicle processes exited: {gone}", file=sys.stderr)
                break
            time.sleep(0.05)
    finally:
        status = stop(ground) if ground is not None else 1
        fleet.stop()
        for s, handler in old.items():
            signal.signal(s, handler)
        if scratch is not None:
            shutil.rmtree(scratch, ignore_errors=True)
    return status


def vehicle_args(p: argparse.ArgumentParser) -> None:
    """The vehicle and disturbance options shared by scripts/fly and scripts/demo."""
    p.add_argument(
        "--vehicles",
        choices=KINDS,
        default="sim",
        help="our simulator, or one real SITL instance per mission vehicle",
    )
    p.add_argument("--flavour", choices=["ardupilot", "px4"],
                   help="with --vehicles sim: override the mission's flavours")  # fmt: skip
    p.add_argument("--wind", type=float, metavar="M/S",
                   help="wind speed, instead of the mission's environment.wind (our simulator; "
                        "ArduCopter SITL's SIM_WIND_SPD; PX4 SIH has no wind)")  # fmt: skip
    p.add_argument("--wind-dir", type=float, metavar="DEG",
                   help="where the wind blows from, degrees")  # fmt: skip
    p.add_argument("--turbulence", type=float, metavar="M/S",
                   help="gusts, standard deviation (our simulator: Dryden; ArduCopter SITL: "
                        "SIM_WIND_TURB)")  # fmt: skip


def wind_of(args: argparse.Namespace, mission: Mission) -> Wind | None:
    """The mission's wind with what the command line gives instead (None: nothing given)."""
    if args.wind is None and args.wind_dir is None and args.turbulence is None:
        return None
    return mission.environment.wind.replaced(args.wind, args.wind_dir, args.turbulence)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m flights.fly", description=__doc__.split("\n\n")[0])
    p.add_argument("mission")
    p.add_argument("--speedup", type=float, default=1.0, help="vehicles' and GCS's clock speed")
    vehicle_args(p)
    p.add_argument("--network", choices=["auto", "private", "host"], default="auto",
                   help="private: a network namespace of its own (root); auto: private for real "
                   "stacks when root")  # fmt: skip
    p.add_argument("--logs", help="folder for gcs.log and the vehicles' output and working dirs")
    p.add_argument("--tlog", help="GCS tlog path")
    p.add_argument("--summary", help="GCS summary JSON path")
    p.add_argument("--duration", type=float, help="formation phase length, flight seconds")
    p.add_argument("--quiet", action="store_true", help="no live status block")
    p.add_argument("--signing-key", metavar="FILE",
                   help="sign the flight (MAVLink 2): vehicles and GCS share this key")  # fmt: skip
    p.add_argument("--forward", action="append", metavar="URL", default=[],
                   help="the GCS relays every vehicle's traffic there (repeatable; read-only "
                   "unless --forward-commands), e.g. udpout:127.0.0.1:14550 for "
                   "QGroundControl; with --network private it stays inside the private "
                   "network: use --network host")  # fmt: skip
    p.add_argument("--web", default=DEFAULT_ADDRESS, metavar="HOST:PORT|off",
                   help="the GCS's live web view (another port if that one is taken; the "
                   "URL is printed); with --network private, inside the namespace")  # fmt: skip
    p.add_argument(
        "--forward-commands",
        action="store_true",
        help="let the forwarded programs' commands through to the vehicles",
    )
    args = p.parse_args(argv)
    extra = [arg for url in args.forward for arg in ("--forward", url)]
    if args.forward_commands:
        extra.append("--forward-commands")
    extra += web_args(args.web)
    for flag in ("tlog", "summary", "duration"):
        if getattr(args, flag) is not None:
            extra += [f"--{flag}", str(Path(getattr(args, flag)).absolute())
                      if flag != "duration" else str(args.duration)]  # fmt: skip
    if args.quiet:
        extra.append("--quiet")
    private = {"auto": None, "private": True, "host": False}[args.network]
    if private and not netns.can_unshare():
        print("fly: --network private needs root", file=sys.stderr)
        return 2
    try:
        wind = wind_of(args, load_mission(args.mission))
        return fly(
            os.path.abspath(args.mission), vehicles=args.vehicles, speedup=args.speedup,
            flavour=args.flavour, wind=wind, gcs_args=extra,
            logs=Path(args.logs).absolute() if args.logs else None, private_network=private,
            signing_key=Path(args.signing_key).absolute() if args.signing_key else None,
        )  # fmt: skip
    except (MissionError, StackNotFound, wire.SigningKeyError) as err:
        print(f"fly: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
