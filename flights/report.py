"""A flight's run folder: metrics.json, the paper's figures reproduced, and report.md.

``write_report(run_dir, summary, ...)`` reads the run's ``telemetry.csv``
(gcs.recorder.CycleCsv) and the GCS summary and writes:

* ``metrics.json``: time to form, RMS/peak slot error per leader phase,
  minimum separation, per-follower figures, counters, the single-vehicle
  tracking figures;
* ``trajectories.png`` (paper Fig. 10): every vehicle's track in the
  horizontal plane, with the slots marked at several instants;
* ``leader_speed.png`` (Fig. 9): the leader's speed command and response,
  north (forward at start) and east (lateral);
* ``follower_speeds.png`` (Fig. 11): every vehicle's north and east speed,
  and ground speed;
* ``slot_error.png``: slot error against time per follower, time to form marked;
* ``tracking_3d.png`` (Fig. 7): a single vehicle's 3-D track against the
  trajectory it was asked to fly (from ``single_vehicle/telemetry.csv``);
* ``report.md``: the figures, a table "paper vs. this run", and the command
  that reproduces the run.

Plots use matplotlib's Agg backend (no display).
"""

from __future__ import annotations

import csv
import json
import logging
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mission.model import Mission
from mission.profile import LeaderProfile

log = logging.getLogger(__name__)

PLOTS = (
    "trajectories.png",
    "leader_speed.png",
    "follower_speeds.png",
    "slot_error.png",
    "tracking_3d.png",
)
STRAIGHT = ("uniform", "accelerate forward", "decelerate", "hold", "straight")


@dataclass
class Track:
    """One vehicle's rows of telemetry.csv as arrays (common frame NED, SI)."""

    sysid: int
    name: str
    role: str
    t: np.ndarray
    pos: np.ndarray  # (K, 3)
    vel: np.ndarray
    cmd: np.ndarray
    slot: np.ndarray
    error: np.ndarray
    label: list[str]


def read_tracks(path: Path) -> list[Track]:
    """telemetry.csv, split by vehicle, in the order the vehicles first appear."""
    rows: dict[int, list[dict]] = {}
    with open(path, newline="") as f:
        for row in csv.DictReader(f):
            rows.setdefault(int(row["sysid"]), []).append(row)

    def col(rs, *names):
        return np.array([[float(r[n]) if r[n] != "" else math.nan for n in names] for r in rs])

    tracks = []
    for sysid, rs in rows.items():
        tracks.append(
            Track(
                sysid,
                rs[0]["name"],
                rs[0]["role"],
                col(rs, "t")[:, 0],
                col(rs, "north", "east", "down"),
                col(rs, "v_north", "v_east", "v_down"),
                col(rs, "cmd_north", "cmd_east", "cmd_down"),
                col(rs, "slot_north", "slot_east", "slot_down"),
                col(rs, "error")[:, 0],
                [r["label"] for r in rs],
            )
        )
    return tracks


def single_vehicle_figures(tracks: list[Track], mission: Mission) -> dict:
    """Tracking error of a leader-only flight against its profile's ideal path (paper §4.1)."""
    leader = tracks[0]
    profile = LeaderProfile(mission.leader)
    start = leader.pos[0].copy()
    start[2] = mission.leader_vehicle.start[2] if mission.leader_vehicle.start else start[2]
    ideal = _ideal_path(profile, leader.t, start)
    horizontal = np.linalg.norm(leader.pos[:, :2] - ideal[:, :2], axis=1)
    hover = mission.leader_vehicle.start
    target_down = hover[2] if hover is not None else -mission.leader_vehicle.takeoff_altitude
    altitude = np.abs(leader.pos[:, 2] - target_down)
    turning = np.array([label == "turn" for label in leader.label])
    return {
        "tracking_error_max": float(np.nanmax(horizontal)),
        "tracking_error_rms": float(np.sqrt(np.nanmean(horizontal**2))),
        "altitude_deviation_max": float(np.nanmax(altitude)),
        "altitude_deviation_in_turns_max": float(np.nanmax(altitude[turning]))
        if turning.any()
        else None,
    }


