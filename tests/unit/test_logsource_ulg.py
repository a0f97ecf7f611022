"""companion.logsource on PX4 .ulg: a small ULog written here (ULog file format v1) and read through pyulog."""

from __future__ import annotations

import math
import struct
from pathlib import Path

import numpy as np
import pytest

from companion.logsource import read_log
from estimator.types import FixType

pytest.importorskip("pyulog")

FORMATS = {
    "sensor_combined": (
        "uint64_t timestamp;float[3] gyro_rad;uint32_t gyro_integral_dt;int32_t accelerometer_timestamp_relative;"
        "float[3] accelerometer_m_s2;uint32_t accelerometer_integral_dt;"
    ),
    "vehicle_attitude": "uint64_t timestamp;float[4] q;",
    "vehicle_gps_position": (
        "uint64_t timestamp;int32_t lat;int32_t lon;int32_t alt;float eph;float epv;float hdop;float vdop;"
        "float vel_n_m_s;float vel_e_m_s;float vel_d_m_s;float s_variance_m_s;uint8_t fix_type;"
        "bool vel_ned_valid;uint8_t satellites_used;"
    ),
}
MSG_ID = {"sensor_combined": 0, "vehicle_attitude": 1, "vehicle_gps_position": 2}


def _msg(kind: bytes, payload: bytes) -> bytes:
    return struct.pack("<HB", len(payload), kind[0]) + payload


def write_ulog(path: Path, n_imu: int = 250) -> None:
    """A ULog v1 file: header, flag bits, formats, subscriptions, then time-ordered data messages."""
    out = bytearray(b"ULog\x01\x12\x35" + bytes([1]) + struct.pack("<Q", 0))
    out += _msg(b"B", bytes(16) + struct.pack("<3Q", 0, 0, 0))
    for name, fmt in FORMATS.items():
        out += _msg(b"F", f"{name}:{fmt}".encode())
    for name, mid in MSG_ID.items():
        out += _msg(b"A", struct.pack("<BH", 0, mid) + name.encode())
    t0 = 100_000_000
    for k in range(n_imu):  # 250 Hz IMU, 50 Hz attitude, 5 Hz GPS
        t = t0 + 4000 * k
        imu = struct.pack("<HQ3fIi3fI", 0, t, 0.01, -0.02, 0.03, 4000, 0, 0.1, 0.2, -9.8, 4000)
        out += _msg(b"D", imu)
        if k % 5 == 0:
            out += _msg(b"D", struct.pack("<HQ4f", 1, t + 10, 0.0, 0.0, 0.0, 1.0))  # yaw 180 deg
        if k % 50 == 0:
            gps = struct.pack(
                "<HQiiiffffffffBBB", 2, t + 20, 398136058, -1052143621, 1785055, 1.9, 2.4, 0.81, 1.22,
                1.0, -2.0, 0.5, 0.3, 3, 1, 13,
            )  # fmt: skip
            out += _msg(b"D", gps)
    path.write_bytes(bytes(out))


class TestUlg:
    """A real .ulg, read through pyulog, gives the same samples the CSV export path gives."""

    def test_read_ulg(self, tmp_path: Path) -> None:
        """IMU, attitude and GPS of the .ulg come out in SI on the PX4 boot clock."""
        # GIVEN a one-second ULog with 250 IMU, 50 attitude and 5 GPS messages
        path = tmp_path / "flight.ulg"
        write_ulog(path)
        # WHEN read
        log = read_log(path)
        # THEN the topics map onto the estimator's types
        assert log.source_format == "ulg" and log.autopilot == "px4"
        assert len(log.imu_t_us) == 250 and log.imu_t_us[1] - log.imu_t_us[0] == 4000
        assert log.imu_acc_body_mps2[0] == pytest.approx([0.1, 0.2, -9.8], abs=1e-6)
        assert log.imu_gyro_body_radps[0] == pytest.approx([0.01, -0.02, 0.03], abs=1e-7)
        assert len(log.att_t_us) == 50 and np.allclose(log.att_q_ned_from_body_wxyz[0], [0, 0, 0, 1])
        assert len(log.gnss) == 5
        g = log.gnss[0]
        assert g.t_us == 100_000_020 and g.fix_type == FixType.FIX_3D and g.num_sats == 13
        assert g.lat_deg == pytest.approx(39.8136058) and g.alt_m == pytest.approx(1785.055)
        assert g.hdop == pytest.approx(0.81) and g.h_acc_m == pytest.approx(1.9) and g.v_acc_m == pytest.approx(2.4)
        assert g.vel_ned_mps is not None and g.vel_ned_mps == pytest.approx([1.0, -2.0, 0.5])
        assert log.origin is not None and math.degrees(log.origin.lat_rad) == pytest.approx(39.8136058)

    def test_pyulog_rewrite_reads_the_same(self, tmp_path: Path) -> None:
        """pyulog's own writer (ULog.write_ulog) produces a file that reads to the same samples."""
        from pyulog import ULog

        first = tmp_path / "a.ulg"
        write_ulog(first, n_imu=100)
        again = tmp_path / "b.ulg"
        ULog(str(first)).write_ulog(str(again))
        a, b = read_log(first), read_log(again)
        assert np.array_equal(a.imu_t_us, b.imu_t_us)
        assert np.array_equal(a.imu_acc_body_mps2, b.imu_acc_body_mps2)
        assert [g.t_us for g in a.gnss] == [g.t_us for g in b.gnss]

    def test_truncated_ulg(self, tmp_path: Path) -> None:
        """A file cut in the middle of a message still reads what came before it (pyulog's recovery)."""
        path = tmp_path / "cut.ulg"
        write_ulog(path)
        data = path.read_bytes()
        path.write_bytes(data[: len(data) // 2 + 7])
        log = read_log(path)
        assert 100 <= len(log.imu_t_us) < 250
