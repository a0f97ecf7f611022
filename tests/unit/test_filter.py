"""NavFilter behaviour: API contract, input rejection, PPS, DOP switching, outage, faults."""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys

import numpy as np
import pytest

from estimator import model as M
from estimator.filter import FilterConfig, FilterFault, NavFilter
from estimator.types import AttitudeSample, FixType, GnssFix, ImuSample, Mode

LEVEL = np.array([1.0, 0.0, 0.0, 0.0])
ACC_REST = np.array([0.0, 0.0, -9.80665])


def _filter(cfg: FilterConfig | None = None, steps: int = 50) -> NavFilter:
    """A filter initialised at rest and run for ``steps`` IMU samples (100 Hz, noise-free)."""
    f = NavFilter(cfg)
    f.initialize(0, np.zeros(3), np.zeros(3), LEVEL)
    for k in range(1, steps + 1):
        f.predict(ImuSample(k * 10_000, ACC_REST, np.zeros(3)))
    return f


def _fix(t_us: int, pos: object = (1.0, -0.5, 0.3), vel: object = (0.3, -0.2, 0.1), **kw: object) -> GnssFix:
    return GnssFix(
        t_us,
        None if pos is None else np.asarray(pos, dtype=float),
        None if vel is None else np.asarray(vel, dtype=float),
        **kw,  # type: ignore[arg-type]
    )


class TestImport:
    """The estimator package stays pure numerics."""

    def test_no_io_or_async_modules_loaded(self) -> None:
        """A fresh interpreter importing estimator loads no asyncio/serial/pymavlink/structlog/pynmea2."""
        code = (
            "import sys, estimator, estimator.filter, estimator.ukf, estimator.model, estimator.quaternion;"
            "bad=[m for m in ('asyncio','serial','pymavlink','structlog','pynmea2') if m in sys.modules];"
            "print(','.join(bad))"
        )
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60)
        assert out.stdout.strip() == ""


class TestLifecycle:
    """Initialisation, reset, state snapshot."""

    def test_uninitialised_inputs_are_counted_not_raised(self) -> None:
        """Before initialize, predict is a counted rejection and updates report 'not initialised'."""
        f = NavFilter()
        assert not f.initialized
        f.predict(ImuSample(10_000, ACC_REST, np.zeros(3)))
        assert f.rejected_imu == 1
        reports = f.update_gnss(_fix(10_000))
        assert [r.source for r in reports] == ["gnss_vel", "gnss_pos"]
        assert all(not r.fused and r.reason == "not initialised" for r in reports)
        assert f.update_attitude(AttitudeSample(10_000, LEVEL)).reason == "not initialised"

    def test_initialize_rejects_bad_input(self) -> None:
        """Non-finite initial values raise ValueError and leave the filter uninitialised."""
        f = NavFilter()
        with pytest.raises(ValueError):
            f.initialize(0, np.array([np.nan, 0, 0]), np.zeros(3), LEVEL)
        with pytest.raises(ValueError):
            f.initialize(0, np.zeros(3), np.zeros(3), np.zeros(4))
        assert not f.initialized

    def test_state_snapshot(self) -> None:
        """state() gives unit q, symmetric PD 3x3 covariances, bias-corrected rate and the time."""
        f = _filter(steps=10)
        s = f.state()
        assert s.t_us == 100_000 == f.t_us
        assert abs(np.linalg.norm(s.q_ned_from_body_wxyz) - 1.0) < 1e-12
        for c in (s.pos_cov_ned_m2, s.vel_cov_ned_m2ps2, s.att_cov_rad2):
            assert c.shape == (3, 3)
            np.testing.assert_allclose(c, c.T, atol=1e-15)
            assert np.linalg.eigvalsh(c).min() > 0
        # initial 5 deg attitude sigma appears as the roll/pitch/yaw variances
        np.testing.assert_allclose(np.sqrt(np.diag(s.att_cov_rad2)), math.radians(5.0), rtol=0.05)
        assert s.mode is Mode.NORMAL and s.reset_count == 0
        assert s.extra["imu_steps"] == 10.0

    def test_attitude_covariance_matches_reference_mapping(self) -> None:
        """state().att_cov_rad2 equals E (4 Ξ^T P_qq Ξ) E^T computed by the quaternion helpers."""
        from estimator.quaternion import euler_cov_from_rotvec_cov, quat_exp, rotvec_cov_from_quat_cov

        f = NavFilter()
        f.initialize(0, np.zeros(3), np.zeros(3), quat_exp(np.array([0.3, -0.4, 2.0])))
        for k in range(1, 30):
            f.predict(ImuSample(k * 10_000, np.array([0.5, 0.2, -9.7]), np.array([0.1, 0.2, -0.3])))
        q, P = f.x[M.QUAT], f.P
        ref = euler_cov_from_rotvec_cov(q, rotvec_cov_from_quat_cov(q, P[M.QUAT, M.QUAT]))
        np.testing.assert_allclose(f.state().att_cov_rad2, ref, rtol=1e-9, atol=1e-15)

    def test_reset_counts_and_restarts(self) -> None:
        """reset re-initialises at the given state and increments reset_count."""
        f = _filter(steps=10)
        f.reset(200_000, np.array([5.0, 6.0, 7.0]), np.zeros(3), LEVEL)
        assert f.reset_count == 1 and f.t_us == 200_000
        np.testing.assert_array_equal(f.state().pos_ned_m, [5.0, 6.0, 7.0])

    def test_presets(self) -> None:
        """The three presets carry the switches of Table I / ref. [12]."""
        d, p, b = FilterConfig(), FilterConfig.paper(), FilterConfig.benchmark()
        assert d.pps and d.awnb and d.dop_switching and not d.augmented
        assert p.pps and p.awnb and p.dop_switching and p.augmented and p.awnb_rw == 0.0 and p.outage_fuse
        assert not (b.pps or b.awnb or b.dop_switching) and b.augmented
        with pytest.raises(ValueError):
            NavFilter(dataclasses.replace(d, acc_noise_density=-1.0))


