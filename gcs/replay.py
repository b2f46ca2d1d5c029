"""Replay recorded flights: offline through the GCS core, or over UDP to a live GCS.

Offline (no ``--to``)::

    python -m gcs.replay TLOG --mission MISSION --out OUT.tlog

feeds the tlog's vehicle-side frames (every source but the GCS's own sysid)
through the same GCS core (gcs/station.py) in order, on the log's clock, with
no sockets, and writes the frames the GCS would have sent to OUT.tlog. The
same input gives the same output, byte for byte.

Over UDP (``--to``)::

    python -m gcs.replay TLOG --to udpout:HOST:PORT [--speed K] [--sysids 1,2] [--loop]

plays the vehicle-side frames at their recorded pace (or K times faster),
each recorded sysid from its own UDP socket (gcs/link.py), so a live GCS sees
the vehicles it would see in flight, bad frames included (the sender is read
from the header); its answers are received and counted, not acted on.

A damaged tlog is read as far as it can be: records that do not parse are
skipped by resynchronising on the next plausible record, and the reader says
how much it skipped and where it stopped.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import struct
import sys
import time
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

from gcs.link import Link, UdpOutLink
from gcs.recorder import Recorder
from gcs.station import GroundStation, format_summary
from mission.connection import parse_connection
from mission.model import Mission
from mission.wire import STX_V1, STX_V2, FrameDecoder, Message, frame_length, mavlink

log = logging.getLogger("gcs.replay")

#: A timestamp further than this from the previous good one marks a resync, us.
_MAX_JUMP_US = 24 * 3600 * 1_000_000
#: Supervisor ticks per GCS setpoint period during offline replay.
_TICKS_PER_SETPOINT = 4
#: The component our GCS sends from (gcs/station.py).
_GCS_COMP = mavlink.MAV_COMP_ID_MISSIONPLANNER


@dataclass
class TlogReport:
    """How reading a tlog went."""

    path: str
    records: int = 0
    skipped_bytes: int = 0
    resyncs: int = 0
    size: int = 0
    stopped_at: int | None = None  # byte offset of an unreadable tail, if any
    first_skip_at: int | None = None

    @property
    def complete(self) -> bool:
        return self.skipped_bytes == 0 and self.stopped_at is None

    def message(self) -> str:
        if self.complete:
            return f"{self.path}: {self.records} records, read to the end"
        parts = [f"{self.path}: {self.records} records read"]
        if self.skipped_bytes:
            parts.append(
                f"{self.skipped_bytes} unreadable bytes skipped in {self.resyncs} place(s), "
                f"the first at byte {self.first_skip_at}"
            )
        if self.stopped_at is not None:
            parts.append(
                f"stopped at byte {self.stopped_at} of {self.size}: the last record is cut off"
            )
        return "; ".join(parts)


@dataclass(frozen=True)
class Record:
    usec: int  # Unix time, microseconds
    frame: bytes
    offset: int


def read_tlog(path: str | Path, report: TlogReport | None = None) -> Iterator[Record]:
    """The records of a tlog (8-byte big-endian µs timestamp + one MAVLink frame), in order.

    Never raises on bad content: an unparsable spot is skipped byte by byte
    until a record with a MAVLink start byte and a timestamp near the last
    good one; a cut-off last record ends the iteration. ``report`` is filled in.
    """
    data = Path(path).read_bytes()
    report = report if report is not None else TlogReport(str(path))
    report.size = len(data)
    i = 0
    n = len(data)
    last_usec: int | None = None
    skipping = False
    while i < n:
        record = _record_at(data, i, last_usec)
        if record is None:
            if _cut_off(data, i, last_usec):
                report.stopped_at = i
                break
            if not skipping:
                report.resyncs += 1
                if report.first_skip_at is None:
                    report.first_skip_at = i
            skipping = True
            report.skipped_bytes += 1
            i += 1
            continue
        skipping = False
        usec, length = record
        last_usec = usec
        report.records += 1
        yield Record(usec, data[i + 8 : i + 8 + length], i)
        i += 8 + length


def _record_at(data: bytes, i: int, last_usec: int | None) -> tuple[int, int] | None:
    """(timestamp, frame length) of a plausible, complete record at offset i, else None."""
    if i + 9 > len(data) or data[i + 8] not in (STX_V1, STX_V2):
        return None
    usec = struct.unpack_from(">Q", data, i)[0]
    if last_usec is not None and abs(usec - last_usec) > _MAX_JUMP_US:
        return None
    length = frame_length(data, i + 8)
    if length is None or i + 8 + length > len(data):
        return None
    return usec, length


def _cut_off(data: bytes, i: int, last_usec: int | None) -> bool:
    """Whether offset i starts a record that the end of the file cuts short."""
    rest = len(data) - i
    if rest >= 8 + 280 + 13:
        return False
    if rest < 9:
        return True
    if data[i + 8] not in (STX_V1, STX_V2):
        return False
    usec = struct.unpack_from(">Q", data, i)[0]
    return last_usec is None or abs(usec - last_usec) <= _MAX_JUMP_US


# ---- offline replay ------------------------------------------------------------------------
def replay_offline(
    tlog: str | Path, mission: Mission, out: str | Path | None = None
) -> tuple[dict, TlogReport]:
    """Feed a tlog's vehicle-side frames through the GCS core; write what it sends to ``out``.

    The GCS clock is the log's: seconds since its first record from a mission vehicle
    (a vehicle may first appear minutes into a log; what comes before, other systems'
    frames, is read at that instant, and the GCS waits `gcs.connect_timeout` from
    there, as a live GCS started with its vehicles would). The GCS's
    supervisor ticks once per distinct record time: where the recording GCS
    (the mission's GCS sysid) sent something, at that frame, so the replay
    speaks at the moments the original did and the recorded ACKs follow its
    commands as they followed the original's; otherwise after that time's
    vehicle frames, as a live GCS ticks after what it has just received. Gaps
    in the log get ticks on a grid at the GCS rate. The whole log is played
    even if the flight fails early (a vehicle that never appears is named in
    the summary's ``never_heard``). Returns the GCS summary and the reading
    report.
    """
    report = TlogReport(str(tlog))
    records = read_tlog(tlog, report)
    station = GroundStation(mission, record_received=False)
    decoder = FrameDecoder()
    skipped_own = 0
    ours = {v.sysid for v in mission.vehicles}
    first = None
    for rec in records:
        if _source_sysid(rec.frame) in ours:
            first = rec
            break
        for msg, frame in decoder.feed(rec.frame):  # before any mission vehicle: at 0
            if msg.get_srcSystem() == mission.gcs.sysid:
                skipped_own += 1
            else:
                station.receive(msg, frame, 0.0)
    if first is None:
        return _replay_summary(station, decoder, report, skipped_own), report
    epoch = first.usec / 1e6
    recorder = Recorder(out, epoch) if out is not None else None
    station.recorder = recorder
    period = 1.0 / (mission.gcs.rate * _TICKS_PER_SETPOINT)
    current = 0.0  # time of the records being read
    ticked = False  # whether the GCS has ticked at ``current``
    try:
        for rec in _chain(first, records):
            now = (rec.usec - first.usec) / 1e6
            if now > current:
                if not ticked:
                    station.tick(current)
                t = current + period
                while t < now:  # a gap in the log: time still passes for the GCS
                    station.tick(t)
                    t += period
                current, ticked = now, False
            for msg, frame in decoder.feed(rec.frame):
                if msg.get_srcSystem() == mission.gcs.sysid:
                    skipped_own += 1  # the recording GCS's own frames: its clock
                    if not ticked and _is_our_gcs(rec.frame, mission.gcs.sysid):
                        station.tick(now)
                        ticked = True
                    continue
                # a live GCS records each frame as it arrived (Link.arrived): one read
                # after a control cycle is stamped before the frames sent in it
                station.receive(msg, frame, current, heard=now)
        if not ticked:
            station.tick(current)
    finally:
        station.close()
    return _replay_summary(station, decoder, report, skipped_own), report


def _is_our_gcs(frame: bytes, gcs_sysid: int) -> bool:
    """Whether a frame comes from (gcs_sysid, component 190), as our GCS sends."""
    at = 5 if frame[0] == STX_V2 else 3
    return len(frame) > at + 1 and frame[at] == gcs_sysid and frame[at + 1] == _GCS_COMP


def _chain(first: Record, rest: Iterator[Record]) -> Iterator[Record]:
    yield first
    yield from rest


def _replay_summary(station: GroundStation, decoder: FrameDecoder, report, skipped_own) -> dict:
    summary = station.manager.summary()
    summary["links"] = {"tlog": {**decoder.counters.as_dict(), "sent": 0}}
    summary["tlog"] = {**report.__dict__, "message": report.message()}
    summary["gcs_frames_skipped"] = skipped_own
    fleet = station.manager.fleet
    summary["never_heard"] = [
        f"{s.name} (sysid {s.sysid})" for s in fleet.vehicles.values() if s.heartbeat_at is None
    ]
    summary["mavlink1"] = decoder.counters.mavlink1
    return summary


# ---- UDP replay ------------------------------------------------------------------------------
@dataclass
class UdpReplayStats:
    """What a UDP replay sent, what came back, and how well it kept time (s)."""

    sent: Counter = field(default_factory=Counter)  # per sysid
    answers: Counter = field(default_factory=Counter)  # per (sysid, message type)
    lateness: list[float] = field(default_factory=list)  # actual - scheduled, s

    def as_dict(self) -> dict:
        late = sorted(self.lateness)
        pick = (lambda q: late[min(len(late) - 1, int(q * len(late)))]) if late else (lambda q: 0.0)
        return {
            "sent": {str(k): v for k, v in self.sent.items()},
            "answers": {f"{s}/{t}": n for (s, t), n in sorted(self.answers.items())},
            "pacing_error_mean_ms": 1e3 * sum(late) / len(late) if late else 0.0,
            "pacing_error_p99_ms": 1e3 * pick(0.99),
            "pacing_error_max_ms": 1e3 * (late[-1] if late else 0.0),
        }


def _source_sysid(frame: bytes) -> int | None:
    """The sender's sysid from a frame's header, without decoding (or checking) it."""
    at = 5 if frame[0] == STX_V2 else 3
    return frame[at] if len(frame) > at else None


def vehicle_sysids(tlog: str | Path) -> list[int]:
    """Source sysids of a tlog that are not ground stations (no MAV_TYPE_GCS heartbeat, not 255)."""
    decoder = FrameDecoder()
    seen: set[int] = set()
    gcs: set[int] = {255}
    for rec in read_tlog(tlog):
        for msg, _ in decoder.feed(rec.frame):
            seen.add(msg.get_srcSystem())
            if msg.get_type() == "HEARTBEAT" and msg.type == mavlink.MAV_TYPE_GCS:
                gcs.add(msg.get_srcSystem())
    return sorted(seen - gcs)


async def replay_udp(
    tlog: str | Path,
    to: str,
    *,
    speed: float = 1.0,
    sysids: list[int] | None = None,
    loop_forever: bool = False,
    start: float = 0.0,
    end: float | None = None,
    stop: asyncio.Event | None = None,
) -> tuple[UdpReplayStats, TlogReport]:
    """Play a tlog's vehicle frames to ``to`` (udpout:HOST:PORT), one socket per sysid.

    ``start``/``end`` select a window in seconds from the log's first record;
    ``speed`` K plays K times faster than recorded.
    """
    target = parse_connection(to)
    if target.kind != "udpout":
        raise ValueError(f"--to needs a udpout:HOST:PORT, not {to}")
    if not speed > 0:
        raise ValueError(f"speed must be positive, got {speed}")
    stop = stop or asyncio.Event()
    chosen = set(sysids) if sysids else set(vehicle_sysids(tlog))
    stats = UdpReplayStats()
    report = TlogReport(str(tlog))
    links: dict[int, Link] = {}

    def answered(link: Link, msg: Message, frame: bytes) -> None:
        stats.answers[(msg.get_srcSystem(), msg.get_type())] += 1

    plan: list[tuple[float, int, bytes]] = []
    first_usec: int | None = None
    for rec in read_tlog(tlog, report):
        first_usec = rec.usec if first_usec is None else first_usec
        t = (rec.usec - first_usec) / 1e6
        if t < start or (end is not None and t > end):
            continue
        sysid = _source_sysid(rec.frame)  # from the header: bad frames are played too
        if sysid in chosen:
            plan.append((t - start, sysid, rec.frame))
    try:
        for sysid in sorted({s for _, s, _ in plan}):
            link = UdpOutLink(target, answered)
            await link.open()
            links[sysid] = link
        loop = asyncio.get_running_loop()
        while True:
            t0 = loop.time()
            for t, sysid, frame in plan:
                due = t0 + t / speed
                delay = due - loop.time()
                if delay > 0:
                    await asyncio.sleep(delay)
                if stop.is_set():
                    return stats, report
                stats.lateness.append(loop.time() - due)
                links[sysid].send(sysid, frame)
                stats.sent[sysid] += 1
            if not loop_forever or stop.is_set():
                break
        await asyncio.sleep(0.2)  # last answers
    finally:
        for link in links.values():
            link.close()
    return stats, report


# ---- command line ---------------------------------------------------------------------------
def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m gcs.replay", description=__doc__.split("\n\n")[0])
    p.add_argument("tlog")
    p.add_argument("--mission", help="offline: the mission the GCS flies")
    p.add_argument("--out", help="offline: where to write the frames the GCS would have sent")
    p.add_argument("--summary", help="write the summary as JSON")
    p.add_argument("--to", metavar="URL", help="UDP replay to a live GCS: udpout:HOST:PORT")
    p.add_argument("--speed", type=float, default=1.0, help="UDP: K times the recorded pace")
    p.add_argument("--sysids", help="UDP: comma-separated sysids to play (default: all vehicles)")
    p.add_argument("--loop", action="store_true", help="UDP: play again and again")
    p.add_argument("--from", dest="start", type=float, default=0.0, help="UDP: start at S s")
    p.add_argument("--until", dest="end", type=float, default=None, help="UDP: stop at S s")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="replay %(levelname)s: %(message)s")
    if not Path(args.tlog).is_file():
        print(f"replay: {args.tlog}: no such file", file=sys.stderr)
        return 2
    if args.to:
        return _main_udp(args)
    if not args.mission:
        print("replay: offline replay needs --mission (or give --to for UDP)", file=sys.stderr)
        return 2
    from mission.loader import MissionError, load_mission

    try:
        mission = load_mission(args.mission)
    except MissionError as err:
        print(f"replay: {err}", file=sys.stderr)
        return 2
    summary, report = replay_offline(args.tlog, mission, args.out)
    print(report.message())
    print(format_summary(summary))
    print(
        f"frames: {summary['links']['tlog']['packets']} decoded "
        f"({summary['mavlink1']} MAVLink 1), {summary['gcs_frames_skipped']} from the recording GCS"
    )
    if summary["never_heard"]:
        print(f"never appeared: {', '.join(summary['never_heard'])}")
    if summary.get("other_components"):
        print(f"other components (counted, not used): {summary['other_components']}")
    if args.summary:
        Path(args.summary).write_text(json.dumps(summary, indent=2, default=str))
    return 0 if report.complete else 1


def _main_udp(args) -> int:
    import signal

    sysids = [int(x) for x in args.sysids.split(",")] if args.sysids else None

    async def run():
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        return await replay_udp(
            args.tlog, args.to, speed=args.speed, sysids=sysids, loop_forever=args.loop,
            start=args.start, end=args.end, stop=stop,
        )  # fmt: skip

    started = time.monotonic()
    try:
        stats, report = asyncio.run(run())
    except ValueError as err:
        print(f"replay: {err}", file=sys.stderr)
        return 2
    result = stats.as_dict()
    print(report.message())
    print(f"played {sum(stats.sent.values())} frames in {time.monotonic() - started:.1f} s: "
          f"pacing error mean {result['pacing_error_mean_ms']:.2f} ms, "
          f"p99 {result['pacing_error_p99_ms']:.2f} ms")  # fmt: skip
    print(f"answers: {result['answers']}")
    if args.summary:
        Path(args.summary).write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
