"""End to end over loopback UDP: the real service flown through a GNSS outage by a pymavlink autopilot.

One flight (module fixture) at 10x real time: 10 s normal, 10 s with fix_type 1 (jammed), then GNSS back
but 30 m north of where the inertial solution is (a drifted estimate, as after a long outage), then
normal again. The autopilot refuses the first MAV_CMD_SET_EKF_SOURCE_SET once (TEMPORARILY_REJECTED).
"""

from __future__ import annotations

import asyncio
import itertools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav2

from tests.replay.test_service_peer import SPEED, T0_US, Flight, NullLog, Peer, fly, open_peer, start_service, wait_port

pytestmark = [pytest.mark.e2e, pytest.mark.slow]

OUT_START_US = T0_US + 10_000_000
OUT_END_US = T0_US + 20_000_000
DURATION_S = 34.0


@dataclass
class Run:
    peer: Peer
    log: NullLog
    counters: dict[str, int]
    exit_code: int
    flight: Flight


@pytest.fixture(scope="module")
def run() -> Run:
    async def main() -> Run:
        svc, log = await start_service(
            # the MTi noise model: the peer's IMU is perfect, and with the autopilot-IMU model's (knowingly
            # pessimistic) covariance the 30 m return offset of this flight would pass the gate after 10 s
            ["outage.jump_after_s=3", "outage.recover_s=3", "ekf_source.guard_s=2", "output.odometry=true",
             "filter.imu_class=mti"]
        )
        task = asyncio.create_task(svc.run())
        port = await wait_port(svc)
        fl = Flight(outage_us=(OUT_START_US, OUT_END_US), gps_offset_after_m=(30.0, 0.0, 0.0))
        peer = await open_peer(port, Peer(flight=fl, ekf_results=[mav2.MAV_RESULT_TEMPORARILY_REJECTED]))
        await fly(peer, DURATION_S, speed=SPEED)
        await asyncio.sleep(0.2)
        svc.stop()
        code = await asyncio.wait_for(task, 3.0)
        peer.close()
        return Run(peer, log, dict(svc.core.counters), code, fl)

    return asyncio.run(main())


def _vpe(run: Run) -> list[Any]:
    return run.peer.of_type("VISION_POSITION_ESTIMATE")


class TestIdentityAndRequests:
    """The service introduces itself correctly and asks for what it needs."""

    def test_heartbeat_identity(self, run: Run) -> None:
        """HEARTBEAT as ONBOARD_CONTROLLER / AUTOPILOT_INVALID from the vehicle's sysid and compid 197."""
        hbs = run.peer.of_type("HEARTBEAT")
        assert hbs
        for m in hbs:
            assert (m.get_srcSystem(), m.get_srcComponent()) == (1, 197)
            assert m.type == mav2.MAV_TYPE_ONBOARD_CONTROLLER and m.autopilot == mav2.MAV_AUTOPILOT_INVALID
        assert all(m.get_srcSystem() == 1 for _, m in run.peer.received)

    def test_streams_and_origin_requested(self, run: Run) -> None:
        """SET_MESSAGE_INTERVAL for HIGHRES_IMU (100 Hz), ATTITUDE_QUATERNION, GPS_RAW_INT; REQUEST_MESSAGE origin."""
        req = {int(c.param1): c.param2 for c in run.peer.commands if c.command == mav2.MAV_CMD_SET_MESSAGE_INTERVAL}
        assert req[105] == pytest.approx(10_000)
        assert 31 in req and 24 in req
        assert any(c.command == mav2.MAV_CMD_REQUEST_MESSAGE and int(c.param1) == 49 for c in run.peer.commands)


