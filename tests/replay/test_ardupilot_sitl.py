"""Closed loop on ArduPilot's own firmware (issue 13): the TradHeli SITL binary of ../shared/ardupilot-sitl
(real EKF3, controllers, failsafes) flies GUIDED on what the companion sends, through GNSS loss and jamming.

Each test flies one mission of sitl/scenarios/ardupilot with `sitl ardupilot`'s own code and asserts the
mission's [ci] limits (its [limits], the issue's "must" figures, where the estimator meets them on every
flight; looser where it does not yet, and each mission says why): no failsafe, EKF3 with a good position
throughout, the error bounds; for the forced-wrong estimator and for the 60 s loss (past the vouching limit),
a failsafe before the error passes 20 m.
Without the binary they skip; point ARDUPILOT_SITL at a build (the binary or its folder; see
../shared/ardupilot-sitl/README.md for how it was built). The speed-up is AP_SITL_SPEEDUP (default 5, what a
2-core machine holds with the companion beside it)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from sitl.ap_scenario import load_ap_scenario
from sitl.ardupilot import check_limits, find_binary, fly, table

BIN = find_binary()
SPEEDUP = float(os.environ.get("AP_SITL_SPEEDUP", "5"))
pytestmark = [
    pytest.mark.slow,
    pytest.mark.e2e,
    pytest.mark.skipif(BIN is None, reason="no ArduPilot SITL binary: set ARDUPILOT_SITL to arducopter-heli "
                                           "or its folder (../shared/ardupilot-sitl/README.md)"),
]


@pytest.mark.timeout(600)
@pytest.mark.parametrize("mission", ["ap-loss30", "ap-jam30", "ap-jam30-verr", "ap-forced-bias30", "ap-glitch15",
                                     "ap-loss60"])
def test_flies_through_gnss_loss_on_ardupilot(mission: str, tmp_path: Path) -> None:
    sc = load_ap_scenario(mission)
    assert BIN is not None
    res = fly(sc, binary=BIN, speedup=SPEEDUP, work=tmp_path / "work")
    missed = check_limits(res.score, sc.ci_limits)
    assert not missed, f"{missed}\n{table(res.score)}"
