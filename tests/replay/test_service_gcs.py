"""Ground-station link over loopback UDP: routing both ways, the filtered GCS stream, per-link sequence
numbers and the parameter protocol, live."""

from __future__ import annotations

import asyncio
import time
from dataclasses import dataclass

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.config import KEYS, SCHEMA
from tests.replay.test_service_peer import (
    SPEED,
    T0_US,
    Gcs,
    Peer,
    fly,
    open_peer,
    sequence_gaps,
    start_service,
    wait_port,
)

pytestmark = [pytest.mark.e2e, pytest.mark.slow]

N_PARAMS = sum(1 for k in SCHEMA if k.param)
DEFAULT_DOP = float(KEYS["outage.dop_threshold"].default)  # whatever the schema ships


@dataclass
class Run:
    peer: Peer
    gcs: Gcs
    marks: dict[str, float]
    rate_before_hz: float
    rate_after_hz: float
    wall_s: float  # how long the GCS was connected


@pytest.fixture(scope="module")
def run() -> Run:
    async def main() -> Run:
        svc, _log = await start_service(gcs=True)
        task = asyncio.create_task(svc.run())
        port = await wait_port(svc)
        gport = await wait_port(svc, "gcs")
        gcs = Gcs()
        await asyncio.get_running_loop().create_datagram_endpoint(lambda: gcs, remote_addr=("127.0.0.1", gport))
        # the GCS is there before the autopilot: it would see the ACKs of the service's stream requests
        gcs.send(gcs.mav.heartbeat_encode(mav2.MAV_TYPE_GCS, mav2.MAV_AUTOPILOT_INVALID, 0, 0, 0))
        await asyncio.sleep(0.1)
        connected = time.monotonic()
        peer = await open_peer(port, Peer())
        marks: dict[str, float] = {}
        t = await fly(peer, 6.0, speed=SPEED)
        gcs.send(gcs.mav.heartbeat_encode(mav2.MAV_TYPE_GCS, mav2.MAV_AUTOPILOT_INVALID, 0, 0, 0))
        marks["list"] = time.monotonic()
        gcs.send(gcs.mav.param_request_list_encode(1, 197))
        t = await fly(peer, 2.0, speed=SPEED, start_us=t)
        marks["read"] = time.monotonic()
        gcs.send(gcs.mav.param_request_read_encode(1, 197, b"NAV_DOP_THRESH", -1))
        gcs.send(gcs.mav.param_request_read_encode(1, 197, b"", 0))
        t = await fly(peer, 2.0, speed=SPEED, start_us=t)
        marks["refuse"] = time.monotonic()
        gcs.send(gcs.mav.param_set_encode(1, 197, b"NAV_DOP_THRESH", 1000.0, mav2.MAV_PARAM_TYPE_REAL32))
        t = await fly(peer, 2.0, speed=SPEED, start_us=t)
        marks["cmd"] = time.monotonic()
        gcs.send(gcs.mav.command_long_encode(1, 1, mav2.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0))
        t_set = await fly(peer, 2.0, speed=SPEED, start_us=t)
        marks["set"] = time.monotonic()
        gcs.send(gcs.mav.param_set_encode(1, 197, b"NAV_OUT_RATE", 10.0, mav2.MAV_PARAM_TYPE_REAL32))
        t = await fly(peer, 6.0, speed=SPEED, start_us=t_set)
        await asyncio.sleep(0.1)
        wall_s = time.monotonic() - connected
        svc.stop()
        await asyncio.wait_for(task, 3.0)
        peer.close()
        gcs.transport.close()
        vpe = np.array([m.usec for m in peer.of_type("VISION_POSITION_ESTIMATE")]) * 1e-6
        before = vpe[(vpe > (T0_US * 1e-6 + 3)) & (vpe < t_set * 1e-6)]
        after = vpe[vpe > t_set * 1e-6 + 1.0]
        return Run(peer, gcs, marks, (len(before) - 1) / np.ptp(before), (len(after) - 1) / np.ptp(after), wall_s)

    return asyncio.run(main())


class TestParameters:
    """PARAM_REQUEST_LIST / READ / SET against the companion component."""

    def test_list_has_count_and_every_index(self, run: Run) -> None:
        """PARAM_REQUEST_LIST: one PARAM_VALUE per tunable, param_count = N, indices 0..N-1."""
        pv = run.gcs.of_type("PARAM_VALUE", run.marks["list"])
        pv = [m for m in pv if m.get_srcComponent() == 197]
        assert {m.param_count for m in pv} == {N_PARAMS}
        assert sorted({m.param_index for m in pv}) == list(range(N_PARAMS))
        ids = {m.param_id for m in pv}
        assert {"NAV_DOP_THRESH", "NAV_OUT_RATE", "NAV_LEVER_X", "NAV_GPS_TOUT"} <= ids

    def test_read_by_id_and_index(self, run: Run) -> None:
        """PARAM_REQUEST_READ by id (index -1) gives the value; by index 0 gives the first parameter."""
        pv = [m for m in run.gcs.of_type("PARAM_VALUE", run.marks["read"]) if m.get_srcComponent() == 197]
        dop = [m for m in pv if m.param_id == "NAV_DOP_THRESH"]
        assert dop and dop[0].param_value == pytest.approx(DEFAULT_DOP)
        assert any(m.param_index == 0 for m in pv)

    def test_out_of_range_set_refused(self, run: Run) -> None:
        """PARAM_SET out of range: PARAM_VALUE with the old value and a STATUSTEXT saying why."""
        since = run.marks["refuse"]
        pv = [m for m in run.gcs.of_type("PARAM_VALUE", since) if m.param_id == "NAV_DOP_THRESH"]
        assert pv and pv[0].param_value == pytest.approx(DEFAULT_DOP)
        texts = [m.text for m in run.gcs.of_type("STATUSTEXT", since)]
        assert any("NAV_DOP_THRESH" in t and "1000" in t for t in texts)

    def test_set_takes_effect_live(self, run: Run) -> None:
        """PARAM_SET NAV_OUT_RATE=10: confirmed by PARAM_VALUE, estimates drop from 30 to 10 Hz."""
        pv = [m for m in run.gcs.of_type("PARAM_VALUE", run.marks["set"]) if m.param_id == "NAV_OUT_RATE"]
        assert pv and pv[0].param_value == pytest.approx(10.0)
        assert run.rate_before_hz == pytest.approx(30.0, abs=1.5)
        assert run.rate_after_hz == pytest.approx(10.0, abs=1.0)
        assert any(m.param_id == "NAV_OUT_RATE" for m in run.peer.of_type("PARAM_VALUE"))  # broadcast


