"""The operator's web view, served by the GCS itself: ``python -m gcs MISSION --web HOST:PORT``.

One page (gcs/static/view.html: no build step, no library, nothing fetched from
elsewhere) at ``http://HOST:PORT/``; its state (gcs/snapshot.py) pushed over a
WebSocket at ``/ws`` ``RATE`` times a second; the operator's controls sent back on
it (``{"action": "hold", "sysid": 3}``) and taken by ``GroundStation.operate`` — the
same manager paths as the failsafes — each answered, logged and recorded in the tlog.
With ``tiles`` (a folder of ``{z}/{x}/{y}.png`` web-map tiles the user supplies) the
page draws them under the map at the mission's reference; nothing else is served.

Bound to the loopback address unless asked otherwise; bound elsewhere, every request
must carry ``?token=...`` (one is made up when none is given, and is in the URL
printed). A WebSocket opened by a page from anywhere else (its Origin is not this
server) is refused, so a site open in the operator's browser cannot fly the fleet.
Everything runs on the GCS's own event loop; the cost of each state is measured
(``summary``) and bench/web_cost.py puts it against the control loop's.
"""

from __future__ import annotations

import asyncio
import ipaddress
import json
import logging
import secrets
import time
from collections.abc import Callable
from http import HTTPStatus
from pathlib import Path
from typing import TYPE_CHECKING, Any
from urllib.parse import parse_qs, urlsplit

from websockets.asyncio.server import Server, ServerConnection, broadcast, serve
from websockets.datastructures import Headers
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Request, Response

from gcs.manager import OperatorError
from gcs.snapshot import Snapshots

if TYPE_CHECKING:
    from gcs.station import GroundStation

log = logging.getLogger("gcs.web")

PAGE = Path(__file__).resolve().parent / "static" / "view.html"
#: States pushed per second.
RATE = 5.0
#: Where the web view listens in scripts/fly and scripts/demo unless told otherwise.
DEFAULT_ADDRESS = "127.0.0.1:8080"


class WebAddressError(ValueError):
    """A ``--web`` address that is not HOST:PORT."""


