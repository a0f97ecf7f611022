"""Closed loop on PX4's own firmware (issue 18): the SIH quadrotor SITL of ../shared/px4-sitl (real EKF2,
commander, failsafes) flies px4-loss30 with the companion, through a 30 s GNSS loss.

It flies the mission with `sitl px4`'s own code and asserts the mission's [ci] limits (its [limits], the
issue's "must" figures, where the service meets them; see the mission's [ci] note for what it does not meet
yet and why). Without the firmware it skips; point PX4_SITL at the tarball or its folder
(../shared/px4-sitl/README.md). SIH runs in real time (PX4_SITL_SPEEDUP, default 1); a flight where the
companion's own log says it could not keep up (estimates withheld as late, IMU stalls, latency p99 > 50 ms)
is flown again at real time, and a companion that cannot keep up in real time fails."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from sitl.ap_scenario import load_px4_scenario
from sitl.ardupilot import check_limits, fly_keeping_up, table
from sitl.px4 import diagnostics_text, find_tarball, fly

TAR = find_tarball()
SPEEDUP = float(os.environ.get("PX4_SITL_SPEEDUP", "1"))
pytestmark = [
    pytest.mark.slow,
    pytest.mark.e2e,
    pytest.mark.skipif(TAR is None, reason="no PX4 SITL firmware: set PX4_SITL to px4-sitl.tar.gz or its folder "
                                           "(../shared/px4-sitl/README.md)"),
]


@pytest.mark.timeout(900)
@pytest.mark.parametrize("mission", ["px4-loss30"])
def test_flies_through_gnss_loss_on_px4(mission: str, tmp_path: Path) -> None:
    sc = load_px4_scenario(mission)
    assert TAR is not None
    speedups = tuple(s for s in (SPEEDUP, 1.0) if s <= SPEEDUP)
    res, set_aside = fly_keeping_up(sc, binary=TAR, speedups=speedups, flier=fly, work=tmp_path / "work")
    report = f"{set_aside}\n{table(res.score)}\n{diagnostics_text(getattr(res, 'diagnostics', {}))}"
    assert not res.score.starved, f"the companion did not keep up even at speed-up {res.score.speedup:g}: " \
                                  f"{res.score.starved}\n{report}"
    missed = check_limits(res.score, sc.ci_limits)
    assert not missed, f"{missed}\n{report}"
