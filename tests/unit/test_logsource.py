"""companion.logsource: every real log of the data folder reads, with the counts SOURCES.md states."""

from __future__ import annotations

import functools
import io
import math
import struct
from pathlib import Path

import numpy as np
import pytest

from companion.logsource import LogError, flightlog_dir, read_log, write_imu_csv
from estimator.types import FixType, GnssGeodetic

DATA = flightlog_dir()
LOG171 = "ardupilot-copter-quad-ac33dev-2015-log171"
AQUAQUAD = "px4-quad-aquaquad-2016-09-17"

# SOURCES.md, "Per file" table: HIGHRES_IMU, ATTITUDE, GPS_RAW_INT, autopilot, first/last IMU time (s),
# origin latitude (deg) from the "usable window and local origin" table.
EXPECTED = {
    f"tlog/{LOG171}.tlog": (11916, 2383, 1199, "ardupilot", 11.46, 254.07, -35.3623738),
    "tlog/inertialnav-quad-2014-quad122a.tlog": (18004, 3618, 2001, "ardupilot", 0.0, 400.08, -37.870331),
    "tlog/inertialnav-quad-2014-optflow-lowalt.tlog": (40520, 48494, 4235, "ardupilot", 0.0, 848.92, -37.859502),
    "tlog/inertialnav-quad-f450-2015-gpsglitch.tlog": (6321, 6321, 853, "px4", 0.0, 170.39, 39.842237),
    "tlog/inertialnav-px4-plane-2014-swiss.tlog": (20444, 7364, 752, "px4", 0.0, 150.16, 47.389134),
    f"tlog/{AQUAQUAD}.tlog": (29262, 10976, 587, "px4", 108.68, 228.09, 39.8136066),
    # the native DataFlash log: IMU/ATT/GPS record counts equal the tlog's (SOURCES.md: "per-type
    # counts equal the source's sample counts")
    f"{LOG171}.bin": (11916, 2383, 1199, "ardupilot", 11.46, 254.07, -35.3623738),
    # the pyulog CSV export (sensor_combined, vehicle_attitude, vehicle_gps_position rows)
    AQUAQUAD: (29262, 10976, 587, "px4", 108.68, 228.09, 39.8136066),
}

# each real log is read once for the whole module (the tests only look at the result)
_read_cached = functools.lru_cache(maxsize=None)(read_log)

needs_data = pytest.mark.skipif(not DATA.is_dir(), reason="shared flight-log folder not present")


def _all_real_logs() -> list[str]:
    if not DATA.is_dir():
        return list(EXPECTED)
    found = [p.name for p in DATA.glob("*.bin")] + [f"tlog/{p.name}" for p in DATA.glob("tlog/*.tlog")]
    return [*sorted(found), AQUAQUAD]


