"""`companion run` as a real process: no config file, SIGTERM within 2 s, a .tlog pymavlink reads (in
$STATE_DIRECTORY, as under systemd), sd_notify."""

from __future__ import annotations

import asyncio
import os
import signal
import socket
import subprocess
import time
from pathlib import Path

import pytest
from pymavlink import mavutil

from companion.clitools import entry_point
from companion.recorder import Recorder
from sitl.replay import free_udp_port
from tests.replay.test_service_peer import SPEED, Peer, fly, open_peer

pytestmark = [pytest.mark.e2e]




class TestProcess:
    """The service as systemd runs it: started bare, fed over UDP, stopped with SIGTERM."""

    def test_sigterm_clean_exit_and_tlog(self, tmp_path: Path) -> None:
        """SIGTERM: exit 0 within 2 s; the .tlog holds messages in and out; READY/WATCHDOG were notified."""
        port = free_udp_port()
        notify_path = str(tmp_path / "notify.sock")
        nsock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        nsock.bind(notify_path)
        nsock.setblocking(False)
        rec = tmp_path / "rec"  # as systemd's StateDirectory=: the default recorder.folder = auto finds it
        rec.mkdir()
        cwd = tmp_path / "cwd"
        cwd.mkdir()
        env = dict(os.environ, NOTIFY_SOCKET=notify_path, COMPANION_LOG_FORMAT="json", STATE_DIRECTORY=str(rec))
        logf = (tmp_path / "service.log").open("wb")
        proc = subprocess.Popen(
            [*entry_point("companion"), "run", "--autopilot", f"udpin:127.0.0.1:{port}"],
            stdout=logf, stderr=subprocess.STDOUT, env=env, cwd=cwd,
        )
        try:
            peer = Peer()

            async def main() -> None:
                await open_peer(port, peer)
                deadline = time.monotonic() + 30.0
                while not peer.of_type("HEARTBEAT"):  # until the process listens and answers
                    assert time.monotonic() < deadline, "no answer from the service"
                    peer.heartbeat()
                    await asyncio.sleep(0.1)
                await fly(peer, 4.0, speed=SPEED)
                await asyncio.sleep(0.3)
                peer.close()

            asyncio.run(main())
            assert len(peer.of_type("VISION_POSITION_ESTIMATE")) > 50
            t0 = time.monotonic()
            proc.send_signal(signal.SIGTERM)
            code = proc.wait(timeout=10)
            elapsed = time.monotonic() - t0
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            logf.close()
        notes = b""
        while True:
            try:
                notes += nsock.recv(4096) + b"\n"
            except BlockingIOError:
                break
        nsock.close()
        assert code == 0
        assert elapsed < 2.0
        assert b"READY=1" in notes and b"WATCHDOG=1" in notes and b"STOPPING=1" in notes
        tlogs = sorted(rec.glob("*.tlog"))
        assert tlogs and (rec / ".reset_counter").is_file()
        assert list(cwd.iterdir()) == []  # nothing in the folder it was started from
        log = mavutil.mavlink_connection(str(tlogs[0]))
        kinds: dict[str, int] = {}
        stamps = []
        while True:
            m = log.recv_msg()
            if m is None:
                break
            kinds[m.get_type()] = kinds.get(m.get_type(), 0) + 1
            stamps.append(m._timestamp)
        log.close()
        assert kinds.get("HIGHRES_IMU", 0) > 300  # in
        assert kinds.get("VISION_POSITION_ESTIMATE", 0) > 50  # out
        assert kinds.get("COMMAND_LONG", 0) > 0
        assert abs(stamps[-1] - time.time()) < 60.0  # receive/send times (UNIX s)


class TestRecorder:
    """The flight recorder rotates by size and keeps every packet readable."""

    def test_rotation(self, tmp_path: Path) -> None:
        """Packets beyond max_bytes go to a new file; pymavlink reads all of them back."""
        from pymavlink.dialects.v20 import ardupilotmega as mav2

        mav = mav2.MAVLink(None, srcSystem=1, srcComponent=197)
        r = Recorder(tmp_path, max_bytes=2048, max_files=0)
        n = 200
        for i in range(n):
            r.write(mav.named_value_float_encode(i, b"X", float(i)).pack(mav))
        r.close()
        files = sorted(tmp_path.glob("*.tlog"))
        assert len(files) > 2
        assert all(f.stat().st_size <= 2048 + 64 for f in files)
        values = []
        for f in files:
            c = mavutil.mavlink_connection(str(f))
            while (m := c.recv_msg()) is not None:
                values.append(m.value)
            c.close()
        assert values == [float(i) for i in range(n)]
