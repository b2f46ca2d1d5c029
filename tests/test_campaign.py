"""Campaigns (flights/campaign.py): the file's errors, the flights it makes, a failed flight
kept as a row, and the same table from local processes and from a local Ray instance."""

from __future__ import annotations

import csv
import re
from pathlib import Path

import pytest
import yaml

from flights.campaign import (
    CampaignError,
    load_campaign,
    run_campaign,
    set_dotted,
    write_results,
)

ROOT = Path(__file__).resolve().parent.parent


def _campaign(tmp_path: Path, **fields) -> Path:
    """A campaign on the paper's vehicles on a 12 s straight leg."""
    base = yaml.safe_load((ROOT / "mission" / "paper_table3.yaml").read_text())
    base["leader"]["segments"] = base["leader"]["segments"][:1]
    (tmp_path / "short.yaml").write_text(yaml.safe_dump(base))
    spec = {"name": "t", "mission": "short.yaml", "flavour": "ardupilot", **fields}
    path = tmp_path / "campaign.yaml"
    path.write_text(yaml.safe_dump(spec))
    return path


def test_a_grid_times_draws_times_seeds():
    c = load_campaign(ROOT / "campaigns" / "paper_gains_in_wind.yaml")
    assert len(c.flights) == 3 * 2 * 2 * 3
    assert c.varied == (
        "formation.gains.forward.kp", "environment.wind.speed", "environment.wind.from",
        "environment.wind.gusts",
    )  # fmt: skip
    assert load_campaign(c.path).flights == c.flights  # the draws are the campaign's own


@pytest.mark.parametrize(
    ("fields", "key"),
    [
        ({"seeds": 0}, "seeds"),
        ({"grid": {"formation.max_speed": []}}, "grid"),
        ({"random": {"draws": 2, "params": {"a.b": {"uniform": [1]}}}}, "random.params.a.b"),
        ({"colour": "red"}, "colour"),
        ({"mission": "nowhere.yaml"}, "mission"),
    ],
)
def test_a_bad_campaign_file_names_its_key(tmp_path, fields, key):
    with pytest.raises(CampaignError, match=re.escape(f"campaign.yaml: {key}: ")):
        load_campaign(_campaign(tmp_path, **fields))


def test_dotted_keys_reach_into_lists_and_make_mappings():
    data = {"leader": {"segments": [{"type": "hold"}, {"type": "turn", "rate": 5}]}}
    set_dotted(data, "leader.segments.1.rate", 8)
    set_dotted(data, "environment.wind.speed", 3.0)
    assert data["leader"]["segments"][1]["rate"] == 8
    assert data["environment"] == {"wind": {"speed": 3.0}}
    with pytest.raises(KeyError, match=r"leader\.segments\.7"):
        set_dotted(data, "leader.segments.7.rate", 1)


def test_a_campaign_on_processes_and_on_ray_gives_the_same_table(tmp_path):
    path = _campaign(
        tmp_path, seeds=[1, 2], grid={"environment.wind.speed": [0.0, 2.0]},
        random={"draws": 1, "seed": 3, "params": {"formation.max_speed": {"choice": [-1.0]}}},
    )  # fmt: skip
    c = load_campaign(path)
    seen = []
    local = run_campaign(c, workers=2, progress=lambda *a: seen.append(a))
    assert [s[0] for s in seen] == [1, 2, 3, 4] and seen[-1][2] == 4
    # max_speed -1 is refused: every flight is a row with the mission's error
    assert all(r["phase"] == "invalid" and "max_speed" in r["error"] for r in local)

    path = _campaign(tmp_path, seeds=[1, 2], grid={"environment.wind.speed": [0.0, 2.0]})
    c = load_campaign(path)
    local = run_campaign(c, workers=2)
    assert [r["phase"] for r in local] == ["done"] * 4
    assert local[0]["worst_rms"] != local[2]["worst_rms"]  # the wind shows
    pytest.importorskip("ray")
    on_ray = run_campaign(c, ray_address="local")
    strip = [{k: v for k, v in r.items() if k != "wall_s"} for r in local]
    assert [{k: v for k, v in r.items() if k != "wall_s"} for r in on_ray] == strip

    written = write_results(c, local, tmp_path / "out")
    names = {p.name for p in written}
    assert {"results.csv", "report.md"} <= names
    with open(tmp_path / "out" / "results.csv") as f:
        rows = list(csv.DictReader(f))
    assert [r["environment.wind.speed"] for r in rows] == ["0", "0", "2", "2"]
    assert rows[0]["seed"] == "1" and rows[0]["phase"] == "done"
    report = (tmp_path / "out" / "report.md").read_text()
    assert "## Best flights" in report and "## Worst flights" in report
