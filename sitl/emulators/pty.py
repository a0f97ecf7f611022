"""A serial device on a pseudo-terminal, with unplug/replug, for the device emulators.

``PtyEmulator`` owns a pty pair from ``os.openpty`` and a stable symlink (``path``) to the slave,
the name the driver opens (as it would ``/dev/ttyUSB0``). A thread plays the device: it writes the
frames the subclass produces at their times (real time, from the samples' ``t_us``) and answers
the bytes the host writes (``on_rx``). ``unplug()`` closes the pty (the host's reads fail with EIO,
as with a USB adapter pulled out) and removes the symlink; ``replug()`` makes a new pty and points
the symlink at it. Garbage and corrupted frames can be injected (``garbage_every``,
``corrupt_every``); ``respond=False`` plays a pre-configured unit that ignores every command.

Subclasses implement ``frames()`` (an iterator of ``(t_us, bytes)`` in sample time) and ``on_rx``
(returns the reply bytes) and may gate streaming with ``streaming``.
"""

from __future__ import annotations

import contextlib
import os
import select
import tempfile
import threading
import time
import tty
from collections.abc import Iterator
from typing import Self

import numpy as np


class PtyEmulator:
    """Base class: a device on a pty, played by a thread (see the module docstring)."""

    name = "device"

    def __init__(self, *, path: str | None = None, respond: bool = True, garbage_every: int = 0,
                 corrupt_every: int = 0, seed: int = 0, speed: float = 1.0, loop: bool = False) -> None:  # fmt: skip
        self._tmpdir: tempfile.TemporaryDirectory[str] | None = None
        if path is None:
            self._tmpdir = tempfile.TemporaryDirectory(prefix=f"emu-{self.name}-")
            path = os.path.join(self._tmpdir.name, self.name)
        self.path = path
        self.respond = respond
        self.garbage_every = garbage_every
        self.corrupt_every = corrupt_every
        self.rng = np.random.default_rng(seed)
        self.speed = speed
        self.loop = loop
        self.streaming = True
        self._master: int | None = None
        self._slave: int | None = None
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._rx = bytearray()
        self.stats = {"frames": 0, "bytes": 0, "dropped_bytes": 0, "garbage_injected": 0, "corrupted": 0,
                      "rx_bytes": 0, "replies": 0, "unplugs": 0}  # fmt: skip
        self.done = threading.Event()  # set when every frame has been played
        self.wall0: float | None = None  # time.monotonic() of the first sample time once playing
        self._make_pty()

    # --- pty --------------------------------------------------------------------------------------

    def _make_pty(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)  # no echo, no CR/LF translation: a byte pipe like a real UART
        os.set_blocking(master, False)
        tmp = self.path + ".new"
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        os.symlink(os.ttyname(slave), tmp)
        os.replace(tmp, self.path)
        with self._lock:
            self._master, self._slave = master, slave

    @property
    def slave_name(self) -> str | None:
        with self._lock:
            return os.ttyname(self._slave) if self._slave is not None else None

    def unplug(self) -> None:
        """Pull the cable: close the pty and remove the device name."""
        with self._lock:
            for fd in (self._master, self._slave):
                if fd is not None:
                    with contextlib.suppress(OSError):
                        os.close(fd)
            self._master = self._slave = None
            with contextlib.suppress(FileNotFoundError):
                os.unlink(self.path)
            self.stats["unplugs"] += 1
            self._rx.clear()
        self.on_unplug()

    def replug(self) -> None:
        """Plug it back: a fresh pty behind the same name (the device restarts)."""
        self._make_pty()
        self.on_replug()

    def on_unplug(self) -> None:
        return None

    def on_replug(self) -> None:
        return None

    # --- I/O --------------------------------------------------------------------------------------

    def write(self, data: bytes) -> None:
        """Write bytes as the device; what nobody reads (buffer full, unplugged) is lost, as on a UART."""
        with self._lock:
            fd = self._master
            if fd is None:
                self.stats["dropped_bytes"] += len(data)
                return
            try:
                n = os.write(fd, data)
            except (BlockingIOError, OSError):
                n = 0
            self.stats["bytes"] += n
            self.stats["dropped_bytes"] += len(data) - n

    def _inject(self, frame: bytes) -> bytes:
        k = self.stats["frames"]
        if self.corrupt_every and k % self.corrupt_every == self.corrupt_every - 1 and len(frame) > 8:
            b = bytearray(frame)
            i = int(self.rng.integers(4, len(b) - 1))
            b[i] ^= 1 << int(self.rng.integers(0, 8))
            frame = bytes(b)
            self.stats["corrupted"] += 1
        if self.garbage_every and k % self.garbage_every == self.garbage_every - 1:
            junk = self.rng.integers(0, 256, int(self.rng.integers(1, 40)), dtype=np.uint8).tobytes()
            frame = junk + frame
            self.stats["garbage_injected"] += 1
        return frame

    def _poll_rx(self, timeout_s: float) -> None:
        with self._lock:
            fd = self._master
        if fd is None:
            time.sleep(min(timeout_s, 0.02))
            return
        try:
            r, _, _ = select.select([fd], [], [], max(0.0, timeout_s))
        except (OSError, ValueError):
            return
        if not r:
            return
        try:
            data = os.read(fd, 4096)
        except (BlockingIOError, OSError):
            if timeout_s > 0:
                time.sleep(min(timeout_s, 0.01))  # EIO while no host has the slave open
            return
        if not data:
            return
        self.stats["rx_bytes"] += len(data)
        if not self.respond:
            return
        reply = self.on_rx(data)
        if reply:
            self.stats["replies"] += 1
            self.write(reply)

    # --- subclass API -----------------------------------------------------------------------------

    def frames(self) -> Iterator[tuple[int, bytes]]:
        raise NotImplementedError

    def on_rx(self, data: bytes) -> bytes:
        return b""

    # --- thread -----------------------------------------------------------------------------------

    def start(self, *, at: float | None = None, t0_us: int | None = None) -> Self:
        """Start playing. ``at``: the ``time.monotonic()`` at which sample time ``t0_us`` is played
        (default: now, and the first frame's time); emulators given the same pair stay in step."""
        self._at = at
        self._t0_us = t0_us
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=f"emu-{self.name}", daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        at = getattr(self, "_at", None)
        while at is not None and not self._stop.is_set() and time.monotonic() < at:
            self._poll_rx(min(0.05, max(0.0, at - time.monotonic())))  # answer commands while waiting
        wall0 = time.monotonic() if at is None else at
        t0_us: int | None = getattr(self, "_t0_us", None)
        self.wall0 = wall0
        while not self._stop.is_set():
            for t_us, frame in self.frames():
                if t0_us is None:
                    t0_us = t_us
                due = wall0 + (t_us - t0_us) * 1e-6 / self.speed
                while not self._stop.is_set():
                    left = due - time.monotonic()
                    if left <= 0:
                        break
                    self._poll_rx(min(left, 0.05))
                if self._stop.is_set():
                    return
                self._poll_rx(0.0)
                if self.streaming or not self.respond:
                    self.write(self._inject(frame))
                    self.stats["frames"] += 1
            if not self.loop:
                break
            wall0 = time.monotonic()
            t0_us = None
        self.done.set()
        while not self._stop.is_set():  # keep answering commands after the samples are exhausted
            self._poll_rx(0.05)

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None

    def close(self) -> None:
        self.stop()
        self.unplug()
        self.stats["unplugs"] -= 1
        if self._tmpdir is not None:
            self._tmpdir.cleanup()
            self._tmpdir = None

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()