class TestImuRejection:
    """Bad IMU samples are counted and never touch the state."""

    def test_nan_and_backwards_time(self) -> None:
        """NaN values, repeated and backwards timestamps are rejected; x, P and time unchanged."""
        f = _filter(steps=5)
        x0, P0, t0 = f.x, f.P, f.t_us
        f.predict(ImuSample(t0 + 10_000, np.array([np.nan, 0, -9.8]), np.zeros(3)))
        f.predict(ImuSample(t0 + 10_000, ACC_REST, np.array([0.0, np.inf, 0.0])))
        f.predict(ImuSample(t0, ACC_REST, np.zeros(3)))
        f.predict(ImuSample(t0 - 5_000, ACC_REST, np.zeros(3)))
        f.predict(ImuSample(t0 + 10_000, [0.0, 0.0], np.zeros(3)))  # type: ignore[arg-type]
        assert f.rejected_imu == 5
        assert "time" in f.last_rejection or "malformed" in f.last_rejection
        np.testing.assert_array_equal(f.x, x0)
        np.testing.assert_array_equal(f.P, P0)
        assert f.t_us == t0
        f.predict(ImuSample(t0 + 10_000, ACC_REST.tolist(), [0.0, 0.0, 0.0]))  # type: ignore[arg-type]
        assert f.t_us == t0 + 10_000 and f.imu_steps == 6

    def test_gap_is_not_integrated(self) -> None:
        """A 2 s gap moves time but not the mean; the covariance grows; imu_gaps counts it."""
        f = _filter(steps=5)
        x0, P0, t0 = f.x, f.P, f.t_us
        f.predict(ImuSample(t0 + 2_000_000, np.array([5.0, 0.0, -9.8]), np.zeros(3)))
        assert f.imu_gaps == 1 and f.t_us == t0 + 2_000_000
        np.testing.assert_array_equal(f.x, x0)
        assert (np.diag(f.P) >= np.diag(P0)).all() and f.P[3, 3] > P0[3, 3]


