"""The simulator's environment (vehicle_sim/environment.py) and the formation flown in it.

The parts on their own: the steady wind's direction, Dryden gusts' deviation and
correlation, seeded repeatability, telemetry noise, latency and loss. Then the
paper mission in 3 m/s of wind with gusts and noisy telemetry, judged on the
simulator's truth (flights/truth.py), not on the noisy reports.
"""

import math
import re
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from flights.run import fly_offline
from flights.truth import TruthRecorder
from mission.loader import load_mission
from mission.model import DEFAULT_REFERENCE, Environment, Noise, Wind
from mission.wire import FrameDecoder
from vehicle_sim.autopilot import Options
from vehicle_sim.environment import Air, LinkImpairment, TelemetryNoise
from vehicle_sim.simulator import Simulator, VehicleSpec

ROOT = Path(__file__).resolve().parent.parent
PAPER = load_mission(ROOT / "mission" / "paper_table3.yaml")
STRAIGHT = ("uniform", "accelerate forward", "decelerate", "hold")


def test_the_wind_blows_from_where_it_is_said_to():
    """A west wind (from 270°) blows towards the east: +y in NED."""
    air = Air(2, Wind(speed=3.0, direction=math.radians(270)), 0.01, seed=0)
    assert np.allclose(air.sample(), [[0.0, 3.0, 0.0], [0.0, 3.0, 0.0]], atol=1e-12)
    north = Air(1, Wind(speed=2.0, direction=0.0), 0.01, seed=0)
    assert np.allclose(north.sample(), [[-2.0, 0.0, 0.0]])


def test_dryden_gusts_have_their_deviation_and_correlation_from_the_first_frame():
    """Across 400 vehicles with independent gusts: horizontal gusts of the given deviation
    from the first frame on (the filters start stationary), vertical ones half of it, the
    mean the steady wind, and the longitudinal one correlated as exp(−V Δt / L)."""
    wind = Wind(speed=3.0, direction=math.radians(90), gusts=1.0, gust_length=23.0,
                gust_field="per_vehicle")  # fmt: skip
    air = Air(400, wind, 0.01, seed=4)
    samples = np.array([air.sample() for _ in range(300)])  # (T, N, 3), 3 s
    gusts = samples - air.steady
    along = -gusts[..., 1]  # from the east: along the wind is west (−y)
    assert np.std(gusts[0, :, 0]) == pytest.approx(1.0, rel=0.12)
    assert np.std(gusts[0, :, 1]) == pytest.approx(1.0, rel=0.12)
    assert np.std(gusts[-1, :, :2]) == pytest.approx(1.0, rel=0.12)
    assert np.std(gusts[:, :, 2]) == pytest.approx(0.5, rel=0.12)
    assert abs(np.mean(gusts[:, :, :2])) < 0.15
    lag = 100  # 1 s: the longitudinal filter's correlation is exp(-3 / 23)
    r = np.corrcoef(along[0], along[lag])[0, 1]
    assert r == pytest.approx(math.exp(-3.0 / 23.0), abs=0.06)


def test_a_frozen_gust_field_is_met_side_by_side_at_once_and_downwind_later():
    """Wind from the north at 2 m/s: two vehicles abreast (east of each other) meet the
    same gusts; one 4 m further south (downwind) meets each 2 s later."""
    air = Air(3, Wind(speed=2.0, direction=0.0, gusts=0.8), 0.01, seed=3)
    pos = np.array([[0.0, 0.0, -3.0], [0.0, 5.0, -3.0], [-4.0, 0.0, -3.0]])
    got = np.array([air.sample(pos) for _ in range(600)])  # 6 s
    assert np.std(got[:, 0, 0]) > 0.1  # it is gusty
    assert np.allclose(got[:, 0], got[:, 1])
    assert np.allclose(got[200:, 2], got[:-200, 0], atol=1e-9)


def test_the_same_seed_blows_the_same_gusts_and_another_seed_others():
    wind = Wind(speed=3.0, gusts=0.6, gust_field="per_vehicle")
    a, b, c = (Air(5, wind, 0.01, seed) for seed in (1, 1, 2))
    first = np.array([a.sample() for _ in range(50)])
    assert np.array_equal(first, np.array([b.sample() for _ in range(50)]))
    assert not np.allclose(first, np.array([c.sample() for _ in range(50)]))


