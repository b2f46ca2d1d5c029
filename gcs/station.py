"""The ground station put together: the I/O-free core, and the live asyncio runner around it.

``GroundStation`` is the core: decoded messages in, encoded MAVLink 2 frames
out (from the GCS's sysid, component 190), everything in and out recorded to
the tlog. It is what the live runner, the offline runner (flights/run.py)
and offline replay (gcs/replay.py) all drive, each with its own clock.

``run_live`` opens the links, feeds the core on the wall clock x speedup,
prints a status block about once a second, and on a stop request (SIGINT,
SIGTERM) leaves every vehicle holding before it returns the summary.
"""

from __future__ import annotations

import asyncio
import logging
import sys
import time
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import TextIO

from gcs.clock import WallClock
from gcs.commands import Outgoing
from gcs.console import Console
from gcs.forward import Forwarder
from gcs.link import Link, make_link
from gcs.manager import BROADCAST, Manager, OperatorError, Phase
from gcs.recorder import CycleCsv, Recorder
from gcs.web import WebView
from mission.model import Mission
from mission.timing import Histogram
from mission.wire import FrameEncoder, Message, Signing, mavlink

log = logging.getLogger("gcs.station")

#: Supervisor ticks per setpoint period.
TICKS_PER_SETPOINT = 4
#: Wall seconds given to the vehicles to confirm their hold mode on shutdown.
SHUTDOWN_GRACE = 3.0


class GroundStation:
    """The GCS core: manager, encoder and recorder, with no I/O of its own."""

    def __init__(
        self,
        mission: Mission,
        recorder: Recorder | None = None,
        csv_path: str | Path | None = None,
        *,
        record_received: bool = True,
        signing: Signing | None = None,
    ) -> None:
        self.mission = mission
        self.manager = Manager(mission)
        self.encoder = FrameEncoder(mission.gcs.sysid, mavlink.MAV_COMP_ID_MISSIONPLANNER, signing)
        self.recorder = recorder
        self.record_received = record_received
        names = {v.sysid: (v.name, v.role) for v in mission.vehicles}
        self.csv = CycleCsv(csv_path, names) if csv_path is not None else None
        #: Wall time of each control cycle: from the leader's position received to every
        #: follower's setpoint encoded (20 µs bins to 0.5 s).
        self.cycle_times = Histogram(20e-6, 25_000)

    @property
    def done(self) -> bool:
        return self.manager.phase in (Phase.DONE, Phase.FAILED)

    def receive(
        self, msg: Message, frame: bytes, now: float, heard: float | None = None
    ) -> list[tuple[int, bytes]]:
        """A frame read at GCS time ``now`` that arrived at ``heard`` (if earlier: it waited
        in the OS's queue, and is recorded as heard then, so the tlog says when each
        datagram came); returns (sysid, frame) to send."""
        started = time.perf_counter()
        if self.recorder is not None and self.record_received:
            self.recorder.write(frame, now if heard is None else heard)
        cycles = self.manager.cycles
        out = self._encode(self.manager.on_message(msg, now, heard), now)
        if self.manager.cycles > cycles:
            if self.csv is not None:
                self.csv.write(self.manager.cycle)
            self.cycle_times.add(time.perf_counter() - started)
        return out

    def tick(self, now: float) -> list[tuple[int, bytes]]:
        return self._encode(self.manager.tick(now), now)

    def operate(self, action: str, sysid: int | None, now: float, source: str) -> str:
        """The operator's control (Manager.operate) from ``source`` (``web``, ``console``):
        logged, and recorded in the tlog as a STATUSTEXT from the GCS, taken or refused.
        Returns the answer; raises OperatorError when it cannot be taken."""
        what = f"{action} {sysid}" if sysid is not None else action
        if sysid is None and action in ("hold", "land"):
            what += " all"
        try:
            answer = self.manager.operate(action, sysid, now)
        except OperatorError as err:
            log.warning("operator (%s): %s refused: %s", source, what, err)
            self._note(f"operator: {what} refused", now)
            raise
        log.warning("operator (%s): %s -> %s", source, what, answer)
        self._note(f"operator: {what}", now)
        return answer

    def _note(self, text: str, now: float) -> None:
        """A STATUSTEXT from the GCS in the tlog (not sent: it is the record's)."""
        if self.recorder is not None:
            msg = mavlink.MAVLink_statustext_message(
                mavlink.MAV_SEVERITY_NOTICE, text[:50].encode()
            )
            self.recorder.write(self.encoder.encode(msg), now)

    def shutdown(self, now: float) -> list[tuple[int, bytes]]:
        return self._encode(self.manager.shutdown(now), now)

    def _encode(self, outgoing: Iterable[Outgoing], now: float) -> list[tuple[int, bytes]]:
        out = []
        for sysid, msg in outgoing:
            frame = self.encoder.encode(msg)
            if self.recorder is not None:
                self.recorder.write(frame, now)
            out.append((sysid, frame))
        return out

    def close(self) -> None:
        if self.recorder is not None:
            self.recorder.close()
        if self.csv is not None:
            self.csv.close()


