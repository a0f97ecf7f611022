"""asyncio transports for MAVLink links, in pymavlink's connection-string forms.

- ``udpin:ADDR:PORT`` (also ``udp:``): listen; replies go to the last sender.
- ``udpout:ADDR:PORT``: send to ADDR:PORT; receive its answers.
- ``tcp:ADDR:PORT``: connect as a client.
- ``tcpin:ADDR:PORT``: listen; every connected client receives what is sent.
- ``DEVICE[:BAUD]`` or ``DEVICE,BAUD`` (also ``serial:DEVICE[:BAUD]``): a serial port through pyserial,
  read by ``loop.add_reader`` on its file descriptor (a real asyncio transport, opened in a thread).

Each :class:`Link` keeps itself open: when a connection drops or cannot be opened it retries with
exponential backoff until cancelled. Bytes received are handed to ``on_data(data, host_rx_us)``
from the event loop; :meth:`Link.send` never blocks (a link that is down drops and counts).
"""

from __future__ import annotations

import asyncio
import contextlib
import ipaddress
import os
import re
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, cast

from companion.clock import host_now_us

OnData = Callable[[bytes, int], None]


class LinkError(ValueError):
    """A connection string that cannot be understood."""


@dataclass(frozen=True, slots=True)
class LinkSpec:
    kind: str  # udpin, udpout, tcp, tcpin, serial
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = 115200

    def __str__(self) -> str:
        if self.kind == "serial":
            return f"{self.device}:{self.baud}"
        return f"{self.kind}:{self.host}:{self.port}"


# What every link URL may look like; the text of each LinkError ends with it.
LINK_FORMS = ("udpin:ADDR:PORT (or udp:ADDR:PORT), udpout:ADDR:PORT, tcp:ADDR:PORT, tcpin:ADDR:PORT, "
              "DEVICE[:BAUD], DEVICE,BAUD or serial:DEVICE[:BAUD] (DEVICE a path such as /dev/ttyAMA0, or COMn); "
              "ADDR an IPv4 address, a host name or [IPv6]")
_SCHEMES = {"udp": "udpin", "udpin": "udpin", "udpout": "udpout", "tcp": "tcp", "tcpin": "tcpin"}
MIN_BAUD, MAX_BAUD = 50, 20_000_000  # pyserial takes any rate the driver does; beyond this it is a typo
_HOST_LABEL = re.compile(r"[A-Za-z0-9](?:[A-Za-z0-9-]{0,61}[A-Za-z0-9])?")
_COM_PORT = re.compile(r"COM[0-9]+", re.IGNORECASE)


def parse_url(url: str) -> LinkSpec:
    """A pymavlink-style connection string -> :class:`LinkSpec`; :class:`LinkError` (naming the part that
    is wrong and :data:`LINK_FORMS`) for anything else: an unknown scheme is an error, never a serial
    device."""
    text = url.strip()
    if not text:
        raise LinkError(f"empty link URL; expected {LINK_FORMS}")
    head, sep, rest = text.partition(":")
    kind = _SCHEMES.get(head.lower())
    if kind and sep:
        host, port = _host_port(url, head, rest, listening=kind in ("udpin", "tcpin"))
        return LinkSpec(kind, host=host, port=port)
    if head.lower() == "serial" and sep:
        text = rest
    elif sep and not _is_device(head):
        raise LinkError(f"{url!r}: unknown scheme {head + ':'!r}; expected {LINK_FORMS}")
    dev, baud = parse_device(text, url=url, default_baud=115200, forms=LINK_FORMS)
    return LinkSpec("serial", device=dev, baud=baud)


