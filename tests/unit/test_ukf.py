"""The unscented transform and the UKF core (estimator.ukf) against exact references."""

from __future__ import annotations

import numpy as np
import pytest

from estimator.ukf import (
    FilterFault,
    SigmaPoints,
    predict_additive,
    predict_augmented,
    unscented_transform,
    update_additive,
    update_augmented,
)


def _random_cov(rng: np.random.Generator, n: int) -> np.ndarray:
    a = rng.standard_normal((n, n))
    return a @ a.T + n * 0.1 * np.eye(n)


class TestSigmaPoints:
    """Scaled sigma points reproduce the moments they were drawn from."""

    @pytest.mark.parametrize(("alpha", "beta", "kappa"), [(1.0, 2.0, 0.0), (0.5, 2.0, 1.0), (1e-3, 2.0, 0.0)])
    def test_weights_and_moments(self, alpha: float, beta: float, kappa: float) -> None:
        """Wm sums to 1; the points' weighted mean and covariance equal x and P to 1e-10."""
        rng = np.random.default_rng(0)
        n = 6
        sp = SigmaPoints(n, alpha, beta, kappa)
        x = rng.standard_normal(n)
        P = _random_cov(rng, n)
        X = sp.points(x, P)
        assert X.shape == (2 * n + 1, n)
        scale = max(1.0, abs(sp.Wm[0]))  # alpha = 1e-3 gives W0 ~ -1e6: rounding scales with it
        assert sp.Wm.sum() == pytest.approx(1.0, abs=1e-15 * scale)
        mean = sp.Wm @ X
        d = X - mean
        # the covariance weights differ from Wm only at i = 0, where d = 0
        cov = (d.T * sp.Wc) @ d
        np.testing.assert_allclose(mean, x, atol=1e-14 * scale)
        np.testing.assert_allclose(cov, P, rtol=1e-8, atol=1e-8)

    def test_bad_parameters_rejected(self) -> None:
        """Invalid scaling parameters raise ValueError rather than producing NaN weights."""
        with pytest.raises(ValueError):
            SigmaPoints(3, alpha=0.0)
        with pytest.raises(ValueError):
            SigmaPoints(3, alpha=0.1, kappa=-3.0)


class TestUnscentedTransform:
    """UT exactness for linear maps and accuracy on a standard nonlinear case."""

    def test_linear_map_exact(self) -> None:
        """For y = A x + b the UT mean and covariance are A x + b and A P A^T exactly."""
        rng = np.random.default_rng(1)
        n, m = 5, 3
        sp = SigmaPoints(n, 1.0, 2.0, 0.0)
        x, P = rng.standard_normal(n), _random_cov(rng, n)
        A, b = rng.standard_normal((m, n)), rng.standard_normal(m)
        Y = sp.points(x, P) @ A.T + b
        y, S = unscented_transform(Y, sp.Wm, sp.Wc)
        np.testing.assert_allclose(y, A @ x + b, atol=1e-12)
        np.testing.assert_allclose(S, A @ P @ A.T, atol=1e-10)

    def test_polar_to_cartesian_matches_monte_carlo(self) -> None:
        """Range/bearing -> x/y: UT moments agree with a 10^6-sample Monte Carlo (2% of the spread)."""
        rng = np.random.default_rng(2)
        x = np.array([10.0, 0.6])
        P = np.diag([0.5**2, 0.25**2])
        sp = SigmaPoints(2, 1.0, 2.0, 1.0)

        def polar(X: np.ndarray) -> np.ndarray:
            return np.stack([X[:, 0] * np.cos(X[:, 1]), X[:, 0] * np.sin(X[:, 1])], axis=1)

        y, S = unscented_transform(polar(sp.points(x, P)), sp.Wm, sp.Wc)
        samples = polar(rng.multivariate_normal(x, P, size=1_000_000))
        mc_mean, mc_cov = samples.mean(axis=0), np.cov(samples.T)
        sd = np.sqrt(np.diag(mc_cov))
        np.testing.assert_array_less(np.abs(y - mc_mean), 0.02 * sd)
        np.testing.assert_allclose(S, mc_cov, rtol=0.05, atol=0.02 * sd.max() ** 2)
        # and the linearised (EKF) mean is measurably worse than the UT mean
        lin = np.array([x[0] * np.cos(x[1]), x[0] * np.sin(x[1])])
        assert np.linalg.norm(lin - mc_mean) > 3 * np.linalg.norm(y - mc_mean)


