"""The operator's web view (gcs/web.py, gcs/static/view.html) in a real headless Chromium.

Debian's ``chromium`` (``/usr/bin/chromium``, or $CHROMIUM), driven by Playwright
(pointed at it: Playwright's own browser download cannot work here; .ci/run installs
the package when missing). During a live flight of the paper mission over loopback
UDP: the page loads and shows the five vehicles; their drawn positions move and agree
with the telemetry in the GCS's tlog (read independently, flights/tlog_figures.py);
clicking "Hold all" (confirmed) makes every vehicle hold, seen in the tlog's
positions; "Abort to hold" ends the flight. The screenshot is kept in the run folder.
Also without a browser: the page, the token, the tiles and refusals over HTTP and
WebSocket.
"""

from __future__ import annotations

import asyncio
import json
import os
import shutil
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from conftest import GcsProcess, start_sim
from pace import live, stretch

from flights.tlog_figures import _offset, interp, read_tlog
from gcs.replay import read_tlog as read_records
from mission.wire import FrameDecoder

ROOT = Path(__file__).resolve().parent.parent
PAPER = ROOT / "mission" / "paper_table3.yaml"
SPEEDUP = live(2.0)
CHROMIUM = os.environ.get("CHROMIUM") or shutil.which("chromium") or "/usr/bin/chromium"
#: As the machine's notes say: no background networking on a closed network.
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update",
                 "--disable-sync"]  # fmt: skip


def browser(p):
    if not Path(CHROMIUM).exists():
        pytest.skip(f"no Chromium at {CHROMIUM} (Debian's chromium package; .ci/run installs it)")
    return p.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS)


def statustext_times(tlog: Path) -> dict[str, float]:
    """Each STATUSTEXT the GCS recorded: its text and its Unix time, s."""
    decoder, out = FrameDecoder(), {}
    for rec in read_records(tlog):
        for msg, _ in decoder.feed(rec.frame):
            if msg.get_type() == "STATUSTEXT" and msg.get_srcSystem() == 255:
                out[msg.text] = rec.usec / 1e6
    return out


@pytest.mark.timeout(240)
def test_the_view_in_chromium_shows_the_fleet_as_flown_and_holds_it(tmp_path):
    playwright = pytest.importorskip("playwright.sync_api")
    tlog, summary = tmp_path / "gcs.tlog", tmp_path / "summary.json"
    gcs = GcsProcess(PAPER, "--speedup", f"{SPEEDUP:g}", "--quiet", "--tlog", str(tlog),
                     "--summary", str(summary), "--web", "127.0.0.1:0")  # fmt: skip
    url = gcs.wait_for(r"web view: (http://127\.0\.0\.1:\d+/)").group(1)
    sim = start_sim("--mission", str(PAPER), "--connect", f"udpout:127.0.0.1:{gcs.port}",
                    "--speedup", f"{SPEEDUP:g}", "--estimate-delay", "2")  # fmt: skip
    samples = []
    try:
        gcs.wait_for("phase formation", timeout=120)
        with playwright.sync_playwright() as p:
            b = browser(p)
            page = b.new_page(viewport={"width": 1400, "height": 800})
            page.on("dialog", lambda dialog: dialog.accept())  # each control asks first
            page.goto(url)
            page.wait_for_function(
                "() => Object.keys(window.formationView.drawn).length === 5", timeout=20000
            )
            rows = page.locator("#vehicles tbody tr")
            assert rows.count() == 5
            for _ in range(4):  # the drawing over 6 s of flight
                page.wait_for_timeout(1000 * 2.0 / SPEEDUP)
                samples.append(
                    page.evaluate("() => JSON.parse(JSON.stringify(window.formationView))")
                )
            states = [r.inner_text() for r in page.locator("#vehicles [data-k=state]").all()]
            assert states == ["leading"] + ["in formation"] * 4, states
            page.screenshot(path=str(tmp_path / "web_view.png"))
            page.click("#hold-all")
            page.wait_for_function("() => window.formationView.replies.length >= 1")
            page.wait_for_timeout(1000 * 5.0 / SPEEDUP)  # 5 s holding
            page.wait_for_function("() => window.formationView.state.paused === true")
            held_states = [r.inner_text() for r in page.locator("#vehicles [data-k=state]").all()]
            page.screenshot(path=str(tmp_path / "web_view_holding.png"))
            page.click("#abort")
            page.wait_for_function("() => window.formationView.replies.length >= 2")
            replies = page.evaluate("() => window.formationView.replies")
            b.close()
        _, err = gcs.proc.communicate(timeout=stretch(90))
        gcs.lines.append(err)
    finally:
        gcs.proc.kill()
        sim.terminate()
        sim.communicate(timeout=stretch(10))
    log = "".join(gcs.lines)
    result = json.loads(summary.read_text())
    assert result["phase"] == "done" and result["end_reason"] == "operator: abort to hold", log[
        -2000:
    ]
    assert [r["text"] for r in replies] == [
        "every vehicle holds (zero velocity); resume flies the formation on",
        "every vehicle to its hold mode; the flight ends",
    ]
    assert held_states == ["holding (operator)"] * 5
    assert result["web"]["controls"] == 2 and result["web"]["states"] > 10

    # the telemetry, from the tlog alone: each vehicle's track in the common frame
    sysids = [1, 2, 3, 4, 5]
    record = read_tlog(tlog, sysids, sysids[1:])
    texts = statustext_times(tlog)
    epoch = texts["operator: hold all"] - replies[0]["t"]  # Unix time = epoch + GCS time
    ref = record.tracks[1].origin

    def where(sysid: int, gcs_t: float) -> np.ndarray:
        tr = record.tracks[sysid]
        t = epoch + gcs_t - record.t0
        return (interp(np.array([t]), tr.t, tr.pos)[0] + _offset(ref, tr.origin))[:2]

    for sample in samples:
        for sysid in sysids:
            d = sample["drawn"][str(sysid)]
            # drawn where the page's own transform puts that position ...
            tf = sample["transform"]
            assert d["x"] == pytest.approx(tf["cx"] + (d["e"] - tf["e0"]) * tf["k"], abs=1.0)
            assert d["y"] == pytest.approx(tf["cy"] - (d["n"] - tf["n0"]) * tf["k"], abs=1.0)
            # ... which is where the vehicle was then (its newest report: <= 0.1 s old)
            assert np.hypot(*(where(sysid, d["t"]) - [d["n"], d["e"]])) < 0.4, (sysid, d)
    first, last = samples[0]["drawn"], samples[-1]["drawn"]
    for sysid in sysids:  # moving with the leader: 6 s at 1.5 m/s and more
        moved = np.hypot(last[str(sysid)]["n"] - first[str(sysid)]["n"],
                         last[str(sysid)]["e"] - first[str(sysid)]["e"])  # fmt: skip
        assert moved > 6.0, (sysid, moved)
    # "Hold all": every vehicle still from 2.5 s after the click to the abort
    hold = texts["operator: hold all"] - record.t0
    abort = texts["operator: abort"] - record.t0
    for sysid in sysids:
        tr = record.tracks[sysid]
        window = (tr.t > hold + 2.5) & (tr.t < abort)
        assert window.sum() > 20
        speeds = np.hypot(tr.vel[window, 0], tr.vel[window, 1])
        assert speeds.max() < 0.2, (sysid, speeds.max())
    assert (tmp_path / "web_view.png").stat().st_size > 10_000


