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


SEEDS = (1, 2)


@pytest.fixture(scope="module")
def late_receivers(tmp_path_factory: pytest.TempPathFactory) -> list[ReplayInput]:
    text = (SCENARIO_DIR / "stopgo-jam15.toml").read_text()
    assert "\n[gnss]\n" in text
    d: Path = tmp_path_factory.mktemp("latency")
    (d / "late.toml").write_text(text.replace("\n[gnss]\n", f"\n[gnss]\nlatency_s = {LAG_S}\n", 1))
    return [from_scenario(str(d / "late.toml"), seed=seed) for seed in SEEDS]


def _run(inp: ReplayInput, *sets: str) -> ReplayResult:
    return run_offline(inp, cfg=offline_config(inp.service_settings(), sets=["inputs.gps_delay_s=0", *sets]))


@pytest.fixture(scope="module")
def runs(late_receivers: list[ReplayInput]) -> list[dict[str, ReplayResult]]:
    return [{"auto": _run(inp), "fixed": _run(inp, "inputs.gps_delay_auto=false")} for inp in late_receivers]


def test_the_lag_is_estimated_and_used(runs: list[dict[str, ReplayResult]]) -> None:
    for r in runs:
        assert r["auto"].score.extra["gps_delay_s"] == pytest.approx(LAG_S, abs=0.015)
        assert r["fixed"].score.extra["gps_delay_s"] == 0.0  # off: the configured value, however wrong


def test_the_estimated_lag_makes_the_outage_smaller_and_honest(runs: list[dict[str, ReplayResult]]) -> None:
    """Over two seeds (one seed alone is one onset: with the IMU noise meter, seed 1 alone gave 1.17 m with
    the lag found against 0.85 m with it wrong, seed 2 0.41 against 1.70), and on each seed the sent sigma
    honest with the lag found while the wrong lag is over-confident (22-27 % of the error beyond the 99 %
    radius sent)."""
    auto = [r["auto"].score.outages[0] for r in runs]
    fixed = [r["fixed"].score.outages[0] for r in runs]
    assert sum(o.h_rms_m for o in auto) < sum(o.h_rms_m for o in fixed)
    for a, f in zip(auto, fixed, strict=True):
        assert a.h_overconfident_share < 0.05 < f.h_overconfident_share
