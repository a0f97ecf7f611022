"""sitl.trajectory / sitl.sim truth: a physically consistent rotorcraft whose perfect IMU integrates back to it."""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest

from sitl.scenario import load_scenario
from sitl.sim import SimFlight, simulate
from sitl.trajectory import integrate_strapdown, rot_from_quat

_flight = functools.lru_cache(maxsize=None)(lambda name: simulate(load_scenario(name), 1))


def _dead_reckon_truth(f: SimFlight, seconds: float) -> tuple[np.ndarray, np.ndarray]:
    tr = f.truth
    n = int(seconds * f.scenario.imu.rate_hz) + 1
    t = (tr.t_us[:n] - tr.t_us[0]) * 1e-6
    pos, vel, _ = integrate_strapdown(t, tr.acc_body_mps2[:n], tr.gyro_body_radps[:n], tr.pos_ned_m[0],
                                      tr.vel_ned_mps[0], tr.q_ned_from_body_wxyz[0],
                                      f.origin.lat_rad, float(f.trajectory.g_ned_mps2[2]))
    return pos - tr.pos_ned_m[:n], vel - tr.vel_ned_mps[:n]


class TestTruthConsistency:
    @pytest.mark.parametrize("name", ["cruise-jam15", "figure8-jam60", "ardupilot-cruise-jam30"])
    def test_noise_free_imu_integrates_to_truth_within_1cm_over_100s(self, name: str) -> None:
        """Strapdown integration of the truth's specific force and rate stays within 1 cm of the truth."""
        # GIVEN a manoeuvring flight (turns, climbs, accelerations; 100 Hz or 50 Hz samples)
        f = _flight(name)
        # WHEN the noise-free IMU is integrated from the true initial state for 100 s
        dp, dv = _dead_reckon_truth(f, 100.0)
        # THEN position and velocity follow the truth
        assert np.linalg.norm(dp, axis=1).max() < 0.01
        assert np.abs(dv).max() < 1e-3

    def test_thrust_is_along_body_minus_z(self) -> None:
        """A rotorcraft's specific force has no body x/y component (thrust along -z), about -g in hover."""
        f = _flight("cruise-jam15")
        acc = f.truth.acc_body_mps2
        assert np.abs(acc[:, :2]).max() < 1e-9
        assert np.all(acc[:, 2] < -7.0)
        hover = slice(0, 200)  # the first 2 s are a hover
        assert acc[hover, 2].mean() == pytest.approx(-float(f.trajectory.g_ned_mps2[2]), abs=0.05)

    def test_body_rates_are_the_attitude_derivative(self) -> None:
        """omega_nb^b from the analytic derivative matches the finite-difference rate of the quaternions."""
        f = _flight("figure8-jam60")
        q = f.truth.q_ned_from_body_wxyz
        dt = 1.0 / f.scenario.imu.rate_hz
        c = rot_from_quat(q)
        # C_k^T C_{k+1} = exp([w dt x]) -> rotation vector / dt is the mean rate over the interval
        dc = np.einsum("nji,njk->nik", c[:-1], c[1:])
        ang = np.arccos(np.clip((np.trace(dc, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0))
        axis = np.stack([dc[:, 2, 1] - dc[:, 1, 2], dc[:, 0, 2] - dc[:, 2, 0], dc[:, 1, 0] - dc[:, 0, 1]], 1)
        with np.errstate(invalid="ignore", divide="ignore"):
            rate_fd = np.where(ang[:, None] > 1e-12, axis * (ang / (2 * np.sin(ang)))[:, None], 0.5 * axis) / dt
        kin = f.kinematics(f.truth.t_us)
        mid = 0.5 * (kin.omega_nb_body_radps[:-1] + kin.omega_nb_body_radps[1:])
        assert np.abs(rate_fd - mid).max() < 2e-5
        assert np.abs(kin.omega_nb_body_radps[:, 2]).max() > 0.1  # it really turns

    def test_gyro_contains_the_earth_rate(self) -> None:
        """A perfect gyro reads the body rate plus the Earth rate (Lau et al. eq. (17)-(18))."""
        f = _flight("hover-jam15")
        kin = f.kinematics(f.truth.t_us[:10])
        earth_body = np.einsum("nji,j->ni", kin.rot_ned_from_body, f.trajectory.omega_ie_ned_radps)
        np.testing.assert_allclose(f.truth.gyro_body_radps[:10] - kin.omega_nb_body_radps, earth_body, atol=1e-15)
        assert np.linalg.norm(earth_body, axis=1) == pytest.approx(7.292e-5, rel=1e-3)

    def test_truth_at_matches_the_arrays_and_interpolates_smoothly(self) -> None:
        """truth_at returns the sample truth at sample times and consistent values between them."""
        f = _flight("cruise-jam15")
        k = 4321
        p, v, q = f.truth_at(int(f.truth.t_us[k]))
        np.testing.assert_allclose(p, f.truth.pos_ned_m[k], atol=1e-9)
        np.testing.assert_allclose(v, f.truth.vel_ned_mps[k], atol=1e-9)
        assert abs(float(np.dot(q, f.truth.q_ned_from_body_wxyz[k]))) == pytest.approx(1.0, abs=1e-12)
        t_mid = int(f.truth.t_us[k]) + 5000
        p_mid, _, _ = f.truth_at(t_mid)
        np.testing.assert_allclose(p_mid, 0.5 * (f.truth.pos_ned_m[k] + f.truth.pos_ned_m[k + 1]), atol=1e-4)
        pa, va, qa = f.truth_at(f.truth.t_us[:5])
        assert pa.shape == (5, 3) and va.shape == (5, 3) and qa.shape == (5, 4)

    def test_truth_is_the_same_for_every_seed(self) -> None:
        """The seed draws sensor errors only: the flight path is a property of the scenario."""
        sc = load_scenario("hover-jam15")
        a, b = simulate(sc, 1), simulate(sc, 2)
        np.testing.assert_array_equal(a.truth.pos_ned_m, b.truth.pos_ned_m)
        assert not np.array_equal(a.imu[100].acc_body_mps2, b.imu[100].acc_body_mps2)

    def test_quaternions_are_unit_and_sign_continuous(self) -> None:
        """Truth quaternions are unit norm and never flip sign between samples."""
        q = _flight("figure8-jam60").truth.q_ned_from_body_wxyz
        np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
        assert np.all(np.sum(q[1:] * q[:-1], axis=1) > 0.99)

    def test_segment_heading_changes_are_flown(self) -> None:
        """A 'turn' with heading_change_deg turns the course by that angle (cruise-jam15: +90 then -120)."""
        f = _flight("cruise-jam15")
        t = f.flight_s(f.truth.t_us)
        assert f.trajectory.wander is not None
        vel = f.truth.vel_ned_mps - f.trajectory.wander.pos(t)[1]  # the commanded part of the motion
        course = np.degrees(np.unwrap(np.arctan2(vel[:, 1], vel[:, 0])))
        at = {s: course[np.searchsorted(t, s)] for s in (28.0, 56.0, 78.0)}
        assert at[56.0] - at[28.0] == pytest.approx(90.0, abs=0.01)
        assert at[78.0] - at[56.0] == pytest.approx(-120.0, abs=0.01)
        assert math.isclose(float(np.linalg.norm(vel[np.searchsorted(t, 50.0), :2])), 8.0, abs_tol=0.3)