def test_telemetry_noise_white_and_correlated():
    state = [0.0] * 17
    white = TelemetryNoise(Noise(position=0.1, velocity=0.05), seed=0, sysid=3)
    draws = np.array([white.perturb(state, 0.02 * k)[:6] for k in range(4000)])
    assert np.std(draws[:, :3]) == pytest.approx(0.1, rel=0.05)
    assert np.std(draws[:, 3:]) == pytest.approx(0.05, rel=0.05)
    assert abs(np.corrcoef(draws[:-1, 0], draws[1:, 0])[0, 1]) < 0.05
    slow = TelemetryNoise(Noise(position=0.1, correlation=2.0), seed=0, sysid=3)
    walk = np.array([slow.perturb(state, 0.02 * k)[0] for k in range(20000)])
    assert np.std(walk) == pytest.approx(0.1, rel=0.25)
    assert np.corrcoef(walk[:-50], walk[50:])[0, 1] == pytest.approx(math.exp(-0.5), abs=0.1)
    assert slow.perturb(state, 400.0)[6:] == state[6:]  # attitude untouched


def test_the_link_delays_and_loses_what_it_is_told_to():
    link = LinkImpairment(latency=0.2, loss=0.0, seed=0)
    link.send(1.0, [(0, b"a"), (1, b"b")])
    assert link.arrived(1.19) == []
    assert link.arrived(1.2) == [(0, b"a"), (1, b"b")]
    lossy = LinkImpairment(latency=0.0, loss=0.3, seed=0)
    lossy.send(0.0, [(0, b"x")] * 10000)
    got = len(lossy.arrived(0.0))
    assert got + lossy.lost_up == 10000
    assert lossy.lost_up / 10000 == pytest.approx(0.3, abs=0.02)
    down = sum(lossy.delivered() for _ in range(10000))
    assert down + lossy.lost_down == 10000
    assert lossy.lost_down / 10000 == pytest.approx(0.3, abs=0.02)


def _positions(frames) -> list:
    decoder = FrameDecoder()
    out = []
    for _, frame in frames:
        for msg, _ in decoder.feed(frame):
            if msg.get_type() == "LOCAL_POSITION_NED":
                out.append((msg.time_boot_ms / 1000.0, msg.x, msg.y, msg.z))
    return out


def test_a_simulated_vehicle_reports_noise_late_and_flies_on_the_truth():
    """One px4-flavour vehicle (it streams LOCAL_POSITION_NED by default) on the ground:
    its reports scatter by the noise about where it is, which does not move, and each
    reaches the link the latency after the instant it was taken."""
    env = Environment(noise=Noise(position=0.1), latency=0.3, seed=2)
    spec = VehicleSpec(1, (5.0, -2.0, 0.0), flavour="px4")
    sim = Simulator([spec], DEFAULT_REFERENCE, options=Options(estimate_delay=0.0),
                    environment=env)  # fmt: skip
    arrivals = []
    for _ in range(2000):
        for sample in _positions(sim.step_frame()):
            arrivals.append((sim.t, *sample))
    got = np.array(arrivals)
    assert len(got) > 300
    assert np.allclose(sim.vehicles.pos[0], [5.0, -2.0, 0.0])  # the truth did not move
    assert np.std(got[:, 2:5], axis=0) == pytest.approx([0.1] * 3, rel=0.15)
    assert np.allclose(np.mean(got[:, 2:5], axis=0), 0.0, atol=0.02)  # about its origin
    assert np.allclose(got[:, 0] - got[:, 1], 0.3, atol=0.011)  # arrived 0.3 s after taken


def _paper_in(env: Environment, **formation):
    return replace(PAPER, environment=env, formation=replace(PAPER.formation, **formation))


