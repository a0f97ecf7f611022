"""The safety net's numerics: the growth bound, the strapdown dead reckoning and the filter-vs-DR monitor."""

from __future__ import annotations

import math

import numpy as np
import pytest

from estimator.integrity import DeadReckoner, GrowthBound, IntegrityMonitor, MonitorLimits, horizontal_sigma
from estimator.types import ImuSample

G = 9.80665
S = 1_000_000
LEVEL = np.array([1.0, 0.0, 0.0, 0.0])
YAW_EAST = np.array([math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)])  # body x points east


def run_dr(dr: DeadReckoner, seconds: float, acc: tuple[float, ...] | np.ndarray,
           gyro: tuple[float, ...] | np.ndarray, dt_us: int = 10_000) -> None:
    t = dr.t_us
    for _ in range(int(seconds * S / dt_us)):
        t += dt_us
        dr.step(ImuSample(t, np.array(acc), np.array(gyro)))


class TestGrowthBound:
    def test_formula_and_floor(self) -> None:
        """sigma_p0 + sigma_v0 t + 0.5 a t^2, never below the filter's own sigma."""
        b = GrowthBound(onset_us=10 * S, pos_sigma0_m=0.5, vel_sigma0_mps=0.1, acc_residual_mps2=0.04)
        assert b.pos_sigma_m(10 * S) == pytest.approx(0.5)
        assert b.pos_sigma_m(40 * S) == pytest.approx(0.5 + 3.0 + 0.5 * 0.04 * 900)
        assert b.pos_sigma_m(40 * S, filter_pos_sigma_m=50.0) == pytest.approx(50.0)
        assert b.vel_sigma_mps(40 * S) == pytest.approx(0.1 + 0.04 * 30)
        assert b.pos_sigma_m(5 * S) == pytest.approx(0.5)  # before the onset: no negative time

    def test_consistency_scales_with_time(self) -> None:
        """A 40 m offset is not believable 1 s into an outage, and is after 60 s."""
        b = GrowthBound(0, 0.3, 0.1, 0.04)
        assert not b.consistent(40.0, 1 * S, fix_sigma_m=0.5, n_sigma=3.0)
        assert b.consistent(40.0, 60 * S, fix_sigma_m=0.5, n_sigma=3.0)
        assert not b.consistent(math.nan, 60 * S, fix_sigma_m=0.5, n_sigma=3.0)

    def test_horizontal_sigma(self) -> None:
        assert horizontal_sigma(np.diag([9.0, 16.0, 100.0])) == pytest.approx(5.0)


class TestDeadReckoner:
    def test_level_at_rest_stays_put(self) -> None:
        dr = DeadReckoner(0, np.zeros(3), np.zeros(3), LEVEL, np.zeros(3), np.zeros(3), gravity_mps2=G)
        run_dr(dr, 30.0, (0.0, 0.0, -G), (0.0, 0.0, 0.0))
        assert np.abs(dr.pos_ned_m).max() < 1e-6

    def test_forward_push_heading_east(self) -> None:
        """1 m/s^2 along body x with the nose east: 50 m east after 10 s (0.5 a t^2), from 2 m/s north."""
        dr = DeadReckoner(0, np.zeros(3), np.array([2.0, 0.0, 0.0]), YAW_EAST, np.zeros(3), np.zeros(3),
                          gravity_mps2=G)
        run_dr(dr, 10.0, (1.0, 0.0, -G), (0.0, 0.0, 0.0))
        assert dr.pos_ned_m[0] == pytest.approx(20.0, abs=1e-6)
        assert dr.pos_ned_m[1] == pytest.approx(50.0, abs=1e-3)
        assert dr.vel_ned_mps[1] == pytest.approx(10.0, abs=1e-6)

    def test_biases_are_removed(self) -> None:
        """A sensor reading only its biases is a vehicle at rest."""
        ab, gb = np.array([0.1, -0.05, 0.02]), np.array([1e-3, -2e-3, 5e-4])
        dr = DeadReckoner(0, np.zeros(3), np.zeros(3), LEVEL, ab, gb, gravity_mps2=G)
        run_dr(dr, 20.0, ab + np.array([0.0, 0.0, -G]), gb)
        assert np.abs(dr.pos_ned_m).max() < 1e-6
        assert np.allclose(dr.q_ned_from_body_wxyz, LEVEL)

    def test_tilt_from_gyro_drives_position(self) -> None:
        """An uncompensated roll rate tilts the specific force: the horizontal drift is about g w t^3 / 6."""
        w = 1e-3
        dr = DeadReckoner(0, np.zeros(3), np.zeros(3), LEVEL, np.zeros(3), np.zeros(3), gravity_mps2=G)
        run_dr(dr, 20.0, (0.0, 0.0, -G), (w, 0.0, 0.0))
        assert abs(dr.pos_ned_m[1]) == pytest.approx(G * w * 20.0 ** 3 / 6.0, rel=0.02)

    def test_bad_samples_skipped(self) -> None:
        dr = DeadReckoner(0, np.zeros(3), np.zeros(3), LEVEL, np.zeros(3), np.zeros(3))
        dr.step(ImuSample(10_000, np.array([math.nan, 0.0, -G]), np.zeros(3)))
        dr.step(ImuSample(10_000, np.array([0.0, 0.0, -G]), np.zeros(3)))  # time not increasing
        dr.step(ImuSample(2 * S, np.array([5.0, 0.0, -G]), np.zeros(3)))  # gap > max_dt_s
        assert dr.skipped == 3 and dr.steps == 0
        assert np.abs(dr.vel_ned_mps).max() == 0.0


