"""The asyncio transports on real loopback sockets and a real pty: udpout, tcp (reconnect), tcpin, serial."""

from __future__ import annotations

import asyncio
import contextlib
import os
import socket
from typing import Any

import pytest

from companion.links import Link, LinkError, LinkSpec, parse_url
from tests.replay.test_service_peer import SPEED, Peer, fly, start_service

pytestmark = [pytest.mark.e2e]


class TestParseUrl:
    """pymavlink's connection-string forms."""

    @pytest.mark.parametrize(
        ("url", "spec"),
        [
            ("udpin:0.0.0.0:14550", LinkSpec("udpin", "0.0.0.0", 14550)),
            ("udp:127.0.0.1:14551", LinkSpec("udpin", "127.0.0.1", 14551)),
            ("udpout:10.0.0.2:14550", LinkSpec("udpout", "10.0.0.2", 14550)),
            ("tcp:127.0.0.1:5760", LinkSpec("tcp", "127.0.0.1", 5760)),
            ("tcpin:0.0.0.0:5760", LinkSpec("tcpin", "0.0.0.0", 5760)),
            ("/dev/ttyAMA0:921600", LinkSpec("serial", device="/dev/ttyAMA0", baud=921600)),
            ("/dev/ttyUSB0,57600", LinkSpec("serial", device="/dev/ttyUSB0", baud=57600)),
            ("/dev/ttyACM0", LinkSpec("serial", device="/dev/ttyACM0", baud=115200)),
            ("serial:/dev/ttyS1:9600", LinkSpec("serial", device="/dev/ttyS1", baud=9600)),
            ("tcp:localhost:5760", LinkSpec("tcp", "localhost", 5760)),
            ("udpin:[::1]:14550", LinkSpec("udpin", "::1", 14550)),
            ("udpin::14550", LinkSpec("udpin", "0.0.0.0", 14550)),
            ("COM3:57600", LinkSpec("serial", device="COM3", baud=57600)),
            ("/dev/serial/by-path/pci-0000:00:14.0-usb-0:1:1.0-port0",
             LinkSpec("serial", device="/dev/serial/by-path/pci-0000:00:14.0-usb-0:1:1.0-port0")),
            ("/dev/serial/by-path/pci-0000:00:14.0-usb-0:1:1.0-port0:57600",
             LinkSpec("serial", device="/dev/serial/by-path/pci-0000:00:14.0-usb-0:1:1.0-port0", baud=57600)),
        ],
    )
    def test_forms(self, url: str, spec: LinkSpec) -> None:
        """Each form parses to its transport, address and port (or device and baud)."""
        assert parse_url(url) == spec

    @pytest.mark.parametrize(
        ("url", "why"),
        [("", "empty"), ("udpin:127.0.0.1", "no port"), ("tcp:host:x", "port 'x'"), ("udpout:1.2.3.4:0", "port 0"),
         ("tcp:h:70000", "port 70000"), ("udpn:127.0.0.1:14598", "unknown scheme 'udpn:'"),
         ("blah:1:2:3", "unknown scheme 'blah:'"), ("/dev/ttyS1:abc", "baud rate 'abc'"),
         ("/dev/ttyS1:-5", "baud rate '-5'"), ("/dev/ttyS1:10", "baud rate 10 out of range"),
         ("udpin:0.0.0.0:14550:7", "'0.0.0.0:14550' is not an address"), ("nonsense", "not a serial device"),
         ("tcp:999.1.1.1:5760", "neither an IPv4 address nor a host name"), ("udpin:[zz]:1", "not an IPv6")],
    )
    def test_malformed(self, url: str, why: str) -> None:
        """Malformed strings (a scheme typo too: it is not a serial device) are LinkErrors that say what is
        wrong and list the accepted forms, not crashes."""
        with pytest.raises(LinkError) as exc:
            parse_url(url)
        assert why in str(exc.value)
        assert "ADDR:PORT" in str(exc.value) or "BAUD" in str(exc.value)


def _collector() -> tuple[list[bytes], Any]:
    got: list[bytes] = []

    def on_data(data: bytes, host_us: int) -> None:
        assert host_us > 0
        got.append(data)

    return got, on_data


async def _until(pred: Any, timeout_s: float = 3.0) -> None:
    for _ in range(int(timeout_s / 0.01)):
        if pred():
            return
        await asyncio.sleep(0.01)
    raise AssertionError("condition not reached")


