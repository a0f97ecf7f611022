"""``filter.adaptive_noise`` on a real Pixhawk log (ArduPilot log171) through the service core offline.

The default noise model is an MTi's; this log's IMU in flight is noisier, and the filter's GNSS velocity NIS
median is about 4.3 where ~1.4 is consistent (2 dof: GPS_RAW_INT has no vertical velocity). With the
adaptive accelerometer noise it must come down toward consistency, the scale must have been raised from
trusted fixes, and it must not move during the cut (nothing to learn from in an outage). Skipped when the
shared flight-log data is not present.
"""

from __future__ import annotations

from typing import Any

import pytest

from companion.logsource import flightlog_dir

LOG = flightlog_dir() / "ardupilot-copter-quad-ac33dev-2015-log171.bin"


class _Events:
    def __init__(self) -> None:
        self.events: list[tuple[str, dict[str, Any]]] = []

    def __getattr__(self, level: str) -> Any:
        def log(event: str, **kw: Any) -> None:
            self.events.append((event, kw))
        return log


@pytest.mark.slow
@pytest.mark.skipif(not LOG.exists(), reason="shared flight-log data not present")
def test_log171_adaptive_noise_is_consistent_and_frozen_in_the_cut() -> None:
    from sitl.offline import offline_config, run_offline
    from sitl.replay_source import from_log

    inp = from_log(LOG, [(130.0, 15.0)], seed=0)
    fixed = run_offline(inp, cfg=offline_config(sets=[]))
    log = _Events()
    adapted = run_offline(inp, cfg=offline_config(sets=["filter.adaptive_noise=true"]), log=log)
    nis_fixed = fixed.score.extra["nis_median"]["gnss_vel"]
    nis_adapted = adapted.score.extra["nis_median"]["gnss_vel"]
    assert nis_fixed > 3.0, nis_fixed  # the MTi noise model on this IMU
    assert 0.8 < nis_adapted < 2.5, nis_adapted
    raised = [kw for ev, kw in log.events if ev == "acc_noise_adapted"]
    assert raised and max(kw["density_factor"] for kw in raised) > 3.0, raised
    # nothing learned in the cut: no change logged inside it, and the 10 s stats lines agree
    w0, w1 = (t * 1e-6 for t in inp.outages[0])
    assert not [kw for kw in raised if w0 <= kw["t_s"] < w1], raised
    stats = [kw for ev, kw in log.events if ev == "stats" and kw.get("health") == "outage"]
    factors = {kw["acc_noise_factor"] for kw in stats}
    assert stats and len(factors) == 1, stats
