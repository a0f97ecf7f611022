"""The paper's method through the service (issue 14 point 3): with ``filter.preset = "paper"`` the service
keeps feeding what the receiver reports through a GNSS outage, eq. (25) picks the outage covariance set from
the DOP, and PPS acts on those updates (Fig. 12 of the paper); the product default fuses nothing in an
outage. Offline (the service's own core on the virtual clock), on a short hover with the paper's kind of
jamming: the receiver repeats its last position with the fix flag kept, while its DOP rises to 6."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from estimator.filter import FilterConfig
from sitl.offline import offline_config, run_offline
from sitl.replay import ReplayResult
from sitl.replay_source import ReplayInput, from_scenario

SCENARIO = """
name = "hover-jam8-short"
seed = 1
[origin]
lat_deg = 22.4196
lon_deg = 114.2068
alt_m = 20.0
[vehicle]
start_ned_m = [0.0, 0.0, -15.0]
heading_deg = 30.0
lever_arm_body_m = [0.10, 0.0, -0.35]
wander_m = 3.0
wander_yaw_deg = 6.0
[[segments]]
kind = "hover"
duration_s = 40.0
[imu]
class = "mti"
rate_hz = 100.0
[gnss]
class = "rt2"
rate_hz = 20.0
[[outages]]
start_s = 25.0
duration_s = 8.0
profile = "repeat"
repeat_fix_type = 3
degrade_s = 2.0
dop_peak = 6.0
recovery_s = 3.0
"""


@pytest.fixture(scope="module")
def flight(tmp_path_factory: pytest.TempPathFactory) -> ReplayInput:
    d: Path = tmp_path_factory.mktemp("paper")
    (d / "hover.toml").write_text(SCENARIO)
    return from_scenario(str(d / "hover.toml"), seed=1)


def _run(inp: ReplayInput, preset: str, base: FilterConfig | None = None) -> ReplayResult:
    cfg = offline_config(inp.service_settings(), sets=[f"filter.preset={preset}"])
    return run_offline(inp, cfg=cfg, filter_base=base)


@pytest.fixture(scope="module")
def runs(flight: ReplayInput) -> dict[str, ReplayResult]:
    return {"default": _run(flight, "default"), "paper": _run(flight, "paper"),
            "paper, no PPS": _run(flight, "paper", FilterConfig.paper().replace(pps=False))}


def test_the_paper_preset_fuses_through_the_outage(runs: dict[str, ReplayResult]) -> None:
    fused = {k: r.score.extra["core_counters"].get("gnss_fused_in_outage", 0) for k, r in runs.items()}
    # 8 s at 20 Hz, minus the fixes the filter refuses: most of the outage's fixes are fused with eq. (25)'s set
    assert fused["paper"] > 100 and fused["paper, no PPS"] > 100
    assert fused["default"] == 0  # the product default fuses nothing in an outage


def test_pps_acts_on_the_outage_updates(runs: dict[str, ReplayResult]) -> None:
    """Same input, PPS on and off, through the service: the estimates differ inside the outage (Fig. 9 acts
    on every joint update the outage brings), and both stay within a few metres (the outage set's sigma)."""
    a, b = runs["paper"].estimates, runs["paper, no PPS"].estimates
    o = runs["paper"].score.outages[0]
    t0, t1 = o.start_s * 1e6, (o.start_s + o.duration_s) * 1e6
    ia = (a.t_us >= t0) & (a.t_us < t1)
    ib = (b.t_us >= t0) & (b.t_us < t1)
    n = min(int(ia.sum()), int(ib.sum()))
    assert n > 100
    d = np.abs(a.pos_ned_m[ia][:n] - b.pos_ned_m[ib][:n]).max()
    assert d > 1e-3
    for r in (runs["paper"], runs["paper, no PPS"]):
        assert r.score.outages[0].h_max_m < 5.0
