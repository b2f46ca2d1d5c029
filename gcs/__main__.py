"""Command line: ``python -m gcs MISSION`` flies a mission's formation over real links.

Examples::

    python -m gcs mission/paper_table3.yaml
    python -m gcs mission/paper_table3.yaml --listen udpin:0.0.0.0:14550   # real SITL instances
    python -m gcs mission/paper_table3.yaml --speedup 5 --tlog runs/flight.tlog
    python -m gcs mission/paper_table3.yaml --forward tcpin:127.0.0.1:5790  # QGC, MAVProxy
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import os
import signal
import sys
from dataclasses import replace
from pathlib import Path

from gcs.station import run_live
from gcs.web import DEFAULT_ADDRESS, WebAddressError, parse_address
from mission.connection import (
    Connection,
    ConnectionStringError,
    parse_connection,
    same_endpoint,
)
from mission.loader import MissionError, load_mission
from mission.wire import SigningKeyError, signing_key


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m gcs",
        description=(
            "Formation ground station: waits for every vehicle of the mission, brings each "
            "into the air the way its autopilot (ArduPilot or PX4, from its HEARTBEAT) "
            "wants, flies the followers in formation on the leader with the paper's PI + "
            "feedforward law, then holds or lands. Ctrl-C (SIGINT) or SIGTERM leave every "
            "vehicle holding. Operator commands, one per line on standard input: move SYSID, "
            "claims, stop, help (gcs/console.py). Exit status 0: the flight completed, "
            "formed and lost no vehicle; 1 otherwise (the summary says why); 2: bad "
            "arguments or mission."
        ),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("mission", help="mission file (YAML), e.g. mission/paper_table3.yaml")
    p.add_argument(
        "--listen",
        action="append",
        metavar="URL",
        help=(
            "link to the vehicles, replacing the mission's links (repeatable): udpin:HOST:PORT, "
            "udpout:HOST:PORT, tcp:HOST:PORT (ArduPilot SITL 5760), tcpin:HOST:PORT, DEVICE:BAUD"
        ),
    )
    p.add_argument(
        "--forward",
        action="append",
        metavar="URL",
        help="relay every vehicle's traffic to other ground software (repeatable), as "
        "MAVProxy's --out: udpout:HOST:PORT (QGroundControl listens on UDP 14550), "
        "tcpin:HOST:PORT or udpin:HOST:PORT for programs that connect; read-only: of what "
        "they send, only requests that read reach a vehicle (the rest dropped and counted)",
    )
    p.add_argument(
        "--forward-commands",
        action="store_true",
        help="let the forwarded programs' commands through to the vehicles too (they then "
        "share the vehicles with the formation)",
    )
    p.add_argument(
        "--web",
        metavar="HOST:PORT",
        help="serve the operator's live view there (a map, every vehicle's state, hold / "
        f"land / resume / abort), e.g. {DEFAULT_ADDRESS}; bound elsewhere than the loopback "
        "address it needs a token",
    )
    p.add_argument(
        "--web-any-port",
        action="store_true",
        help="if the --web port is taken, serve on another one (the URL is logged)",
    )
    p.add_argument(
        "--web-token", metavar="TOKEN", help="the token the view asks for (default: made up "
        "when bound elsewhere than the loopback address; in the URL logged)",
    )  # fmt: skip
    p.add_argument(
        "--web-tiles",
        metavar="DIR",
        help="map background: a folder of Z/X/Y.png web-map tiles of your own, drawn at the "
        "mission's reference (nothing is fetched from the internet)",
    )
    p.add_argument("--tlog", metavar="PATH", help="record everything received and sent to a .tlog")
    p.add_argument(
        "--csv", metavar="PATH", help="write telemetry.csv: a row per vehicle per control cycle"
    )
    p.add_argument(
        "--duration", type=float, metavar="S", help="formation phase length in flight seconds"
    )
    p.add_argument(
        "--speedup",
        type=float,
        default=1.0,
        help="GCS clock speed; must match the vehicles' --speedup",
    )
    p.add_argument(
        "--signing-key",
        metavar="FILE",
        help="MAVLink 2 signing: sign everything sent, hear only correctly signed new frames "
        "(replays and stale timestamps refused and counted in the summary); the key is 32 raw "
        "bytes, 64 hex digits or a passphrase (SHA-256, as MAVProxy's signing setup)",
    )
    p.add_argument("--summary", metavar="PATH", help="also write the end-of-flight summary as JSON")
    p.add_argument("--quiet", action="store_true", help="no live status block (log lines only)")
    p.add_argument("--progress", action="store_true", help="a one-line progress report instead")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    return p


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="gcs %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    try:
        mission = load_mission(args.mission)
    except MissionError as err:
        print(f"gcs: {err}", file=sys.stderr)
        return 2
    parsed: dict[str, Connection] = {}
    for option, urls in (("--listen", args.listen), ("--forward", args.forward)):
        for url in urls or ():
            try:
                parsed[url] = parse_connection(url)
            except ConnectionStringError as err:
                print(f"gcs: {option}: {err}", file=sys.stderr)
                return 2
    links = [(link, parsed.get(link) or parse_connection(link))
             for link in args.listen or mission.gcs.links]  # fmt: skip
    for url in args.forward or ():
        own = next((text for text, link in links if same_endpoint(parsed[url], link)), None)
        if own is not None:
            print(f"gcs: --forward {url}: that is the GCS's own link {own}; forward to "
                  "another port (the GCS would hear its own relay)", file=sys.stderr)  # fmt: skip
            return 2
    web = None
    if args.web is not None:
        try:
            web = parse_address(args.web)
        except WebAddressError as err:
            print(f"gcs: {err}", file=sys.stderr)
            return 2
    if args.web_tiles is not None and not Path(args.web_tiles).is_dir():
        print(f"gcs: --web-tiles {args.web_tiles}: not a folder", file=sys.stderr)
        return 2
    if args.forward_commands and not args.forward:
        print("gcs: --forward-commands needs at least one --forward URL", file=sys.stderr)
        return 2
    if args.duration is not None:
        if not args.duration > 0:
            print("gcs: --duration must be positive", file=sys.stderr)
            return 2
        mission = replace(mission, duration=args.duration)
    if not args.speedup > 0:
        print("gcs: --speedup must be positive", file=sys.stderr)
        return 2
    try:
        key = signing_key(args.signing_key) if args.signing_key else None
    except SigningKeyError as err:
        print(f"gcs: --signing-key: {err}", file=sys.stderr)
        return 2
    summary = asyncio.run(_run(mission, args, key, web))
    if args.summary:
        Path(args.summary).parent.mkdir(parents=True, exist_ok=True)
        Path(args.summary).write_text(json.dumps(summary, indent=2))
    status, why = exit_status(summary)
    if status:
        print(f"gcs: {why}", file=sys.stderr)
    return status


def exit_status(summary: dict) -> tuple[int, str]:
    """0 for a flight that completed, formed and lost no vehicle; else 1 and why."""
    if summary["phase"] != "done":
        return 1, f"the flight did not complete ({summary['phase']}: {summary['end_reason']})"
    if summary.get("lost"):
        return 1, f"vehicles lost during the formation: {', '.join(summary['lost'])}"
    if summary["formation"].get("time_to_form") is None:
        return 1, "the formation never formed"
    return 0, "ok"


async def _run(mission, args, key: bytes | None, web: tuple[str, int] | None) -> dict:
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    commands: asyncio.Queue[str] = asyncio.Queue()
    _read_lines(loop, sys.stdin, commands)
    return await run_live(
        mission,
        links=args.listen,
        tlog=args.tlog,
        csv_path=args.csv,
        speedup=args.speedup,
        stop=stop,
        status=None if args.quiet else sys.stdout,
        progress=args.progress,
        commands=commands,
        signing_key=key,
        forward=args.forward or (),
        forward_commands=args.forward_commands,
        web=web,
        web_token=args.web_token,
        web_tiles=Path(args.web_tiles) if args.web_tiles else None,
        web_any_port=args.web_any_port,
    )


def _read_lines(loop: asyncio.AbstractEventLoop, stream, lines: asyncio.Queue[str]) -> None:
    """Put every line read from ``stream`` (a TTY or a pipe) in ``lines``; nothing if it
    cannot be watched (closed, /dev/null, a regular file)."""
    try:
        fd = stream.fileno()
        tail = bytearray()

        def readable() -> None:
            data = os.read(fd, 4096)
            if not data:
                loop.remove_reader(fd)
                return
            tail.extend(data)
            *complete, rest = tail.split(b"\n")
            tail[:] = rest
            for line in complete:
                lines.put_nowait(line.decode("utf-8", "replace"))

        loop.add_reader(fd, readable)
    except (OSError, ValueError, AttributeError):
        return


if __name__ == "__main__":
    sys.exit(main())
