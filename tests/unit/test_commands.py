"""The EKF source-set command (companion/commands.py), sans-I/O: ACK, refusal, timeout, retries, give-up."""

from __future__ import annotations

from collections import Counter
from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.commands import SourceSetCommander


class _Ack:
    def __init__(self, result: int) -> None:
        self.result = result
        self.command = mav2.MAV_CMD_SET_EKF_SOURCE_SET


class _Log:
    def __init__(self) -> None:
        self.events: list[tuple[str, dict[str, Any]]] = []

    def info(self, event: str, **kw: Any) -> None:
        self.events.append((event, kw))

    warning = info


@pytest.fixture
def box() -> dict[str, Any]:
    sent: list[tuple[int, float]] = []
    texts: list[tuple[str, str]] = []
    counters: Counter[str] = Counter()
    cmd = SourceSetCommander(encode=lambda attempt, s: (attempt, s), send=sent.append,
                             text=lambda sev, t: texts.append((sev, t)), log=_Log(), counters=counters,
                             retries=lambda: 2, ack_timeout_us=lambda: 1_000_000)  # fmt: skip
    return {"cmd": cmd, "sent": sent, "texts": texts, "counters": counters}


def test_accepted(box: dict[str, Any]) -> None:
    """GIVEN a request WHEN ACCEPTED THEN acknowledged and said once; the same request again sends nothing."""
    cmd = box["cmd"]
    cmd.request(2, "GNSS outage", 10)
    assert box["sent"] == [(0, 2.0)] and cmd.pending is not None
    cmd.on_ack(_Ack(mav2.MAV_RESULT_ACCEPTED))
    assert cmd.acked == 2 and cmd.pending is None
    assert box["texts"] == [("notice", "Nav: EKF source set 2 (GNSS outage)")]
    cmd.request(2, "again", 20)
    assert len(box["sent"]) == 1


def test_in_progress_keeps_waiting_then_timeout_resends(box: dict[str, Any]) -> None:
    """GIVEN IN_PROGRESS WHEN the ACK timeout passes THEN resent with the attempt number in param2."""
    cmd = box["cmd"]
    cmd.request(2, "GNSS outage", 0)
    cmd.on_ack(_Ack(mav2.MAV_RESULT_IN_PROGRESS))
    cmd.retry(999_999)
    assert len(box["sent"]) == 1
    cmd.retry(1_000_000)
    assert box["sent"] == [(0, 2.0), (1, 2.0)]


def test_refused_retried_then_given_up(box: dict[str, Any]) -> None:
    """GIVEN a refusing autopilot WHEN retried THEN resent at once up to the retries, then given up: error
    STATUSTEXT, counter, nothing pending, nothing acknowledged."""
    cmd = box["cmd"]
    t0 = 5_000_000_000  # host monotonic µs (a refused command is due again at once: sent_us = 0)
    cmd.request(2, "GNSS outage", t0)
    for k in range(3):
        cmd.on_ack(_Ack(mav2.MAV_RESULT_DENIED))
        cmd.retry(t0 + 10 + k)
    assert [a for a, _ in box["sent"]] == [0, 1, 2]
    assert cmd.pending is None and cmd.acked is None
    assert box["counters"]["ekf_source_failed"] == 1
    assert box["texts"][-1] == ("error", "Nav: EKF source set 2 not acknowledged: refused (2)")  # MAV_RESULT_DENIED


def test_silence_gives_up_after_the_retries(box: dict[str, Any]) -> None:
    """GIVEN no answer at all WHEN the timeouts pass THEN retries resends, then given up as unacknowledged."""
    cmd = box["cmd"]
    cmd.request(1, "GNSS trusted again", 0)
    for k in range(1, 5):
        cmd.retry(k * 1_000_000)
    assert len(box["sent"]) == 3 and cmd.pending is None
    assert box["texts"][-1] == ("error", "Nav: EKF source set 1 not acknowledged: no COMMAND_ACK after 3 attempts")


def test_new_set_replaces_a_pending_one_and_forget(box: dict[str, Any]) -> None:
    """GIVEN set 2 pending WHEN set 1 is requested THEN it replaces it (attempts from 0); forget() clears all."""
    cmd = box["cmd"]
    cmd.request(2, "GNSS outage", 0)
    cmd.request(1, "GNSS trusted again", 5)
    assert box["sent"] == [(0, 2.0), (0, 1.0)] and cmd.wanted == 1
    cmd.on_ack(_Ack(mav2.MAV_RESULT_ACCEPTED))
    assert cmd.acked == 1
    cmd.forget()
    assert (cmd.wanted, cmd.acked, cmd.pending) == (None, None, None)


def test_no_autopilot_to_address(box: dict[str, Any]) -> None:
    """GIVEN an encoder that has no target yet WHEN requested THEN nothing is sent and it stays pending."""
    sent: list[Any] = []
    cmd = SourceSetCommander(encode=lambda a, s: None, send=sent.append, text=lambda *a: None, log=_Log(),
                             counters=Counter(), retries=lambda: 2, ack_timeout_us=lambda: 1)  # fmt: skip
    cmd.request(2, "GNSS outage", 0)
    assert sent == [] and cmd.pending is not None and cmd.pending.attempts == 0
