"""Where the autopilot preset (``FilterConfig.autopilot_imu``) departs from ``FilterConfig()`` for the closed
loop: the sigma-point spread (``ukf_alpha`` 0.6, the ``filter.ukf_alpha`` key; docs/estimator.md, "Sigma point
spread") and the start accelerometer-bias prior (0.2 m/s^2 on a_b + a_w; "The closed loop", point 6)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.config import build_config
from companion.service import filter_config_from
from estimator.filter import FilterConfig, NavFilter
from estimator.types import FixType, GnssFix, ImuSample
from estimator.ukf import SigmaPoints, unscented_transform


def _state_count(cfg: FilterConfig) -> int:
    return int(NavFilter(cfg)._n)


def _ut_mean_cos(n: int, alpha: float, sigma: float) -> float:
    """The UT's mean of cos(x_0) for x ~ N(0, diag(sigma^2, small...)): one wide angle among n states."""
    sp = SigmaPoints(n, alpha, 2.0, 0.0)
    P = np.eye(n) * 1e-6
    P[0, 0] = sigma * sigma
    X = sp.points(np.zeros(n), P)
    y, _ = unscented_transform(np.cos(X[:, :1]), sp.Wm, sp.Wc, sqrt_wc=sp.sqrt_Wc)
    return float(y[0])


def test_autopilot_preset_keeps_every_covariance_weight_non_negative() -> None:
    """At 0.6 the centre weight of the covariance stays >= 0 for the preset's state count (with and without
    the barometer state), so the covariance is still formed as A^T A (exactly symmetric); just below 0.52 it
    would not be."""
    cfg = FilterConfig.autopilot_imu()
    assert cfg.ukf_alpha == pytest.approx(0.6)
    for c in (cfg, cfg.replace(baro=True)):
        n = _state_count(c)
        sp = SigmaPoints(n, c.ukf_alpha, c.ukf_beta, c.ukf_kappa)
        assert sp.sqrt_Wc is not None and (sp.Wc >= 0.0).all()
        assert sp.gamma == pytest.approx(0.6 * math.sqrt(n))
    assert SigmaPoints(_state_count(cfg), 0.5, 2.0, 0.0).sqrt_Wc is None


def test_smaller_spread_is_closer_to_the_exact_moment_of_a_wide_angle() -> None:
    """The reason for the preset: with ~28 states, alpha = 1 puts the points of a 20 deg heading sigma at
    +-106 deg, where cos() is nothing like its Taylor series; 0.6 (+-64 deg) is closer to the exact
    E[cos x] = exp(-sigma^2 / 2) of a Gaussian, and the error shrinks by more than half."""
    n = _state_count(FilterConfig.autopilot_imu())
    sigma = 0.35  # rad: the service's start heading sigma (filter.init_yaw_sigma_rad)
    exact = math.exp(-0.5 * sigma * sigma)
    err_wide = abs(_ut_mean_cos(n, 1.0, sigma) - exact)
    err_preset = abs(_ut_mean_cos(n, 0.6, sigma) - exact)
    assert err_preset < 0.5 * err_wide
    assert err_preset < 0.006


@pytest.mark.parametrize(("inputs_imu", "key", "expected"), [
    ("mavlink", 0.0, 0.6),  # the autopilot preset
    ("mti:/dev/ttyUSB0", 0.0, 1.0),  # the MTi product default: unchanged
    ("mavlink", 0.8, 0.8),  # the key wins
])
def test_ukf_alpha_key_reaches_the_filter(inputs_imu: str, key: float, expected: float) -> None:
    cfg = build_config(overrides={"inputs.imu": inputs_imu, "filter.ukf_alpha": key})
    assert filter_config_from(cfg).ukf_alpha == pytest.approx(expected)


def test_ukf_alpha_key_refuses_out_of_range() -> None:
    with pytest.raises(Exception, match="ukf_alpha"):
        build_config(overrides={"filter.ukf_alpha": 1.5})


def _static_tilt_sigma_rad(cfg: FilterConfig, seconds: float = 20.0) -> float:
    """Roll sigma of a filter levelled at rest and fed exact GNSS at 5 Hz for ``seconds``: what remains is the
    unobservable tilt/bias direction, the start bias sigma over g."""
    f = NavFilter(cfg.replace(gravity_mps2=9.80665))
    f.initialize(0, np.zeros(3), np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]))
    acc = np.array([0.0, 0.0, -9.80665])
    for k in range(1, int(seconds * 100) + 1):
        f.predict(ImuSample(k * 10_000, acc, np.zeros(3)))
        if k % 20 == 0:
            f.update_gnss(GnssFix(k * 10_000, np.zeros(3), np.zeros(3), fix_type=FixType.FIX_3D))
    return math.sqrt(float(f.state().att_cov_rad2[0, 0]))


def test_autopilot_preset_claims_what_ekf3_and_ekf2_claim_on_the_accelerometer_bias() -> None:
    """The sum a_b + a_w starts at 0.2 m/s^2 per axis (0.28 in FilterConfig()), and so, at rest with GNSS,
    the tilt the filter cannot tell from that bias keeps a sigma of 0.2 / g (1.17 deg), not 0.28 / g."""
    ap, mti = FilterConfig.autopilot_imu(), FilterConfig()
    assert math.hypot(ap.init_acc_bias_sigma_mps2, ap.init_awnb_sigma) == pytest.approx(0.2)
    assert math.hypot(mti.init_acc_bias_sigma_mps2, mti.init_awnb_sigma) == pytest.approx(0.2 * math.sqrt(2))
    s_ap, s_mti = _static_tilt_sigma_rad(ap), _static_tilt_sigma_rad(mti)
    assert s_ap == pytest.approx(0.2 / 9.80665, rel=0.1)
    assert s_mti == pytest.approx(0.2 * math.sqrt(2) / 9.80665, rel=0.1)


def test_the_bias_prior_key_still_overrides_the_preset() -> None:
    cfg = build_config(overrides={"inputs.imu": "mavlink", "filter.init_accel_bias_sigma_mps2": 0.05})
    fc = filter_config_from(cfg)
    assert math.hypot(fc.init_acc_bias_sigma_mps2, fc.init_awnb_sigma) == pytest.approx(0.05)
    fc0 = filter_config_from(build_config(overrides={"inputs.imu": "mavlink"}))
    assert math.hypot(fc0.init_acc_bias_sigma_mps2, fc0.init_awnb_sigma) == pytest.approx(0.2)