def _host_port(url: str, head: str, rest: str, *, listening: bool) -> tuple[str, int]:
    form = f"{head}:ADDR:PORT"
    host, sep, port_s = rest.rpartition(":")
    if not sep:
        raise LinkError(f"{url!r}: no port; expected {form}")
    if not port_s.strip().isdigit():
        raise LinkError(f"{url!r}: port {port_s!r} is not a number; expected {form} with PORT in 1..65535")
    port = int(port_s)
    lowest = 0 if listening else 1  # a listening port of 0 takes any free one
    if not lowest <= port <= 65535:
        raise LinkError(f"{url!r}: port {port} out of range {lowest}..65535; expected {form}")
    if host.startswith("[") and host.endswith("]"):
        try:
            return str(ipaddress.IPv6Address(host[1:-1])), port
        except ValueError:
            raise LinkError(f"{url!r}: {host!r} is not an IPv6 address; expected {form}") from None
    if not host:
        return ("0.0.0.0" if listening else "127.0.0.1"), port
    if ":" in host:
        raise LinkError(f"{url!r}: {host!r} is not an address (one PORT after it; an IPv6 address goes in "
                        f"[brackets]); expected {form}")
    if not _valid_host(host):
        raise LinkError(f"{url!r}: {host!r} is neither an IPv4 address nor a host name; expected {form}")
    return host, port


def _valid_host(host: str) -> bool:
    labels = host.rstrip(".").split(".")
    if all(label.isdigit() for label in labels):
        try:
            ipaddress.IPv4Address(host)
        except ValueError:
            return False
        return True
    return len(host) <= 253 and all(_HOST_LABEL.fullmatch(label) for label in labels)


def _is_device(text: str) -> bool:
    """A serial device: a path (``/dev/ttyUSB0``, ``./pty``) or a Windows ``COMn`` port."""
    return "/" in text or bool(_COM_PORT.fullmatch(text))


def parse_device(text: str, *, url: str, default_baud: int, forms: str) -> tuple[str, int]:
    """``DEVICE[:BAUD]`` or ``DEVICE,BAUD`` -> (device, baud) for the links and the direct-sensor sources.

    A suffix that is not a baud rate is an error (``/dev/ttyS1:abc``, ``:-5``), except a suffix that is
    part of a device name (``/dev/serial/by-path/...-usb-0:1.2:1.0``: it holds '-', '.' or '/')."""
    dev, baud = text, default_baud
    for s in (",", ":"):
        d, sp, b = text.rpartition(s)
        if not sp:
            continue
        b = b.strip()
        if b.isdigit():
            dev, baud = d, int(b)
            break
        if s == ":" and ("." in b or "/" in b or "-" in b[1:]):
            continue  # part of a by-path / by-id device name
        raise LinkError(f"{url!r}: baud rate {b!r} is not a number; expected DEVICE[:BAUD] with BAUD in "
                        f"{MIN_BAUD}..{MAX_BAUD}")
    if not dev or not _is_device(dev):
        raise LinkError(f"{url!r}: {dev!r} is not a serial device (a path such as /dev/ttyUSB0, or COMn); "
                        f"expected {forms}")
    if not MIN_BAUD <= baud <= MAX_BAUD:
        raise LinkError(f"{url!r}: baud rate {baud} out of range; expected DEVICE[:BAUD] with BAUD in "
                        f"{MIN_BAUD}..{MAX_BAUD}")
    return dev, baud


class _Datagram(asyncio.DatagramProtocol):
    __slots__ = ("closed", "link", "transport")

    def __init__(self, link: Link) -> None:
        self.link = link
        self.closed: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        self.transport: asyncio.DatagramTransport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        # CPython 3.11's selector datagram transport does not subclass asyncio.DatagramTransport
        self.transport = cast(asyncio.DatagramTransport, transport)

    def datagram_received(self, data: bytes, addr: tuple[str | Any, int]) -> None:
        if self.link.hold_peer:  # the service sets the peer once the datagram checks (signing)
            self.link.rx_addr = addr
        else:
            self.link.peer = addr
        self.link._received(data)

    def error_received(self, exc: Exception) -> None:  # ICMP port unreachable etc.: keep going
        self.link.errors += 1

    def connection_lost(self, exc: Exception | None) -> None:
        if not self.closed.done():
            self.closed.set_result(None)


