"""The service's sans-I/O core on a virtual host clock: real pymavlink bytes both ways, no sockets.

Covers what is awkward over a socket: determinism of replay speed, filter faults, origin changes,
stream re-requests, TIMESYNC, an autopilot reboot, an unacknowledged command, the lever arm.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.config import build_config
from companion.service import Core, DropOldestQueue
from estimator.geodesy import Origin
from tests.replay.test_service_peer import ORIGIN, T0_US, Flight, NullLog, Peer


class _Wire:
    def __init__(self) -> None:
        self.buf: list[bytes] = []

    def sendto(self, data: bytes, addr: Any = None) -> None:
        self.buf.append(bytes(data))

    def is_closing(self) -> bool:
        return False

    def close(self) -> None:
        pass


class Bench:
    """Peer <-> Core through packed bytes; host time = start + sensor time / speed."""

    def __init__(self, sets: list[str] | None = None, peer: Peer | None = None, speed: float = 1.0) -> None:
        # the peer stamps its fixes with their true time (test_service_peer.start_service): no GPS delay
        self.cfg = build_config(None, {"recorder.enabled": False, "inputs.gps_delay_s": 0.0}, sets or [])
        self.log = NullLog()
        self.rx = mav2.MAVLink(None)
        self.rx.robust_parsing = True
        self.core = Core(self.cfg, self.log, self._emit)
        self.peer = peer or Peer()
        self.peer.transport = _Wire()
        self.speed = speed
        self.host_us = 1_000_000_000
        self.t = T0_US

    def _emit(self, dest: str, msg: Any) -> None:
        buf = self.core.enc.pack(msg)
        if dest in ("all", "autopilot"):
            self.peer.datagram_received(buf, None)

    def deliver(self) -> None:
        wire = self.peer.transport
        for b in wire.buf:
            for m in self.rx.parse_buffer(b) or []:
                self.core.on_message(m, self.host_us, "autopilot")
        wire.buf.clear()

    def run(self, seconds: float, before_step: Callable[[int], bool] | None = None) -> None:
        end = self.t + int(seconds * 1e6)
        while self.t < end:
            if before_step is None or before_step(self.t):
                self.peer.step(self.t)
            self.deliver()
            k = (self.t - T0_US) // 10_000
            if k % 5 == 0:
                self.core.tick(self.host_us)
            self.t += 10_000
            self.host_us += int(10_000 / self.speed)

    def vpe(self) -> list[Any]:
        return self.peer.of_type("VISION_POSITION_ESTIMATE")


class TestDeterminism:
    """Estimation runs on sensor time only: the replay speed does not change a single estimate."""

    def test_same_estimates_at_1x_and_20x(self) -> None:
        """The same input at 1x and 20x host pacing gives identical estimates (time, position, covariance)."""
        fl = Flight(outage_us=(T0_US + 5_000_000, T0_US + 9_000_000))
        runs = []
        for speed in (1.0, 20.0):
            b = Bench(peer=Peer(flight=fl), speed=speed)
            b.run(14.0)
            runs.append([(m.usec, m.x, m.y, m.z, tuple(m.covariance), m.reset_counter) for m in b.vpe()])
        assert len(runs[0]) > 300
        assert runs[0] == runs[1]


class TestFaults:
    """A FilterFault resets the filter and increments reset_counter; estimates stay finite."""

    def test_filter_fault_recovery(self) -> None:
        """A non-positive-definite P (a failed Cholesky in predict) -> reset from the latest good fix."""
        b = Bench()
        b.run(3.0)
        f = b.core.filter
        assert f is not None and f.initialized
        f.set_covariance(-np.eye(f.P.shape[0]))
        b.run(2.0)
        assert b.core.counters["filter_fault"] >= 1
        vpe = b.vpe()
        assert vpe[-1].reset_counter >= 1
        assert all(math.isfinite(v) for m in vpe for v in (m.x, m.y, m.z, *m.covariance))
        assert any("filter fault" in t for t in b.peer.texts())
        fl = Flight()
        assert math.hypot(vpe[-1].x - fl.pos(vpe[-1].usec)[0], vpe[-1].y - fl.pos(vpe[-1].usec)[1]) < 1.0

    @pytest.mark.parametrize("ahead_s", [10.0, 1.0])
    def test_autopilot_reboot(self, ahead_s: float) -> None:
        """IMU time going back (reboot), far or for 0.5 s running: the service starts over and estimates again."""
        b = Bench()
        b.t = T0_US + int(ahead_s * 1e6)
        b.run(3.0)
        n = len(b.vpe())
        b.t = T0_US  # the autopilot restarted: its clock starts again
        b.peer.received.clear()
        b.run(4.0)
        assert n > 50
        assert any("autopilot restarted" in t for t in b.peer.texts())
        assert len(b.vpe()) > 50 and b.vpe()[-1].usec < T0_US + 5_000_000


class TestOrigin:
    """A different EKF origin from the autopilot re-bases the estimate (re-initialised, reset_counter)."""

    def test_origin_change(self) -> None:
        """After a new GPS_GLOBAL_ORIGIN 100 m north, estimates are 100 m further south."""
        b = Bench()
        b.run(3.0)
        b.peer.origin = Origin.from_deg(math.degrees(ORIGIN.lat_rad) + 100.0 / 111319.49,
                                        math.degrees(ORIGIN.lon_rad), ORIGIN.alt_m)
        b.peer.send_origin()
        b.run(3.0)
        last = b.vpe()[-1]
        fl = Flight()
        assert last.x == pytest.approx(fl.pos(last.usec)[0] - 100.0, abs=1.0)
        assert last.reset_counter == 1
        assert any("origin changed" in t for t in b.peer.texts())


class TestLinkServices:
    """Stream re-requests, TIMESYNC answers, command retries, identity."""

    def test_stream_rerequested_when_it_stops(self) -> None:
        """GPS_RAW_INT silent for longer than stream_timeout_s (host time): asked for again."""
        b = Bench(["inputs.stream_timeout_s=1.0"])
        b.run(2.0)
        before = [c for c in b.peer.commands if c.command == 511 and int(c.param1) == 24]
        silent = Flight(outage_us=(0, 1 << 62), gps_silent=True)
        b.peer.flight = silent
        b.run(3.0)
        after = [c for c in b.peer.commands if c.command == 511 and int(c.param1) == 24]
        assert len(before) == 1 and len(after) >= 2
        assert b.core.counters["stream_rerequest"] >= 1

    def test_timesync_answered(self) -> None:
        """TIMESYNC with tc1 = 0 is answered with ts1 echoed and our clock as mapped onto the autopilot's (PX4
        converts our stamps, already on its clock, through the offset it measures: it must come out ~0)."""
        b = Bench()
        b.run(1.0)
        b.peer.send(b.peer.mav.timesync_encode(0, 123456789))
        b.deliver()
        replies = [m for m in b.peer.of_type("TIMESYNC") if m.ts1 == 123456789]
        assert replies
        assert abs(replies[0].tc1 / 1000 - b.peer.now_us) < 50_000  # the autopilot's own time, within 50 ms

    def test_unacknowledged_source_switch_gives_up_loudly(self) -> None:
        """No COMMAND_ACK at all: 1 + retries sends, then an error STATUSTEXT."""
        fl = Flight(outage_us=(T0_US + 2_000_000, T0_US + 30_000_000))
        b = Bench(["ekf_source.retries=2", "ekf_source.ack_timeout_s=0.2"], peer=Peer(flight=fl, ekf_results=[-1] * 10))
        b.run(6.0)
        sends = [c for c in b.peer.commands if c.command == mav2.MAV_CMD_SET_EKF_SOURCE_SET]
        assert len(sends) == 3 and [c.confirmation for c in sends] == [0, 1, 2]
        assert any("not acknowledged" in t for t in b.peer.texts())
        assert b.core.counters["ekf_source_failed"] == 1

    def test_never_sends_before_sysid_or_as_255(self) -> None:
        """Nothing is sent before the autopilot is heard; then everything as its sysid."""
        b = Bench()
        assert b.core.ap_sysid is None
        b.core.tick(b.host_us)
        assert b.peer.received == []
        b.run(1.0)
        assert b.peer.received and all(m.get_srcSystem() == 1 for _, m in b.peer.received)


class TestLeverArm:
    """The GNSS antenna lever arm is removed with the current attitude."""

    def test_estimate_is_imu_not_antenna(self) -> None:
        """Antenna 1 m forward of the IMU: the estimate is 1 m behind the GPS position along the heading."""
        b = Bench(["frames.lever_arm_x_m=1.0"])
        b.run(6.0)
        fl = Flight()
        last = b.vpe()[-1]
        d = np.array([last.x, last.y]) - fl.pos(last.usec)[:2]
        expect = -np.array([math.cos(fl.yaw_rad), math.sin(fl.yaw_rad)])
        np.testing.assert_allclose(d, expect, atol=0.15)


class TestQueue:
    """The bounded input queue drops the oldest item when full and counts it."""

    def test_drop_oldest(self) -> None:
        """Putting 10 into a queue of 4 keeps the newest 4 and counts 6 drops."""
        q = DropOldestQueue(4)
        for i in range(10):
            q.put(i)
        assert len(q) == 4 and q.dropped == 6
        assert q.snapshot() == [6, 7, 8, 9]
        assert q.oldest() == 6 and len(q) == 4  # looked at, not taken (the stall check reads its wait)
        assert DropOldestQueue(2).oldest() is None


class TestSystemdWatchdog:
    """WATCHDOG=1 keeps coming while the service waits for an autopilot, and from the IMU path once it flows."""

    def test_watchdog_while_waiting_and_running(self, tmp_path: Any) -> None:
        """No autopilot for 3 s of host time: watchdog pings anyway; then IMU traffic pings it too."""
        import socket

        from companion.notify import Notifier

        path = str(tmp_path / "n.sock")
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        sock.bind(path)
        sock.setblocking(False)
        b = Bench()
        b.core.notifier = Notifier(path)

        def drain() -> list[bytes]:
            out = []
            while True:
                try:
                    out.append(sock.recv(1024))
                except BlockingIOError:
                    return out

        for _ in range(60):  # 3 s of ticks, nothing from the autopilot
            b.host_us += 50_000
            b.core.tick(b.host_us)
        waiting = drain()
        b.run(3.0)
        running = drain()
        b.core.notifier.close()
        sock.close()
        assert waiting.count(b"WATCHDOG=1") >= 5
        assert running.count(b"WATCHDOG=1") >= 5
        assert any(m.startswith(b"STATUS=") for m in running)


class TestGpsRepeats:
    """Repeated fixes are de-duplicated on time_usec, but a changed repeat still reaches the detector."""

    def test_same_time_lost_fix_is_an_outage(self) -> None:
        """The last fix re-sent with the same time_usec but fix_type 1: outage at once, nothing fused."""
        b = Bench()
        b.run(3.0)
        assert b.core.counters["gps_repeat"] > 5
        last_t = b.core.last_gps_time[1]
        m = b.peer.gps_msg(last_t)
        m.fix_type = 1
        b.peer.send(m)
        b.deliver()
        assert b.core.health.value == "outage"
        assert b.core.counters["gps_same_time_changed"] == 1
        assert any("NO_FIX" in t for t in b.peer.texts())

    def test_same_time_fix_of_zeros_is_an_outage(self) -> None:
        """The last fix re-sent with the same time_usec, good figures and a position of zeros: the one
        fix-quality path (Core._judge_fix) calls it a fix of zeros here too, not only on a new stamp."""
        b = Bench()
        b.run(3.0)
        m = b.peer.gps_msg(b.core.last_gps_time[1])
        m.lat = m.lon = m.alt = 0
        b.peer.send(m)
        b.deliver()
        assert b.core.health.value == "outage"
        assert b.core.counters["gps_same_time_changed"] == 1
        assert any("fix of zeros" in t for t in b.peer.texts())


class TestLiveTuning:
    """A PARAM_SET of a noise setting reaches the running filter without resetting it."""

    def test_noise_param_live(self) -> None:
        """NAV_ACC_NSE=0.05 from a GCS: the filter's acc_noise_density is 0.05, state kept, no reset."""
        b = Bench()
        b.run(3.0)
        f = b.core.filter
        assert f is not None
        gcs = mav2.MAVLink(None, srcSystem=255, srcComponent=190)
        rx = mav2.MAVLink(None)
        msg = rx.parse_buffer(gcs.param_set_encode(1, 197, b"NAV_ACC_NSE", 0.05, 9).pack(gcs))[0]
        b.core.on_message(msg, b.host_us, "gcs")
        assert b.core.filter is f
        assert f.config.acc_noise_density == pytest.approx(0.05)
        b.run(1.0)
        assert b.vpe()[-1].reset_counter == 0

    def test_back_to_zero_is_back_to_the_preset(self) -> None:
        """NAV_ATT_OFTAU=120 then 0 (= preset): the offset's tau is 120 s, then the preset's 600 s again;
        the 25-state filter (AHRS offset and gyro drift states) keeps running through both."""
        from estimator.filter import FilterConfig

        b = Bench()
        b.run(3.0)
        f = b.core.filter
        assert f is not None and f.x.shape == (25,)
        gcs = mav2.MAVLink(None, srcSystem=255, srcComponent=190)
        rx = mav2.MAVLink(None)
        for value, want in ((120.0, 120.0), (0.0, FilterConfig().ahrs_offset_tau_s)):
            msg = rx.parse_buffer(gcs.param_set_encode(1, 197, b"NAV_ATT_OFTAU", value, 9).pack(gcs))[0]
            b.core.on_message(msg, b.host_us, "gcs")
            assert b.core.filter is f and f.config.ahrs_offset_tau_s == want
            assert math.isfinite(f.config.origin_lat_rad)  # the learned origin is kept
            b.run(0.5)
        assert f.x.shape == (25,) and b.vpe()[-1].reset_counter == 0