@pytest.mark.parametrize(("direction", "seed"), [(0, 0), (90, 1), (180, 2)])
def test_the_paper_formation_in_wind_gusts_and_noisy_telemetry(direction, seed):
    """Issue 9's figures, on the simulator's truth: 3 m/s of wind from three directions,
    Dryden gusts of 0.6 m/s (MIL-F-8785C's low-altitude deviation for that wind at 3 m),
    telemetry noise of 0.1 m and 0.05 m/s per axis, sample to sample, with
    ``position_filter`` 0.6 s. Formed within 7 s, straight legs RMS <= 0.1 m, turn
    peak <= 0.3 m, no two vehicles within 0.7 m; the first leg, which holds the end of
    forming (0.070 m in calm air), within 0.11 m. Measured over 8 seeds: formed in
    3.3-3.5 s, first leg 0.088-0.102 m, other straight legs 0.057-0.069 m, turn peak
    0.087-0.143 m, separation 0.96-0.99 m."""
    env = Environment(
        wind=Wind(speed=3.0, direction=math.radians(direction), gusts=0.6),
        noise=Noise(position=0.1, velocity=0.05),
        seed=seed,
    )
    mission = _paper_in(env, position_filter=0.6)
    truth = TruthRecorder()
    result = fly_offline(mission, on_frame=truth)
    assert result.summary["phase"] == "done"
    f = truth.figures(mission)
    assert f["time_to_form"] is not None and f["time_to_form"] <= 7.0, f
    for p in f["phases"]:
        if p["segment"] == 0:
            assert p["rms"] <= 0.11, p
        elif p["label"] in STRAIGHT:
            assert p["rms"] <= 0.1, p
        elif p["label"] == "turn":
            assert p["peak"] <= 0.3, p
    assert f["min_separation"]["distance"] >= 0.7, f["min_separation"]
    # the GCS's own picture, through the filter, finds the formation formed too
    assert result.summary["formation"]["time_to_form"] is not None


def _without_velocity_integrators(on_frame):
    """An on_frame hook that first takes every vehicle's own velocity integrator away."""
    done = []

    def hook(sim, station) -> None:
        if not done:
            for i, ap in enumerate(sim.autopilots):
                sim.vehicles.set_control_params(i, replace(ap.control_params, vel_ki_xy=0.0))
            done.append(True)
        on_frame(sim, station)

    return hook


@pytest.mark.parametrize(("direction", "seed", "gcs_integrates"),
                         [(0, 0, True), (90, 1, True), (90, 1, False)])  # fmt: skip
def test_vehicles_without_a_velocity_integrator_in_a_3_m_s_wind(direction, seed, gcs_integrates):
    """PX4-flavour vehicles (the SIH airframe: drag 1 /s) with their velocity integrator
    off, in 3 m/s of wind with 0.1 m / 0.05 m/s telemetry noise: each falls 1.1-1.7 m/s
    short of its command. The law's own integral (0.2 m/s) leaves them 0.8 m off their
    slots, and they never form; with ``velocity_integrator`` 0.5 /s the GCS learns each
    one's shortfall: formed within 7 s, straight legs within 0.1 m RMS, turn peak within
    0.3 m, no two within 0.7 m. Measured over four directions: formed 4.6-5.0 s, straight
    legs 0.038-0.088 m (the first the worst), turn peak 0.09-0.13 m, closest 0.95 m."""
    env = Environment(
        wind=Wind(speed=3.0, direction=math.radians(direction)),
        noise=Noise(position=0.1, velocity=0.05),
        seed=seed,
    )
    gain = 0.5 if gcs_integrates else 0.0
    mission = _paper_in(env, position_filter=0.6, velocity_integrator=gain)
    truth = TruthRecorder()
    fly_offline(mission, flavour="px4", on_frame=_without_velocity_integrators(truth))
    f = truth.figures(mission)
    if not gcs_integrates:
        assert f["time_to_form"] is None, f
        return
    assert f["time_to_form"] is not None and f["time_to_form"] <= 7.0, f
    for p in f["phases"]:
        if p["label"] in STRAIGHT:
            assert p["rms"] <= 0.1, p
        elif p["label"] == "turn":
            assert p["peak"] <= 0.3, p
    assert f["min_separation"]["distance"] >= 0.7, f["min_separation"]