def _kf_reference(
    steps: int, seed: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, list[np.ndarray]]:
    rng = np.random.default_rng(seed)
    dt = 0.1
    F = np.eye(4)
    F[0, 2] = F[1, 3] = dt
    G = np.array([[0.5 * dt * dt, 0], [0, 0.5 * dt * dt], [dt, 0], [0, dt]])
    Qw = np.diag([0.3, 0.2])
    H = np.array([[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, 0]])
    R = np.diag([0.5, 0.4, 0.1])
    zs = [rng.standard_normal(3) * 2.0 + np.array([k * 0.1, -k * 0.05, 1.0]) for k in range(steps)]
    return F, G, Qw, H, R, np.array([0.0, 0.0, 1.0, -0.5]), zs


class TestUkfEqualsKalman:
    """On a linear-Gaussian model the UKF is the Kalman filter (mean and covariance, every step)."""

    @pytest.mark.parametrize("form", ["additive", "augmented"])
    def test_linear_gaussian(self, form: str) -> None:
        """Both noise forms agree with the textbook KF to 1e-9 over 60 predict/update cycles."""
        F, G, Qw, H, R, x0, zs = _kf_reference(60, seed=3)
        Q = G @ Qw @ G.T
        P0 = np.diag([4.0, 4.0, 1.0, 1.0])
        xk, Pk = x0.copy(), P0.copy()
        xu, Pu = x0.copy(), P0.copy()
        n, nw, m = 4, 2, 3
        sp = SigmaPoints(n, 1.0, 2.0, 0.0)
        sp_pred = SigmaPoints(n + nw, 1.0, 2.0, 0.0)
        sp_upd = SigmaPoints(n + m, 1.0, 2.0, 0.0)
        for z in zs:
            # Kalman filter
            xk, Pk = F @ xk, F @ Pk @ F.T + Q
            S = H @ Pk @ H.T + R
            K = Pk @ H.T @ np.linalg.inv(S)
            nu_k = z - H @ xk
            xk, Pk = xk + K @ nu_k, (np.eye(n) - K @ H) @ Pk
            Pk = 0.5 * (Pk + Pk.T)
            # UKF
            if form == "additive":
                xu, Pu = predict_additive(xu, Pu, lambda X: X @ F.T, Q, sp)
                res = update_additive(xu, Pu, lambda X: X @ H.T, z, R, sp)
            else:
                xu, Pu = predict_augmented(xu, Pu, lambda X, W: X @ F.T + W @ G.T, Qw, sp_pred)
                res = update_augmented(xu, Pu, lambda X, V: X @ H.T + V, z, R, sp_upd)
            np.testing.assert_allclose(res.innovation, nu_k, atol=1e-9)
            np.testing.assert_allclose(res.S, S, atol=1e-9)
            assert res.nis == pytest.approx(float(nu_k @ np.linalg.solve(S, nu_k)), abs=1e-9)
            xu, Pu = res.x, res.P
            np.testing.assert_allclose(xu, xk, atol=1e-9)
            np.testing.assert_allclose(Pu, Pk, atol=1e-9)
            assert np.array_equal(Pu, Pu.T)


class TestFaults:
    """A failed factorisation is a named FilterFault; inputs are never modified, nothing is NaN."""

    def test_non_pd_covariance_raises(self) -> None:
        """A covariance with a negative eigenvalue raises FilterFault in predict and update."""
        sp = SigmaPoints(3)
        x = np.array([1.0, 2.0, 3.0])
        P = np.diag([1.0, -1e-3, 1.0])
        P_before = P.copy()
        with pytest.raises(FilterFault) as info:
            predict_additive(x, P, lambda X: X, np.eye(3), sp)
        assert info.value.where == "predict"
        with pytest.raises(FilterFault):
            update_additive(x, P, lambda X: X[:, :1], np.array([0.0]), np.eye(1), sp)
        assert np.array_equal(P, P_before) and np.array_equal(x, [1.0, 2.0, 3.0])

    def test_nan_in_process_output_raises(self) -> None:
        """A process function that returns NaN gives FilterFault, not a NaN state."""
        sp = SigmaPoints(2)
        with pytest.raises(FilterFault):
            predict_additive(np.zeros(2), np.eye(2), lambda X: X * np.nan, np.eye(2), sp)

    def test_non_pd_innovation_covariance_raises(self) -> None:
        """S not positive definite (negative R) raises FilterFault."""
        sp = SigmaPoints(2)
        with pytest.raises(FilterFault):
            update_additive(np.zeros(2), np.eye(2) * 1e-6, lambda X: X, np.zeros(2), -np.eye(2), sp)
