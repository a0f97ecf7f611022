"""The real-ArduPilot harness's own logic, without the binary: missions, ArduPilot's local frame, limits."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from estimator.geodesy import Origin, ned_from_geodetic
from sitl.ap_scenario import ApScenarioError, Limits, list_ap_scenarios, load_ap_scenario, parse_ap_scenario
from sitl.ardupilot import (
    FlightScore,
    TrackScore,
    check_limits,
    companion_timing,
    ne_from_latlon,
    spread_table,
    table,
)

STEPS: list[dict[str, Any]] = [{"goto_ned_m": [10.0, 0.0, -15.0], "until": "arrived"},
         {"set": {"SIM_GPS1_ENABLE": 0}, "window": "start", "for_s": 30.0},
         {"set": {"SIM_GPS1_ENABLE": 1}, "window": "end", "for_s": 10.0}]


def test_shipped_missions_parse() -> None:
    names = list_ap_scenarios()
    assert {"ap-loss30", "ap-loss60", "ap-jam30", "ap-jam30-verr", "ap-bias30"} <= set(names)
    for n in names:
        sc = load_ap_scenario(n)
        assert [s.window for s in sc.steps if s.window] == ["start", "end"]


@pytest.mark.parametrize("bad, message", [
    ({"steps": STEPS, "takeof_alt_m": 10}, "unknown key"),
    ({"steps": [{**STEPS[0], "unitl": "arrived"}, *STEPS[1:]]}, "unknown key"),
    ({"steps": STEPS[:2]}, "window"),
    ({"steps": [{"until": "arrived"}, *STEPS[1:]]}, "needs goto_ned_m"),
    ({"steps": [{"set": {"sim_gps1_enable": 0}, "window": "start"}, STEPS[2]]}, "not an ArduPilot parameter"),
    ({"steps": STEPS, "limits": {"rms": 2}}, "unknown key"),
    ({"steps": [{"yaw_deg": 90.0, "hold_s": 5.0}, *STEPS]}, "yaw_deg needs goto_ned_m"),
    ({"steps": [{"goto_ned_m": [0, 0, -10], "yaw_deg": "east"}, *STEPS]}, "yaw_deg"),
])
def test_a_typo_is_an_error(bad: dict[str, Any], message: str) -> None:
    with pytest.raises(ApScenarioError, match=message):
        parse_ap_scenario(bad)


def test_a_heading_step_parses_on_ardupilot_only() -> None:
    sc = load_ap_scenario("ap-loss30-yaw")
    assert [st.yaw_deg for st in sc.steps if st.yaw_deg is not None] == [90.0, 0.0]
    with pytest.raises(ApScenarioError, match="unknown key"):
        parse_ap_scenario({"steps": [{"goto_ned_m": [0, 0, -10], "yaw_deg": 90.0}, *STEPS]}, autopilot="px4")


def test_local_frame_is_ardupilots_flat_earth() -> None:
    """The truth conversion is the one the companion uses in ArduPilot's convention (0.34 % off WGS84)."""
    o = (-35.363261, 149.165230)
    lat, lon = o[0] + 0.0009, o[1] + 0.0011
    n, e = ne_from_latlon(o, lat, lon)
    ned = ned_from_geodetic(Origin.from_deg(o[0], o[1], 584.0), math.radians(lat), math.radians(lon), 584.0,
                            "ardupilot")
    np.testing.assert_allclose([n, e], ned[:2], atol=1e-3)
    assert abs(n - 100.19) < 0.01


def _score(**kw: object) -> FlightScore:
    t = TrackScore(rms_m=1.0, max_m=2.0, end_m=2.0, return_jump_m=0.5, return_max_m=1.0)
    base = dict(scenario="x", baseline=False, speedup=5.0, completed=True, abort_reason="", window_s=[0.0, 30.0],
                failsafe_t_s=None, failsafe_text="", ekf3_error_at_failsafe_m=math.nan, healthy_max_error_m=2.0,
                ekf3_unhealthy_s=0.0, end_from_waypoint_m=1.5, ekf3=t, companion=t, events=[])
    base.update(kw)
    return FlightScore(**base)  # type: ignore[arg-type]