class TestStatsLog:
    def test_stats_carry_the_sensor_estimates(self) -> None:
        """Every 10 s the stats event holds the filter's accelerometer/gyro bias and attitude-offset estimates
        (what an engineer reads after a flight to see what the filter made of the IMU)."""
        b = Bench()
        b.run(25.0)
        stats = [kw for _, ev, kw in b.log.events if ev == "stats"]
        assert stats, "no stats event in 25 s"
        last = stats[-1]
        f = b.core.filter
        assert f is not None
        st = f.state()
        assert len(last["acc_bias_mps2"]) == 3 and len(last["gyro_bias_dps"]) == 3
        assert last["att_offset_deg"] == pytest.approx(np.degrees(st.att_offset_body_rad), abs=0.05)
        assert all(math.isfinite(v) for k in ("acc_bias_mps2", "gyro_bias_dps", "att_offset_deg") for v in last[k])


class TestResetCounterAcrossStarts:
    """A restarted service starts from a different reset_counter than the previous run."""

    def test_persisted_next_to_the_record(self, tmp_path: Any) -> None:
        """Three starts on one record folder: three successive counters (mod 256)."""
        from companion.service import next_reset_counter

        cfg = build_config(None, {"recorder.folder": str(tmp_path)})
        a, b, c = (next_reset_counter(cfg) for _ in range(3))
        assert b == (a + 1) % 256 and c == (b + 1) % 256
        assert (tmp_path / ".reset_counter").read_text().strip() == str(c)


