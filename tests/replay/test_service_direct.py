"""A direct GNSS receiver (`--gps nmea:PTY`) with the IMU from the autopilot: host times mapped to autopilot time."""

from __future__ import annotations

import asyncio
import itertools
import math
import os
import time
from functools import reduce
from typing import Any

import numpy as np
import pytest

from estimator.geodesy import geodetic_from_ned
from tests.replay.test_service_peer import ORIGIN, T0_US, Flight, Peer, fly, open_peer, start_service, wait_port

pytestmark = [pytest.mark.e2e, pytest.mark.slow]


def _nmea(body: str) -> bytes:
    cs = reduce(lambda a, c: a ^ ord(c), body, 0)
    return f"${body}*{cs:02X}\r\n".encode()


def _deg_min(x: float, lat: bool) -> tuple[str, str]:
    hemi = ("N" if x >= 0 else "S") if lat else ("E" if x >= 0 else "W")
    x = abs(x)
    d = int(x)
    m = (x - d) * 60.0
    return (f"{d:02d}{m:08.5f}" if lat else f"{d:03d}{m:08.5f}"), hemi


def nmea_epoch(pos_ned_m: np.ndarray, vel_ned_mps: tuple[float, float, float], utc_s: float) -> bytes:
    lat_r, lon_r, alt = geodetic_from_ned(ORIGIN, pos_ned_m, "ardupilot")
    la, lh = _deg_min(math.degrees(lat_r), True)
    lo, oh = _deg_min(math.degrees(lon_r), False)
    tod = utc_s % 86400.0
    hh, mm, ss = int(tod // 3600), int(tod % 3600 // 60), tod % 60
    t = f"{hh:02d}{mm:02d}{ss:05.2f}"
    speed_kn = math.hypot(vel_ned_mps[0], vel_ned_mps[1]) / 0.514444
    course = math.degrees(math.atan2(vel_ned_mps[1], vel_ned_mps[0])) % 360.0
    gga = _nmea(f"GPGGA,{t},{la},{lh},{lo},{oh},4,12,0.8,{alt:.3f},M,47.0,M,,")
    rmc = _nmea(f"GPRMC,{t},A,{la},{lh},{lo},{oh},{speed_kn:.3f},{course:.2f},131226,,,D")
    return gga + rmc


class TestDirectGnss:
    """NMEA fixes stamped on the host clock are mapped onto the autopilot time base and fused."""

    def test_nmea_gps_with_mavlink_imu(self) -> None:
        """Estimates follow the trajectory; the fixes came from the pty, not from GPS_RAW_INT."""
        master, slave = os.openpty()
        dev = os.ttyname(slave)

        async def main() -> tuple[Peer, dict[str, int]]:
            svc, _log = await start_service([f"inputs.gps=nmea:{dev}:115200"])
            task = asyncio.create_task(svc.run())
            port = await wait_port(svc)
            fl = Flight()
            peer = await open_peer(port, Peer(flight=fl))
            stop = asyncio.Event()

            async def receiver() -> None:
                next_fix = time.monotonic()
                while not stop.is_set():
                    now = time.monotonic()
                    if now >= next_fix:
                        next_fix += 0.2
                        os.write(master, nmea_epoch(fl.pos(peer.now_us), fl.vel_ned_mps, time.time()))
                    await asyncio.sleep(0.01)

            rx_task = asyncio.create_task(receiver())
            # the GPS_RAW_INT the peer also sends is far away: if it were used, estimates would be off
            peer.flight = Flight(outage_us=(0, 1), gps_offset_after_m=(500.0, 0.0, 0.0))
            await fly(peer, 4.0, speed=1.0)
            stop.set()
            await rx_task
            svc.stop()
            assert await asyncio.wait_for(task, 3.0) == 0
            peer.close()
            return peer, dict(svc.core.counters)

        try:
            peer, counters = asyncio.run(main())
        finally:
            os.close(master)
            os.close(slave)
        vpe = peer.of_type("VISION_POSITION_ESTIMATE")
        assert len(vpe) > 60
        fl = Flight()
        imu = set(peer.imu_times)
        assert all(m.usec in imu for m in vpe)  # still stamped with the autopilot's IMU times
        last = vpe[-30:]
        err = [math.hypot(m.x - fl.pos(m.usec)[0], m.y - fl.pos(m.usec)[1]) for m in last]
        assert max(err) < 1.0, err
        assert counters.get("handler_error", 0) == 0
        assert vpe[0].usec > T0_US


class TestDirectImu:
    """An Xsens MTi on a pty (`--imu mti:PTY`) with GPS from the autopilot: IMU and AHRS mapped to its time."""

    def test_mti_imu_with_mavlink_gps(self) -> None:
        """Estimates are made on the MTi's samples, stamped on the autopilot clock, and follow the trajectory."""
        from estimator.types import AttitudeSample, ImuSample
        from sitl.emulators.mti import MtiEmulator

        fl = Flight()
        imu = [ImuSample(k * 10_000, np.array([0.0, 0.0, -9.80665]), np.zeros(3)) for k in range(800)]
        ahrs = [AttitudeSample(k * 40_000, fl.q()) for k in range(200)]
        emu = MtiEmulator(imu, ahrs)

        async def main() -> tuple[Peer, list[tuple[int, int]], dict[str, int]]:
            svc, _log = await start_service([f"inputs.imu=mti:{emu.path}:115200", "inputs.imu_rate_hz=50",
                                             "inputs.attitude_rate_hz=25"])
            task = asyncio.create_task(svc.run())
            port = await wait_port(svc)
            peer = await open_peer(port, Peer(flight=fl))
            peer.imu_off = True  # the autopilot's IMU is not used: the MTi is
            skew: list[tuple[int, int]] = []

            def on_rx(m: Any) -> None:
                if m.get_type() == "VISION_POSITION_ESTIMATE":
                    skew.append((m.usec, peer.now_us))

            peer.on_rx = on_rx
            emu.start()
            await fly(peer, 5.0, speed=1.0)
            svc.stop()
            assert await asyncio.wait_for(task, 3.0) == 0
            peer.close()
            return peer, skew, dict(svc.core.counters)

        try:
            peer, skew, counters = asyncio.run(main())
        finally:
            emu.close()
        vpe = peer.of_type("VISION_POSITION_ESTIMATE")
        assert len(vpe) > 50, counters
        assert all(b.usec > a.usec for a, b in itertools.pairwise(vpe))
        assert max(abs(u - now) for u, now in skew) < 200_000  # on the autopilot's clock, not the host's
        last = vpe[-10:]
        err = [math.hypot(m.x - fl.pos(m.usec)[0], m.y - fl.pos(m.usec)[1]) for m in last]
        assert max(err) < 1.5, err
        assert counters.get("handler_error", 0) == 0
        # the MTi was configured for the service's configured rates (its own increments DeltaQ 0x8030 and
        # DeltaV 0x4010 at the IMU rate, quaternion 0x2010), and the estimates above flew on those increments
        rates = dict(emu.items)
        assert rates[0x8030] == 50 and rates[0x4010] == 50 and rates[0x2010] == 25, emu.items
        assert 0x4020 not in rates and 0x8020 not in rates, emu.items