async def run_live(
    mission: Mission,
    *,
    links: Sequence[str] | None = None,
    tlog: str | Path | None = None,
    csv_path: str | Path | None = None,
    speedup: float = 1.0,
    stop: asyncio.Event | None = None,
    status: TextIO | None = sys.stdout,
    progress: bool = False,
    commands: asyncio.Queue[str] | None = None,
    signing_key: bytes | None = None,
    forward: Sequence[str] = (),
    forward_commands: bool = False,
    web: tuple[str, int] | None = None,
    web_token: str | None = None,
    web_tiles: Path | None = None,
    web_any_port: bool = False,
) -> dict:
    """Fly ``mission`` over real links until it is done or ``stop`` is set; returns the summary.

    ``links`` replaces every link of the mission (its ``gcs.links`` and the
    vehicles' own connections). ``status`` gets the status block about once a
    second, or with ``progress`` a single progress line (phase, flight time,
    segment, worst slot error). Lines put in ``commands`` are operator commands
    (gcs/console.py), run between ticks. With ``signing_key`` everything sent is
    signed and only correctly signed new frames are heard (mission.wire.Signing); the
    summary's ``signing`` counts what was refused. ``forward`` links relay the vehicles'
    traffic to other ground software, read-only unless ``forward_commands``
    (gcs/forward.py); the summary's ``forward`` counts what went each way. ``web``
    (host, port) serves the operator's view there (gcs/web.py; ``web_any_port``: another
    port if that one is taken), with ``web_token`` and the map tiles in ``web_tiles``.
    """
    stop = stop or asyncio.Event()
    clock = WallClock(speedup)
    recorder = Recorder(tlog, clock.epoch) if tlog is not None else None
    signing = Signing(signing_key) if signing_key is not None else None
    core = GroundStation(mission, recorder, csv_path, signing=signing)
    routes: dict[int, Link] = {}
    opened: list[Link] = []
    view: WebView | None = None

    def send(frames: list[tuple[int, bytes]]) -> None:
        for sysid, frame in frames:
            if sysid == BROADCAST:  # once on every link a mission vehicle was heard on
                for link in set(routes.values()):
                    link.broadcast(frame)
                continue
            link = routes.get(sysid)
            if link is not None:
                link.send(sysid, frame)

    def to_vehicle(sysid: int, frame: bytes) -> bool:
        link = routes.get(sysid)
        return link is not None and link.send(sysid, frame)

    forwarder = Forwarder(
        forward, core.manager.fleet.vehicles, to_vehicle, commands=forward_commands,
        record=None if recorder is None else lambda frame: recorder.write(frame, clock.now()),
    )  # fmt: skip

    def on_message(link: Link, msg: Message, frame: bytes) -> None:
        routes.setdefault(msg.get_srcSystem(), link)
        arrived = link.arrived
        send(core.receive(msg, frame, clock.now(), None if arrived is None else clock.at(arrived)))
        if forward:
            forwarder.relay(msg, frame)

    names = list(links) if links else [*mission.gcs.links, *_vehicle_links(mission)]
    try:
        for name in dict.fromkeys(names):
            link = make_link(name, on_message, signing)
            await link.open()
            opened.append(link)
            log.info("listening on %s", link.name)
        await forwarder.open()
        if web is not None:
            view = WebView(
                core, clock.now, lambda: {k.name: k.counters(max_age=1.0) for k in opened},
                *web, token=web_token, tiles=web_tiles,
            )  # fmt: skip
            try:
                url = await view.start()
            except OSError as err:
                if not web_any_port:
                    raise
                log.warning("web view: %s:%d is taken (%s); another port", *web, err.strerror)
                view.port = 0
                url = await view.start()
            log.info("web view: %s", url)
            print(f"web view: {url}", flush=True)  # for the operator, even with --quiet
        period = 1.0 / (mission.gcs.rate * TICKS_PER_SETPOINT)
        next_status = 0.0
        loop = asyncio.get_running_loop()
        console = Console(
            opened, stop, core.manager.request_reboot,
            lambda action, sysid: core.operate(action, sysid, clock.now(), "console"),
        )  # fmt: skip
        while not core.done and not stop.is_set():
            while commands is not None and not commands.empty():
                console.handle(commands.get_nowait())
            send(core.tick(clock.now()))
            if loop.time() >= next_status:  # once a wall second
                next_status = loop.time() + 1.0
                if recorder is not None:
                    recorder.flush()
                if status is not None:
                    lines = core.manager.status(clock.now())
                    print(lines[0] if progress else "\n".join(lines), file=status, flush=True)
            await asyncio.sleep(clock.wall_delay(period))
        if not core.done:
            send(core.shutdown(clock.now()))
            deadline = loop.time() + SHUTDOWN_GRACE
            while not core.done and loop.time() < deadline:
                await asyncio.sleep(clock.wall_delay(period))
                send(core.tick(clock.now()))
    finally:
        for link in opened:
            link.close()
        forwarder.close()
        if view is not None:
            view.close()
        core.close()
    summary = core.manager.summary()
    summary["cycle"] = core.cycle_times.as_dict()
    summary["links"] = {link.name: link.counters() for link in opened}
    if signing is not None:
        summary["signing"] = {
            key: sum(getattr(link.stats.rx, key) for link in opened)
            for key in ("packets", "unsigned", "bad_signature", "replayed", "stale_timestamp")
        }
    if forward:
        summary["forward"] = forwarder.summary()
    if view is not None:
        summary["web"] = view.summary()
    if status is not None:
        print(format_summary(summary), file=status, flush=True)
    return summary


