"""The host monotonic clock, in one place: the links and the serial drivers stamp what they receive with it.
``Core`` never reads it (it is fed times), so a record replays at any speed."""

from __future__ import annotations

import time


def host_now_us() -> int:
    """The host monotonic clock in microseconds: the time base of every received message and direct sample."""
    return time.monotonic_ns() // 1000
