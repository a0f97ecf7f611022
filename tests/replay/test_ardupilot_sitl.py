"""Closed loop on ArduPilot's own firmware (issue 13): the TradHeli SITL binary of ../shared/ardupilot-sitl
(real EKF3, controllers, failsafes) flies GUIDED on what the companion sends, through GNSS loss and jamming.

Each test flies one mission of sitl/scenarios/ardupilot with `sitl ardupilot`'s own code and asserts the
mission's [ci] limits (its [limits], the issue's "must" figures, where the estimator meets them on every
flight; looser where it does not yet, and each mission says why): no failsafe, EKF3 with a good position
throughout, the error bounds; for the forced-wrong estimator and for the 60 s loss (past the vouching limit),
a failsafe before the error passes 20 m.
Without the binary they skip; point ARDUPILOT_SITL at a build (the binary or its folder; see
../shared/ardupilot-sitl/README.md for how it was built). The speed-up is AP_SITL_SPEEDUP (default 5, what an
idle 2-core machine holds with the companion beside it). The simulator does not wait for the companion, so on a
loaded machine (a CI runner) the companion falls behind the wall clock and the autopilot flies without it: a
flight where the companion's own log says so (estimates withheld as late, IMU stalls, latency p99 > 50 ms) is
set aside and flown again at speed-up 2, then 1; a companion that cannot keep up in real time fails."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from sitl.ap_scenario import load_ap_scenario
from sitl.ardupilot import check_limits, find_binary, fly_keeping_up, table

BIN = find_binary()
SPEEDUP = float(os.environ.get("AP_SITL_SPEEDUP", "5"))
# the speed-ups tried in turn while the companion cannot keep up with the simulator on this machine (a loaded
# CI runner); once one was too fast, the later flights of the session start at the slower one
SPEEDUPS = [s for s in (SPEEDUP, 2.0, 1.0) if s <= SPEEDUP]
pytestmark = [
    pytest.mark.slow,
    pytest.mark.e2e,
    pytest.mark.skipif(BIN is None, reason="no ArduPilot SITL binary: set ARDUPILOT_SITL to arducopter-heli "
                                           "or its folder (../shared/ardupilot-sitl/README.md)"),
]


@pytest.mark.timeout(1500)
@pytest.mark.parametrize("mission", ["ap-loss30", "ap-jam30", "ap-jam30-verr", "ap-bias30", "ap-forced-bias30",
                                     "ap-glitch15", "ap-loss60"])
def test_flies_through_gnss_loss_on_ardupilot(mission: str, tmp_path: Path) -> None:
    sc = load_ap_scenario(mission)
    assert BIN is not None
    res, set_aside = fly_keeping_up(sc, binary=BIN, speedups=tuple(SPEEDUPS), work=tmp_path / "work")
    while len(SPEEDUPS) > 1 and SPEEDUPS[0] > res.score.speedup:
        SPEEDUPS.pop(0)
    assert not res.score.starved, f"the companion did not keep up even at speed-up {res.score.speedup:g}: " \
                                  f"{res.score.starved}\n{table(res.score)}"
    missed = check_limits(res.score, sc.ci_limits)
    assert not missed, f"{missed}\n{set_aside}\n{table(res.score)}"
