"""The GNSS health state machine on sensor time: every way in, the hysteresis out, the accepted jump."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.outage import Health, OutageConfig, OutageDetector, is_zero_fix, quality_failures
from estimator.types import FixType, GnssFix

CFG = OutageConfig(dop_threshold=5.0, gps_timeout_s=1.0, gate_failures=3, recover_s=2.0, jump_after_s=4.0)
S = 1_000_000


def fix(t_us: int, **kw: object) -> GnssFix:
    base: dict[str, object] = dict(
        t_us=t_us, pos_ned_m=np.zeros(3), vel_ned_mps=np.zeros(3), fix_type=FixType.RTK_FIXED,
        hdop=1.2, vdop=2.0, h_acc_m=0.3, v_acc_m=0.3, vel_acc_mps=0.1, num_sats=10,
    )
    base.update(kw)
    return GnssFix(**base)  # type: ignore[arg-type]


def state(d: OutageDetector) -> Health:
    """The current state (read through a call so the type checker does not narrow it across calls)."""
    return d.state


def normal() -> OutageDetector:
    d = OutageDetector(CFG)
    d.on_fix(fix(0))
    assert state(d) is Health.NORMAL
    return d


class TestStart:
    """Outage logic starts only after the first good fix."""

    def test_boot_without_fix_is_not_an_outage(self) -> None:
        """fix_type 0 for 10 s at boot, and no fix at all: still WAITING, no transition."""
        d = OutageDetector(CFG)
        for k in range(50):
            d.on_fix(fix(k * 200_000, fix_type=FixType.NO_GPS))
            assert not d.on_time(k * 200_000 + 100_000)
        assert state(d) is Health.WAITING and d.history == []

    def test_first_good_fix(self) -> None:
        """The first good fix moves to NORMAL and is fused."""
        d = OutageDetector(CFG)
        dec = d.on_fix(fix(5 * S))
        assert state(d) is Health.NORMAL and dec.fuse
        assert dec.transitions[0].reason == "first good fix"


class TestEntry:
    """Every cause declares an outage, with its reason."""

    @pytest.mark.parametrize(
        ("kw", "needle"),
        [
            ({"hdop": 4.0, "vdop": 4.0}, "DOP norm 5.66"),
            ({"fix_type": FixType.FIX_2D}, "FIX_2D below FIX_3D"),
            ({"fix_type": FixType.NO_FIX}, "NO_FIX"),
            ({"h_acc_m": 25.0}, "h_acc 25.0"),
            ({"v_acc_m": 40.0}, "v_acc 40.0"),
            ({"vel_acc_mps": 9.0}, "vel_acc 9.00"),
            ({"num_sats": 2}, "2 satellites"),
            ({"pos_ned_m": None}, "no position"),
        ],
    )
    def test_quality(self, kw: dict[str, object], needle: str) -> None:
        """A fix failing one quality check puts a NORMAL detector in OUTAGE and is not fused."""
        d = normal()
        dec = d.on_fix(fix(S, **kw))
        assert state(d) is Health.OUTAGE and not dec.fuse
        assert needle in dec.transitions[0].reason

    def test_unknown_figures_are_not_failures(self) -> None:
        """NaN DOP/accuracies and an unknown satellite count do not fail a 3D fix."""
        f = fix(0, hdop=math.nan, vdop=math.nan, h_acc_m=math.nan, v_acc_m=math.nan, vel_acc_mps=math.nan,
                num_sats=-1)
        assert quality_failures(f, CFG) == []

    def test_zero_fix(self) -> None:
        """A fix of zeros (lat = lon = 0), passed in as an extra failure, is an outage."""
        assert is_zero_fix(0.0, 0.0, 0.0) and not is_zero_fix(47.0, 8.0, 400.0)
        d = normal()
        d.on_fix(fix(S), failures=["fix of zeros"])
        assert state(d) is Health.OUTAGE and d.history[-1].reason == "fix of zeros"

    def test_timeout_on_sensor_time(self) -> None:
        """No new fix for longer than gps_timeout_s of sensor time (IMU clock) is an outage."""
        d = normal()
        assert d.on_time(900_000) == []
        tr = d.on_time(1_100_000)
        assert state(d) is Health.OUTAGE and "no GPS fix for 1.1 s" in tr[0].reason

    def test_repeated_gate_failures(self) -> None:
        """gate_failures consecutive gate failures are an outage; fewer, or interrupted, are not."""
        d = normal()
        for k in (1, 2):
            d.on_fix(fix(k * 200_000))
            d.gate_result(k * 200_000, False)
        d.on_fix(fix(600_000))
        d.gate_result(600_000, True)  # streak broken
        for k in (4, 5):
            d.on_fix(fix(k * 200_000))
            d.gate_result(k * 200_000, False)
        assert state(d) is Health.NORMAL
        d.on_fix(fix(1_200_000))
        dec = d.gate_result(1_200_000, False, "gnss_pos NIS 99.0 > 16.3")
        assert state(d) is Health.OUTAGE
        assert "3 consecutive" in dec.transitions[0].reason and "NIS 99.0" in dec.transitions[0].reason


class TestRecovery:
    """Return to NORMAL only after recover_s of consistent gated fixes; an unproven jump is not taken."""

    def _outage(self) -> OutageDetector:
        d = normal()
        d.on_fix(fix(S, fix_type=FixType.NO_FIX))
        assert state(d) is Health.OUTAGE
        return d

    def test_hysteresis(self) -> None:
        """Good fixes: RECOVERING; a gate failure restarts the clock; NORMAL recover_s after the last failure."""
        d = self._outage()
        t = 2 * S
        dec = d.on_fix(fix(t))
        assert state(d) is Health.RECOVERING and dec.fuse
        states = []
        for k in range(1, 40):
            tk = t + k * 200_000
            d.on_fix(fix(tk))
            d.gate_result(tk, passed=(k != 5))
            states.append((tk, d.state))
        became_normal = next(tk for tk, s in states if s is Health.NORMAL)
        assert became_normal == t + 6 * 200_000 + 2 * S  # first pass after the failure + recover_s

    def test_bad_fix_while_recovering(self) -> None:
        """A bad fix during recovery goes straight back to OUTAGE."""
        d = self._outage()
        d.on_fix(fix(2 * S))
        d.on_fix(fix(2 * S + 200_000, hdop=9.0))
        assert state(d) is Health.OUTAGE

    def test_jump_after_persistent_disagreement(self) -> None:
        """Good fixes failing the gate for jump_after_s ask once for a jump, then must still prove themselves."""
        d = self._outage()
        t = 2 * S
        d.on_fix(fix(t))
        jumps = []
        for k in range(0, 21):
            tk = t + k * 200_000
            d.on_fix(fix(tk))
            if d.gate_result(tk, False).jump:
                jumps.append(tk)
        assert jumps == [t + 4 * S]
        assert state(d) is Health.RECOVERING
        for k in range(21, 40):
            tk = t + k * 200_000
            d.on_fix(fix(tk))
            d.gate_result(tk, True)
        assert state(d) is Health.NORMAL

    def test_believable_fix_is_taken_at_once(self) -> None:
        """A refused fix the caller's statistics find believable asks for a jump on that very fix, once;
        the fixes after it must still prove themselves for recover_s."""
        d = self._outage()
        t = 2 * S
        d.on_fix(fix(t))
        res = d.gate_result(t, False, "NIS 900", believable=True, believable_why="30.0 m off, within 60 m")
        assert res.jump
        assert "30.0 m off, within 60 m: position reset to it" in d.history[-1].reason
        assert state(d) is Health.RECOVERING
        for k in range(1, 12):  # gated fixes after the reset: NORMAL only after recover_s (2 s)
            d.on_fix(fix(t + k * 200_000))
            assert not d.gate_result(t + k * 200_000, True).jump
        assert state(d) is Health.NORMAL
        assert d.history[-1].t_us == t + 2 * S  # recover_s counted from the reset fix

    def test_unbelievable_fix_waits_for_the_fallback(self) -> None:
        """Not believable (a spoofed jump): refused until jump_after_s (4 s here), not taken at once."""
        d = self._outage()
        t = 2 * S
        d.on_fix(fix(t))
        jumps = [k for k in range(0, 21) if (d.on_fix(fix(t + k * 200_000)) and
                                             d.gate_result(t + k * 200_000, False, believable=False).jump)]
        assert jumps == [20]

    def test_every_transition_has_a_reason(self) -> None:
        """The history records old, new and a non-empty reason for every transition."""
        d = self._outage()
        d.on_fix(fix(2 * S))
        assert [(h.old, h.new) for h in d.history] == [
            (Health.WAITING, Health.NORMAL), (Health.NORMAL, Health.OUTAGE), (Health.OUTAGE, Health.RECOVERING)]
        assert all(h.reason for h in d.history)

    def test_restart(self) -> None:
        """restart() forgets everything (autopilot reboot)."""
        d = self._outage()
        d.restart()
        assert state(d) is Health.WAITING and d.history == [] and d.last_fix_us is None
