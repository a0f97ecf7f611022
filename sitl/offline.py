"""``sitl replay --offline``: the same source fed straight into the service's processing core.

No sockets and no wall clock: the scripted autopilot (the same :class:`sitl.replay.ScriptedAutopilot`
and :class:`sitl.replay.Player` the online replay uses) and the service's sans-I/O
:class:`companion.service.Core` exchange packed MAVLink bytes through two in-memory queues, on a
virtual clock that follows sensor time. Every byte goes through pymavlink's encoder and parser as on
the wire, so the estimates are the ones the running service sends for the same input (a test checks
online == offline).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable
from typing import Any

from companion.config import Config, build_config
from companion.service import Core
from sitl.replay import Player, ReplayResult, ScriptedAutopilot, _mav, finish
from sitl.replay_source import ReplayInput

TICK_US = 50_000  # the service's ticker runs every 50 ms


class _Pipe:
    """A datagram 'transport' that queues packed bytes for the other side."""

    def __init__(self) -> None:
        self.queue: deque[bytes] = deque()

    def sendto(self, data: bytes, addr: Any = None) -> None:
        self.queue.append(bytes(data))

    def is_closing(self) -> bool:
        return False


class _QuietLog:
    """A structlog-shaped logger that drops everything (offline batch runs need no log lines)."""

    def __getattr__(self, _name: str) -> Any:
        return lambda *a, **k: None


def offline_config(overrides: dict[str, Any] | None = None, sets: Iterable[str] = ()) -> Config:
    """The service's default configuration with the recorder off (nothing to record offline), then
    ``overrides`` (e.g. a source's lever arm), then ``--set section.key=value`` texts, which win."""
    sets = list(sets)
    given = {text.partition("=")[0].strip() for text in sets}
    values: dict[str, Any] = {"recorder.enabled": False}
    values.update(overrides or {})
    return build_config(overrides={k: v for k, v in values.items() if k not in given}, sets=sets)


def run_offline(inp: ReplayInput, *, cfg: Config | None = None, log: Any = None, faults: Any = None,
                filter_base: Any = None) -> ReplayResult:
    """``faults``: a :class:`sitl.faults.FaultPlan` without link faults (those need the UDP link);
    ``filter_base``: a FilterConfig the core starts from instead of the preset's (``Core``'s argument).
    The core's counters end up in ``score.extra["core_counters"]``."""
    if faults and faults.needs_transport:
        raise ValueError("link faults need the UDP link (run online)")
    cfg = cfg or offline_config(inp.service_settings())
    to_service, to_autopilot = _Pipe(), _Pipe()
    proto = ScriptedAutopilot(inp)
    proto.transport = to_service
    clock_us = [inp.span_us[0]]

    def emit(dest: str, msg: Any) -> None:
        if dest in ("all", "autopilot"):
            to_autopilot.queue.append(core.enc.pack(msg))

    core = Core(cfg, log or _QuietLog(), emit, filter_base=filter_base)
    service_parser = _mav()
    service_parser.srcSystem = 0

    def deliver() -> None:
        # alternate until both directions are drained: answers reach the other side before the next sample
        while to_service.queue or to_autopilot.queue:
            while to_service.queue:
                for m in service_parser.parse_buffer(to_service.queue.popleft()) or []:
                    if m.get_type() != "BAD_DATA":
                        core.on_message(m, clock_us[0], "autopilot")
            while to_autopilot.queue:
                proto.datagram_received(to_autopilot.queue.popleft(), ("127.0.0.1", 0))

    def clock_s() -> float:
        return clock_us[0] / 1e6

    proto.clock = clock_s  # receive stamps on the virtual clock, so latency and gaps are in sensor time
    player = Player(proto, faults)
    player.handshake()
    deliver()
    next_tick = player.t_start
    while not player.done:
        due = min(player.next_us, next_tick)
        clock_us[0] = due
        if due == next_tick:
            core.tick(due)
            next_tick += TICK_US
            deliver()
        if not player.done and player.next_us <= due:
            player.play_until(player.next_us, clock_s)
            deliver()
    core.tick(clock_us[0] + TICK_US)
    deliver()
    res = finish(proto, player, faults, mode="offline")
    res.score.extra["core_counters"] = dict(core.counters)
    res.score.extra["nis_median"] = core.nis_medians()
    return res