@needs_data
class TestRealLogs:
    """Every .bin and .tlog in the data folder reads without error and matches SOURCES.md."""

    @pytest.mark.parametrize("name", _all_real_logs())
    def test_counts_span_origin(self, name: str) -> None:
        """Counts, time span, autopilot and origin are those SOURCES.md measured."""
        # GIVEN a real log listed in SOURCES.md (a new file in the folder must be added to EXPECTED)
        assert name in EXPECTED, f"{name} is not described in SOURCES.md's table"
        n_imu, n_att, n_gps, autopilot, t0_s, t1_s, lat0 = EXPECTED[name]
        # WHEN it is read
        log = _read_cached(DATA / name)
        # THEN the counts and clocks agree with the table
        assert len(log.imu_t_us) == n_imu
        assert len(log.att_t_us) == n_att
        assert len(log.gnss) == n_gps
        assert log.autopilot == autopilot
        assert log.imu_t_us[0] / 1e6 == pytest.approx(t0_s, abs=0.1)
        assert max(log.imu_t_us[-1], log.gnss[-1].t_us) / 1e6 == pytest.approx(t1_s, abs=0.1)
        assert np.all(np.diff(log.imu_t_us) > 0)
        assert log.origin is not None and math.degrees(log.origin.lat_rad) == pytest.approx(lat0, abs=1e-6)
        assert not log.rejected
        # specific force, body FRD: z is the large negative component at the start (on the ground,
        # or hand-held before the swiss plane's launch)
        assert np.median(log.imu_acc_body_mps2[:20, 2]) < -8.0
        q = log.att_q_ned_from_body_wxyz
        assert np.allclose(np.linalg.norm(q, axis=1), 1.0)
        # the GNSS times lie on the IMU clock (within the log's span)
        t_gps = np.array([g.t_us for g in log.gnss])
        assert t_gps.min() >= log.imu_t_us[0] - 1_000_000 and t_gps.max() <= log.imu_t_us[-1] + 1_000_000

    def test_log171_bin_equals_tlog(self) -> None:
        """The DataFlash log and its tlog conversion give the same samples, times and GPS quality."""
        # GIVEN log171 as .bin and as .tlog WHEN both are read
        b, t = _read_cached(DATA / f"{LOG171}.bin"), _read_cached(DATA / "tlog" / f"{LOG171}.tlog")
        # THEN IMU and attitude agree to single precision at identical times
        assert np.array_equal(b.imu_t_us, t.imu_t_us)
        assert np.allclose(b.imu_acc_body_mps2, t.imu_acc_body_mps2, rtol=1e-6, atol=1e-6)
        assert np.allclose(b.imu_gyro_body_radps, t.imu_gyro_body_radps, rtol=1e-6, atol=1e-7)
        assert np.all(np.abs(b.att_t_us - t.att_t_us) <= 1000)  # tlog rounds to the ms
        dots = np.abs(np.sum(b.att_q_ned_from_body_wxyz * t.att_q_ned_from_body_wxyz, axis=1))
        assert dots.min() > 1 - 1e-9
        # AND GPS is on the boot clock via the T field, with HDop and UBX3 accuracies merged
        assert [g.t_us for g in b.gnss] == [g.t_us for g in t.gnss]
        assert b.origin == t.origin
        for gb, gt in zip(b.gnss, t.gnss, strict=True):
            assert gb.fix_type == gt.fix_type
            assert gb.lat_deg == pytest.approx(gt.lat_deg, abs=1e-7)
            assert gb.hdop == pytest.approx(gt.hdop, abs=0.006, nan_ok=True)  # 99.99 = unknown = NaN
            assert gb.h_acc_m == pytest.approx(gt.h_acc_m, abs=1e-3)
            assert math.isnan(gt.vdop) and math.isnan(gb.vdop)
        # the first 161 GPS records carry Status=1 (no fix), then 3-D; HDop 1.45-1.59 once fixed
        assert [g.fix_type for g in b.gnss[:161]] == [FixType.NO_FIX] * 161
        fixed = [g for g in b.gnss if g.fix_type >= FixType.FIX_3D]
        assert min(g.hdop for g in fixed) >= 1.4 and max(g.hdop for g in fixed) <= 1.6
        # the .bin keeps the vertical velocity (VZ); GPS_RAW_INT has none
        assert all(g.vel_ned_mps is not None and np.isfinite(g.vel_ned_mps[2]) for g in b.gnss)
        assert all(g.vel_ned_mps is not None and np.isnan(g.vel_ned_mps[2]) for g in t.gnss)
        assert b.window_us == (85_000_000, 215_000_000) and b.static_window_us is not None

    def test_fast_tlog_path_equals_pymavlink_mavlogfile(self) -> None:
        """The header-framed fast reader and the robust loop agree; the loop matches pymavlink's mavlogfile."""
        from pymavlink import mavutil

        from companion import logsource

        path = DATA / "tlog" / "inertialnav-quad-f450-2015-gpsglitch.tlog"
        fast = _read_cached(path)
        slow = logsource._tlog_from(path, logsource._tlog_records_robust(path.read_bytes(), []), [])
        # and the robust loop yields what pymavlink's own mavlogfile yields, record time included
        mlog = mavutil.mavlogfile(str(path), robust_parsing=True)
        try:
            ours = list(logsource._tlog_records_robust(path.read_bytes()[:200_000], []))
            theirs = []
            with open(path, "rb") as fh:
                small = fh.read(200_000)
            mlog.f.close()
            mlog.f = io.BytesIO(small)
            while (m := mlog.recv_msg()) is not None:
                theirs.append((m.get_type(), round(m._timestamp * 1e6)))
        finally:
            mlog.close()
        assert [(m.get_type(), round(t)) for m, t in ours] == theirs
        assert fast.counts == slow.counts
        assert np.array_equal(fast.imu_t_us, slow.imu_t_us)
        assert np.array_equal(fast.imu_acc_body_mps2, slow.imu_acc_body_mps2)
        assert np.array_equal(fast.att_q_ned_from_body_wxyz, slow.att_q_ned_from_body_wxyz)

        def key(g: GnssGeodetic) -> tuple[object, ...]:
            return (g.t_us, g.lat_deg, g.lon_deg, g.alt_m, g.fix_type, g.num_sats, str(g.vel_ned_mps))

        assert [key(g) for g in fast.gnss] == [key(g) for g in slow.gnss]
        assert fast.origin == slow.origin

    def test_px4_csv_export_equals_tlog(self) -> None:
        """The pyulog CSV export and its tlog conversion agree (IMU, attitude, GPS accuracies)."""
        c, t = _read_cached(DATA / AQUAQUAD), _read_cached(DATA / "tlog" / f"{AQUAQUAD}.tlog")
        assert np.array_equal(c.imu_t_us, t.imu_t_us)
        assert np.allclose(c.imu_acc_body_mps2, t.imu_acc_body_mps2, rtol=1e-6, atol=1e-6)
        assert np.allclose(c.imu_gyro_body_radps, t.imu_gyro_body_radps, rtol=1e-6, atol=1e-7)
        gc, gt = c.gnss[10], t.gnss[10]
        assert gc.t_us == gt.t_us and gc.hdop == pytest.approx(gt.hdop, abs=0.006)
        assert gc.h_acc_m == pytest.approx(gt.h_acc_m, abs=1e-3)
        assert gc.fix_type == gt.fix_type and gc.num_sats == gt.num_sats
        # one sensor_combined file of the export selects the whole export
        one = _read_cached(DATA / AQUAQUAD / "17_20_28_sensor_combined_0.csv")
        assert len(one.gnss) == len(c.gnss)

    def test_sample_lists_match_arrays(self) -> None:
        """log.imu / log.attitude are the arrays as ImuSample / AttitudeSample objects."""
        log = _read_cached(DATA / "tlog" / "inertialnav-quad-f450-2015-gpsglitch.tlog")
        assert len(log.imu) == len(log.imu_t_us) and log.imu[5].t_us == log.imu_t_us[5]
        assert np.array_equal(log.imu[5].acc_body_mps2, log.imu_acc_body_mps2[5])
        assert log.attitude[-1].t_us == log.att_t_us[-1]
        t, acc, _ = log.imu_arrays((10_000_000, 20_000_000))
        assert t.min() >= 10_000_000 and t.max() < 20_000_000 and len(acc) == len(t)


