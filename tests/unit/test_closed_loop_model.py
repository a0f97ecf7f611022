"""The estimator changes the closed-loop ArduPilot flights called for (docs/estimator.md, "The closed loop"):
GNSS velocity latency, a vertical velocity the receiver does not give, the heading's own start sigma, and
the gyro bias drift states. Each test is a case where the old behaviour gives a measurably wrong answer."""

from __future__ import annotations

import math

import numpy as np
import pytest

from estimator.filter import FilterConfig, NavFilter
from estimator.types import FixType, GnssFix, ImuSample

G = 9.80665
DT_US = 10_000  # 100 Hz


def _cfg(**kw: object) -> FilterConfig:
    return FilterConfig().replace(gravity_mps2=G, ahrs_offset=False, **kw)


def _fix(t_us: int, pos: np.ndarray | None, vel: np.ndarray | None, age_s: float = 0.0) -> GnssFix:
    return GnssFix(t_us, pos, vel, FixType.FIX_3D, 0.8, 1.2, 0.3, 0.5, 0.1, 12, age_s=age_s)


def _level() -> np.ndarray:
    return np.array([1.0, 0.0, 0.0, 0.0])


class TestVelocityLatency:
    """A GNSS velocity that is 0.12 s old during a 2 m/s^2 acceleration is 0.24 m/s behind the vehicle."""

    @staticmethod
    def _innovation(latency_compensation: bool) -> float:
        f = NavFilter(_cfg(latency_compensation=latency_compensation))
        a = 2.0  # m/s^2 north, level: the accelerometer reads [a, 0, -g]
        f.initialize(0, np.zeros(3), np.zeros(3), _level())
        nus = []
        for k in range(1, 301):
            t = k * DT_US
            f.predict(ImuSample(t, np.array([a, 0.0, -G]), np.zeros(3)))
            if k % 20 == 0 and k >= 40:
                t_fix = t - 120_000  # the fix describes the vehicle 0.12 s ago, stamped with its own time
                tf = t_fix * 1e-6
                reps = f.update_gnss(_fix(t_fix, np.array([0.5 * a * tf * tf, 0, 0]), np.array([a * tf, 0, 0])),
                                     dry_run=True)
                nus.append(float(reps[0].innovation[0]))
        return float(np.mean(nus))

    def test_compensated_velocity_innovation_is_near_zero(self) -> None:
        """With the prediction's velocity change over the latency removed, the innovation is the noise only;
        without it, it is -a * latency = -0.24 m/s, which the update would read as tilt or accelerometer bias."""
        compensated, raw = self._innovation(True), self._innovation(False)
        assert abs(raw + 0.24) < 0.03
        assert abs(compensated) < 0.15 * abs(raw)


class TestUnknownVerticalVelocity:
    def test_nan_vertical_velocity_carries_no_information(self) -> None:
        """GPS_RAW_INT has no vertical velocity: a NaN vz must leave the vertical velocity variance as it was
        (it used to be filled with the filter's own prediction and fused with the horizontal noise)."""
        f = NavFilter(_cfg())
        f.initialize(0, np.zeros(3), np.zeros(3), _level())
        for k in range(1, 11):
            f.predict(ImuSample(k * DT_US, np.array([0.0, 0.0, -G]), np.zeros(3)))
        p_before = f.P.copy()
        reps = f.update_gnss(_fix(10 * DT_US, None, np.array([0.0, 0.0, math.nan])))
        assert reps[0].fused
        p_after = f.P
        assert p_after[5, 5] > 0.999 * p_before[5, 5]  # vertical velocity: no information
        assert p_after[3, 3] < 0.5 * p_before[3, 3]  # horizontal velocity: fused


