"""The systemd notify contract (companion/notify.py's docstring), against the real service.

- ``companion run`` as a process with a ``NOTIFY_SOCKET`` this test owns (AF_UNIX datagram socket bound in
  tmp_path) and ``WATCHDOG_USEC`` set, flown by the pymavlink autopilot of test_service_peer over loopback
  UDP through a GNSS outage: READY=1 once (with the UDP link bound), STATUS= for each mode, WATCHDOG=1 at
  least every WatchdogSec/2 throughout, STOPPING=1 on SIGTERM.
- Without ``NOTIFY_SOCKET`` the process opens no datagram AF_UNIX socket and runs normally.
- The stall: the real service in-process whose processing task stops consuming (its queue's get_batch
  never returns) while the event loop, the links and the ticker live: WATCHDOG=1 stops, HEARTBEAT does not.
"""

from __future__ import annotations

import asyncio
import errno
import itertools
import os
import re
import signal
import socket
import subprocess
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from companion.clitools import entry_point
from companion.notify import Notifier
from sitl.replay import free_udp_port
from tests.replay.test_service_peer import T0_US, Flight, Peer, fly, open_peer, start_service, wait_port

WATCHDOG_USEC = 3_000_000  # WatchdogSec=3: WATCHDOG=1 must come at least every 1.5 s
SPEED = 4.0




