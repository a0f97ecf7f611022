"""systemd notification (sd_notify) over $NOTIFY_SOCKET; a no-op when not run by systemd.

READY=1 once the service is up, STATUS=<text> for ``systemctl status``, WATCHDOG=1 from the
estimation path (so a wedged estimator, not just a live event loop, trips WatchdogSec=).
"""

from __future__ import annotations

import os
import socket


class Notifier:
    def __init__(self, address: str | None = None) -> None:
        addr = os.environ.get("NOTIFY_SOCKET", "") if address is None else address
        self._sock: socket.socket | None = None
        self._addr: str | bytes = ""
        if addr:
            if addr.startswith("@"):  # abstract namespace
                self._addr = b"\0" + addr[1:].encode()
            else:
                self._addr = addr
            try:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                self._sock.setblocking(False)
            except OSError:
                self._sock = None
        wd = os.environ.get("WATCHDOG_USEC", "")
        self.watchdog_s: float | None = int(wd) / 1e6 if wd.isdigit() and int(wd) > 0 else None

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    def notify(self, *fields: str) -> bool:
        if self._sock is None:
            return False
        try:
            self._sock.sendto("\n".join(fields).encode(), self._addr)
        except OSError:
            return False
        return True

    def ready(self, status: str = "") -> bool:
        return self.notify("READY=1", *([f"STATUS={status}"] if status else []))

    def status(self, text: str) -> bool:
        return self.notify(f"STATUS={text}")

    def watchdog(self) -> bool:
        return self.notify("WATCHDOG=1")

    def stopping(self) -> bool:
        return self.notify("STOPPING=1")

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
