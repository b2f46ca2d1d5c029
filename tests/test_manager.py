"""The formation manager against simulated vehicles, in process (flights.run.fly_offline).

The same code paths as a live flight (encoded MAVLink both ways), on a
simulated clock: sequencing per flavour, the paper's figures, and the
failsafes (leader stale, follower drop-out, shutdown, missing vehicle).
"""

import copy
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from conftest import assert_paper_figures

from flights.run import fly_offline
from gcs.__main__ import exit_status
from gcs.autopilots import IGNORE_POS
from gcs.manager import Manager
from mission.loader import load_mission
from mission.model import Segment
from mission.wire import FrameDecoder, mavlink
from vehicle_sim.autopilot import Options, Param

ROOT = Path(__file__).resolve().parent.parent
PAPER = load_mission(ROOT / "mission" / "paper_table3.yaml")
GUIDED = {"ardupilot": 4, "px4": 6 << 16}
HOLD = {"ardupilot": 5, "px4": (4 << 16) | (3 << 24)}


def short(mission=PAPER, seconds=20.0, **kw):
    """The paper's vehicles on a straight 1.5 m/s leg of ``seconds``."""
    leader = replace(
        mission.leader,
        segments=(Segment("constant", seconds, velocity=(1.5, 0.0), label="uniform"),),
    )
    return replace(mission, leader=leader, **kw)


def manager_in_formation(seconds: float, flavour: str = "ardupilot"):
    """The GCS's manager ``seconds`` into the formation of a short straight leg, flown
    offline (the flight stopped there)."""
    got = {}

    def stop_when(sim, station):
        m = station.manager
        if m.formation_start is not None and sim.t > m.formation_start + seconds:
            got["manager"] = m
            return True
        return False

    fly_offline(short(seconds=10.0), flavour=flavour, stop_when=stop_when)
    return got["manager"]


class Recorder:
    """on_frame hook: per-frame history of every simulated vehicle and of the manager."""

    def __init__(self):
        self.rows = []

    def __call__(self, sim, station):
        m = station.manager
        t_rel = sim.t - m.formation_start if m.formation_start is not None else None
        self.rows.append(
            {
                "t": sim.t,
                "t_rel": t_rel,
                "phase": m.phase,
                "modes": [ap.mode for ap in sim.autopilots],
                "armed": [ap.armed for ap in sim.autopilots],
                "pos": sim.vehicles.pos.copy(),
                "vel": sim.vehicles.vel.copy(),
                "setpoint_vel": [
                    None
                    if ap.setpoint is None or ap.setpoint.vel is None
                    else ap.setpoint.vel.copy()
                    for ap in sim.autopilots
                ],
                "errors": m.last_errors.copy(),
                # where the GCS took each vehicle to be at its last cycle (mission order),
                # and the followers it reckons (follower order; NaN: seen)
                "seen": None if m.cycle is None else m.cycle.pos.copy(),
                "reckoned": np.where(m._reckoning[:, None], m._reckoned_pos, np.nan),
            }
        )

    def at(self, t_rel):
        return next(r for r in self.rows if r["t_rel"] is not None and r["t_rel"] >= t_rel)

    def once_at(self, t_rel, action):
        """An on_frame hook: record every frame, and call ``action(sim)`` once, at the first
        frame ``t_rel`` s or more into the formation; its simulation time in ``self.acted``."""
        self.acted = None

        def on_frame(sim, station):
            self(sim, station)
            now = self.rows[-1]["t_rel"]
            if now is not None and now >= t_rel and self.acted is None:
                self.acted = sim.t
                action(sim)

        return on_frame

    def between(self, a, b):
        return [r for r in self.rows if r["t_rel"] is not None and a <= r["t_rel"] < b]


@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
def test_paper_formation_figures_in_process(flavour):
    result = fly_offline(PAPER, flavour=flavour)
    assert result.summary["phase"] == "done"
    assert_paper_figures(result.summary["formation"])


@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
def test_every_vehicle_is_armed_guided_and_up_when_the_formation_starts(flavour):
    rec = Recorder()
    result = fly_offline(short(seconds=5.0), flavour=flavour, on_frame=rec)
    assert result.summary["phase"] == "done"
    start = rec.at(0.0)
    assert all(start["armed"])
    assert all(mode == GUIDED[flavour] for mode in start["modes"])
    assert np.all(start["pos"][:, 2] < -2.8)  # 3 m up (NED)
    # the end action (hold) is confirmed on every vehicle
    assert all(mode == HOLD[flavour] for mode in rec.rows[-1]["modes"])