class TestRouting:
    """Traffic is routed both ways between GCS and autopilot, never echoed to its origin."""

    def test_autopilot_traffic_reaches_gcs(self, run: Run) -> None:
        """The autopilot's HEARTBEAT and GPS_RAW_INT reach the GCS at their own rate, from 1/1."""
        hb = [m for m in run.gcs.of_type("HEARTBEAT") if m.get_srcComponent() == 1]
        gps = [m for m in run.gcs.of_type("GPS_RAW_INT") if (m.get_srcSystem(), m.get_srcComponent()) == (1, 1)]
        # the peer sends 10 GPS_RAW_INT and 1 HEARTBEAT per second of sensor time, SPEED x wall time
        assert len(gps) >= 0.9 * 10 * SPEED * (run.wall_s - 0.5)
        assert len(hb) >= 0.9 * SPEED * (run.wall_s - 0.5)

    def test_high_rate_sensor_streams_limited(self, run: Run) -> None:
        """The 100 Hz HIGHRES_IMU and 25 Hz ATTITUDE_QUATERNION the service asked for reach the GCS at 1 Hz
        (link.gcs_forward_hz default), not at the rate they arrive."""
        for kind in ("HIGHRES_IMU", "ATTITUDE_QUATERNION"):
            n = len([m for m in run.gcs.of_type(kind) if m.get_srcComponent() == 1])
            assert 0.8 * (run.wall_s - 1) <= n <= run.wall_s + 1, (kind, n, run.wall_s)

    def test_messages_for_the_service_not_forwarded(self, run: Run) -> None:
        """The autopilot's COMMAND_ACKs to the service's own stream requests (target 1/197) stay with it."""
        to_us = [m for m in run.peer.commands if m.command == mav2.MAV_CMD_SET_MESSAGE_INTERVAL]
        assert to_us  # the requests were made (and acknowledged by the peer to 1/197) while the GCS listened
        acks = run.gcs.of_type("COMMAND_ACK")
        assert not [a for a in acks if (a.target_system, a.target_component) == (1, 197)]

    def test_no_sequence_gaps(self, run: Run) -> None:
        """Each receiver sees gap-free sequences: the service's on both links (one counter per link), and the
        autopilot's on the GCS link although most of its messages were filtered out (closed up)."""
        on_gcs = sequence_gaps([m for _, m in run.gcs.received])
        on_ap = sequence_gaps([m for _, m in run.peer.received])
        assert on_gcs[(1, 197)] == 0 and on_gcs[(1, 1)] == 0, on_gcs
        assert on_ap[(1, 197)] == 0, on_ap
        assert len([m for _, m in run.gcs.received if m.get_srcComponent() == 1]) > 200  # counted over many

    def test_gcs_traffic_reaches_autopilot(self, run: Run) -> None:
        """The GCS HEARTBEAT and its COMMAND_LONG for the autopilot arrive there; the ACK comes back."""
        assert any(m.get_srcSystem() == 255 for m in run.peer.of_type("HEARTBEAT"))
        cmds = [m for m in run.peer.commands if m.get_srcSystem() == 255]
        assert cmds and cmds[0].command == mav2.MAV_CMD_REQUEST_MESSAGE
        acks = [m for m in run.gcs.of_type("COMMAND_ACK", run.marks["cmd"]) if m.get_srcComponent() == 1]
        assert any(m.command == mav2.MAV_CMD_REQUEST_MESSAGE for m in acks)

    def test_no_echo(self, run: Run) -> None:
        """Nothing comes back to the link it came from; requests addressed to us are not forwarded."""
        assert not [m for _, m in run.gcs.received if m.get_srcSystem() == 255]
        assert not [m for _, m in run.peer.received if (m.get_srcSystem(), m.get_srcComponent()) == (1, 1)]
        assert not run.peer.of_type("PARAM_REQUEST_LIST")

    def test_service_appears_on_gcs(self, run: Run) -> None:
        """The companion is its own component on the GCS link: HEARTBEAT and STATUSTEXT from 1/197."""
        hb = [m for m in run.gcs.of_type("HEARTBEAT") if m.get_srcComponent() == 197]
        assert hb and hb[0].type == mav2.MAV_TYPE_ONBOARD_CONTROLLER
        assert any(m.get_srcComponent() == 197 for m in run.gcs.of_type("STATUSTEXT"))
