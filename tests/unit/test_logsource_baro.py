"""companion.logsource: the vehicle's barometer from every log format, on the IMU's clock (issue 14 point 5)."""

from __future__ import annotations

import functools
import io
import math
import struct
import zipfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from companion.logsource import LogData, LogError, flightlog_dir, read_log
from estimator.baro import pressure_altitude_m, pressure_pa
from estimator.types import FixType, FloatArray
from tests.unit.test_logsource import _write_tlog
from tests.unit.test_logsource_hostile import _read_bytes
from tests.unit.test_logsource_ulg import _msg

DATA = flightlog_dir()
LOG171 = "ardupilot-copter-quad-ac33dev-2015-log171"
AQUAQUAD = "px4-quad-aquaquad-2016-09-17"

_read_cached = functools.lru_cache(maxsize=None)(read_log)


def _path_or_skip(name: str) -> Path:
    path = DATA / name
    if not path.exists():
        pytest.skip(f"{name} is not in the shared flight-log folder ({DATA})")
    return path


# Per real log: barometer samples, mean rate (Hz) and median interval (ms) as measured from the file, and a
# window (s, log clock) where the vehicle climbs, with whether the climb's size matches the GNSS's (the
# correlation is asked of every one).
#  - log171 BARO: 10 Hz (one 2.1 s hole when arming, at 72.6 s); a climb of 4.2 m at 133-148 s.
#  - aquaquad sensor_combined: a new sample every 26 or 52 ms, so ~28 Hz, and 5-10 m sample-to-sample
#    noise in flight; its GNSS height is wrong by up to 25 m after ~120 s (SOURCES.md), so only the short
#    punch-out at 129-135.5 s is compared, by correlation: the baro climbs 9.4 m where the GNSS climbs 13.9.
#  - swiss (InertialNav PX4 export): 45 Hz after the held rows are dropped; the launch climb, 75 m.
#  - optflow / quad122a (ArduCopter exports): 9-10 Hz NTUN; their "GNSS" height is the autopilot's RelAlt
#    (follows the baro, so the comparison is not independent). optflow's 3 m take-off reads 4.1 m on the
#    baro: its size is not compared.
#  - f450: 28 Hz; the climb at 32-42 s is before the GPS glitch (115 s on).
BARO_EXPECTED: dict[str, tuple[int, float, float, tuple[float, float], bool]] = {
    f"{LOG171}.bin": (2383, 9.8, 101.0, (133.0, 148.0), True),
    AQUAQUAD: (3397, 28.4, 26.2, (129.0, 135.5), False),
    "inertialnav-px4-plane-2014-swiss.zip": (6720, 44.8, 20.1, (17.0, 47.0), True),
    "inertialnav-quad-2014-optflow-lowalt.zip": (8117, 9.6, 104.0, (0.0, 30.0), False),
    "inertialnav-quad-2014-quad122a.zip": (3617, 9.0, 110.0, (53.0, 73.0), True),
    "inertialnav-quad-f450-2015-gpsglitch.zip": (4827, 28.3, 27.2, (32.0, 42.0), True),
}


def _mean_around(t_s: FloatArray, h: FloatArray, at_s: FloatArray, half_s: float = 0.5) -> FloatArray:
    """Mean of the samples within +-half_s of each query time (NaN where there are none)."""
    csum = np.concatenate(([0.0], np.cumsum(h)))
    i0, i1 = np.searchsorted(t_s, at_s - half_s), np.searchsorted(t_s, at_s + half_s)
    n = i1 - i0
    out: FloatArray = np.where(n > 0, (csum[i1] - csum[i0]) / np.maximum(n, 1), np.nan)
    return out


def climb_figures(log: LogData, window_s: tuple[float, float]) -> tuple[float, float, float]:
    """(correlation, GNSS climb m, baro climb m) in the window: the 1 s mean of the baro at each 3-D fix's
    time against the fix's height; the climbs from the 1 s means at the window's ends."""
    a, b = window_s
    fixes = [g for g in log.gnss if g.fix_type >= FixType.FIX_3D and a <= g.t_us / 1e6 <= b]
    t_g = np.array([g.t_us / 1e6 for g in fixes])
    h_g = np.array([g.alt_m for g in fixes])
    t_b = log.baro_t_us / 1e6
    h_b = _mean_around(t_b, log.baro_alt_m, t_g)
    corr = float(np.corrcoef(h_g, h_b)[0, 1])
    ends = np.array([a + 0.5, b - 0.5])
    g_ends = _mean_around(t_g, h_g, ends)
    b_ends = _mean_around(t_b, log.baro_alt_m, ends)
    return corr, float(g_ends[1] - g_ends[0]), float(b_ends[1] - b_ends[0])


