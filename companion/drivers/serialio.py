"""A thin asyncio serial transport: pyserial for the open, the raw fd for the bytes.

- ``SerialLink.open(device, baud, on_data)``: the blocking pyserial open (termios set-up, locking)
  runs in ``asyncio.to_thread``; afterwards the file descriptor is read with ``loop.add_reader`` and
  every chunk is passed to ``on_data(chunk, arrival_us)`` with the host monotonic arrival time, in
  the event loop, without blocking it.
- ``await link.write(data)``: non-blocking ``os.write``; what the kernel does not take is buffered
  and flushed by ``loop.add_writer``; ``write`` waits (back-pressure) while more than
  ``high_water`` bytes are pending, until they drain below ``low_water``.
- The link is *lost* when the device disappears: a read error (EIO after a USB unplug or a closed
  pseudo-terminal master), end of file, or a write error. ``await link.lost`` returns the reason.
- ``run_with_reopen(device, baud, ...)`` keeps a port open for ever: it opens, runs a session
  coroutine (the device set-up), waits for the loss, closes, and reopens with exponential backoff
  (``backoff_min_s`` doubling up to ``backoff_max_s``, reset after a session that delivered data).
  A port that stays silent for ``silence_s`` is treated as lost too (a dead adapter that keeps its fd).

Only this module touches the serial device; parsers stay sans-I/O.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import os
from collections.abc import Callable, Coroutine
from typing import Any

from companion.clock import host_now_us

OnData = Callable[[bytes, int], None]

READ_SIZE = 65536


class SerialLink:
    """One open serial port (see the module docstring)."""

    def __init__(self, ser: Any, on_data: OnData, *, high_water: int = 65536, low_water: int = 16384) -> None:
        self._ser = ser
        self._fd: int = ser.fileno()
        self._on_data = on_data
        self._loop = asyncio.get_running_loop()
        self._out = bytearray()
        self._writer_on = False
        self._drained = asyncio.Event()
        self._drained.set()
        self.high_water = high_water
        self.low_water = low_water
        self.lost: asyncio.Future[str] = self._loop.create_future()
        self.bytes_in = 0
        self.bytes_out = 0
        self.last_rx_us = host_now_us()
        os.set_blocking(self._fd, False)
        self._loop.add_reader(self._fd, self._on_readable)

    @classmethod
    async def open(cls, device: str, baud: int, on_data: OnData, **kw: Any) -> SerialLink:
        import serial  # pyserial: only companion imports it

        def _open() -> Any:
            ser = serial.Serial()
            ser.port = device
            ser.baudrate = baud
            ser.timeout = 0
            ser.write_timeout = 0
            ser.exclusive = True
            ser.open()
            return ser

        ser = await asyncio.to_thread(_open)
        try:
            return cls(ser, on_data, **kw)
        except BaseException:
            ser.close()
            raise

    @property
    def is_open(self) -> bool:
        return not self.lost.done()

    def _on_readable(self) -> None:
        try:
            chunk = os.read(self._fd, READ_SIZE)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:
            self._lose(f"read error: {errno.errorcode.get(exc.errno or 0, exc.errno)}")
            return
        if not chunk:
            self._lose("end of file")
            return
        now = host_now_us()
        self.bytes_in += len(chunk)
        self.last_rx_us = now
        self._on_data(chunk, now)

    def _lose(self, reason: str) -> None:
        if not self.lost.done():
            self.lost.set_result(reason)
        self._detach()

    def _detach(self) -> None:
        with contextlib.suppress(Exception):
            self._loop.remove_reader(self._fd)
        if self._writer_on:
            with contextlib.suppress(Exception):
                self._loop.remove_writer(self._fd)
            self._writer_on = False
        self._drained.set()

    def _flush(self) -> None:
        while self._out:
            try:
                n = os.write(self._fd, self._out)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as exc:
                self._out.clear()
                self._lose(f"write error: {errno.errorcode.get(exc.errno or 0, exc.errno)}")
                return
            self.bytes_out += n
            del self._out[:n]
        if self._out and not self._writer_on and self.is_open:
            self._loop.add_writer(self._fd, self._flush)
            self._writer_on = True
        elif not self._out and self._writer_on:
            self._loop.remove_writer(self._fd)
            self._writer_on = False
        if len(self._out) <= self.low_water:
            self._drained.set()

    async def write(self, data: bytes) -> None:
        """Queue ``data``; waits while more than ``high_water`` bytes are pending. No-op once lost."""
        if not self.is_open:
            return
        self._out += data
        self._flush()
        if len(self._out) > self.high_water:
            self._drained.clear()
            await self._drained.wait()

    async def drain(self) -> None:
        """Wait until everything queued has been handed to the kernel (or the link is lost)."""
        while self._out and self.is_open:
            self._drained.clear()
            if len(self._out) <= self.low_water:
                await asyncio.sleep(0.001)
            else:
                await self._drained.wait()

    def close(self) -> None:
        self._lose("closed")
        with contextlib.suppress(Exception):
            self._ser.close()


async def run_with_reopen(
    device: str,
    baud: int,
    *,
    on_data: OnData,
    session: Callable[[SerialLink], Coroutine[Any, Any, None]] | None,
    log: Any,
    counters: dict[str, int],
    backoff_min_s: float = 0.1,
    backoff_max_s: float = 2.0,
    silence_s: float = 5.0,
    on_open: Callable[[], None] | None = None,
    on_lost: Callable[[str], None] | None = None,
) -> None:
    """Keep ``device`` open until cancelled (see the module docstring); never returns normally."""
    backoff = backoff_min_s
    for key in ("opens", "open_failures", "disconnects"):
        counters.setdefault(key, 0)
    while True:
        try:
            link = await SerialLink.open(device, baud, on_data)
        except (OSError, ValueError) as exc:  # serial.SerialException is an OSError
            counters["open_failures"] += 1
            if counters["open_failures"] == 1 or counters["open_failures"] % 50 == 0:
                log.warning("serial_open_failed", device=device, error=str(exc), retry_s=backoff,
                            failures=counters["open_failures"])  # fmt: skip
            await asyncio.sleep(backoff)
            backoff = min(backoff * 2.0, backoff_max_s)
            continue
        counters["opens"] += 1
        log.info("serial_opened", device=device, baud=baud)
        if on_open is not None:
            on_open()
        task: asyncio.Task[None] | None = None
        try:
            if session is not None:
                task = asyncio.create_task(session(link))
            reason = await _wait_lost(link, silence_s)
        finally:
            if task is not None and not task.done():
                task.cancel()
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await task
            link.close()
        if task is not None and task.done() and not task.cancelled() and task.exception() is not None:
            log.warning("serial_session_failed", device=device, error=repr(task.exception()))
        counters["disconnects"] += 1
        got_data = link.bytes_in > 0
        log.warning("serial_lost", device=device, reason=reason, bytes_in=link.bytes_in, retry_s=backoff)
        if on_lost is not None:
            on_lost(reason)
        if got_data:
            backoff = backoff_min_s
        await asyncio.sleep(backoff)
        backoff = min(backoff * 2.0, backoff_max_s)


async def _wait_lost(link: SerialLink, silence_s: float) -> str:
    while True:
        idle_s = (host_now_us() - link.last_rx_us) * 1e-6
        timeout = max(0.05, silence_s - idle_s)
        try:
            return await asyncio.wait_for(asyncio.shield(link.lost), timeout)
        except TimeoutError:
            if (host_now_us() - link.last_rx_us) * 1e-6 >= silence_s:
                return f"silent for {silence_s:g} s"
