"""The safety net's decisions (companion/safety.py): episodes, limits, vouching, the GNSS return test."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from companion.config import SCHEMA, build_config
from companion.params import ParamServer
from companion.safety import AUTOPILOT_MAX_POS_SIGMA_M, SafetyConfig, SafetyNet
from estimator.filter import FilterConfig
from estimator.integrity import horizontal_sigma
from estimator.types import ImuSample, NavState

G = 9.80665
S = 1_000_000
FCFG = FilterConfig(gravity_mps2=G)


def nav(t_us: int, pos: tuple[float, float, float] = (0.0, 0.0, -15.0), vel: tuple[float, float, float] = (0.0,) * 3,
        pos_var_m2: float = 0.01, vel_var: float = 0.0025) -> NavState:
    return NavState(t_us=t_us, pos_ned_m=np.array(pos, dtype=float), vel_ned_mps=np.array(vel, dtype=float),
                    q_ned_from_body_wxyz=np.array([1.0, 0.0, 0.0, 0.0]), acc_bias_body_mps2=np.zeros(3),
                    acc_awnb_body_mps2=np.zeros(3), gyro_bias_body_radps=np.zeros(3), gyro_body_radps=np.zeros(3),
                    pos_cov_ned_m2=np.diag([pos_var_m2, pos_var_m2, 0.04]),
                    vel_cov_ned_m2ps2=np.diag([vel_var, vel_var, 0.01]), att_cov_rad2=np.eye(3) * 1e-4)


def at_rest(net: SafetyNet, t0_us: int, t1_us: int) -> None:
    for t in range(t0_us + 10_000, t1_us + 1, 10_000):
        net.on_imu(ImuSample(t, np.array([0.0, 0.0, -G]), np.zeros(3)))


class TestEpisode:
    def test_no_episode_passes_the_filter_through(self) -> None:
        net = SafetyNet(SafetyConfig())
        a = net.assess(nav(S))
        assert a.vouch and not a.stopped_now
        assert a.pos_sigma_m == pytest.approx(horizontal_sigma(nav(S).pos_cov_ned_m2))

    def test_sent_sigma_follows_the_bound(self) -> None:
        """30 s into an outage the sent horizontal sigma is the bound, not the filter's small one."""
        net = SafetyNet(SafetyConfig(acc_residual_mps2=0.04))
        net.start(nav(0), FCFG)
        at_rest(net, 0, 30 * S)
        st = nav(30 * S, pos_var_m2=0.25)
        a = net.assess(st)
        want = math.sqrt(0.02) + math.sqrt(0.005) * 30 + 0.5 * 0.04 * 900
        assert a.vouch and a.pos_sigma_m == pytest.approx(want)
        sent = net.inflated(st, a)
        assert horizontal_sigma(sent.pos_cov_ned_m2) == pytest.approx(want)
        assert sent.pos_cov_ned_m2[0, 0] == pytest.approx(sent.pos_cov_ned_m2[1, 1])  # shape kept
        assert sent.pos_cov_ned_m2[2, 2] == pytest.approx(0.04)  # vertical untouched (baro is the autopilot's)

    def test_stops_past_the_outage_limit_and_stays_stopped(self) -> None:
        net = SafetyNet(SafetyConfig(max_outage_s=20.0, acc_residual_mps2=0.0))
        net.start(nav(0), FCFG)
        at_rest(net, 0, 19 * S)
        assert net.assess(nav(19 * S)).vouch
        at_rest(net, 19 * S, 21 * S)
        a = net.assess(nav(21 * S))
        assert not a.vouch and "outage 21 s longer than 20 s" in a.stopped_now
        b = net.assess(nav(22 * S))
        assert not b.vouch and b.stopped_now == ""  # said once
        assert net.end() is True  # anchored to GNSS again: resumes
        assert net.assess(nav(23 * S)).vouch

    def test_stops_past_the_sigma_limit(self) -> None:
        net = SafetyNet(SafetyConfig(max_sigma_m=10.0, acc_residual_mps2=0.1, monitor=False))
        net.start(nav(0), FCFG)
        assert net.assess(nav(10 * S)).vouch  # 0.1 + 0.05 * 10 + 5 m
        a = net.assess(nav(14 * S))
        assert not a.vouch and "error bound" in a.stopped_now

    @pytest.mark.parametrize("on_sent", [False, True])
    def test_for_px4_the_filters_own_sigma_stops_it_too(self, on_sent: bool) -> None:
        """The bound is small (10 s in, about 2.6 m) but the filter itself says 40 m: for an autopilot that acts on
        the covariance (ArduPilot) that is sent and vouched for; for PX4, whose EKF2 does not act on it, it is
        not sent at all (stop_on_sent_sigma, set by the service when the autopilot is PX4)."""
        net = SafetyNet(SafetyConfig(max_sigma_m=30.0, monitor=False, stop_on_sent_sigma=on_sent))
        net.start(nav(0), FCFG)
        a = net.assess(nav(10 * S, pos_var_m2=40.0**2))
        assert a.pos_sigma_m == pytest.approx(40.0 * math.sqrt(2.0), rel=0.05) or a.pos_sigma_m >= 40.0
        assert a.vouch is (not on_sent)
        if on_sent:
            assert "sigma" in a.stopped_now and "does not act" in a.stopped_now

    def test_stop_at_the_outage_start(self) -> None:
        """safety.px4_outage = "stop" on a PX4: not vouched from the first estimate of the episode on; before it
        (anchored to GNSS) the estimate passes."""
        net = SafetyNet(SafetyConfig(stop_at_outage_start=True))
        assert net.assess(nav(0)).vouch
        net.start(nav(0), FCFG)
        a = net.assess(nav(10_000))
        assert not a.vouch and "PX4" in a.stopped_now and not net.vouching

    def test_monitor_catches_a_corrupted_filter(self) -> None:
        """The filter says 'accelerating at 0.2 m/s^2' while the IMU says at rest: stopped within 4 s."""
        net = SafetyNet(SafetyConfig())
        net.start(nav(0), FCFG)
        stopped = None
        for k in range(1, 1001):
            t = k * 10_000
            net.on_imu(ImuSample(t, np.array([0.0, 0.0, -G]), np.zeros(3)))
            ts = t * 1e-6
            a = net.assess(nav(t, pos=(0.1 * ts * ts, 0.0, -15.0), vel=(0.2 * ts, 0.0, 0.0)))
            if not a.vouch:
                stopped = (ts, a.stopped_now)
                break
        assert stopped is not None and stopped[0] < 3.5
        assert "dead reckoning" in stopped[1]

    def test_disabled_does_nothing(self) -> None:
        net = SafetyNet(SafetyConfig(enabled=False, max_outage_s=1.0))
        net.start(nav(0), FCFG)
        assert not net.active and net.assess(nav(100 * S)).vouch

    def test_inflate_when_not_vouching_is_the_largest_the_autopilot_takes(self) -> None:
        net = SafetyNet(SafetyConfig(max_outage_s=1.0, stop_action="inflate"))
        net.start(nav(0), FCFG)
        a = net.assess(nav(2 * S))
        sent = net.inflated(nav(2 * S), a)
        assert sent.pos_cov_ned_m2[0, 0] == pytest.approx(AUTOPILOT_MAX_POS_SIGMA_M ** 2)
        assert sent.pos_cov_ned_m2[1, 1] == pytest.approx(AUTOPILOT_MAX_POS_SIGMA_M ** 2)