def test_px4_offboard_comes_after_streamed_setpoints_and_before_arming():
    rec = Recorder()
    fly_offline(short(seconds=2.0), flavour="px4", on_frame=rec)
    first_offboard = next(r["t"] for r in rec.rows if GUIDED["px4"] in r["modes"])
    first_armed = next(r["t"] for r in rec.rows if any(r["armed"]))
    # PX4 refuses OFFBOARD without a recent setpoint: that it was entered at all
    # shows the pre-stream; arming follows it
    assert first_offboard < first_armed


@pytest.mark.parametrize(("action", "value"), [("hold", 5), ("land", 4)])
def test_px4_offboard_loss_action_is_set_and_read_back_before_arming(action, value):
    """Real PX4 with no RC goes to Return when setpoints stop (it would fly every follower
    home across the others): the GCS sets COM_OBL_RC_ACT and waits for it to read back."""
    mission = short(seconds=2.0, gcs=replace(PAPER.gcs, setpoint_loss=action))
    values = []

    def watch(sim, station):
        values.append((any(ap.armed for ap in sim.autopilots),
                       [ap.params["COM_OBL_RC_ACT"].value for ap in sim.autopilots]))  # fmt: skip

    result = fly_offline(mission, flavour="px4", on_frame=watch)
    assert result.summary["phase"] == "done"
    assert all(v == [value] * 5 for armed, v in values if armed)
    assert values[0][1] == [0] * 5  # PX4's default before the GCS set it


def test_an_older_px4_gets_com_obl_act_and_one_with_neither_is_never_armed(caplog):
    """PX4 before v1.14 knows only COM_OBL_ACT (1 is hold), tried after COM_OBL_RC_ACT; a
    vehicle that confirms neither is left disarmed, and the GCS says why."""

    def older(sim):
        for i, ap in enumerate(sim.autopilots):
            if ap.params.pop("COM_OBL_RC_ACT", None) is not None and i != 1:
                ap.params["COM_OBL_ACT"] = Param(0, mavlink.MAV_PARAM_TYPE_INT32)

    rec = Recorder()
    result = fly_offline(
        short(seconds=2.0), flavour="px4", on_frame=lambda sim, st: (older(sim), rec(sim, st)),
        limit=40.0,
    )  # fmt: skip
    assert result.station.manager.formation_start is None  # never all ready
    sim = result.simulator
    assert [ap.params.get("COM_OBL_ACT", Param(None)).value for ap in sim.autopilots] == [
        1,
        None,
        1,
        1,
        1,
    ]
    assert not any(r["armed"][1] for r in rec.rows), "no loss action, no arming"
    assert any(r["armed"][0] for r in rec.rows)
    assert any("cannot set its setpoint-loss action" in m for m in caplog.messages)


def test_a_vehicle_never_ready_ends_the_bring_up_with_the_others_holding():
    """gcs.prepare_timeout: a follower that can never be armed (a PX4 that confirms no
    setpoint-loss action) does not keep the fleet waiting forever. The GCS names it with
    the step it is stuck at, every vehicle in the air holds, and the flight fails."""

    def no_loss_action(sim):
        sim.autopilots[1].params.pop("COM_OBL_RC_ACT", None)

    rec = Recorder()
    mission = short(seconds=2.0, gcs=replace(PAPER.gcs, prepare_timeout=25.0))
    result = fly_offline(
        mission, flavour="px4", on_frame=lambda sim, st: (no_loss_action(sim), rec(sim, st)),
        limit=60.0,
    )  # fmt: skip
    summary = result.summary
    assert summary["phase"] == "done" and result.station.manager.formation_start is None
    assert summary["end_reason"].startswith("not ready within 25 s: follower1 (2) at loss-action")
    assert exit_status(summary)[0] == 1
    last = rec.rows[-1]
    assert last["t"] < 40.0  # ended soon after the timeout, not at the run's limit
    airborne = [i for i in range(5) if last["armed"][i]]
    assert airborne and 1 not in airborne
    assert all(last["modes"][i] == HOLD["px4"] for i in airborne)
    assert all(np.linalg.norm(last["vel"][i]) < 0.3 for i in airborne)


def test_arducopter_mode_overridden_after_boot_is_set_again():
    rec = Recorder()
    options = Options(estimate_delay=6.0, mode_override_time=4.0)
    result = fly_offline(short(seconds=2.0), flavour="ardupilot", options=options, on_frame=rec)
    assert result.summary["phase"] == "done"
    leader_modes = [r["modes"][0] for r in rec.rows]
    first_guided = leader_modes.index(4)
    assert rec.rows[first_guided]["t"] < 4.0  # asked early ...
    assert 0 in leader_modes[first_guided:]  # ... overridden back to STABILIZE at 4 s ...
    assert rec.at(0.0)["modes"][0] == 4  # ... and set to GUIDED again


