"""Install a MAVLink 2 signing key on vehicles: ``python -m gcs.signing KEYFILE CONNECTION``.

Sends SETUP_SIGNING (the key and a timestamp of now) to each vehicle heard on
CONNECTION, over what must be a trusted link (ArduPilot treats its first serial
port, USB, as one; our simulator accepts it while disarmed), then waits until each
vehicle's HEARTBEAT comes back signed with that key. A vehicle that already has a
key takes a new one only signed with the old (``--old-key``). Exit status 0 when
every vehicle asked for signs with the key; 1 otherwise, naming those that do not.

Examples::

    python -m gcs.signing fleet.key udpin:127.0.0.1:14550 --sysids 1,2,3,4,5
    python -m gcs.signing fleet.key tcp:127.0.0.1:5760 --sysids 1
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import sys

from gcs.link import Link, make_link
from mission.connection import ConnectionStringError, parse_connection
from mission.wire import (
    FrameDecoder,
    FrameEncoder,
    Message,
    Signing,
    SigningKeyError,
    mavlink,
    signing_key,
    signing_timestamp,
)

log = logging.getLogger("gcs.signing")

#: SETUP_SIGNING is sent again this often until the vehicle signs, s.
RESEND_EVERY = 1.0
GCS_SYSID, GCS_COMPID = 255, mavlink.MAV_COMP_ID_MISSIONPLANNER


async def install(
    connection: str,
    key: bytes,
    sysids: set[int],
    *,
    old_key: bytes | None = None,
    timeout: float = 20.0,
) -> set[int]:
    """Install ``key`` on the vehicles ``sysids`` heard on ``connection``; returns those
    that sign their HEARTBEAT with it within ``timeout`` s."""
    signed: set[int] = set()
    heard: set[int] = set()
    checker = FrameDecoder(signing=Signing(key))
    encoder = FrameEncoder(GCS_SYSID, GCS_COMPID, Signing(old_key) if old_key else None)

    def on_message(link: Link, msg: Message, frame: bytes) -> None:
        sysid = msg.get_srcSystem()
        if sysid not in sysids or msg.get_type() != "HEARTBEAT":
            return
        heard.add(sysid)
        if checker.feed(frame) and sysid not in signed:
            signed.add(sysid)
            log.info("sysid %d signs with the key", sysid)

    # the link hears everything (no signing): signed and unsigned heartbeats alike
    link = make_link(connection, on_message)
    await link.open()
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout
    try:
        while signed != sysids and loop.time() < end:
            for sysid in sorted(heard - signed):
                msg = mavlink.MAVLink_setup_signing_message(
                    sysid, 0, list(key), signing_timestamp()
                )
                link.send(sysid, encoder.encode(msg))
                log.info("sysid %d: SETUP_SIGNING sent", sysid)
            await asyncio.sleep(RESEND_EVERY)
    finally:
        link.close()
    missing = sysids - heard
    if missing:
        log.warning("never heard: %s", sorted(missing))
    return signed


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m gcs.signing", description=__doc__.split("\n\n")[0])
    p.add_argument("key", help="the key file: 32 raw bytes, 64 hex digits or a passphrase")
    p.add_argument("connection", help="a trusted link to the vehicles, e.g. tcp:127.0.0.1:5760")
    p.add_argument("--sysids", default="1", help="comma-separated vehicle sysids (default 1)")
    p.add_argument("--old-key", metavar="FILE", help="the key the vehicles have now, if any")
    p.add_argument("--timeout", type=float, default=20.0, help="seconds to wait for them")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s")
    try:
        parse_connection(args.connection)
        key = signing_key(args.key)
        old = signing_key(args.old_key) if args.old_key else None
        sysids = {int(x) for x in args.sysids.split(",")}
    except (ConnectionStringError, SigningKeyError) as err:
        print(f"gcs.signing: {err}", file=sys.stderr)
        return 2
    except ValueError:
        print(f"gcs.signing: --sysids: not a list of integers: {args.sysids!r}", file=sys.stderr)
        return 2
    signed = asyncio.run(install(args.connection, key, sysids, old_key=old, timeout=args.timeout))
    if signed != sysids:
        print(f"gcs.signing: not signing with the key: {sorted(sysids - signed)}", file=sys.stderr)
        return 1
    print(f"gcs.signing: {len(signed)} vehicle(s) sign with the key", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