class TestGnssReturn:
    def test_returned_fix_within_the_bound_is_believable(self) -> None:
        """30 s of outage: a fix 30 m away is within 3 sigma of the bound (about 20 m) and is taken."""
        net = SafetyNet(SafetyConfig())
        net.start(nav(0), FCFG)
        ok, why = net.fix_believable(nav(30 * S), np.array([30.0, 0.0, -15.0]), 0.5)
        assert ok and "30.0 m off, within" in why

    def test_spoofing_jump_just_after_the_onset_is_refused(self) -> None:
        """1 s after an outage began (a gate-failure outage from a spoofed jump), 40 m is not believable;
        at 15 s it still is not."""
        net = SafetyNet(SafetyConfig())
        net.start(nav(0), FCFG)
        for t_s in (1, 5, 10, 15):
            ok, why = net.fix_believable(nav(t_s * S), np.array([40.0, 0.0, -15.0]), 0.3)
            assert not ok, t_s
        assert "beyond" in why

    def test_no_episode_nothing_is_believable(self) -> None:
        ok, _ = SafetyNet(SafetyConfig()).fix_believable(nav(S), np.array([1.0, 0.0, 0.0]), 0.3)
        assert not ok

    def test_anything_is_taken_once_not_vouching(self) -> None:
        net = SafetyNet(SafetyConfig(max_outage_s=1.0))
        net.start(nav(0), FCFG)
        assert not net.assess(nav(2 * S)).vouch
        ok, why = net.fix_believable(nav(3 * S), np.array([500.0, 0.0, 0.0]), 0.3)
        assert ok and "not vouched for" in why


class TestFaultHook:
    def test_fault_key_is_not_a_mavlink_parameter(self) -> None:
        """The test hook cannot be reached by PARAM_SET: it has no parameter id."""
        keys = [k for k in SCHEMA if k.section == "faults"]
        assert keys and all(k.param == "" for k in keys)
        server = ParamServer(build_config(None, {}, []))
        assert all(not pv.param_id.startswith("FAULT") for pv in server.all())

    def test_param_check_refuses_fault_keys(self) -> None:
        from companion.service import Core
        from tests.replay.test_service_peer import NullLog

        core = Core(build_config(None, {"recorder.enabled": False}, []), NullLog(), lambda d, m: None)
        assert "refused" in core._param_safe("faults.estimator_acc_bias_mps2", 0.2)

    def test_fault_moves_the_filter_bias(self) -> None:
        from estimator.filter import NavFilter

        f = NavFilter(FCFG)
        f.initialize(0, np.zeros(3), np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]))
        before = f.state().acc_bias_body_mps2.copy()
        f.inject_acc_bias_fault(np.array([0.2, 0.0, 0.0]))
        assert f.state().acc_bias_body_mps2 - before == pytest.approx([0.2, 0.0, 0.0])
        with pytest.raises(ValueError):
            NavFilter(FCFG).inject_acc_bias_fault(np.ones(3))

    def test_config_dataclass_is_frozen(self) -> None:
        with pytest.raises(dataclasses.FrozenInstanceError):
            SafetyConfig().enabled = False  # type: ignore[misc]
