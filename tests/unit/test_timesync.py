"""TIMESYNC both ways (companion/timesync.py), sans-I/O, through the real encoder and parser."""

from __future__ import annotations

from collections import Counter
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.mavio import Encoder
from companion.timebase import TimeMapper
from companion.timesync import TimeSyncPart


class _Ts:
    def __init__(self, tc1: int, ts1: int) -> None:
        self.tc1, self.ts1 = tc1, ts1


def _part() -> tuple[TimeSyncPart, TimeMapper, list[tuple[str, Any]], Counter[str]]:
    enc, mapper = Encoder(1, 197), TimeMapper()
    out: list[tuple[str, Any]] = []
    rx = mav2.MAVLink(None)
    counters: Counter[str] = Counter()

    def emit(dest: str, msg: Any) -> None:
        out.extend((dest, m) for m in rx.parse_buffer(msg.pack(enc.mav)) or [])

    return TimeSyncPart(enc, mapper, emit=emit, counters=counters), mapper, out, counters


def test_requests_once_a_second_and_only_our_answers_count() -> None:
    """GIVEN requests at 0.0, 0.5 and 1.0 s WHEN asked THEN two are sent (1 s apart); an answer to one of them
    maps the clocks, an answer to a ts1 we never sent does not."""
    part, mapper, out, _ = _part()
    host0 = 5_000_000_000
    for dt in (0, 500_000, 1_000_000):
        part.maybe_request(host0 + dt)
    assert [m.ts1 for _, m in out] == [host0 * 1000, (host0 + 1_000_000) * 1000]
    assert all(m.tc1 == 0 and dest == "autopilot" for dest, m in out)
    part.on_message(_Ts(tc1=123_000_000_000, ts1=999), host0 + 2_000, "autopilot")  # not ours
    assert mapper.to_autopilot_us(host0) is None
    part.on_message(_Ts(tc1=123_000_000_000, ts1=host0 * 1000), host0 + 2_000, "autopilot")
    t_ap = mapper.to_autopilot_us(host0 + 1_000)
    assert t_ap is not None and abs(t_ap - 123_000_000) <= 1


def test_autopilot_requests_answered_on_its_clock() -> None:
    """GIVEN no mapping WHEN the autopilot asks THEN no answer, counted; once mapped THEN the answer carries our
    clock as the autopilot's (ns) and echoes ts1, on the link it came from."""
    part, _, out, counters = _part()
    host0 = 5_000_000_000
    part.on_message(_Ts(tc1=0, ts1=42), host0, "autopilot")
    assert out == [] and counters["timesync_unanswered"] == 1
    part.expect_answer(7_000)  # a recorded request of the live core
    part.on_message(_Ts(tc1=50_000_000_000, ts1=7_000), 7, "autopilot")
    part.on_message(_Ts(tc1=0, ts1=43), 1_000_007, "autopilot")
    (dest, ans), = out
    assert dest == "autopilot" and ans.ts1 == 43 and abs(ans.tc1 - 51_000_000_000) <= 2_000