class _Stream(asyncio.Protocol):
    __slots__ = ("closed", "link", "transport")

    def __init__(self, link: Link) -> None:
        self.link = link
        self.closed: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        self.transport: asyncio.Transport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = cast(asyncio.Transport, transport)
        self.link._clients.add(self.transport)

    def data_received(self, data: bytes) -> None:
        self.link._received(data)

    def connection_lost(self, exc: Exception | None) -> None:
        if self.transport is not None:
            self.link._clients.discard(self.transport)
        if not self.closed.done():
            self.closed.set_result(None)


class SerialTransport(asyncio.Transport):
    """A minimal asyncio transport over a pyserial port: reads by add_reader, non-blocking writes."""

    def __init__(self, loop: asyncio.AbstractEventLoop, port: Any, protocol: asyncio.Protocol) -> None:
        super().__init__()
        self._loop = loop
        self._port = port
        self._fd = port.fileno()
        self._protocol = protocol
        self._buf = bytearray()
        self._closing = False
        self.max_buffer = 256 * 1024
        self.dropped_bytes = 0
        os.set_blocking(self._fd, False)
        loop.add_reader(self._fd, self._on_readable)
        protocol.connection_made(self)

    def _on_readable(self) -> None:
        try:
            data = os.read(self._fd, 65536)
        except BlockingIOError:
            return
        except OSError as exc:
            self._fatal(exc)
            return
        if not data:  # EOF: pty closed / device gone
            self._fatal(None)
            return
        self._protocol.data_received(data)

    def write(self, data: bytes | bytearray | memoryview) -> None:
        if self._closing:
            return
        if len(self._buf) + len(data) > self.max_buffer:
            self.dropped_bytes += len(data)
            return
        if not self._buf:
            try:
                n = os.write(self._fd, data)
            except BlockingIOError:
                n = 0
            except OSError as exc:
                self._fatal(exc)
                return
            data = bytes(data)[n:]
            if not data:
                return
            self._loop.add_writer(self._fd, self._on_writable)
        self._buf += data

    def _on_writable(self) -> None:
        try:
            n = os.write(self._fd, self._buf)
        except BlockingIOError:
            return
        except OSError as exc:
            self._fatal(exc)
            return
        del self._buf[:n]
        if not self._buf:
            self._loop.remove_writer(self._fd)

    def is_closing(self) -> bool:
        return self._closing

    def close(self) -> None:
        self._fatal(None)

    def abort(self) -> None:
        self._fatal(None)

    def get_write_buffer_size(self) -> int:
        return len(self._buf)

    def _fatal(self, exc: Exception | None) -> None:
        if self._closing:
            return
        self._closing = True
        self._loop.remove_reader(self._fd)
        self._loop.remove_writer(self._fd)
        with contextlib.suppress(Exception):
            self._port.close()
        self._protocol.connection_lost(exc)