class TestEstimates:
    """Estimates are stamped in autopilot time, in the origin's frame, streamed continuously."""

    def test_stamped_with_imu_times(self, run: Run) -> None:
        """Every VISION_POSITION_ESTIMATE usec is the time_usec of an IMU sample the autopilot sent."""
        imu = set(run.peer.imu_times)
        vpe = _vpe(run)
        assert len(vpe) > 500
        assert all(m.usec in imu for m in vpe)
        assert all(b.usec > a.usec for a, b in itertools.pairwise(vpe))

    def test_rate_is_30_hz_of_sensor_time(self, run: Run) -> None:
        """About 30 estimates per second of sensor time, with no gap over 0.1 s even in the outage."""
        t = np.array([m.usec for m in _vpe(run)]) * 1e-6
        rate = (len(t) - 1) / (t[-1] - t[0])
        assert 28.0 < rate < 32.0
        assert np.max(np.diff(t)) < 0.1

    def test_in_origin_frame_before_outage(self, run: Run) -> None:
        """Before the outage the estimate matches the trajectory in the EKF origin's (ArduPilot) frame."""
        fl = run.flight
        errs = [np.linalg.norm(np.array([m.x, m.y, m.z]) - fl.pos(m.usec)) for m in _vpe(run)
                if m.usec < OUT_START_US]
        assert max(errs) < 0.5

    def test_through_outage_inertial_only(self, run: Run) -> None:
        """During the outage estimates keep flowing, follow the (exact) IMU and the covariance grows."""
        out = [m for m in _vpe(run) if OUT_START_US + 1_000_000 < m.usec < OUT_END_US]
        assert len(out) > 250
        fl = run.flight
        assert max(math.hypot(m.x - fl.pos(m.usec)[0], m.y - fl.pos(m.usec)[1]) for m in out) < 2.0
        assert out[-1].covariance[0] > 5 * out[0].covariance[0]

    def test_covariance_finite_and_attitude_variances_set(self, run: Run) -> None:
        """21-float covariance: finite everywhere, positive attitude variances (indices 15, 18, 20)."""
        for m in _vpe(run):
            c = list(m.covariance)
            assert all(math.isfinite(v) for v in c)
            assert min(c[0], c[6], c[11], c[15], c[18], c[20]) > 0
            assert all(math.isfinite(v) for v in (m.x, m.y, m.z, m.roll, m.pitch, m.yaw))
        vse = run.peer.of_type("VISION_SPEED_ESTIMATE")
        assert vse and all(math.isfinite(v) for m in vse for v in (*m.covariance, m.x, m.y, m.z))

    def test_attitude_from_yaw(self, run: Run) -> None:
        """The estimated yaw is the flight's heading (ATTITUDE_QUATERNION fused, level attitude)."""
        m = _vpe(run)[len(_vpe(run)) // 4]
        assert m.yaw == pytest.approx(run.flight.yaw_rad, abs=0.02)
        assert abs(m.roll) < 0.02 and abs(m.pitch) < 0.02

    def test_odometry_frames_for_ardupilot(self, run: Run) -> None:
        """ODOMETRY (when configured) uses LOCAL_FRD/BODY_FRD and body-frame velocity for ArduPilot."""
        odo = run.peer.of_type("ODOMETRY")
        assert odo
        m = odo[len(odo) // 4]
        assert (m.frame_id, m.child_frame_id) == (mav2.MAV_FRAME_LOCAL_FRD, mav2.MAV_FRAME_BODY_FRD)
        assert m.vx == pytest.approx(5.0, abs=0.1) and abs(m.vy) < 0.1  # 5 m/s straight ahead


class TestOutage:
    """Outage entry and exit: STATUSTEXT, source-set switching with ACK and retry, reset_counter."""

    def test_statustext_on_entry_and_exit(self, run: Run) -> None:
        """Each transition is announced: outage (with its reason), GNSS back, trusted again."""
        joined = " | ".join(run.peer.texts())
        assert "GNSS outage" in joined and "NO_FIX" in joined
        assert "GNSS back" in joined
        assert "trusted again" in joined

    def test_ekf_source_switch_with_retry(self, run: Run) -> None:
        """42007 p1=2 on entry, re-sent after TEMPORARILY_REJECTED, then p1=1 after the guard period."""
        cmds = [(int(c.param1), c.confirmation) for c in run.peer.commands
                if c.command == mav2.MAV_CMD_SET_EKF_SOURCE_SET]
        assert cmds[0] == (2, 0) and cmds[1] == (2, 1)
        assert cmds[-1][0] == 1
        assert run.peer.source_set == 1

    def test_switch_back_only_after_recovery(self, run: Run) -> None:
        """The switch back to set 1 is sent after the estimate converged (the 30 m taken, by a reset or a fused
        fix that the autopilot is told is a jump, then recover_s passed)."""
        events = [e for e in run.log.events if e[1] in ("ekf_source_set", "filter_reset", "position_jump")]
        names = [e[1] if e[1] != "ekf_source_set" else ("set", e[2].get("set")) for e in events]
        taken = min(i for i, n in enumerate(names) if n in ("filter_reset", "position_jump"))
        assert taken < names.index(("set", 1))

    def test_reset_counter_on_accepted_jump(self, run: Run) -> None:
        """The 30 m disagreement is not blindly taken: not before the returned receiver has agreed with itself
        (0.5 s) and the gate or the timer accepts it; then the estimate jumps once, reset_counter + 1."""
        vpe = _vpe(run)
        before = [m.reset_counter for m in vpe if m.usec < OUT_END_US]
        after = [m for m in vpe if m.usec > OUT_END_US + 6_000_000]
        assert set(before) == {0}
        assert after[-1].reset_counter == 1
        fl = run.flight
        early = [m for m in vpe if OUT_END_US < m.usec < OUT_END_US + 500_000]
        assert all(abs(m.x - fl.pos(m.usec)[0]) < 2.0 for m in early)  # not taken while unproven
        assert abs(after[-1].x - (fl.pos(after[-1].usec)[0] + 30.0)) < 1.0  # taken once proven

    def test_diagnostics(self, run: Run) -> None:
        """NAMED_VALUE_FLOAT MODE / POS_SIGMA / NIS at about 1 Hz; MODE shows the outage (1)."""
        nvf = run.peer.of_type("NAMED_VALUE_FLOAT")
        names = {m.name for m in nvf}
        assert {"MODE", "POS_SIGMA", "NIS", "NIS_VEL", "NIS_POS"} <= names
        modes = [m.value for m in nvf if m.name == "MODE"]
        assert 1.0 in modes and modes[-1] == 0.0

    def test_clean_stop(self, run: Run) -> None:
        """The service stops on request with exit code 0 and without handler errors."""
        assert run.exit_code == 0
        assert run.counters.get("handler_error", 0) == 0
        assert run.counters.get("gps_repeat", 0) > 50  # repeated fixes de-duplicated