def test_arming_is_retried_until_the_position_estimate_is_ready():
    rec = Recorder()
    result = fly_offline(short(seconds=2.0), options=Options(estimate_delay=15.0), on_frame=rec)
    assert result.summary["phase"] == "done"
    first_armed = next(r["t"] for r in rec.rows if any(r["armed"]))
    assert first_armed >= 15.0
    texts = [t for _, _, t in result.station.manager.fleet.vehicles[1].texts]
    assert any(t.startswith("PreArm") for t in texts)


def test_stale_leader_makes_followers_hold_until_it_is_back():
    """With gcs.leader_coast 0 the followers hold as soon as the leader is stale."""
    rec = Recorder()
    gap = (10.0, 13.0)  # formation time, s

    def keep(t, sysid, frame):
        return not (
            sysid == 1
            and rec.rows
            and rec.rows[-1]["t_rel"] is not None
            and gap[0] <= rec.rows[-1]["t_rel"] < gap[1]
        )

    mission = short(seconds=30.0, gcs=replace(PAPER.gcs, leader_coast=0.0))
    result = fly_offline(mission, on_frame=rec, keep=keep)
    assert result.summary["phase"] == "done"
    # from 0.5 s after the leader went quiet, every follower is told zero velocity
    for row in rec.between(gap[0] + 0.6, gap[1]):
        for sp in row["setpoint_vel"][1:]:
            assert sp is not None and np.allclose(sp, 0.0)
    # ... and they have stopped by the end of the gap (not chasing the last state)
    end = rec.at(gap[1] - 0.05)
    assert np.all(np.linalg.norm(end["vel"][1:, :2], axis=1) < 0.2)
    # the formation is back within 0.3 m some seconds after the leader returns
    assert np.all(rec.at(gap[1] + 10.0)["errors"] < 0.3)


def test_a_leader_telemetry_stall_in_the_turn_does_not_misread_the_formation():
    """The leader's telemetry held up for 0.45 s in the turn, then delivered in one bunch
    (a loaded machine, a stalled link): the GCS runs a cycle on each old sample, bringing
    it to the cycle instant, its position and its course alike, so the errors it reads
    are the true ones (recomputed from the simulator's truth), not those of a course
    0.45 s behind (0.1 rad at 12 deg/s: 0.2 m on a slot 2 m out)."""
    rec = Recorder()
    gap = (40.0, 40.45)  # formation time, s: mid-turn
    held: list[bytes] = []
    decoder = FrameDecoder()

    def keep(t, sysid, frame):
        t_rel = rec.rows[-1]["t_rel"] if rec.rows else None
        if sysid == 1 and t_rel is not None and gap[0] <= t_rel < gap[1]:
            held.append(frame)
            return False
        return True

    def on_frame(sim, station):
        rec(sim, station)
        if held and rec.rows[-1]["t_rel"] >= gap[1]:
            index = {spec.sysid: i for i, spec in enumerate(sim.specs)}
            for frame in held:
                for msg, raw in decoder.feed(frame):
                    for sysid, out in station.receive(msg, raw, sim.t):
                        sim.deliver(index[sysid], out)
                    rec(sim, station)
            held.clear()

    fly_offline(PAPER, on_frame=on_frame, keep=keep, limit=120.0)
    slots = np.array([v.slot for v in PAPER.followers])[:, :2]
    worst = 0.0
    for row in rec.between(gap[1], gap[1] + 0.1):
        pos, vel = row["pos"][:, :2], row["vel"][:, :2]
        course = math.atan2(vel[0, 1], vel[0, 0])
        c, s_ = math.cos(course), math.sin(course)
        truth = np.linalg.norm(pos[0] + slots @ np.array([[c, s_], [-s_, c]]) - pos[1:], axis=1)
        worst = max(worst, float(np.max(np.abs(row["errors"] - truth))))
    # what is left: in a bunch each sample is placed CLOCK_DRIFT (+ the drift measured)
    # later than the one before (the envelope's allowed rise, gcs/fleet.py), 0.025 s by
    # the bunch's end, 0.05 m at the leader's 2.6 m/s (measured 0.049 m; 0.26 m before
    # the course was brought forward too)
    assert worst <= 0.08