class Link:
    """One MAVLink link kept open with reconnect-and-backoff (see the module docstring)."""

    def __init__(
        self,
        url: str,
        on_data: OnData,
        *,
        name: str = "link",
        log: Any = None,
        reconnect_min_s: float = 0.5,
        reconnect_max_s: float = 8.0,
    ) -> None:
        self.spec = parse_url(url)
        self.url = url
        self.name = name
        self.on_data = on_data
        self.log = log
        self.reconnect_min_s = reconnect_min_s
        self.reconnect_max_s = reconnect_max_s
        self.peer: Any = None
        self.hold_peer = False  # udpin: reply address set by the owner (Link.peer), not by any sender
        self.rx_addr: Any = None  # udpin: the sender of the datagram being handled
        self.local_addr: Any = None  # once open, what the socket is bound to: (addr, port); tcpin: a list
        self.connected = False
        self.up = asyncio.Event()
        self.errors = 0
        self.reconnects = 0
        self.rx_bytes = 0
        self.tx_bytes = 0
        self.tx_dropped = 0
        self._dgram: asyncio.DatagramTransport | None = None
        self._clients: set[asyncio.Transport] = set()
        self.local_port: int | None = None

    def _received(self, data: bytes) -> None:
        self.rx_bytes += len(data)
        self.on_data(data, host_now_us())

    def send(self, data: bytes) -> bool:
        """Send one packet; False (and counted) when the link is down or has no peer yet."""
        if self._dgram is not None:
            if self.spec.kind == "udpin":
                if self.peer is None:
                    self.tx_dropped += 1
                    return False
                self._dgram.sendto(data, self.peer)
            else:
                self._dgram.sendto(data)
            self.tx_bytes += len(data)
            return True
        if self._clients:
            for tr in list(self._clients):
                if not tr.is_closing():
                    tr.write(data)
            self.tx_bytes += len(data)
            return True
        self.tx_dropped += 1
        return False

    async def run(self) -> None:
        """Open, serve, reopen with backoff; returns only when cancelled."""
        delay = self.reconnect_min_s
        while True:
            opened_at = time.monotonic()
            try:
                closed, closer = await self._open()
            except (TimeoutError, OSError, ValueError) as exc:
                self.errors += 1
                self._log("warning", "link_open_failed", error=str(exc), retry_s=round(delay, 2))
            else:
                self.connected = True
                self.up.set()
                self._log("info", "link_up", peer=str(self.spec), local_port=self.local_port)
                try:
                    await closed
                finally:
                    self.connected = False
                    self.up.clear()
                    closer()
                self._log("warning", "link_down", retry_s=round(delay, 2))
            if time.monotonic() - opened_at > 10 * self.reconnect_max_s:
                delay = self.reconnect_min_s
            await asyncio.sleep(delay)
            self.reconnects += 1
            delay = min(delay * 2.0, self.reconnect_max_s)

    async def _open(self) -> tuple[asyncio.Future[None], Callable[[], None]]:
        loop = asyncio.get_running_loop()
        s = self.spec
        if s.kind in ("udpin", "udpout"):
            dp = _Datagram(self)
            if s.kind == "udpin":
                tr, _ = await loop.create_datagram_endpoint(lambda: dp, local_addr=(s.host, s.port))
            else:
                tr, _ = await loop.create_datagram_endpoint(lambda: dp, remote_addr=(s.host, s.port))
            self._dgram = tr
            raw = tr.get_extra_info("socket")
            if raw is not None:
                # a stall of the event loop must not overflow the kernel's datagram queue (the default
                # 208 KiB holds only a few hundred small packets); the kernel caps this at rmem_max
                with contextlib.suppress(OSError):
                    raw.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
            sock = tr.get_extra_info("sockname")
            self.local_port = int(sock[1]) if sock else None
            self.local_addr = sock

            def close_dgram() -> None:
                self._dgram = None
                tr.close()

            return dp.closed, close_dgram
        if s.kind == "tcp":
            sp = _Stream(self)
            tcp_tr, _ = await asyncio.wait_for(loop.create_connection(lambda: sp, s.host, s.port), 5.0)
            return sp.closed, tcp_tr.close
        if s.kind == "tcpin":
            server = await loop.create_server(lambda: _Stream(self), s.host, s.port)
            sockets = server.sockets
            self.local_port = int(sockets[0].getsockname()[1]) if sockets else None
            self.local_addr = [sk.getsockname() for sk in sockets]
            forever: asyncio.Future[None] = loop.create_future()

            def close_server() -> None:
                server.close()
                for tr in list(self._clients):
                    tr.close()
                self._clients.clear()

            return forever, close_server
        # serial
        import serial  # pyserial; imported here so the other transports do not need it

        port = await asyncio.to_thread(serial.Serial, s.device, s.baud, timeout=0, write_timeout=0)
        sp = _Stream(self)
        st = SerialTransport(loop, port, sp)
        return sp.closed, st.close

    def _log(self, level: str, event: str, **kw: Any) -> None:
        if self.log is not None:
            getattr(self.log, level)(event, link=self.name, url=self.url, **kw)