def test_the_page_the_token_and_the_tiles_over_http(tmp_path):
    """Bound elsewhere than the loopback a token is required on the page, the WebSocket
    and the tiles; tiles come only from the folder given; a WebSocket from another site's
    page is refused; a malformed control is refused."""
    tiles = tmp_path / "tiles" / "17" / "68629"
    tiles.mkdir(parents=True)
    (tiles / "45860.png").write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(64))
    gcs = GcsProcess(PAPER, "--web", "0.0.0.0:0", "--web-tiles", str(tmp_path / "tiles"),
                     "--quiet")  # fmt: skip
    try:
        url = gcs.wait_for(r"web view: (http://0\.0\.0\.0:\d+/\?token=\S+)").group(1)
        base, token = url.replace("0.0.0.0", "127.0.0.1").split("?token=")

        def get(path: str) -> tuple[int, bytes]:
            try:
                with urllib.request.urlopen(base + path, timeout=5) as r:
                    return r.status, r.read()
            except urllib.error.HTTPError as err:
                return err.code, b""

        assert get("")[0] == 403
        status, page = get(f"?token={token}")
        assert status == 200 and b"formation-gcs" in page
        assert get(f"tiles/17/68629/45860.png?token={token}")[0] == 200
        assert get(f"tiles/17/68629/1.png?token={token}")[0] == 404
        assert get(f"tiles/../../etc/passwd?token={token}")[0] == 404
        assert get("tiles/17/68629/45860.png")[0] == 403

        async def talk() -> list[dict]:
            from websockets.asyncio.client import connect
            from websockets.exceptions import InvalidStatus

            ws_url = base.replace("http", "ws") + "ws"
            with pytest.raises(InvalidStatus):
                async with connect(ws_url):
                    pass
            with pytest.raises(InvalidStatus):  # a page from elsewhere, even with the token
                async with connect(f"{ws_url}?token={token}", origin="http://evil.example"):
                    pass
            async with connect(f"{ws_url}?token={token}") as ws:
                hello = json.loads(await ws.recv())
                await ws.send("not json")
                await ws.send(json.dumps({"action": "hold", "sysid": 42}))
                replies = []
                while len(replies) < 2:
                    msg = json.loads(await ws.recv())
                    if msg["type"] == "reply":
                        replies.append(msg)
                return [hello, *replies]

        hello, bad, unknown = asyncio.run(talk())
        assert hello["type"] == "hello" and hello["tiles"] is True and len(hello["vehicles"]) == 5
        assert not bad["ok"] and bad["text"] == "not a control"
        assert not unknown["ok"] and unknown["text"] == "hold: sysid 42 is not a mission vehicle"
    finally:
        gcs.proc.kill()
        gcs.proc.communicate(timeout=10)


def test_on_the_loopback_only_its_own_names_are_served():
    """No token on 127.0.0.1: a page whose own name was pointed here (DNS rebinding) sends
    its own name as Host and is refused; the server's names are served."""
    gcs = GcsProcess(PAPER, "--web", "127.0.0.1:0", "--quiet")
    try:
        port = int(gcs.wait_for(r"web view: http://127\.0\.0\.1:(\d+)/").group(1))
        for host, status in ((f"127.0.0.1:{port}", 200), (f"localhost:{port}", 200),
                             (f"evil.example:{port}", 403)):  # fmt: skip
            request = urllib.request.Request(f"http://127.0.0.1:{port}/", headers={"Host": host})
            try:
                with urllib.request.urlopen(request, timeout=5) as r:
                    got = r.status
            except urllib.error.HTTPError as err:
                got = err.code
            assert got == status, (host, got)
    finally:
        gcs.proc.kill()
        gcs.proc.communicate(timeout=10)