class TestTransports:
    """Bytes flow both ways on every transport; a dropped TCP connection is re-made with backoff."""

    def test_udpout(self) -> None:
        """udpout sends to the address and receives its replies."""

        async def main() -> None:
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sock.bind(("127.0.0.1", 0))
            sock.setblocking(False)
            got, on_data = _collector()
            link = Link(f"udpout:127.0.0.1:{sock.getsockname()[1]}", on_data)
            task = asyncio.create_task(link.run())
            await link.up.wait()
            assert link.send(b"hello")
            loop = asyncio.get_running_loop()
            data, addr = await asyncio.wait_for(loop.sock_recvfrom(sock, 100), 2.0)
            assert data == b"hello"
            sock.sendto(b"back", addr)
            await _until(lambda: got == [b"back"])
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
            sock.close()

        asyncio.run(main())

    def test_tcp_reconnects(self) -> None:
        """tcp: the server closes the connection; the link reconnects and traffic resumes."""

        async def main() -> None:
            conns: list[tuple[asyncio.StreamReader, asyncio.StreamWriter]] = []

            async def handle(r: asyncio.StreamReader, w: asyncio.StreamWriter) -> None:
                conns.append((r, w))

            server = await asyncio.start_server(handle, "127.0.0.1", 0)
            port = server.sockets[0].getsockname()[1]
            got, on_data = _collector()
            link = Link(f"tcp:127.0.0.1:{port}", on_data, reconnect_min_s=0.05, reconnect_max_s=0.2)
            task = asyncio.create_task(link.run())
            await _until(lambda: len(conns) == 1 and link.connected)
            link.send(b"abc")
            assert await asyncio.wait_for(conns[0][0].readexactly(3), 2.0) == b"abc"
            conns[0][1].write(b"xyz")
            await _until(lambda: b"".join(got) == b"xyz")
            conns[0][1].close()  # the autopilot end drops the connection
            await _until(lambda: len(conns) == 2 and link.connected)
            assert link.reconnects >= 1
            link.send(b"again")
            assert await asyncio.wait_for(conns[1][0].readexactly(5), 2.0) == b"again"
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
            for _, w in conns:
                w.close()
            server.close()
            await server.wait_closed()

        asyncio.run(main())

    def test_tcp_connect_failure_backs_off(self) -> None:
        """tcp to a closed port: open failures are counted and retried, never raised."""

        async def main() -> None:
            with socket.socket() as s:
                s.bind(("127.0.0.1", 0))
                port = s.getsockname()[1]
            link = Link(f"tcp:127.0.0.1:{port}", lambda d, t: None, reconnect_min_s=0.05, reconnect_max_s=0.1)
            task = asyncio.create_task(link.run())
            await asyncio.sleep(0.5)
            assert link.errors >= 3 and not link.connected
            assert not link.send(b"x") and link.tx_dropped == 1
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task

        asyncio.run(main())

    def test_tcpin(self) -> None:
        """tcpin listens; a client's bytes arrive; what the link sends reaches the client."""

        async def main() -> None:
            got, on_data = _collector()
            link = Link("tcpin:127.0.0.1:0", on_data)
            task = asyncio.create_task(link.run())
            await _until(lambda: link.local_port is not None)
            r, w = await asyncio.open_connection("127.0.0.1", link.local_port)
            w.write(b"ping")
            await _until(lambda: b"".join(got) == b"ping")
            link.send(b"pong")
            assert await asyncio.wait_for(r.readexactly(4), 2.0) == b"pong"
            w.close()
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task

        asyncio.run(main())

    def test_serial_pty(self) -> None:
        """A serial DEVICE:BAUD link on a real pty: bytes both ways; when the device vanishes it retries."""

        async def main() -> None:
            master, slave = os.openpty()
            name = os.ttyname(slave)
            got, on_data = _collector()
            link = Link(f"{name}:57600", on_data, reconnect_min_s=0.05, reconnect_max_s=0.1)
            task = asyncio.create_task(link.run())
            await _until(lambda: link.connected)
            os.write(master, b"from-device")
            await _until(lambda: b"".join(got) == b"from-device")
            link.send(b"to-device")
            loop = asyncio.get_running_loop()
            buf = b""
            for _ in range(100):
                buf += await loop.run_in_executor(None, os.read, master, 100)
                if len(buf) >= 9:
                    break
            assert buf == b"to-device"
            os.close(master)  # the device goes away (USB adapter pulled): reads fail, the link retries
            os.close(slave)
            await _until(lambda: not link.connected and link.errors >= 1)
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task

        asyncio.run(main())


class _StreamShim:
    """Gives a TCP StreamWriter the ``sendto`` the test Peer uses."""

    def __init__(self, w: asyncio.StreamWriter) -> None:
        self.w = w

    def sendto(self, data: bytes, addr: Any = None) -> None:
        self.w.write(data)

    def is_closing(self) -> bool:
        return self.w.is_closing()

    def close(self) -> None:
        self.w.close()


class TestServiceOverTcp:
    """The whole service against an autopilot on TCP (as ArduPilot SITL's tcp:5760)."""

    def test_estimates_over_tcp(self) -> None:
        """`--autopilot tcp:HOST:PORT`: the service connects, requests streams and sends estimates."""

        async def main() -> Peer:
            peer = Peer()
            ready = asyncio.Event()

            async def handle(r: asyncio.StreamReader, w: asyncio.StreamWriter) -> None:
                peer.transport = _StreamShim(w)
                ready.set()
                while data := await r.read(65536):
                    peer.datagram_received(data, None)

            server = await asyncio.start_server(handle, "127.0.0.1", 0)
            port = server.sockets[0].getsockname()[1]
            svc, _log = await start_service([f"link.autopilot=tcp:127.0.0.1:{port}"])
            task = asyncio.create_task(svc.run())
            await asyncio.wait_for(ready.wait(), 5.0)
            await fly(peer, 4.0, speed=SPEED)
            await asyncio.sleep(0.1)
            svc.stop()
            assert await asyncio.wait_for(task, 3.0) == 0
            peer.close()
            server.close()
            await server.wait_closed()
            return peer

        peer = asyncio.run(main())
        assert len(peer.of_type("VISION_POSITION_ESTIMATE")) > 60
        assert any(c.command == 511 for c in peer.commands)