def _write_tlog(path: Path, records: list[tuple[int, object]]) -> None:
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    mav.robust_parsing = True
    with path.open("wb") as fh:
        for rec_us, item in records:
            fh.write(struct.pack(">Q", rec_us))
            fh.write(item if isinstance(item, bytes) else item.pack(mav))  # type: ignore[attr-defined]


class TestSyntheticTlog:
    """Telemetry logs written here with pymavlink: the fallbacks and unknown-value rules."""

    def test_scaled_imu_quaternion_unix_gps_and_garbage(self, tmp_path: Path) -> None:
        """SCALED_IMU/ATTITUDE_QUATERNION fallbacks, Unix GPS time remapped, unknowns NaN, junk counted."""
        from pymavlink.dialects.v20 import ardupilotmega as mavlink

        # GIVEN an ArduPilot link: boot clock = record clock - 1.7e15 us; GPS_RAW_INT stamped in Unix us
        off = 1_700_000_000_000_000
        recs: list[tuple[int, object]] = [(off, mavlink.MAVLink_heartbeat_message(2, 3, 1, 0, 4, 3))]
        for k in range(50):
            t_ms = 1000 + 20 * k
            recs.append((off + t_ms * 1000, mavlink.MAVLink_scaled_imu_message(t_ms, 10, -20, -1000, 1, 2, 3, 0, 0, 0)))
            if k % 5 == 0:
                recs.append(
                    (off + t_ms * 1000 + 4, mavlink.MAVLink_attitude_quaternion_message(t_ms, 1, 0, 0, 0, 0, 0, 0))
                )
            if k % 10 == 0:
                gps = mavlink.MAVLink_gps_raw_int_message(
                    off + t_ms * 1000 + 500,
                    3,
                    -353623738,
                    1491658458,
                    591510,
                    65535,
                    150,
                    1200,
                    9000,
                    255,
                    0,
                    0,
                    1500,
                    0,
                    0,
                )
                recs.append((off + t_ms * 1000 + 8, gps))
        recs.insert(20, (off + 1_200_000, b"\xfd\x09garbage-bytes-here"))
        path = tmp_path / "flight.tlog"
        _write_tlog(path, recs)
        # WHEN read
        log = read_log(path)
        # THEN milli-g / mrad/s are converted and the boot clock is kept
        assert 48 <= len(log.imu_t_us) <= 50 and log.imu_t_us[0] == 1_000_000  # junk may eat one record
        assert log.imu_acc_body_mps2[0] == pytest.approx([0.0980665, -0.196133, -9.80665])
        assert log.imu_gyro_body_radps[0] == pytest.approx([0.001, 0.002, 0.003])
        assert len(log.att_t_us) == 10 and np.allclose(log.att_q_ned_from_body_wxyz[0], [1, 0, 0, 0])
        # AND the Unix-time GPS is placed on the boot clock through the record time stamps
        assert [g.t_us for g in log.gnss] == [1_000_008 + 200_000 * k for k in range(5)]
        g = log.gnss[0]
        assert math.isnan(g.hdop) and g.vdop == pytest.approx(1.5)  # eph 65535 = unknown
        assert math.isnan(g.h_acc_m) and g.v_acc_m == pytest.approx(1.5)  # h_acc 0 = unknown
        assert g.num_sats == -1 and g.vel_ned_mps is not None
        assert g.vel_ned_mps[:2] == pytest.approx([0.0, 12.0], abs=1e-9)  # 12 m/s due east
        assert log.autopilot == "ardupilot" and log.origin is not None  # first 3-D fix
        assert log.rejected.get("bad_data", 0) >= 1