class TestShortGap:
    """A gap below max_dt_s is integrated, with covariance for the motion nobody measured."""

    def test_short_gap_inflates_covariance(self) -> None:
        """0.3 s without IMU at 100 Hz: with gap_acc_sigma 2 the velocity variance grows by (2 * 0.29 s)^2."""
        grow = {}
        on = FilterConfig().replace(gap_acc_sigma_mps2=2.0, gap_rate_sigma_radps=0.3)
        for name, cfg in (("on", on), ("off", FilterConfig())):
            f = _filter(cfg, steps=100)
            p0 = f.P[3, 3]
            f.predict(ImuSample(f.t_us + 300_000, ACC_REST, np.zeros(3)))
            assert f.imu_short_gaps == 1 and f.imu_gaps == 0 and f.t_us == 1_300_000
            grow[name] = f.P[3, 3] - p0
            f.predict(ImuSample(f.t_us + 10_000, ACC_REST, np.zeros(3)))  # the nominal rate is kept
            assert f.imu_short_gaps == 1
        assert grow["on"] - grow["off"] == pytest.approx((2.0 * 0.29) ** 2, rel=0.02)


class TestGnss:
    """GNSS channels: reports, rejection reasons, gating, dry runs."""

    def test_reports_and_fusion(self) -> None:
        """A full fix gives one fused report per channel with innovation, S and NIS consistent."""
        f = _filter()
        reports = f.update_gnss(_fix(f.t_us))
        assert [r.source for r in reports] == ["gnss_vel", "gnss_pos"]
        for r in reports:
            assert r.fused and r.reason == "" and r.dim == 3 and r.mode is Mode.NORMAL
            assert r.nis == pytest.approx(float(r.innovation @ np.linalg.solve(r.innovation_cov, r.innovation)))
        # (the prior moved ~9 mm down: the expected specific force under a 5 deg tilt uncertainty,
        # g (1 - E[cos tilt]) for 0.5 s)
        np.testing.assert_allclose(reports[1].innovation, [1.0, -0.5, 0.3], atol=0.015)
        assert 0.0 < f.state().pos_ned_m[0] < 1.0

    def test_velocity_absent_and_no_fix(self) -> None:
        """vel None: velocity 'absent', position fused alone; NO_FIX: both 'no-fix', state unchanged."""
        f = _filter()
        r = f.update_gnss(_fix(f.t_us, vel=None))
        assert (r[0].fused, r[0].reason, r[0].dim) == (False, "absent", 0) and r[1].fused
        x = f.x
        r = f.update_gnss(_fix(f.t_us, fix_type=FixType.NO_FIX))
        assert [q.reason for q in r] == ["no-fix", "no-fix"]
        np.testing.assert_array_equal(f.x, x)

    def test_nan_fix_rejected(self) -> None:
        """A fix with NaN coordinates is rejected and counted; nothing fused."""
        f = _filter()
        x = f.x
        r = f.update_gnss(_fix(f.t_us, pos=(np.nan, 0.0, 0.0)))
        assert f.rejected_gnss == 1 and not any(q.fused for q in r)
        np.testing.assert_array_equal(f.x, x)

    def test_stale_fix(self) -> None:
        """A fix older than max_gnss_latency_s is not fused ('stale')."""
        f = _filter(steps=200)
        r = f.update_gnss(_fix(0))
        assert [q.reason for q in r] == ["stale", "stale"]

    def test_gate_and_dry_run(self) -> None:
        """An innovation beyond gate_nis is not fused; dry_run reports without changing anything."""
        f = _filter()
        x, P = f.x, f.P
        r = f.update_gnss(_fix(f.t_us, pos=(200.0, 0.0, 0.0), vel=(0.0, 0.0, 0.0)), gate_nis=16.0)
        assert (r[1].fused, r[1].reason) == (False, "gate") and r[1].nis > 16.0
        assert r[0].fused  # the velocity channel passed its own gate
        f2 = _filter()
        r = f2.update_gnss(_fix(f2.t_us), dry_run=True)
        assert all(q.reason == "dry-run" and not q.fused for q in r)
        np.testing.assert_array_equal(f2.x, x)
        np.testing.assert_array_equal(f2.P, P)

    def test_lever_arm_position(self) -> None:
        """With a lever arm and 90 deg yaw, the antenna fix implies the IMU position (eq. (21))."""
        q_yaw90 = np.array([math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)])
        cfg = dataclasses.replace(FilterConfig(), lever_arm_body_m=(1.0, 0.0, 0.0), init_att_sigma_rad=1e-3)
        f = NavFilter(cfg)
        f.initialize(0, np.zeros(3), np.zeros(3), q_yaw90)
        # antenna 1 m forward = 1 m east when facing east; a fix exactly there has ~zero innovation
        r = f.update_gnss(_fix(0, pos=(0.0, 1.0, 0.0), vel=(0.0, 0.0, 0.0)))
        np.testing.assert_allclose(r[1].innovation, 0.0, atol=1e-6)

    def test_latency_compensation(self) -> None:
        """A fix stamped 0.2 s ago is compared with p - v * 0.2 when latency compensation is on."""
        for comp, expect in ((True, 1.0), (False, 0.0)):
            f = NavFilter(dataclasses.replace(FilterConfig(), latency_compensation=comp))
            f.initialize(0, np.zeros(3), np.array([5.0, 0.0, 0.0]), LEVEL)
            f.predict(ImuSample(200_000, ACC_REST, np.zeros(3)))
            r = f.update_gnss(_fix(0, pos=(0.0, 0.0, 0.0), vel=None))
            # the mean moved 1 m north; compensated prediction is back at 0
            assert r[1].innovation[0] == pytest.approx(-1.0 + expect, abs=1e-6)


