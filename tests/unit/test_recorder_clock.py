"""The flight record's clock: stamps on the service's host clock plus one offset written beside the file."""

from __future__ import annotations

import json
import struct
import time
from pathlib import Path

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.recorder import SERIAL_DEVICE, Recorder, clock_sidecar


def test_stamps_are_host_time_plus_the_sidecar_offset(tmp_path: Path) -> None:
    rec = Recorder(tmp_path, max_bytes=2048, max_files=2)
    mav = mav2.MAVLink(None, srcSystem=1, srcComponent=197)
    host = [time.monotonic_ns() // 1000 + k * 10_000 for k in range(200)]
    for h in host:  # enough to rotate twice (a HEARTBEAT is 21 bytes + 8)
        rec.write(mav.heartbeat_encode(18, 8, 0, 0, 4).pack(mav), host_us=h)
    rec.close()
    files = sorted(tmp_path.glob("companion-*.tlog"))
    assert len(files) == 2 and len(rec.files) > 2  # rotated, the oldest deleted ...
    assert sorted(tmp_path.glob("*.clock.json")) == sorted(clock_sidecar(f) for f in files)  # ... with its sidecar
    stamps: list[int] = []
    for f in files:
        k = json.loads(clock_sidecar(f).read_text())["unix_minus_host_us"]
        assert abs(k - (time.time_ns() // 1000 - time.monotonic_ns() // 1000)) < 5_000_000
        data = f.read_bytes()
        i = 0
        while i < len(data):
            stamps.append(struct.unpack(">Q", data[i:i + 8])[0] - k)
            i += 8 + 21
    assert stamps == host[-len(stamps):]  # exactly the host times given, in order


def test_serial_control_carries_a_sensor_chunk(tmp_path: Path) -> None:
    """The direct-sensor record convention (device by kind, flag REPLY, the bytes) reads back with pymavlink."""
    rec = Recorder(tmp_path)
    mav = mav2.MAVLink(None, srcSystem=1, srcComponent=197)
    chunk = bytes(range(50)) + b"\xfa\xff\x36"
    msg = mav.serial_control_encode(SERIAL_DEVICE["mti"], mav2.SERIAL_CONTROL_FLAG_REPLY, 0, 115200, len(chunk),
                                    list(chunk.ljust(70, b"\0")))
    rec.write(msg.pack(mav), host_us=123_456_789)
    rec.close()
    conn = mavutil.mavlink_connection(str(rec.files[0]), dialect="ardupilotmega")
    try:
        m = conn.recv_match(type="SERIAL_CONTROL")
    finally:
        conn.close()
    assert m is not None and m.device == 100 and bytes(m.data[:m.count]) == chunk
    k = json.loads(clock_sidecar(rec.files[0]).read_text())["unix_minus_host_us"]
    assert round(m._timestamp * 1e6) - k == 123_456_789
