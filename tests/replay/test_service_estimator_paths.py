"""The estimator as the service drives it (issue 14), offline on the service's own core.

The paper's method through the service (point 3): with ``filter.preset = "paper"`` the service
keeps feeding what the receiver reports through a GNSS outage, eq. (25) picks the outage covariance set from
the DOP, and PPS acts on those updates (Fig. 12 of the paper); the product default fuses nothing in an
outage. Offline (the service's own core on the virtual clock), on a short hover with the paper's kind of
jamming: the receiver repeats its last position with the fix flag kept, while its DOP rises to 6.

Consistency as a product figure (point 2): the NIS medians per channel the service reports (replay score,
NAMED_VALUE_FLOAT NIS_VEL / NIS_POS, the stats line) follow the noise the filter assumes."""

from __future__ import annotations

import math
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


def _run(inp: ReplayInput, preset: str, base: FilterConfig | None = None, sets: tuple[str, ...] = ()) -> ReplayResult:
    cfg = offline_config(inp.service_settings(), sets=[f"filter.preset={preset}", *sets])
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


def test_nis_medians_follow_the_assumed_noise(flight: ReplayInput, runs: dict[str, ReplayResult]) -> None:
    """The simulated RT2 is an RTK receiver (centimetres) while the product floors its GNSS sigmas at 0.2 m and
    0.1 m/s: the filter is under-confident there, and the NIS medians say so (far below the chi-square median);
    with the floors at 1 cm the same flight's medians rise by an order of magnitude, towards consistency."""
    nis = runs["default"].score.extra["nis_median"]
    assert 0.0 < nis["gnss_pos"] < 0.1 and 0.0 < nis["gnss_vel"] < 0.5
    tight = _run(flight, "default", sets=("filter.min_pos_sigma_m=0.01", "filter.min_vel_sigma_mps=0.01"))
    nis_t = tight.score.extra["nis_median"]
    assert nis_t["gnss_pos"] > 10 * nis["gnss_pos"] and nis_t["gnss_vel"] > 5 * nis["gnss_vel"]
    assert 0.3 < nis_t["gnss_pos"] < 3.0  # about the 3-dof median (2.37) within the sim's own mismatch


def test_nees_of_what_is_sent_against_the_truth(flight: ReplayInput, runs: dict[str, ReplayResult]) -> None:
    """The replay score holds the covariance the service sent to the truth (simulator): the product through
    this outage is honest (few estimates beyond the 99 % point); the same estimates told 100x more confident
    (variances / 1e4) are caught as overconfident."""
    import dataclasses

    from sitl.scoring import score

    res = runs["default"]
    o = res.score.outages[0]
    assert math.isfinite(o.h_nees_median) and 0.0 <= o.h_overconfident_share <= 0.05
    est = res.estimates
    cocky = dataclasses.replace(est, pos_var_ne_m2=est.pos_var_ne_m2 / 1e4)
    o2 = score(flight, cocky).outages[0]
    assert o2.h_nees_median == pytest.approx(1e4 * o.h_nees_median, rel=1e-6)
    assert o2.h_overconfident_share > 0.5
