"""``sitl bench service``: latency and throughput of the real service (`companion run`) over loopback UDP.

The service runs as its own process (as in flight); this process plays a minimal autopilot (HIGHRES_IMU,
ATTITUDE_QUATERNION, GPS_RAW_INT, HEARTBEAT, SYSTEM_TIME from a level constant-velocity flight) and
measures, printing the figures:

- latency: wall time from sending an IMU message to receiving the VISION_POSITION_ESTIMATE stamped with
  that sample's time (p50 / p99 / max), at 100, 200 and 400 Hz input, in real time, each with the filter
  stepping per sample (filter.rate_hz = input rate, the path before issue 16) and, above 100 Hz, with the
  filter at 100 Hz on IMU increments (the default), side by side;
- CPU: the service process's user+system CPU as % of one core during each real-time run, with the load
  average beside it (the machine's other work shares its cores);
- throughput: the highest replay speed-up of a 100 Hz stream (default configuration, 30 Hz estimates)
  at which no IMU sample is lost (the service's own ``imu_gap`` and queue-drop counters, read from its
  ``service_stop`` log line, stay 0), the estimates keep their rate in sensor time and the service does not
  fall behind (the last estimate arrives within 0.5 s of the last IMU message);
- a baseline: p50/p99 round trip of a trivial UDP echo process, to read the latency figures against the
  machine's own scheduling noise (the load average is printed too);
- the GCS link's byte rate (issue 17): bytes per second a ground station on ``--gcs`` receives while the
  autopilot streams 100 Hz IMU (25 Hz attitude, 10 Hz GPS) in real time, with the default
  ``link.gcs_forward_hz`` and with the filter off (empty: everything forwarded, as before issue 17).

Goals (issue 4): p99 < 2 ms at 100 Hz; 400 Hz sustained; 10x replay without drops; < 10 % CPU at 100 Hz.
Goal (issue 16): 400 Hz input with the filter at 100 Hz: <= 5 % of a core, p99 <= 2 ms, no dropped input.
Goal (issue 17): <= 3 kB/s on the GCS link with the default filter (a 57,600-baud radio carries ~5.7 kB/s).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from companion.clitools import entry_point
from sitl.replay import free_udp_port

G = 9.80665
T0_US = 30_000_000


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--seconds", type=float, default=10.0, help="real-time duration of each latency run")
    parser.add_argument("--replay-seconds", type=float, default=20.0, help="sensor time of each replay run")
    parser.add_argument("--speeds", default="2,5,10,20,40", help="replay speed-ups to try, in order")
    parser.add_argument("--quick", action="store_true", help="short runs (a smoke test of the benchmark)")


class _Autopilot(asyncio.DatagramProtocol):
    def __init__(self, rate_hz: float) -> None:
        from pymavlink.dialects.v20 import ardupilotmega as mav2

        self.mav2 = mav2
        self.mav = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
        self.rx = mav2.MAVLink(None)
        self.rx.robust_parsing = True
        self.transport: Any = None
        self.dt_us = int(round(1e6 / rate_hz))
        self.sent_wall: dict[int, float] = {}
        self.est_wall: dict[int, float] = {}
        self.heard = asyncio.Event()
        self.n_imu = 0

    def connection_made(self, transport: Any) -> None:
        self.transport = transport

    def error_received(self, exc: Exception) -> None:
        pass

    def datagram_received(self, data: bytes, addr: Any) -> None:
        now = time.perf_counter()
        for m in self.rx.parse_buffer(data) or []:
            t = m.get_type()
            if t == "VISION_POSITION_ESTIMATE":
                self.est_wall[int(m.usec)] = now
            elif t == "HEARTBEAT":
                self.heard.set()
            elif t == "COMMAND_LONG":
                self.send(self.mav.command_ack_encode(m.command, 0, 0, 0, m.get_srcSystem(), m.get_srcComponent()))

    def send(self, msg: Any) -> None:
        self.transport.sendto(msg.pack(self.mav))
        self.mav.seq = (self.mav.seq + 1) % 256

    def heartbeat(self) -> None:
        m = self.mav2
        self.send(self.mav.heartbeat_encode(m.MAV_TYPE_HELICOPTER, m.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 4))

    def step(self, t_us: int) -> None:
        k = (t_us - T0_US) // self.dt_us
        per_s = 1_000_000 // self.dt_us
        if k % per_s == 0:
            self.heartbeat()
            self.send(self.mav.system_time_encode(0, t_us // 1000))
            if k == 0:
                self.send(self.mav.gps_global_origin_encode(473977420, 85455940, 488000, t_us))
        self.send(self.mav.highres_imu_encode(t_us, 0.0, 0.0, -G, 0.0, 0.0, 0.0, 0, 0, 0, 0, 0, 0, 0, 0x3F))
        self.sent_wall[t_us] = time.perf_counter()
        self.n_imu += 1
        if k % max(1, per_s // 25) == 0:
            self.send(self.mav.attitude_quaternion_encode(t_us // 1000, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
        if k % max(1, per_s // 10) == 0:
            fix_t = t_us - (t_us - T0_US) % 200_000
            north_m = 3.0 * (fix_t - T0_US) * 1e-6
            lat_e7 = 473977420 + round(north_m / 0.011131884502145034)
            self.send(self.mav.gps_raw_int_encode(fix_t, 6, lat_e7, 85455940, 488000, 121, 200, 300, 0, 10,
                                                  0, 300, 300, 100, 0, 0))


def _spawn(port: int, sets: list[str], log_path: Path, gcs_port: int | None = None) -> subprocess.Popen[bytes]:
    cmd = [*entry_point("companion"), "run", "--autopilot", f"udpin:127.0.0.1:{port}", "--no-record",
           "--log-format", "json"]
    if gcs_port is not None:
        cmd += ["--gcs", f"udpin:127.0.0.1:{gcs_port}"]
    for s in sets:
        cmd += ["--set", s]
    return subprocess.Popen(cmd, stdout=log_path.open("wb"), stderr=subprocess.STDOUT)


def _cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat", encoding="ascii") as fh:
        fields = fh.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class _Gcs(asyncio.DatagramProtocol):
    """A ground station that only counts what it is sent (bytes, from a given moment on)."""

    def __init__(self) -> None:
        self.count_from = math.inf
        self.bytes = 0

    def datagram_received(self, data: bytes, addr: Any) -> None:
        if time.perf_counter() >= self.count_from:
            self.bytes += len(data)


async def _run(rate_hz: float, duration_s: float, speed: float, sets: list[str], cpu_pid_box: list[int],
               tmp: Path, gcs: _Gcs | None = None) -> dict[str, float]:
    port = free_udp_port()
    gcs_port = free_udp_port()
    proc = _spawn(port, sets, tmp / f"service-{rate_hz:g}-{speed:g}.log", None if gcs is None else gcs_port)
    loop = asyncio.get_running_loop()
    ap = _Autopilot(rate_hz)
    transport, _ = await loop.create_datagram_endpoint(lambda: ap, remote_addr=("127.0.0.1", port))
    gcs_transport = None
    if gcs is not None:
        gcs_transport, _ = await loop.create_datagram_endpoint(lambda: gcs, remote_addr=("127.0.0.1", gcs_port))
    gcs_mav = ap.mav2.MAVLink(None, srcSystem=255, srcComponent=190)
    gcs_hb = gcs_mav.heartbeat_encode(ap.mav2.MAV_TYPE_GCS, ap.mav2.MAV_AUTOPILOT_INVALID, 0, 0, 0).pack(gcs_mav)
    out: dict[str, float] = {}
    try:
        deadline = time.monotonic() + 30.0
        while not ap.heard.is_set():
            if time.monotonic() > deadline or proc.poll() is not None:
                raise RuntimeError("the service did not answer (see its log in " + str(tmp) + ")")
            ap.heartbeat()
            ap.send(ap.mav.gps_global_origin_encode(473977420, 85455940, 488000, T0_US))
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(ap.heard.wait(), 0.2)
        t = T0_US
        end = T0_US + int(duration_s * 1e6)
        wall0 = time.perf_counter()
        cpu0: float | None = None
        cpu_wall0 = 0.0
        while t < end:
            due = T0_US + int((time.perf_counter() - wall0) * speed * 1e6)
            while t <= due and t < end:
                ap.step(t)
                t += ap.dt_us
            if cpu0 is None and t - T0_US > 3_000_000:
                cpu0, cpu_wall0 = _cpu_s(proc.pid), time.perf_counter()
                if gcs is not None:
                    gcs.count_from = cpu_wall0
            if gcs_transport is not None and (t - T0_US) % 1_000_000 < ap.dt_us:
                gcs_transport.sendto(gcs_hb)  # the service's udpin GCS link answers the last sender
            await asyncio.sleep(0.0005)
        last_sent = time.perf_counter()
        if gcs is not None:
            out["gcs_Bps"] = gcs.bytes / (last_sent - gcs.count_from)
        if cpu0 is not None:
            out["cpu_pct"] = 100.0 * (_cpu_s(proc.pid) - cpu0) / (time.perf_counter() - cpu_wall0)
        await asyncio.sleep(1.0)
        lat = sorted((ap.est_wall[k] - ap.sent_wall[k]) * 1e3 for k in ap.est_wall if k in ap.sent_wall)
        if lat:
            out["p50_ms"] = lat[len(lat) // 2]
            out["p99_ms"] = lat[min(len(lat) - 1, int(len(lat) * 0.99))]
            out["max_ms"] = lat[-1]
        first_est = min(ap.est_wall) if ap.est_wall else end
        expected = sum(1 for k in ap.sent_wall if k >= first_est)
        out["estimates"] = float(len(ap.est_wall))
        out["expected"] = float(expected)
        out["behind_s"] = (max(ap.est_wall.values()) - last_sent) if ap.est_wall else math.inf
    finally:
        transport.close()
        if gcs_transport is not None:
            gcs_transport.close()
        proc.terminate()
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    cpu_pid_box.append(proc.pid)
    out.update(_service_stop_counters(tmp / f"service-{rate_hz:g}-{speed:g}.log"))
    return out


def _service_stop_counters(log_path: Path) -> dict[str, float]:
    """The service's own counters from its last log line (``service_stop``): queue drops, IMU gaps."""
    import json

    found: dict[str, float] = {"queue_dropped": math.nan, "imu_gap": math.nan}
    for line in log_path.read_text(errors="replace").splitlines():
        try:
            rec = json.loads(line)
        except ValueError:
            continue
        if rec.get("event") == "service_stop":
            found = {"queue_dropped": float(rec.get("dropped", 0)), "imu_gap": float(rec.get("imu_gap", 0)),
                     "in_p50_ms": float(rec.get("latency_p50_us", math.nan)) / 1e3,
                     "in_p99_ms": float(rec.get("latency_p99_us", math.nan)) / 1e3}
    return found


