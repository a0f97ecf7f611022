"""The safety net end to end against the scripted autopilot (the sans-I/O core, real MAVLink bytes).

The scripted vehicle flies level at constant velocity with a perfect IMU, so a dead reckoning of its
samples is exact: whatever the filter does beyond that is the filter's (here: the test hook's) doing.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mav2

from tests.replay.test_service_core import Bench
from tests.replay.test_service_peer import T0_US, Flight, Peer

S = 1_000_000
OUT0, OUT1 = T0_US + 15 * S, T0_US + 45 * S  # a 30 s outage


def vpe_times_s(bench: Bench) -> np.ndarray:
    return np.array([(m.usec - T0_US) * 1e-6 for m in bench.vpe()])


def h_sigma_m(m: object) -> float:
    c = m.covariance  # type: ignore[attr-defined]
    return math.sqrt(c[0] + c[6])


def horizontal_errors_m(bench: Bench, estimates: list[Any]) -> list[float]:
    """Each estimate's horizontal distance from the scripted vehicle's true position at its time."""
    truth = bench.peer.flight.pos
    return [math.hypot(m.x - truth(m.usec)[0], m.y - truth(m.usec)[1]) for m in estimates]


def companion_states(bench: Bench) -> set[int]:
    return {m.system_status for m in bench.peer.of_type("HEARTBEAT") if m.get_srcComponent() == 197}


class TestForcedWrongEstimator:
    def test_corrupted_estimator_is_not_vouched_for(self) -> None:
        """0.2 m/s^2 injected into the filter's accelerometer bias at the outage onset: the service says it
        is not vouching and sends no estimate within 5 s of the onset, until GNSS is back; then it resets
        onto GNSS (reset_counter + 1) and estimates resume."""
        bench = Bench(sets=["faults.estimator_acc_bias_mps2=0.2"], peer=Peer(flight=Flight(outage_us=(OUT0, OUT1))))
        bench.run(60.0)
        texts = bench.peer.texts()
        assert any("TEST FAULT" in t for t in texts)
        assert any(t.startswith("Nav: not vouching for the estimate (estimator") for t in texts)
        t = vpe_times_s(bench)
        onset = (OUT0 - T0_US) * 1e-6
        during = t[(t > onset) & (t < (OUT1 - T0_US) * 1e-6)]
        assert len(during) > 0 and during.max() < onset + 1.0 + 5.0  # stopped within 5 s of the outage onset
        assert t.max() > (OUT1 - T0_US) * 1e-6 + 10.0  # resumed after GNSS returned
        assert any(t_.startswith("Nav: vouching again") for t_ in texts)
        assert mav2.MAV_STATE_CRITICAL in companion_states(bench)
        vpe = bench.vpe()
        assert vpe[-1].reset_counter > vpe[len(during) // 2].reset_counter

    def test_inflate_keeps_sending_with_the_largest_covariance(self) -> None:
        """safety.stop_action = inflate: estimates go on, the horizontal sigma at 100 m per axis."""
        bench = Bench(sets=["faults.estimator_acc_bias_mps2=0.2", "safety.stop_action=inflate"],
                      peer=Peer(flight=Flight(outage_us=(OUT0, OUT1))))
        bench.run(40.0)
        late = [m for m in bench.vpe() if m.usec > OUT0 + 10 * S]
        assert len(late) > 300
        assert all(h_sigma_m(m) >= 100.0 * math.sqrt(2.0) * 0.999 for m in late)


class TestNominalOutage:
    def test_sigma_grows_at_least_as_the_bound_and_vouching_continues(self) -> None:
        """No fault: estimates flow through the whole 30 s outage; the sent horizontal sigma 25 s in is at
        least 0.5 * 0.04 * 25^2 = 12.5 m (the filter alone says far less), and falls back after GNSS returns."""
        bench = Bench(peer=Peer(flight=Flight(outage_us=(OUT0, OUT1))))
        bench.run(60.0)
        assert not any("not vouching" in t for t in bench.peer.texts())
        vpe = bench.vpe()
        at25 = min(vpe, key=lambda m: abs(m.usec - (OUT0 + 25 * S)))
        assert h_sigma_m(at25) >= 12.5
        end = vpe[-1]
        assert h_sigma_m(end) < 3.0
        t = vpe_times_s(bench)
        gaps = np.diff(t[(t > 10) & (t < 55)])
        assert gaps.max() < 0.2  # no silence

    def test_returned_gnss_within_the_bound_is_taken_at_once(self) -> None:
        """After 30 s of outage an overconfident filter (its P shrunk 10^4 x, as the real one was in SITL)
        meets GNSS 30 m away: its gate refuses the fix, but the estimate could be that far off by the
        growth bound, so the position is reset onto it within 1 s of the return (once the returned receiver
        has agreed with itself for 0.5 s), not after outage.jump_after_s."""
        bench = Bench(peer=Peer(flight=Flight(outage_us=(OUT0, OUT1), gps_offset_after_m=(30.0, 0.0, 0.0))))
        bench.run(44.9)
        f = bench.core.filter
        assert f is not None
        f.set_covariance(f.P * 1e-4)  # (the autopilot-IMU filter's own P is pessimistic: shrink it well below)
        bench.run(5.1)
        vpe = bench.vpe()
        before = [m for m in vpe if m.usec < OUT1]
        after = [m for m in vpe if OUT1 + 1 * S <= m.usec < OUT1 + 2 * S]
        assert after and after[0].reset_counter > before[-1].reset_counter
        truth_n = bench.peer.flight.pos(after[0].usec)[0] + 30.0
        assert abs(after[0].x - truth_n) < 1.5
        said = "".join(bench.peer.texts())  # STATUSTEXT comes in 50-character chunks
        assert "m off, within" in said and "the dead reckoning allows: position reset to it" in said

    def test_a_fix_fused_at_the_return_does_not_end_the_episode(self) -> None:
        """The failure seen on log171: GNSS returns, one fix is fused into a filter whose velocity drifted,
        its covariance collapses and its gate refuses every later fix as ever further off. Here the filter is
        made so just after the first fused fix (3 m/s north, P shrunk 10^4 x): the episode goes on until GNSS
        is trusted again, so the refused fixes are held against the growth bound and the estimate is reset
        onto GNSS within seconds, instead of being refused as "off an estimate anchored to GNSS" for 30 s."""
        bench = Bench(peer=Peer(flight=Flight(outage_us=(OUT0, OUT1))))
        bench.run(44.9)
        for _ in range(100):
            if bench.core.safety.gnss_back:
                break
            bench.run(0.1)
        assert bench.core.safety.gnss_back and bench.core.safety.active
        f = bench.core.filter
        assert f is not None
        t_bad = bench.t
        f._x[3] += 3.0
        f.set_covariance(f.P * 1e-4)
        bench.run(8.0)
        said = "".join(bench.peer.texts())
        assert "anchored to GNSS" not in said
        late = [m for m in bench.vpe() if m.usec >= t_bad + 6 * S]
        assert late and max(horizontal_errors_m(bench, late)) < 2.0
        assert late[-1].reset_counter > bench.vpe()[0].reset_counter
        ends = [kw["reason"] for _, ev, kw in bench.log.events if ev == "safety_episode_end"]
        assert ends == ["position reset onto GNSS"]  # the episode lasted until the reset, not one fused fix

    def test_a_given_up_estimate_is_restarted_on_gnss_not_fused_into(self) -> None:
        """After the safety net stopped vouching, no returned fix is fused into the estimate it gave up: once
        the receiver has agreed with itself for outage.recover_s the estimator restarts on GNSS."""
        bench = Bench(sets=["faults.estimator_acc_bias_mps2=0.2"], peer=Peer(flight=Flight(outage_us=(OUT0, OUT1))))
        bench.run(60.0)
        assert bench.core.counters["gnss_held_for_restart"] > 0
        resets = [kw["reason"] for _, ev, kw in bench.log.events if ev == "filter_reset"]
        assert resets == ["GNSS back after the estimate was given up"]
        ends = [kw["reason"] for _, ev, kw in bench.log.events if ev == "safety_episode_end"]
        assert ends == ["estimator restarted on GNSS"]
        late = [m for m in bench.vpe() if m.usec >= OUT1 + 10 * S]
        assert late and max(horizontal_errors_m(bench, late)) < 1.0


class TestJammer:
    def test_a_jammers_good_looking_fixes_never_reach_the_estimate(self) -> None:
        """30 s of a jammer whose every third fix looks good (positions up to 200 m off, velocities 2 m/s off,
        as ArduPilot's SITL jammer with SIM_GPS1_VERR): no reset onto any of them and no velocity of theirs
        fused (the receiver does not agree with itself), so the estimate stays on the true track."""
        bench = Bench(peer=Peer(flight=Flight(outage_us=(OUT0, OUT1), jam_like=True)))
        bench.run(44.0)
        vpe = [m for m in bench.vpe() if OUT0 <= m.usec < OUT1 - S]
        assert len(vpe) > 500
        err = horizontal_errors_m(bench, vpe)
        assert max(err) < 3.0
        assert len({m.reset_counter for m in vpe}) == 1
        said = "".join(bench.peer.texts())
        assert "GNSS back, checking" in said  # the good-looking fixes were seen, and refused


class TestSpoofing:
    def test_jump_without_outage_is_not_followed_for_15_s(self) -> None:
        """A 40 m jump with good quality figures and no outage before it: the estimate stays on the true
        track for the 15 s of the jump, STATUSTEXT says why, and no reset is made."""
        sp0, sp1 = T0_US + 15 * S, T0_US + 30 * S
        bench = Bench(peer=Peer(flight=Flight(spoof_us=(sp0, sp1))))
        bench.run(45.0)
        vpe = bench.vpe()
        during = [m for m in vpe if sp0 <= m.usec < sp1]
        assert len(during) > 400
        err = horizontal_errors_m(bench, during)
        assert max(err) < 3.0
        assert len({m.reset_counter for m in during}) == 1
        said = "".join(bench.peer.texts())
        assert "Nav: GNSS refused:" in said and "beyond" in said and "(spoofing or glitch?)" in said
        assert bench.peer.source_set == 1  # switched to external navigation and back once GNSS is consistent
        assert any(c.command == mav2.MAV_CMD_SET_EKF_SOURCE_SET and int(c.param1) == 2 for c in bench.peer.commands)
