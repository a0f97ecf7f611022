"""The sigma-point spread of the autopilot preset (``FilterConfig.autopilot_imu``, ``ukf_alpha`` 0.6) and the
``filter.ukf_alpha`` key (docs/estimator.md, "Sigma point spread")."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.config import build_config
from companion.service import filter_config_from
from estimator.filter import FilterConfig, NavFilter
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