class TestPps:
    """Fig. 9's prioritised propagation of states changes the position update, not the others."""

    def test_pps_differs_from_plain(self) -> None:
        """Same state and fix: PPS and plain share velocity/bias updates but differ in position."""
        cfg = FilterConfig()
        fp = _filter(cfg, steps=100)
        fn = _filter(dataclasses.replace(cfg, pps=False), steps=100)
        fix = _fix(fp.t_us, pos=(2.0, -1.0, 0.5), vel=(0.8, 0.4, -0.2))
        rp, rn = fp.update_gnss(fix), fn.update_gnss(fix)
        for a, b in zip(rp, rn, strict=True):  # identical innovations and S (same prior)
            np.testing.assert_allclose(a.innovation, b.innovation, atol=1e-12)
        xp, xn = fp.x, fn.x
        np.testing.assert_allclose(xp[M.VEL], xn[M.VEL], atol=1e-12)  # step 4.6.1 == 4.6 for v
        np.testing.assert_allclose(xp[10:19], xn[10:19], atol=1e-12)  # step 4.6.4
        np.testing.assert_allclose(fp.P, fn.P, atol=1e-12)  # 4.7 unchanged
        assert np.abs(xp[M.POS] - xn[M.POS]).max() > 1e-4  # step 4.6.3 uses y*

    def test_pps_follows_fig9_exactly(self) -> None:
        """Fig. 9 to the last bit: with K the joint [vel, pos] gain and nu the innovation,
        4.6.1 v+ = v- + K_v nu; 4.6.2 y* = y with the velocity slot replaced by the updated velocity
        (nu*_v = v+ - v-); 4.6.3 p+ = p- + K_p nu*; 4.6.4 the other states with K nu.

        K is measured, not copied from the filter: in the UKF with additive noise K = P_xz S^-1 does not
        depend on the measured value, so the plain update (PPS off) is x- + K (y - y_hat) and K's columns are
        the differences of plain updates whose fixes differ by a unit in one component."""
        base_pos, base_vel = np.array([2.0, -1.0, 0.5]), np.array([0.8, 0.4, -0.2])

        def plain(dpos: np.ndarray, dvel: np.ndarray) -> np.ndarray:
            g = _filter(dataclasses.replace(FilterConfig(), pps=False), steps=100)
            g.update_gnss(_fix(g.t_us, pos=base_pos + dpos, vel=base_vel + dvel))
            return g.x

        prior = _filter(dataclasses.replace(FilterConfig(), pps=False), steps=100).x
        x0 = plain(np.zeros(3), np.zeros(3))
        e = np.eye(3)
        K = np.column_stack([plain(np.zeros(3), e[i]) - x0 for i in range(3)]
                            + [plain(e[i], np.zeros(3)) - x0 for i in range(3)])  # columns: [vel, pos]
        # the innovation y - y_hat (h is linear here: no lever arm, no latency), ordered [vel, pos]
        nu = np.concatenate([base_vel - prior[M.VEL], base_pos - prior[M.POS]])
        lin = np.r_[0:6, 10:len(x0)]  # the quaternion is renormalised after the update: not linear in y
        np.testing.assert_allclose((prior + K @ nu)[lin], x0[lin], atol=1e-9, rtol=0)  # K reproduces the update
        dv = K[M.VEL] @ nu  # 4.6.1
        nu_star = np.concatenate([dv, nu[3:]])  # 4.6.2
        want_pos = prior[M.POS] + K[M.POS] @ nu_star  # 4.6.3
        f = _filter(steps=100)
        f.update_gnss(_fix(f.t_us, pos=base_pos, vel=base_vel))
        np.testing.assert_allclose(f.x[M.VEL], prior[M.VEL] + dv, atol=1e-12)
        np.testing.assert_allclose(f.x[M.POS], want_pos, atol=1e-9)
        # and not the plain update, nor the variant with the raw velocity innovation in the slot
        assert np.abs(f.x[M.POS] - x0[M.POS]).max() > 1e-4
        np.testing.assert_allclose(f.x[10:19], x0[10:19], atol=1e-12)  # 4.6.4