def test_a_scripted_leader_out_of_contact_is_flown_on_its_script_then_held(caplog):
    """The leader's telemetry lost for 5 s (the GCS still flies it along its script): for
    gcs.leader_coast (2 s here) past stale the followers fly on where the script puts
    it, keeping the formation; then they hold; once it is back the formation re-forms."""
    rec = Recorder()
    gap = (10.0, 15.0)

    def keep(t, sysid, frame):
        t_rel = rec.rows[-1]["t_rel"] if rec.rows else None
        return not (sysid == 1 and t_rel is not None and gap[0] <= t_rel < gap[1])

    mission = short(seconds=30.0, gcs=replace(PAPER.gcs, leader_coast=2.0))
    with caplog.at_level("INFO", logger="gcs.manager"):
        fly_offline(mission, on_frame=rec, keep=keep)
    assert "leader is stale: followers fly on its script for up to 2.0 s" in caplog.text
    assert "leader is stale: followers hold" in caplog.text
    coasting = rec.between(gap[0] + 0.6, gap[0] + 2.4)
    for row in coasting:
        for sp in row["setpoint_vel"][1:]:
            assert sp is not None and np.hypot(sp[0], sp[1]) > 1.0  # flying on, not held
        assert np.all(row["errors"] < 0.3)
    # the errors the GCS read on the script are the true ones: the leader flew it
    slots = np.array([v.slot for v in mission.followers])[:, :2]
    for row in coasting:
        truth = np.linalg.norm(row["pos"][0, :2] + slots - row["pos"][1:, :2], axis=1)
        assert np.all(np.abs(truth - row["errors"]) < 0.05)
    for row in rec.between(gap[0] + 2.6, gap[1]):
        for sp in row["setpoint_vel"][1:]:
            assert sp is not None and np.allclose(sp, 0.0)
    assert np.all(rec.at(gap[1] + 10.0)["errors"] < 0.3)


def test_a_leader_whose_time_goes_back_restarts_the_law_and_the_formation_flies_on(caplog):
    """A leader's time_boot_ms starting again from zero in flight (the law refuses time
    that goes backwards): the law restarts on the new time, no cycle fails, and the
    followers keep their slots."""
    rec = Recorder()

    def restart_clock(sim):
        sim.endpoints[0]._ms = lambda t: round((t - rec.acted) * 1000.0) & 0xFFFFFFFF

    with caplog.at_level("INFO", logger="gcs.manager"):
        result = fly_offline(short(seconds=15.0), on_frame=rec.once_at(6.0, restart_clock))
    assert result.summary["phase"] == "done" and result.summary["cycle_errors"] == 0
    assert "leader's time went back" in caplog.text
    after = rec.between(6.5, 14.5)
    assert after and max(np.nanmax(r["errors"]) for r in after) < 0.3


def test_a_leader_taken_out_of_guided_makes_the_followers_hold(caplog):
    """Someone switches the leader to LOITER (an RC pilot, another GCS, a reboot): its
    state no longer follows the GCS's script, so the followers hold as soon as its next
    HEARTBEAT (1 Hz) shows the mode."""
    rec = Recorder()

    def to_hold(sim):
        sim.autopilots[0].set_mode(sim.t, HOLD["ardupilot"])

    with caplog.at_level("INFO", logger="gcs.manager"):
        fly_offline(short(seconds=12.0), on_frame=rec.once_at(6.0, to_hold))
    assert "leader is out of its guided mode: followers hold" in caplog.text
    for row in rec.between(7.1, 9.0):
        for sp in row["setpoint_vel"][1:]:
            assert sp is not None and np.allclose(sp, 0.0)


def test_a_failing_cycle_holds_every_follower_within_half_a_second(monkeypatch, caplog):
    """The law raising on every cycle (any bug) leaves no follower on its last command:
    zero velocity from the first failed cycle, the failure logged once and counted."""
    import gcs.manager

    rec = Recorder()
    real_step = gcs.manager.formation.step

    def failing_step(*args, **kw):
        t_rel = rec.rows[-1]["t_rel"] if rec.rows else None
        if t_rel is not None and t_rel >= 5.0:
            raise RuntimeError("injected")
        return real_step(*args, **kw)

    monkeypatch.setattr(gcs.manager.formation, "step", failing_step)
    with caplog.at_level("INFO", logger="gcs.manager"):
        result = fly_offline(short(seconds=10.0), on_frame=rec)
    assert result.summary["cycle_errors"] > 50
    assert caplog.text.count("formation cycle failed: followers hold") == 1
    assert not np.allclose(rec.at(4.9)["setpoint_vel"][1], 0.0)  # flying before
    for row in rec.between(5.5, 9.9):  # (the flight ends at 10 s)
        for sp in row["setpoint_vel"][1:]:
            assert sp is not None and np.allclose(sp, 0.0)
    assert np.all(np.linalg.norm(rec.at(9.9)["vel"][1:, :2], axis=1) < 0.2)


