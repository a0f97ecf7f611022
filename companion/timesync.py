"""MAVLink TIMESYNC, both ways. A part of the service core (companion/service.py), sans-I/O like it.

- **Our requests** (once a second, while direct serial sensors need the host clock mapped onto the
  autopilot's): ``tc1 = 0``, ``ts1`` our host time in ns; the autopilot's answer (``tc1`` its clock, ``ts1``
  echoed) feeds ``TimeMapper.observe_timesync``. Only answers to requests of ours count (the last 8 kept);
  a re-run of a flight record, whose requests are not in it, declares the recorded ones with
  ``expect_answer`` (sitl.offline.rerun_record).
- **The autopilot's requests** are answered with our clock *as we map it onto the autopilot's* (ns), ts1
  echoed. PX4 converts the usec stamps we send through the offset its TIMESYNC measures, and ours are already
  on its clock: answered with the host clock, the two differed by ~24000 s and once PX4's sync converged
  EKF2 dropped our estimates and landed (sitl px4, 2026-12-17). Before we have a mapping there is no answer
  (PX4 then stamps on arrival, unsynchronised), counted in ``timesync_unanswered``.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from typing import Any

from companion.mavio import Encoder
from companion.timebase import TimeMapper

__all__ = ["TimeSyncPart"]

PERIOD_US = 1_000_000


class TimeSyncPart:
    def __init__(self, enc: Encoder, mapper: TimeMapper, *, emit: Callable[[str, Any], None], counters: Any) -> None:
        self._enc = enc
        self._mapper = mapper
        self._emit = emit
        self._counters = counters
        self._sent: deque[int] = deque(maxlen=8)
        self._next_us = 0

    def maybe_request(self, host_us: int) -> None:
        """A request to the autopilot, at most once per ``PERIOD_US`` of host time."""
        if host_us < self._next_us:
            return
        self._next_us = host_us + PERIOD_US
        ts1 = host_us * 1000
        self._sent.append(ts1)
        self._emit("autopilot", self._enc.timesync(0, ts1))

    def expect_answer(self, ts1: int) -> None:
        """Take an answer echoing ``ts1`` as answering a request of ours (module docstring)."""
        self._sent.append(ts1)

    def on_message(self, msg: Any, host_us: int, link: str) -> None:
        if msg.tc1 == 0:
            t_ap_us = self._mapper.to_autopilot_us(host_us)
            if t_ap_us is None:
                self._counters["timesync_unanswered"] += 1
                return
            self._emit(link, self._enc.timesync(t_ap_us * 1000, int(msg.ts1)))
        elif int(msg.ts1) in self._sent:
            self._mapper.observe_timesync(int(msg.ts1), int(msg.tc1), host_us * 1000)