@pytest.mark.parametrize("autopilot, chosen", [(mav2.MAV_AUTOPILOT_PX4, "SCALED_IMU"),
                                               (mav2.MAV_AUTOPILOT_ARDUPILOTMEGA, "HIGHRES_IMU")])
def test_imu_message_by_autopilot(autopilot: int, chosen: str) -> None:
    """PX4's HIGHRES_IMU is corrected by EKF2's biases (which our estimate shapes): on PX4 the raw SCALED_IMU is
    taken and requested; on ArduPilot HIGHRES_IMU (its calibrated IMU, not EKF3-corrected)."""
    from companion.logs import QuietLog
    from sitl.offline import offline_config

    sent: list[Any] = []
    core = Core(offline_config(), QuietLog(), lambda dest, m: sent.append(m))
    mav = mav2.MAVLink(None, srcSystem=1, srcComponent=1)

    def deliver(m: Any, host_us: int) -> None:
        core.on_message(mav2.MAVLink(None).decode(bytearray(m.pack(mav))), host_us, "autopilot")

    deliver(mav.heartbeat_encode(mav2.MAV_TYPE_HELICOPTER, autopilot, 0, 0, mav2.MAV_STATE_ACTIVE), 1_000_000)
    core.tick(1_000_000)

    def asked() -> set[int]:
        return {int(m.param1) for m in sent
                if m.get_type() == "COMMAND_LONG" and m.command == mav2.MAV_CMD_SET_MESSAGE_INTERVAL}

    # PX4 streams HIGHRES_IMU on its own: the raw one must still be asked for while it flows
    for k in range(10):
        t_us = 2_000_000 + 10_000 * k
        deliver(mav.highres_imu_encode(t_us, 0, 0, -9.8, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0x1FF), t_us)
    sent.clear()
    core.tick(2_100_000)
    core.tick(2_100_000 + int(core.cfg["inputs.stream_timeout_s"] * 1e6) + 1)
    assert (mav2.MAVLINK_MSG_ID_SCALED_IMU in asked()) == (chosen == "SCALED_IMU")
    for k in range(10, 30):
        t_us = 2_000_000 + 10_000 * k
        deliver(mav.highres_imu_encode(t_us, 0, 0, -9.8, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0x1FF), t_us)
        deliver(mav.scaled_imu_encode(t_us // 1000, 0, 0, -1000, 0, 0, 0, 0, 0, 0), t_us)
    assert core.imu_kind == chosen
    px4 = autopilot == mav2.MAV_AUTOPILOT_PX4
    assert core.safety.cfg.stop_on_sent_sigma is px4  # EKF2 does not act on our sigma
    assert core.safety.cfg.stop_at_outage_start is px4  # safety.px4_outage = "stop" by default


@pytest.mark.parametrize("beside_gnss", [False, True])
def test_px4_gets_estimates_only_once_gnss_is_lost(beside_gnss: bool) -> None:
    """On a PX4, EKF2 fuses external vision beside GNSS only relative to it (its EV position-bias estimator fed
    EKF2's own transients back: 0.4-1.6 m RMS against 0.14-0.24 m alone), so by default nothing is sent while
    GNSS is healthy and estimates start with the outage (here with safety.px4_outage = "vouch"; the default
    "stop" then stops at once). output.px4_beside_gnss = true sends throughout, as on ArduPilot."""
    outage = (T0_US + 6_000_000, T0_US + 20_000_000)
    b = Bench(sets=["safety.px4_outage=vouch", f"output.px4_beside_gnss={str(beside_gnss).lower()}"],
              peer=Peer(flight=Flight(outage_us=outage), autopilot=mav2.MAV_AUTOPILOT_PX4))
    b.run(24.0)
    assert b.core.ap_kind == "px4" and b.core.filter is not None and b.core.filter.initialized
    stamps = [m.usec for m in b.vpe()]
    assert stamps, "nothing sent, even in the outage"
    before = [t for t in stamps if t < outage[0]]
    texts = [str(m.text) for m in b.peer.of_type("STATUSTEXT")]
    if beside_gnss:
        assert len(before) > 50 and b.core.counters["px4_held_beside_gnss"] == 0
        assert not [t for t in texts if t.startswith("Nav: PX4:")]
    else:
        assert "Nav: PX4: estimates only in a GNSS outage" in texts
        assert before == [] and b.core.counters["px4_held_beside_gnss"] > 50
        assert min(stamps) < outage[0] + 2_000_000  # from the outage's detection on
        assert len(stamps) > 300  # and on through it (30 Hz, 14 s)
        assert max(stamps) < outage[1] + 2_000_000  # and not once GNSS is back (EKF2 takes it back itself)