@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
def test_a_supervision_fault_ends_the_flight_in_a_hold_and_fails_it(flavour, monkeypatch, caplog):
    """A bug outside the control cycle (here the loss watch raising 5 s into the
    formation) does not kill the GCS with the followers on their last command: the
    traceback is logged once, every vehicle gets zero velocity and its hold mode, and the
    flight ends ``failed`` saying why (exit status 1)."""
    import gcs.manager

    rec = Recorder()
    real_watch = gcs.manager.Manager._watch_for_losses

    def failing_watch(self, now):
        t_rel = rec.rows[-1]["t_rel"] if rec.rows else None
        if t_rel is not None and t_rel >= 5.0:
            raise RuntimeError("injected")
        return real_watch(self, now)

    monkeypatch.setattr(gcs.manager.Manager, "_watch_for_losses", failing_watch)
    with caplog.at_level("INFO", logger="gcs.manager"):
        result = fly_offline(short(seconds=20.0), flavour=flavour, on_frame=rec, after=8.0)
    s = result.summary
    assert s["phase"] == "failed" and s["tick_errors"] == 1, s["end_reason"]
    assert s["end_reason"] == "ground station fault: RuntimeError: injected"
    assert caplog.text.count("ground station fault: every vehicle holds") == 1
    assert "Traceback" in caplog.text and "injected" in caplog.text
    assert exit_status(s) == (1, f"the flight did not complete (failed: {s['end_reason']})")
    assert not np.allclose(rec.at(4.9)["setpoint_vel"][1], 0.0)  # flying before
    row = rec.at(5.2)
    for sp, mode in zip(row["setpoint_vel"][1:], row["modes"][1:], strict=True):
        assert mode == HOLD[flavour] or (sp is not None and np.allclose(sp, 0.0)), (sp, mode)
    last = rec.rows[-1]
    assert all(mode == HOLD[flavour] for mode in last["modes"]) and all(last["armed"])
    assert np.all(np.linalg.norm(last["vel"][:, :2], axis=1) < 0.1)


@pytest.mark.parametrize("coast", [None, 1.0], ids=["default", "coast_1s"])
@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
def test_follower_drop_out_is_reported_coasted_held_and_rejoins(flavour, coast, caplog):
    """A follower's telemetry lost for 3 s: stale after gcs.stale_timeout (0.5 s), it flies
    on with its slot's motion (the leader's 1.5 m/s) for gcs.follower_coast while the
    others fly on: by default (3 s, held only as it is named lost) for the whole gap;
    with 1 s, then told zero velocity. Commanded again when it is back. Meanwhile the
    GCS reckons it on what it sends it: within 0.5 m of where it really is (its position
    target on PX4 moves on with it, so it does fly its slot's motion)."""
    rec = Recorder()
    gap = (8.0, 11.0)

    def keep(t, sysid, frame):
        t_rel = rec.rows[-1]["t_rel"] if rec.rows else None
        return not (sysid == 2 and t_rel is not None and gap[0] <= t_rel < gap[1])

    mission = short(seconds=25.0)
    if coast is not None:
        mission = replace(mission, gcs=replace(mission.gcs, follower_coast=coast))
    with caplog.at_level("INFO", logger="gcs.manager"):
        result = fly_offline(mission, flavour=flavour, on_frame=rec, keep=keep)
    assert "follower1 (2) is stale" in caplog.text and "follower1 (2) rejoined" in caplog.text
    assert result.summary["lost"] == []  # 2.5 s stale: under LOST_AFTER
    flown = gap[1] if coast is None else gap[0] + 0.5 + coast  # on its slot's motion until
    for row in rec.between(gap[0] + 0.6, flown - 0.1):
        np.testing.assert_allclose(row["setpoint_vel"][1], [1.5, 0.0, 0.0], atol=0.05)
    assert rec.at(flown - 0.1)["vel"][1, 0] > 1.3  # it flies them
    for row in rec.between(gap[0] + 0.6, gap[1]):
        truth = row["pos"][1] - row["pos"][0]  # from the leader, fresh all along
        taken = row["reckoned"][0] - row["seen"][0]
        assert np.hypot(*(taken - truth)[:2]) < 0.5, (row["t_rel"], taken, truth)
        assert not np.allclose(row["setpoint_vel"][2], 0.0)  # the others fly on
    for row in rec.between(flown + 0.1, gap[1]):
        assert np.allclose(row["setpoint_vel"][1], 0.0)  # held while unseen
    assert not np.allclose(rec.at(gap[1] + 0.5)["setpoint_vel"][1], 0.0)  # commanded again
    assert rec.at(gap[1] + 8.0)["errors"][0] < 0.3