def _udp_port_taken(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError as exc:
            return exc.errno == errno.EADDRINUSE
    return False


class NotifyListener:
    """The systemd side: a datagram socket; every notification kept with its arrival time (monotonic)."""

    def __init__(self, address: str | bytes, udp_port: int | None = None) -> None:
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(address)
        self.sock.settimeout(0.05)
        self.notes: list[tuple[float, str]] = []
        self.port_bound_at_ready: bool | None = None
        self._port = udp_port
        self._stop = False
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop:
            try:
                data = self.sock.recv(4096)
            except TimeoutError:
                continue
            except OSError:
                return
            now = time.monotonic()
            for line in data.decode().split("\n"):
                if line == "READY=1" and self._port is not None and self.port_bound_at_ready is None:
                    self.port_bound_at_ready = _udp_port_taken(self._port)
                self.notes.append((now, line))

    def close(self) -> None:
        self._stop = True
        self._thread.join(2.0)
        self.sock.close()

    def times(self, field: str) -> list[float]:
        return [t for t, line in self.notes if line == field]

    def statuses(self) -> list[str]:
        return [line[len("STATUS="):] for _, line in self.notes if line.startswith("STATUS=")]

    def wait_for(self, field: str, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.times(field):
                return True
            time.sleep(0.02)
        return False


def _max_gap(times: list[float], start: float, end: float) -> float:
    pts = [start, *[t for t in times if start <= t <= end], end]
    return max(b - a for a, b in itertools.pairwise(pts))


@pytest.fixture(scope="module")
def flight(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    tmp = tmp_path_factory.mktemp("notify")
    port = free_udp_port()
    listener = NotifyListener(str(tmp / "notify.sock"), udp_port=port)
    env = dict(os.environ, NOTIFY_SOCKET=str(tmp / "notify.sock"), WATCHDOG_USEC=str(WATCHDOG_USEC),
               COMPANION_LOG_FORMAT="json")
    env.pop("WATCHDOG_PID", None)
    logf = (tmp / "service.log").open("wb")
    proc = subprocess.Popen(
        [*entry_point("companion"), "run", "--autopilot", f"udpin:127.0.0.1:{port}", "--record-dir", str(tmp / "rec"),
         "--set", "outage.recover_s=2", "--set", "ekf_source.guard_s=1"],
        stdout=logf, stderr=subprocess.STDOUT, env=env,
    )
    out: dict[str, Any] = {"listener": listener}
    try:
        assert listener.wait_for("READY=1", 30.0), "no READY=1 within 30 s"
        out["ready_s"] = listener.times("READY=1")[0]
        time.sleep(1.2)  # no autopilot yet: the watchdog is fed (no estimation work), status says so
        # no GPS origin from this autopilot: the service waits frames.origin_wait_s (aligning), then sets it
        peer = Peer(flight=Flight(outage_us=(T0_US + 8_000_000, T0_US + 13_000_000)), origin=None)

        async def main() -> None:
            await open_peer(port, peer)
            await fly(peer, 22.0, speed=SPEED)
            peer.close()

        asyncio.run(main())
        out["peer_end_s"] = time.monotonic()
        out["estimates"] = len(peer.of_type("VISION_POSITION_ESTIMATE"))
        time.sleep(1.5)  # the autopilot gone: IMU stopped, the watchdog fed again from the ticker
        out["sigterm_s"] = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        out["exit"] = proc.wait(timeout=10)
        time.sleep(0.1)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        logf.close()
        listener.close()
    return out


@pytest.mark.e2e
@pytest.mark.slow
class TestNotifyProcess:
    """`companion run` as systemd starts it (Type=notify, WatchdogSec=)."""

    def test_ready_once_after_links_open(self, flight: dict[str, Any]) -> None:
        """READY=1 exactly once, when the autopilot's UDP port is already bound by the service."""
        lst = flight["listener"]
        assert len(lst.times("READY=1")) == 1
        assert lst.port_bound_at_ready is True
        i = [line for _, line in lst.notes].index("READY=1")
        assert lst.notes[i + 1] == (lst.notes[i][0], "STATUS=waiting for autopilot")  # the same datagram
        before = [line for _, line in lst.notes[:i] if line.startswith("STATUS=")]
        assert set(before) <= {"STATUS=link autopilot not open, retrying"}  # while the link was being opened

    def test_status_says_the_mode(self, flight: dict[str, Any]) -> None:
        """waiting -> aligning -> normal -> GNSS outage, dead reckoning for N s (N counting) -> recovering -> normal."""
        st = flight["listener"].statuses()

        def first(pred: Any, after: int = 0) -> int:
            return next(i for i in range(after, len(st)) if pred(st[i]))

        i_wait = first(lambda s: s == "waiting for autopilot")
        i_align = first(lambda s: s.startswith("aligning:"), i_wait)
        i_norm = first(lambda s: s.startswith("normal:"), i_align)
        i_out = first(lambda s: s.startswith("GNSS outage, dead reckoning for "), i_norm)
        i_rec = first(lambda s: s.startswith("GNSS recovering"), i_out)
        first(lambda s: s.startswith("normal:"), i_rec)
        assert "aligning: waiting for the GPS origin" in st
        pat = re.compile(r"GNSS outage, dead reckoning for (\d+) s")
        dr = [int(m.group(1)) for s in st[i_out:i_rec] if (m := pat.fullmatch(s))]
        assert dr == sorted(dr) and dr[0] <= 1 and dr[-1] >= 3, dr  # 5 s of jamming, counted in sensor seconds
        assert "IMU stream stopped, no estimates" in st[i_rec:]  # after the autopilot went away

    def test_watchdog_at_least_every_half_watchdogsec(self, flight: dict[str, Any]) -> None:
        """WATCHDOG=1 from READY to SIGTERM, never more than WatchdogSec/2 apart (idle, flying, IMU gone)."""
        lst = flight["listener"]
        wd = lst.times("WATCHDOG=1")
        gap = _max_gap(wd, flight["ready_s"], flight["sigterm_s"])
        assert gap <= WATCHDOG_USEC / 2e6, f"longest WATCHDOG=1 interval {gap:.2f} s"
        # rate-limited to one per 0.5 s: not a flood either
        assert len(wd) <= (flight["sigterm_s"] - flight["ready_s"]) / 0.45 + 2
        assert flight["estimates"] > 100

    def test_stopping_on_sigterm(self, flight: dict[str, Any]) -> None:
        """STOPPING=1 after SIGTERM, the last notification; exit code 0."""
        lst = flight["listener"]
        assert flight["exit"] == 0
        stop = lst.times("STOPPING=1")
        assert len(stop) == 1 and stop[0] >= flight["sigterm_s"]
        assert lst.notes[-1][1] == "STOPPING=1"


def _unix_dgram_inodes() -> set[str]:
    inodes = set()
    for line in Path("/proc/net/unix").read_text().splitlines()[1:]:
        parts = line.split()
        if len(parts) >= 7 and parts[4] == "0002":  # SOCK_DGRAM
            inodes.add(parts[6])
    return inodes


@pytest.mark.e2e
@pytest.mark.slow
class TestNoNotifySocket:
    """Not under systemd: nothing is sent, no socket made, the service runs as usual."""

    def test_process_without_notify_socket(self, tmp_path: Path) -> None:
        """No NOTIFY_SOCKET: no AF_UNIX datagram socket among the process's descriptors; estimates flow; exit 0."""
        port = free_udp_port()
        env = {k: v for k, v in os.environ.items() if k not in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID")}
        logf = (tmp_path / "service.log").open("wb")
        proc = subprocess.Popen(
            [*entry_point("companion"), "run", "--autopilot", f"udpin:127.0.0.1:{port}", "--no-record"],
            stdout=logf, stderr=subprocess.STDOUT, env=env,
        )
        try:
            peer = Peer()

            async def main() -> None:
                await open_peer(port, peer)
                deadline = time.monotonic() + 30.0
                while not peer.of_type("HEARTBEAT"):
                    assert time.monotonic() < deadline, "no answer from the service"
                    peer.heartbeat()
                    await asyncio.sleep(0.1)
                await fly(peer, 6.0, speed=SPEED)
                peer.close()

            asyncio.run(main())
            fd_dir = Path(f"/proc/{proc.pid}/fd")
            sockets = {os.readlink(p)[len("socket:["):-1] for p in fd_dir.iterdir()
                       if os.readlink(p).startswith("socket:[")}
            proc.send_signal(signal.SIGTERM)
            code = proc.wait(timeout=10)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            logf.close()
        assert sockets, "the process has its UDP socket at least"
        assert not sockets & _unix_dgram_inodes()
        assert len(peer.of_type("VISION_POSITION_ESTIMATE")) > 50
        assert code == 0
        assert b"Traceback" not in (tmp_path / "service.log").read_bytes()


@pytest.mark.slow
class TestStall:
    """The estimation path stops consuming while the event loop lives: WATCHDOG=1 stops, HEARTBEAT goes on."""

    def test_watchdog_stops_when_processing_stalls(self, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
        """Fly to normal, then the processing task never takes its queue again: no WATCHDOG=1 for > WatchdogSec."""
        monkeypatch.setenv("WATCHDOG_USEC", "2000000")
        monkeypatch.delenv("WATCHDOG_PID", raising=False)
        path = str(tmp_path / "n.sock")
        listener = NotifyListener(path)

        async def never(self: Any = None) -> list[Any]:
            await asyncio.Event().wait()
            return []

        async def main() -> dict[str, Any]:
            svc, _log = await start_service()
            notifier = Notifier(path)
            svc.notifier = notifier
            svc.core.notifier = notifier
            task = asyncio.create_task(svc.run())
            port = await wait_port(svc)
            peer = await open_peer(port, Peer())
            t = await fly(peer, 6.0, speed=SPEED)
            assert notifier.last_status.startswith("normal:"), notifier.last_status
            wedge_s = time.monotonic()
            rx0, est0 = svc.rx_messages, svc.core.estimates_sent
            svc.queue.get_batch = never  # type: ignore[method-assign]  # the fault: the consumer wedges
            await fly(peer, 3.0, speed=1.0, start_us=t)  # 3 s of wall time, the autopilot still streaming
            end_s = time.monotonic()
            res = {"wedge_s": wedge_s, "end_s": end_s, "rx": svc.rx_messages - rx0,
                   "estimates_after": svc.core.estimates_sent - est0, "queued": len(svc.queue),
                   "heartbeats": [w for w, m in peer.received if m.get_type() == "HEARTBEAT" and w > wedge_s + 0.6]}
            svc.stop()
            res["exit"] = await asyncio.wait_for(task, 3.0)
            peer.close()
            notifier.close()
            return res

        try:
            r = asyncio.run(main())
            time.sleep(0.1)
        finally:
            listener.close()
        wd = listener.times("WATCHDOG=1")
        before = [w for w in wd if w < r["wedge_s"]]
        after = [w for w in wd if w > r["wedge_s"] + 0.6]  # one feed may still come from the last batch
        assert len(before) >= 2 and r["wedge_s"] - before[-1] < 1.0  # fed while estimating
        assert after == [], f"WATCHDOG=1 {len(after)} times after the estimation path stalled"
        assert r["end_s"] - r["wedge_s"] - 0.6 > 2.0  # silent for longer than WatchdogSec: systemd would restart
        assert len(r["heartbeats"]) >= 2  # the ticker and the links live
        assert r["rx"] > 200 and r["queued"] > 100  # input keeps arriving and piles up unconsumed
        assert r["estimates_after"] <= 2
        assert r["exit"] == 0
        assert listener.times("STOPPING=1")


class TestNotifier:
    """companion.notify.Notifier on its own."""

    def test_no_socket_without_notify_socket(self, monkeypatch: pytest.MonkeyPatch) -> None:
        """NOTIFY_SOCKET unset or empty: disabled, every call False, no descriptor opened."""
        monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
        before = set(os.listdir("/proc/self/fd"))
        n = Notifier()
        assert not n.enabled
        assert not any((n.ready("x"), n.status("y"), n.watchdog(), n.stopping()))
        assert set(os.listdir("/proc/self/fd")) <= before
        n.close()
        monkeypatch.setenv("NOTIFY_SOCKET", "")
        assert not Notifier().enabled

    def test_abstract_namespace(self, monkeypatch: pytest.MonkeyPatch) -> None:
        """'@name' addresses the Linux abstract namespace."""
        name = f"companion-notify-test-{os.getpid()}"
        listener = NotifyListener(b"\0" + name.encode())
        monkeypatch.setenv("NOTIFY_SOCKET", "@" + name)
        n = Notifier()
        try:
            assert n.ready("waiting for autopilot") and n.watchdog() and n.stopping()
            deadline = time.monotonic() + 2.0
            while len(listener.notes) < 4 and time.monotonic() < deadline:
                time.sleep(0.01)
        finally:
            n.close()
            listener.close()
        assert [line for _, line in listener.notes] == ["READY=1", "STATUS=waiting for autopilot", "WATCHDOG=1",
                                                         "STOPPING=1"]

    def test_vanished_socket_is_not_an_error(self, tmp_path: Path) -> None:
        """systemd's socket gone: calls return False and are counted, nothing raised."""
        n = Notifier(str(tmp_path / "missing.sock"))
        assert n.enabled
        assert not n.watchdog()
        assert n.sent["failed"] == 1
        n.close()

    @pytest.mark.parametrize(("usec", "pid", "period_us", "enabled"), [
        ("5000000", None, 500_000, True),  # WatchdogSec=5: the 2 Hz cap
        ("400000", None, 100_000, True),  # WatchdogSec=0.4: a quarter of it
        ("5000000", "self", 500_000, True),
        ("5000000", "1", 500_000, False),  # WATCHDOG_PID of another process: not ours
        ("0", None, 500_000, False),
        ("junk", None, 500_000, False),
    ])
    def test_watchdog_period(self, monkeypatch: pytest.MonkeyPatch, usec: str, pid: str | None, period_us: int,
                             enabled: bool) -> None:
        """The feed period is at most WatchdogSec/4 and at most 0.5 s; WATCHDOG_PID must be this process."""
        monkeypatch.setenv("WATCHDOG_USEC", usec)
        if pid is None:
            monkeypatch.delenv("WATCHDOG_PID", raising=False)
        else:
            monkeypatch.setenv("WATCHDOG_PID", str(os.getpid()) if pid == "self" else pid)
        n = Notifier("")
        assert n.watchdog_period_us == period_us
        assert (n.watchdog_s is not None) is enabled


class TestReadyWithoutLink:
    """A serial device that is not there: READY=1 anyway after READY_AFTER_S, STATUS names the link."""

    def test_ready_after_timeout_when_a_link_cannot_open(self, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
        """The link keeps retrying; systemd is told the service is up (a restart would not plug the device in)."""
        import companion.notify as notify

        monkeypatch.setattr(notify, "READY_AFTER_S", 0.6)
        path = str(tmp_path / "n.sock")
        listener = NotifyListener(path)

        async def main() -> tuple[float, float, bool]:
            svc, _log = await start_service([f"link.autopilot={tmp_path / 'ttyMISSING'}:57600"])
            notifier = Notifier(path)
            svc.notifier = notifier
            svc.core.notifier = notifier
            t0 = time.monotonic()
            task = asyncio.create_task(svc.run())
            while not notifier.is_ready and time.monotonic() - t0 < 5.0:
                await asyncio.sleep(0.02)
            connected = svc.links["autopilot"].connected
            svc.stop()
            await asyncio.wait_for(task, 3.0)
            notifier.close()
            return t0, time.monotonic(), connected

        try:
            t0, _t1, connected = asyncio.run(main())
            time.sleep(0.05)
        finally:
            listener.close()
        ready = listener.times("READY=1")
        assert not connected
        assert len(ready) == 1 and 0.5 <= ready[0] - t0 < 2.0
        i = [line for _, line in listener.notes].index("READY=1")
        assert listener.notes[i + 1][1] == "STATUS=link autopilot not open, retrying"