def test_noisy_positions_no_longer_slide_the_turn_outwards():
    """0.1 m of white position noise alone, no filter: the acceleration limit, tripped cycle
    after cycle by the noise, used to drop the slots' centripetal feedforward and the
    followers sat 0.3 m outside their slots through the turn (RMS 0.25 m). Now the turn
    is flown like the straight legs (measured 0.064 m RMS)."""
    mission = _paper_in(Environment(noise=Noise(position=0.1)))
    truth = TruthRecorder()
    fly_offline(mission, on_frame=truth)
    turn = next(p for p in truth.figures(mission)["phases"] if p["label"] == "turn")
    assert turn["rms"] <= 0.1, turn


def test_a_steady_wind_is_held_off_by_the_vehicles_own_integrators():
    """5 m/s of steady wind across the paper mission: ArduPilot-flavour vehicles (drag
    0.15 /s: 0.75 m/s² to hold off) fly it as in calm air, phase by phase."""
    figures = []
    for env in (Environment(), Environment(wind=Wind(speed=5.0, direction=math.radians(60)))):
        mission = _paper_in(env)
        truth = TruthRecorder()
        fly_offline(mission, on_frame=truth)
        figures.append(truth.figures(mission))
    calm, windy = figures
    assert windy["time_to_form"] <= calm["time_to_form"] + 0.5
    for a, b in zip(calm["phases"], windy["phases"], strict=True):
        assert abs(a["rms"] - b["rms"]) <= 0.01, (a, b)
        assert abs(a["peak"] - b["peak"]) <= 0.03, (a, b)


def test_the_command_line_wind_replaces_the_missions_and_reaches_arducopter_sitl():
    """scripts/fly --wind/--wind-dir/--turbulence replace those parts of the mission's
    environment.wind (none given: the mission's); ArduCopter SITL gets the result as
    SIM_WIND_* (degrees where it blows from, gusts as SIM_WIND_TURB)."""
    import argparse

    from flights.fleets import arducopter_wind
    from flights.fly import vehicle_args, wind_of

    p = argparse.ArgumentParser()
    vehicle_args(p)
    windy = replace(PAPER, environment=Environment(wind=Wind(speed=3.0, gusts=0.6)))
    assert wind_of(p.parse_args([]), windy) is None
    w = wind_of(p.parse_args(["--wind", "5", "--wind-dir", "45"]), windy)
    assert (w.speed, w.direction, w.gusts) == (5.0, pytest.approx(math.radians(45)), 0.6)
    assert arducopter_wind(w) == {
        "SIM_WIND_SPD": 5.0, "SIM_WIND_DIR": pytest.approx(45.0), "SIM_WIND_TURB": 0.6,
        "SIM_WIND_T": 1,
    }  # fmt: skip
    assert arducopter_wind(Wind()) == {}


def test_vehicle_sim_says_what_it_flies_in(tmp_path):
    """python -m vehicle_sim --mission M: the mission's environment, the command line's wind
    instead of its wind, said on start-up; a wind out of range is refused."""
    import subprocess
    import sys

    import yaml

    data = yaml.safe_load((ROOT / "mission" / "paper_table3.yaml").read_text())
    data["environment"] = {"wind": {"speed": 3, "from": 270, "gusts": 0.6},
                           "noise": {"position": 0.1}, "loss": 0.05, "seed": 4}  # fmt: skip
    path = tmp_path / "windy.yaml"
    path.write_text(yaml.safe_dump(data))
    run = [sys.executable, "-m", "vehicle_sim", "--mission", str(path), "--duration", "3",
           "--connect", "udpout:127.0.0.1:9", "--speedup", "10", "--flavour", "px4"]  # fmt: skip
    out = subprocess.run([*run, "--wind", "4", "--wind-dir", "90"], cwd=ROOT,
                         capture_output=True, text=True, timeout=120)  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert (
        "environment: wind 4 m/s from 90 deg, gusts 0.6 m/s over 23 m, "
        "noise 0.1 m, 0 m/s (white), loss 5 %; seed 4"
    ) in out.stdout
    lost = re.search(r"datagrams lost (\d+) sent, 0 received", out.stdout)
    assert lost is not None and int(lost[1]) > 0, out.stdout  # PX4 streams: 5 % of it lost
    bad = subprocess.run([*run, "--wind", "25"], cwd=ROOT, capture_output=True, text=True,
                         timeout=120)  # fmt: skip
    assert bad.returncode == 2 and "--wind must be 0..20 m/s, got 25" in bad.stderr
