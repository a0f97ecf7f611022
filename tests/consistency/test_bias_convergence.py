"""Accelerometer/gyro bias estimation on a stationary IMU with GPS (random-walk bias and AWNB together)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from estimator.filter import FilterConfig, NavFilter
from tests.consistency.simdata import fly, simulate

BIAS = (0.12, -0.08, 0.15)


class TestBiasConvergence:
    """A known constant accelerometer bias is recovered as a_b + a_w when GPS is available.

    At rest a horizontal accelerometer bias and a tilt are one observable sum; the default filter's
    AHRS-offset states (tests/unit/test_ahrs_offset.py) then share it with the attitude input's
    offset, so the split into a_b is checked with those states off.
    """

    @pytest.mark.parametrize(
        "cfg",
        [FilterConfig().replace(ahrs_offset=False), FilterConfig.paper(), FilterConfig.benchmark()],
        ids=["default-no-offset", "paper", "benchmark"],
    )
    def test_stationary_constant_bias(self, cfg: FilterConfig) -> None:
        """After 60 s at rest the estimated total bias is within 0.015 m/s^2 of the truth per axis."""
        sim = simulate(11, 60.0, moving=False, acc_bias=BIAS, gyro_bias=(0.003, -0.002, 0.001))
        f = NavFilter(cfg)
        f.initialize(0, np.zeros(3), np.zeros(3), sim.quat[0])
        totals = []

        def sample(k: int) -> None:
            if k % 1000 == 0:  # every 10 s
                s = f.state()
                totals.append(s.acc_bias_body_mps2 + s.acc_awnb_body_mps2)

        fly(f, sim, sample)
        s = f.state()
        total = s.acc_bias_body_mps2 + s.acc_awnb_body_mps2
        np.testing.assert_allclose(total, BIAS, atol=0.015)
        np.testing.assert_allclose(s.gyro_bias_body_radps, [0.003, -0.002, 0.001], atol=5e-4)
        # it converged rather than passing through: the last 20 s stay within the bound
        np.testing.assert_allclose(np.array(totals[-3:]), np.tile(BIAS, (3, 1)), atol=0.02)
        if cfg.awnb:
            # both terms are used (the dual-gear of Fig. 7): a_w carries part of the vertical bias
            assert abs(s.acc_awnb_body_mps2[2]) > 0.01
        else:
            np.testing.assert_allclose(s.acc_awnb_body_mps2, 0.0, atol=1e-12)  # unused, never driven

    def test_accel_scale_variant_runs_and_converges(self) -> None:
        """The AS variant (a_w as a scale on a~) also removes the vertical bias (scale * -g)."""
        sim = simulate(12, 60.0, moving=False, acc_bias=BIAS)
        f = NavFilter(dataclasses.replace(FilterConfig(), accel_scale=True, init_awnb_sigma=0.02))
        f.initialize(0, np.zeros(3), np.zeros(3), sim.quat[0])
        fly(f, sim)
        s = f.state()
        # effective vertical correction: a~z * (1 + a_wz) - a_bz = a~z - (a_bz - a~z a_wz)
        acc_z = -9.80665 + BIAS[2]
        eff_z = s.acc_bias_body_mps2[2] - acc_z * s.acc_awnb_body_mps2[2]
        assert eff_z == pytest.approx(BIAS[2], abs=0.015)
        assert abs(s.pos_ned_m).max() < 1.5