class TestMonitor:
    def _pair(self) -> tuple[DeadReckoner, DeadReckoner]:
        def mk(bias: float) -> DeadReckoner:
            return DeadReckoner(0, np.zeros(3), np.zeros(3), LEVEL, np.array([bias, 0.0, 0.0]), np.zeros(3),
                                gravity_mps2=G)
        return mk(0.0), mk(0.2)

    def test_corrupted_filter_trips_within_seconds(self) -> None:
        """A filter whose accelerometer bias is 0.2 m/s^2 off: the velocity test trips at about
        (0.3 m/s) / (0.2 - 0.1 m/s^2) = 3 s, while its position is still about 1 m off."""
        dr, corrupted = self._pair()
        mon = IntegrityMonitor(dr, MonitorLimits(gravity_mps2=G))
        tripped = None
        for k in range(1, 1001):
            t = k * 10_000
            s = ImuSample(t, np.array([0.0, 0.0, -G]), np.zeros(3))
            mon.on_imu(s)
            corrupted.step(s)
            v = mon.check(t, corrupted.pos_ned_m, corrupted.vel_ned_mps)
            if not v.ok:
                tripped = v
                break
        assert tripped is not None
        assert tripped.t_s == pytest.approx(3.05, abs=0.2)
        assert tripped.pos_diff_m < 1.5
        assert "m/s from dead reckoning" in tripped.why()

    def test_agreeing_filter_never_trips_in_a_long_outage(self) -> None:
        """Filter = dead reckoning (up to 1 cm of numerical difference): 120 s without a trip."""
        dr, _ = self._pair()
        mon = IntegrityMonitor(dr, MonitorLimits())
        for k in range(1, 121):
            t = k * S
            mon.on_imu(ImuSample(t, np.array([0.0, 0.0, -G]), np.zeros(3)))
            assert mon.check(t, dr.pos_ned_m + 0.01, dr.vel_ned_mps).ok
        assert mon.worst_ratio < 0.01

    def test_limits_grow(self) -> None:
        lim = MonitorLimits(pos_margin_m=2.0, vel_margin_mps=0.5, acc_disagreement_mps2=0.05,
                            gyro_bias_sigma_radps=2e-4, gravity_mps2=G)
        assert lim.pos_limit_m(0.0) == 2.0 and lim.vel_limit_mps(0.0) == 0.5  # explicit figures, not defaults
        assert lim.pos_limit_m(60.0) == pytest.approx(2.0 + 0.5 * 0.05 * 3600 + G * 2e-4 * 60 ** 3 / 6)
        assert lim.vel_limit_mps(60.0) == pytest.approx(0.5 + 0.05 * 60 + G * 2e-4 * 3600 / 2)

    def test_filter_attitude_mode_ignores_a_gyro_bias_error(self) -> None:
        """With the filter's attitude the dead reckoning does not drift with a wrongly learned gyro bias
        (1e-3 rad/s of roll here), which integrating the gyros does (tilt -> about g w t^3 / 6)."""
        gyro_dr = DeadReckoner(0, np.zeros(3), np.zeros(3), LEVEL, np.zeros(3), np.array([1e-3, 0.0, 0.0]),
                               gravity_mps2=G)
        filt_dr = DeadReckoner(0, np.zeros(3), np.zeros(3), LEVEL, np.zeros(3), np.array([1e-3, 0.0, 0.0]),
                               gravity_mps2=G)
        for k in range(1, 2001):
            s = ImuSample(k * 10_000, np.array([0.0, 0.0, -G]), np.zeros(3))
            gyro_dr.step(s)
            filt_dr.step(s, LEVEL)  # the filter kept the vehicle level (it fused an attitude input)
        assert abs(gyro_dr.pos_ned_m[1]) > 10.0
        assert np.abs(filt_dr.pos_ned_m).max() < 1e-6

    def test_non_finite_filter_output_trips(self) -> None:
        dr, _ = self._pair()
        mon = IntegrityMonitor(dr, MonitorLimits())
        assert not mon.check(0, np.array([math.nan, 0.0, 0.0]), np.zeros(3)).ok
