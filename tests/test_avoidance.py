"""Collision avoidance flown on the simulator in process (flights.run.fly_offline): the
safety filter (gcs/safety.py) and slot reassignment keep every two vehicles, the leader
included, at least formation.min_separation (0.7 m) apart through course reversals,
figure-eights and followers that must cross each other to reach their slots. The same
missions fly on real ArduCopter SITL in tests/test_real_stacks.py."""

import math
import random
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from flights.run import fly_offline
from flights.tlog_figures import _assigned, figures
from mission.loader import load_mission, parse_mission
from mission.model import Mission, Segment

ROOT = Path(__file__).resolve().parent.parent
REVERSAL = load_mission(ROOT / "mission" / "seven_vee_reversal.yaml")
FIGURE_EIGHT = load_mission(ROOT / "mission" / "seven_vee_figure_eight.yaml")
CROSSING = load_mission(ROOT / "mission" / "paper_crossing.yaml")
PAPER = load_mission(ROOT / "mission" / "paper_table3.yaml")
RING = load_mission(ROOT / "mission" / "ring_crossing.yaml")
#: The reversal scripted at once: the leader's velocity steps from 3 m/s north to 3 m/s
#: south, so it brakes as hard as it can, then runs after its position target (real
#: ArduCopter SITL at up to 6.5 m/s, straight back along its track).
AT_ONCE = replace(
    REVERSAL,
    leader=replace(
        REVERSAL.leader,
        segments=(
            *REVERSAL.leader.segments[:3],
            Segment("constant", 14.0, velocity=(-3.0, 0.0), label="reversed"),
            *REVERSAL.leader.segments[5:],
        ),
    ),
)


def separation(summary) -> float:
    return summary["formation"]["min_separation"]["distance"]


@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
@pytest.mark.parametrize(
    ("mission", "formed"), [(REVERSAL, 0.1), (AT_ONCE, 0.4)], ids=["braking", "at_once"]
)
def test_a_v_whose_leader_reverses_at_3_m_s_keeps_apart_and_forms_again(flavour, mission, formed):
    """The issue's case (it measured 0.42 m with the frame swept round at 45 deg/s): the
    frame flips when the leader is seen going back, the slots go to the nearest
    followers, and each passes the leader on its own side. Measured: separation
    1.47-1.48 m braking, 0.89-0.98 m at once (the leader coming back at 5 m/s); the
    last hold's peak error 0.02-0.07 m braking, 0.10-0.35 m at once."""
    result = fly_offline(mission, flavour=flavour)
    s = result.summary
    assert s["phase"] == "done" and s["lost"] == []
    assert separation(s) >= 0.7, s["formation"]["min_separation"]
    assert s["avoidance"]["reassignments"] == 2  # at assembly, and at the reversal
    (hold,) = [p for p in s["formation"]["phases"] if p["label"] == "hold" and p["start"] > 30]
    assert hold["peak_all"] < formed  # formed again by the end


@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
def test_a_v_flying_a_figure_eight_keeps_apart_and_the_filter_stands_by(flavour):
    """Where the loops meet every slot's velocity swings across at once; no pair is on a
    collision course, so no command is changed (measured: separation 1.79-1.80 m)."""
    s = fly_offline(FIGURE_EIGHT, flavour=flavour).summary
    assert s["phase"] == "done"
    assert separation(s) >= 1.5
    assert s["avoidance"]["cycles"] == 0
    loops = [p for p in s["formation"]["phases"] if "loop" in p["label"]]
    assert max(p["rms"] for p in loops) < 0.2  # measured 0.07 ardupilot, 0.14 px4


@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
def test_followers_that_must_cross_each_other_to_reach_their_slots_keep_apart(flavour):
    """mission/paper_crossing.yaml: each follower starts on the far side of the leader
    from its slot, head on with another (measured: 0.82-0.87 m, formed in 7-9 s)."""
    s = fly_offline(CROSSING, flavour=flavour).summary
    assert separation(s) >= 0.7, s["formation"]["min_separation"]
    assert s["avoidance"]["cycles"] > 0
    assert s["formation"]["time_to_form"] is not None
    assert s["formation"]["time_to_form"] < 12.0


@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
def test_a_ring_of_six_crossing_through_its_centre_keeps_apart_and_forms(flavour):
    """mission/ring_crossing.yaml: six followers on a 2.5 m ring, each bound for the
    opposite point: every way goes through the centre at once (measured: closest 1.08 /
    0.73 m, formed in 12.7 / 13.1 s; on real ArduCopter SITL, tests/test_real_stacks.py,
    0.90-1.15 m and 10.8-16.0 s)."""
    s = fly_offline(RING, flavour=flavour).summary
    assert s["phase"] == "done" and s["lost"] == []
    assert separation(s) >= 0.7, s["formation"]["min_separation"]
    assert s["avoidance"]["cycles"] > 0
    assert s["formation"]["time_to_form"] is not None
    assert s["formation"]["time_to_form"] < 18.0


def test_the_paper_formation_forms_as_fast_with_the_filter_standing_by():
    """The paper's followers pass within 0.9-1.0 m of each other as they form: the filter
    barely acts, and the formation forms as fast as without it."""
    on = fly_offline(PAPER).summary
    off = fly_offline(replace(PAPER, formation=replace(PAPER.formation, avoid_range=0.01)))
    assert off.summary["avoidance"]["cycles"] == 0
    assert on["formation"]["time_to_form"] <= off.summary["formation"]["time_to_form"] + 0.3
    assert separation(on) >= 0.8


