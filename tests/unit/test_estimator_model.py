"""The batched navigation model (estimator.model) against closed-form motion."""

from __future__ import annotations

import math

import numpy as np
import pytest

from estimator import model as M
from estimator.filter import FilterConfig, NavFilter
from estimator.quaternion import quat_exp, quat_rotate
from estimator.types import ImuSample

G = np.array([0.0, 0.0, 9.80665])


def _row(q: np.ndarray | None = None, v: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> np.ndarray:
    x = np.zeros((1, M.N_STATE))
    x[0, M.QUAT] = [1.0, 0.0, 0.0, 0.0] if q is None else q
    x[0, M.VEL] = v
    return x


class TestProcessModel:
    """Eq. (13) discretised: exact for constant rate and constant specific force."""

    def test_level_at_rest_stays_at_rest(self) -> None:
        """Specific force -g on z, zero rate: position, velocity, attitude unchanged (exactly)."""
        x = _row()
        for _ in range(1000):
            x = M.propagate(x, -G, np.zeros(3), 0.01, G)
        np.testing.assert_allclose(x[0, :10], [0, 0, 0, 0, 0, 0, 1, 0, 0, 0], atol=1e-12)

    def test_constant_rate_is_exact_exponential(self) -> None:
        """1000 steps at a constant body rate give q0 ⊗ exp(ω T) (the exact map of eqs. (15)-(16))."""
        w = np.array([0.3, -0.2, 0.5])
        x = _row()
        for _ in range(1000):
            x = M.propagate(x, -G, w, 0.01, G)
        np.testing.assert_allclose(x[0, M.QUAT], quat_exp(w * 10.0), atol=1e-12)

    def test_constant_acceleration_is_exact(self) -> None:
        """A constant NED acceleration: v = a t, p = a t²/2 exactly with the trapezoid (yawed body)."""
        q = quat_exp(np.array([0.0, 0.0, 0.7]))
        a_ned = np.array([0.5, -0.2, 0.1])
        f_body = quat_rotate(np.array([q[0], -q[1], -q[2], -q[3]]), a_ned - G)
        x = _row(q)
        for _ in range(500):
            x = M.propagate(x, f_body, np.zeros(3), 0.01, G)
        np.testing.assert_allclose(x[0, M.VEL], a_ned * 5.0, atol=1e-10)
        np.testing.assert_allclose(x[0, M.POS], 0.5 * a_ned * 25.0, atol=1e-9)

    def test_coordinated_turn_midpoint(self) -> None:
        """Constant yaw rate with the body force pointing to the centre: the circle closes within 1 cm."""
        r, speed = 20.0, 5.0
        w = speed / r
        x = _row(v=(speed, 0.0, 0.0))
        f_body = np.array([0.0, speed * w, -9.80665])  # centripetal to the right (FRD), gravity
        steps = int(round(2 * math.pi / w / 0.01))
        for _ in range(steps):
            x = M.propagate(x, f_body, np.array([0.0, 0.0, w]), 0.01, G)
        t_total = steps * 0.01
        exact = np.array([r * math.sin(w * t_total), r * (1 - math.cos(w * t_total)), 0.0])
        np.testing.assert_allclose(x[0, M.POS], exact, atol=0.01)

    def test_biases_are_subtracted(self) -> None:
        """With a_b + a_w equal to the sensor error and ω_b the gyro error, the motion is the true one."""
        x = _row()
        x[0, M.ACC_B] = [0.1, 0.0, 0.05]
        x[0, M.ACC_W] = [0.02, -0.03, 0.0]
        x[0, M.GYR_B] = [0.01, 0.0, -0.02]
        acc = -G + x[0, M.ACC_B] + x[0, M.ACC_W]
        out = M.propagate(x, acc, x[0, M.GYR_B].copy(), 0.01, G)
        np.testing.assert_allclose(out[0, :10], [0, 0, 0, 0, 0, 0, 1, 0, 0, 0], atol=1e-15)
        # without AWNB in the model a_w is ignored: the 0.02/-0.03 error shows up in the velocity
        out = M.propagate(x, acc, x[0, M.GYR_B].copy(), 0.01, G, awnb=False)
        np.testing.assert_allclose(out[0, M.VEL][:2], [0.0002, -0.0003], atol=1e-12)

    def test_accel_scale_form(self) -> None:
        """AS: a~ (1 + a_w) - a_b; a scale of -0.01 on z cancels a 1% over-reading of gravity."""
        x = _row()
        x[0, M.ACC_W] = [0.0, 0.0, -1.0 / 101.0]
        out = M.propagate(x, -1.01 * G, np.zeros(3), 0.01, G, accel_scale=True)
        np.testing.assert_allclose(out[0, M.VEL], 0.0, atol=1e-12)

    def test_augmented_noise_columns(self) -> None:
        """Noise rows enter as n_b, n_ω and bias increments (signs of eqs. (10), (17))."""
        x = _row()
        W = np.zeros((1, M.N_NOISE))
        W[0, M.NOISE_ACC] = [0.1, 0.0, 0.0]
        W[0, M.NOISE_GYR_B] = [1e-4, 0.0, 0.0]
        out = M.propagate(x, -G, np.zeros(3), 0.01, G, W=W)
        assert out[0, M.VEL][0] == pytest.approx(-0.001)
        assert out[0, M.GYR_B][0] == pytest.approx(1e-4)

    def test_sigma_point_norm_preserved(self) -> None:
        """Non-unit sigma-point quaternions keep their norm; the rotation uses q/|q|."""
        q = 1.001 * quat_exp(np.array([0.1, 0.2, 0.3]))
        x = _row(q)
        out = M.propagate(x, -G, np.array([0.5, 0.0, 0.0]), 0.01, G)
        assert np.linalg.norm(out[0, M.QUAT]) == pytest.approx(1.001, abs=1e-12)
        unit = _row(q / 1.001)
        ref = M.propagate(unit, -G, np.array([0.5, 0.0, 0.0]), 0.01, G)
        np.testing.assert_allclose(out[0, M.VEL], ref[0, M.VEL], atol=1e-12)


class TestMeasurementModels:
    """Eqs. (21)-(22) with a lever arm."""

    def test_lever_arm_position_and_velocity(self) -> None:
        """Yawed 90° and turning at 0.5 rad/s: antenna 1 m forward is 1 m east and moves north at 0.5 m/s."""
        q = quat_exp(np.array([0.0, 0.0, math.pi / 2]))
        x = _row(q)
        r = np.array([1.0, 0.0, 0.0])
        np.testing.assert_allclose(M.h_gnss_pos(x, r, 0.0)[0], [0.0, 1.0, 0.0], atol=1e-12)
        np.testing.assert_allclose(M.h_gnss_vel(x, r, np.array([0.0, 0.0, 0.5]))[0], [-0.5, 0.0, 0.0], atol=1e-12)

    def test_latency_term(self) -> None:
        """h_pos subtracts v * latency (a late fix saw the vehicle earlier on its path)."""
        x = _row(v=(2.0, 0.0, 0.0))
        np.testing.assert_allclose(M.h_gnss_pos(x, np.zeros(3), 0.25)[0], [-0.5, 0.0, 0.0], atol=1e-15)


class TestEarthRate:
    """Eqs. (17)-(18) and the Coriolis term of eq. (1), when enabled."""

    def test_stationary_earth_fixed_imu_stays_put(self) -> None:
        """A gyro reading the earth rate (body = NED, level) is compensated: attitude does not drift."""
        lat = math.radians(45.0)
        cfg = FilterConfig().replace(origin_lat_rad=lat, earth_rate=True)
        f = NavFilter(cfg)
        f.initialize(0, np.zeros(3), np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]))
        w_ie = np.array([7.2921151467e-5 * math.cos(lat), 0.0, -7.2921151467e-5 * math.sin(lat)])
        g = f._grav
        for k in range(1, 6001):
            f.predict(ImuSample(k * 10_000, -g, w_ie))
        q = f.state().q_ned_from_body_wxyz
        assert 2 * np.linalg.norm(q[1:]) < 1e-9
        # without compensation the same rates turn the attitude by about |w_ie| * 60 s = 4.4e-3 rad
        # (the UKF mean differs a little from it: the gyro-bias prior spreads the points by ~30 deg)
        f2 = NavFilter(FilterConfig())
        f2.initialize(0, np.zeros(3), np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]))
        for k in range(1, 6001):
            f2.predict(ImuSample(k * 10_000, -f2._grav, w_ie))
        q2 = f2.state().q_ned_from_body_wxyz
        assert 2 * np.linalg.norm(q2[1:]) == pytest.approx(7.2921151467e-5 * 60.0, rel=0.1)