class TestModes:
    """Eq. (25) DOP switching with hysteresis, and the forced outage."""

    def test_dop_switching_changes_R_with_hysteresis(self) -> None:
        """High DOP selects the outage set (larger S); it is kept until DOP < threshold - hysteresis."""
        f = _filter(FilterConfig.paper())
        r_normal = f.update_gnss(_fix(f.t_us, hdop=1.0, vdop=1.5))
        s_normal = r_normal[1].innovation_cov.copy()
        r_out = f.update_gnss(_fix(f.t_us, hdop=5.0, vdop=3.0))
        assert f.mode is Mode.OUTAGE and r_out[1].mode is Mode.OUTAGE
        sig = FilterConfig.paper().gnss_outage_pos_sigma_m
        assert r_out[1].innovation_cov[0, 0] > sig**2 > 100 * s_normal[0, 0]
        assert r_out[1].fused  # the paper fuses with the outage set
        f.update_gnss(_fix(f.t_us, hdop=4.0, vdop=2.0))  # 4.47: below 5 but above 5 - 1
        assert f.mode is Mode.OUTAGE
        r_back = f.update_gnss(_fix(f.t_us, hdop=3.0, vdop=2.0))  # 3.6 < 4
        assert f.state().mode is Mode.NORMAL and r_back[1].innovation_cov[0, 0] < 10.0

    def test_default_skips_gnss_in_outage(self) -> None:
        """Product default: in OUTAGE the GNSS is not fused (reason 'outage'), innovations still reported."""
        f = _filter()
        x = f.x
        r = f.update_gnss(_fix(f.t_us, hdop=9.0, vdop=9.0))
        assert all(q.reason == "outage" and not q.fused and q.dim == 3 for q in r)
        np.testing.assert_array_equal(f.x, x)

    def test_force_outage(self) -> None:
        """force_outage sets the mode; the benchmark [12] still fuses with its fixed covariance."""
        for cfg, fused in ((FilterConfig(), False), (FilterConfig.benchmark(), True)):
            f = _filter(cfg)
            f.force_outage(True)
            assert f.mode is Mode.OUTAGE
            r = f.update_gnss(_fix(f.t_us))
            assert r[1].fused is fused
            f.force_outage(False)
            assert f.state().mode is Mode.NORMAL

    def test_reported_accuracy_sets_R(self) -> None:
        """Default: h_acc/v_acc/vel_acc become R (floored); with use_reported_accuracy off they are ignored."""
        f = _filter()
        r = f.update_gnss(_fix(f.t_us, h_acc_m=0.05, v_acc_m=0.1, vel_acc_mps=0.05))
        fp = _filter(dataclasses.replace(FilterConfig(), use_reported_accuracy=False))
        rp = fp.update_gnss(_fix(fp.t_us, h_acc_m=0.05, v_acc_m=0.1, vel_acc_mps=0.05))
        # S = P_prior + R with the same prior: the difference is R (0.05^2 vs 1.0^2)
        assert rp[1].innovation_cov[0, 0] - r[1].innovation_cov[0, 0] == pytest.approx(1.0 - 0.05**2, abs=1e-6)


