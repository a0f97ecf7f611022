"""``sitl replay``: the scripted autopilot that plays a scenario or a real log to the service.

It plays the autopilot's side of the MAVLink link over real loopback UDP (the service listens with
``udpin``): HIGHRES_IMU, ATTITUDE_QUATERNION, GPS_RAW_INT (repeated at the request rate with the same
``time_usec`` as ArduPilot does), HEARTBEAT, SYSTEM_TIME and GPS_GLOBAL_ORIGIN at the recorded rates,
paced in real time or at a speed-up factor; it answers what the service asks as an autopilot does
(TIMESYNC, MAV_CMD_REQUEST_MESSAGE, MAV_CMD_SET_MESSAGE_INTERVAL, MAV_CMD_SET_EKF_SOURCE_SET,
SET_GPS_GLOBAL_ORIGIN, each with COMMAND_ACK where the protocol has one) and records everything the
service sends back. ``--offline`` feeds the same source straight into the service's processing core,
without sockets.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import gc
import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from companion.clitools import entry_point
from estimator.baro import pressure_pa
from sitl.replay_source import ReplayInput, load_source, parse_outage
from sitl.scoring import Estimates, Score, figure, score, table, write_csv

AUTOPILOT_SYSID = 1
AUTOPILOT_COMPID = 1


def _mav() -> Any:
    from pymavlink.dialects.v20 import ardupilotmega as mavlink2

    m = mavlink2.MAVLink(None, srcSystem=AUTOPILOT_SYSID, srcComponent=AUTOPILOT_COMPID)
    m.robust_parsing = True
    return m


def _deg_e7(x: float) -> int:
    return int(round(x * 1e7))


def build_timeline(inp: ReplayInput, mav: Any) -> list[tuple[int, Any]]:
    """(t_us, message) for every message the autopilot streams, in time order."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink2

    ev: list[tuple[int, int, Any]] = []
    for s in inp.imu:
        a, g = s.acc_body_mps2, s.gyro_body_radps
        ev.append((s.t_us, 0, mav.highres_imu_encode(
            s.t_us, float(a[0]), float(a[1]), float(a[2]), float(g[0]), float(g[1]), float(g[2]),
            0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0x3F)))
    last_gyro = np.zeros(3)
    imu_t = np.array([s.t_us for s in inp.imu], dtype=np.int64)
    for att in inp.attitude:
        q = att.q_ned_from_body_wxyz
        k = int(np.searchsorted(imu_t, att.t_us, side="right")) - 1
        last_gyro = inp.imu[k].gyro_body_radps if k >= 0 else last_gyro
        ev.append((att.t_us, 1, mav.attitude_quaternion_encode(
            att.t_us // 1000, float(q[0]), float(q[1]), float(q[2]), float(q[3]),
            float(last_gyro[0]), float(last_gyro[1]), float(last_gyro[2]))))
    for fix in inp.gnss:
        ev.append((fix.t_us, 2, gps_raw_int(mav, fix)))
    for b in inp.baro:  # as ArduPilot streams it: absolute pressure in hPa, temperature in cdegC
        ev.append((b.t_us, 5, mav.scaled_pressure_encode(
            b.t_us // 1000, pressure_pa(b.alt_m) / 100.0, 0.0, 2000)))
    t0, t1 = inp.span_us
    t0 -= t0 % 1_000_000
    for t in range(t0, t1 + 1, 1_000_000):
        ev.append((t, 3, mav.heartbeat_encode(
            mavlink2.MAV_TYPE_HELICOPTER,
            mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA if inp.autopilot == "ardupilot" else mavlink2.MAV_AUTOPILOT_PX4,
            mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 0, mavlink2.MAV_STATE_ACTIVE)))
        ev.append((t, 4, mav.system_time_encode(0, t // 1000)))
    ev.sort(key=lambda e: (e[0], e[1]))
    return [(t, m) for t, _, m in ev]


def gps_raw_int(mav: Any, g: Any) -> Any:
    vel = g.vel_ned_mps
    if vel is not None:
        v_h = math.hypot(float(vel[0]), float(vel[1]))
        vel_cms = min(int(round(v_h * 100)), 65534)
        cog = int(round(math.degrees(math.atan2(float(vel[1]), float(vel[0]))) % 360 * 100)) % 36000
    else:
        vel_cms, cog = 65535, 65535

    def dop(x: float) -> int:
        return 65535 if not math.isfinite(x) else min(int(round(x * 100)), 65534)

    def mm(x: float) -> int:
        return 0 if not math.isfinite(x) else min(int(round(x * 1000)), 2**32 - 1)

    return mav.gps_raw_int_encode(
        g.t_us, int(g.fix_type), _deg_e7(g.lat_deg), _deg_e7(g.lon_deg), int(round(g.alt_m * 1000)),
        dop(g.hdop), dop(g.vdop), vel_cms, cog, 255 if g.num_sats < 0 else min(g.num_sats, 254),
        0, mm(g.h_acc_m), mm(g.v_acc_m), mm(g.vel_acc_mps), 0, 0)


@dataclass(slots=True)
class Received:
    wall_s: float
    msg: Any


@dataclass(slots=True)
class AutopilotState:
    origin_set: bool
    source_set: int = 1
    interval_requests: dict[int, float] = field(default_factory=dict)
    commands: list[tuple[int, list[float]]] = field(default_factory=list)
    source_set_changes: list[tuple[float, int]] = field(default_factory=list)


class ScriptedAutopilot(asyncio.DatagramProtocol):
    """The autopilot end of a UDP link: streams the timeline and answers the service."""

    def __init__(self, inp: ReplayInput, on_rx: Callable[[Received], None] | None = None) -> None:
        self.inp = inp
        self.mav = _mav()
        self.rx_mav = _mav()
        self.transport: Any = None
        self.received: list[Received] = []
        self.raw_rx: list[tuple[float, bytes]] = []
        self.state = AutopilotState(origin_set=inp.origin is not None)
        self.origin = inp.origin
        self.now_us = inp.span_us[0]
        self.service_seen = asyncio.Event()
        self.bad_rx = 0
        self.on_rx = on_rx
        self.clock: Callable[[], float] = time.monotonic  # receive stamps (offline: the virtual clock)
        self.rx_filter: Callable[[bytes], bool] | None = None  # sitl.faults: False drops the datagram (link lost)
        self.last_estimate: tuple[float, int] | None = None  # (wall s, sensor µs) of the newest estimate

    # -- sending --------------------------------------------------------------------------------
    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport

    def send(self, msg: Any) -> None:
        if self.transport is None or self.transport.is_closing():
            return
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        self.transport.sendto(buf)

    def send_origin(self) -> None:
        if self.origin is None:
            return
        o = self.origin
        self.send(self.mav.gps_global_origin_encode(
            _deg_e7(math.degrees(o.lat_rad)), _deg_e7(math.degrees(o.lon_rad)), int(round(o.alt_m * 1000)),
            self.now_us))

    # -- receiving ------------------------------------------------------------------------------
    def datagram_received(self, data: bytes, addr: tuple[str | Any, int]) -> None:
        if self.rx_filter is not None and not self.rx_filter(data):
            return
        wall = self.clock()
        self.raw_rx.append((wall, data))
        for m in self.rx_mav.parse_buffer(data) or []:
            if m.get_type() == "BAD_DATA":
                self.bad_rx += 1
                continue
            rec = Received(wall, m)
            self.received.append(rec)
            if m.get_type() == "VISION_POSITION_ESTIMATE":
                self.last_estimate = (wall, int(m.usec))
            elif m.get_type() == "ODOMETRY":  # the PX4 output (or VPE off): same sensor-time stamp
                self.last_estimate = (wall, int(m.time_usec))
            self.service_seen.set()
            self._answer(m)
            if self.on_rx is not None:
                self.on_rx(rec)

    def _ack(self, m: Any, command: int, result: int) -> None:
        self.send(self.mav.command_ack_encode(command, result, 0, 0, m.get_srcSystem(), m.get_srcComponent()))

    def _answer(self, m: Any) -> None:
        from pymavlink.dialects.v20 import ardupilotmega as mavlink2

        t = m.get_type()
        if t == "TIMESYNC" and m.tc1 == 0:
            self.send(self.mav.timesync_encode(self.now_us * 1000, m.ts1))
        elif t == "COMMAND_LONG" and m.target_system in (0, AUTOPILOT_SYSID):
            params = [m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7]
            self.state.commands.append((m.command, params))
            if m.command == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL:
                self.state.interval_requests[int(m.param1)] = float(m.param2)
                self._ack(m, m.command, mavlink2.MAV_RESULT_ACCEPTED)
            elif m.command == mavlink2.MAV_CMD_REQUEST_MESSAGE:
                wanted = int(m.param1)
                if wanted == mavlink2.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN:
                    if self.origin is None:
                        self._ack(m, m.command, mavlink2.MAV_RESULT_FAILED)
                    else:
                        self._ack(m, m.command, mavlink2.MAV_RESULT_ACCEPTED)
                        self.send_origin()
                else:
                    self._ack(m, m.command, mavlink2.MAV_RESULT_ACCEPTED)
            elif m.command == mavlink2.MAV_CMD_SET_EKF_SOURCE_SET:
                wanted_set = int(m.param1)
                ok = wanted_set in (1, 2, 3)
                if ok and wanted_set != self.state.source_set:
                    self.state.source_set = wanted_set
                    self.state.source_set_changes.append((self.now_us / 1e6, wanted_set))
                self._ack(m, m.command, mavlink2.MAV_RESULT_ACCEPTED if ok else mavlink2.MAV_RESULT_DENIED)
            else:
                self._ack(m, m.command, mavlink2.MAV_RESULT_UNSUPPORTED)
        elif t == "SET_GPS_GLOBAL_ORIGIN" and m.target_system in (0, AUTOPILOT_SYSID):
            from estimator.geodesy import Origin

            if self.origin is None:  # ArduPilot accepts the origin once
                self.origin = Origin.from_deg(m.latitude * 1e-7, m.longitude * 1e-7, m.altitude * 1e-3)
            self.send_origin()

    def error_received(self, exc: Exception) -> None:  # ICMP port unreachable before the service binds
        pass


def collect_estimates(received: list[Received]) -> tuple[Estimates, list[str]]:
    """VISION_POSITION_ESTIMATE (or ODOMETRY when no VPE) and VISION_SPEED_ESTIMATE from the record."""
    vpe = [r for r in received if r.msg.get_type() == "VISION_POSITION_ESTIMATE"]
    use_odo = not vpe
    rows = vpe or [r for r in received if r.msg.get_type() == "ODOMETRY"]
    t, pos, sig, rc, wall, var_ne = [], [], [], [], [], []
    for r in rows:
        m = r.msg
        t.append(m.usec if not use_odo else m.time_usec)
        pos.append((m.x, m.y, m.z))
        cov = m.covariance if not use_odo else m.pose_covariance
        ok = bool(cov) and math.isfinite(cov[0])
        sig.append(math.sqrt(cov[0] + cov[6] + cov[11]) if ok else math.nan)
        var_ne.append((cov[0], cov[6]) if ok else (math.nan, math.nan))
        rc.append(m.reset_counter)
        wall.append(r.wall_s)
    vse = [r.msg for r in received if r.msg.get_type() == "VISION_SPEED_ESTIMATE"]
    est = Estimates(
        np.array(t, dtype=np.int64),
        np.array(pos, dtype=np.float64).reshape(-1, 3),
        np.array(sig, dtype=np.float64),
        np.array(rc, dtype=np.int64),
        np.array(wall, dtype=np.float64),
        np.array([m.usec for m in vse], dtype=np.int64),
        np.array([(m.x, m.y, m.z) for m in vse], dtype=np.float64).reshape(-1, 3),
        np.array(var_ne, dtype=np.float64).reshape(-1, 2),
    )
    return est, statustexts(received)


class StatusTextJoiner:
    """Joins the chunks of a long STATUSTEXT (MAVLink 2: the same non-zero ``id``, ``chunk_seq`` 0, 1, ...)
    back into one text. :meth:`feed` returns the (severity, text) completed by a message: a chunk shorter
    than 50 characters ends its text, a new text from the same component ends the one before;
    :meth:`flush` returns what is still open (a text whose last chunk was exactly 50 characters)."""

    CHUNK_CHARS = 50

    def __init__(self) -> None:
        self._open: dict[int, tuple[int, int, str]] = {}  # component -> (id, severity, text so far)

    def feed(self, m: Any) -> list[tuple[int, str]]:
        comp, text_id = m.get_srcComponent(), int(getattr(m, "id", 0))
        done: list[tuple[int, str]] = []
        held = self._open.pop(comp, None)
        if held is not None and (held[0] != text_id or getattr(m, "chunk_seq", 0) == 0):
            done.append(held[1:])  # a new text: the open one gets no more chunks
            held = None
        severity, text = (held[1], held[2] + m.text) if held is not None else (int(m.severity), m.text)
        if text_id and len(m.text) >= self.CHUNK_CHARS:
            self._open[comp] = (text_id, severity, text)  # more may follow
        else:
            done.append((severity, text))
        return done

    def flush(self) -> list[tuple[int, str]]:
        texts = [held[1:] for held in self._open.values()]
        self._open.clear()
        return texts


def statustexts(received: list[Received]) -> list[str]:
    """STATUSTEXT messages as "severity: text", the chunks of a long text (same non-zero ``id``) joined."""
    joiner = StatusTextJoiner()
    texts = [t for r in received if r.msg.get_type() == "STATUSTEXT" for t in joiner.feed(r.msg)]
    return [f"{sev}: {text}" for sev, text in texts + joiner.flush()]


@dataclass(slots=True)
class ReplayResult:
    inp: ReplayInput
    estimates: Estimates
    score: Score
    autopilot: AutopilotState
    received: list[Received]
    raw_rx: list[tuple[float, bytes]]
    service_exit: int | None = None


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class LiveStatus:
    """One status line: mode, time in outage, reported position sigma, error against the reference."""

    def __init__(self, inp: ReplayInput, stream: Any = sys.stderr) -> None:
        self.inp = inp
        self.stream = stream
        self.tty = bool(getattr(stream, "isatty", lambda: False)())
        self.mode = "waiting"
        self.last_print = 0.0
        self.outage_start_us: int | None = None
        self.joiner = StatusTextJoiner()

    def on_rx(self, r: Received) -> None:
        m = r.msg
        t = m.get_type()
        if t == "NAMED_VALUE_FLOAT" and m.name.lower().startswith("mode"):
            self.mode = {0: "normal", 1: "outage", 2: "aligning", 3: "recovering"}.get(int(m.value), str(m.value))
        elif t == "STATUSTEXT":
            for _sev, text in self.joiner.feed(m):  # a long text arrives in 50-character chunks: one line
                self._print(f"[service] {text}", newline=True)
        elif t == "VISION_POSITION_ESTIMATE" and r.wall_s - self.last_print > (0.2 if self.tty else 5.0):
            self.last_print = r.wall_s
            ref = self.inp.reference.pos_at(np.array([m.usec]))[0]
            err = math.hypot(m.x - ref[0], m.y - ref[1]) if np.all(np.isfinite(ref)) else math.nan
            sigma = math.sqrt(m.covariance[0] + m.covariance[6]) if math.isfinite(m.covariance[0]) else math.nan
            in_out = next(((a, b) for a, b in self.inp.outages if a <= m.usec < b), None)
            jam = f"jammed {(m.usec - in_out[0]) / 1e6:5.1f} s" if in_out else "GNSS ok       "
            self._print(
                f"sensor t={m.usec / 1e6:6.1f} s  mode={self.mode:<9} {jam}  sigma_h={sigma:5.2f} m  "
                f"error_h={err:6.2f} m  reset={m.reset_counter}",
                newline=not self.tty,
            )

    def _print(self, text: str, newline: bool) -> None:
        if self.tty:
            self.stream.write("\r\x1b[2K" + text + ("\n" if newline else ""))
        else:
            self.stream.write(text + "\n")
        self.stream.flush()

    def done(self) -> None:
        for _sev, text in self.joiner.flush():
            self._print(f"[service] {text}", newline=True)
        if self.tty:
            self.stream.write("\n")


class Player:
    """Walks the timeline: what the autopilot sends up to a given sensor time (shared online/offline).

    Besides the recorded streams it repeats the last GPS fix at the rate the service asked for, with
    the same ``time_usec`` (as ArduPilot does), and sends GPS_GLOBAL_ORIGIN every 5 s once it has one.
    """

    def __init__(self, proto: ScriptedAutopilot, faults: Any = None) -> None:
        self.proto = proto
        self.timeline = build_timeline(proto.inp, proto.mav)
        if faults:  # sitl.faults.FaultPlan: IMU gaps, time jumps, reboots (play times unchanged)
            self.timeline = faults.apply_timeline(self.timeline, proto.inp.span_us[0])
        self.i = 0
        self.t_start = self.timeline[0][0]
        self.sent_at: dict[int, float] = {}  # IMU t_us -> clock of the send (for latency)
        self._last_gps: Any = None
        self._last_gps_us = 0
        self._next_origin_us = self.t_start

    @property
    def done(self) -> bool:
        return self.i >= len(self.timeline)

    @property
    def next_us(self) -> int:
        return self.timeline[self.i][0]

    def handshake(self) -> None:
        """Before the streams: a HEARTBEAT and the EKF origin, so the service knows its frame at once."""
        hb = next(m for _, m in self.timeline if m.get_type() == "HEARTBEAT")
        self.proto.send(hb)
        self.proto.send_origin()

    def play_until(self, due_us: int, clock: Callable[[], float]) -> None:
        proto, tl = self.proto, self.timeline
        while self.i < len(tl) and tl[self.i][0] <= due_us:
            t_us, msg = tl[self.i]
            proto.now_us = t_us
            kind = msg.get_type()
            if kind == "GPS_RAW_INT":
                self._last_gps, self._last_gps_us = msg, t_us
            proto.send(msg)
            if kind == "HIGHRES_IMU":
                self.sent_at[t_us] = clock()
                want = proto.state.interval_requests.get(24)
                interval_us = int(want) if want and want > 0 else 0
                if self._last_gps is not None and interval_us and t_us - self._last_gps_us >= interval_us:
                    proto.send(self._last_gps)
                    self._last_gps_us = t_us
            self.i += 1
        if proto.origin is not None and proto.now_us >= self._next_origin_us:
            proto.send_origin()
            self._next_origin_us = proto.now_us + 5_000_000

    def progress(self, bar: bool = False) -> str:
        """A progress line, or with ``bar`` a bar for a terminal (redrawn in place)."""
        frac = self.i / len(self.timeline)
        text = f"{100.0 * frac:5.1f}% (sensor clock {self.proto.now_us / 1e6:.0f} s)"
        if bar:
            n = int(round(30 * frac))
            return f"\rreplay {self.proto.inp.name} [{'#' * n}{'.' * (30 - n)}] {text}"
        return f"replay {self.proto.inp.name}: {text}"


def finish(proto: ScriptedAutopilot, player: Player, faults: Any = None, **extra: Any) -> ReplayResult:
    """Score what the service sent back (with ``faults``: estimate times mapped back onto the flight's)."""
    est, texts = collect_estimates(proto.received)
    if faults:
        est.t_us = faults.restore_times(est.t_us)
        est.vel_t_us = faults.restore_times(est.vel_t_us)
        extra["faults"] = faults.describe()
        if faults.transport is not None:
            extra["link_faults"] = dataclasses.asdict(faults.transport.stats)
    lat = None
    if extra.get("mode") != "offline":  # offline, send and receive share one virtual instant: nothing to measure
        lat = np.array([r - player.sent_at[t] for t, r in zip(est.t_us.tolist(), est.rx_wall_s.tolist(), strict=True)
                        if t in player.sent_at])
    sc = score(proto.inp, est, latencies_s=lat, statustext=texts)
    sc.extra["source_set_changes"] = proto.state.source_set_changes
    sc.extra["interval_requests"] = {str(k): v for k, v in proto.state.interval_requests.items()}
    sc.extra["bad_datagrams"] = proto.bad_rx
    sc.extra.update(extra)
    return ReplayResult(proto.inp, est, sc, proto.state, proto.received, proto.raw_rx)


async def run_online(
    inp: ReplayInput,
    host: str,
    port: int,
    *,
    speed: float,
    wait_service_s: float = 20.0,
    tail_s: float = 1.0,
    live: LiveStatus | None = None,
    progress: bool = True,
    faults: Any = None,
    max_lag_s: float | None = 0.25,
    max_service_behind_s: float | None = 0.5,
) -> ReplayResult:
    """Play ``inp`` to a service at host:port; ``faults`` is a :class:`sitl.faults.FaultPlan` (or None).

    ``max_lag_s``: when this process falls behind the replay clock by more than that (wall seconds; a
    starved process on a loaded machine), sensor time pauses instead of the backlog going out in one
    burst that the service's socket buffer would drop. Measured on a loaded 2-core machine without the
    pause: a 2.8 s and an 11.1 s (sensor time) hole in the IMU stream, which the service rightly took
    for a stopped IMU. The pause changes no sample, only when it is sent. None: never pause.

    ``max_service_behind_s``: while the service's estimates flow (one within the last 0.5 s of wall time) but
    lag more than this much sensor time behind what was sent, sensor time pauses until it catches up: a
    starved service would otherwise overflow its socket and lose samples (measured: a 24.6 s IMU hole on an
    overloaded machine). Not with ``faults`` (their time shifts and silences make the lag meaningless).
    None: never wait.
    """
    loop = asyncio.get_running_loop()
    proto = ScriptedAutopilot(inp, on_rx=live.on_rx if live else None)
    transport, _ = await loop.create_datagram_endpoint(lambda: proto, remote_addr=(host, port))
    raw = transport.get_extra_info("socket")
    if raw is not None:
        # as the service does (companion.links): a starved player must not lose what the service sent
        # (measured on a loaded 2-core machine: 30 s of estimates gone with the default 208 KiB)
        with contextlib.suppress(OSError):
            raw.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
    if faults:
        proto.transport = faults.wrap(transport, proto, speed=speed)
    player = Player(proto, faults)
    # The timeline holds every message of the flight (a 60 s scenario: about 50 000 pymavlink objects); a
    # full collection walking them paused this process for 100 ms (measured at 5x, cruise-jam60), and the
    # latency it reported was then the player's, not the service's. Frozen, the collector leaves them alone
    # (until the replay ends: a process that runs many replays, the test suite, must not keep them all).
    gc.collect()
    gc.freeze()
    try:
        # Heartbeats until the service answers (it learns our address from the first datagram).
        deadline = time.monotonic() + wait_service_s
        while not proto.service_seen.is_set():
            if time.monotonic() > deadline:
                raise TimeoutError(f"no MAVLink from the service at {host}:{port} within {wait_service_s:.0f} s")
            player.handshake()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(proto.service_seen.wait(), 0.25)
        wall0 = time.monotonic() + 0.05
        last_prog = time.monotonic()
        paused_s = 0.0
        while not player.done:
            due_us = player.t_start + int((time.monotonic() - wall0) * speed * 1e6)
            if player.next_us > due_us:
                await asyncio.sleep(min(0.02, (player.next_us - due_us) / 1e6 / speed))
                continue
            last = proto.last_estimate
            if (max_service_behind_s is not None and faults is None and last is not None
                    and time.monotonic() - last[0] < 0.5 and player.next_us - last[1] > max_service_behind_s * 1e6):
                t_wait = time.monotonic()
                await asyncio.sleep(0.01)
                waited_s = time.monotonic() - t_wait
                wall0 += waited_s  # sensor time stands still while the service catches up
                paused_s += waited_s
                continue
            if max_lag_s is not None and due_us - player.next_us > max_lag_s * speed * 1e6:
                lag_s = (due_us - player.next_us) / speed / 1e6
                wall0 += lag_s  # pause sensor time: no catch-up burst
                paused_s += lag_s
                due_us = player.next_us
            player.play_until(due_us, time.monotonic)
            tty = sys.stderr.isatty()
            if progress and live is None and time.monotonic() - last_prog > (0.5 if tty else 5.0):
                last_prog = time.monotonic()
                print(player.progress(bar=tty), file=sys.stderr, end="" if tty else "\n", flush=True)
        if progress and live is None and sys.stderr.isatty():
            print(player.progress(bar=True), file=sys.stderr, flush=True)
        await asyncio.sleep(tail_s)
    finally:
        gc.unfreeze()
        proto.transport.close()
        transport.close()
    if live:
        live.done()
    extra: dict[str, Any] = {"paused_s": paused_s}
    return finish(proto, player, faults, speed=speed, mode="online", **extra)


def spawn_service(
    port: int, record_dir: Path, extra: list[str] | None = None, *, inp: ReplayInput | None = None
) -> subprocess.Popen[bytes]:
    """``companion run`` on ``udpin:127.0.0.1:port``; with ``inp``, configured for that vehicle (lever arm)."""
    extra = [*(inp.service_args() if inp is not None else []), *(extra or [])]
    cmd = [*entry_point("companion"), "run", "--autopilot", f"udpin:127.0.0.1:{port}",
           "--record-dir", str(record_dir), *(extra or [])]
    env = dict(os.environ)
    env.setdefault("COMPANION_LOG_FORMAT", "json")
    with (record_dir / "service.log").open("wb") as log:  # the child keeps its own copy of the descriptor
        return subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env)


def stop_service(proc: subprocess.Popen[bytes], timeout_s: float = 5.0) -> int:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            return proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
            return -9
    return int(proc.returncode)


def write_outputs(res: ReplayResult, out_dir: Path, *, plot: bool = True) -> dict[str, Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    stem = res.inp.name.replace("#", "-")
    paths = {"json": out_dir / f"{stem}.score.json", "csv": out_dir / f"{stem}.estimates.csv",
             "tlog": out_dir / f"{stem}.service-out.tlog"}
    paths["json"].write_text(res.score.to_json())
    write_csv(paths["csv"], res.inp, res.estimates)
    with paths["tlog"].open("wb") as fh:
        t_off = time.time() - time.monotonic()
        for wall, data in res.raw_rx:
            fh.write(int((wall + t_off) * 1e6).to_bytes(8, "big") + data)
    if plot:
        paths["png"] = figure(out_dir / f"{stem}.png", res.inp, res.estimates)
    return paths


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("source",
                        help="scenario name (sitl/scenarios), scenario TOML, or a real log (.bin/.tlog/.ulg/.zip)")
    g = parser.add_mutually_exclusive_group()
    g.add_argument("--service", metavar="URL", help="a running service's autopilot link, udp:HOST:PORT")
    g.add_argument("--spawn", action="store_true", help="start `companion run` on a free loopback port (default)")
    g.add_argument("--offline", action="store_true", help="feed the service's processing core directly, no sockets")
    parser.add_argument("--speed", type=float, default=1.0, help="speed-up factor over real time (default 1)")
    parser.add_argument("--outage", action="append", default=[], metavar="START:DURATION",
                        help="cut the GNSS of a real log in this window (s, log time); repeatable")
    parser.add_argument("--seed", type=int, default=1, help="simulation / jamming seed")
    parser.add_argument("--autopilot", choices=["ardupilot", "px4"], default=None,
                        help="autopilot the scripted side pretends to be (scenarios; default ardupilot)")
    parser.add_argument("--out", type=Path, default=Path("out/replay"),
                        help="folder for the JSON score, CSV, PNG and tlog (and, with --spawn, the service's "
                             "flight record in OUT/record); default out/replay in the current folder")
    parser.add_argument("--no-plot", action="store_true", help="skip the figure")
    parser.add_argument("--live", action="store_true", help="show a live status line")
    parser.add_argument("--service-arg", action="append", default=[], help="extra argument for a spawned service")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="service configuration override (section.key=value; repeatable), for --offline and "
                             "--spawn alike")
    parser.add_argument("--fault", action="append", default=[], metavar="NAME[:ARGS]",
                        help="inject a fault on the autopilot's side (repeatable), e.g. loss:0.2:5, imugap:20:2, "
                             "spoof:25:50, reboot:30, linkdown:20:3; see sitl/faults.py")


def run(args: argparse.Namespace) -> int:
    try:
        outages = [parse_outage(o) for o in args.outage]
        inp = load_source(args.source, outages_s=outages, seed=args.seed, autopilot=args.autopilot)
        from sitl.faults import FaultPlan

        plan = FaultPlan.parse(getattr(args, "fault", []) or [], seed=args.seed)
        if plan.needs_transport and args.offline:
            raise ValueError("link faults (loss, dup, reorder, jitter, corrupt, linkdown) need the UDP link: "
                             "drop --offline")
        inp = plan.apply_input(inp)
        sets = list(getattr(args, "set", []) or [])
        cfg = None
        if sets:  # a typo in --set is an error here, before anything runs
            from sitl.offline import offline_config

            cfg = offline_config(inp.service_settings(), sets)
    except (ValueError, FileNotFoundError) as exc:
        print(f"sitl replay: {exc}", file=sys.stderr)
        return 2
    if args.speed <= 0 or not math.isfinite(args.speed):
        print("sitl replay: --speed must be a positive number", file=sys.stderr)
        return 2
    if args.offline:
        from sitl.offline import run_offline

        res = run_offline(inp, cfg=cfg, faults=plan)
        exit_code = 0
    else:
        live = LiveStatus(inp) if args.live else None
        proc = None
        if args.service:
            scheme, _, rest = args.service.partition(":")
            host, _, port_s = rest.rpartition(":")
            if scheme not in ("udp", "udpout") or not port_s.isdigit():
                print("sitl replay: --service expects udp:HOST:PORT", file=sys.stderr)
                return 2
            host, port = host or "127.0.0.1", int(port_s)
        else:
            host, port = "127.0.0.1", free_udp_port()
            rec_dir = Path(tempfile.mkdtemp(prefix="companion-rec-")) if not args.out else args.out / "record"
            rec_dir.mkdir(parents=True, exist_ok=True)
            extra = [*args.service_arg, *(a for text in sets for a in ("--set", text))]
            proc = spawn_service(port, rec_dir, extra, inp=inp)
        try:
            res = asyncio.run(run_online(inp, host, port, speed=args.speed, live=live, faults=plan))
        except TimeoutError as exc:
            print(f"sitl replay: {exc}", file=sys.stderr)
            if proc is not None:
                stop_service(proc)
            return 1
        exit_code = 0
        if proc is not None:
            res.service_exit = stop_service(proc)
            if res.service_exit != 0:
                print(f"sitl replay: the service exited with {res.service_exit}", file=sys.stderr)
                exit_code = 1
    paths = write_outputs(res, args.out, plot=not args.no_plot)
    print(table(res.score))
    print()
    for k, p in paths.items():
        print(f"{k}: {p}")
    paused_s = float(res.score.extra.get("paused_s", 0.0))
    if paused_s > 0.0:
        print(f"sitl replay: sensor time paused for {paused_s:.1f} s (wall) while this player or the service "
              "caught up; no sample was dropped, but the replay ran slower than --speed (a loaded machine?)",
              file=sys.stderr)
    empty = [i for i, o in enumerate(res.score.outages, 1) if not math.isfinite(o.h_rms_m)]
    if empty:
        print(f"sitl replay: no estimate inside outage {', '.join(map(str, empty))}: nothing to score there",
              file=sys.stderr)
    bad = res.score.nonfinite or res.score.n_estimates == 0 or empty
    return exit_code or (1 if bad else 0)