def test_the_tlogs_figures_match_followers_to_slots_and_agree_once_formed(tmp_path):
    """With slots reassigned the tlog's figures (flights/tlog_figures.py) match followers
    to slots at each instant, on their own: after the reversal they agree with the GCS's.
    A follower not heard at an instant (its track ended first) gets no slot then, and the
    others keep theirs (it had matched every follower to the mission's own slots, and read
    a 9 m peak in a formed hold on ArduCopter SITL)."""
    tlog = tmp_path / "gcs.tlog"
    gcs = {p["segment"]: p for p in fly_offline(REVERSAL, tlog=tlog).summary["formation"]["phases"]}
    own = [p for p in figures(tlog, REVERSAL)["phases"] if p["start"] >= 32.0]
    assert [p["label"] for p in own] == ["decelerate", "hold"]  # slowing, formed again
    for theirs in own:
        mine = gcs[theirs["segment"]]
        assert abs(mine["rms_all"] - theirs["rms_all"]) < 0.02, (mine, theirs)
    where = np.array([[[0.0, 1.0, -3.0], [np.nan] * 3, [0.0, -1.0, -3.0]]])
    slots = np.array([[[0.0, -1.0, -3.0], [5.0, 5.0, -3.0], [0.0, 1.1, -3.0]]])
    matched = _assigned(where, slots)
    np.testing.assert_array_equal(matched[0, 0], slots[0, 2])
    np.testing.assert_array_equal(matched[0, 2], slots[0, 0])
    assert np.isnan(matched[0, 1]).all()


def block(n: int) -> Mission:
    """A leader and ``n - 1`` followers in rows of 16 behind it, 2 m apart (bench/scale.py's
    layout), the leader up to 2 m/s, on 10 s and through 12 s of a gentle turn."""
    vehicles = [{"name": "leader", "sysid": 1, "role": "leader", "start": [0.0, 0.0, -5.0]}]
    width = min(n - 1, 16)
    for i in range(n - 1):
        row, col = divmod(i, 16)
        slot = [-2.0 * (row + 1), 2.0 * (col - (width - 1) / 2), 0.0]
        vehicles.append({"name": f"f{i + 2}", "sysid": i + 2, "role": "follower", "slot": slot,
                         "start": [slot[0], slot[1], -5.0]})  # fmt: skip
    segments = [
        {"type": "accelerate", "duration": 4.0, "forward": 0.5},
        {"type": "constant", "duration": 10.0},
        {"type": "turn", "duration": 12.0, "rate": 2.0, "ramp": 2.0},
        {"type": "hold", "duration": 2.0},
    ]
    return parse_mission({
        "name": f"block_{n}", "end_action": "hold", "vehicles": vehicles,
        "formation": {"min_spacing": 1.0, "reassign": False},
        "leader": {"mode": "scripted", "heading": 0.0, "segments": segments},
    })  # fmt: skip


@pytest.mark.parametrize(
    ("silent_for", "every", "apart"),
    [((0.8, 0.8), 0.5, 1.2), ((2.0, 3.0), 1.0, 0.8)],
    ids=["briefly", "for_seconds"],
)
def test_followers_falling_silent_in_a_dense_moving_block_are_not_run_into(
    silent_for, every, apart
):
    """33 vehicles 2 m apart flying at 2 m/s; from 2 s into the formation, every ``every``
    s another follower's telemetry is lost for ``silent_for`` s (a simulator or a radio
    falling behind: seen at 254 vehicles live). Each flies on with its slot's motion
    while stale (``gcs.follower_coast``, 3 s) and is reckoned on what it is sent, so
    nobody is run into, by the simulator's own positions: every two vehicles stay 1.2 m
    apart with silences of 0.8 s (held at once instead, a follower stopping in the block
    was run into by the one behind it: 0.35 m), 0.8 m with silences of 2-3 s, another follower
    each time, while the formation flies (0.88-1.87 m over six seeds; held after 1 s of
    coasting, 0.26-0.70 m)."""
    mission = block(33)
    rng = random.Random(1)
    silent: dict[int, float] = {}  # sysid: until (simulation time)
    seen = {"next": 0.0, "closest": math.inf, "silences": 0}

    def keep(t, sysid, frame):
        return t >= silent.get(sysid, -math.inf)

    def on_frame(sim, station):
        start = station.manager.formation_start
        if start is None or sim.t < start + 0.5:
            return
        flying = start + 2.0 <= sim.t <= start + station.manager.profile.duration
        if flying and sim.t >= seen["next"]:  # another follower, not one silent now
            seen["next"] = sim.t + every
            heard = [s for s in range(2, mission_size + 1) if sim.t >= silent.get(s, 0.0)]
            silent[rng.choice(heard)] = sim.t + rng.uniform(*silent_for)
            seen["silences"] += 1
        d, _ = cKDTree(sim.vehicles.pos[:, :2]).query(sim.vehicles.pos[:, :2], k=2)
        seen["closest"] = min(seen["closest"], float(d[:, 1].min()))

    mission_size = len(mission.vehicles)
    result = fly_offline(mission, on_frame=on_frame, keep=keep)
    assert result.summary["phase"] == "done" and result.summary["lost"] == []
    assert seen["silences"] >= 20, seen
    assert seen["closest"] >= apart, seen