@pytest.mark.parametrize(
    ("silent", "held_from"), [(None, 11.0), ((8.0, 9.0), 11.5)], ids=["late", "stale_then_late"]
)
def test_a_late_follower_coasts_from_when_it_was_last_seen(monkeypatch, silent, held_from):
    """Follower 1 is late (its TIMESYNC answers taken to come back 5 s late) from 8 s to
    14 s into the formation: it flies its slot's motion (the leader's 1.5 m/s) for
    gcs.follower_coast (3 s) from when it was last seen, then is held while still late.
    Found late at 8 s it is held from 11 s; stale from 8.5 s (its telemetry lost from
    8 s to 9 s) and then found late, from 11.5 s: it coasts once, not again from 9 s."""
    rec = Recorder()
    late_at = 9.0 if silent else 8.0
    late = Manager._late

    def late_then(self, s, now):
        if s.sysid == 2 and late_at <= self._t_rel(now) < 14.0:
            s.round_trip = 5.0  # until the next answer, which is on time
        return late(self, s, now)

    monkeypatch.setattr(Manager, "_late", late_then)

    def keep(t, sysid, frame):
        t_rel = rec.rows[-1]["t_rel"] if rec.rows else None
        return not (silent and sysid == 2 and t_rel is not None and silent[0] <= t_rel < silent[1])

    fly_offline(short(seconds=25.0), on_frame=rec, keep=keep)
    for row in rec.between(8.1, held_from - 0.1):
        np.testing.assert_allclose(row["setpoint_vel"][1], [1.5, 0.0, 0.0], atol=0.05)
    for row in rec.between(held_from + 0.1, 14.0):
        assert np.allclose(row["setpoint_vel"][1], 0.0), row["t_rel"]  # held while late
    assert not np.allclose(rec.at(15.5)["setpoint_vel"][1], 0.0)  # on time: flown again


def test_a_vehicle_out_of_hand_for_3_s_is_lost_and_the_gcs_fails():
    rec = Recorder()

    def keep(t, sysid, frame):
        t_rel = rec.rows[-1]["t_rel"] if rec.rows else None
        return not (sysid == 3 and t_rel is not None and t_rel >= 6.0)

    result = fly_offline(short(seconds=15.0), on_frame=rec, keep=keep)
    assert result.summary["lost"] == ["follower2"]
    status, why = exit_status(result.summary)
    assert status == 1 and "follower2" in why
    assert exit_status(fly_offline(short(seconds=15.0)).summary) == (0, "ok")


def test_a_formation_that_never_forms_fails_the_gcs():
    summary = fly_offline(short(seconds=1.5)).summary  # too short to form (held 3 s)
    assert summary["phase"] == "done" and summary["formation"]["time_to_form"] is None
    assert exit_status(summary) == (1, "the formation never formed")


@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
def test_shutdown_leaves_every_vehicle_holding(flavour):
    rec = Recorder()

    def stop_when(sim, station):
        m = station.manager
        return m.formation_start is not None and sim.t - m.formation_start >= 6.0

    result = fly_offline(
        short(seconds=40.0), flavour=flavour, on_frame=rec, stop_when=stop_when, after=8.0
    )
    assert result.summary["end_reason"] == "shutdown"
    last = rec.rows[-1]
    assert all(mode == HOLD[flavour] for mode in last["modes"])
    assert all(last["armed"])  # still flying, holding
    assert np.all(np.linalg.norm(last["vel"][:, :2], axis=1) < 0.1)  # not flying the last velocity
    assert np.all(last["pos"][:, 2] < -2.5)


def test_end_action_land_puts_everyone_down_disarmed():
    rec = Recorder()
    result = fly_offline(short(seconds=3.0, end_action="land"), on_frame=rec)
    assert result.summary["phase"] == "done"
    last = rec.rows[-1]
    assert not any(last["armed"])
    assert np.all(last["pos"][:, 2] > -0.01)


def test_a_vehicle_that_never_appears_fails_the_flight_by_name():
    mission = short(seconds=2.0, gcs=replace(PAPER.gcs, connect_timeout=5.0))
    result = fly_offline(mission, keep=lambda t, sysid, frame: sysid != 5, limit=30.0)
    assert result.summary["phase"] == "failed"
    assert "follower4 (sysid 5)" in result.summary["end_reason"]


def test_same_mission_flies_the_same_way_twice():
    a = fly_offline(short(seconds=5.0))
    b = fly_offline(short(seconds=5.0))
    assert a.summary == b.summary
    assert math.isclose(a.sim_time, b.sim_time)


@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
def test_a_gcs_started_against_an_airborne_fleet_attaches_and_flies_the_formation(flavour):
    """The GCS dies 5 s into the formation; 4 s later a new one starts against the fleet
    in the air (ArduCopter braked and holding in GUIDED, PX4 holding after its offboard
    loss). It takes nobody off again: every vehicle is attached where it flies, and the
    formation is flown and formed from there."""
    rows, stations = [], []

    def hook(sim, station):
        if station not in stations:
            stations.append(station)
        taking_off = [a.flight.taking_off for a in sim.autopilots]
        rows.append((sim.t, sim.vehicles.pos.copy(), taking_off))

    result = fly_offline(short(seconds=15.0), flavour=flavour, restart=(5.0, 4.0), on_frame=hook)
    s = result.summary
    assert s["phase"] == "done" and s["lost"] == [], s["end_reason"]
    assert len(stations) == 2 and result.station is stations[1]
    assert s["attached"] == sorted(v.name for v in PAPER.vehicles)
    assert s["formation"]["time_to_form"] is not None
    killed = stations[0].manager.formation_start + 5.0
    after = [r for r in rows if r[0] >= killed]
    assert not any(any(r[2]) for r in after)  # no takeoff after the restart
    up = np.array([-r[1][:, 2] for r in after])
    assert np.all(up > 2.5) and np.all(up < 3.5)  # at their altitude throughout


