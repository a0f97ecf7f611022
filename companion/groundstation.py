"""What a ground station may ask of the companion itself: its parameters (PARAM_REQUEST_LIST / READ / SET,
companion.params), the commands addressed to it (COMMAND_LONG: REQUEST_MESSAGE of its HEARTBEAT, the rest
UNSUPPORTED) and MAVLink FTP (answered at once, companion.ftp), under the ``security.param_sysids`` policy
(companion.access: who may set parameters or command it; a refused sender is counted, logged and told in a
STATUSTEXT, not on every message of a flood). A part of the service core (companion/service.py), sans-I/O like
it: replies go through the ``emit`` it is given, to the link the request came on ("all" for a changed
parameter, so every ground station sees it).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.access import RefusalNotices, refusal
from companion.config import Config, Value
from companion.mavio import Encoder
from companion.params import ParamServer, ParamValue

__all__ = ["GroundStationPart"]


class GroundStationPart:
    """Parameters, commands and FTP for the ground stations (module docstring)."""

    def __init__(self, cfg: Config, enc: Encoder, *, emit: Callable[[str, Any], None],
                 text: Callable[[str, str], None], reject: Callable[..., None], log: Any, counters: Any,
                 param_check: Callable[[str, Value], str], host_us: Callable[[], int],
                 autopilot_sysid: Callable[[], int | None]) -> None:  # fmt: skip
        self._cfg = cfg
        self.enc = enc
        self._emit = emit
        self._text = text
        self._reject = reject
        self._log = log
        self._counters = counters
        self._host_us = host_us
        self._autopilot_sysid = autopilot_sysid
        self.params = ParamServer(cfg, check=param_check)
        self.refusal_notices = RefusalNotices()  # security.param_sysids refusals: which are logged and said

    def addressed_to_us(self, msg: Any) -> tuple[bool, bool]:
        """(for us, broadcast) from the message's target fields."""
        ts = getattr(msg, "target_system", None)
        tc = getattr(msg, "target_component", None)
        if ts is None:
            return False, True
        mine_sys = ts in (0, self.enc.sysid)
        if not mine_sys:
            return False, False
        if tc is None or tc == 0:
            return True, True
        return tc == self.enc.compid, False

    def _refusal(self, msg: Any, link: str) -> str:
        """security.param_sysids, by link and system id (companion.access): "" or why the sender may not
        set parameters or command the companion."""
        return refusal(str(self._cfg["security.param_sysids"]), link, msg.get_srcSystem(), self._autopilot_sysid())

    def _refuse_sender(self, kind: str, what: str, msg: Any, link: str, why: str) -> None:
        """Count a refused sender; log it (sender and link) and say it in a STATUSTEXT when
        companion.access.RefusalNotices says so (not every message of a flood)."""
        reason = f"{kind.lower()}_sysid_refused"
        self._counters[reason] += 1
        sysid, compid = msg.get_srcSystem(), msg.get_srcComponent()
        if self.refusal_notices.due((link, sysid, compid), self._host_us()):
            self._log.warning("change_refused", message=kind, what=what, sysid=sysid, compid=compid, link=link,
                             why=why, count=self._counters[reason])
            self._text("warning", f"Nav: {what}: refused, {why}")

    def on_message(self, msg: Any, link: str) -> None:
        """A message of a ground station's, or one the autopilot's link carried that is not navigation data:
        parameters, commands to the companion, FTP (what is not addressed to us is ignored)."""
        kind = msg.get_type()
        if kind not in ("PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET", "COMMAND_LONG",
                        "FILE_TRANSFER_PROTOCOL"):
            return
        mine, _bcast = self.addressed_to_us(msg)
        if not mine:
            return
        sender = {"sysid": msg.get_srcSystem(), "compid": msg.get_srcComponent(), "link": link}
        if kind == "PARAM_REQUEST_LIST":
            for one in self.params.all():
                self._emit(link, self.enc.param_value(one.param_id, one.value, one.param_type, one.count, one.index))
        elif kind == "PARAM_REQUEST_READ":
            pv: ParamValue | None = self.params.read(msg.param_id, int(msg.param_index))
            if pv is None:
                self._reject("param_unknown", param=msg.param_id)
                return
            self._emit(link, self.enc.param_value(pv.param_id, pv.value, pv.param_type, pv.count, pv.index))
        elif kind == "PARAM_SET" and (denied := self._refusal(msg, link)):
            # security.param_sysids: the value stays, the sender is told (PARAM_VALUE + STATUSTEXT)
            pv = self.params.read(msg.param_id, -1)
            self._refuse_sender(kind, str(msg.param_id).rstrip("\x00")[:16], msg, link, denied)
            if pv is not None:
                self._emit(link, self.enc.param_value(pv.param_id, pv.value, pv.param_type, pv.count, pv.index))
        elif kind == "PARAM_SET":
            pv, why = self.params.set(msg.param_id, float(msg.param_value))
            pid = str(msg.param_id).rstrip("\x00")[:16]
            if why:
                self._log.warning("param_set_refused", param=pid, value=float(msg.param_value), why=why, **sender)
                self._text("warning", f"Nav: {why}"[:200])
            if pv is None:
                return
            if not why:
                self._log.info("param_set", param=pid, value=pv.value, **sender)
                by = f"{sender['sysid']}/{sender['compid']} ({link})"
                self._text("info", f"Nav: {pv.param_id} set to {pv.value:g} by {by}")
            self._emit("all", self.enc.param_value(pv.param_id, pv.value, pv.param_type, pv.count, pv.index))
        elif kind == "FILE_TRANSFER_PROTOCOL" and msg.target_component == self.enc.compid:
            self._on_ftp(msg, link, sender)
        elif kind == "COMMAND_LONG" and msg.target_component == self.enc.compid:
            # commands addressed to the companion itself: acknowledge what we support
            result = mav2.MAV_RESULT_UNSUPPORTED
            if denied := self._refusal(msg, link):
                self._refuse_sender(kind, f"command {int(msg.command)}", msg, link, denied)
                result = mav2.MAV_RESULT_DENIED
            elif msg.command == mav2.MAV_CMD_REQUEST_MESSAGE and int(msg.param1) == mav2.MAVLINK_MSG_ID_HEARTBEAT:
                self._emit(link, self.enc.heartbeat())
                result = mav2.MAV_RESULT_ACCEPTED
            self._emit(link, self.enc.command_ack(msg.command, result, msg.get_srcSystem(), msg.get_srcComponent()))

    def _on_ftp(self, msg: Any, link: str, sender: dict[str, Any]) -> None:
        """MAVLink FTP to the companion: nothing is served, every request is answered at once (companion.ftp),
        so that a ground station falls back to PARAM_REQUEST_LIST without its time-out."""
        from companion import ftp

        answer = ftp.reply(msg.payload)
        if answer is None:
            return
        payload, opcode, error = answer
        self._counters["ftp_answered"] += 1
        n = self._counters["ftp_answered"]
        if n == 1 or math.log10(n).is_integer():
            self._log.info("ftp_answered", count=n, request=int(bytes(msg.payload)[3]), path=ftp.path_of(msg.payload),
                          reply="ACK" if opcode == ftp.ACK else "NAK", error=error, **sender)
        self._emit(link, self.enc.ftp(msg.get_srcSystem(), msg.get_srcComponent(), payload))