def parse_address(text: str) -> tuple[str, int]:
    """``HOST:PORT`` (``[::1]:8080`` for IPv6; port 0: any free port) as (host, port)."""
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or int(port) > 65535:
        raise WebAddressError(f"--web {text!r}: must be HOST:PORT, e.g. {DEFAULT_ADDRESS}")
    return host.strip("[]"), int(port)


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class WebView:
    """The page, its WebSocket and the operator's controls for one flight.

    ``now()`` is the GCS clock; ``links()`` gives each link's counters by name.
    """

    def __init__(
        self,
        core: GroundStation,
        now: Callable[[], float],
        links: Callable[[], dict[str, dict[str, int]]],
        host: str,
        port: int,
        *,
        token: str | None = None,
        tiles: Path | None = None,
        rate: float = RATE,
    ) -> None:
        self.core = core
        self.now = now
        self.links = links
        self.host, self.port = host, port
        self.token = token if token or is_loopback(host) else secrets.token_urlsafe(16)
        self.tiles = tiles
        self.rate = rate
        self.snapshots = Snapshots(core.manager)
        self.clients: set[ServerConnection] = set()
        self._server: Server | None = None
        self._task: asyncio.Task | None = None
        self._page = PAGE.read_bytes()
        self._sent_path: int | None = None  # the path version the pages have
        #: Counters: states built and the time they took (s), frames pushed, controls
        #: taken and refused, tiles served.
        self.states = 0
        self.state_time = 0.0
        self.state_max = 0.0
        self.pushed = 0
        self.controls = 0
        self.refused = 0
        self.tiles_served = 0

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/" + (f"?token={self.token}" if self.token else "")

    async def start(self) -> str:
        """Listen; returns the page's URL (with the port the OS gave for port 0)."""
        self._server = await serve(
            self._client, self.host, self.port, process_request=self._http,
            compression=None, max_size=4096,
        )  # fmt: skip
        self.port = self._server.sockets[0].getsockname()[1]
        self._task = asyncio.get_running_loop().create_task(self._push())
        return self.url

    def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
        if self._server is not None:
            self._server.close()

    def summary(self) -> dict[str, Any]:
        mean = self.state_time / self.states if self.states else 0.0
        return {
            "url": self.url.split("?")[0],
            "states": self.states,
            "state_ms_mean": round(mean * 1e3, 3),
            "state_ms_max": round(self.state_max * 1e3, 3),
            "pushed": self.pushed,
            "controls": self.controls,
            "refused": self.refused,
            "tiles_served": self.tiles_served,
        }

    # ---- HTTP ----------------------------------------------------------------------------
    def _http(self, connection: ServerConnection, request: Request) -> Response | None:
        url = urlsplit(request.path)
        if self.token:
            given = parse_qs(url.query).get("token", [""])[0]
            if not secrets.compare_digest(given.encode(), self.token.encode()):
                return connection.respond(HTTPStatus.FORBIDDEN, "a token is needed: ?token=\n")
        elif request.headers.get("Host") not in self._loopback_hosts():
            # no token on the loopback address: a page whose own name was made to point
            # here (DNS rebinding) must not get in, so only our own names are served
            self.refused += 1
            return connection.respond(HTTPStatus.FORBIDDEN, "not this server's name\n")
        if url.path == "/ws":
            # a page from elsewhere open in the operator's browser must not reach the
            # controls (cross-site WebSocket hijacking): a browser's Origin must be ours
            origin = request.headers.get("Origin")
            if origin is not None and urlsplit(origin).netloc != request.headers.get("Host"):
                self.refused += 1
                log.warning("web view: a WebSocket from %s refused (not this page)", origin)
                return connection.respond(HTTPStatus.FORBIDDEN, "cross-origin: refused\n")
            return None  # the WebSocket handshake goes on
        if url.path in ("/", "/index.html"):
            return _response(HTTPStatus.OK, "text/html; charset=utf-8", self._page)
        if url.path.startswith("/tiles/") and self.tiles is not None:
            return self._tile(connection, url.path.removeprefix("/tiles/"))
        return connection.respond(HTTPStatus.NOT_FOUND, "not found\n")

    def _loopback_hosts(self) -> set[str]:
        """The Host headers a browser sends for this loopback server."""
        names = {"localhost", "127.0.0.1", "[::1]", f"[{self.host}]", self.host}
        return {f"{name}:{self.port}" for name in names}

    def _tile(self, connection: ServerConnection, name: str) -> Response:
        parts = name.removesuffix(".png").split("/")
        if len(parts) != 3 or not all(p.isdigit() for p in parts) or not name.endswith(".png"):
            return connection.respond(HTTPStatus.NOT_FOUND, "tiles are /tiles/Z/X/Y.png\n")
        assert self.tiles is not None
        path = self.tiles.joinpath(*parts[:2], parts[2] + ".png")
        if not path.is_file():
            return connection.respond(HTTPStatus.NOT_FOUND, "no such tile\n")
        self.tiles_served += 1
        return _response(HTTPStatus.OK, "image/png", path.read_bytes())

    # ---- the WebSocket -------------------------------------------------------------------
    async def _client(self, ws: ServerConnection) -> None:
        hello = self.snapshots.hello(self.now())
        hello.update(tiles=self.tiles is not None, rate=self.rate)
        await ws.send(json.dumps(hello, allow_nan=False))
        self.clients.add(ws)
        try:
            async for text in ws:
                await ws.send(json.dumps(self._control(text)))
        except ConnectionClosed:
            pass
        finally:
            self.clients.discard(ws)

    def _control(self, text: str | bytes) -> dict[str, Any]:
        """One control from the page: ``{"action": ..., "sysid": N or null}``."""
        try:
            request = json.loads(text)
            action = request["action"]
            sysid = request.get("sysid")
            if not isinstance(action, str) or not (sysid is None or isinstance(sysid, int)):
                raise TypeError
        except (ValueError, KeyError, TypeError, AttributeError):
            self.refused += 1
            return {"type": "reply", "ok": False, "text": "not a control"}
        now = self.now()
        try:
            answer = self.core.operate(action, sysid, now, "web")
        except OperatorError as err:
            self.refused += 1
            return {"type": "reply", "ok": False, "text": str(err), "t": now}
        self.controls += 1
        return {"type": "reply", "ok": True, "text": answer, "t": now}

    async def _push(self) -> None:
        """The state to every page, ``rate`` times a second; a state that fails to build
        is logged (once) and skipped, never the end of the view or of the flight."""
        period = 1.0 / self.rate
        failed = False
        while True:
            await asyncio.sleep(period)
            try:
                self.push()
            except Exception:
                if not failed:
                    log.exception("web view: a state failed; the view goes on")
                failed = True

    def push(self) -> None:
        """One state to every page open; with none, only the recent past is kept (for a
        page opened later)."""
        if not self.clients:
            self.snapshots.sample(self.now())
            return
        t0 = time.perf_counter()
        state = self.snapshots.state(self.now(), self.links())
        if state["path_version"] != self._sent_path:
            state["path"] = self.snapshots.path()
            self._sent_path = state["path_version"]
        broadcast(self.clients, json.dumps(state, allow_nan=False))
        spent = time.perf_counter() - t0
        self.states += 1
        self.state_time += spent
        self.state_max = max(self.state_max, spent)
        self.pushed += len(self.clients)


def _response(status: HTTPStatus, kind: str, body: bytes) -> Response:
    headers = Headers([("Content-Type", kind), ("Content-Length", str(len(body))),
                       ("Cache-Control", "no-store")])  # fmt: skip
    return Response(status.value, status.phrase, headers, body)
