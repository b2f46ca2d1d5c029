"""The formation's figures on every kind of vehicle, from each flight's tlog alone.

    .venv/bin/python bench/formation_figures.py [--only sim|arducopter-sitl|px4-sih]

Flies the paper's mission (its ramped turn, and entered at once), the same in
ArduCopter SITL's wind (SIM_WIND_SPD 5, SIM_WIND_TURB 2, SIM_WIND_T 1), and
ArduCopter Follow mode's own profile, with ``python -m flights.fly`` on our
simulator (ArduCopter flavour), real ArduCopter SITL (4x) and real PX4 SIH (2x),
and prints the figures recomputed from each tlog (flights/tlog_figures.py) as the
README's tables. Takes about eight minutes.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from flights.tlog_figures import figures  # noqa: E402
from mission.loader import load_mission  # noqa: E402

PAPER = ROOT / "mission" / "paper_table3.yaml"
FOLLOW = ROOT / "mission" / "ardupilot_follow_profile.yaml"
KINDS = {"sim": 4.0, "arducopter-sitl": 4.0, "px4-sih": 2.0}
WIND = ["--wind", "5", "--turbulence", "2", "--wind-dir", "45"]
STRAIGHT = ("uniform", "accelerate forward", "decelerate", "hold", "straight")


def fly(kind: str, mission: Path, folder: Path, extra: list[str]) -> dict:
    folder.mkdir(parents=True, exist_ok=True)
    tlog = folder / "gcs.tlog"
    args = [sys.executable, "-m", "flights.fly", str(mission), "--vehicles", kind,
            "--speedup", f"{KINDS[kind]:g}", "--quiet", "--tlog", str(tlog),
            "--logs", str(folder / "logs"), *extra]  # fmt: skip
    if kind == "sim":
        args += ["--flavour", "ardupilot"]
    subprocess.run(args, cwd=ROOT, capture_output=True, timeout=600)
    return figures(tlog, load_mission(mission))


def row(name: str, f: dict) -> str:
    def worst(labels, key):
        values = [p[key] for p in f["phases"] if p["label"] in labels and p[key] is not None]
        return f"{max(values):.3f}" if values else "-"

    ttf = f["time_to_form"]
    moving = [p["rms_all"] for p in f["phases"] if p["start"] >= 10.0
              and p["label"] not in ("decelerate", "hold", "stop")]  # fmt: skip
    return (
        f"| {name} | {'not formed' if ttf is None else f'{ttf:.1f} s'} | "
        f"{worst(STRAIGHT, 'rms')} / {worst(STRAIGHT, 'peak')} | "
        f"{worst(('turn',), 'rms')} / {worst(('turn',), 'peak')} | "
        f"{worst(('stop',), 'peak')} | {max(moving):.2f} | "
        f"{f['min_separation']['distance']:.2f} |"
    )


def ramp0(tmp: Path) -> Path:
    data = yaml.safe_load(PAPER.read_text())
    for segment in data["leader"]["segments"]:
        if segment["type"] == "turn":
            segment["ramp"] = 0
    out = tmp / "paper_ramp0.yaml"
    out.write_text(yaml.safe_dump(data, sort_keys=False))
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--only", choices=sorted(KINDS))
    p.add_argument("--out", help="keep every flight's folder (tlog, logs) under this folder")
    args = p.parse_args()
    print("| flight | time to form | straight RMS / peak, m | turn RMS / peak, m | "
          "stop peak, m | worst RMS in motion after 10 s, m | min separation, m |")  # fmt: skip
    print("|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as scratch:
        tmp = Path(args.out).absolute() if args.out else Path(scratch)
        tmp.mkdir(parents=True, exist_ok=True)
        at_once = ramp0(tmp)
        flights = [("paper, ramped turn", PAPER, []), ("paper, turn at once", at_once, []),
                   ("paper, ramped, wind", PAPER, WIND), ("paper, at once, wind", at_once, WIND),
                   ("Follow's profile", FOLLOW, [])]  # fmt: skip
        for kind in [args.only] if args.only else list(KINDS):
            for k, (name, mission, extra) in enumerate(flights):
                if extra and kind != "arducopter-sitl":
                    continue  # only ArduPilot SITL simulates wind
                f = fly(kind, mission, tmp / f"{kind}-{k}", extra)
                print(row(f"{kind}: {name}", f), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
