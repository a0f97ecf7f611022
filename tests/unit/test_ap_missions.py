"""The real-ArduPilot missions (sitl/scenarios/ardupilot) parse, and their [companion] settings are valid keys."""

from __future__ import annotations

import pytest

from companion.config import build_config
from sitl.ap_scenario import list_ap_scenarios, load_ap_scenario
from sitl.ardupilot import _toml_value


@pytest.mark.parametrize("name", list_ap_scenarios())
def test_mission_loads_and_its_companion_settings_are_valid(name: str) -> None:
    sc = load_ap_scenario(name)
    assert sc.name == name
    # what the harness passes as `companion run --set`: a typo or an out-of-range value fails here
    build_config(None, {}, [f"{k}={_toml_value(v)}" for k, v in sc.companion.items()])


def test_issue_missions_present_with_their_limits() -> None:
    """The issue-13 figures are kept beside the missions (the CI tests assert them)."""
    fb = load_ap_scenario("ap-forced-bias30")
    assert fb.companion == {"faults.estimator_acc_bias_mps2": 0.2}
    assert fb.limits.failsafe and fb.limits.failsafe_before_error_m == 20.0
    gl = load_ap_scenario("ap-glitch15")
    assert gl.limits.max_m == 3.0 and not gl.limits.failsafe
    assert any(s.set_params.get("SIM_GPS1_GLTCH_X") == pytest.approx(0.00036) for s in gl.steps)
    l60 = load_ap_scenario("ap-loss60")
    start = next(s for s in l60.steps if s.window == "start")
    assert start.set_params == {"SIM_GPS1_ENABLE": 0.0} and start.for_s == 60.0