class TestHeadingSigma:
    def test_start_heading_sigma_is_its_own(self) -> None:
        """init_yaw_sigma_rad sets the heading's start sigma (about NED down), the tilt keeps init_att_sigma."""
        q = np.array([math.cos(0.4), 0.0, 0.0, math.sin(0.4)])  # heading 46 deg
        for yaw_sigma in (math.nan, 0.35):
            f = NavFilter(_cfg(init_yaw_sigma_rad=yaw_sigma))
            f.initialize(0, np.zeros(3), np.zeros(3), q)
            att = f.state().att_cov_rad2
            tilt = f.config.init_att_sigma_rad
            want_yaw = tilt if math.isnan(yaw_sigma) else yaw_sigma
            np.testing.assert_allclose(np.sqrt(np.diag(att)), [tilt, tilt, want_yaw], rtol=1e-3)


class TestGyroDrift:
    """A gyro bias ramping at ArduPilot SITL's SIM_DRIFT_SPEED (0.05 deg/s per minute) on a level, static
    vehicle: 120 s with GNSS, then 30 s without. The drift states carry the ramp through the gap."""

    RAMP_RADPS2 = math.radians(0.05 / 60.0)

    def _tilt_error_after_gap_deg(self, drift: bool) -> float:
        f = NavFilter(_cfg(gyro_drift=drift))
        f.initialize(0, np.zeros(3), np.zeros(3), _level())
        rng = np.random.default_rng(3)
        for k in range(1, 15_001):
            t = k * DT_US
            b = self.RAMP_RADPS2 * t * 1e-6
            f.predict(ImuSample(t, np.array([0.0, 0.0, -G]) + rng.normal(0, 0.01, 3),
                                np.array([b, b, 0.0]) + rng.normal(0, 1e-4, 3)))
            if k % 10 == 0 and t <= 120_000_000:
                f.update_gnss(_fix(t, rng.normal(0, 0.3, 3), rng.normal(0, 0.05, 3)))
        q = f.state().q_ned_from_body_wxyz
        return math.degrees(2.0 * math.hypot(q[1], q[2]))

    def test_drift_states_hold_the_tilt_through_a_gap(self) -> None:
        with_drift = self._tilt_error_after_gap_deg(True)
        without = self._tilt_error_after_gap_deg(False)
        print(f"tilt error after the gap: {with_drift:.3f} deg with drift states, {without:.3f} deg without")
        assert with_drift < 0.2
        assert without > 2.0 * with_drift

    def test_states_added_and_dropped_live(self) -> None:
        """Switching the drift states on and off keeps every other state and its covariance."""
        f = NavFilter(_cfg())
        f.initialize(0, np.array([1.0, 2.0, 3.0]), np.zeros(3), _level())
        x19, p19 = f.x.copy(), f.P.copy()
        f.config = f.config.replace(gyro_drift=True)
        assert f.x.shape == (22,)
        np.testing.assert_array_equal(f.x[:19], x19)
        np.testing.assert_array_equal(f.P[:19, :19], p19)
        assert f.P[20, 20] == f.config.init_gyro_drift_sigma_radps2**2
        f.config = f.config.replace(gyro_drift=False, ahrs_offset=True)
        assert f.x.shape == (22,)
        np.testing.assert_array_equal(f.x[:19], x19)