class TestRealLogs:
    """Each shared log with a barometer gives it at the file's rate, on the IMU's clock, following the climbs."""

    @pytest.mark.parametrize("name", list(BARO_EXPECTED))
    def test_count_rate_span(self, name: str) -> None:
        """The count and rate measured from the file; times increasing, inside the IMU's span; nothing refused."""
        # GIVEN a shared log WHEN it is read
        log = _read_cached(_path_or_skip(name))
        n, rate_hz, median_ms, _, _ = BARO_EXPECTED[name]
        t = log.baro_t_us
        # THEN every barometer record is there, finite, in increasing time
        assert len(t) == n == len(log.baro) and not log.rejected
        assert np.all(np.diff(t) > 0) and np.all(np.isfinite(log.baro_alt_m))
        assert (n - 1) / ((t[-1] - t[0]) / 1e6) == pytest.approx(rate_hz, rel=0.01)
        assert np.median(np.diff(t)) / 1e3 == pytest.approx(median_ms, abs=0.5)
        # AND it lies on the IMU's clock: within its span, give or take one baro interval at the ends
        # (aquaquad's first sensor_combined row carries a baro sample 42 ms older than its gyro sample)
        assert log.imu_t_us[0] - 100_000 <= t[0] and t[-1] <= log.imu_t_us[-1] + 100_000
        assert log.baro[3].t_us == t[3] and log.baro[3].alt_m == log.baro_alt_m[3]
        assert f"baro {n}" in log.summary()

    @pytest.mark.parametrize("name", list(BARO_EXPECTED))
    def test_climb_tracks_gnss(self, name: str) -> None:
        """In a climb the baro height follows the GNSS height (correlation > 0.9; size within 30 % where the
        log's GNSS height can be trusted for it)."""
        log = _read_cached(_path_or_skip(name))
        window, compare_size = BARO_EXPECTED[name][3], BARO_EXPECTED[name][4]
        corr, climb_gnss_m, climb_baro_m = climb_figures(log, window)
        assert climb_gnss_m > 2.5  # a climb
        assert corr > 0.9
        if compare_size:
            assert climb_baro_m / climb_gnss_m == pytest.approx(1.0, abs=0.3)

    def test_log171_is_isa_pressure_altitude(self) -> None:
        """log171's BARO Press becomes ISA pressure altitude (about 526 m at the field), not BARO's Alt (0 at
        its ground calibration): what SCALED_PRESSURE would carry live."""
        log = _read_cached(_path_or_skip(f"{LOG171}.bin"))
        assert log.baro_alt_m[0] == pytest.approx(pressure_altitude_m(95167.164), abs=0.01)  # first record
        assert log.baro_alt_m.min() > 520.0 and log.baro_alt_m.max() < 540.0

    @pytest.mark.parametrize("name", sorted(p.name for p in (DATA / "tlog").glob("*.tlog")) or ["(none)"])
    def test_shared_tlogs_have_no_barometer(self, name: str) -> None:
        """The tlog conversions carry no SCALED_PRESSURE: empty baro and a note saying so."""
        log = _read_cached(_path_or_skip(f"tlog/{name}"))
        assert len(log.baro_t_us) == 0 and log.baro == []
        assert "no barometer: no usable SCALED_PRESSURE in this log" in log.notes

    @pytest.mark.parametrize("stem", [s[:-4] for s in BARO_EXPECTED if s.endswith(".zip")])
    def test_inertialnav_zip_equals_its_tlog(self, stem: str) -> None:
        """The zip reader gives the samples of the checked tlog conversion: same IMU, GPS and clocks."""
        z = _read_cached(_path_or_skip(f"{stem}.zip"))
        t = _read_cached(_path_or_skip(f"tlog/{stem}.tlog"))
        assert np.array_equal(z.imu_t_us, t.imu_t_us) and z.autopilot == t.autopilot
        assert np.allclose(z.imu_acc_body_mps2, t.imu_acc_body_mps2, rtol=1e-6, atol=1e-6)
        assert np.allclose(z.imu_gyro_body_radps, t.imu_gyro_body_radps, rtol=1e-6, atol=1e-7)
        assert [g.t_us for g in z.gnss] == [g.t_us for g in t.gnss]
        assert max(abs(a.lat_deg - b.lat_deg) for a, b in zip(z.gnss, t.gnss, strict=True)) < 1e-7
        assert max(abs(a.alt_m - b.alt_m) for a, b in zip(z.gnss, t.gnss, strict=True)) < 1e-3
        assert z.origin is not None and t.origin is not None
        assert z.origin.alt_m == pytest.approx(t.origin.alt_m, abs=1e-3)
        assert z.window_us == t.window_us and not z.rejected
        if "f450" in stem:  # its ATT.txt is a truncated quaternion; the tlog has the rebuilt attitude
            assert len(z.att_t_us) == 0 and any("quaternion" in n for n in z.notes)
        else:
            assert np.all(np.abs(z.att_t_us - t.att_t_us) <= 500)  # the tlog rounds to the ms
            dots = np.abs(np.sum(z.att_q_ned_from_body_wxyz * t.att_q_ned_from_body_wxyz, axis=1))
            assert dots.min() > 1 - 1e-9


