"""Flight campaigns: many offline flights of one mission with what varies, on local processes
or on a Ray cluster, into one table, plots and a report.

``python -m flights.campaign CAMPAIGN.yaml [--workers N] [--ray auto|local|ADDRESS]
[--out DIR]`` (also ``scripts/campaign``). A campaign file::

    name: gains_in_wind
    mission: ../mission/paper_table3.yaml   # the base mission, relative to this file
    flavour: ardupilot                       # optional: the vehicles' flavour
    seeds: 3                                 # seeds 0, 1, 2 (or a list: [4, 8])
    grid:                                    # every combination of these
      formation.gains.forward.kp: [1.5, 2.0, 2.5]
      environment.wind.speed: [0.0, 3.0]
    random:                                  # and this many draws of these
      draws: 4
      seed: 7                                # the draws' own seed
      params:
        environment.wind.from: {uniform: [0, 360]}
        formation.gains.lateral.ki: {choice: [0.0, 0.1, 0.2]}

A key is a dotted path into the mission file (``leader.segments.5.rate``: a list index
is a number); setting it creates the mappings on its way. Each flight is the base mission
with its grid point, its draw and ``environment.seed`` = its seed, validated like a
mission file, and flown by ``flights.run.fly_offline``: every layer, MAVLink both ways.
Flights are deterministic per seed, so a campaign gives the same table on processes and
on Ray. A flight that fails (a mission the values make invalid, an exception) is a row
with its error, never a lost campaign.

The output folder gets ``results.csv`` (a row per flight: its parameters, seed, end phase,
bring-up, time to form, every phase's kept RMS and peak, the worst phase's RMS, the
minimum separation, vehicles lost, error), ``report.md`` (the figures' spread, the best
and worst flights), and with matplotlib each figure against each varied parameter and
each figure's distribution.
"""

from __future__ import annotations

import argparse
import copy
import csv
import itertools
import math
import os
import random
import sys
import time
import traceback
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

#: The figures every row has, in this order (after the parameters and the seed).
FIGURES = (
    "phase", "bring_up", "time_to_form", "worst_rms", "max_error_kept", "min_separation",
    "lost", "error",
)  # fmt: skip
#: Figures plotted and summarised (numbers).
NUMERIC = ("bring_up", "time_to_form", "worst_rms", "max_error_kept", "min_separation")


class CampaignError(ValueError):
    """A campaign file that cannot be run: names the file, the key and the problem."""

    def __init__(self, path: str | Path, key: str, problem: str) -> None:
        super().__init__(f"{path}: {key}: {problem}")


@dataclass(frozen=True)
class Flight:
    """One flight of a campaign: its number, parameter values and seed."""

    index: int
    params: dict[str, Any]
    seed: int


@dataclass(frozen=True)
class Campaign:
    name: str
    path: Path
    mission_path: Path
    base: dict
    flavour: str | None
    flights: tuple[Flight, ...]
    varied: tuple[str, ...]


def load_campaign(path: str | Path) -> Campaign:
    """Read and check a campaign file; raises CampaignError naming file, key and problem."""
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text())
    except OSError as err:
        raise CampaignError(path, "(file)", f"cannot read it: {err.strerror}") from None
    except yaml.YAMLError as err:
        raise CampaignError(path, "(file)", f"not YAML: {err}") from None
    if not isinstance(data, dict):
        raise CampaignError(path, "(file)", "the top level must be a mapping")
    allowed = {"name", "mission", "flavour", "seeds", "grid", "random"}
    for key in data:
        if key not in allowed:
            raise CampaignError(
                path, str(key), f"unknown key; allowed: {', '.join(sorted(allowed))}"
            )
    if "mission" not in data or not isinstance(data["mission"], str):
        raise CampaignError(path, "mission", "required: the base mission file's path")
    mission_path = (path.parent / data["mission"]).resolve()
    try:
        base = yaml.safe_load(mission_path.read_text())
    except (OSError, yaml.YAMLError) as err:
        raise CampaignError(path, "mission", f"cannot read {mission_path}: {err}") from None
    flavour = data.get("flavour")
    if flavour not in (None, "ardupilot", "px4"):
        raise CampaignError(path, "flavour", f"ardupilot or px4, got {flavour!r}")
    seeds = _seeds(path, data.get("seeds", 1))
    grid = data.get("grid") or {}
    if not isinstance(grid, dict) or not all(isinstance(v, list) and v for v in grid.values()):
        raise CampaignError(path, "grid", "a mapping of dotted keys to non-empty value lists")
    draws = _draws(path, data.get("random"))
    points = [dict(zip(grid, values, strict=True)) for values in itertools.product(*grid.values())]
    flights = []
    for point, draw, seed in itertools.product(points, draws, seeds):
        flights.append(Flight(len(flights), {**point, **draw}, seed))
    varied = tuple(dict.fromkeys([*grid, *(k for d in draws for k in d)]))
    return Campaign(
        str(data.get("name", path.stem)), path, mission_path, base, flavour, tuple(flights), varied
    )