class TestAccelBiasPrior:
    """``filter.init_accel_bias_sigma_mps2``: the start sigma of a_b + a_w. Before the vehicle turns with GNSS
    the tilt / accelerometer-bias split is unobservable and this prior decides it (docs/estimator.md)."""

    @staticmethod
    def _combined_sigma(f: NavFilter) -> np.ndarray:
        P = f.P
        from estimator import model as M

        Pb = P[M.ACC_B, M.ACC_B] + P[M.ACC_W, M.ACC_W] + P[M.ACC_B, M.ACC_W] + P[M.ACC_W, M.ACC_B]
        return np.sqrt(np.diag(Pb))

    def test_key_sets_the_combined_start_sigma(self) -> None:
        from companion.config import build_config
        from companion.service import filter_config_from

        preset = filter_config_from(build_config())
        fc = filter_config_from(build_config(overrides={"filter.init_accel_bias_sigma_mps2": 0.05}))
        assert fc.init_acc_bias_sigma_mps2 == fc.init_awnb_sigma < preset.init_acc_bias_sigma_mps2
        f = NavFilter(fc)
        f.initialize(0, np.zeros(3), np.zeros(3), _level())
        np.testing.assert_allclose(self._combined_sigma(f), 0.05, rtol=1e-6)
        # the AS variant's a_w is a dimensionless scale: only a_b takes the key
        as_base = FilterConfig().replace(accel_scale=True)
        fa = filter_config_from(build_config(overrides={"filter.init_accel_bias_sigma_mps2": 0.05}), base=as_base)
        assert fa.init_acc_bias_sigma_mps2 == 0.05 and fa.init_awnb_sigma == as_base.init_awnb_sigma

    @staticmethod
    def _tilt_error_after_levelling_deg(acc_sigma: float) -> float:
        """A static vehicle whose filter starts 0.5 deg off in roll, with a true bias of zero: GNSS says the
        velocity is zero, so the filter sees g * 0.5 deg of horizontal specific force it must explain, by
        tilt or by an accelerometer bias, in the ratio of their start variances."""
        each = acc_sigma / math.sqrt(2.0)
        f = NavFilter(_cfg(init_acc_bias_sigma_mps2=each, init_awnb_sigma=each, init_att_sigma_rad=math.radians(2)))
        r = math.radians(0.5)
        f.initialize(0, np.zeros(3), np.zeros(3), np.array([math.cos(r / 2), math.sin(r / 2), 0.0, 0.0]))
        for k in range(1, 3001):
            t = k * DT_US
            f.predict(ImuSample(t, np.array([0.0, 0.0, -G]), np.zeros(3)))
            if k % 10 == 0:
                f.update_gnss(_fix(t, np.zeros(3), np.zeros(3)))
        q = f.state().q_ned_from_body_wxyz
        return math.degrees(2.0 * math.hypot(q[1], q[2]))

    def test_a_tight_prior_puts_the_unobservable_split_in_the_tilt(self) -> None:
        loose = self._tilt_error_after_levelling_deg(0.28)
        tight = self._tilt_error_after_levelling_deg(0.03)
        print(f"roll error after 30 s static: {loose:.3f} deg (prior 0.28 m/s^2), {tight:.3f} deg (0.03)")
        assert tight < 0.1 < loose < 0.5


class TestHeadingSpan:
    """companion.safety.HeadingSpan: has the vehicle turned with GNSS good (the split observable)?"""

    def test_span_unwraps_through_north_and_counts_the_range(self) -> None:
        from companion.safety import DR_TURN_DEG, HeadingSpan

        h = HeadingSpan()
        for deg in (350, 355, 0, 5, 10, 2, 358):  # through north: 20 deg of range, not 360
            h.update(math.radians(deg))
        assert h.span_deg == pytest.approx(20.0)
        assert not h.calibrated
        for deg in range(10, 91, 10):
            h.update(math.radians(deg))
        assert h.span_deg == pytest.approx(100.0) and h.span_deg >= DR_TURN_DEG and h.calibrated
        h.update(math.nan)  # ignored
        assert h.span_deg == pytest.approx(100.0)
        h.reset()
        h.update(1.0)
        assert h.span_deg == 0.0 and not h.calibrated


@pytest.mark.slow
@pytest.mark.parametrize("scenario, uncalibrated", [("hover-jam15", True), ("figure8-jam60", False)])
def test_outage_says_when_no_turn_was_flown(scenario: str, uncalibrated: bool) -> None:
    """The pilot is told at the outage onset that the dead reckoning has not seen a turn (hover: it has
    not; the figure-eight turns twice before its outage)."""
    from sitl.offline import run_offline
    from sitl.replay_source import from_scenario

    res = run_offline(from_scenario(scenario, seed=1))
    texts = [str(r.msg.text) for r in res.received if r.msg.get_type() == "STATUSTEXT"]
    assert any("GNSS outage" in t for t in texts), texts
    said = sum("DR uncalibrated" in t for t in texts)
    assert said == (1 if uncalibrated else 0), texts  # once per outage episode, not at every flip of a jam
