"""Fly a mission live: its simulated vehicles and the ground station, as two processes on UDP.

``python -m flights.fly MISSION [--speedup K] [--flavour F] [--tlog PATH] [--summary PATH]``
(also ``scripts/fly``) starts ``python -m vehicle_sim --mission MISSION`` and
``python -m gcs MISSION`` on a free loopback UDP port, both at the same
speedup, and waits for the GCS to finish. Ctrl-C, SIGTERM or the GCS ending
stops both cleanly and in order: the GCS first (it leaves every vehicle
holding), then the vehicles. The children run in their own sessions, so a
terminal's Ctrl-C reaches only this launcher, and die with it if it is
killed (Linux parent-death signal): no orphans.
"""

from __future__ import annotations

import argparse
import ctypes
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

#: Seconds to wait for a child to exit after SIGINT before it is killed.
STOP_GRACE = 10.0


def free_udp_port(host: str = "127.0.0.1") -> int:
    """A UDP port on ``host`` that is free now."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def _die_with_parent() -> None:
    """In the child: get SIGTERM when the launcher dies (Linux), and lead a new session."""
    os.setsid()
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


def start(
    args: list[str], log: Path | None = None, *, keep_stdout: bool = False
) -> subprocess.Popen:
    """``python ARGS`` as a child; its output to ``log`` (only stderr with ``keep_stdout``)."""
    out = open(log, "w") if log is not None else None  # noqa: SIM115 (owned by the child)
    return subprocess.Popen(
        [sys.executable, *args],
        stdout=None if keep_stdout else out,
        stderr=out if keep_stdout else (subprocess.STDOUT if out else None),
        preexec_fn=_die_with_parent,
    )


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
    mission: str,
    *,
    speedup: float = 1.0,
    flavour: str | None = None,
    gcs_args: list[str] | None = None,
    logs: Path | None = None,
) -> int:
    """Run vehicles and GCS until the GCS ends (or SIGINT/SIGTERM); returns the GCS's status.

    With ``logs`` the vehicles' output and the GCS's log lines go to
    ``vehicles.log`` and ``gcs.log`` there; the GCS's status stays on stdout.
    """
    port = free_udp_port()
    sim_args = ["-m", "vehicle_sim", "--mission", mission, "--speedup", str(speedup),
                "--connect", f"udpout:127.0.0.1:{port}"]  # fmt: skip
    if flavour:
        sim_args += ["--flavour", flavour]
    gcs = [
        "-m", "gcs", mission, "--listen", f"udpin:127.0.0.1:{port}", "--speedup", str(speedup),
        *(gcs_args or []),
    ]  # fmt: skip
    stopping = False

    def on_signal(signum, frame):
        nonlocal stopping
        stopping = True

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    ground = start(gcs, logs / "gcs.log" if logs else None, keep_stdout=logs is not None)
    vehicles = start(sim_args, logs / "vehicles.log" if logs else None)
    try:
        while ground.poll() is None and not stopping:
            if vehicles.poll() is not None:
                print(f"fly: the vehicles exited ({vehicles.returncode})", file=sys.stderr)
                break
            time.sleep(0.05)
    finally:
        status = stop(ground)
        stop(vehicles)
        for s, handler in old.items():
            signal.signal(s, handler)
    return status


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m flights.fly", description=__doc__.split("\n\n")[0])
    p.add_argument("mission")
    p.add_argument("--speedup", type=float, default=1.0, help="vehicles' and GCS's clock speed")
    p.add_argument(
        "--flavour", choices=["ardupilot", "px4"], help="override the mission's flavours"
    )
    p.add_argument("--tlog", help="GCS tlog path")
    p.add_argument("--summary", help="GCS summary JSON path")
    p.add_argument("--duration", type=float, help="formation phase length, flight seconds")
    p.add_argument("--quiet", action="store_true", help="no live status block")
    args = p.parse_args(argv)
    extra = []
    for flag in ("tlog", "summary", "duration"):
        if getattr(args, flag) is not None:
            extra += [f"--{flag}", str(getattr(args, flag))]
    if args.quiet:
        extra.append("--quiet")
    return fly(args.mission, speedup=args.speedup, flavour=args.flavour, gcs_args=extra)


if __name__ == "__main__":
    sys.exit(main())
