"""Our simulator against the real stacks' own figures (bench/fidelity.py --record).

The same probes (flights/probes.py) run here on our vehicles, over real UDP, and
are compared with what bench/fidelity.py measured on ArduCopter SITL and PX4 SIH
(bench/fidelity_real.json, re-recorded whenever either changes): every dynamic
figure within 15 % (or a small absolute margin near zero) and every protocol
behaviour the same, except the differences the README lists, with why.
"""

import json
import sys
from pathlib import Path

import pytest
from pace import live

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "bench"))
import fidelity  # noqa: E402

from flights import probes  # noqa: E402

REAL = json.loads((ROOT / "bench" / "fidelity_real.json").read_text())
#: Listed in the README ("Fidelity"), with why.
KNOWN = {
    # PX4 SIH's EKF position drifts on after the vehicle has stopped by its velocity
    "px4": {"stop_distance", "arm_before_ready", "default_streams"},
    "ardupilot": set(),
}
SPEEDUP = live(8.0)


@pytest.fixture(scope="module", params=["ardupilot", "px4"])
def measured(request, tmp_path_factory):
    flavour = request.param
    tmp = tmp_path_factory.mktemp(flavour)
    ours = probes.velocity_step("sim", tmp / "step", SPEEDUP, flavour)
    ours.update(probes.protocol("sim", tmp / "protocol", SPEEDUP, flavour))
    return flavour, ours


def test_velocity_step_and_takeoff_are_within_15_percent_of_the_real_stack(measured):
    flavour, ours = measured
    real = REAL[flavour]
    loss = ("velocity_kept", "position_velocity_kept")  # the setpoint-loss probe's, not run here
    for key in [k for k in fidelity.DYNAMIC if k not in loss]:
        if key in KNOWN[flavour]:
            continue
        assert fidelity.compare(key, real[key], ours[key]).endswith("ok"), (
            key,
            real[key],
            ours[key],
        )


def test_protocol_behaviours_are_the_real_stacks(measured):
    flavour, ours = measured
    real = REAL[flavour]
    for key in ("autopilot", "boot_mode", "default_streams", "arm_before_ready",
                "setpoint_mode_without_setpoint", "set_mode_acks",
                "setpoint_mode_after_one_setpoint", "takeoff_ack"):  # fmt: skip
        if key in KNOWN[flavour] or key not in real:
            continue
        assert ours[key] == real[key], (key, real[key], ours[key])