def _scaled_pressure(t_ms: int, press_hpa: float) -> object:
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    return mavlink.MAVLink_scaled_pressure_message(t_ms, press_hpa, 0.0, 2000, 0)


class TestTlog:
    """SCALED_PRESSURE written with pymavlink's own encoder reads back as the altitude it was made from."""

    def _flight(self, baro: list[tuple[int, float]]) -> list[tuple[int, object]]:
        from pymavlink.dialects.v20 import ardupilotmega as mavlink

        off = 1_700_000_000_000_000
        recs: list[tuple[int, object]] = [(off, mavlink.MAVLink_heartbeat_message(2, 3, 1, 0, 4, 3))]
        for k in range(100):  # 50 Hz HIGHRES_IMU for 2 s
            t_us = 1_000_000 + 20_000 * k
            imu = mavlink.MAVLink_highres_imu_message(t_us, 0.1, 0.2, -9.8, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0x3F)
            recs.append((off + t_us, imu))
        for i, (t_ms, press_hpa) in enumerate(baro):  # recorded 10 Hz in the given order, whatever their stamps
            rec_us = off + 1_000_000 + 100_000 * i
            recs.append((rec_us + 4, _scaled_pressure(t_ms, press_hpa)))
            # the autopilot's second barometer, 30 hPa off: never mixed in
            recs.append((rec_us + 8, mavlink.MAVLink_scaled_pressure2_message(t_ms, press_hpa + 30, 0, 0)))
        recs.sort(key=lambda r: r[0])
        return recs

    def test_round_trip_to_a_centimetre(self, tmp_path: Path) -> None:
        """A climb from 580 m to 600 m at 10 Hz reads back to 1 cm, stamped time_boot_ms on the IMU's clock."""
        # GIVEN SCALED_PRESSURE (hPa) made from known pressure altitudes
        alts = np.linspace(580.0, 600.0, 20)
        baro = [(1000 + 100 * k, pressure_pa(float(a)) / 100.0) for k, a in enumerate(alts)]
        path = tmp_path / "flight.tlog"
        _write_tlog(path, self._flight(baro))
        # WHEN read
        log = read_log(path)
        # THEN the altitudes and times come back; SCALED_PRESSURE2 is not read
        assert list(log.baro_t_us) == [1_000_000 + 100_000 * k for k in range(20)]
        assert np.max(np.abs(log.baro_alt_m - alts)) < 0.01
        assert log.counts["SCALED_PRESSURE"] == 20 and log.counts["SCALED_PRESSURE2"] == 20
        assert not log.rejected and not any("barometer" in n for n in log.notes)

    def test_bad_records_are_counted_not_returned(self, tmp_path: Path) -> None:
        """NaN and 0 hPa, a pressure no barometer reads, a repeated and a backwards time: counted, dropped."""
        good = pressure_pa(500.0) / 100.0
        baro = [(1000, good), (1100, math.nan), (1200, 0.0), (1300, good), (1300, good), (1250, good),
                (1400, 5.0), (1500, good)]  # fmt: skip
        path = tmp_path / "bad.tlog"
        _write_tlog(path, self._flight(baro))
        log = read_log(path)
        assert list(log.baro_t_us) == [1_000_000, 1_300_000, 1_500_000]
        assert np.allclose(log.baro_alt_m, 500.0, atol=0.01)
        assert log.rejected == {
            "baro_non_finite": 1,
            "baro_zero_pressure": 1,
            "baro_pressure_out_of_range": 1,
            "baro_time_not_increasing": 2,
        }