def _seeds(path: Path, seeds: object) -> list[int]:
    if isinstance(seeds, int) and not isinstance(seeds, bool) and seeds > 0:
        return list(range(seeds))
    if isinstance(seeds, list) and seeds and all(isinstance(s, int) for s in seeds):
        return seeds
    raise CampaignError(path, "seeds", f"a count (> 0) or a list of integers, got {seeds!r}")


def _draws(path: Path, spec: object) -> list[dict[str, Any]]:
    """The random draws (a list of {key: value}); one empty draw without ``random``."""
    if spec is None:
        return [{}]
    if not isinstance(spec, dict) or set(spec) - {"draws", "seed", "params"}:
        raise CampaignError(path, "random", "a mapping of draws, seed and params")
    n = spec.get("draws")
    if not isinstance(n, int) or n <= 0:
        raise CampaignError(path, "random.draws", f"a count > 0, got {n!r}")
    params = spec.get("params")
    if not isinstance(params, dict) or not params:
        raise CampaignError(path, "random.params", "a mapping of dotted keys to distributions")
    rng = random.Random(spec.get("seed", 0))
    samplers: dict[str, Callable[[], Any]] = {}
    for key, dist in params.items():
        samplers[key] = _sampler(path, f"random.params.{key}", dist, rng)
    return [{key: draw() for key, draw in samplers.items()} for _ in range(n)]


def _sampler(path: Path, key: str, dist: object, rng: random.Random) -> Callable[[], Any]:
    if isinstance(dist, dict) and len(dist) == 1:
        ((kind, args),) = dist.items()
        if kind == "uniform" and isinstance(args, list) and len(args) == 2:
            lo, hi = float(args[0]), float(args[1])
            return lambda: rng.uniform(lo, hi)
        if kind == "normal" and isinstance(args, list) and len(args) == 2:
            mean, sd = float(args[0]), float(args[1])
            return lambda: rng.gauss(mean, sd)
        if kind == "choice" and isinstance(args, list) and args:
            return lambda: rng.choice(args)
    raise CampaignError(
        path, key, f"uniform: [lo, hi], normal: [mean, sd] or choice: [...], got {dist!r}"
    )


def set_dotted(data: dict, key: str, value: Any) -> None:
    """Set ``key`` (``a.b.3.c``: a number indexes a list) in nested YAML data, creating the
    mappings on its way; raises KeyError naming where it could not go."""
    parts = key.split(".")
    node: Any = data
    for i, part in enumerate(parts):
        last = i == len(parts) - 1
        if isinstance(node, list):
            if not part.isdigit() or int(part) >= len(node):
                raise KeyError(f"{'.'.join(parts[: i + 1])}: no such list item")
            part = int(part)
        elif not isinstance(node, dict):
            raise KeyError(f"{'.'.join(parts[:i])} is not a mapping or a list")
        if last:
            node[part] = value
        else:
            if isinstance(node, dict) and node.get(part) is None:
                node[part] = {}
            node = node[part]


def fly_one(base: dict, mission_path: str, flavour: str | None, flight: Flight) -> dict:
    """Fly one campaign flight in this process; returns its row (never raises)."""
    from flights.run import fly_offline  # here: a Ray worker imports the flight stack itself
    from mission.loader import MissionError, parse_mission

    row: dict[str, Any] = {"flight": flight.index, **flight.params, "seed": flight.seed}
    started = time.perf_counter()
    try:
        data = copy.deepcopy(base)
        for key, value in flight.params.items():
            set_dotted(data, key, value)
        set_dotted(data, "environment.seed", flight.seed)
        mission = parse_mission(data, mission_path)
        summary = fly_offline(mission, flavour=flavour).summary
    except (MissionError, KeyError) as err:
        return {**row, "phase": "invalid", "error": str(err).strip("'\"")}
    except Exception as err:  # a failed flight is a row, never a lost campaign
        tb = traceback.format_exception_only(type(err), err)[-1].strip()
        return {**row, "phase": "error", "error": tb}
    f = summary["formation"]
    row.update(
        phase=summary["phase"],
        bring_up=summary.get("bring_up"),
        time_to_form=f.get("time_to_form"),
        max_error_kept=f.get("max_error_kept"),
        min_separation=(f.get("min_separation") or {}).get("distance"),
        lost=len(summary["lost"]),
        error="" if summary["phase"] == "done" else summary.get("end_reason") or "",
    )
    rms = []
    for i, p in enumerate(f.get("phases", [])):
        row[f"rms {i} {p['label']}"] = p["rms"]
        row[f"peak {i} {p['label']}"] = p["peak"]
        rms.append(p["rms"] if p["rms"] is not None else math.inf)
    row["worst_rms"] = max(rms) if rms else None
    row["wall_s"] = round(time.perf_counter() - started, 2)
    return row


