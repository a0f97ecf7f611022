"""Over loopback UDP: IMU stop, malformed input, an autopilot with no origin, a PX4 autopilot, SCALED_IMU."""

from __future__ import annotations

import asyncio
import math
import time
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.service import Service
from tests.replay.test_service_peer import (
    ORIGIN,
    SPEED,
    T0_US,
    Flight,
    NullLog,
    Peer,
    fly,
    open_peer,
    start_service,
    wait_port,
)

pytestmark = [pytest.mark.e2e]


async def _session(sets: list[str], peer: Peer) -> tuple[Service, NullLog, asyncio.Task[int]]:
    svc, log = await start_service(sets)
    task = asyncio.create_task(svc.run())
    port = await wait_port(svc)
    await open_peer(port, peer)
    return svc, log, task


async def _finish(svc: Service, task: asyncio.Task[int], peer: Peer) -> int:
    svc.stop()
    code = await asyncio.wait_for(task, 3.0)
    peer.close()
    return code


class TestImuStop:
    """If the IMU stream stops, estimates stop (never stale ones), it is said, and they resume."""

    def test_estimates_stop_and_resume(self) -> None:
        """No estimate while only GPS/attitude arrive; STATUSTEXT on stop and on return; then estimates again."""

        async def main() -> tuple[Peer, list[float], float, float, int]:
            peer = Peer()
            svc, _log, task = await _session(["inputs.imu_timeout_s=0.2"], peer)
            t = await fly(peer, 4.0, speed=SPEED)
            n_before = len(peer.of_type("VISION_POSITION_ESTIMATE"))
            peer.imu_off = True
            t_off = time.monotonic()
            t = await fly(peer, 1.5, speed=1.0, start_us=t)  # 1.5 s of wall time with GPS and attitude only
            t_on = time.monotonic()
            peer.imu_off = False
            await fly(peer, 3.0, speed=SPEED, start_us=t)
            code = await _finish(svc, task, peer)
            walls = [w for w, m in peer.received if m.get_type() == "VISION_POSITION_ESTIMATE"]
            assert n_before > 50
            return peer, walls, t_off, t_on, code

        peer, walls, t_off, t_on, code = asyncio.run(main())
        assert not [w for w in walls if t_off + 0.6 < w < t_on]  # timeout 0.2 s + backlog on a busy machine
        assert len([w for w in walls if w > t_on]) > 50
        texts = " | ".join(peer.texts())
        assert "IMU stream stopped" in texts and "IMU stream back" in texts
        states = [m.system_status for m in peer.of_type("HEARTBEAT")]
        assert mav2.MAV_STATE_CRITICAL in states and states[-1] == mav2.MAV_STATE_ACTIVE
        assert code == 0