def _ideal_path(profile: LeaderProfile, t: np.ndarray, start: np.ndarray) -> np.ndarray:
    """The profile's velocity integrated from ``start`` (NED m), at the times ``t``."""
    fine = np.arange(0.0, max(float(t[-1]), 0.0) + 0.01, 0.005)
    vel = np.array([profile.at(x).vel for x in fine])
    path = np.zeros((len(fine), 3))
    path[1:, :2] = np.cumsum(0.5 * (vel[1:] + vel[:-1]) * np.diff(fine)[:, None], axis=0)
    path += start
    out = np.empty((len(t), 3))
    for k in range(3):
        out[:, k] = np.interp(t, fine, path[:, k])
    return out


def write_report(
    run_dir: str | Path,
    summary: dict,
    mission: Mission,
    *,
    command: str,
    single: tuple[Path, Mission] | None = None,
    notes: dict | None = None,
) -> dict:
    """Write metrics.json, the plots and report.md into ``run_dir``; returns the metrics."""
    run = Path(run_dir)
    tracks = read_tracks(run / "telemetry.csv")
    metrics = {
        "mission": mission.name,
        "command": command,
        "phase": summary.get("phase"),
        "end_reason": summary.get("end_reason"),
        **summary.get("formation", {}),
        "links": summary.get("links", {}),
        "vehicles": summary.get("vehicles", {}),
        **(notes or {}),
    }
    single_tracks = None
    if single is not None:
        single_tracks = read_tracks(single[0] / "telemetry.csv")
        metrics["single_vehicle"] = single_vehicle_figures(single_tracks, single[1])
    (run / "metrics.json").write_text(json.dumps(metrics, indent=2))
    plotted = _have_matplotlib()
    if plotted:
        _plots(run, tracks, metrics, single_tracks, single[1] if single else None)
    else:
        log.warning("%s: no plots: %s", run, NO_MATPLOTLIB)
    (run / "report.md").write_text(_markdown(metrics, mission, plotted))
    return metrics


#: What the report says when matplotlib is missing (the flight's files are all written).
NO_MATPLOTLIB = (
    "matplotlib is not installed; install the report extra (pip install "
    "'formation-gcs[report]', or scripts/demo's .venv) for the plots"
)


def _have_matplotlib() -> bool:
    try:
        import matplotlib  # noqa: F401
    except ModuleNotFoundError:
        return False
    return True