def _run_local(campaign: Campaign, workers: int) -> Iterator[dict]:
    args = (campaign.base, str(campaign.mission_path), campaign.flavour)
    with ProcessPoolExecutor(max_workers=workers) as pool:
        futures = [pool.submit(fly_one, *args, f) for f in campaign.flights]
        for done in as_completed(futures):
            yield done.result()


def _run_ray(campaign: Campaign, address: str) -> Iterator[dict]:
    import ray

    if address == "local":
        ray.init(include_dashboard=False, logging_level="ERROR")
    elif address == "auto":
        try:
            ray.init(address="auto", logging_level="ERROR")
        except ConnectionError:
            print("campaign: no Ray cluster found; starting a local one", file=sys.stderr)
            ray.init(include_dashboard=False, logging_level="ERROR")
    else:
        ray.init(address=address, logging_level="ERROR")
    try:
        remote = ray.remote(num_cpus=1)(fly_one)
        base = ray.put(campaign.base)
        pending = [
            remote.remote(base, str(campaign.mission_path), campaign.flavour, f)
            for f in campaign.flights
        ]
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            yield ray.get(done[0])
    finally:
        ray.shutdown()


def run_campaign(
    campaign: Campaign,
    *,
    workers: int | None = None,
    ray_address: str | None = None,
    progress: Callable[[int, int, int, float], None] | None = None,
) -> list[dict]:
    """Fly every flight, on ``workers`` local processes or on Ray (``ray_address``: local,
    auto or a cluster's address); returns the rows in flight order. ``progress(done,
    total, failed, elapsed_s)`` is called after each flight."""
    total = len(campaign.flights)
    rows: list[dict] = []
    started = time.monotonic()
    if ray_address is not None:
        results = _run_ray(campaign, ray_address)
    else:
        results = _run_local(campaign, workers or os.cpu_count() or 1)
    for row in results:
        rows.append(row)
        if progress is not None:
            failed = sum(r["phase"] != "done" for r in rows)
            progress(len(rows), total, failed, time.monotonic() - started)
    return sorted(rows, key=lambda r: r["flight"])


def progress_bar(done: int, total: int, failed: int, elapsed: float) -> None:
    """One line on stderr: a bar, the count, failures and the time left."""
    width = 30
    filled = round(width * done / total)
    eta = elapsed / done * (total - done)
    sys.stderr.write(
        f"\r[{'#' * filled}{'.' * (width - filled)}] {done}/{total} flights, {failed} failed, "
        f"{elapsed:.0f} s, ETA {eta:.0f} s "
    )
    if done == total:
        sys.stderr.write("\n")
    sys.stderr.flush()


def write_results(campaign: Campaign, rows: list[dict], out: Path) -> list[Path]:
    """results.csv, report.md and (with matplotlib) the plots in ``out``; returns them."""
    out.mkdir(parents=True, exist_ok=True)
    columns = ["flight", *campaign.varied, "seed", *FIGURES]
    for row in rows:
        columns += [k for k in row if k not in columns]
    csv_path = out / "results.csv"
    with open(csv_path, "w", newline="") as f:
        writer = csv.DictWriter(f, columns, restval="")
        writer.writeheader()
        for row in rows:
            writer.writerow({k: _cell(v) for k, v in row.items()})
    written = [csv_path, _report(campaign, rows, out / "report.md")]
    return written + _plots(campaign, rows, out)


def _cell(value: Any) -> Any:
    if isinstance(value, float):
        return "" if math.isnan(value) else f"{value:.6g}"
    return "" if value is None else value


