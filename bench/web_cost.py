"""Benchmark: what the operator's web view costs the GCS's control loop (prints figures).

The GCS core of bench/gcs_loop.py (a leader and 49 followers, 50 vehicles; every
vehicle's LOCAL_POSITION_NED at 20 Hz, ATTITUDE at 10 Hz, HEARTBEAT at 1 Hz; every
control cycle and the 80 Hz supervisor ticks) flies the same scripted flight twice
in this process:

* **baseline**: the core alone; its CPU time per flight-second;
* **with the view**: the same, with gcs/web.py's WebView serving on loopback and a
  real page client connected from another process (a websockets client counting the
  states it gets); the view's state (gcs/snapshot.py) is built, JSON-encoded and sent
  at its 5 Hz of flight time, on the same thread, between control cycles.

It prints both CPU figures, the view's own thread CPU per flight-second, and the
view's cost as a fraction of the baseline control loop (the target: under 5 %).
The client runs in its own process so that receiving is not counted.

Usage: ``python bench/web_cost.py [--followers 49] [--seconds 30]``
"""

from __future__ import annotations

import argparse
import asyncio
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from gcs_loop import RATE, Bench

from gcs.web import RATE as WEB_RATE
from gcs.web import WebView

CLIENT = textwrap.dedent(
    """
    import asyncio, json, sys
    from websockets.asyncio.client import connect
    async def main():
        n = 0
        async with connect(sys.argv[1], max_size=None) as ws:
            print("connected", flush=True)
            async for text in ws:
                n += json.loads(text)["type"] == "state"
                if n and n % 25 == 0:
                    print(n, flush=True)
    asyncio.run(main())
    """
)


def fly(bench: Bench, cycles, view: WebView | None) -> tuple[float, float]:
    """The scripted flight through the core (and the view at its rate, between cycles);
    returns the process CPU s and the view's own thread CPU s."""
    every = round(RATE / WEB_RATE)
    view_cpu = 0.0

    def each(k: int, now: float) -> None:
        nonlocal view_cpu
        if view is not None and k % every == 0:
            c0 = time.thread_time()
            view.now = lambda: now
            view.push()
            view_cpu += time.thread_time() - c0

    return bench.fly(cycles, each=each)["cpu"], view_cpu


async def with_view(n: int, seconds: float) -> tuple[float, float, int, int]:
    bench = Bench(n)
    t0 = bench.bring_up()
    cycles = bench.script(t0, seconds)
    view = WebView(bench.station, lambda: t0, lambda: {"bench": {"packets": 0}}, "127.0.0.1", 0)
    await view.start()
    client = await asyncio.create_subprocess_exec(
        sys.executable, "-c", CLIENT, f"ws://127.0.0.1:{view.port}/ws",
        stdout=subprocess.PIPE,
    )  # fmt: skip
    assert client.stdout is not None
    await client.stdout.readline()  # connected
    while not view.clients:
        await asyncio.sleep(0.01)
    # the flight in slices, the event loop running between them (sending what was queued)
    cpu = view_cpu = 0.0
    step = round(RATE)
    for i in range(0, len(cycles), step):
        c, v = fly(bench, cycles[i : i + step], view)
        cpu, view_cpu = cpu + c, view_cpu + v
        await asyncio.sleep(0)
    await asyncio.sleep(0.5)
    view.close()
    client.terminate()
    out, _ = await client.communicate()
    got = max([int(x) for x in out.split() if x.isdigit()] or [0])
    return cpu, view_cpu, view.states, got


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--followers", type=int, default=49)
    ap.add_argument("--seconds", type=float, default=30.0, help="flight seconds")
    args = ap.parse_args(argv)
    n, seconds = args.followers, args.seconds

    base = Bench(n)
    cycles = base.script(base.bring_up(), seconds)
    base_cpu, _ = fly(base, cycles, None)
    cpu, view_cpu, states, received = asyncio.run(with_view(n, seconds))
    print(
        f"web view cost: {n + 1} vehicles, {seconds:g} s of flight, states at {WEB_RATE:g} Hz, "
        f"python {sys.version.split()[0]}, {os.cpu_count()} CPUs, load average "
        f"{os.getloadavg()[0]:.2f}"
    )
    print(f"  baseline (the core alone)     {base_cpu / seconds * 1e3:8.1f} ms CPU per flight-s")
    print(f"  with the view and one page    {cpu / seconds * 1e3:8.1f} ms CPU per flight-s")
    print(f"  the view itself               {view_cpu / seconds * 1e3:8.1f} ms CPU per flight-s "
          f"({states} states built, the page got {received}+)")  # fmt: skip
    share = view_cpu / base_cpu
    print(f"  view / control loop           {share * 100:8.2f} %   (target < 5 %: "
          f"{'ok' if share < 0.05 else 'MISSED'})")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
