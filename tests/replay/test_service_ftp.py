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
from pymavlink.mavftp import FtpError

from companion.service import wait_until
from tests.replay.test_service_peer import SPEED, Peer, fly, open_peer, start_service, wait_port

pytestmark = [pytest.mark.e2e, pytest.mark.slow]

REPLY_WITHIN_S = 2.0


def _ftp_session(gport: int) -> dict[str, Any]:
    """What a ground station gets asking the companion (1/197) for the parameter file and a directory
    listing, as MAVProxy and QGroundControl do before PARAM_REQUEST_LIST: FILE_TRANSFER_PROTOCOL requests
    laid out as pymavlink's MAVFTP lays them out (its FTP_OP), sent with pymavlink's encoder, the replies
    parsed from the wire. (MAVFTP's own client loop keeps a terminate-session handshake pending between
    operations, which made the reply times it reports depend on its idle detection, not on the service.)"""
    from pymavlink.mavftp import FTP_OP, OP_ListDirectory, OP_Nack, OP_OpenFileRO

    conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{gport}", source_system=255, source_component=190)
    out: dict[str, Any] = {}
    try:
        conn.mav.heartbeat_send(6, 8, 0, 0, 0)  # MAV_TYPE_GCS: the service learns where to answer
        conn.wait_heartbeat(timeout=5)
        for seq, (what, opcode, path) in enumerate((("get", OP_OpenFileRO, "@PARAM/param.pck?withdefaults=1"),
                                                     ("list", OP_ListDirectory, "/"))):
            data = bytearray(path, "ascii")
            op = FTP_OP(seq, 0, opcode, len(data), 0, 0, 0, data)
            t0 = time.monotonic()
            packed = bytearray(op.pack())
            conn.mav.file_transfer_protocol_send(0, 1, 197, list(packed + bytes(251 - len(packed))))
            got: tuple[Any, float] = (FtpError.Fail, float("inf"))
            while time.monotonic() - t0 < 5.0:
                m = conn.recv_match(type="FILE_TRANSFER_PROTOCOL", blocking=True, timeout=0.2)
                if m is None:
                    continue
                payload = bytes(m.payload)
                reply_seq = payload[0] | payload[1] << 8
                if reply_seq == seq + 1 and payload[5] == opcode:
                    code = FtpError(payload[12]) if payload[3] == OP_Nack else FtpError.Success
                    got = (code, time.monotonic() - t0)
                    break
            out[what] = got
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