class TestMalformedInput:
    """Garbage, CRC errors, NaN fields, time going backwards, duplicates: counted, skipped, keeps running."""

    def test_bad_input_is_counted_and_skipped(self) -> None:
        """After a burst of bad input the service still streams finite estimates; each kind is counted."""

        async def main() -> tuple[Peer, dict[str, int], int]:
            peer = Peer()
            svc, _log, task = await _session([], peer)
            t = await fly(peer, 4.0, speed=SPEED)
            rng = np.random.default_rng(7)
            m = peer.mav
            for _ in range(20):
                peer.send_raw(rng.integers(0, 256, int(rng.integers(1, 300)), dtype=np.uint8).tobytes())
            good = m.highres_imu_encode(t, 0.0, 0.0, -9.8, 0.0, 0.0, 0.0, 0, 0, 0, 0, 0, 0, 0, 0x3F).pack(m)
            peer.send_raw(good[:-2] + bytes([good[-2] ^ 0xFF, good[-1]]))  # CRC failure
            peer.send_raw(good[:15])  # truncated
            peer.send(m.highres_imu_encode(t, math.nan, 0.0, -9.8, 0.0, 0.0, 0.0, 0, 0, 0, 0, 0, 0, 0, 0x3F))
            peer.send(m.highres_imu_encode(t, 1e9, 0.0, -9.8, 0.0, 0.0, 0.0, 0, 0, 0, 0, 0, 0, 0, 0x3F))
            peer.send(m.highres_imu_encode(t - 500_000, 0.0, 0.0, -9.8, 0.0, 0.0, 0.0, 0, 0, 0, 0, 0, 0, 0, 0x3F))
            # a duplicate of the last sample:
            peer.send(m.highres_imu_encode(t - 10_000, 0.0, 0.0, -9.8, 0.0, 0.0, 0.0, 0, 0, 0, 0, 0, 0, 0, 0x3F))
            peer.send(m.attitude_quaternion_encode(t // 1000, 3.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
            peer.send(m.gps_raw_int_encode(t, 3, 95 * 10**7, 0, 0, 100, 100, 0, 0, 10))
            n_before = len(peer.of_type("VISION_POSITION_ESTIMATE"))
            await fly(peer, 3.0, speed=SPEED, start_us=t)
            code = await _finish(svc, task, peer)
            assert len(peer.of_type("VISION_POSITION_ESTIMATE")) > n_before + 60
            return peer, dict(svc.core.counters), code

        peer, counters, code = asyncio.run(main())
        assert code == 0
        assert counters.get("handler_error", 0) == 0
        assert counters.get("bad_data", 0) + counters.get("parse_error", 0) >= 2
        assert counters.get("HIGHRES_IMU_rejected", 0) == 2  # NaN and out of range
        assert counters.get("imu_time_backwards", 0) == 1
        assert counters.get("imu_duplicate", 0) == 1  # t - 10 ms is the last sample sent
        assert counters.get("ATTITUDE_QUATERNION_rejected", 0) == 1
        assert counters.get("GPS_RAW_INT_rejected", 0) == 1
        vpe = peer.of_type("VISION_POSITION_ESTIMATE")
        assert all(math.isfinite(v) for m in vpe for v in (m.x, m.y, m.z, *m.covariance))


class TestOrigin:
    """An autopilot without an EKF origin gets one set from the first good fix, and it is used."""

    def test_origin_set_from_first_fix(self) -> None:
        """SET_GPS_GLOBAL_ORIGIN = the first good fix; estimates are positions relative to it."""

        async def main() -> tuple[Peer, int]:
            peer = Peer(origin=None)
            svc, _log, task = await _session(["frames.origin_wait_s=1"], peer)
            await fly(peer, 6.0, speed=SPEED)
            return peer, await _finish(svc, task, peer)

        peer, code = asyncio.run(main())
        assert code == 0
        sets = peer.sent_origin_sets
        assert sets and sets[0].target_system == 1
        first_fix_t = T0_US  # the first fix the autopilot reported
        fl = Flight()
        lat0 = sets[0].latitude * 1e-7
        assert lat0 == pytest.approx(math.degrees(ORIGIN.lat_rad), abs=1e-6)
        vpe = peer.of_type("VISION_POSITION_ESTIMATE")
        assert vpe
        for m in vpe[-20:]:
            expect = fl.pos(m.usec) - fl.pos(first_fix_t)
            assert math.hypot(m.x - expect[0], m.y - expect[1]) < 0.5


class TestPx4:
    """A PX4 autopilot: WGS84 frame, no source-set switching by default, ODOMETRY in LOCAL_NED."""

    def test_px4_conventions(self) -> None:
        """Outage announced but no MAV_CMD_SET_EKF_SOURCE_SET; ODOMETRY frame LOCAL_NED / BODY_FRD."""

        async def main() -> tuple[Peer, int]:
            fl = Flight(outage_us=(T0_US + 4_000_000, T0_US + 7_000_000))
            peer = Peer(flight=fl, autopilot=mav2.MAV_AUTOPILOT_PX4)
            # px4_beside_gnss: by default a PX4 is sent nothing outside an outage (and nothing in one with
            # safety.px4_outage = "stop"); the frames are what this checks
            svc, _log, task = await _session(["output.odometry=true", "output.px4_beside_gnss=true"], peer)
            await fly(peer, 9.0, speed=SPEED)
            assert svc.core.convention == "wgs84"
            return peer, await _finish(svc, task, peer)

        peer, code = asyncio.run(main())
        assert code == 0
        assert "GNSS outage" in " | ".join(peer.texts())
        assert not [c for c in peer.commands if c.command == mav2.MAV_CMD_SET_EKF_SOURCE_SET]
        odo = peer.of_type("ODOMETRY")
        assert odo and {(m.frame_id, m.child_frame_id) for m in odo} == {(1, 12)}


class TestScaledImu:
    """SCALED_IMU (mG, mrad/s, time_boot_ms) works as the IMU stream."""

    def test_scaled_imu_stream(self) -> None:
        """With only SCALED_IMU the service picks it, decodes -1000 mG as -9.80665 m/s^2, and estimates."""

        async def main() -> tuple[Peer, Any, int]:
            peer = Peer(imu="SCALED_IMU")
            svc, _log, task = await _session([], peer)
            await fly(peer, 4.0, speed=SPEED)
            kind = svc.core.imu_kind
            return peer, kind, await _finish(svc, task, peer)

        peer, kind, code = asyncio.run(main())
        assert code == 0
        assert kind == "SCALED_IMU"
        vpe = peer.of_type("VISION_POSITION_ESTIMATE")
        assert len(vpe) > 60
        fl = Flight()
        assert all(abs(m.z - fl.pos(m.usec)[2]) < 0.3 for m in vpe)  # gravity scaled right: no vertical drift
