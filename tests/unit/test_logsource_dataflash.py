"""companion.logsource on DataFlash logs of newer ArduPilot firmware (TimeUS, instances, GPA), written here."""

from __future__ import annotations

import math
import struct
from pathlib import Path

import numpy as np
import pytest

from companion.logsource import read_log
from estimator.quaternion import euler_zyx_from_quat
from estimator.types import FixType

HEAD = b"\xa3\x95"
# (type id, name, DataFlash format string, struct format, columns) — the layouts of ArduPilot 4.x, trimmed
FORMATS = {
    "IMU": (130, "QBffffff", "<QBffffff", "TimeUS,I,GyrX,GyrY,GyrZ,AccX,AccY,AccZ"),
    "ATT": (131, "QccC", "<QhhH", "TimeUS,Roll,Pitch,Yaw"),
    "GPS": (132, "QBBIHBcLLeffff", "<QBBIHBhiiiffff", "TimeUS,I,Status,GMS,GWk,NSats,HDop,Lat,Lng,Alt,Spd,GCrs,VZ,Yaw"),
    "GPA": (133, "QBCCCC", "<QBHHHH", "TimeUS,I,VDop,HAcc,VAcc,SAcc"),
}


def _fmt_record(type_id: int, name: str, fmt: str, st: str, cols: str) -> bytes:
    length = 3 + struct.calcsize(st)
    body = struct.pack("<BB4s16s64s", type_id, length, name.encode(), fmt.encode(), cols.encode())
    return HEAD + b"\x80" + body


def _rec(name: str, *values: float) -> bytes:
    type_id, _fmt, st, _cols = FORMATS[name]
    return HEAD + bytes([type_id]) + struct.pack(st, *values)


def write_dataflash(path: Path) -> None:
    out = bytearray()
    for name, (tid, fmt, st, cols) in FORMATS.items():
        out += _fmt_record(tid, name, fmt, st, cols)
    for k in range(100):  # 100 Hz IMU with a second instance, 10 Hz ATT, 5 Hz GPS + GPA (+ instance 1)
        t = 20_000_000 + 10_000 * k
        out += _rec("IMU", t, 0, 0.001, 0.002, 0.003, 0.1, -0.1, -9.8)
        out += _rec("IMU", t + 1, 1, 9.0, 9.0, 9.0, 9.0, 9.0, 9.0)  # second IMU: must not be mixed in
        if k % 10 == 0:
            out += _rec("ATT", t + 5, 1000, -500, 9000)  # 10 deg, -5 deg, 90 deg
        if k % 20 == 0:
            status = 1 if k == 0 else 3
            hdop = 9999 if k == 0 else 85
            out += _rec("GPS", t + 7, 0, status, 1000 * k, 2200, 12, hdop, -353623738, 1491658458, 59151, 2.0, 90.0,
                        -0.5, 0.0)  # fmt: skip
            out += _rec("GPA", t + 7, 0, 140, 90, 130, 25)
            out += _rec("GPS", t + 8, 1, 6, 1000 * k, 2200, 20, 50, -353623000, 1491658000, 59000, 0.0, 0.0, 0.0, 0.0)
    path.write_bytes(bytes(out))


class TestNewerDataFlash:
    """TimeUS clocks, instance fields, GPA accuracies and DOP sentinels on a log written here."""

    def test_read(self, tmp_path: Path) -> None:
        """Only instance 0 is read; GPS sits on the boot clock with GPA's VDop and accuracies merged."""
        path = tmp_path / "00000042.BIN"
        write_dataflash(path)
        log = read_log(path)
        assert log.source_format == "bin" and log.autopilot == "ardupilot"
        # IMU: instance 0 only, boot microseconds
        assert len(log.imu_t_us) == 100 and log.imu_t_us[0] == 20_000_000
        assert np.allclose(log.imu_acc_body_mps2, [0.1, -0.1, -9.8], atol=1e-6)
        assert log.imu_gyro_body_radps[0] == pytest.approx([0.001, 0.002, 0.003], abs=1e-8)
        # ATT in centidegrees -> quaternion (Z-Y-X)
        assert len(log.att_t_us) == 10
        rpy = np.degrees(euler_zyx_from_quat(log.att_q_ned_from_body_wxyz[0]))
        assert rpy == pytest.approx([10.0, -5.0, 90.0], abs=1e-6)
        # GPS instance 0: 5 records, TimeUS boot clock; the first (no fix) has HDop 99.99 = unknown
        assert [g.t_us for g in log.gnss] == [20_000_007 + 200_000 * k for k in range(5)]
        first, g = log.gnss[0], log.gnss[1]
        assert first.fix_type == FixType.NO_FIX and math.isnan(first.hdop)
        assert g.fix_type == FixType.FIX_3D and g.num_sats == 12 and g.hdop == pytest.approx(0.85)
        assert g.vdop == pytest.approx(1.4) and g.h_acc_m == pytest.approx(0.9) and g.v_acc_m == pytest.approx(1.3)
        assert g.vel_acc_mps == pytest.approx(0.25)
        assert g.lat_deg == pytest.approx(-35.3623738) and g.alt_m == pytest.approx(591.51)
        assert g.vel_ned_mps is not None and g.vel_ned_mps == pytest.approx([0.0, 2.0, -0.5], abs=1e-9)
        assert log.origin is not None and log.origin.alt_m == pytest.approx(591.51)

    def test_truncated_file_keeps_what_was_read(self, tmp_path: Path) -> None:
        """A log cut in the middle of a record reads up to the cut without raising."""
        path = tmp_path / "cut.bin"
        write_dataflash(path)
        data = path.read_bytes()
        path.write_bytes(data[: len(data) // 2 + 5])
        log = read_log(path)
        assert 40 <= len(log.imu_t_us) <= 60