def _rank(row: dict) -> tuple:
    """Best first: flown whole, then the smallest worst-phase RMS, then the fastest forming."""
    worst = row.get("worst_rms")
    ttf = row.get("time_to_form")
    return (
        row["phase"] != "done",
        worst if worst is not None else math.inf,
        ttf if ttf is not None else math.inf,
    )


def _report(campaign: Campaign, rows: list[dict], path: Path) -> Path:
    ranked = sorted(rows, key=_rank)
    failed = [r for r in rows if r["phase"] != "done"]
    lines = [
        f"# Campaign {campaign.name}",
        "",
        f"{len(rows)} flights of `{campaign.mission_path.name}`"
        f"{f' ({campaign.flavour} flavour)' if campaign.flavour else ''}; "
        f"varied: {', '.join(campaign.varied) or 'the seed only'}; "
        f"{len(failed)} not flown whole.",
        "",
        "| figure | min | median | max |",
        "|---|---|---|---|",
    ]
    for name in NUMERIC:
        values = sorted(r[name] for r in rows if _number(r.get(name)))
        if values:
            lines.append(
                f"| {name} | {values[0]:.3f} | {values[len(values) // 2]:.3f} | {values[-1]:.3f} |"
            )
    for title, chosen in (("Best", ranked[:5]), ("Worst", ranked[::-1][:5])):
        lines += [
            "",
            f"## {title} flights",
            "",
            "| flight | parameters | seed | worst RMS m | time to form s | min separation m "
            "| end |",
            "|---|---|---|---|---|---|---|",
        ]
        for r in chosen:
            params = ", ".join(f"{k} = {_cell(r.get(k))}" for k in campaign.varied) or "-"
            figures = " | ".join(
                str(_cell(r.get(k))) or "-" for k in ("worst_rms", "time_to_form", "min_separation")
            )
            end = r["phase"] + (": " + r["error"] if r.get("error") else "")
            lines.append(f"| {r['flight']} | {params} | {r['seed']} | {figures} | {end} |")
    path.write_text("\n".join(lines) + "\n")
    return path


def _number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _plots(campaign: Campaign, rows: list[dict], out: Path) -> list[Path]:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("campaign: no matplotlib: results.csv and report.md only", file=sys.stderr)
        return []
    written = []
    figures = [n for n in NUMERIC if any(_number(r.get(n)) for r in rows)]
    for name in figures:
        values = [r[name] for r in rows if _number(r.get(name))]
        fig, ax = plt.subplots(figsize=(5, 3.5))
        ax.hist(values, bins=min(30, max(5, len(values) // 3)))
        ax.set(xlabel=name, ylabel="flights", title=f"{campaign.name}: {name}")
        fig.tight_layout()
        written.append(out / f"hist_{name}.png")
        fig.savefig(written[-1], dpi=90)
        plt.close(fig)
        for param in campaign.varied:
            pairs = [
                (r[param], r[name]) for r in rows if _number(r.get(param)) and _number(r.get(name))
            ]
            if not pairs:
                continue
            fig, ax = plt.subplots(figsize=(5, 3.5))
            ax.scatter(*zip(*pairs, strict=True), s=12)
            ax.set(xlabel=param, ylabel=name, title=f"{campaign.name}: {name}")
            fig.tight_layout()
            written.append(out / f"{name}_vs_{param.replace('.', '_')}.png")
            fig.savefig(written[-1], dpi=90)
            plt.close(fig)
    return written


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m flights.campaign", description=__doc__.split("\n\n")[0]
    )
    p.add_argument("campaign", help="campaign file (YAML)")
    p.add_argument("--workers", type=int, help="local processes (default: one per core)")
    p.add_argument("--ray", metavar="auto|local|ADDRESS",
                   help="run on Ray: a running cluster (auto: found, else a local one), a local "
                   "instance, or the cluster at ADDRESS")  # fmt: skip
    p.add_argument("--out", help="output folder (default: campaigns/NAME)")
    args = p.parse_args(argv)
    try:
        campaign = load_campaign(args.campaign)
    except CampaignError as err:
        print(f"campaign: {err}", file=sys.stderr)
        return 2
    out = Path(args.out or Path("campaigns") / campaign.name)
    print(f"campaign {campaign.name}: {len(campaign.flights)} flights -> {out}", file=sys.stderr)
    rows = run_campaign(campaign, workers=args.workers, ray_address=args.ray, progress=progress_bar)
    for path in write_results(campaign, rows, out):
        print(path)
    return 0 if all(r["phase"] == "done" for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
