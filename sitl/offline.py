"""``sitl replay --offline``: the same source fed straight into the service's processing core.

No sockets and no wall clock: the scripted autopilot (the same :class:`sitl.replay.ScriptedAutopilot`
and :class:`sitl.replay.Player` the online replay uses) and the service's sans-I/O
:class:`companion.service.Core` exchange packed MAVLink bytes through two in-memory queues, on a
virtual clock that follows sensor time. Every byte goes through pymavlink's encoder and parser as on
the wire, so the estimates are the ones the running service sends for the same input (a test checks
online == offline).
"""

from __future__ import annotations

import json
import math
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

from companion.config import Config, build_config
from companion.logs import QuietLog
from companion.service import TICK_S, Core
from sitl.replay import Player, ReplayResult, ScriptedAutopilot, _mav, finish
from sitl.replay_source import ReplayInput

TICK_US = round(TICK_S * 1e6)  # the service's ticker period, in the core's host µs


class _Pipe:
    """A datagram 'transport' that queues packed bytes for the other side."""

    def __init__(self) -> None:
        self.queue: deque[bytes] = deque()

    def sendto(self, data: bytes, addr: Any = None) -> None:
        self.queue.append(bytes(data))

    def is_closing(self) -> bool:
        return False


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

    core = Core(cfg, log or QuietLog(), emit, filter_base=filter_base)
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
    res.score.extra["gps_delay_s"] = core.gps_delay_s()  # the MAVLink GPS lag in use at the end (estimated)
    return res


def rerun_record(records: Sequence[Path], cfg: Config, emit: Callable[[str, Any], None], *, log: Any = None,
                 filter_base: Any = None, transform: Callable[[Any], Any] | None = None) -> Core:
    """Feed a flight record (the service's ``companion-*.tlog`` files, in order) into a new service core,
    as the running service was fed: every MAVLink message it received, at its receive time, and the bytes
    of its direct serial sensors (recorded as SERIAL_CONTROL, companion/recorder.py) through the same
    drivers' parsers, so the same samples reach the core in the same order. ``emit`` gets what the core
    would have sent. Returns the core (its counters, NIS log, ...).

    Host times: a record with its ``.clock.json`` gives the core exactly the live host times (a direct-sensor
    flight then reproduces its estimates); an older record without it gives the UNIX stamps, which a
    MAVLink-only flight does not mind. The live core's TIMESYNC requests are not in the record, only the
    autopilot's answers: each answer is taken as answering a request of this core (its ts1 is the live
    core's host time, the same clock here). The ticker runs every 50 ms of host time, as in the service.
    """
    from pymavlink import mavutil

    from companion.drivers.sources import MtiSource, NmeaSource, NovatelSource, SensorSource
    from companion.recorder import SERIAL_DEVICE, clock_sidecar

    quiet = log or QuietLog()
    core = Core(cfg, quiet, emit, filter_base=filter_base)
    classes: dict[int, type[SensorSource]] = {SERIAL_DEVICE["mti"]: MtiSource, SERIAL_DEVICE["novatel"]: NovatelSource,
                                              SERIAL_DEVICE["nmea"]: NmeaSource}
    sources: dict[int, SensorSource] = {}
    own = (core.enc.sysid, core.enc.compid)
    tick: list[int | None] = [None]  # the next ticker time (host µs), carried from one file to the next

    def on_sample(sample: object) -> None:
        arrival = getattr(sample, "arrival_us", -1)
        core.on_direct_sample(sample, arrival if isinstance(arrival, int) and arrival > 0 else None)

    for rec in records:
        offset_us = 0
        side = clock_sidecar(Path(rec))
        if side.exists():
            try:
                offset_us = int(json.loads(side.read_text())["unix_minus_host_us"])
            except (OSError, ValueError, KeyError, TypeError):
                offset_us = 0
        mlog = mavutil.mavlink_connection(str(rec), dialect="ardupilotmega")
        try:
            _rerun_file(mlog, core, classes, sources, own, offset_us, on_sample, quiet, tick, transform)
        finally:
            mlog.close()
    return core


def _rerun_file(mlog: Any, core: Core, classes: dict[int, Any], sources: dict[int, Any], own: tuple[int, int],
                offset_us: int, on_sample: Callable[[object], None], quiet: Any, tick: list[int | None],
                transform: Callable[[Any], Any] | None = None) -> None:
    """One record file of :func:`rerun_record` (its loop; ``tick`` holds the next ticker time across files)."""
    while True:
        m = mlog.recv_msg()
        if m is None:
            break
        kind = m.get_type()
        if kind == "BAD_DATA":
            continue
        stamp = getattr(m, "_timestamp", 0.0)
        host_us = int(round(stamp * 1e6)) - offset_us if math.isfinite(stamp) else 0
        nxt = tick[0]
        while nxt is not None and nxt <= host_us:
            core.tick(nxt)
            nxt += TICK_US
        tick[0] = host_us if nxt is None else nxt
        mine = (m.get_srcSystem(), m.get_srcComponent()) == own
        if mine and kind == "SERIAL_CONTROL" and int(m.device) in classes:
            src = sources.get(int(m.device))
            if src is None:
                src = classes[int(m.device)]("record", int(m.baudrate) or 115200, on_sample=on_sample,
                                             log=quiet, options={})
                sources[int(m.device)] = src
            n = int(m.count)
            if n == 0:
                src.opened(host_us)
            else:
                src.feed(bytes(m.data[:n]), host_us)
            continue
        if mine:
            continue  # what the companion itself sent
        if transform is not None:
            m = transform(m)
            if m is None:
                continue
        if kind == "TIMESYNC" and int(m.tc1) != 0:
            core.expect_timesync_answer(int(m.ts1))
        core.on_message(m, host_us, "autopilot")
