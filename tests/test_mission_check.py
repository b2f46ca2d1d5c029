"""``python -m mission.check FILE...``: missions validated without flying (issue 11)."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
MISSIONS = sorted((ROOT / "mission").glob("*.yaml"))


def check(*files) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "mission.check", *map(str, files)],
        cwd=ROOT, capture_output=True, text=True, timeout=60,
    )  # fmt: skip


def test_every_shipped_mission_checks_out():
    proc = check(*MISSIONS)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert len(lines) == len(MISSIONS) and proc.stderr == ""
    assert f"{ROOT / 'mission' / 'paper_table3.yaml'}: ok: leader (scripted) and 4 followers" in (
        proc.stdout
    )


def test_every_problem_of_every_file_is_named_with_file_and_key_and_the_status_is_1(tmp_path):
    bad = tmp_path / "bad.yaml"
    text = (ROOT / "mission" / "pair_straight.yaml").read_text()
    text = text.replace("slot: [-2, -1, 0]", "slot: [-2, abc, 0]").replace(
        "end_action: hold", "end_action: hover"
    )
    bad.write_text(text)
    proc = check(ROOT / "mission" / "pair_straight.yaml", bad, tmp_path / "missing.yaml")
    assert proc.returncode == 1
    assert proc.stdout.count(": ok: ") == 1  # the good one is still checked
    errors = proc.stderr.splitlines()
    assert f"{bad}: vehicles[1].slot[1]: must be a number, got the string 'abc'" in errors
    assert any(e.startswith(f"{bad}: end_action: ") and "hover" in e for e in errors), errors
    assert f"{tmp_path / 'missing.yaml'}: (file): file not found" in errors


def test_no_file_is_a_usage_error():
    proc = check()
    assert proc.returncode == 2 and "FILE" in proc.stderr