async def _echo_baseline(seconds: float, rate_hz: float) -> tuple[float, float]:
    """p50/p99 round trip (ms) of a trivial UDP echo process: the machine's own scheduling noise."""
    port = free_udp_port()
    code = (
        "import socket\n"
        "s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)\n"
        f"s.bind(('127.0.0.1', {port}))\n"
        "while True:\n"
        "    d, a = s.recvfrom(2048)\n"
        "    if d == b'quit': break\n"
        "    s.sendto(d, a)\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", code])
    loop = asyncio.get_running_loop()
    sent: dict[int, float] = {}
    rtt: list[float] = []

    class P(asyncio.DatagramProtocol):
        def datagram_received(self, data: bytes, addr: Any) -> None:
            k = int.from_bytes(data[:8], "little")
            if k in sent:
                rtt.append((time.perf_counter() - sent[k]) * 1e3)

        def error_received(self, exc: Exception) -> None:
            pass

    tr, _ = await loop.create_datagram_endpoint(P, remote_addr=("127.0.0.1", port))
    await asyncio.sleep(0.5)
    n = int(seconds * rate_hz)
    t0 = time.perf_counter()
    for k in range(n):
        while time.perf_counter() < t0 + k / rate_hz:
            await asyncio.sleep(0.0005)
        sent[k] = time.perf_counter()
        tr.sendto(k.to_bytes(8, "little") + bytes(52))
    await asyncio.sleep(0.3)
    tr.sendto(b"quit")
    tr.close()
    try:
        proc.wait(2)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
    rtt.sort()
    if not rtt:
        return math.nan, math.nan
    return rtt[len(rtt) // 2], rtt[min(len(rtt) - 1, int(len(rtt) * 0.99))]


def run(args: argparse.Namespace) -> int:
    secs = 4.0 if args.quick else float(args.seconds)
    replay_s = 8.0 if args.quick else float(args.replay_seconds)
    speeds = [float(s) for s in str(args.speeds).split(",") if s.strip()]
    if args.quick:
        speeds = speeds[:2]
    tmp = Path(tempfile.mkdtemp(prefix="bench-service-"))
    box: list[int] = []
    print("sitl bench service: the real `companion run` process over loopback UDP")
    print("latency: IMU message sent -> VISION_POSITION_ESTIMATE received (loopback, both processes), and")
    print("inside the service (datagram arrival -> estimate sent, from its own service_stop figures)")
    print("per sample = the filter steps on every IMU sample (filter.rate_hz = input rate, the path before issue 16);")
    print("increments = the filter at 100 Hz on delta-angle/delta-velocity increments (filter.rate_hz = 100, default);")
    print("at 100 Hz input both are the same path. CPU: the service process, % of one core; load: 1-min load average")
    print(f"{'input':>10} {'path':>11} {'p50 ms':>8} {'p99 ms':>8} {'max ms':>8} {'CPU %':>7} {'estimates':>10} "
          f"{'in-svc p50':>11} {'in-svc p99':>11} {'drops':>6} {'load':>6}")
    for rate in (100.0, 200.0, 400.0):
        paths = (("per sample", rate),) if rate <= 100.0 else (("per sample", rate), ("increments", 100.0))
        for label, filter_hz in paths:
            sets = [f"inputs.imu_rate_hz={rate:g}", f"filter.rate_hz={filter_hz:g}"]
            r = asyncio.run(_run(rate, secs, 1.0, sets, box, tmp))
            cpu = f"{r['cpu_pct']:7.1f}" if "cpu_pct" in r else "      -"
            drops = r.get("queue_dropped", math.nan) + r.get("imu_gap", math.nan)
            print(f"{rate:>7.0f} Hz {label:>11} {r.get('p50_ms', math.nan):8.3f} {r.get('p99_ms', math.nan):8.3f} "
                  f"{r.get('max_ms', math.nan):8.2f} {cpu} {int(r['estimates']):>10} "
                  f"{r.get('in_p50_ms', math.nan):11.3f} {r.get('in_p99_ms', math.nan):11.3f} {drops:>6.0f} "
                  f"{os.getloadavg()[0]:>6.2f}")
    p50e, p99e = asyncio.run(_echo_baseline(min(secs, 5.0), 100.0))
    print(f"{'UDP echo':>10} {p50e:8.3f} {p99e:8.3f}   (a trivial echo process: this machine's own noise)")
    print(f"load average: {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    print()
    print("GCS link: bytes/s a ground station receives while the autopilot streams 100 Hz IMU, 25 Hz attitude,")
    print("10 Hz GPS in real time (goal <= 3 kB/s with the default link.gcs_forward_hz; a 57,600-baud radio")
    print("carries ~5.7 kB/s)")
    for label, sets in (("default filter", []), ("no filter", ["link.gcs_forward_hz="])):
        r = asyncio.run(_run(100.0, max(secs, 6.0), 1.0, sets, box, tmp, _Gcs()))
        print(f"{label:>15}: {r.get('gcs_Bps', math.nan):8.0f} B/s")
    print()
    print("replay of a 100 Hz stream at the default configuration (30 Hz estimates)")
    print(f"{'speed-up':>9} {'estimates':>10} {'expected':>9} {'IMU gaps':>9} {'q drops':>8} {'behind s':>9}  verdict")
    best = 0.0
    for sp in speeds:
        r = asyncio.run(_run(100.0, replay_s, sp, [], box, tmp))
        expected = 30.0 * replay_s
        ok = (r["estimates"] >= 0.97 * expected and r["behind_s"] < 0.5 and r["imu_gap"] == 0
              and r["queue_dropped"] == 0)
        print(f"{sp:>8.0f}x {int(r['estimates']):>10} {int(expected):>9} {r['imu_gap']:>9.0f} "
              f"{r['queue_dropped']:>8.0f} {r['behind_s']:>9.3f}  {'sustained' if ok else 'falls behind / drops'}")
        if not ok:
            break
        best = sp
    print()
    print(f"highest replay speed-up sustained without drops: {best:g}x")
    print("goals: p99 < 2 ms at 100 Hz, 400 Hz sustained, >= 10x replay, < 10 % of a core at 100 Hz")
    return 0
