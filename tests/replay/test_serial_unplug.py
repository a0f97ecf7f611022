"""A serial GNSS receiver unplugged and plugged back while the service flies (issues 5 and 9).

The real service (in-process, real loopback UDP to a pymavlink autopilot peer for the IMU) reads an NMEA
receiver emulated on a pseudo-terminal through pyserial. Pulling the cable (the pty closed and its name
removed) must be seen as a GNSS outage while the estimates continue on the autopilot's IMU; plugging it
back must reopen the device and return to trusted GNSS, and the service never exits.
"""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from estimator.types import FixType, GnssGeodetic
from sitl.emulators.nmea import NmeaEmulator
from tests.replay.test_service_peer import ORIGIN, T0_US, Flight, Peer, fly, open_peer, start_service, wait_port

pytestmark = [pytest.mark.e2e, pytest.mark.slow]


def _fixes(seconds: float) -> list[GnssGeodetic]:
    """A hovering vehicle's 5 Hz fixes at the origin (a stationary flight needs no time alignment)."""
    lat, lon = np.degrees(ORIGIN.lat_rad), np.degrees(ORIGIN.lon_rad)
    return [GnssGeodetic(T0_US + k * 200_000, float(lat), float(lon), ORIGIN.alt_m, np.zeros(3), FixType.FIX_3D,
                         hdop=0.9, vdop=1.3, h_acc_m=1.0, v_acc_m=1.5, num_sats=12)
            for k in range(int(seconds * 5))]


def test_gnss_unplugged_is_an_outage_and_replug_recovers() -> None:
    """Unplug: outage announced, estimates continue; replug: device reopened, GNSS trusted again."""
    emu = NmeaEmulator(_fixes(40.0))

    async def main() -> tuple[Peer, dict[str, int], list[int], int]:
        svc, _log = await start_service([f"inputs.gps=nmea:{emu.path}:115200", "outage.recover_s=2"])
        task = asyncio.create_task(svc.run())
        port = await wait_port(svc)
        peer = await open_peer(port, Peer(flight=Flight(vel_ned_mps=(0.0, 0.0, 0.0), yaw_rad=0.0)))
        emu.start()
        counts = []
        # GIVEN a service fusing the serial receiver
        t = await fly(peer, 8.0, speed=1.0)
        counts.append(len(peer.of_type("VISION_POSITION_ESTIMATE")))
        # WHEN the receiver is unplugged for 4 s
        emu.unplug()
        t = await fly(peer, 4.0, speed=1.0, start_us=t)
        counts.append(len(peer.of_type("VISION_POSITION_ESTIMATE")))
        # AND plugged back
        emu.replug()
        await fly(peer, 10.0, speed=1.0, start_us=t)
        counts.append(len(peer.of_type("VISION_POSITION_ESTIMATE")))
        svc.stop()
        code = await asyncio.wait_for(task, 5.0)
        peer.close()
        return peer, dict(svc.core.counters) | {f"src_{k}": v for s in svc.sources for k, v in s.counters.items()
                                                  if isinstance(v, int)}, counts, code

    try:
        peer, counters, counts, code = asyncio.run(main())
    finally:
        emu.close()
    texts = peer.texts()
    # THEN the outage was announced from the silence, the estimates kept flowing through it,
    outage = [t for t in texts if "GNSS outage" in t]
    assert outage and any("no GPS fix" in t for t in outage), texts
    assert counts[1] - counts[0] > 4.0 * 25  # ~30 Hz while the receiver was gone
    # the device was reopened and GNSS trusted again, and the service exited cleanly
    after = texts[texts.index(outage[0]):]
    assert any("GNSS trusted again" in t or "GNSS back" in t for t in after), texts
    assert counts[2] - counts[1] > 8.0 * 25
    assert code == 0
    assert emu.stats["unplugs"] == 1
    assert counters["src_opens"] >= 2, counters  # the first open and the reopen after the replug
