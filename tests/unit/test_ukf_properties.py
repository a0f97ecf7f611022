"""Hypothesis properties of the UKF core and the filter: P stays symmetric PSD, nothing NaN escapes."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from estimator.filter import FilterConfig, NavFilter
from estimator.types import GnssFix, ImuSample
from estimator.ukf import SigmaPoints, update_additive

small = st.floats(-1.0, 1.0, allow_nan=False)


@settings(max_examples=300, deadline=None)
@given(arrays(np.float64, (4, 4), elements=small), arrays(np.float64, (2,), elements=st.floats(-50, 50)))
def test_update_keeps_covariance_psd(a: np.ndarray, z: np.ndarray) -> None:
    """For any PD prior and a nonlinear (range/bearing) measurement the posterior P is symmetric PSD."""
    P = a @ a.T + 0.05 * np.eye(4)
    x = np.array([10.0, 5.0, 1.0, -1.0])
    sp = SigmaPoints(4, 1.0, 2.0, 0.0)

    def hx(X: np.ndarray) -> np.ndarray:
        return np.stack([np.hypot(X[:, 0], X[:, 1]), np.arctan2(X[:, 1], X[:, 0])], axis=1)

    # no escape on FilterFault: a PD prior of this spread (sigma up to about 2 m at 11 m range) and a PD R give a
    # PD S, so a fault here would be a bug, and the test must see it
    res = update_additive(x, P, hx, z, np.diag([0.5, 0.01]), sp)
    assert np.array_equal(res.P, res.P.T)
    assert np.linalg.eigvalsh(res.P).min() > -1e-9
    assert np.isfinite(res.x).all() and res.nis >= 0.0


@settings(max_examples=25, deadline=None)
@given(
    arrays(np.float64, (40, 3), elements=st.floats(-30.0, 30.0, allow_nan=False)),
    arrays(np.float64, (40, 3), elements=st.floats(-5.0, 5.0, allow_nan=False)),
    st.booleans(),
)
def test_filter_survives_arbitrary_imu(acc: np.ndarray, gyro: np.ndarray, augmented: bool) -> None:
    """Arbitrary finite IMU samples and GNSS fixes: the state stays finite, P symmetric PD, |q| = 1."""
    f = NavFilter(FilterConfig().replace(augmented=augmented))
    f.initialize(0, np.zeros(3), np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]))
    for k in range(40):
        f.predict(ImuSample((k + 1) * 10_000, acc[k], gyro[k]))
        if k % 10 == 9:
            f.update_gnss(GnssFix((k + 1) * 10_000, np.zeros(3), np.zeros(3)))
    x, P = f.x, f.P
    assert np.isfinite(x).all() and np.isfinite(P).all()
    assert np.array_equal(P, P.T)
    assert np.linalg.eigvalsh(P).min() > 0.0
    assert abs(np.linalg.norm(x[6:10]) - 1.0) < 1e-12
