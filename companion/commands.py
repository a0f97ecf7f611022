"""The EKF source-set command (ArduPilot's MAV_CMD_SET_EKF_SOURCE_SET): one typed pending command, its
COMMAND_ACK and its retries. A part of the service core (companion/service.py), sans-I/O like it: what it
sends goes through the ``send`` it is given, time is the host time it is told.

The rules (the STATUSTEXTs are in docs/operations.md):

- ``request(set, why)`` sends the command unless that set is already pending or acknowledged; a new set
  replaces a pending one (its attempts start again);
- ``on_ack``: ACCEPTED -> the set is acknowledged (STATUSTEXT "Nav: EKF source set N (why)"); IN_PROGRESS
  -> keep waiting; any other result -> retried at the next ``retry`` until ``retries`` attempts were
  refused, then given up (STATUSTEXT "Nav: EKF source set N not acknowledged: ...", counter
  ``ekf_source_failed``);
- ``retry(host_us)``: resent after ``ack_timeout_s`` without an answer, given up after ``retries``
  resends;
- ``forget()``: the autopilot restarted; nothing is wanted, pending or acknowledged.

The param2 of the command is the attempt number (0 first), so the autopilot's log tells resends apart.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mav2

__all__ = ["SourceSetCommand", "SourceSetCommander"]


@dataclass
class SourceSetCommand:
    """MAV_CMD_SET_EKF_SOURCE_SET awaiting its COMMAND_ACK (sent, retried until accepted or given up)."""

    source_set: int  # param1: 1 = GNSS, 2 = the companion (ekf_source.normal_set / outage_set)
    why: str
    attempts: int = 0
    sent_us: int = 0  # host time of the last send (0: due now)


class SourceSetCommander:
    """The source set the service wants the autopilot's EKF on, and the command that asks for it."""

    def __init__(self, *, encode: Callable[[int, float], Any], send: Callable[[Any], None],
                 text: Callable[[str, str], None], log: Any, counters: Any,
                 retries: Callable[[], int], ack_timeout_us: Callable[[], int]) -> None:  # fmt: skip
        self._encode = encode  # (attempt, source set) -> the COMMAND_LONG to the autopilot, or None
        self._send = send
        self._text = text
        self._log = log
        self._counters = counters
        self._retries = retries  # read at each use: the parameters can change in flight
        self._ack_timeout_us = ack_timeout_us
        self.wanted: int | None = None  # the set last requested
        self.acked: int | None = None  # the set the autopilot last accepted
        self.pending: SourceSetCommand | None = None

    def forget(self) -> None:
        self.wanted = self.acked = None
        self.pending = None

    def request(self, source_set: int, why: str, host_us: int) -> None:
        if self.wanted == source_set and (self.pending is not None or self.acked == source_set):
            return
        self.wanted = source_set
        self.pending = SourceSetCommand(source_set, why)
        self._send_pending(host_us)

    def on_ack(self, msg: Any) -> None:
        """A COMMAND_ACK of MAV_CMD_SET_EKF_SOURCE_SET addressed to us."""
        p = self.pending
        if p is None:
            return
        if msg.result == mav2.MAV_RESULT_ACCEPTED:
            self.acked = p.source_set
            self.pending = None
            self._log.info("ekf_source_set_ack", set=p.source_set)
            self._text("notice", f"Nav: EKF source set {p.source_set} ({p.why})")
        elif msg.result != mav2.MAV_RESULT_IN_PROGRESS:
            self._log.warning("ekf_source_set_refused", set=p.source_set, result=int(msg.result))
            if p.attempts > self._retries():
                self._give_up(p, f"refused ({int(msg.result)})")
            else:
                p.sent_us = 0  # resent at the next retry()

    def retry(self, host_us: int) -> None:
        p = self.pending
        if p is None or host_us - p.sent_us < self._ack_timeout_us():
            return
        if p.attempts > self._retries():
            self._give_up(p, f"no COMMAND_ACK after {p.attempts} attempts")
            return
        self._send_pending(host_us)

    def _send_pending(self, host_us: int) -> None:
        p = self.pending
        if p is None:
            return
        msg = self._encode(min(p.attempts, 255), float(p.source_set))
        if msg is None:  # no autopilot to address yet
            return
        p.sent_us = host_us
        p.attempts += 1
        self._log.info("ekf_source_set", set=p.source_set, attempt=p.attempts, reason=p.why)
        self._send(msg)

    def _give_up(self, p: SourceSetCommand, why: str) -> None:
        self.pending = None
        self._counters["ekf_source_failed"] += 1
        self._text("error", f"Nav: EKF source set {p.source_set} not acknowledged: {why}")