class TestFaults:
    """A non-PD covariance raises FilterFault; the state is kept and no NaN escapes."""

    def test_forced_non_pd_covariance(self) -> None:
        """predict/update_gnss/update_attitude raise FilterFault on a non-PD P, leaving x unchanged."""
        f = _filter()
        P = f.P
        P[3, 3] = -1.0
        f.set_covariance(P)
        x = f.x
        with pytest.raises(FilterFault):
            f.predict(ImuSample(f.t_us + 10_000, ACC_REST, np.zeros(3)))
        with pytest.raises(FilterFault):
            f.update_gnss(_fix(f.t_us))
        with pytest.raises(FilterFault):
            f.update_attitude(AttitudeSample(f.t_us, LEVEL))
        assert f.faults == 3
        np.testing.assert_array_equal(f.x, x)
        assert np.isfinite(f.x).all()
        s = f.state()
        assert np.isfinite(s.pos_ned_m).all()
        # the caller's recovery: reset from the latest good fix
        f.reset(f.t_us, np.zeros(3), np.zeros(3), LEVEL)
        f.predict(ImuSample(f.t_us + 10_000, ACC_REST, np.zeros(3)))
        assert f.reset_count == 1 and f.imu_steps == 51


class TestAttitude:
    """The y^q channel."""

    def test_attitude_update_pulls_toward_measurement(self) -> None:
        """A 3 deg yaw measurement moves the yaw estimate toward it; NIS matches its S; bad q rejected."""
        f = _filter()
        q_meas = np.array([math.cos(math.radians(1.5)), 0.0, 0.0, math.sin(math.radians(1.5))])
        r = f.update_attitude(AttitudeSample(f.t_us, q_meas))
        assert r.fused and r.dim == 3
        yaw = 2.0 * math.atan2(f.x[9], f.x[6])
        assert 0.0 < math.degrees(yaw) < 3.0
        assert abs(np.linalg.norm(f.x[M.QUAT]) - 1.0) < 1e-12
        bad = f.update_attitude(AttitudeSample(f.t_us, np.array([np.nan, 0, 0, 1.0])))
        assert not bad.fused and f.rejected_attitude == 1
        roll90 = np.array([math.cos(math.pi / 4), math.sin(math.pi / 4), 0.0, 0.0])
        gated = f.update_attitude(AttitudeSample(f.t_us, roll90), gate_nis=11.3)
        assert gated.reason == "gate"


class TestAugmentedEqualsAdditiveOnLinearParts:
    """The augmented and additive forms agree closely on a short noise-free run."""

    def test_forms_agree(self) -> None:
        """After 1 s and a GNSS update, both forms give position within 1 mm and similar covariance."""
        fa = _filter(dataclasses.replace(FilterConfig(), augmented=True), steps=100)
        fd = _filter(FilterConfig(), steps=100)
        for f in (fa, fd):
            f.update_gnss(_fix(f.t_us))
        np.testing.assert_allclose(fa.x[M.POS], fd.x[M.POS], atol=1e-3)
        np.testing.assert_allclose(np.diag(fa.P)[:6], np.diag(fd.P)[:6], rtol=0.05)


class TestConfigSwap:
    """Assigning a new config keeps the state and applies the new tables."""

    def test_swap_keeps_state_and_applies_lever_arm(self) -> None:
        """After f.config = new (lever arm 1 m forward) the predicted antenna position moves 1 m north."""
        f = _filter()
        x = f.x
        f.config = dataclasses.replace(f.config, lever_arm_body_m=(1.0, 0.0, 0.0))
        np.testing.assert_array_equal(f.x, x)
        r = f.update_gnss(_fix(f.t_us, pos=(0.0, 0.0, 0.0), vel=None), dry_run=True)
        assert r[1].innovation[0] == pytest.approx(-1.0, abs=0.05)
        with pytest.raises(ValueError):
            f.config = dataclasses.replace(f.config, max_dt_s=0.0)
        assert f.config.lever_arm_body_m == (1.0, 0.0, 0.0)