@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
def test_when_the_gcs_dies_every_vehicle_stops_alike_and_no_follower_overruns_the_leader(
    flavour,
):
    """The GCS killed 5 s into a 1.5 m/s leg (nothing more is sent). An ArduPilot leader
    is flown by velocity like the followers, so every vehicle coasts GUID_TIMEOUT and
    brakes the same way (flown by a position target it flew 0.6 m back to it while its
    followers braked and one passed it). PX4 keeps the last setpoints for COM_OF_LOSS_T,
    then holds: its leader is on a position + velocity target and every follower's
    velocity carries its own position as a target, so all slow towards their last
    targets alike and no follower closes in on the leader by more than 0.15 m (flown by
    velocity alone they coasted on and closed in by 0.3-0.41 m; on PX4 SIH one came
    within 0.58 m). None flies back more than 0.4 m, every follower stays behind the
    leader along its course, all stop within 8 s, and no two come within 0.7 m."""
    rec = Recorder()
    fly_offline(short(seconds=30.0), flavour=flavour, restart=(5.0, 12.0), on_frame=rec)
    died = rec.at(5.0)["t"]  # the first GCS's formation time, until the new one starts
    dead = [r for r in rec.rows if died <= r["t"] < died + 12.0]
    t = np.array([r["t"] for r in dead]) - died
    pos, vel = np.array([r["pos"] for r in dead]), np.array([r["vel"] for r in dead])
    course = vel[0, 0, :2] / np.linalg.norm(vel[0, 0, :2])  # the leader's, as the GCS died
    travel = (pos[:, :, :2] - pos[0, :, :2]) @ course  # each vehicle's, m
    back = travel.max(axis=0) - travel[-1]
    assert np.all(back <= 0.4), back
    along = (pos[:, 1:, :2] - pos[:, :1, :2]) @ course  # each follower ahead of the leader, m
    assert np.all(along < 0.0), along.max(axis=0)
    if flavour == "px4":
        closed_in = along.max(axis=0) - along[0]
        assert np.all(closed_in <= 0.15), closed_in
    speed = np.linalg.norm(vel[:, :, :2], axis=2)
    moving = np.flatnonzero((speed >= 0.2).any(axis=1))
    assert t[moving[-1]] <= 8.0, speed[-1]
    gaps = np.linalg.norm(pos[:, :, None, :] - pos[:, None, :, :], axis=3)
    every = np.arange(pos.shape[1])
    gaps[:, every, every] = np.inf
    assert gaps.min() >= 0.7, gaps.min()


def test_a_scripted_leader_flown_by_velocity_is_held_to_its_scripts_altitude():
    """ArduCopter's scripted leader is flown by velocity, its altitude held by the GCS: 1/s
    on its height off the script's (its sample brought to now), at most 0.5 m/s either
    way, and none while its telemetry is stale (Manager._climb)."""
    m = manager_in_formation(2.0)
    leader = copy.copy(m.fleet.leader)
    leader.local_vel = np.zeros(3)
    now = leader.sample_at
    script = np.array([0.0, 0.0, -3.0])  # the script's point now, local NED
    for down, climb in ((-3.0, 0.0), (-2.8, -0.2), (-1.0, -0.5), (-3.3, 0.3), (-6.0, 0.5)):
        leader.local_pos = np.array([0.0, 0.0, down])
        assert m._climb(leader, now, script) == pytest.approx(climb), down
    leader.local_vel = np.array([0.0, 0.0, 0.4])  # sinking: where it is by now counts
    leader.local_pos = np.array([0.0, 0.0, -3.0])
    later = now + 0.25
    assert m._climb(leader, later, script) == pytest.approx(-0.1)  # 0.4 m/s x 0.25 s
    leader.local_vel = np.zeros(3)
    leader.local_pos = np.array([0.0, 0.0, -1.0])
    assert m._climb(leader, now + m.gcs.stale_timeout + 0.1, script) == 0.0  # stale: none
    m._leader_climb = -0.3  # what the leader was last sent on top of its script ...
    assert m._plan(now).vel[2] == -0.3  # ... is the followers' feedforward too


