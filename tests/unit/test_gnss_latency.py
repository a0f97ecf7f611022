"""The online GNSS lag estimate (estimator/latency.py) and the filter's prediction history it reads."""

from __future__ import annotations

import math

import numpy as np
import pytest

from estimator.filter import FilterConfig, NavFilter
from estimator.latency import GnssLatencyEstimator
from estimator.types import ImuSample

DT_US = 10_000  # the filter's 100 Hz history


def _vel(t_s: np.ndarray, manoeuvre: bool) -> np.ndarray:
    """A vehicle accelerating back and forth (legs of 2 m/s^2), or holding a constant velocity."""
    if not manoeuvre:
        return np.column_stack([np.full_like(t_s, 3.0), np.full_like(t_s, -1.0), np.zeros_like(t_s)])
    return np.column_stack([6.0 * np.sin(2 * math.pi * t_s / 18.0), 4.0 * np.sin(2 * math.pi * t_s / 11.0),
                            np.zeros_like(t_s)])


def _feed(lag_s: float, *, manoeuvre: bool = True, noise_mps: float = 0.05, seconds: float = 120.0,
          start_s: float = 0.12, seed: int = 1) -> GnssLatencyEstimator:
    """5 Hz fixes whose velocity is ``lag_s`` older than their stamp, against an exact strapdown history."""
    rng = np.random.default_rng(seed)
    t_hist = np.arange(0.0, seconds + 1.0, DT_US * 1e-6)
    cum = _vel(t_hist, manoeuvre) - _vel(t_hist[:1], manoeuvre)  # C(t) = v(t) - v(0)
    t_hist_us = np.round(t_hist * 1e6)

    def cum_dv_at(times_us: np.ndarray) -> np.ndarray | None:
        if times_us.min() < t_hist_us[0] or times_us.max() > t_hist_us[-1]:
            return None
        return np.column_stack([np.interp(times_us, t_hist_us, cum[:, k]) for k in range(3)])

    est = GnssLatencyEstimator(start_s)
    for t in np.arange(1.0, seconds, 0.2):
        v = _vel(np.array([t - lag_s]), manoeuvre)[0] + rng.normal(0.0, noise_mps, 3)
        est.observe(int(round(t * 1e6)), v, cum_dv_at)
    return est


@pytest.mark.parametrize("lag_s", [0.0, 0.03, 0.08, 0.12, 0.2])
def test_the_lag_is_found_during_manoeuvres(lag_s: float) -> None:
    est = _feed(lag_s)
    assert est.confident
    assert est.value_s == pytest.approx(lag_s, abs=0.006)


def test_noise_free_fixes_give_the_lag_to_a_millisecond() -> None:
    est = _feed(0.08, noise_mps=0.0)
    assert est.confident and est.value_s == pytest.approx(0.08, abs=0.001)


def test_a_constant_velocity_says_nothing_and_the_configured_lag_stays() -> None:
    """A hover or a straight line at constant speed: every lag fits alike, the estimate is never used."""
    est = _feed(0.05, manoeuvre=False, start_s=0.12)
    assert est.used > 100
    assert not est.confident
    assert est.value_s == 0.12


def test_too_few_fixes_are_not_enough() -> None:
    est = _feed(0.08, seconds=2.5)
    assert not est.confident and est.value_s == 0.12


def test_a_lag_beyond_the_searched_range_is_not_taken() -> None:
    """A minimum at the edge of the grid (a lag above 0.3 s) is not an estimate: the configured value stays."""
    est = _feed(0.45)
    assert not est.confident and est.value_s == 0.12


def test_history_out_of_reach_and_bad_velocities_are_skipped() -> None:
    """Each fix is evaluated when the next one arrives (a negative candidate lag needs the history after its
    stamp), paired with the earlier fixes 0.2-1.5 s back."""
    est = GnssLatencyEstimator(0.1)
    zeros = lambda t: np.zeros((len(t), 3))  # noqa: E731
    est.observe(1_000_000, np.array([1.0, 0.0, 0.0]), lambda t: None)
    est.observe(1_200_000, np.array([1.5, 0.0, 0.0]), lambda t: None)  # evaluates the first: nothing to pair
    est.observe(1_400_000, np.array([1.5, 0.0, 0.0]), lambda t: None)  # the second pairs, no history: skipped
    assert est.skipped == 1 and est.used == 0
    est.observe(1_500_000, np.array([math.nan, 0.0, 0.0]), zeros)  # ignored: nothing evaluated
    assert est.skipped == 1 and est.used == 0
    est.reset_pair()
    est.observe(1_600_000, np.array([1.0, 0.0, 0.0]), zeros)
    est.observe(4_000_000, np.array([1.0, 0.0, 0.0]), zeros)  # the first after a reset: opens, no partner
    est.observe(4_200_000, np.array([1.0, 0.0, 0.0]), zeros)  # 2.4 s after the one before: beyond every baseline
    assert est.used == 0 and est.skipped == 1
    est.observe(4_400_000, np.array([1.0, 0.0, 0.0]), zeros)  # pairs with 4.0 s (0.2 s back)
    assert est.used == 1
    with pytest.raises(ValueError):
        GnssLatencyEstimator(-0.1)


def test_the_filter_history_is_the_strapdown_velocity_change() -> None:
    """NavFilter.cum_dv_at: differences of it are the predicted velocity change between two past times
    (here a constant 1 m/s^2 north, level), and None outside the history."""
    f = NavFilter(FilterConfig.autopilot_imu().replace(init_att_sigma_rad=1e-4, init_yaw_sigma_rad=1e-4))
    t0 = 5_000_000
    f.initialize(t0, np.zeros(3), np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]))
    g = 9.80665
    for k in range(1, 301):
        f.predict(ImuSample(t0 + k * DT_US, np.array([1.0, 0.0, -g]), np.zeros(3)))
    c = f.cum_dv_at(np.array([t0 + 50 * DT_US, t0 + 250 * DT_US, t0 + 255_000 + 50 * DT_US]))
    assert c is not None
    assert c[1, 0] - c[0, 0] == pytest.approx(2.0, abs=1e-3)  # 2 s at 1 m/s^2
    assert c[2, 0] - c[0, 0] == pytest.approx(0.255, abs=1e-3)  # between samples: interpolated
    assert abs(c[1, 1] - c[0, 1]) < 1e-6
    assert f.cum_dv_at(np.array([t0 - 1_000_000])) is None
    assert f.cum_dv_at(np.array([t0 + 400 * DT_US])) is None
