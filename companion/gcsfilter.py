"""What of the autopilot's traffic goes on to the ground station (issue 17). Pure logic, no I/O.

The service asks the autopilot for 100 Hz IMU and 25-50 Hz attitude for itself; forwarded as they are,
that is about 13 kB/s, and a 57,600-baud telemetry radio carries about 5.7 kB/s. So on the way to the
GCS link (``link.gcs_forward_hz``, parsed by :func:`parse_forward_hz`; the default and why it is what
it is are at that key in companion/config.py):

- a message type listed with a rate is forwarded at most at that rate, per sender (system, component),
  ``0`` = not forwarded; ``*`` sets a rate for every type not listed; a type not listed (and no ``*``)
  passes at its own rate. An empty setting forwards everything;
- a message addressed to the companion itself (target_system and target_component ours, e.g. the
  COMMAND_ACKs of its SET_MESSAGE_INTERVAL requests) is never forwarded;
- each sender's sequence numbers are closed up over what was left out here (a frame passes with
  ``seq - left_out``, the CRC recomputed, :func:`companion.mavio.with_seq`), so the GCS's packet-loss
  figure counts what was lost, not what was filtered; a loss between the autopilot and the companion
  still shows as a gap. A rewritten frame loses the autopilot's signature (a GCS link that signs signs
  it again with its own key).

The rate limit keeps a due time per (sender, type): a message at or after it passes and the due time
advances by one period, so a 100 Hz stream limited to 4 Hz gives 4 Hz on average, without bursts after
a silence.
"""

from __future__ import annotations

import math
from collections import Counter
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.mavio import with_seq

_NAMES = frozenset(t.msgname for t in mav2.mavlink_map.values())


def parse_forward_hz(text: str) -> dict[str, float]:
    """``"HIGHRES_IMU=1, ATTITUDE=4, *=10"`` -> {type: max rate in Hz}; ValueError saying what is wrong."""
    rates: dict[str, float] = {}
    for part in text.split(","):
        item = part.strip()
        if not item:
            continue
        name, sep, value = (s.strip() for s in item.partition("="))
        name = name.upper()
        if not sep or (name != "*" and name not in _NAMES):
            raise ValueError(f"{item!r}: expected MESSAGE_NAME=HZ with a MAVLink message name (or * for the "
                             "others), e.g. HIGHRES_IMU=1")
        try:
            hz = float(value)
        except ValueError:
            hz = math.nan
        if not (math.isfinite(hz) and hz >= 0.0):
            raise ValueError(f"{item!r}: the rate must be a number of Hz >= 0 (0 = not forwarded)")
        rates[name] = hz
    return rates


class GcsForward:
    """Decides, per frame from the autopilot link, what the GCS link is sent (see the module docstring)."""

    def __init__(self, rates_hz: dict[str, float], counters: Counter[str]) -> None:
        self.period_us = {k: (0 if hz <= 0 else round(1e6 / hz)) for k, hz in rates_hz.items()}
        self.counters = counters
        self._due_us: dict[tuple[int, int, str], int] = {}
        self._left_out: dict[tuple[int, int], int] = {}  # per sender, mod 256

    def _period_us(self, kind: str) -> int | None:
        """None: no limit; 0: never; else the shortest interval between two forwarded messages."""
        p = self.period_us.get(kind)
        return self.period_us.get("*") if p is None else p

    def _passes(self, m: Any, host_us: int, own: tuple[int, int]) -> bool:
        kind = m.get_type()
        ts, tc = getattr(m, "target_system", None), getattr(m, "target_component", None)
        if (ts, tc) == own:
            self.counters["gcs_not_forwarded_ours"] += 1
            return False
        period = self._period_us(kind)
        if period is None:
            return True
        if period == 0:
            self.counters["gcs_not_forwarded_type"] += 1
            return False
        key = (m.get_srcSystem(), m.get_srcComponent(), kind)
        due = self._due_us.get(key)
        if due is not None and host_us < due:
            self.counters["gcs_rate_limited"] += 1
            return False
        self._due_us[key] = host_us + period if due is None or host_us - due >= period else due + period
        return True

    def frame(self, m: Any, host_us: int, own: tuple[int, int]) -> bytes | None:
        """The bytes to send the GCS for message ``m`` received at ``host_us`` (None: not forwarded).
        ``own`` is the companion's (system id, component id)."""
        sender = (m.get_srcSystem(), m.get_srcComponent())
        if not self._passes(m, host_us, own):
            self._left_out[sender] = (self._left_out.get(sender, 0) + 1) % 256
            return None
        buf = bytes(m.get_msgbuf())
        left = self._left_out.get(sender, 0)
        if left == 0:
            return buf
        out = with_seq(buf, m.get_seq() - left)
        if out is None:  # not a whole known frame (cannot happen for a parsed message): as it came
            self.counters["gcs_reseq_failed"] += 1
            return buf
        return out


__all__ = ["GcsForward", "parse_forward_hz"]