@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
def test_a_kept_alive_setpoint_moves_its_position_target_on(flavour):
    """When the leader's telemetry is late, every follower's last setpoint is sent again.
    On PX4 each carries its own position as a target (where it is half a cycle on): sent
    again as it was, a target left behind would pull the follower back, so it is moved on
    at the setpoint's velocity to the time it is sent. ArduCopter's, velocity alone, go
    again as they were."""
    m = manager_in_formation(3.0, flavour)
    now = m._last_cycle + 0.3
    sent = dict(m._keep_alive(now))
    assert sent.keys() == m._follower_out.keys() and len(sent) == 4
    for sysid, first in m._follower_out.items():
        again = sent[sysid]
        if flavour == "ardupilot":
            assert again is first
            continue
        a, b = first.message(), again.message()
        assert a.type_mask & IGNORE_POS == 0 and b.type_mask == a.type_mask
        for p, v in (("x", "vx"), ("y", "vy"), ("z", "vz")):
            moved = getattr(a, p) + getattr(a, v) * 0.3
            assert getattr(b, p) == pytest.approx(moved, abs=1e-4), (sysid, p)
        assert (b.vx, b.vy, b.vz) == (a.vx, a.vy, a.vz)
        assert b.time_boot_ms > a.time_boot_ms


@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
def test_a_follower_that_reboots_in_flight_is_brought_up_again_and_rejoins(flavour):
    """follower2's flight controller restarts 5 s into the formation: its motors stop and
    it falls, its clock starts again. The others fly on; it is brought up again from
    the ground the way it was at first (never sent a formation setpoint meanwhile, which
    would cancel its takeoff) and flies back into its slot; the flight completes."""
    rec = Recorder()
    result = fly_offline(
        short(seconds=45.0), flavour=flavour, on_frame=rec.once_at(5.0, lambda sim: sim.reboot(2))
    )
    s = result.summary
    assert s["phase"] == "done", s["end_reason"]
    assert s["rejoined"] == ["follower2"] and s["lost"] == []
    assert exit_status(s)[0] == 0
    down = rec.between(5.0, 45.0)
    landed = next(r for r in down if r["pos"][2, 2] > -0.05)  # it fell to the ground
    assert not landed["armed"][2]
    back = next(r for r in down if r["t"] > landed["t"] and r["armed"][2])
    assert back["modes"][2] == GUIDED[flavour]
    # the others kept their slots throughout
    others = [0, 2, 3]  # followers 1, 3, 4 (errors are per follower)
    assert max(np.nanmax(r["errors"][others]) for r in down) < 0.3
    end = rec.between(40.0, 45.0)
    assert end and all(r["errors"][1] < 0.3 for r in end)  # follower2 back in its slot


def test_a_message_is_taken_as_heard_when_it_arrived_not_when_it_was_read() -> None:
    """A sample read at ``now`` that arrived earlier (it waited at the OS while the GCS ran
    a control cycle: the link's kernel receive time) is placed by its arrival; a ``heard``
    after ``now`` (clocks that disagree) is taken as ``now``."""
    m = Manager(PAPER)
    pos = mavlink.MAVLink_local_position_ned_message(5_000, 1.0, 2.0, -3.0, 0.0, 0.0, 0.0)
    pos._header = mavlink.MAVLink_header(0, srcSystem=2, srcComponent=1)
    m.on_message(pos, 10.0, heard=9.97)
    s = m.fleet.vehicles[2]
    assert s.position_at == pytest.approx(9.97)
    assert s.sample_at == pytest.approx(9.97)
    later = mavlink.MAVLink_local_position_ned_message(5_050, 1.0, 2.0, -3.0, 0.0, 0.0, 0.0)
    later._header = mavlink.MAVLink_header(0, srcSystem=2, srcComponent=1)
    m.on_message(later, 10.05, heard=10.2)
    assert s.position_at == pytest.approx(10.05)
    assert s.queued == 0.0
    # read 0.3 s after it came (the GCS starved): its sample is 0.3 s old, and brought
    # forward by that much, but the vehicle is not stale for the GCS's own lateness
    stale = m.gcs.stale_timeout
    s.origin_offset = np.zeros(3)
    for k, (late, forgiven) in enumerate(((0.3, 0.3), (2.0, stale))):
        heard = 10.1 + 3.0 * k  # on time: 5 s after it was taken, as the others
        now = heard + late
        msg = mavlink.MAVLink_local_position_ned_message(
            5_100 + 3_000 * k, 1.0, 2.0, -3.0, 0.0, 0.0, 0.0
        )
        msg._header = mavlink.MAVLink_header(0, srcSystem=2, srcComponent=1)
        m.on_message(msg, now, heard=heard)
        assert s.queued == pytest.approx(late)
        assert s.age(now) == pytest.approx(late, abs=0.03)  # (the lower envelope's placing)
        # ... up to the staleness timeout: a GCS further behind holds its followers
        until = s.sample_at + forgiven + stale
        assert s.stale_at(stale) == pytest.approx(until)
        assert s.fresh(until - 1e-6, stale) and not s.fresh(until + 1e-6, stale)
        assert s.fresh(now, stale) == (late - forgiven <= stale)
