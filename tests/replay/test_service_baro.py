"""The autopilot's barometer in the service (issue 14 point 5): asked for, fused, refused when bad, and what it
is for: the height through a GNSS outage with an accelerometer z error the filter never saw.

Real pymavlink bytes both ways through the sans-I/O core (``Bench`` of test_service_core), the scripted
autopilot of test_service_peer streaming SCALED_PRESSURE as ArduPilot does (press_abs in hPa).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav2

from tests.replay.test_service_core import Bench
from tests.replay.test_service_peer import T0_US, Flight, Peer

OUTAGE = (T0_US + 20_000_000, T0_US + 50_000_000)


def _interval_requests(b: Bench) -> set[int]:
    return {int(m.param1) for m in b.peer.of_type("COMMAND_LONG")
            if m.command == mav2.MAV_CMD_SET_MESSAGE_INTERVAL}


def _events(b: Bench, name: str) -> list[dict[str, object]]:
    return [kw for _, ev, kw in b.log.events if ev == name]


class TestStreams:
    @pytest.mark.parametrize(("sets", "asked"), [([], True), (["inputs.baro=off"], False),
                                                  (["filter.preset=paper"], False),
                                                  (["filter.preset=paper", "inputs.baro=on"], True)])
    def test_scaled_pressure_is_asked_for_with_the_product_preset(self, sets: list[str], asked: bool) -> None:
        b = Bench(sets, peer=Peer(Flight(baro_origin_alt_m=500.0)))
        b.run(3.0)
        assert (mav2.MAVLINK_MSG_ID_SCALED_PRESSURE in _interval_requests(b)) is asked
        assert (b.core.counters["baro_fused"] > 0) is asked
        assert (b.core.filter is not None and b.core.filter.config.baro) is asked


class TestFusion:
    def test_fused_from_the_first_reading_and_the_bias_is_the_origins_pressure_altitude(self) -> None:
        b = Bench(peer=Peer(Flight(baro_origin_alt_m=612.0)))
        b.run(12.0)
        assert _events(b, "baro_on")
        f = b.core.filter
        assert f is not None
        assert f.baro_bias_m == pytest.approx(612.0, abs=1.0)
        assert b.core.counters["baro_fused"] > 80
        assert b.core.counters["baro_gated"] == 0
        assert math.isfinite(b.core.nis_medians()["baro"])

    @pytest.mark.parametrize("bad_hpa", [0.0, math.nan, 5000.0])
    def test_a_bad_reading_is_counted_and_the_next_good_one_is_fused(self, bad_hpa: float) -> None:
        bad = (T0_US + 5_000_000, T0_US + 7_000_000)
        b = Bench(peer=Peer(Flight(baro_origin_alt_m=500.0, baro_bad_us=bad, baro_bad_hpa=bad_hpa)))
        b.run(10.0)
        assert b.core.counters["SCALED_PRESSURE_rejected"] == 20  # 2 s at 10 Hz
        assert b.core.counters["baro_fused"] > 60
        f = b.core.filter
        assert f is not None and f.baro_bias_m == pytest.approx(500.0, abs=1.0)
        assert b.vpe() and all(math.isfinite(m.z) for m in b.vpe())

    def test_time_going_backwards_is_refused(self) -> None:
        b = Bench(peer=Peer(Flight(baro_origin_alt_m=500.0)))
        b.run(3.0)
        fused = b.core.counters["baro_fused"]
        old = b.peer.mav.scaled_pressure_encode((b.t - 2_000_000) // 1000, 954.0, 0.0, 2000)
        b.peer.send(old)
        b.deliver()
        assert b.core.counters["baro_time_backwards"] == 1
        assert b.core.counters["baro_fused"] == fused


def _height_error_through_outage(sets: list[str]) -> tuple[float, float]:
    """The |z| of the last estimate sent inside a 30 s outage with 0.05 m/s^2 of accelerometer z error
    (level flight at z = 0), and its sent z standard deviation."""
    flight = Flight(outage_us=OUTAGE, baro_origin_alt_m=500.0, acc_z_error_mps2=0.05)
    b = Bench(sets, peer=Peer(flight))
    b.run((OUTAGE[1] - T0_US) * 1e-6 - 0.5)
    last = b.vpe()[-1]
    assert last.usec >= OUTAGE[1] - 1_500_000  # still estimating at the end of the outage
    return abs(float(last.z)), math.sqrt(float(last.covariance[11]))  # z-z in the upper-right triangle (urt21)


class TestOutage:
    def test_the_height_holds_on_the_barometer_and_runs_away_without_it(self) -> None:
        err_on, sig_on = _height_error_through_outage([])
        err_off, _ = _height_error_through_outage(["inputs.baro=off"])
        # 0.05 m/s^2 for 30 s is 22 m of height by double integration
        assert err_off > 10.0
        assert err_on < 1.0
        assert err_on < 3.0 * sig_on
        assert np.isfinite([err_on, sig_on]).all()
