"""estimator.adaptive: the accelerometer noise scale from the GNSS velocity innovations (issue 14, point 1)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from estimator.adaptive import AccelNoiseAdapter, NoiseAdapterConfig
from estimator.filter import FilterConfig, NavFilter
from estimator.types import FixType, GnssFix, ImuSample

G = 9.80665


def _feed(adapter: AccelNoiseAdapter, var_ratio: float, n: int, seed: int = 0) -> float:
    """n innovations drawn with var_ratio times the covariance S the filter claims (S fixed: open loop)."""
    rng = np.random.default_rng(seed)
    S = np.array([[0.04, 0.01], [0.01, 0.09]])
    L = np.linalg.cholesky(S)
    for _ in range(n):
        adapter.observe(math.sqrt(var_ratio) * (L @ rng.normal(size=2)), S)
    return adapter.scale


class TestAdapter:
    def test_consistent_innovations_leave_the_floor(self) -> None:
        """NIS at its expectation, or below it (an over-estimated GNSS noise): the configured noise stays."""
        assert _feed(AccelNoiseAdapter(), 1.0, 400) < 1.3
        assert _feed(AccelNoiseAdapter(), 0.01, 400) == 1.0

    def test_too_large_innovations_raise_the_scale(self) -> None:
        """Open loop (S does not shrink as the scale grows), the scale keeps rising while NIS / dof is 9."""
        a = AccelNoiseAdapter()
        s50 = _feed(a, 9.0, 50, seed=1)
        s200 = _feed(a, 9.0, 150, seed=2)
        assert 1.5 < s50 < s200 <= a.config.scale_max

    def test_the_scale_is_bounded(self) -> None:
        a = AccelNoiseAdapter(NoiseAdapterConfig(scale_max=25.0))
        assert _feed(a, 1e4, 2000) == 25.0
        assert a.density_factor == pytest.approx(5.0)

    def test_one_outlier_moves_it_by_at_most_the_cap(self) -> None:
        """A 40 m glitch's innovation (NIS ~ 1e5) contributes ratio_cap, not 1e5."""
        a = AccelNoiseAdapter()
        _feed(a, 1.0, 100)
        before = a.scale
        a.observe(np.array([40.0, 0.0]), np.diag([0.04, 0.04]))
        c = a.config
        assert a.scale <= before * (c.forgetting * a.mean_ratio + (1 - c.forgetting) * c.ratio_cap) ** c.gain + 1e-12
        assert a.scale < 1.2 * before

    def test_bad_input_is_ignored(self) -> None:
        a = AccelNoiseAdapter()
        _feed(a, 9.0, 60)
        s, used = a.scale, a.used
        a.observe(np.array([math.nan, 0.0]), np.eye(2))
        a.observe(np.array([1.0, 0.0]), np.array([[1.0, 2.0], [2.0, 1.0]]))  # not positive definite
        a.observe(np.array([1.0, 0.0]), np.eye(3))  # shape mismatch
        assert (a.scale, a.used) == (s, used)

    def test_config_out_of_range_is_a_clear_error(self) -> None:
        with pytest.raises(ValueError, match="NoiseAdapterConfig"):
            AccelNoiseAdapter(NoiseAdapterConfig(forgetting=1.0))


class TestClosedLoop:
    """A hovering vehicle whose accelerometer is 10x noisier than configured (a vibrating airframe), GNSS
    velocity at 5 Hz: the filter with the adapter in the loop ends consistent."""

    TRUE_DENSITY = 0.2  # m/s^2/sqrt(Hz); the configuration says 0.02

    def _run(self, adapt: bool) -> tuple[float, float]:
        cfg = FilterConfig.autopilot_imu().replace(gravity_mps2=G, ahrs_offset=False, acc_noise_density=0.02)
        f = NavFilter(cfg)
        f.initialize(0, np.zeros(3), np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]))
        a = AccelNoiseAdapter()
        rng = np.random.default_rng(7)
        dt = 0.01
        sig_a = self.TRUE_DENSITY / math.sqrt(dt)  # per-sample white noise of that density
        v_true = np.zeros(3)  # hovering: what the accelerometer reads beyond -g is its noise
        nis: list[float] = []
        for k in range(1, 12001):  # 120 s at 100 Hz
            t = k * 10_000
            n = rng.normal(0.0, sig_a, 3)
            n[2] = 0.0
            f.predict(ImuSample(t, np.array([0.0, 0.0, -G]) + n, np.zeros(3)))
            if k % 20 == 0:
                fix = GnssFix(t, np.zeros(3) + rng.normal(0, 0.3, 3), v_true + rng.normal(0, 0.02, 3),
                              FixType.FIX_3D, 0.8, 1.2, 0.3, 0.5, 0.02, 12)
                rep = f.update_gnss(fix)[0]
                if k > 6000:  # the horizontal NIS (2 dof: median 1.39 when consistent)
                    nu, S = rep.innovation[:2], rep.innovation_cov[:2, :2]
                    nis.append(float(nu @ np.linalg.solve(S, nu)))
                if adapt:
                    f.set_acc_noise_scale(a.observe(rep.innovation[:2], rep.innovation_cov[:2, :2]))
        return float(np.median(nis)), a.density_factor

    def test_the_filter_ends_consistent(self) -> None:
        nis_fixed, _ = self._run(False)
        nis_adapt, factor = self._run(True)
        print(f"velocity NIS median: {nis_fixed:.2f} fixed, {nis_adapt:.2f} adapted (density x {factor:.1f})")
        assert nis_fixed > 6.0
        assert 0.7 < nis_adapt < 2.5
        assert 3.0 < factor < 30.0


class TestFilterScale:
    def test_scale_enters_the_velocity_process_noise_and_is_floored(self) -> None:
        # tilt and bias known, so that the velocity variance grows by the white specific-force noise alone
        cfg = FilterConfig().replace(gravity_mps2=G, ahrs_offset=False, init_att_sigma_rad=1e-5,
                                     init_acc_bias_sigma_mps2=1e-5, init_awnb_sigma=1e-5,
                                     init_gyro_bias_sigma_radps=1e-7, gyro_noise_density=1e-6)
        grow = []
        for scale in (1.0, 4.0):
            f = NavFilter(cfg)
            f.initialize(0, np.zeros(3), np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]))
            f.set_acc_noise_scale(scale)
            p0 = f.P[3, 3]
            for k in range(1, 101):
                f.predict(ImuSample(k * 10_000, np.array([0.0, 0.0, -G]), np.zeros(3)))
            grow.append(f.P[3, 3] - p0)
        assert grow[1] == pytest.approx(4.0 * grow[0], rel=0.05)
        with pytest.raises(ValueError):
            NavFilter(cfg).set_acc_noise_scale(0.5)
        with pytest.raises(ValueError):
            NavFilter(cfg).set_acc_noise_scale(math.nan)
