"""The barometer (issue 14 point 5; not in the paper): ISA conversion, the bias state and its update.

y_baro = -p_d + b + white noise, b a random walk (docs/estimator.md "Barometer"). These tests check the
conversion against the standard atmosphere's table values, the exact start of the bias from the first
reading, the state switch on and off mid-flight, rejections, and what the channel is for: a vertical that
stays put through a 60 s GNSS outage with a wrong accelerometer z bias, where it runs away without it.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from estimator.baro import pressure_altitude_m, pressure_pa
from estimator.filter import FilterConfig, NavFilter
from estimator.types import BaroSample, GnssFix, ImuSample

G = 9.80665


class TestIsa:
    @pytest.mark.parametrize(("alt_m", "press_pa"), [(0.0, 101_325.0), (1000.0, 89_874.6), (5000.0, 54_019.9),
                                                    (-500.0, 107_478.0)])
    def test_standard_atmosphere_table(self, alt_m: float, press_pa: float) -> None:
        # ICAO standard atmosphere table values (Pa, as the tables round them: 1 Pa is 8 cm)
        assert pressure_pa(alt_m) == pytest.approx(press_pa, abs=1.0)
        assert pressure_altitude_m(press_pa) == pytest.approx(alt_m, abs=0.1)

    @pytest.mark.parametrize("bad", [math.nan, 0.0, -5.0, 5_000.0, 130_000.0, math.inf])
    def test_impossible_pressures_give_nan(self, bad: float) -> None:
        assert math.isnan(pressure_altitude_m(bad))


def _filter(baro: bool, **kw: object) -> NavFilter:
    f = NavFilter(FilterConfig(baro=baro, gravity_mps2=G, **kw))  # type: ignore[arg-type]
    f.initialize(0, np.zeros(3), np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]))
    return f


def _static_imu(t_us: int, acc_bias_z: float = 0.0) -> ImuSample:
    return ImuSample(t_us, np.array([0.0, 0.0, -G + acc_bias_z]), np.zeros(3))


class TestBiasState:
    def test_first_reading_starts_the_bias_exactly_and_adds_no_height_information(self) -> None:
        f = _filter(True)
        f._x[2] = -3.0  # the filter believes 3 m up
        P_before = f._P.copy()
        rep = f.update_baro(BaroSample(0, 612.5))
        assert not rep.fused and rep.reason == "bias start"
        ib = f._n - 1
        assert f.baro_bias_m == pytest.approx(612.5 - 3.0)
        # b = y + p_d: its covariance is p_d's row plus R; nothing else changes
        np.testing.assert_allclose(f._P[ib, :ib], P_before[2, :ib])
        assert f._P[ib, ib] == pytest.approx(P_before[2, 2] + 0.5**2)
        np.testing.assert_array_equal(f._P[:ib, :ib], P_before[:ib, :ib])
        # the same reading again is exactly what the filter predicts: innovation 0
        rep2 = f.update_baro(BaroSample(0, 612.5))
        assert rep2.fused and rep2.innovation[0] == pytest.approx(0.0, abs=1e-9)
        assert f.state().pos_ned_m[2] == pytest.approx(-3.0, abs=1e-9)

    def test_a_reading_at_the_same_instant_says_nothing_about_height(self) -> None:
        # b is started from p_d, so a second reading before any time has passed can only correct the first
        # one's noise: the innovation is v2 - v1, uncorrelated with p_d (a climb takes time)
        f = _filter(True)
        f.update_baro(BaroSample(0, 100.0))
        sig_before = math.sqrt(f.state().pos_cov_ned_m2[2, 2])
        rep = f.update_baro(BaroSample(0, 102.0))
        assert rep.fused and rep.innovation_cov[0, 0] == pytest.approx(2 * 0.5**2)
        assert f.state().pos_ned_m[2] == pytest.approx(0.0, abs=1e-9)
        assert math.sqrt(f.state().pos_cov_ned_m2[2, 2]) == pytest.approx(sig_before)

    def test_without_the_state_the_reading_is_absent_and_nan_is_counted(self) -> None:
        f = _filter(False)
        assert f.update_baro(BaroSample(0, 10.0)).reason == "absent"
        g = _filter(True)
        rep = g.update_baro(BaroSample(0, math.nan))
        assert rep.reason == "non-finite" and not rep.fused
        assert g.counters()["rejected_baro"] == 1
        assert math.isnan(g.baro_bias_m)

    def test_gate(self) -> None:
        f = _filter(True)
        f.update_baro(BaroSample(0, 100.0))
        rep = f.update_baro(BaroSample(0, 150.0), gate_nis=9.0)
        assert not rep.fused and rep.reason == "gate" and rep.nis > 9.0
        assert f.state().pos_ned_m[2] == pytest.approx(0.0)

    @pytest.mark.parametrize("mode", ["vertical", "full"])
    def test_the_vertical_update_moves_only_the_vertical_channel(self, mode: str) -> None:
        f = _filter(True, baro_update=mode, gyro_drift=True)
        rng = np.random.default_rng(5)
        for k in range(1, 301):  # a banked turn on GNSS builds the cross-correlations a full update would use
            f.predict(ImuSample(k * 10_000, np.array([0.5, 1.0, -G]), np.array([0.02, -0.01, 0.1])))
            if k % 20 == 0:
                f.update_gnss(GnssFix(k * 10_000, rng.normal(0.0, 1.0, 3), rng.normal(0.0, 0.2, 3)))
            if k == 100:
                f.update_baro(BaroSample(k * 10_000, 100.0))
        x0, P0 = f._x.copy(), f._P.copy()
        rep = f.update_baro(BaroSample(3_000_000, 103.0))
        assert rep.fused
        ib = f._n - 1
        moved = np.flatnonzero(np.abs(f._x - x0) > 1e-12)
        vertical = {2, 5, 12, 15, ib}
        if mode == "vertical":
            assert set(moved.tolist()) <= vertical and {2, ib} <= set(moved.tolist())
            others = [i for i in range(f._n) if i not in vertical]
            np.testing.assert_allclose(f._P[np.ix_(others, others)], P0[np.ix_(others, others)], atol=1e-15)
        else:
            assert not set(moved.tolist()) <= vertical  # the full update reaches the horizontal and attitude
        assert np.linalg.eigvalsh(f._P).min() > -1e-12

    def test_the_vertical_update_is_never_more_confident_than_the_full_one(self) -> None:
        out = {}
        for mode in ("vertical", "full"):
            f = _filter(True, baro_update=mode)
            for k in range(1, 201):
                f.predict(ImuSample(k * 10_000, np.array([0.3, 0.0, -G]), np.array([0.0, 0.0, 0.05])))
            f.update_baro(BaroSample(2_000_000, 10.0))
            for k in range(201, 401):
                f.predict(ImuSample(k * 10_000, np.array([0.3, 0.0, -G]), np.array([0.0, 0.0, 0.05])))
            f.update_baro(BaroSample(4_000_000, 10.5))
            out[mode] = f._P.copy()
        # Schmidt's update with the suboptimal gain M K: its covariance minus the optimal one is PSD
        assert np.linalg.eigvalsh(out["vertical"] - out["full"]).min() > -1e-9

    def test_switching_the_state_on_and_off_mid_flight_keeps_the_others(self) -> None:
        f = _filter(False, gyro_drift=True)
        for k in range(1, 101):
            f.predict(_static_imu(k * 10_000, 0.02))
        x0, P0, n0 = f._x.copy(), f._P.copy(), f._n
        f.config = f.config.replace(baro=True)
        assert f._n == n0 + 1
        np.testing.assert_array_equal(f._x[:n0], x0)
        np.testing.assert_array_equal(f._P[:n0, :n0], P0)
        assert f._gd is not None and f._gd.stop == n0  # the drift rate stays where it was, before the bias
        for k in range(101, 201):  # the placeholder variance keeps P positive definite until a reading
            f.predict(_static_imu(k * 10_000, 0.02))
        assert f.update_baro(BaroSample(2_000_000, 50.0)).reason == "bias start"
        assert f.update_baro(BaroSample(2_000_000, 50.0)).fused
        f.config = f.config.replace(baro=False)
        assert f._n == n0 and math.isnan(f.baro_bias_m)
        f.predict(_static_imu(2_010_000, 0.02))

    def test_a_reset_keeping_the_biases_keeps_the_barometer_bias(self) -> None:
        f = _filter(True)
        f.update_baro(BaroSample(0, 700.0))
        f.reset(10, np.zeros(3), np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]), keep_biases=True)
        assert f.baro_bias_m == pytest.approx(700.0)
        f.reset(20, np.zeros(3), np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]))
        assert math.isnan(f.baro_bias_m)
        assert f.update_baro(BaroSample(20, 700.0)).reason == "bias start"


def _hover_with_outage(baro: bool, seed: int) -> tuple[float, float]:
    """A level hover at 100 Hz, GNSS at 5 Hz for 30 s, then 60 s without; the accelerometer z reads
    0.03 m/s^2 off from t = 30 s (a bias step the filter could not have learned). Returns the height error
    at the end (m) and the reported 1-sigma."""
    rng = np.random.default_rng(seed)
    f = _filter(baro)
    baro_offset = 480.0 + rng.normal(0.0, 5.0)
    bias_rw = 0.0
    for k in range(1, 9001):
        t = k * 10_000
        bias = 0.03 if k > 3000 else 0.0
        f.predict(ImuSample(t, np.array([0.0, 0.0, -G + bias]) + rng.normal(0.0, 0.01, 3),
                            rng.normal(0.0, 1e-4, 3)))
        if k % 20 == 0 and k <= 3000:
            f.update_gnss(GnssFix(t, rng.normal(0.0, [1.0, 1.0, 2.0]), rng.normal(0.0, 0.1, 3)))
        if k % 5 == 0:
            bias_rw += rng.normal(0.0, 0.02 * math.sqrt(0.05))
            f.update_baro(BaroSample(t, baro_offset + bias_rw + rng.normal(0.0, 0.3)))
    s = f.state()
    return float(abs(s.pos_ned_m[2])), float(math.sqrt(s.pos_cov_ned_m2[2, 2]))


class TestOutage:
    @pytest.mark.parametrize("seed", [1, 2])
    def test_the_barometer_holds_the_height_where_the_accelerometer_runs_away(self, seed: int) -> None:
        err_on, sig_on = _hover_with_outage(True, seed)
        err_off, _ = _hover_with_outage(False, seed)
        # 0.03 m/s^2 over 60 s is 54 m of dead reckoning; the barometer keeps it to its noise and drift
        assert err_off > 20.0
        assert err_on < 1.5
        assert err_on < 3.0 * sig_on  # and the sigma says so honestly
