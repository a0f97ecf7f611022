"""A 15 s GNSS outage cut into a real flight log (ArduPilot log171), through the service core offline.

Regression bounds from the figures measured in docs/accuracy.md (horizontal error over the cut,
reference = the held-back real GNSS): with the recommended outage settings the product measured
5.2 m RMS / 10.9 m max on this window before the AHRS-offset states, 4.2 / 9.2 m with them (the
service defaults of 2026-12-13 before that day's outage changes: 10.1 / 20.4 m; the
benchmark [12] 8.2 / 17.2 m; free dead reckoning from the reference state 7.6 / 15.6 m). The
bounds leave ~40 % margin over the measured run; the test fails if the product falls back to
the benchmark's level. Skipped when the shared flight-log data is not present.
"""

from __future__ import annotations

import pytest

from companion.logsource import flightlog_dir

LOG = flightlog_dir() / "ardupilot-copter-quad-ac33dev-2015-log171.bin"

# the measured recommendation of docs/accuracy.md (keys of companion/config.py)
RECOMMENDED = {"outage.dop_threshold": 16.0, "outage.gate_probability": 0.9999999}


@pytest.mark.slow
@pytest.mark.skipif(not LOG.exists(), reason="shared flight-log data not present")
def test_log171_15s_outage_with_recommended_outage_settings() -> None:
    from sitl.bench_logs import _horizontal
    from sitl.offline import offline_config, run_offline
    from sitl.replay_source import from_log

    inp = from_log(LOG, [(130.0, 15.0)], seed=0)
    res = run_offline(inp, cfg=offline_config(RECOMMENDED))
    err = _horizontal(inp, res.estimates.t_us, res.estimates.pos_ned_m, inp.outages[0])
    assert res.estimates.t_us.size > 0
    assert err["rms"] <= 7.5, err  # measured 4.2 m (benchmark [12]: 8.2 m)
    assert err["max"] <= 15.0, err  # measured 9.2 m (benchmark [12]: 17.2 m)