class TestCsvAndErrors:
    """The plain CSV form, and clear errors for what is not a log."""

    def test_plain_csv_round_trip_and_rejection(self, tmp_path: Path) -> None:
        """write_imu_csv -> read_log gives the samples back; a NaN row is counted, not kept."""
        rng = np.random.default_rng(1)
        t = 5_000_000 + 10_000 * np.arange(100)
        acc, gyro = rng.normal(size=(100, 3)), rng.normal(size=(100, 3))
        acc[7, 1] = np.nan
        path = tmp_path / "imu.csv"
        write_imu_csv(path, t, acc, gyro)
        log = read_log(path)
        assert len(log.imu_t_us) == 99 and log.rejected == {"imu_non_finite": 1}
        assert np.allclose(log.imu_acc_body_mps2[:7], acc[:7], rtol=1e-8)
        assert log.imu_t_us[8] == t[9]

    def test_acc_only_csv_in_seconds(self, tmp_path: Path) -> None:
        """A CSV with t_s and only accelerometer columns reads; the gyro is NaN."""
        path = tmp_path / "acc.csv"
        path.write_text("t_s,acc_x,acc_y,acc_z\n0.00,0.1,0.2,-9.8\n0.01,0.1,0.2,-9.8\n")
        log = read_log(path)
        assert list(log.imu_t_us) == [0, 10_000] and np.isnan(log.imu_gyro_body_radps).all()

    @pytest.mark.parametrize(
        ("name", "content", "message"),
        [
            ("x.csv", "a,b\n1,2\n", "no time column"),
            ("y.csv", "t_us,foo\n1,2\n", "no IMU columns"),
            ("z.bin", "not a dataflash log at all" * 10, "DataFlash"),
            ("w.txt", "hello", "unknown log type"),
            ("v.tlog", "", "no IMU or GPS"),
        ],
    )
    def test_clear_errors(self, tmp_path: Path, name: str, content: str, message: str) -> None:
        """Files that are not logs raise LogError saying why."""
        path = tmp_path / name
        path.write_text(content)
        with pytest.raises(LogError, match=message):
            read_log(path)

    def test_missing_path(self, tmp_path: Path) -> None:
        """A path that does not exist is a LogError."""
        with pytest.raises(LogError, match="no such file"):
            read_log(tmp_path / "nope.bin")
