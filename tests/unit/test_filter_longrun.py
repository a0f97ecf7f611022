"""10^5-step runs: the covariance stays symmetric positive definite and the quaternion unit norm."""

from __future__ import annotations

import numpy as np
import pytest

from estimator import model as M
from estimator.filter import FilterConfig, NavFilter
from estimator.types import AttitudeSample, GnssFix, ImuSample

STEPS = 100_000  # 1000 s at 100 Hz


def _run(gnss: bool, seed: int) -> tuple[float, list[float], NavFilter]:
    rng = np.random.default_rng(seed)
    f = NavFilter(FilterConfig())
    f.initialize(0, np.zeros(3), np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]))
    acc = np.array([0.05, -0.03, -9.80665]) + 0.2 * rng.standard_normal((STEPS, 3))
    gyro = 0.02 * rng.standard_normal((STEPS, 3)) + np.array([0.0, 0.0, 0.01])
    imu = [ImuSample((k + 1) * 10_000, acc[k], gyro[k]) for k in range(STEPS)]
    level = np.array([1.0, 0.0, 0.0, 0.0])
    gnss_noise = rng.standard_normal((STEPS // 10 + 1, 6))
    worst_norm = 0.0
    min_eig: list[float] = []
    for k in range(STEPS):
        f.predict(imu[k])
        q = f.x[M.QUAT]
        worst_norm = max(worst_norm, abs(float(np.sqrt(q @ q)) - 1.0))
        t = imu[k].t_us
        if gnss and k % 10 == 9:
            e = gnss_noise[k // 10]
            f.update_gnss(GnssFix(t, e[:3], 0.2 * e[3:]))
        if k % 100 == 4:  # a 1 Hz AHRS keeps the attitude bounded (yaw follows the integrated rate)
            q_true = np.array([np.cos(0.005 * t * 1e-6), 0.0, 0.0, np.sin(0.005 * t * 1e-6)])
            f.update_attitude(AttitudeSample(t, q_true if gnss else level))
        if k % 5000 == 4999:
            P = f.P
            assert np.array_equal(P, P.T)
            min_eig.append(float(np.linalg.eigvalsh(P).min()))
    return worst_norm, min_eig, f


@pytest.mark.slow
class TestLongRun:
    """No FilterFault, exact symmetry, PD and unit quaternion over 10^5 IMU steps."""

    def test_with_gnss(self) -> None:
        """With 10 Hz GNSS and 1 Hz attitude: P symmetric PD at every checkpoint, |q| = 1 within 1e-9."""
        worst, eig, f = _run(True, seed=5)
        assert worst < 1e-9
        assert min(eig) > 0.0
        assert f.imu_steps == STEPS and f.faults == 0
        assert np.sqrt(np.diag(f.P)[:3]).max() < 2.0  # bounded by the GNSS

    def test_without_gnss(self) -> None:
        """Free inertial for 1000 s: P grows (position sigma > 1 km) but stays symmetric PD; |q| = 1."""
        worst, eig, f = _run(False, seed=6)
        assert worst < 1e-9
        assert min(eig) > 0.0
        assert f.imu_steps == STEPS and f.faults == 0
        assert np.sqrt(np.diag(f.P)[:3]).min() > 1000.0