# DataFlash of ArduPilot 4.x, trimmed: (type id, DataFlash format, struct format, columns)
DF_FORMATS = {
    "IMU": (130, "QBffffff", "<QBffffff", "TimeUS,I,GyrX,GyrY,GyrZ,AccX,AccY,AccZ"),
    "BARO": (131, "QBffcfIffB", "<QBffhfIffB", "TimeUS,I,Alt,Press,Temp,CRt,SMS,Offset,GndTemp,Health"),
}


def _df(name: str, *values: float) -> bytes:
    type_id, _fmt, layout, _cols = DF_FORMATS[name]
    return b"\xa3\x95" + bytes([type_id]) + struct.pack(layout, *values)


def _df_header() -> bytes:
    out = b""
    for name, (tid, fmt, layout, cols) in DF_FORMATS.items():
        length = 3 + struct.calcsize(layout)
        out += b"\xa3\x95\x80" + struct.pack("<BB4s16s64s", tid, length, name.encode(), fmt.encode(), cols.encode())
    return out


class TestDataFlash:
    """Newer DataFlash BARO: instance 0 only, its Press as ISA altitude, unhealthy and zero readings refused."""

    def test_instance_health_and_pressure(self, tmp_path: Path) -> None:
        """Instance 1 is not mixed in; Health 0 and Press 0 are counted; times are TimeUS."""
        out = bytearray(_df_header())
        for k in range(50):  # 50 Hz IMU, 10 Hz BARO of two instances
            t = 20_000_000 + 20_000 * k
            out += _df("IMU", t, 0, 0.0, 0.0, 0.0, 0.0, 0.0, -9.8)
            if k % 5 == 0:
                press = 0.0 if k == 10 else pressure_pa(600.0 + k)
                healthy = 0 if k == 20 else 1
                out += _df("BARO", t + 3, 0, 0.0 + k, press, 2500, 0.0, t // 1000, 0.0, 25.0, healthy)
                out += _df("BARO", t + 4, 1, 99.0, pressure_pa(900.0), 2500, 0.0, t // 1000, 0.0, 25.0, 1)
        path = tmp_path / "00000007.BIN"
        path.write_bytes(bytes(out))
        log = read_log(path)
        assert list(log.baro_t_us) == [20_000_003 + 100_000 * k for k in range(10) if k not in (2, 4)]
        assert log.baro_alt_m == pytest.approx([600.0 + 5 * k for k in range(10) if k not in (2, 4)], abs=0.01)
        assert log.rejected == {"baro_zero_pressure": 1, "baro_unhealthy": 1}


def _ulog(path: Path, formats: dict[str, str], data: list[tuple[str, bytes]]) -> None:
    """A ULog v1 file with these formats, one subscription each (msg id = order), and these data messages."""
    out = bytearray(b"ULog\x01\x12\x35" + bytes([1]) + struct.pack("<Q", 0))
    out += _msg(b"B", bytes(16) + struct.pack("<3Q", 0, 0, 0))
    ids = {name: k for k, name in enumerate(formats)}
    for name, fmt in formats.items():
        out += _msg(b"F", f"{name}:{fmt}".encode())
    for name, mid in ids.items():
        out += _msg(b"A", struct.pack("<BH", 0, mid) + name.encode())
    for name, payload in data:
        out += _msg(b"D", struct.pack("<H", ids[name]) + payload)
    path.write_bytes(bytes(out))


SC_IMU = "uint64_t timestamp;float[3] gyro_rad;float[3] accelerometer_m_s2;"
INVALID_REL = 2**31 - 1


class TestPx4:
    """sensor_combined's baro (repeated in every IMU row) and the newer vehicle_air_data topic."""

    def test_sensor_combined_repeats_are_one_sample(self, tmp_path: Path) -> None:
        """250 Hz rows carrying a 50 Hz baro: 50 samples at their own times; rows before the first are empty."""
        # GIVEN rows at 4 ms; a new baro sample every fifth row, 1 ms before it; none in the first two rows
        fmt = SC_IMU + "int32_t baro_timestamp_relative;float baro_alt_meter;"
        rows = []
        for k in range(2, 252):
            t = 100_000_000 + 4000 * k
            j = k - k % 5  # the row at which the current sample arrived
            t_baro = 100_000_000 + 4000 * j - 1000
            rel = INVALID_REL if k < 5 else t_baro - t
            rows.append(("sensor_combined", struct.pack("<Q6fif", t, 0, 0, 0, 0, 0, -9.8, rel, 1600.0 + j / 100)))
        path = tmp_path / "sc.ulg"
        _ulog(path, {"sensor_combined": fmt}, rows)
        # WHEN read
        log = read_log(path)
        # THEN one sample per baro measurement, stamped with its own time
        assert list(log.baro_t_us) == [100_000_000 + 4000 * j - 1000 for j in range(5, 252, 5)]
        assert log.baro_alt_m == pytest.approx([1600.0 + j / 100 for j in range(5, 252, 5)], abs=1e-4)
        assert not log.rejected
        assert "barometer: 50 distinct samples in 247 sensor_combined rows" in log.notes

    def test_vehicle_air_data(self, tmp_path: Path) -> None:
        """Newer PX4: sensor_combined without baro, vehicle_air_data's baro_alt_meter at timestamp_sample."""
        formats = {
            "sensor_combined": SC_IMU,
            "vehicle_air_data": "uint64_t timestamp;uint64_t timestamp_sample;float baro_alt_meter;",
        }
        data = []
        for k in range(100):
            t = 50_000_000 + 4000 * k
            data.append(("sensor_combined", struct.pack("<Q6f", t, 0, 0, 0, 0, 0, -9.8)))
            if k % 10 == 0:
                alt = math.nan if k == 50 else 300.0 + k
                data.append(("vehicle_air_data", struct.pack("<QQf", t + 500, t - 2000, alt)))
        path = tmp_path / "air.ulg"
        _ulog(path, formats, data)
        log = read_log(path)
        assert list(log.baro_t_us) == [50_000_000 + 4000 * k - 2000 for k in range(0, 100, 10) if k != 50]
        assert log.baro_alt_m == pytest.approx([300.0 + k for k in range(0, 100, 10) if k != 50])
        assert log.rejected == {"baro_non_finite": 1}

    def test_no_barometer_is_noted(self, tmp_path: Path) -> None:
        """A ULog without any baro field reads, with an empty baro and a note."""
        path = tmp_path / "imu.ulg"
        data = [("sensor_combined", struct.pack("<Q6f", 1000 + 4000 * k, 0, 0, 0, 0, 0, -9.8)) for k in range(10)]
        _ulog(path, {"sensor_combined": SC_IMU}, data)
        log = read_log(path)
        assert len(log.baro_t_us) == 0 and any(n.startswith("no barometer") for n in log.notes)


class TestPlainCsv:
    """The plain CSV's optional baro_alt_m column: nan is a row without a reading, inf is a bad one."""

    def test_baro_column(self, tmp_path: Path) -> None:
        """Readings come back on the rows' times; nan rows are skipped silently, inf counted."""
        path = tmp_path / "imu.csv"
        path.write_text(
            "t_us,acc_x,acc_y,acc_z,baro_alt_m\n"
            "1000,0,0,-9.8,12.5\n2000,0,0,-9.8,nan\n3000,0,0,-9.8,inf\n4000,0,0,-9.8,12.75\n"
        )
        log = read_log(path)
        assert list(log.baro_t_us) == [1000, 4000] and list(log.baro_alt_m) == [12.5, 12.75]
        assert log.rejected == {"baro_non_finite": 1} and len(log.imu_t_us) == 4


def _inav_zip(path: Path, *, px4: bool, ntun_baro: list[float]) -> None:
    """A small InertialNav replay set: 20 Hz IMU and NTUN, 5 Hz GPS (and GPSraw for a PX4 export)."""
    imu = "".join(f"{50.0 * k} {50.0 * k} 0 0 0 0 0 -9.8\n" for k in range(len(ntun_baro)))
    gps = "".join(
        f"{200.0 * k} 3 {200.0 * k} 0 0 0 -37.87 144.67 {10 + k} {10 + k} 1.0 90.0 0.0 0\n"
        for k in range(len(ntun_baro) // 4)
    )
    ntun = "".join(f"{50.0 * k} {50.0 * k} 0 0 0 0 0 0 {h} 0\n" for k, h in enumerate(ntun_baro))
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("IMU.txt", imu)
        zf.writestr("GPS.txt", gps)
        zf.writestr("NTUN.txt", ntun)
        if px4:
            raw = "".join(f"{200.0 * k} -37.87 144.67 {10 + k} 1.0 0.0 0.0\n" for k in range(len(ntun_baro) // 4))
            zf.writestr("GPSraw.txt", raw)


class TestInertialNavZip:
    """NTUN's baro height (0-based column 8; column 7 is airspeed), held rows of the PX4 exports merged."""

    def test_ardupilot_export(self, tmp_path: Path) -> None:
        """Every NTUN row is a reading, repeats included; a NaN height is counted."""
        path = tmp_path / "set.zip"
        _inav_zip(path, px4=False, ntun_baro=[0.5, 0.5, 0.75, math.nan, 1.0, 1.25, 1.5, 1.75])
        log = read_log(path)
        assert log.source_format == "inertialnav" and log.autopilot == "ardupilot"
        assert list(log.baro_t_us) == [0, 50_000, 100_000, 200_000, 250_000, 300_000, 350_000]
        assert list(log.baro_alt_m) == [0.5, 0.5, 0.75, 1.0, 1.25, 1.5, 1.75]
        assert log.rejected == {"baro_non_finite": 1}
        assert log.gnss[1].vel_ned_mps is not None and log.gnss[1].vel_ned_mps[:2] == pytest.approx([0.0, 1.0])

    def test_px4_export_holds_are_dropped(self, tmp_path: Path) -> None:
        """A PX4 export's repeated value is the held sample: its first row only."""
        path = tmp_path / "set.zip"
        _inav_zip(path, px4=True, ntun_baro=[400.0, 400.0, 400.5, 400.5, 400.5, 401.0, 401.5, 401.5])
        log = read_log(path)
        assert log.autopilot == "px4"
        assert list(log.baro_t_us) == [0, 100_000, 250_000, 300_000]
        assert list(log.baro_alt_m) == [400.0, 400.5, 401.0, 401.5]
        assert log.gnss[1].vel_ned_mps is not None and log.gnss[1].vel_ned_mps == pytest.approx([1.0, 0.0, 0.0])

    @pytest.mark.parametrize(
        ("content", "message"),
        [(b"PK\x03\x04 not really a zip", "not a readable zip"), (None, "not an InertialNav replay set")],
    )
    def test_not_a_set(self, tmp_path: Path, content: bytes | None, message: str) -> None:
        """A damaged archive, or one without IMU.txt and GPS.txt, is a LogError saying which."""
        path = tmp_path / "x.zip"
        if content is None:
            buf = io.BytesIO()
            with zipfile.ZipFile(buf, "w") as zf:
                zf.writestr("README.txt", "hello")
            content = buf.getvalue()
        path.write_bytes(content)
        with pytest.raises(LogError, match=message):
            read_log(path)

    @settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
    @given(
        tables=st.dictionaries(
            st.sampled_from(["IMU.txt", "GPS.txt", "GPSraw.txt", "ATT.txt", "NTUN.txt"]),
            st.integers(0, 14).flatmap(
                lambda ncol: st.lists(st.lists(st.floats(width=32), min_size=ncol, max_size=ncol), max_size=6)
            ),
        )
    )
    def test_arbitrary_tables(self, tables: dict[str, list[list[float]]]) -> None:
        """Any tables of numbers (NaN, inf, any width) in a set: finite data or a LogError, nothing else."""
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w") as zf:
            for name, rows in tables.items():
                zf.writestr(name, "".join(" ".join(repr(v) for v in row) + "\n" for row in rows))
        _read_bytes(buf.getvalue(), ".zip")
