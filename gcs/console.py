"""The operator's console: one command per line on the GCS's standard input.

Commands (each is logged, with the answer):

* ``move SYSID`` — a vehicle restarted on a new address: pin SYSID to the
  address it was last claimed from (gcs/link.py never moves a pin by itself);
* ``claims`` — which pinned sysids are claimed from another address, and where;
* ``reboot SYSID`` — restart a disarmed vehicle's autopilot (MAV_CMD_PREFLIGHT_
  REBOOT_SHUTDOWN, sent once; its answer is logged);
* ``hold [SYSID]``, ``land [SYSID]``, ``resume``, ``abort`` — the operator's
  controls, as the web view's buttons (gcs/manager.py ``operate``): hold the
  whole formation or one follower, land one vehicle or all, fly on after a hold,
  end the flight with every vehicle in its hold mode;
* ``stop`` — end the flight as Ctrl-C does: every vehicle left holding;
* ``help``.

No I/O here beyond the links' own ``move`` and the manager's outbox: ``handle``
takes a line and returns the answer; gcs/__main__.py feeds it standard input.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable, Sequence

from gcs.link import Link, UdpInLink
from gcs.manager import OPERATOR_ACTIONS, OperatorError

log = logging.getLogger("gcs.console")

HELP = (
    "commands: hold [SYSID] | land [SYSID] | resume | abort | move SYSID | claims | "
    "reboot SYSID | stop | help"
)


class Console:
    """Operator commands for the links of one flight and its stop event."""

    def __init__(
        self,
        links: Sequence[Link],
        stop: asyncio.Event,
        reboot: Callable[[int], str] | None = None,
        operate: Callable[[str, int | None], str] | None = None,
    ) -> None:
        """``reboot(sysid)`` asks the manager to restart a vehicle, ``operate(action,
        sysid)`` takes an operator control (raising OperatorError); None: no such
        commands."""
        self.links = links
        self.stop = stop
        self.reboot = reboot
        self.operate = operate

    def handle(self, line: str) -> str:
        """Run one command line; returns the answer (also logged)."""
        words = line.split()
        if not words:
            return ""
        log.warning("operator: %s", " ".join(words))
        try:
            answer = self._run(words[0].lower(), words[1:])
        except Exception as err:  # an operator's command must never take the GCS down
            log.exception("operator: %s failed", words[0])
            answer = f"{words[0]} failed: {type(err).__name__}: {err}"
        log.warning("operator: -> %s", answer)
        return answer

    def _run(self, command: str, args: list[str]) -> str:
        if command == "help":
            return HELP
        if command == "stop" and not args:
            self.stop.set()
            return "stopping: every vehicle left holding"
        if command == "claims" and not args:
            claims = [
                f"sysid {sysid} claimed from {host}:{port} on {link.name}"
                for link in self._udpin()
                for sysid, (host, port) in sorted(link.claims().items())
            ]
            return "; ".join(claims) if claims else "no claims"
        if command == "move" and len(args) == 1:
            if not args[0].isdigit():
                return f"move: {args[0]!r} is not a sysid (1-255)"
            sysid = int(args[0])
            for link in self._udpin():
                if sysid in link.claims():
                    host, port = link.move(sysid)
                    return f"sysid {sysid} moved to {host}:{port} on {link.name}"
            return f"move: nobody else claims sysid {sysid}"
        if command in OPERATOR_ACTIONS and self.operate is not None and len(args) <= 1:
            if args and not args[0].isdigit():
                return f"{command}: {args[0]!r} is not a sysid (1-255)"
            try:
                return self.operate(command, int(args[0]) if args else None)
            except OperatorError as err:
                return str(err)
        if command == "reboot" and self.reboot is not None and len(args) == 1:
            if not args[0].isdigit():
                return f"reboot: {args[0]!r} is not a sysid (1-255)"
            return self.reboot(int(args[0]))
        return f"unknown command {' '.join([command, *args])!r}; {HELP}"

    def _udpin(self) -> list[UdpInLink]:
        return [link for link in self.links if isinstance(link, UdpInLink)]
