"""systemd notification (sd_notify) over $NOTIFY_SOCKET; a no-op when not run by systemd.

The contract with ``Type=notify`` / ``WatchdogSec=`` (systemd/companion.service, docs/operations.md):

- ``READY=1`` once the configuration has been validated (``companion run`` exits 2 before this on a
  bad config) and every configured link is open, or :data:`READY_AFTER_S` after start if a link (a
  serial device not plugged in) still is not: the service keeps retrying it, and a restart by systemd
  would not make the device appear. STATUS then names the link.
- ``STATUS=`` says the mode, re-sent only when the text changes (:func:`mode_text`): ``waiting for the
  autopilot``, ``aligning: ...``, ``normal: ...``, ``GNSS outage, dead reckoning for N s`` (N counted in
  whole seconds of sensor time), ``GNSS recovering ...``, ``IMU stream stopped ...``.
- ``WATCHDOG=1`` at most every :attr:`Notifier.watchdog_period_us` (0.5 s, or WatchdogSec/4 if that is
  shorter; at least twice per WatchdogSec), only when **the estimation path has made progress or has
  no work**:

  * fed by the estimation path itself: every IMU sample the core's IMU handler takes
    (``Core._on_imu``, which predicts the filter or, before it is initialised, tries to initialise it);
  * fed from the ticker only while no IMU sample has been taken for ``inputs.imu_timeout_s`` (waiting
    for the autopilot, its streams, or a link) **and** no input is waiting unconsumed: the link queue is
    empty or its oldest entry is younger than :data:`STALL_US`;
  * not fed when input keeps arriving (or sits queued) but the estimation path does not consume it,
    nor when the event loop itself is blocked (a filter stuck in a computation). Within WatchdogSec
    systemd kills the process (SIGABRT) and ``Restart=on-failure`` starts it again.

- ``STOPPING=1`` when the service shuts down (SIGTERM).

``NOTIFY_SOCKET`` may be a filesystem path or ``@name`` (Linux abstract namespace). Without it no socket
is created and every call returns False. ``WATCHDOG_USEC`` is honoured only when ``WATCHDOG_PID`` is
unset or is this process (sd_watchdog_enabled's rule).
"""

from __future__ import annotations

import os
import socket
from dataclasses import dataclass
from typing import Any

READY_AFTER_S = 10.0  # READY=1 at the latest this long after start, even if a link is still not open
STALL_US = 500_000  # input queued longer than this and not consumed: the estimation path is stalled
DEFAULT_WATCHDOG_PERIOD_US = 500_000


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
        pid = os.environ.get("WATCHDOG_PID", "")
        ours = not pid or (pid.isdigit() and int(pid) == os.getpid())
        self.watchdog_s: float | None = int(wd) / 1e6 if ours and wd.isdigit() and int(wd) > 0 else None
        # at least twice per WatchdogSec (the sd_watchdog_enabled(3) advice), never more often than 2 Hz
        self.watchdog_period_us = DEFAULT_WATCHDOG_PERIOD_US if self.watchdog_s is None else max(
            1, min(DEFAULT_WATCHDOG_PERIOD_US, int(self.watchdog_s * 1e6 / 4)))
        self.is_ready = False
        self.last_status = ""
        self.sent: dict[str, int] = {"ready": 0, "status": 0, "watchdog": 0, "stopping": 0, "failed": 0}

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    def notify(self, *fields: str) -> bool:
        if self._sock is None:
            return False
        try:
            self._sock.sendto("\n".join(fields).encode(), self._addr)
        except OSError:  # systemd gone or the socket full: never an error for the service
            self.sent["failed"] += 1
            return False
        return True

    def ready(self, status: str = "") -> bool:
        self.is_ready = True
        self.sent["ready"] += 1
        if status:
            self.last_status = status
        return self.notify("READY=1", *([f"STATUS={status}"] if status else []))

    def status(self, text: str) -> bool:
        self.last_status = text
        self.sent["status"] += 1
        return self.notify(f"STATUS={text}")

    def status_if_changed(self, text: str) -> bool:
        return False if text == self.last_status else self.status(text)

    def watchdog(self) -> bool:
        self.sent["watchdog"] += 1
        return self.notify("WATCHDOG=1")

    def stopping(self) -> bool:
        self.sent["stopping"] += 1
        return self.notify("STOPPING=1")

    def on_service_tick(self, service: Any, started_s: float, now_s: float) -> None:
        """Called by the service's ticker: READY=1 once the links are open (see the module docstring), then
        STATUS= when the mode text changes."""
        text = mode_text(service)
        if not self.is_ready and (links_open(service) or now_s - started_s >= READY_AFTER_S):
            self.ready(text)
            return
        self.status_if_changed(text)

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None


def links_open(service: Any) -> bool:
    return all(link.connected for link in service.links.values())


@dataclass(frozen=True, slots=True)
class CoreMode:
    """What the mode line needs from the service's core (``Core.mode()``), typed: nothing else is read."""

    autopilot_heard: bool
    imu_samples: int
    imu_alive: bool
    estimator_running: bool
    origin_known: bool
    good_fix_seen: bool
    health: str  # companion.outage.Health's value: "waiting", "normal", "outage", "recovering"
    health_held_s: int  # sensor seconds in that health


def mode_text(service: Any) -> str:
    """The one-line mode for ``systemctl status`` (duck-typed on :class:`companion.service.Service`: its
    ``links`` and ``core.mode()``)."""
    down = [name for name, link in service.links.items() if not link.connected]
    if down:
        return f"link {', '.join(down)} not open, retrying"
    m: CoreMode = service.core.mode()
    if not m.autopilot_heard:
        return "waiting for autopilot"
    if m.imu_samples == 0:
        return "waiting for autopilot: no IMU samples yet"
    if not m.imu_alive:
        return "IMU stream stopped, no estimates"
    if not m.estimator_running:
        if not m.origin_known and not m.good_fix_seen:
            return "aligning: waiting for a good GNSS fix"
        if not m.origin_known:
            return "aligning: waiting for the GPS origin"
        return "aligning: starting the estimator"
    if m.health == "outage":
        return f"GNSS outage, dead reckoning for {m.health_held_s} s"
    if m.health == "recovering":
        return f"GNSS recovering for {m.health_held_s} s, checking it against the estimate"
    if m.health == "normal":
        return "normal: GNSS-aided estimates to the autopilot"
    return "aligning: waiting for a good GNSS fix"