def _vehicle_links(mission: Mission) -> list[str]:
    return [v.connection for v in mission.vehicles if v.connection is not None]


def format_summary(summary: dict) -> str:
    """The end-of-flight summary as text: time to form, errors per phase, separation, counters."""
    f = summary.get("formation", {})
    lines = [f"== summary: {summary.get('phase')} ({summary.get('end_reason')})"]
    ttf = f.get("time_to_form")
    lines.append(f"time to form: {ttf:.1f} s" if ttf is not None else "time to form: not formed")
    for p in f.get("phases", []):
        rms, peak = p["rms"], p["peak"]
        txt = f"rms {rms:.3f} m  peak {peak:.3f} m" if rms is not None else "(before formed)"
        lines.append(f"  {p['start']:5.1f}-{p['end']:5.1f} s  {p['label']:<20} {txt}")
    sep = f.get("min_separation")
    if sep:
        lines.append(
            f"minimum separation: {sep['distance']:.2f} m at {sep['t']:.1f} s "
            f"({sep['between'][0]} - {sep['between'][1]})"
        )
    for name, c in summary.get("links", {}).items():
        lines.append(
            f"link {name}: {c['packets']} packets in, {c['sent']} out, dropped {c['dropped']} "
            f"(bad crc {c['bad_crc']}, unknown id {c['unknown_id']}, truncated {c['truncated']}, "
            f"rejected {c['rejected']}), garbage bytes {c['garbage_bytes']}"
            + (f", {c['os_dropped']} datagrams dropped unread" if c.get("os_dropped") else "")
        )
    for name, c in summary.get("forward", {}).items():
        lines.append(
            f"forward {name}: {c['out']} frames out; heard {c['heard']}, relayed "
            f"{c['relayed']} to vehicles, dropped {c['dropped']} (read-only)"
        )
    if summary.get("lost"):
        lines.append(f"lost during the formation: {', '.join(summary['lost'])}")
    if summary.get("strangers"):
        lines.append(f"systems not in the mission: {summary['strangers']}")
    return "\n".join(lines)
