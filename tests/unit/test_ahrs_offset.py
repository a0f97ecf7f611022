"""The AHRS-offset states (product improvement, not in the paper): model, filter life cycle, service keys.

The IMU's attitude output is modelled as ``q ⊗ exp(o)`` with ``o`` a slow first-order Gauss-Markov
offset (3 states, body frame; docs/estimator.md). These tests check the measurement and process
functions exactly, the 19 <-> 22 state switch, and that a constant offset of the attitude input is
learned in a manoeuvring flight with GNSS.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.config import ConfigError, build_config
from companion.service import filter_config_from
from estimator import model as M
from estimator.filter import FilterConfig, NavFilter
from estimator.quaternion import quat_exp, quat_multiply
from tests.consistency.simdata import fly, simulate

G_NED = np.array([0.0, 0.0, 9.80665])


def _random_states(rng: np.random.Generator, n: int) -> np.ndarray:
    X = np.zeros((n, M.N_STATE_AHRS_OFFSET))
    X[:, M.POS] = rng.normal(0.0, 10.0, (n, 3))
    X[:, M.VEL] = rng.normal(0.0, 3.0, (n, 3))
    q = rng.normal(size=(n, 4))
    X[:, M.QUAT] = q / np.linalg.norm(q, axis=1, keepdims=True)
    X[:, M.ACC_B] = rng.normal(0.0, 0.1, (n, 3))
    X[:, M.GYR_B] = rng.normal(0.0, 0.01, (n, 3))
    X[:, M.AHRS_O] = rng.normal(0.0, 0.01, (n, 3))
    return X


class TestModel:
    def test_attitude_residual_is_zero_when_the_unit_reports_q_times_exp_o(self) -> None:
        rng = np.random.default_rng(3)
        X = _random_states(rng, 20)
        for i in range(20):
            q_meas = quat_multiply(X[i, M.QUAT], quat_exp(X[i, M.AHRS_O]))
            r = M.h_attitude(X[i : i + 1], q_meas)
            np.testing.assert_allclose(r, 0.0, atol=1e-12)
            # the same measurement without the offset columns leaves -o (the offset is what it adds)
            np.testing.assert_allclose(M.h_attitude(X[i : i + 1, : M.N_STATE], q_meas)[0], -X[i, M.AHRS_O], atol=1e-6)

    def test_propagate_keeps_the_19_states_and_decays_the_offset(self) -> None:
        rng = np.random.default_rng(4)
        X = _random_states(rng, 9)
        acc, gyro = np.array([0.3, -0.2, -9.7]), np.array([0.05, -0.02, 0.1])
        phi = math.exp(-0.01 / 600.0)
        out22 = M.propagate(X, acc, gyro, 0.01, G_NED, offset_phi=phi)
        out19 = M.propagate(X[:, : M.N_STATE].copy(), acc, gyro, 0.01, G_NED)
        np.testing.assert_allclose(out22[:, : M.N_STATE], out19, rtol=0, atol=1e-15)
        np.testing.assert_allclose(out22[:, M.AHRS_O], phi * X[:, M.AHRS_O], rtol=1e-15)


class TestFilterLifeCycle:
    def test_default_has_the_offset_states_and_the_presets_do_not(self) -> None:
        assert NavFilter(FilterConfig()).x.shape == (M.N_STATE_AHRS_OFFSET,)
        assert NavFilter(FilterConfig.paper()).x.shape == (M.N_STATE,)
        assert NavFilter(FilterConfig.benchmark()).x.shape == (M.N_STATE,)

    def test_switching_the_states_off_and_on_keeps_the_rest(self) -> None:
        sim = simulate(5, 5.0)
        f = NavFilter(FilterConfig())
        f.initialize(0, sim.pos[0], sim.vel[0], sim.quat[0])
        fly(f, sim)
        x22, P22 = f.x, f.P
        f.config = FilterConfig().replace(ahrs_offset=False)
        assert f.x.shape == (19,) and f.P.shape == (19, 19)
        np.testing.assert_array_equal(f.x, x22[:19])
        np.testing.assert_array_equal(f.P, P22[:19, :19])
        f.config = FilterConfig()
        assert f.x.shape == (22,)
        np.testing.assert_array_equal(f.x[M.AHRS_O], 0.0)  # re-added at the stationary prior
        sig = np.sqrt(np.diag(f.P)[M.AHRS_O])
        c = FilterConfig()
        np.testing.assert_allclose(sig, [c.ahrs_offset_sigma_rp_rad] * 2 + [c.ahrs_offset_sigma_yaw_rad])
        with pytest.raises(ValueError, match=r"\(22, 22\)"):
            f.set_covariance(np.eye(19))
        f.predict(sim.imu[-1].__class__(int(sim.t_us[-1]) + 10_000, sim.imu[-1].acc_body_mps2,
                                        sim.imu[-1].gyro_body_radps))
        assert np.all(np.linalg.eigvalsh(f.P) > 0.0)

    @pytest.mark.parametrize("augmented", [False, True], ids=["additive", "augmented"])
    def test_constant_offset_of_the_attitude_input_is_learned_when_manoeuvring(self, augmented: bool) -> None:
        """A unit misaligned by (0.6, -0.5, 0.8) deg: after 120 s of manoeuvres with GNSS the offset
        states hold it within 0.25 deg (roll/pitch) and 0.4 deg (yaw), inside 3 sigma, and the
        filter's roll/pitch is closer to the truth than the unit's."""
        off = np.radians([0.6, -0.5, 0.8])
        sim = simulate(2, 120.0, moving=True, att_offset_rad=(float(off[0]), float(off[1]), float(off[2])))
        f = NavFilter(FilterConfig().replace(augmented=augmented))
        f.initialize(0, sim.pos[0], sim.vel[0], sim.quat[0])
        fly(f, sim)
        est = f.x[M.AHRS_O]
        sig = np.sqrt(np.diag(f.P)[M.AHRS_O])
        err = np.abs(est - off)
        assert np.all(err[:2] < math.radians(0.25)) and err[2] < math.radians(0.4), np.degrees(est)
        assert np.all(err < 3.0 * sig), (np.degrees(err), np.degrees(sig))
        # filter attitude error (small angle, body) vs the truth at the end
        q_t = sim.quat[-1]
        q_e = f.x[M.QUAT]
        dq = quat_multiply(np.array([q_t[0], -q_t[1], -q_t[2], -q_t[3]]), q_e)
        tilt_err = 2.0 * np.abs(dq[1:3]) * (1.0 if dq[0] >= 0 else -1.0)
        assert np.all(np.abs(tilt_err) < 0.5 * np.abs(off[:2])), np.degrees(tilt_err)


class TestServiceKeys:
    def test_preset_on_and_off(self) -> None:
        assert filter_config_from(build_config()).ahrs_offset is True
        assert filter_config_from(build_config(overrides={"filter.preset": "paper"})).ahrs_offset is False
        assert filter_config_from(build_config(overrides={"filter.attitude_offset": "off"})).ahrs_offset is False
        fc = filter_config_from(build_config(overrides={"filter.preset": "benchmark", "filter.attitude_offset": "on",
                                                        "filter.attitude_offset_tau_s": 120.0}))
        assert fc.ahrs_offset is True and fc.ahrs_offset_tau_s == 120.0

    def test_a_typo_in_the_choice_is_a_clear_error(self) -> None:
        with pytest.raises(ConfigError, match="attitude_offset"):
            build_config(sets=["filter.attitude_offset=yes"])
