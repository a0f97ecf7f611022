"""output.speed_max_sigma_mps: VISION_SPEED_ESTIMATE is held back while we cannot vouch for the velocity.

ArduPilot fuses VISION_SPEED_ESTIMATE at VISO_VEL_M_NSE (0.1 m/s) whatever covariance it carries, so a
velocity whose sigma has grown through an outage would be taken as if it were good. With the limit set,
the service stops sending it once the sent horizontal velocity sigma passes the limit, keeps sending the
position (whose covariance ArduPilot reads), and sends the velocity again once GNSS has pulled the sigma
back down. Flown offline through the service core on hover-jam15 (outage [70, 85) s of sensor time).
"""

from __future__ import annotations

import numpy as np
import pytest

from sitl.offline import offline_config, run_offline
from sitl.replay import ReplayResult
from sitl.replay_source import from_scenario

pytestmark = [pytest.mark.e2e]

LIMIT_MPS = 0.3


@pytest.fixture(scope="module")
def held() -> ReplayResult:
    inp = from_scenario("hover-jam15", seed=2)
    return run_offline(inp, cfg=offline_config({**inp.service_settings(), "output.speed_max_sigma_mps": LIMIT_MPS}))


def _stamps_s(res: ReplayResult, kind: str) -> np.ndarray:
    return np.array([r.msg.usec * 1e-6 for r in res.received if r.msg.get_type() == kind])


def test_speed_held_in_the_outage_position_goes_on(held: ReplayResult) -> None:
    (t0_us, t1_us), = held.inp.outages
    t0, t1 = t0_us * 1e-6, t1_us * 1e-6
    vpe, vse = _stamps_s(held, "VISION_POSITION_ESTIMATE"), _stamps_s(held, "VISION_SPEED_ESTIMATE")
    # before the outage every estimate carries its velocity (the filter has long converged by 20 s)
    normal = vpe[(vpe > 20.0) & (vpe < t0)]
    assert normal.size > 100 and np.isin(normal, vse).all()
    # late in the outage: positions, no velocity
    late = vpe[(vpe > t0 + 8.0) & (vpe < t1)]
    assert late.size > 100
    assert not np.isin(late, vse).any()
    # the held stretch starts inside the outage, once the sigma passed the limit
    first_held = min(t for t in vpe if t > 20.0 and t not in set(vse.tolist()))
    assert t0 < first_held < t0 + 8.0
    # after the return the velocity comes back
    assert np.any(vse > t1 + 1.0)
    after = vpe[vpe > t1 + 10.0]
    assert after.size > 100 and np.isin(after, vse).all()


def test_speed_hold_reports_the_velocity_sigma_that_caused_it(held: ReplayResult) -> None:
    vse = [r.msg for r in held.received if r.msg.get_type() == "VISION_SPEED_ESTIMATE"]
    (t0_us, _), = held.inp.outages
    # what was sent in the outage before the hold carried a covariance within the limit
    in_outage = [m for m in vse if m.usec >= t0_us]
    sent_sigma = [float(np.sqrt(m.covariance[0] + m.covariance[4])) for m in in_outage if m.usec < t0_us + 8_000_000]
    assert sent_sigma and max(sent_sigma) <= LIMIT_MPS + 1e-6
