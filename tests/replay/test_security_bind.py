"""Listening sockets bind to the configured address only (real sockets on the loopback interface).

Linux routes all of 127.0.0.0/8 to the loopback interface, so 127.0.0.2 is "another address of this
machine" on every test host: a socket bound to 127.0.0.1 must not receive what is sent to 127.0.0.2.
The machine's own non-loopback address, when it has one, is tried as well.
"""

from __future__ import annotations

import asyncio
import contextlib
import socket
from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.config import SCHEMA, build_config
from companion.service import Service, wait_until
from tests.replay.test_service_peer import NullLog, wait_port

pytestmark = [pytest.mark.e2e]


def other_addresses() -> list[str]:
    out = ["127.0.0.2"]
    with contextlib.suppress(OSError), socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.connect(("192.0.2.1", 9))  # no packet is sent: this only picks the outgoing interface
        addr = s.getsockname()[0]
        if not addr.startswith("127."):
            out.append(addr)
    return out


def heartbeat() -> bytes:
    mav = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
    buf: bytes = mav.heartbeat_encode(2, 3, 0, 0, 4).pack(mav)
    return buf


def test_udpin_and_tcpin_bind_to_the_configured_address() -> None:
    """udpin:127.0.0.1 and tcpin:127.0.0.1: getsockname() is 127.0.0.1; other addresses reach nothing."""

    async def main() -> dict[str, Any]:
        cfg = build_config(None, {"link.autopilot": "udpin:127.0.0.1:0", "link.gcs": "tcpin:127.0.0.1:0",
                                  "recorder.enabled": False})
        svc = Service(cfg, NullLog(), reset_counter_start=0)
        task = asyncio.create_task(svc.run())
        uport = await wait_port(svc)
        tport = await wait_port(svc, "gcs")
        res: dict[str, Any] = {"udp_addr": svc.links["autopilot"].local_addr,
                               "tcp_addrs": svc.links["gcs"].local_addr, "uport": uport, "tport": tport}
        udp = svc.links["autopilot"]
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            for addr in other_addresses():
                s.sendto(heartbeat(), (addr, uport))
            await asyncio.sleep(0.3)
            res["udp_rx_from_others"] = udp.rx_bytes
            s.sendto(heartbeat(), ("127.0.0.1", uport))  # the control: the configured address works
            res["udp_rx_control"] = await wait_until(lambda: udp.rx_bytes > 0, 2.0)
        res["tcp_other"] = {}
        for addr in other_addresses():
            try:
                _r, w = await asyncio.wait_for(asyncio.open_connection(addr, tport), 2.0)
            except (OSError, TimeoutError) as exc:
                res["tcp_other"][addr] = type(exc).__name__
            else:
                res["tcp_other"][addr] = "connected"
                w.close()
        _r, w = await asyncio.open_connection("127.0.0.1", tport)
        res["tcp_control"] = await wait_until(lambda: bool(svc.links["gcs"]._clients), 2.0)
        w.close()
        svc.stop()
        await asyncio.wait_for(task, 3.0)
        return res

    res = asyncio.run(main())
    assert res["udp_addr"] == ("127.0.0.1", res["uport"])
    assert res["tcp_addrs"] and all(a == ("127.0.0.1", res["tport"]) for a in res["tcp_addrs"])
    assert res["udp_rx_from_others"] == 0 and res["udp_rx_control"]
    assert res["tcp_other"] and all(v != "connected" for v in res["tcp_other"].values()), res["tcp_other"]
    assert res["tcp_control"]


def test_wildcard_listen_is_warned() -> None:
    """udpin:0.0.0.0 (the default autopilot link) is allowed but logged as listening on every interface."""
    log = NullLog()
    Service(build_config(None, {"link.autopilot": "udpin:0.0.0.0:0", "link.gcs": "tcpin:127.0.0.1:0",
                                "recorder.enabled": False}), log, reset_counter_start=0)
    warned = [(lvl, kw["link"]) for lvl, ev, kw in log.events if ev == "link_listens_on_all_interfaces"]
    assert warned == [("warning", "autopilot")]


def test_no_parameter_names_a_file() -> None:
    """Every MAVLink-tunable key is a number: no message can point the service at a path or a command."""
    tunable = [k for k in SCHEMA if k.param]
    assert tunable and all(k.type in (int, float) for k in tunable)
    assert not [k for k in tunable if k.section in ("recorder", "log", "link", "security", "inputs")
                and k.type is str]
