"""Time bases: the autopilot's boot clock, the host's monotonic clock, UNIX time (pure logic).

Estimation runs on the autopilot's time base (``t_us`` of its IMU samples). Two helpers map other
clocks onto it:

- :class:`TimeMapper` estimates ``offset_us = autopilot_us - host_us`` from
  (a) one-way observations: a message stamped ``ap_us`` by the autopilot and received at ``host_us``
  satisfies ``ap_us - host_us <= offset`` (transport delay is never negative), so the largest recent
  value is the tightest bound; and (b) TIMESYNC round trips, ``offset ~ tc1 - (ts1 + rtt/2)``, kept
  only from the shortest round trips. Direct serial sensors (stamped on the host monotonic clock)
  go through :meth:`TimeMapper.to_autopilot_us` before they reach the filter.
- :class:`UnixMapper` maps a UNIX-epoch ``time_usec`` (some GPS_RAW_INT senders) onto boot time
  using SYSTEM_TIME (``time_unix_usec`` and ``time_boot_ms`` in one message).

Everything here is fed with times; nothing reads a clock.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

# A time_usec above this is a UNIX epoch (2001-09-09), below it boot time (31 years of uptime).
UNIX_EPOCH_THRESHOLD_US = 1_000_000_000_000_000


def is_unix_time_us(t_us: int) -> bool:
    """Whether a MAVLink ``time_usec`` is a UNIX epoch rather than time since boot (by magnitude)."""
    return t_us >= UNIX_EPOCH_THRESHOLD_US


@dataclass(slots=True)
class _Sample:
    host_us: int
    bound_us: int  # one-way: ap - host (a lower bound of offset); timesync: the estimate itself


class TimeMapper:
    """Host monotonic microseconds <-> autopilot boot microseconds.

    ``window_s`` is how long one-way observations are remembered (the offset drifts by clock skew,
    tens of ppm, so a few seconds of history is both tight and current). A jump of the autopilot's
    clock (reboot) larger than ``reset_jump_s`` against the current estimate restarts the mapper.
    """

    def __init__(self, window_s: float = 5.0, reset_jump_s: float = 1.0) -> None:
        self.window_us = int(window_s * 1e6)
        self.reset_jump_us = int(reset_jump_s * 1e6)
        self._oneway: deque[_Sample] = deque()
        self._sync: deque[tuple[int, int, int]] = deque(maxlen=16)  # (host_us, rtt_us, offset_us)
        self._best_us: int | None = None
        self.resets = 0

    @property
    def ready(self) -> bool:
        return self._best_us is not None

    @property
    def offset_us(self) -> int | None:
        """autopilot_us - host_us, or None before the first observation."""
        return self._best_us

    def observe(self, host_rx_us: int, ap_us: int) -> None:
        """A message stamped ``ap_us`` by the autopilot arrived at host time ``host_rx_us``."""
        bound = ap_us - host_rx_us
        if self._best_us is not None and abs(bound - self._best_us) > self.reset_jump_us + self.window_us:
            self.reset()
        q = self._oneway
        # monotonic deque of maxima: drop older entries that a newer, larger bound supersedes
        while q and q[-1].bound_us <= bound:
            q.pop()
        q.append(_Sample(host_rx_us, bound))
        while q and q[0].host_us < host_rx_us - self.window_us:
            q.popleft()
        self._update()

    def observe_timesync(self, ts1_host_ns: int, tc1_ap_ns: int, host_rx_ns: int) -> None:
        """A TIMESYNC reply to our request sent at host ``ts1_host_ns``, answered at autopilot ``tc1_ap_ns``."""
        rtt_ns = host_rx_ns - ts1_host_ns
        if rtt_ns < 0:
            return
        offset_us = (tc1_ap_ns - (ts1_host_ns + rtt_ns // 2)) // 1000
        if self._best_us is not None and abs(offset_us - self._best_us) > self.reset_jump_us + self.window_us:
            self.reset()
        self._sync.append((host_rx_ns // 1000, rtt_ns // 1000, offset_us))
        self._update()

    def _update(self) -> None:
        best: int | None = None
        if self._oneway:
            best = self._oneway[0].bound_us
        if self._sync:
            # the quarter of round trips with the shortest rtt are the most trustworthy
            ordered = sorted(self._sync, key=lambda s: s[1])
            short = ordered[: max(1, len(ordered) // 4)]
            sync_est = sorted(s[2] for s in short)[len(short) // 2]
            # a one-way bound tighter than the sync estimate is still a valid lower bound
            best = sync_est if best is None else max(sync_est, best)
        self._best_us = best

    def reset(self) -> None:
        self._oneway.clear()
        self._sync.clear()
        self._best_us = None
        self.resets += 1

    def to_autopilot_us(self, host_us: int) -> int | None:
        """A host-monotonic time on the autopilot time base, or None before any observation."""
        return None if self._best_us is None else host_us + self._best_us

    def to_host_us(self, ap_us: int) -> int | None:
        return None if self._best_us is None else ap_us - self._best_us


class UnixMapper:
    """UNIX-epoch microseconds -> autopilot boot microseconds, from SYSTEM_TIME."""

    def __init__(self) -> None:
        self._offset_us: int | None = None  # unix - boot

    @property
    def ready(self) -> bool:
        return self._offset_us is not None

    def observe_system_time(self, time_unix_usec: int, time_boot_ms: int) -> None:
        if time_unix_usec <= 0 or not is_unix_time_us(time_unix_usec):
            return  # the autopilot has no UNIX time yet (no GPS time)
        self._offset_us = time_unix_usec - time_boot_ms * 1000

    def to_boot_us(self, t_us: int) -> int | None:
        """``t_us`` on boot time: unchanged when it already is, None when UNIX but not yet mappable."""
        if not is_unix_time_us(t_us):
            return t_us
        return None if self._offset_us is None else t_us - self._offset_us