def test_limits() -> None:
    lim = Limits(rms_m=2.0, end_from_waypoint_m=3.0, return_jump_m=2.0)
    assert check_limits(_score(), lim) == []
    assert any("failsafe" in m for m in check_limits(_score(failsafe_t_s=40.0, failsafe_text="EKF"), lim))
    assert any("RMS" in m for m in check_limits(
        _score(companion=TrackScore(rms_m=2.5, max_m=3, end_m=3, return_jump_m=0.1, return_max_m=1)), lim))
    assert any("good horizontal position" in m for m in check_limits(_score(ekf3_unhealthy_s=5.0), lim))
    after_ok = Limits(rms_m=2.0, failsafe_after_window_ok=True)
    assert check_limits(_score(failsafe_t_s=36.0, failsafe_text="EKF"), after_ok) == []  # after the window
    assert check_limits(_score(failsafe_t_s=12.0, failsafe_text="EKF"), after_ok) != []  # inside it
    fs = Limits(failsafe=True, failsafe_before_error_m=20.0)
    assert any("did not fail safe" in m for m in check_limits(_score(), fs))
    assert check_limits(_score(failsafe_t_s=12.0, ekf3_error_at_failsafe_m=8.0), fs) == []
    assert any("good position" in m for m in check_limits(_score(failsafe_t_s=12.0, ekf3_error_at_failsafe_m=8.0,
                                                      healthy_max_error_m=60.0), fs))
    wide = Limits(failsafe=True, failsafe_before_error_m=60.0, healthy_max_error_m=70.0)  # a mission's own ceiling
    assert check_limits(_score(failsafe_t_s=12.0, ekf3_error_at_failsafe_m=52.6, healthy_max_error_m=60.0), wide) == []
    assert any("good position at 75.0 m" in m for m in check_limits(
        _score(failsafe_t_s=12.0, ekf3_error_at_failsafe_m=52.6, healthy_max_error_m=75.0), wide))


def test_a_starved_companion_is_not_a_valid_flight(tmp_path: Path) -> None:
    """The companion's own service_stop line decides whether a flight shows the product: a companion that
    withheld late estimates, lost its IMU stream or lagged past 50 ms p99 was starved by the machine."""
    log = tmp_path / "companion.log"
    ok = {"event": "service_stop", "latency_p50_us": 2100, "latency_p99_us": 9500, "latency_max_us": 30000,
          "estimates": 3000, "dropped": 0}
    log.write_text('{"event": "service_start"}\nnot json\n' + json.dumps(ok) + "\n")
    t = companion_timing(log)
    assert t["latency_p99_ms"] == pytest.approx(9.5) and t["stale_estimate"] == 0
    assert _score(companion_timing=t).starved == ""
    assert "p99 60.0 ms" in _score(companion_timing={**t, "latency_p99_ms": 60.0}).starved
    late = {**ok, "stale_estimate": 844, "latency_p99_us": 225953}
    log.write_text(json.dumps(late) + "\n")
    why = _score(companion_timing=companion_timing(log)).starved
    assert "844 estimates withheld" in why and "p99 226.0 ms" in why
    log.write_text('{"event": "service_start"}\n')  # killed before it could say: not taken as valid
    assert "stalled" in _score(companion_timing=companion_timing(log)).starved
    assert _score().starved == ""  # a baseline flight has no companion to starve
    assert "NOT A VALID FLIGHT" in table(_score(companion_timing=companion_timing(log)))


def test_spread_over_repeated_flights() -> None:
    """`sitl ardupilot --repeat N`: a row per flight, min/mean/max of the limited figures, how many met."""
    lim = Limits(rms_m=2.0, end_from_waypoint_m=3.0)
    good = _score(companion=TrackScore(rms_m=1.5, max_m=2.0, end_m=1.0, return_jump_m=0.5, return_max_m=1.0))
    bad = _score(companion=TrackScore(rms_m=4.5, max_m=9.0, end_m=7.0, return_jump_m=3.5, return_max_m=8.0))
    txt = spread_table([good, bad], lim)
    assert "| 1 | 1.50 |" in txt and "| 2 | 4.50 |" in txt
    assert "| min | 1.50 | 2.00 |" in txt and "| mean | 3.00 | 5.50 |" in txt and "| max | 4.50 | 9.00 |" in txt
    assert "missed: RMS over the window 4.50 m > 2 m" in txt
    assert "mission limits met on 1 of 2 flights" in txt
    starved = _score(companion_timing={"stale_estimate": 3.0, "latency_p99_ms": 80.0})
    assert "NOT VALID (starved)" in spread_table([starved], lim) and "met on 0 of 1" in spread_table([starved], lim)


def test_share_of_the_window_beyond_the_sent_99_percent_radius() -> None:
    """The honesty of what the companion sent, from its own sigmas: an error of 2 sigma is inside the 99 % radius
    (3.03 sigma), one of 4 sigma outside; only the window's samples count."""
    from sitl.ardupilot import Track, _track_score

    t = np.arange(0.0, 100.0, 0.1)
    truth = Track(t, np.zeros((len(t), 3)))
    east = np.where((t >= 40.0) & (t < 55.0), 2.0, 4.0)  # 2 sigma for the first half of the window, then 4
    east[t < 40.0] = 10.0  # before the window: not counted
    est = Track(t, np.column_stack([np.zeros_like(t), east, np.zeros_like(t)]), np.ones_like(t))
    s = _track_score(truth, est, 40.0, 70.0)
    assert s.overconfident_share == pytest.approx(0.5, abs=0.02)
    assert math.isnan(_track_score(truth, Track(t, est.ned_m), 40.0, 70.0).overconfident_share)  # no sigmas