# ---- plots --------------------------------------------------------------------------
def _plots(run, tracks, metrics, single_tracks, single_mission) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    leader = next(tr for tr in tracks if tr.role == "leader")
    followers = [tr for tr in tracks if tr.role == "follower"]
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]

    # Fig. 10: tracks in the horizontal plane (east right, north up), slots at instants
    fig, ax = plt.subplots(figsize=(8, 8))
    for k, tr in enumerate(tracks):
        ax.plot(tr.pos[:, 1], tr.pos[:, 0], color=colours[k % 10], lw=1.2, label=tr.name)
    for instant in np.arange(0.0, leader.t[-1] + 1e-9, 10.0):
        j = int(np.searchsorted(leader.t, instant))
        j = min(j, len(leader.t) - 1)
        ax.plot(leader.pos[j, 1], leader.pos[j, 0], "k^", ms=8)
        for k, tr in enumerate(tracks):
            if tr.role != "follower":
                continue
            ax.plot(tr.slot[j, 1], tr.slot[j, 0], "o", mfc="none", mec="k", ms=9)
            ax.plot(tr.pos[j, 1], tr.pos[j, 0], "o", color=colours[k % 10], ms=4)
        ax.annotate(f"{instant:.0f} s", (leader.pos[j, 1], leader.pos[j, 0]), fontsize=8,
                    xytext=(6, 6), textcoords="offset points")  # fmt: skip
    ax.plot([], [], "k^", label="leader at 10 s marks")
    ax.plot([], [], "o", mfc="none", mec="k", label="slots")
    ax.set_xlabel("east, m")
    ax.set_ylabel("north, m")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.set_title("Formation tracks and slots (paper Fig. 10)")
    _save(fig, run / "trajectories.png")

    # Fig. 9: leader speed command vs response
    fig, axes = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    for ax, k, name in zip(
        axes, (0, 1), ("north (forward at start)", "east (lateral)"), strict=True
    ):
        ax.plot(leader.t, leader.cmd[:, k], "--", label="command")
        ax.plot(leader.t, leader.vel[:, k], label="response")
        ax.set_ylabel(f"{name}, m/s")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    axes[-1].set_xlabel("time in formation, s")
    axes[0].set_title("Leader speed command and response (paper Fig. 9)")
    _shade_phases(axes, leader)
    _save(fig, run / "leader_speed.png")

    # Fig. 11: speeds of all five
    fig, axes = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
    for k, tr in enumerate(tracks):
        style = dict(color=colours[k % 10], lw=2.0 if tr.role == "leader" else 1.0, label=tr.name)
        axes[0].plot(tr.t, tr.vel[:, 0], **style)
        axes[1].plot(tr.t, tr.vel[:, 1], **style)
        axes[2].plot(tr.t, np.hypot(tr.vel[:, 0], tr.vel[:, 1]), **style)
    for ax, name in zip(
        axes, ("north speed, m/s", "east speed, m/s", "ground speed, m/s"), strict=True
    ):
        ax.set_ylabel(name)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8, ncol=5)
    axes[-1].set_xlabel("time in formation, s")
    axes[0].set_title("Speeds of leader and followers (paper Fig. 11)")
    _shade_phases(axes, leader)
    _save(fig, run / "follower_speeds.png")

    # slot error per follower, time to form marked
    fig, ax = plt.subplots(figsize=(9, 4.5))
    for k, tr in enumerate(followers):
        ax.plot(tr.t, tr.error, color=colours[(k + 1) % 10], lw=1.0, label=tr.name)
    ttf = metrics.get("time_to_form")
    if ttf is not None:
        ax.axvline(ttf, color="k", ls="--", lw=1, label=f"formed at {ttf:.1f} s")
    ax.axhline(0.3, color="r", ls=":", lw=1, label="0.3 m")
    ax.set_yscale("log")
    ax.set_ylim(bottom=1e-3)
    ax.set_xlabel("time in formation, s")
    ax.set_ylabel("slot error, m")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    ax.set_title("Slot error per follower")
    _shade_phases([ax], leader)
    _save(fig, run / "slot_error.png")

    # Fig. 7: single-vehicle 3-D tracking
    fig = plt.figure(figsize=(9, 7))
    ax = fig.add_subplot(projection="3d")
    if single_tracks:
        tr = single_tracks[0]
        ideal = _ideal_path(LeaderProfile(single_mission.leader), tr.t, tr.pos[0])
        ax.plot(ideal[:, 1], ideal[:, 0], -ideal[:, 2], "k--", lw=1.5, label="desired")
        ax.plot(tr.pos[:, 1], tr.pos[:, 0], -tr.pos[:, 2], lw=1.2, label="actual")
        ax.set_zlim(-tr.pos[0, 2] - 1.0, -tr.pos[0, 2] + 1.0)
        ax.legend()
    ax.set_xlabel("east, m")
    ax.set_ylabel("north, m")
    ax.set_zlabel("altitude, m")
    ax.set_title("Single-vehicle trajectory tracking (paper Fig. 7)")
    _save(fig, run / "tracking_3d.png")


def _shade_phases(axes, leader: Track) -> None:
    start = 0
    for j in range(1, len(leader.label) + 1):
        if j == len(leader.label) or leader.label[j] != leader.label[start]:
            if leader.label[start] in ("turn", "accelerate lateral"):
                for ax in axes:
                    ax.axvspan(leader.t[start], leader.t[j - 1], color="0.9", zorder=0)
            start = j


def _save(fig, path: Path) -> None:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    import matplotlib.pyplot as plt

    plt.close(fig)


