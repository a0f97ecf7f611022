"""A 15 s GNSS outage cut into a real flight log (ArduPilot log171), through the service core offline.

Regression bounds from the figures measured in docs/accuracy.md (horizontal error over the cut,
reference = the held-back real GNSS): with the recommended outage settings the product measured
5.2 m RMS / 10.9 m max on this window before the AHRS-offset states, 4.2 / 9.2 m with them (the
service defaults of 2026-12-13 before that day's outage changes: 10.1 / 20.4 m; the
benchmark [12] 8.2 / 17.2 m; free dead reckoning from the reference state 7.6 / 15.6 m). The
bounds leave ~40 % margin over the measured run; the test fails if the product falls back to
the benchmark's level. Skipped when the shared flight-log data is not present.

Since the closed-loop ArduPilot flights (issue 13) the defaults for an autopilot's IMU no longer fuse the
autopilot's attitude (it is shaped by our estimate once the autopilot flies on it), estimate the gyro bias
drift and take GPS_RAW_INT as 0.12 s late: on this open-loop log that costs 4.1 -> 9.3 m RMS (documented in
docs/accuracy.md with the reason); the configuration of before is kept as a second case so that it cannot
silently rot, and the default's bound catches a blow-up of the new one.

Since the barometer (issue 14 point 5; the log's BARO is replayed as SCALED_PRESSURE) the configuration of
before is that one with ``inputs.baro=off``; with the barometer it is a third case. On this one onset it
measured 8.3 / 14.4 m against 4.1 / 8.2 m without; on four other onsets of the same log it was better on two
(170 s: 0.49 vs 0.87 m, 190 s: 6.8 vs 7.8 m) and not comparable on two (the safety net stopped at different
points): one onset's tilt/bias split, not a trend (docs/accuracy.md "Eighth session").
"""

from __future__ import annotations

import pytest

from companion.logsource import flightlog_dir

LOG = flightlog_dir() / "ardupilot-copter-quad-ac33dev-2015-log171.bin"

# the measured recommendation of docs/accuracy.md (keys of companion/config.py)
RECOMMENDED = {"outage.dop_threshold": 16.0, "outage.gate_probability": 0.9999999}


# the open-loop configuration of before the closed-loop flights (the autopilot's attitude fused, MTi noise model,
# GPS_RAW_INT taken at its stamp)
OPEN_LOOP = ["filter.autopilot_attitude=always", "filter.imu_class=mti", "inputs.gps_delay_s=0"]


@pytest.mark.slow
@pytest.mark.skipif(not LOG.exists(), reason="shared flight-log data not present")
@pytest.mark.parametrize("sets, rms_max_m, max_max_m", [
    ([], 13.0, 32.0),  # measured 8.4 / 20.8 m with the barometer (9.3 / 22.7 m without)
    ([*OPEN_LOOP, "inputs.baro=off"], 6.0, 12.0),  # measured 4.1 / 8.2 m (benchmark [12]: 8.2 / 17.2 m)
    (OPEN_LOOP, 12.0, 20.0),  # measured 8.3 / 14.4 m
])
def test_log171_15s_outage_with_recommended_outage_settings(sets: list[str], rms_max_m: float,
                                                           max_max_m: float) -> None:
    from sitl.bench_logs import _horizontal
    from sitl.offline import offline_config, run_offline
    from sitl.replay_source import from_log

    inp = from_log(LOG, [(130.0, 15.0)], seed=0)
    res = run_offline(inp, cfg=offline_config(RECOMMENDED, sets))
    err = _horizontal(inp, res.estimates.t_us, res.estimates.pos_ned_m, inp.outages[0])
    assert res.estimates.t_us.size > 0
    assert err["rms"] <= rms_max_m, err
    assert err["max"] <= max_max_m, err
