"""The service finds a GNSS receiver's lag by itself (inputs.gps_delay_auto, estimator/latency.py), offline on
its own core: the simulated stop-and-go legs (sitl/scenarios/stopgo-jam15.toml) with its receiver made 0.1 s late,
and the service told 0 (as an integrator who does not know the lag would leave it)."""

from __future__ import annotations

from pathlib import Path

import pytest

from sitl.offline import offline_config, run_offline
from sitl.replay import ReplayResult
from sitl.replay_source import ReplayInput, from_scenario
from sitl.scenario import SCENARIO_DIR

LAG_S = 0.1


@pytest.fixture(scope="module")
def late_receiver(tmp_path_factory: pytest.TempPathFactory) -> ReplayInput:
    text = (SCENARIO_DIR / "stopgo-jam15.toml").read_text()
    assert "\n[gnss]\n" in text
    d: Path = tmp_path_factory.mktemp("latency")
    (d / "late.toml").write_text(text.replace("\n[gnss]\n", f"\n[gnss]\nlatency_s = {LAG_S}\n", 1))
    return from_scenario(str(d / "late.toml"), seed=1)


def _run(inp: ReplayInput, *sets: str) -> ReplayResult:
    return run_offline(inp, cfg=offline_config(inp.service_settings(), sets=["inputs.gps_delay_s=0", *sets]))


@pytest.fixture(scope="module")
def runs(late_receiver: ReplayInput) -> dict[str, ReplayResult]:
    return {"auto": _run(late_receiver), "fixed": _run(late_receiver, "inputs.gps_delay_auto=false")}


def test_the_lag_is_estimated_and_used(runs: dict[str, ReplayResult]) -> None:
    assert runs["auto"].score.extra["gps_delay_s"] == pytest.approx(LAG_S, abs=0.015)
    assert runs["fixed"].score.extra["gps_delay_s"] == 0.0  # off: the configured value, however wrong


def test_the_estimated_lag_makes_the_outage_smaller(runs: dict[str, ReplayResult]) -> None:
    auto, fixed = runs["auto"].score.outages[0], runs["fixed"].score.outages[0]
    assert auto.h_rms_m < fixed.h_rms_m
