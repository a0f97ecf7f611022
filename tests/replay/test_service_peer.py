"""Test peer for the service tests: an autopilot made of pymavlink's MAVLink object on a real UDP socket.

No tests here: the helpers are imported by the other ``test_service_*`` modules. The autopilot's
traffic is generated from a simple analytic trajectory (level flight at constant velocity), so the
tests do not depend on ``sitl``; ``Flight`` decides at each sensor time what the GPS reports.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.config import build_config
from companion.service import Service
from companion.signing import signing_timestamp
from estimator.baro import pressure_pa
from estimator.geodesy import Origin, geodetic_from_ned

G = 9.80665
ORIGIN = Origin.from_deg(47.397742, 8.545594, 488.0)
T0_US = 20_000_000  # autopilot boot time at the start of the flight
SPEED = 4.0  # sensor time per wall time: the service and the peer share one event loop on a busy machine


class NullLog:
    """A structlog-shaped logger that keeps the events (tests read them)."""

    def __init__(self) -> None:
        self.events: list[tuple[str, str, dict[str, Any]]] = []

    def _add(self, level: str, event: str, **kw: Any) -> None:
        self.events.append((level, event, kw))

    def debug(self, event: str, **kw: Any) -> None:
        self._add("debug", event, **kw)

    def info(self, event: str, **kw: Any) -> None:
        self._add("info", event, **kw)

    def warning(self, event: str, **kw: Any) -> None:
        self._add("warning", event, **kw)

    def error(self, event: str, **kw: Any) -> None:
        self._add("error", event, **kw)

    def exception(self, event: str, **kw: Any) -> None:
        self._add("exception", event, **kw)


@dataclass
class Flight:
    """Level flight at constant NED velocity; GNSS behaviour as a function of sensor time."""

    vel_ned_mps: tuple[float, float, float] = (4.0, 3.0, 0.0)
    yaw_rad: float = math.atan2(3.0, 4.0)
    outage_us: tuple[int, int] | None = None  # [start, end) sensor time with fix_type 1
    gps_offset_after_m: tuple[float, float, float] = (0.0, 0.0, 0.0)  # added once the outage has ended
    gps_silent: bool = False  # outage as silence instead of fix_type 1
    spoof_us: tuple[int, int] | None = None  # [start, end) sensor time with the position offset by spoof_offset_m
    spoof_offset_m: tuple[float, float, float] = (40.0, 0.0, 0.0)  # good quality figures throughout
    # jammed like ArduPilot's SITL jammer with SIM_GPS1_VERR: inside the outage, one fix in three has good
    # quality figures, a position up to 200 m off and a velocity 2 m/s off (a fixed pseudo-random sequence)
    jam_like: bool = False
    # the barometer (SCALED_PRESSURE at 10 Hz): the pressure altitude of the NED origin (None: no barometer),
    # and what it reports in place of the pressure (hPa) inside ``baro_bad_us`` (e.g. 0, NaN)
    baro_origin_alt_m: float | None = None
    baro_bad_us: tuple[int, int] | None = None
    baro_bad_hpa: float = 0.0
    acc_z_error_mps2: float = 0.0  # added to the accelerometer's z inside the outage (a bias the filter never saw)

    def pos(self, t_us: int) -> np.ndarray:
        return np.array(self.vel_ned_mps) * (t_us - T0_US) * 1e-6

    def q(self) -> np.ndarray:
        return np.array([math.cos(self.yaw_rad / 2), 0.0, 0.0, math.sin(self.yaw_rad / 2)])

    def in_outage(self, t_us: int) -> bool:
        return self.outage_us is not None and self.outage_us[0] <= t_us < self.outage_us[1]

    def after_outage(self, t_us: int) -> bool:
        return self.outage_us is not None and t_us >= self.outage_us[1]


@dataclass
class Peer(asyncio.DatagramProtocol):
    """The autopilot: streams sensor messages, answers commands, records what the service sends."""

    flight: Flight = field(default_factory=Flight)
    origin: Origin | None = ORIGIN
    autopilot: int = mav2.MAV_AUTOPILOT_ARDUPILOTMEGA
    ekf_results: list[int] = field(default_factory=list)  # results for successive SET_EKF_SOURCE_SET
    imu: str = "HIGHRES_IMU"

    def __post_init__(self) -> None:
        self.mav = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
        self.rx = mav2.MAVLink(None, srcSystem=0, srcComponent=0)
        self.rx.robust_parsing = True
        self.transport: Any = None
        self.received: list[tuple[float, Any]] = []
        self.imu_times: list[int] = []
        self.commands: list[Any] = []
        self.source_set = 1
        self.now_us = T0_US
        self.last_fix_us = -1
        self.sent_origin_sets: list[Any] = []
        self.on_rx: Callable[[Any], None] | None = None
        self.imu_off = False  # stop only the IMU stream (GPS and attitude continue)

    # -- socket ----------------------------------------------------------------------------
    def connection_made(self, transport: Any) -> None:
        self.transport = transport

    def error_received(self, exc: Exception) -> None:
        pass

    def close(self) -> None:
        if self.transport is not None:
            self.transport.close()

    def send(self, msg: Any) -> None:
        if self.transport is None or self.transport.is_closing():
            return
        self.transport.sendto(msg.pack(self.mav))
        self.mav.seq = (self.mav.seq + 1) % 256

    def send_raw(self, data: bytes) -> None:
        self.transport.sendto(data)

    def datagram_received(self, data: bytes, addr: Any) -> None:
        for m in self.rx.parse_buffer(data) or []:
            if m.get_type() == "BAD_DATA":
                continue
            self.received.append((time.monotonic(), m))
            self._answer(m)
            if self.on_rx is not None:
                self.on_rx(m)

    def of_type(self, kind: str) -> list[Any]:
        return [m for _, m in self.received if m.get_type() == kind]

    def texts(self) -> list[str]:
        return [m.text for m in self.of_type("STATUSTEXT")]

    def _ack(self, m: Any, result: int) -> None:
        self.send(self.mav.command_ack_encode(m.command, result, 0, 0, m.get_srcSystem(), m.get_srcComponent()))

    def _answer(self, m: Any) -> None:
        kind = m.get_type()
        if kind == "COMMAND_LONG" and m.target_system in (0, 1):
            self.commands.append(m)
            if m.command == mav2.MAV_CMD_SET_EKF_SOURCE_SET:
                result = self.ekf_results.pop(0) if self.ekf_results else mav2.MAV_RESULT_ACCEPTED
                if result == mav2.MAV_RESULT_ACCEPTED:
                    self.source_set = int(m.param1)
                if result >= 0:
                    self._ack(m, result)
            elif m.command == mav2.MAV_CMD_REQUEST_MESSAGE and int(m.param1) == 49:
                if self.origin is None:
                    self._ack(m, mav2.MAV_RESULT_FAILED)
                else:
                    self._ack(m, mav2.MAV_RESULT_ACCEPTED)
                    self.send_origin()
            else:
                self._ack(m, mav2.MAV_RESULT_ACCEPTED)
        elif kind == "SET_GPS_GLOBAL_ORIGIN":
            self.sent_origin_sets.append(m)
            if self.origin is None:
                self.origin = Origin.from_deg(m.latitude * 1e-7, m.longitude * 1e-7, m.altitude * 1e-3)
            self.send_origin()
        elif kind == "TIMESYNC" and m.tc1 == 0:
            self.send(self.mav.timesync_encode(self.now_us * 1000, m.ts1))

    def send_origin(self) -> None:
        o = self.origin
        if o is None:
            return
        self.send(self.mav.gps_global_origin_encode(
            round(math.degrees(o.lat_rad) * 1e7), round(math.degrees(o.lon_rad) * 1e7), round(o.alt_m * 1000),
            self.now_us))

    # -- traffic ---------------------------------------------------------------------------
    def heartbeat(self) -> None:
        self.send(self.mav.heartbeat_encode(mav2.MAV_TYPE_HELICOPTER, self.autopilot, 0, 0, mav2.MAV_STATE_ACTIVE))

    def imu_msg(self, t_us: int) -> Any:
        if self.imu == "HIGHRES_IMU":
            az = -G + (self.flight.acc_z_error_mps2 if self.flight.in_outage(t_us) else 0.0)
            return self.mav.highres_imu_encode(t_us, 0.0, 0.0, az, 0.0, 0.0, 0.0, 0, 0, 0, 0, 0, 0, 0, 0x3F)
        if self.imu == "SCALED_IMU":
            return self.mav.scaled_imu_encode(t_us // 1000, 0, 0, -1000, 0, 0, 0, 0, 0, 0)
        raise ValueError(self.imu)

    def gps_msg(self, fix_t_us: int) -> Any:
        f = self.flight
        ref = ORIGIN
        pos = f.pos(fix_t_us)
        if f.after_outage(fix_t_us):
            pos = pos + np.array(f.gps_offset_after_m)
        if f.spoof_us is not None and f.spoof_us[0] <= fix_t_us < f.spoof_us[1]:
            pos = pos + np.array(f.spoof_offset_m)
        vn, ve = f.vel_ned_mps[0], f.vel_ned_mps[1]
        bad = f.in_outage(fix_t_us)
        if bad and f.jam_like and (fix_t_us // 200_000) % 3 == 0:
            rng = np.random.default_rng(fix_t_us)
            pos = pos + np.append(rng.uniform(-200.0, 200.0, 2), 0.0)
            vn, ve = vn + rng.uniform(-2.0, 2.0), ve + rng.uniform(-2.0, 2.0)
            bad = False
        lat, lon, alt = geodetic_from_ned(ref, pos, "ardupilot")
        return self.mav.gps_raw_int_encode(
            fix_t_us, 1 if bad else 6, round(math.degrees(lat) * 1e7), round(math.degrees(lon) * 1e7),
            round(alt * 1000), 121, 200, round(math.hypot(vn, ve) * 100),
            round(math.degrees(math.atan2(ve, vn)) % 360 * 100), 10, 0, 300, 300, 100, 0, 0)

    def step(self, t_us: int) -> None:
        """Everything the autopilot sends at sensor time ``t_us`` (a 100 Hz tick)."""
        self.now_us = t_us
        k = (t_us - T0_US) // 10_000
        if k % 100 == 0:
            self.heartbeat()
            self.send(self.mav.system_time_encode(0, t_us // 1000))
        if not self.imu_off:
            self.send(self.imu_msg(t_us))
            self.imu_times.append(t_us)
        if k % 4 == 0:
            q = self.flight.q()
            self.send(self.mav.attitude_quaternion_encode(t_us // 1000, *[float(v) for v in q], 0.0, 0.0, 0.0))
        if k % 10 == 0:  # 10 Hz stream of 5 Hz fixes: each fix sent twice with the same time_usec
            fix_t = t_us - (t_us - T0_US) % 200_000
            f = self.flight
            if not (f.gps_silent and f.in_outage(fix_t)):
                self.send(self.gps_msg(fix_t))
        f = self.flight
        if k % 10 == 5 and f.baro_origin_alt_m is not None:
            hpa = pressure_pa(f.baro_origin_alt_m - float(f.pos(t_us)[2])) / 100.0
            if f.baro_bad_us is not None and f.baro_bad_us[0] <= t_us < f.baro_bad_us[1]:
                hpa = f.baro_bad_hpa
            self.send(self.mav.scaled_pressure_encode(t_us // 1000, hpa, 0.0, 2000))


async def start_service(
    sets: list[str] | None = None, gcs: bool = False, tmp: Any = None
) -> tuple[Service, NullLog]:
    """The real service in-process on loopback ports chosen by the OS (udpin:127.0.0.1:0)."""
    extra = list(sets or [])
    # the peer stamps each GPS_RAW_INT with the true time of its fix (ArduPilot stamps its receive time,
    # which the default inputs.gps_delay_s corrects): no delay to correct here
    overrides: dict[str, object] = {"recorder.enabled": False, "inputs.gps_delay_s": 0.0}
    if not any(x.startswith("link.autopilot=") for x in extra):
        overrides["link.autopilot"] = "udpin:127.0.0.1:0"
    if gcs:
        overrides["link.gcs"] = "udpin:127.0.0.1:0"
    cfg = build_config(None, overrides, extra)
    log = NullLog()
    svc = Service(cfg, log, reset_counter_start=0)
    return svc, log


async def open_peer(port: int, peer: Peer) -> Peer:
    loop = asyncio.get_running_loop()
    await loop.create_datagram_endpoint(lambda: peer, remote_addr=("127.0.0.1", port))
    return peer


async def wait_port(svc: Service, name: str = "autopilot") -> int:
    for _ in range(400):
        link = svc.links[name]
        if link.local_port:
            return int(link.local_port)
        await asyncio.sleep(0.005)
    raise TimeoutError("service link did not open")


async def fly(peer: Peer, duration_s: float, *, speed: float = 10.0, start_us: int | None = None,
              pause: Callable[[int], bool] | None = None) -> int:
    """Stream ``duration_s`` of sensor time at ``speed`` x real time; returns the next sensor time."""
    t = T0_US if start_us is None else start_us
    end = t + int(duration_s * 1e6)
    wall0 = time.monotonic()
    t_start = t
    while t < end:
        due = t_start + int((time.monotonic() - wall0) * speed * 1e6)
        while t <= due and t < end:
            if pause is None or not pause(t):
                peer.step(t)
            t += 10_000
        await asyncio.sleep(0.002)
    return t


@dataclass
class Gcs(asyncio.DatagramProtocol):
    """A ground station on a real UDP socket (sysid/compid); signs what it sends with ``key`` when given
    (pymavlink's MAVLinkSigning). ``received`` keeps (monotonic time, message) of what it is sent."""

    sysid: int = 255
    key: bytes | None = None
    received: list[tuple[float, Any]] = field(default_factory=list)
    compid: int = 190

    def __post_init__(self) -> None:
        self.mav = mav2.MAVLink(None, srcSystem=self.sysid, srcComponent=self.compid)
        if self.key is not None:
            self.mav.signing.secret_key = self.key
            self.mav.signing.link_id = 0
            self.mav.signing.timestamp = signing_timestamp(time.time())
            self.mav.signing.sign_outgoing = True
        self.rx = mav2.MAVLink(None)
        self.rx.robust_parsing = True
        self.transport: Any = None

    def connection_made(self, transport: Any) -> None:
        self.transport = transport

    def error_received(self, exc: Exception) -> None:
        pass

    def datagram_received(self, data: bytes, addr: Any) -> None:
        for m in self.rx.parse_buffer(data) or []:
            self.received.append((time.monotonic(), m))

    def send(self, msg: Any) -> bytes:
        """Pack, send and return the frame (tests replay it)."""
        buf: bytes = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        self.transport.sendto(buf)
        return buf

    def of_type(self, kind: str, since: float = 0.0) -> list[Any]:
        return [m for t, m in self.received if m.get_type() == kind and t >= since]


def sequence_gaps(msgs: list[Any]) -> dict[tuple[int, int], int]:
    """Messages missing from each sender's sequence numbers, per (sysid, compid), in arrival order: what
    a ground station reports as packet loss (pymavlink's mavutil counts it the same way)."""
    last: dict[tuple[int, int], int] = {}
    gaps: dict[tuple[int, int], int] = {}
    for m in msgs:
        who = (m.get_srcSystem(), m.get_srcComponent())
        if who in last:
            gaps[who] = gaps.get(who, 0) + (m.get_seq() - last[who] - 1) % 256
        else:
            gaps.setdefault(who, 0)
        last[who] = m.get_seq()
    return gaps