# ---- report.md ------------------------------------------------------------------------
def paper_table(metrics: dict) -> list[tuple[str, str, str]]:
    """Rows (figure, paper, this run) of the comparison table."""

    def m(x, unit="m"):
        return "-" if x is None else f"{x:.3f} {unit}"

    phases = metrics.get("phases", [])
    straight = [p["rms"] for p in phases if p["label"] in STRAIGHT and p["rms"] is not None]
    turn = [p["rms"] for p in phases if p["label"] == "turn" and p["rms"] is not None]
    ttf = metrics.get("time_to_form")
    sep = metrics.get("min_separation") or {}
    rows = [
        ("time to form (all within 0.3 m, held 3 s)", "about 7 s",
         f"{ttf:.1f} s" if ttf is not None else "not formed"),
        ("largest slot error once formed", "formation \"kept very well\"",
         m(metrics.get("max_error_kept"))),
        ("RMS slot error, straight legs (worst leg)", "-", m(max(straight) if straight else None)),
        ("RMS slot error, turn", "-", m(max(turn) if turn else None)),
        ("minimum separation, any two vehicles", "-", m(sep.get("distance"))),
    ]  # fmt: skip
    turn_speeds = next((p["mean_speed"] for p in phases if p["label"] == "turn"), None)
    if turn_speeds:
        txt = ", ".join(f"{k} {v:.2f}" for k, v in turn_speeds.items() if v is not None)
        rows.append(("mean speed in the turn, m/s", "outer faster, inner slower (Fig. 11)", txt))
    sv = metrics.get("single_vehicle")
    if sv:
        rows.append(("single vehicle: tracking error (max)", "\"approximately coincident\"",
                     m(sv["tracking_error_max"])))  # fmt: skip
        rows.append(("single vehicle: altitude change in turns (max)",
                     "\"so small that can be ignored\"",
                     m(sv["altitude_deviation_in_turns_max"])))  # fmt: skip
    return rows


def _markdown(metrics: dict, mission: Mission, plotted: bool = True) -> str:
    lines = [f"# Formation flight: {mission.name}", ""]
    if mission.description:
        lines += [mission.description, ""]
    lines += ["Reproduce with:", "", "```", metrics["command"], "```", ""]
    lines += ["## Paper vs. this run", "", "| figure | paper | this run |", "|---|---|---|"]
    lines += [f"| {a} | {b} | {c} |" for a, b, c in paper_table(metrics)]
    lines += ["", "## Slot error per leader phase (m, once formed)", ""]
    lines += [
        "| phase | from s | to s | RMS | peak | RMS incl. forming |",
        "|---|---|---|---|---|---|",
    ]
    for p in metrics.get("phases", []):
        rms = "-" if p["rms"] is None else f"{p['rms']:.3f}"
        peak = "-" if p["peak"] is None else f"{p['peak']:.3f}"
        all_rms = "-" if p["rms_all"] is None else f"{p['rms_all']:.3f}"
        lines.append(
            f"| {p['label']} | {p['start']:.1f} | {p['end']:.1f} | {rms} | {peak} | {all_rms} |"
        )
    lines += ["", "## Per follower (m, once formed)", "",
              "| follower | RMS | peak | peak incl. forming |",
              "|---|---|---|---|"]  # fmt: skip
    for name, f in metrics.get("followers", {}).items():
        fmt = lambda x: "-" if x is None else f"{x:.3f}"  # noqa: E731
        lines.append(f"| {name} | {fmt(f['rms'])} | {fmt(f['peak'])} | {fmt(f['peak_all'])} |")
    lines += ["", "## Figures", ""]
    captions = {
        "trajectories.png": "Tracks and slots in the horizontal plane (paper Fig. 10)",
        "leader_speed.png": "Leader speed command and response (paper Fig. 9)",
        "follower_speeds.png": "Speeds of the leader and followers (paper Fig. 11)",
        "slot_error.png": "Slot error per follower, time to form marked",
        "tracking_3d.png": "Single-vehicle 3-D trajectory tracking (paper Fig. 7)",
    }
    if not plotted:
        lines += [f"None: {NO_MATPLOTLIB}.", ""]
    for name in PLOTS if plotted else ():
        lines += [f"### {captions[name]}", "", f"![{captions[name]}]({name})", ""]
    lines += ["## Links", ""]
    for name, c in metrics.get("links", {}).items():
        lines.append(
            f"- `{name}`: {c.get('packets', 0)} packets in, {c.get('sent', 0)} out, "
            f"{c.get('dropped', 0)} dropped"
        )
    return "\n".join(lines) + "\n"
