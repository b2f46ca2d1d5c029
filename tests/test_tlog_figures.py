"""The referee's own parts (flights/tlog_figures.py): the pace of a vehicle's clock and
the figures counted from a given time to form."""

from pathlib import Path

import numpy as np
import pytest

from flights.tlog_figures import GRID_RATE, Tlog, Track, pace, track_figures
from mission.loader import load_mission

PAPER = Path(__file__).resolve().parent.parent / "mission" / "paper_table3.yaml"


def track(t: np.ndarray, boot: np.ndarray) -> Track:
    n = len(t)
    return Track(1, t=t, pos=np.zeros((n, 3)), vel=np.zeros((n, 3)), boot=boot)


def test_a_vehicle_that_keeps_up_has_a_pace_of_one():
    t = np.arange(0.0, 30.0, 0.05)
    assert pace(track(t, t + 100.0), 0.0, 30.0) == pytest.approx(1.0)


def test_the_pace_is_the_slowest_stretch_of_the_phase():
    """A clock that ran at 0.8 of the GCS's for 10 s (a lockstep simulator on a busy
    machine) in the middle of the phase, and at 0.5 before the phase began."""
    t = np.arange(0.0, 60.0, 0.05)
    rate = np.where((t >= 20.0) & (t < 30.0), 0.8, 1.0)
    rate[t < 5.0] = 0.5
    boot = np.concatenate(([0.0], np.cumsum(rate[1:] * np.diff(t))))
    assert pace(track(t, boot), 10.0, 60.0) == pytest.approx(0.8, abs=0.01)
    assert pace(track(t, boot), 0.0, 60.0) == pytest.approx(0.5, abs=0.01)
    assert pace(track(t, boot), 35.0, 60.0) == pytest.approx(1.0)


def test_a_gap_in_the_telemetry_is_no_pace():
    """Windows whose samples span under half of one say nothing (two samples either side
    of a gap); with none left the pace is over the whole phase, never an error."""
    t = np.concatenate((np.arange(0.0, 10.0, 0.05), np.arange(14.0, 30.0, 0.05)))
    assert pace(track(t, t), 0.0, 30.0) == pytest.approx(1.0)
    sparse = np.array([0.0, 5.5, 11.0])
    assert pace(track(sparse, 0.9 * sparse), 0.0, 11.0) == pytest.approx(0.9)


def test_the_figures_once_formed_count_from_the_time_given():
    """One follower 0.25 m off its slot for the first 5 s, then in it: formed at once by
    the tlog's own count (within 0.3 m), so its first leg's RMS counts the offset; counted
    from 5 s it does not. The time to form is the tlog's own either way."""
    mission = load_mission(PAPER)
    rel = np.arange(0.0, 12.0, 1.0 / GRID_RATE)
    lead = np.stack([1.5 * rel, 0.0 * rel, np.full_like(rel, -3.0)], axis=1)
    common, vels = {1: lead}, {1: np.tile([1.5, 0.0, 0.0], (len(rel), 1))}
    for k, v in enumerate(mission.followers):
        where = lead + np.array(v.slot, dtype=float)  # heading north: (fwd, right) is (N, E)
        if k == 0:
            where = where + np.where(rel < 5.0, 0.25, 0.0)[:, None] * [1.0, 0.0, 0.0]
        common[v.sysid], vels[v.sysid] = where, vels[1]
    own = track_figures(rel, common, vels, 0.0, mission)
    later = track_figures(rel, common, vels, 0.0, mission, formed=5.0)
    assert own["time_to_form"] == later["time_to_form"] == pytest.approx(0.0)
    first, first_later = own["phases"][0], later["phases"][0]
    assert first["rms"] == pytest.approx(0.25 * np.sqrt(5.0 / 12.0 / 4.0), rel=0.01)
    assert first_later["rms"] == pytest.approx(0.0, abs=1e-9)
    assert first_later["rms_all"] == first["rms_all"]


@pytest.mark.parametrize(("kept", "again"), [(0.999, None), (0.9, 2.0), (0.5, 2.0)])
def test_a_stack_that_fell_behind_is_flown_again_at_half_the_speedup(kept, again):
    """tests/stacks.py: a real-stack flight whose slowest vehicle's clock ran below
    MIN_PACE of the GCS's is flown once more, at half the speedup, and that flight is
    the one asserted; one that kept up is kept."""
    from stacks import MIN_PACE, Flight, _slower_if_behind

    assert 0.9 < MIN_PACE < 0.999
    flight = Flight(
        {}, {"pace": kept, "paces": {"leader": kept}}, 0, "", Path("."), PAPER, Tlog({}, None, 0.0)
    )
    flown: list[float] = []

    def fly_again(k: float) -> Flight:
        flown.append(k)
        return flight

    if again is None:
        assert _slower_if_behind(flight, "arducopter-sitl", 4.0, fly_again) is flight
        assert flown == []
    else:
        with pytest.warns(UserWarning, match="flying again at 2x"):
            _slower_if_behind(flight, "arducopter-sitl", 4.0, fly_again)
        assert flown == [again]
