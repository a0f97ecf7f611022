"""security.param_sysids decided by link and system id (issue 17): every spoof from every link, live.

One service per policy, an autopilot peer streaming on the autopilot link, and senders with chosen
(sysid, compid) on both links: on the GCS link real ground-station sockets, on the autopilot link the
autopilot's own socket with other identities in the header (what a router there would pass on). Each
sender tries a PARAM_SET (its own parameter and value) and a COMMAND_LONG to the companion; the test
reads the value in effect, the COMMAND_ACK, the log line (sender and link) and the STATUSTEXT.
"""

from __future__ import annotations

import asyncio
import time
from dataclasses import dataclass
from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.config import PARAM_KEYS
from companion.service import wait_until
from tests.replay.test_service_peer import SPEED, Gcs, Peer, fly, open_peer, start_service, wait_port

pytestmark = [pytest.mark.e2e, pytest.mark.slow]

REAL32 = mav2.MAV_PARAM_TYPE_REAL32
# (link, sysid, compid, parameter it tries, value): one parameter per sender so each outcome is its own
SENDERS = [
    ("gcs", 255, 190, "NAV_JUMP_S", 9.0),  # a ground station
    ("gcs", 1, 1, "NAV_DOP_THRESH", 11.0),  # the bypass: MAVProxy `set source_system 1`
    ("gcs", 1, 191, "NAV_RECOVER_S", 7.0),  # claims to be an onboard component
    ("gcs", 42, 190, "NAV_GATE_FAILS", 7.0),  # an id not in the list
    ("autopilot", 1, 1, "NAV_GPS_TOUT", 2.0),  # the autopilot itself
    ("autopilot", 1, 191, "NAV_SRC_GUARD", 4.0),  # another onboard component
    ("autopilot", 255, 190, "NAV_MAX_HACC", 12.0),  # a GCS routed through the autopilot
]
# who may, per policy
ALLOWED = {
    "vehicle": {("autopilot", 1, 1), ("autopilot", 1, 191)},
    "255,vehicle": {("gcs", 255, 190), ("autopilot", 1, 1), ("autopilot", 1, 191)},
    "255": {("gcs", 255, 190)},
    "1,255": {("gcs", 255, 190)},  # a number equal to the vehicle's id does not make the GCS link onboard
}


@dataclass
class Outcome:
    value: float  # the parameter in effect afterwards
    ack: int | None  # COMMAND_ACK result the sender got (None: none reached it)
    logged: list[dict[str, Any]]  # the service's log lines naming this sender
    texts: str  # every STATUSTEXT the service sent (to both links) during this sender's turn


async def _try_all(policy: str) -> dict[tuple[str, int, int], Outcome]:
    svc, log = await start_service([f"security.param_sysids={policy}"], gcs=True)
    task = asyncio.create_task(svc.run())
    loop = asyncio.get_running_loop()
    peer = await open_peer(await wait_port(svc), Peer())
    gport = await wait_port(svc, "gcs")
    flying = asyncio.create_task(fly(peer, 120.0, speed=SPEED))
    await wait_until(lambda: svc.core.ap_sysid == 1, 5.0)
    out: dict[tuple[str, int, int], Outcome] = {}
    try:
        for link, sysid, compid, name, value in SENDERS:
            mav = mav2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
            gcs = None
            if link == "gcs":
                gcs = station = Gcs(sysid, compid=compid)
                await loop.create_datagram_endpoint(lambda: station, remote_addr=("127.0.0.1", gport))  # noqa: B023
                send = gcs.send
            else:
                def send(msg: Any, mav: Any = mav) -> bytes:
                    buf: bytes = msg.pack(mav)
                    mav.seq = (mav.seq + 1) % 256
                    peer.send_raw(buf)
                    return buf
            since = time.monotonic()
            n_log = len(log.events)
            send(mav.param_set_encode(1, 197, name.encode(), value, REAL32))
            send(mav.command_long_encode(1, 197, mav2.MAV_CMD_REQUEST_MESSAGE, 0, 0, 0, 0, 0, 0, 0, 0))
            def acks(who: tuple[int, int] = (sysid, compid), g: Gcs | None = gcs, t0: float = since) -> list[Any]:
                got = g.received if g is not None else peer.received
                return [m for t, m in got if t >= t0 and m.get_type() == "COMMAND_ACK"
                        and (m.target_system, m.target_component) == who]

            await wait_until(lambda: bool(acks()), 3.0)
            await asyncio.sleep(0.2)  # the STATUSTEXTs of this turn (they go to the autopilot link too)
            mine = [kw for _lvl, _ev, kw in log.events[n_log:]
                    if kw.get("sysid") == sysid and kw.get("compid") == compid and kw.get("link") == link]
            out[(link, sysid, compid)] = Outcome(
                float(svc.core.cfg[PARAM_KEYS[name].path]), acks()[0].result if acks() else None, mine,
                "".join(m.text for t, m in peer.received if t >= since and m.get_type() == "STATUSTEXT"))
            if gcs is not None:
                gcs.transport.close()
    finally:
        flying.cancel()
        svc.stop()
        await asyncio.wait_for(task, 5.0)
        peer.close()
    return out


@pytest.fixture(scope="module", params=sorted(ALLOWED))
def tried(request: pytest.FixtureRequest) -> tuple[str, dict[tuple[str, int, int], Outcome]]:
    return request.param, asyncio.run(_try_all(request.param))


class TestEverySpoofFromEveryLink:
    """Only the senders the policy names change a parameter or command the companion; each decision is
    logged with sender and link and said in a STATUSTEXT."""

    @pytest.mark.parametrize(("link", "sysid", "compid", "name", "value"), SENDERS)
    def test_decision(self, tried: tuple[str, dict[tuple[str, int, int], Outcome]], link: str, sysid: int,
                      compid: int, name: str, value: float) -> None:
        policy, outcomes = tried
        o = outcomes[(link, sysid, compid)]
        default = float(PARAM_KEYS[name].default)
        if (link, sysid, compid) in ALLOWED[policy]:
            assert o.value == pytest.approx(value)
            assert o.ack == mav2.MAV_RESULT_ACCEPTED
            assert f"Nav: {name} set to {value:g} by {sysid}/{compid} ({link})" in o.texts
            assert any(kw.get("param") == name and kw.get("value") == pytest.approx(value) for kw in o.logged)
        else:
            assert o.value == pytest.approx(default), f"{policy}: {link} {sysid}/{compid} changed {name}"
            assert o.ack == mav2.MAV_RESULT_DENIED
            assert f"Nav: {name}: refused, " in o.texts, o.texts
            assert any(kw.get("what") == name and kw.get("why") for kw in o.logged), o.logged
            if link == "gcs" and sysid == 1:
                assert "the vehicle's own sysid 1 is not accepted from the gcs link" in o.texts
