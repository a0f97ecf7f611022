"""MAVLink FTP to the companion, with pymavlink's own FTP client (pymavlink.mavftp.MAVFTP) on the GCS link.

The client is blocking (a mavutil connection), so it runs in a thread while the service and the autopilot
peer run on the event loop; everything is real UDP on 127.0.0.1.
"""

from __future__ import annotations

import asyncio
import contextlib
import io
import logging
import time
from typing import Any

import pytest
from pymavlink import mavutil
from pymavlink.mavftp import MAVFTP, FtpError

from companion.service import wait_until
from tests.replay.test_service_peer import SPEED, Peer, fly, open_peer, start_service, wait_port

pytestmark = [pytest.mark.e2e, pytest.mark.slow]

REPLY_WITHIN_S = 2.0


def _ftp_session(gport: int) -> dict[str, Any]:
    """What a ground station gets asking the companion (1/197) for the parameter file, a directory listing
    and a file, as MAVProxy and QGroundControl do before PARAM_REQUEST_LIST."""
    conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{gport}", source_system=255, source_component=190)
    out: dict[str, Any] = {}
    try:
        conn.mav.heartbeat_send(6, 8, 0, 0, 0)  # MAV_TYPE_GCS: the service learns where to answer
        conn.wait_heartbeat(timeout=5)
        arrived: list[float] = []  # when each FTP reply reached the client (it then waits for link silence)
        recv_match = conn.recv_match

        def timed_recv_match(*args: Any, **kwargs: Any) -> Any:
            m = recv_match(*args, **kwargs)
            if m is not None and m.get_type() == "FILE_TRANSFER_PROTOCOL":
                arrived.append(time.monotonic())
            return m

        conn.recv_match = timed_recv_match
        ftp = MAVFTP(conn, target_system=1, target_component=197)
        for what in ("get", "list"):
            t0 = time.monotonic()
            if what == "get":
                ftp.cmd_get(["@PARAM/param.pck?withdefaults=1", "-"])
                ret = ftp.process_ftp_reply("OpenFileRO", timeout=5)
            else:
                ret = ftp.cmd_list(["/"])
            replies = [t - t0 for t in arrived if t >= t0]
            out[what] = (ret.error_code, replies[0] if replies else float("inf"))
    finally:
        conn.close()
    return out


def test_ftp_answered_at_once_with_the_right_nak() -> None:
    """OpenFileRO of the parameter file: NAK FileNotFound at once (not after the client's time-out); a
    directory listing the same; the requests are neither forwarded to the autopilot nor a handler error."""

    async def main() -> tuple[dict[str, Any], Any, Peer]:
        svc, _log = await start_service(gcs=True)
        task = asyncio.create_task(svc.run())
        peer = await open_peer(await wait_port(svc), Peer())
        gport = await wait_port(svc, "gcs")
        flying = asyncio.create_task(fly(peer, 60.0, speed=SPEED))
        await wait_until(lambda: svc.core.ap_sysid == 1, 5.0)
        try:
            with contextlib.redirect_stdout(io.StringIO()):  # MAVFTP prints its own progress
                logging.disable(logging.CRITICAL)
                try:
                    res = await asyncio.wait_for(asyncio.to_thread(_ftp_session, gport), 20.0)
                finally:
                    logging.disable(logging.NOTSET)
        finally:
            flying.cancel()
            svc.stop()
            await asyncio.wait_for(task, 5.0)
            peer.close()
        return res, svc.core.counters, peer

    res, counters, peer = asyncio.run(main())
    # the reply arrives in 8-20 ms on an idle machine; the clients give up on a silent server after 10 s
    # (MAVProxy) or three 1 s retries (pymavlink): 2 s is well before either and leaves room for a loaded one
    for what in ("get", "list"):
        code, took_s = res[what]
        assert code == FtpError.FileNotFound and took_s < REPLY_WITHIN_S, res
    assert counters["ftp_answered"] >= 2 and counters["handler_error"] == 0
    assert not peer.of_type("FILE_TRANSFER_PROTOCOL")
