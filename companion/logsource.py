"""Real flight logs in, the estimator's sample types out: pure reading, no filtering.

``read_log(path)`` understands:

- ArduPilot DataFlash ``.bin`` (through pymavlink's DFReader): ``IMU`` (instance 0) -> :class:`ImuSample`,
  ``ATT`` (degrees, Z-Y-X Euler) -> :class:`AttitudeSample`, ``GPS`` -> :class:`GnssGeodetic` on the boot
  clock, merged with the receiver's accuracy record (``UBX3`` of Copter 3.3, ``GPA`` of newer firmware);
  ``BARO`` (instance 0) ``Press`` -> ISA pressure altitude.
- MAVLink telemetry ``.tlog`` (pymavlink), which is also the service's own flight record: ``HIGHRES_IMU``
  (else ``SCALED_IMU``, else ArduPilot's ``RAW_IMU``), ``ATTITUDE`` (else ``ATTITUDE_QUATERNION``),
  ``GPS_RAW_INT``, ``GPS_GLOBAL_ORIGIN`` -> ``origin``, ``HEARTBEAT`` -> ``autopilot``, ``SCALED_PRESSURE``
  (the autopilot's first barometer; not ``SCALED_PRESSURE2/3``) -> ISA pressure altitude.
- PX4 ``.ulg`` through pyulog (topics ``sensor_combined``, ``vehicle_gps_position``/``sensor_gps``,
  ``vehicle_attitude``, and ``vehicle_air_data`` where ``sensor_combined`` has no barometer), and the folder
  of CSV files that pyulog's ``ulog2csv`` writes (pass the folder or any one of its
  ``*_sensor_combined_0.csv`` files). Both run the same conversion; the data folder has no .ulg, so the
  .ulg path is tested on a small ULog that the test writes (ULog format v1).
- Paul Riseborough's InertialNav replay sets (``.zip`` of whitespace-separated text files, column meanings
  from that repository's reader ``code/main_closed_loop_float.cpp``): ``IMU.txt``, ``GPS.txt`` (velocities
  from ``GPSraw.txt`` where the set has it), ``ATT.txt`` (degrees, Z-Y-X Euler), ``NTUN.txt`` -> barometer.
- A plain CSV of IMU samples (see :data:`CSV_TIME_COLUMNS` and :data:`CSV_IMU_COLUMNS`), optionally with a
  barometer column (:data:`CSV_BARO_COLUMN`).

Times: every ``t_us`` is the source's own sample clock (the autopilot's boot time for ArduPilot and PX4
logs). Body frame FRD, specific force in m/s^2, rates in rad/s, as in ``estimator.types``. The barometer is
a height, up, in m, with an arbitrary offset (:class:`BaroSample`): ISA pressure altitude where the log has
the pressure, else the height the autopilot logged (PX4's ``baro_alt_meter``, standard atmosphere too; the
InertialNav sets' baro height, relative to take-off on the ArduPilot sets).

Bad records (non-finite values, unparsable bytes, zero pressures, barometer times that do not increase)
are skipped and counted in ``LogData.rejected``; a file that cannot be read at all raises :class:`LogError`
with the reason. A format or file without a barometer says so in ``LogData.notes``.

The arrays (``imu_t_us``, ``imu_acc_body_mps2``, ``imu_gyro_body_radps``, ...) are the primary storage so
that analyses stay vectorised; ``log.imu``, ``log.attitude`` and ``log.baro`` build the sample lists on
first use.
"""

from __future__ import annotations

import contextlib
import csv
import io
import math
import os
import re
import warnings
import zipfile
import zlib
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from estimator.baro import pressure_altitude_m
from estimator.geodesy import Origin
from estimator.quaternion import quat_from_euler_zyx
from estimator.types import NAN, AttitudeSample, BaroSample, FixType, FloatArray, GnssGeodetic, ImuSample

IntArray = np.ndarray[Any, np.dtype[np.int64]]

# Usable (in-flight, trustworthy) windows of the project's real logs, in seconds of the log's own
# clock, from ../shared/data/flightlogs/SOURCES.md. Keyed by the file name without extension (the
# ``.bin``/``.tlog`` of one source share a key; the PX4 CSV export is keyed by its folder name).
KNOWN_WINDOWS_S: dict[str, tuple[float, float]] = {
    "ardupilot-copter-quad-ac33dev-2015-log171": (85.0, 215.0),
    "inertialnav-quad-2014-optflow-lowalt": (0.0, 470.0),
    "inertialnav-quad-f450-2015-gpsglitch": (50.0, 160.0),
    "inertialnav-px4-plane-2014-swiss": (17.0, 144.0),
    "px4-quad-aquaquad-2016-09-17": (110.6, 228.09),
    # inertialnav-quad-2014-quad122a: SOURCES.md gives no window (the whole log is usable)
}

# Stretches where the vehicle sits still on the ground (for the Allan analysis), same clock.
# log171 (measured, 2 s bins): handled until 28 s (gyro std up to 0.3 rad/s), then still, disarmed, until
# the 2 s arming hole at 72.6 s (gyro std 0.0005 rad/s, accel std 0.01 m/s^2). The other logs have no
# still stretch longer than a few seconds.
KNOWN_STATIC_WINDOWS_S: dict[str, tuple[float, float]] = {
    "ardupilot-copter-quad-ac33dev-2015-log171": (28.5, 72.5),
}

# Plain CSV: one time column (first match wins) and at least one full triplet of IMU columns.
CSV_TIME_COLUMNS: dict[str, float] = {"t_us": 1.0, "time_us": 1.0, "timestamp": 1.0, "t_s": 1e6, "time_s": 1e6}
CSV_IMU_COLUMNS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    # quantity: (preferred names, short aliases), SI units (m/s^2, rad/s), body FRD
    "acc": (("acc_x_mps2", "acc_y_mps2", "acc_z_mps2"), ("acc_x", "acc_y", "acc_z")),
    "gyro": (("gyro_x_radps", "gyro_y_radps", "gyro_z_radps"), ("gyro_x", "gyro_y", "gyro_z")),
}
# Plain CSV, optional: barometric height (m, up, any offset) in the IMU rows; a ``nan`` cell is a row
# without a barometer reading.
CSV_BARO_COLUMN = "baro_alt_m"

G0_MPS2 = 9.80665  # MAVLink SCALED_IMU milli-g
_UNIX_US_THRESHOLD = 10**15  # a time field above this (31.7 years) is Unix time, not boot time
_T_US_LIMIT = 2.0**62  # |t_us| beyond this (146,000 years) is no time at all, and would overflow int64

_MAV_AUTOPILOT = {3: "ardupilot", 12: "px4"}


def flightlog_dir() -> Path:
    """The shared folder of real flight logs (``../shared/data/flightlogs`` beside the checkout).

    Looked for, in order: ``$COMPANION_FLIGHTLOGS``; ``shared/data/flightlogs`` in the checkout's parent
    folder; ``/work/shared/data/flightlogs`` (the workplace's copy, for a clone made elsewhere). The first
    that exists is returned; if none does, the second (so messages name the expected place).
    """
    here = Path(__file__).resolve().parents[2] / "shared" / "data" / "flightlogs"
    env = os.environ.get("COMPANION_FLIGHTLOGS")
    for cand in ([Path(env)] if env else []) + [here, Path("/work/shared/data/flightlogs")]:
        if cand.is_dir():
            return cand
    return here


class LogError(ValueError):
    """The file cannot be read as a flight log (the message says why)."""


@dataclass(eq=False)
class LogData:
    """What one flight log holds, as the estimator's types (see the module docstring for conventions)."""

    path: Path
    source_format: str  # "bin", "tlog", "ulg", "ulog-csv", "inertialnav", "csv"
    imu_t_us: IntArray
    imu_acc_body_mps2: FloatArray  # (N, 3)
    imu_gyro_body_radps: FloatArray  # (N, 3)
    att_t_us: IntArray
    att_q_ned_from_body_wxyz: FloatArray  # (M, 4)
    gnss: list[GnssGeodetic]
    origin: Origin | None = None
    window_us: tuple[int, int] | None = None
    static_window_us: tuple[int, int] | None = None
    autopilot: str | None = None  # "ardupilot" | "px4" | None
    counts: dict[str, int] = field(default_factory=dict)  # records seen per message type / topic
    rejected: dict[str, int] = field(default_factory=dict)  # records skipped, by reason
    notes: list[str] = field(default_factory=list)
    # barometer: strictly increasing times on the IMU's clock, height up (m, arbitrary offset; see BaroSample)
    baro_t_us: IntArray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    baro_alt_m: FloatArray = field(default_factory=lambda: np.zeros(0))

    @cached_property
    def imu(self) -> list[ImuSample]:
        return [
            ImuSample(int(t), a, g)
            for t, a, g in zip(self.imu_t_us, self.imu_acc_body_mps2, self.imu_gyro_body_radps, strict=True)
        ]

    @cached_property
    def attitude(self) -> list[AttitudeSample]:
        return [AttitudeSample(int(t), q) for t, q in zip(self.att_t_us, self.att_q_ned_from_body_wxyz, strict=True)]

    @cached_property
    def baro(self) -> list[BaroSample]:
        return [BaroSample(int(t), float(a)) for t, a in zip(self.baro_t_us, self.baro_alt_m, strict=True)]

    def imu_arrays(self, window_us: tuple[int, int] | None = None) -> tuple[IntArray, FloatArray, FloatArray]:
        """(t_us, acc_body_mps2, gyro_body_radps) restricted to ``start <= t_us < end`` when given."""
        if window_us is None:
            return self.imu_t_us, self.imu_acc_body_mps2, self.imu_gyro_body_radps
        sel = (self.imu_t_us >= window_us[0]) & (self.imu_t_us < window_us[1])
        return self.imu_t_us[sel], self.imu_acc_body_mps2[sel], self.imu_gyro_body_radps[sel]

    def summary(self) -> str:
        def span(t: IntArray) -> str:
            return f"{t[0] / 1e6:.2f}-{t[-1] / 1e6:.2f} s" if len(t) else "-"

        parts = [
            f"{self.path.name} [{self.source_format}, autopilot={self.autopilot}]",
            f"imu {len(self.imu_t_us)} ({span(self.imu_t_us)})",
            f"attitude {len(self.att_t_us)}",
            f"gnss {len(self.gnss)}",
            f"baro {len(self.baro_t_us)}",
            f"origin {'yes' if self.origin else 'no'}",
        ]
        if self.window_us:
            parts.append(f"window {self.window_us[0] / 1e6:.2f}-{self.window_us[1] / 1e6:.2f} s")
        if self.rejected:
            parts.append(f"rejected {self.rejected}")
        return ", ".join(parts)


def read_log(path: str | Path) -> LogData:
    """Read any supported flight log (chosen by suffix, or a folder of PX4 CSV topics)."""
    p = Path(path)
    if not p.exists():
        raise LogError(f"{p}: no such file or folder")
    if p.is_dir():
        return _read_px4_csv_folder(p, _px4_csv_prefix_in(p))
    suffix = p.suffix.lower()
    if suffix == ".bin":
        return _read_dataflash(p)
    if suffix in (".tlog", ".mavlink"):
        return _read_tlog(p)
    if suffix == ".ulg":
        return _read_ulg(p)
    if suffix == ".zip":
        return _read_inertialnav_zip(p)
    if suffix == ".csv":
        m = re.match(r"(.*)_sensor_combined_\d+\.csv$", p.name)
        if m:
            return _read_px4_csv_folder(p.parent, m.group(1))
        return _read_plain_csv(p)
    raise LogError(f"{p}: unknown log type {suffix!r} (expected .bin, .tlog, .ulg, .zip, .csv or a PX4 CSV folder)")


# ----------------------------------------------------------------------------------------------------
# shared helpers


def _log_key(p: Path) -> str:
    return p.name if p.is_dir() else p.stem


def _windows_for(key: str) -> tuple[tuple[int, int] | None, tuple[int, int] | None]:
    def us(w: tuple[float, float] | None) -> tuple[int, int] | None:
        return None if w is None else (round(w[0] * 1e6), round(w[1] * 1e6))

    return us(KNOWN_WINDOWS_S.get(key)), us(KNOWN_STATIC_WINDOWS_S.get(key))


def _fix_type(value: float) -> FixType:
    try:
        return FixType(int(value))
    except (ValueError, OverflowError):  # unknown numbers, NaN, inf: no usable fix
        return FixType.NO_FIX


def _nan_if(value: float, unknown: float) -> float:
    return NAN if value == unknown else float(value)


def _count(rejected: dict[str, int], reason: str, n: int) -> None:
    if n:
        rejected[reason] = rejected.get(reason, 0) + int(n)


def _baro_from_pressure(press_pa: FloatArray, rejected: dict[str, int]) -> FloatArray:
    """ISA pressure altitude (m) of each static pressure (Pa). A zero pressure (an absent or failed sensor)
    or one outside ``estimator.baro``'s 10-120 kPa is counted here and comes back as ``-inf``, which
    :func:`_baro_arrays` drops without counting it again; a NaN pressure is left for it to count."""
    p = np.asarray(press_pa, dtype=np.float64).reshape(-1)
    zero = p == 0.0
    alt = np.array([pressure_altitude_m(float(x)) for x in p], dtype=np.float64).reshape(-1)
    out_of_range = np.isfinite(p) & ~zero & ~np.isfinite(alt)
    _count(rejected, "baro_zero_pressure", int(zero.sum()))
    _count(rejected, "baro_pressure_out_of_range", int(out_of_range.sum()))
    alt[zero | out_of_range] = -np.inf  # a marker: dropped, already counted
    return alt


def _baro_arrays(t_us: FloatArray, alt_m: FloatArray, rejected: dict[str, int]) -> tuple[IntArray, FloatArray]:
    """Barometer samples kept in file order: finite, each later than every sample kept before it.

    Non-finite times or heights count as ``baro_non_finite`` (the ``-inf`` marker of
    :func:`_baro_from_pressure` is dropped uncounted); a time at or before the latest kept one counts as
    ``baro_time_not_increasing``. Not sorted: a barometer stamp that runs backwards is a fault to show,
    not an order to repair.
    """
    t = np.asarray(t_us, dtype=np.float64).reshape(-1)
    a = np.asarray(alt_m, dtype=np.float64).reshape(-1)
    marked = a == -np.inf
    ok = _usable_time(t) & np.isfinite(a)
    _count(rejected, "baro_non_finite", int((~ok & ~marked).sum()))
    t_int = np.rint(t[ok]).astype(np.int64)
    a = a[ok]
    if len(t_int) > 1:
        latest = np.maximum.accumulate(t_int)
        keep = np.concatenate(([True], t_int[1:] > latest[:-1]))
        _count(rejected, "baro_time_not_increasing", int((~keep).sum()))
        t_int, a = t_int[keep], a[keep]
    return t_int, np.ascontiguousarray(a)


def _first_of_runs(*columns: FloatArray) -> np.ndarray[Any, np.dtype[np.bool_]]:
    """True at the first row of each run of rows where every column repeats the row before (a sample held
    over several rows of a faster record is kept once)."""
    n = len(columns[0])
    if n == 0:
        return np.ones(0, dtype=bool)
    changed = np.zeros(n - 1, dtype=bool)
    for c in columns:
        changed |= c[1:] != c[:-1]
    return np.concatenate(([True], changed))


def _usable_time(t_us: FloatArray) -> np.ndarray[Any, np.dtype[np.bool_]]:
    """Finite times that fit int64 microseconds (a damaged field can hold 1e300)."""
    t = np.asarray(t_us, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        return np.isfinite(t) & (np.abs(t) < _T_US_LIMIT)


def _finite_rows(*arrays: FloatArray) -> np.ndarray[Any, np.dtype[np.bool_]]:
    ok = np.ones(len(arrays[0]), dtype=bool)
    if not len(ok):
        return ok
    for a in arrays:
        ok &= np.all(np.isfinite(a.reshape(len(a), -1)), axis=1)
    return ok


def _build(
    p: Path,
    source_format: str,
    imu_rows: list[tuple[float, ...]],
    att_t_us: list[int],
    att_q: FloatArray | None,
    gnss: list[GnssGeodetic],
    *,
    origin: Origin | None,
    autopilot: str | None,
    counts: dict[str, int],
    rejected: dict[str, int],
    notes: list[str],
    baro_rows: list[tuple[float, float]],
    baro_source: str,
) -> LogData:
    """Assemble the arrays; ``imu_rows`` are (t_us, ax, ay, az, gx, gy, gz), ``baro_rows`` (t_us, alt_m)."""
    imu = np.asarray(imu_rows, dtype=np.float64).reshape(-1, 7)
    baro = np.asarray(baro_rows, dtype=np.float64).reshape(-1, 2)
    return _assemble(
        p,
        source_format,
        imu[:, 0],
        imu[:, 1:4],
        imu[:, 4:7],
        np.asarray(att_t_us, dtype=np.float64),
        np.zeros((0, 4)) if att_q is None else att_q,
        gnss,
        origin=origin,
        autopilot=autopilot,
        counts=counts,
        rejected=rejected,
        notes=notes,
        baro=(baro[:, 0], baro[:, 1]),
        baro_source=baro_source,
    )


def _assemble(
    p: Path,
    source_format: str,
    imu_t: FloatArray,
    acc: FloatArray,
    gyro: FloatArray,
    att_t: FloatArray,
    att_q: FloatArray,
    gnss: list[GnssGeodetic],
    *,
    origin: Origin | None,
    autopilot: str | None,
    counts: dict[str, int],
    rejected: dict[str, int],
    notes: list[str],
    baro: tuple[FloatArray, FloatArray] | None,
    baro_source: str,
    allow_nan_channel: bool = False,
) -> LogData:
    """The log's arrays, cleaned. ``baro`` is (t_us, alt_m) as read, ``None`` when the file has none;
    ``baro_source`` names what was looked for, for the note when nothing usable is found."""
    if allow_nan_channel:  # a plain CSV may carry only accelerometers or only gyros
        ok = (
            _usable_time(imu_t)
            & (np.all(np.isfinite(acc), axis=1) | np.all(np.isnan(acc), axis=1))
            & (np.all(np.isfinite(gyro), axis=1) | np.all(np.isnan(gyro), axis=1))
        )
    else:
        ok = _finite_rows(acc, gyro) & _usable_time(imu_t)
    if not ok.all():
        rejected["imu_non_finite"] = rejected.get("imu_non_finite", 0) + int((~ok).sum())
    imu_t_us = np.rint(imu_t[ok]).astype(np.int64)
    acc, gyro = acc[ok], gyro[ok]
    order = np.argsort(imu_t_us, kind="stable")
    if not np.all(order == np.arange(len(order))):
        notes.append("IMU records were out of time order; sorted")
        imu_t_us, acc, gyro = imu_t_us[order], acc[order], gyro[order]
    if len(att_q):
        norm = np.linalg.norm(att_q, axis=1)
        okq = _finite_rows(att_q) & _usable_time(att_t) & (norm > 0.5) & (norm < 1.5)
        if not okq.all():
            rejected["attitude_invalid"] = rejected.get("attitude_invalid", 0) + int((~okq).sum())
        att_t_us = np.rint(att_t[okq]).astype(np.int64)
        att_q = att_q[okq] / norm[okq, None]
    else:
        att_t_us = np.zeros(0, dtype=np.int64)
        att_q = np.zeros((0, 4))
    if not len(imu_t_us) and not gnss:
        raise LogError(f"{p}: no usable IMU or GPS records (rejected: {rejected or 'none'})")
    baro_t_us, baro_alt_m = (np.zeros(0, np.int64), np.zeros(0)) if baro is None else _baro_arrays(*baro, rejected)
    if not len(baro_t_us):
        notes.append(f"no barometer: no usable {baro_source} in this log")
    window_us, static_us = _windows_for(_log_key(p))
    if origin is None:
        origin = _first_3d_fix_origin(gnss, window_us)
    return LogData(
        path=p,
        source_format=source_format,
        imu_t_us=imu_t_us,
        imu_acc_body_mps2=np.ascontiguousarray(acc, dtype=np.float64),
        imu_gyro_body_radps=np.ascontiguousarray(gyro, dtype=np.float64),
        att_t_us=att_t_us,
        att_q_ned_from_body_wxyz=np.ascontiguousarray(att_q, dtype=np.float64),
        gnss=gnss,
        origin=origin,
        window_us=window_us,
        static_window_us=static_us,
        autopilot=autopilot,
        counts=counts,
        rejected=rejected,
        notes=notes,
        baro_t_us=baro_t_us,
        baro_alt_m=baro_alt_m,
    )


def _first_3d_fix_origin(gnss: list[GnssGeodetic], window_us: tuple[int, int] | None) -> Origin | None:
    """The tlog conversions' rule (SOURCES.md): first 3-D fix inside the usable window, else anywhere."""
    for g in gnss:
        if g.fix_type >= FixType.FIX_3D and (window_us is None or window_us[0] <= g.t_us < window_us[1]):
            return Origin.from_deg(g.lat_deg, g.lon_deg, g.alt_m)
    return None


def _vel_from_course(speed_mps: float, course_deg: float, down_mps: float) -> FloatArray | None:
    if not (math.isfinite(speed_mps) and math.isfinite(course_deg)):
        return None
    c = math.radians(course_deg)
    return np.array([speed_mps * math.cos(c), speed_mps * math.sin(c), down_mps])


# ----------------------------------------------------------------------------------------------------
# ArduPilot DataFlash .bin


def _read_dataflash(p: Path) -> LogData:
    from pymavlink import DFReader

    # constructed in two steps so that a constructor failing half-way still has its file closed
    mlog = DFReader.DFReader_binary.__new__(DFReader.DFReader_binary)
    try:
        with contextlib.redirect_stdout(io.StringIO()):  # its scan prints damaged records; we count them later
            mlog.__init__(str(p), zero_time_base=False)
    except Exception as exc:  # pymavlink raises bare Exceptions on garbage headers
        _close_dataflash(mlog)
        raise LogError(f"{p}: not a readable DataFlash log: {exc}") from exc
    try:
        return _dataflash_from(p, mlog)
    finally:
        _close_dataflash(mlog)


def _close_dataflash(mlog: Any) -> None:
    """Close DFReader's mmap and file; its close() raises BufferError while a record still views the map."""
    for name in ("data_map", "filehandle"):
        handle = getattr(mlog, name, None)
        if handle is None:
            continue
        with contextlib.suppress(BufferError):  # the mmap goes with its last view; the file is closed next
            handle.close()


def _dataflash_from(p: Path, mlog: Any) -> LogData:
    counts: dict[str, int] = {}
    rejected: dict[str, int] = {}
    notes: list[str] = []
    imu_rows: list[tuple[float, ...]] = []
    att_rows: list[tuple[float, float, float, float]] = []
    gps_rows: list[dict[str, Any]] = []
    acc_by_key: dict[tuple[int, int], tuple[float, float, float, float]] = {}  # (time_us, inst) -> hAcc...
    baro_t: list[float] = []
    baro_value: list[float] = []  # Press (Pa), or Alt (m) where the format has no Press
    baro_has_press = True
    last_imu_us = -1
    wanted = ["IMU", "ATT", "GPS", "UBX3", "GPA", "MSG", "BARO"]
    firmware = ""
    chatter = io.StringIO()  # DFReader prints "bad msg at offset ..." for each damaged record
    while True:
        try:
            with contextlib.redirect_stdout(chatter):
                msg = mlog.recv_match(type=wanted)
        except Exception as exc:  # a corrupt record: stop here, keep what was read
            rejected["unparsable_tail"] = 1
            notes.append(f"stopped at an unparsable record: {exc}")
            break
        if msg is None:
            break
        kind = msg.get_type()
        counts[kind] = counts.get(kind, 0) + 1
        try:
            with contextlib.redirect_stdout(chatter):
                d = msg.to_dict()
            if kind == "IMU":
                if int(d.get("I", 0)) != 0:
                    continue
                t_us = _df_time_us(d)
                last_imu_us = t_us
                imu_rows.append((t_us, *(float(d[k]) for k in ("AccX", "AccY", "AccZ", "GyrX", "GyrY", "GyrZ"))))
            elif kind == "ATT":
                att_rows.append((_df_time_us(d), float(d["Roll"]), float(d["Pitch"]), float(d["Yaw"])))
            elif kind == "GPS":
                if int(d.get("I", 0)) != 0:
                    continue
                if "T" in d:  # Copter 3.3: TimeMS is GPS-week time; T is the boot ms of arrival
                    t_us, key_us = int(d["T"]) * 1000, int(d["T"]) * 1000
                elif "TimeUS" in d:
                    t_us = key_us = int(d["TimeUS"])
                else:  # no boot time at all: time it by the preceding IMU record (SOURCES.md)
                    t_us, key_us = last_imu_us, -1
                gps_rows.append({"t_us": t_us, "key_us": key_us, **d})
            elif kind == "UBX3":
                acc_by_key[(int(d["TimeMS"]) * 1000, int(d.get("Instance", 0)))] = (
                    float(d["hAcc"]),
                    float(d["vAcc"]),
                    float(d["sAcc"]),
                    NAN,
                )
            elif kind == "BARO":  # the first barometer; BAR2/BAR3 (Copter 3.3) or I > 0 are the others
                if int(d.get("I", d.get("Instance", 0))) != 0:
                    continue
                health = d.get("Health", d.get("H"))
                if health is not None and int(health) == 0:
                    _count(rejected, "baro_unhealthy", 1)
                    continue
                baro_has_press = "Press" in d
                t_us, value = _df_time_us(d), float(d["Press"] if baro_has_press else d["Alt"])
                baro_t.append(float(t_us))
                baro_value.append(value)
            elif kind == "GPA":
                acc_by_key[(int(d["TimeUS"]), int(d.get("I", 0)))] = (
                    float(d["HAcc"]),
                    float(d["VAcc"]),
                    float(d["SAcc"]),
                    _df_dop(d.get("VDop", NAN)),
                )
            elif (
                kind == "MSG" and not firmware and str(d.get("Message", "")).startswith(("APM:", "ArduCopter", "Ardu"))
            ):
                firmware = str(d["Message"])
        except (KeyError, TypeError, ValueError, OverflowError):  # a record of a damaged format
            rejected[f"{kind.lower()}_malformed"] = rejected.get(f"{kind.lower()}_malformed", 0) + 1
    bad = chatter.getvalue().count("bad msg")
    if bad:
        rejected["bad_records"] = bad
    if not imu_rows and not gps_rows:
        raise LogError(f"{p}: no IMU or GPS records in this DataFlash log (rejected: {rejected or 'none'})")
    if firmware:
        notes.append(f"firmware: {firmware}")
    # the receiver's accuracy record for the same solution: same instance, logged within 20 ms
    # (UBX3 of log171 sits 0-1 ms before its GPS record's T)
    acc_items = sorted((k[0], v) for k, v in acc_by_key.items() if k[1] == 0)
    acc_times_us = np.array([k for k, _ in acc_items], dtype=np.int64)
    acc_values = [v for _, v in acc_items]
    gnss: list[GnssGeodetic] = []
    for d in gps_rows:
        if d["t_us"] < 0:
            rejected["gps_before_imu"] = rejected.get("gps_before_imu", 0) + 1
            continue
        try:
            g = _df_gnss(d, _nearest_accuracy(acc_times_us, acc_values, d["key_us"]))
        except (KeyError, TypeError, ValueError, OverflowError):
            rejected["gps_malformed"] = rejected.get("gps_malformed", 0) + 1
            continue
        if not (math.isfinite(g.lat_deg) and math.isfinite(g.lon_deg) and math.isfinite(g.alt_m)):
            rejected["gps_non_finite"] = rejected.get("gps_non_finite", 0) + 1
            continue
        gnss.append(g)
    att_q = None
    att_t: list[int] = []
    if att_rows:
        a = np.asarray(att_rows, dtype=np.float64)
        att_t = [int(t) for t in a[:, 0]]
        att_q = quat_from_euler_zyx(np.radians(a[:, 1:4]))  # ATT: degrees, Z-Y-X
    # Press, as the autopilot streams it (SCALED_PRESSURE) and the service reads it live, rather than Alt:
    # Alt is relative to the ground calibration and scaled by the ground temperature, not ISA
    if baro_has_press:
        baro_heights = _baro_from_pressure(np.asarray(baro_value), rejected)
    else:
        notes.append("BARO has no Press field: the barometer is its Alt (m above its ground calibration)")
        baro_heights = np.asarray(baro_value, dtype=np.float64)
    return _build(
        p, "bin", imu_rows, att_t, att_q, gnss,
        origin=None, autopilot="ardupilot", counts=counts, rejected=rejected, notes=notes,
        baro_rows=list(zip(baro_t, baro_heights.tolist(), strict=True)), baro_source="BARO (instance 0) record",
    )  # fmt: skip


def _df_gnss(d: dict[str, Any], accuracy: tuple[float, float, float, float]) -> GnssGeodetic:
    h_acc, v_acc, s_acc, vdop = accuracy
    return GnssGeodetic(
        t_us=int(d["t_us"]),
        lat_deg=float(d["Lat"]),
        lon_deg=float(d["Lng"]),
        alt_m=float(d["Alt"]),
        vel_ned_mps=_vel_from_course(float(d["Spd"]), float(d["GCrs"]), float(d.get("VZ", NAN))),
        fix_type=_fix_type(d["Status"]),
        hdop=_df_dop(d.get("HDop", NAN)),
        vdop=vdop,
        h_acc_m=h_acc,
        v_acc_m=v_acc,
        vel_acc_mps=s_acc,
        num_sats=int(d.get("NSats", -1)),
    )


def _nearest_accuracy(
    times_us: IntArray, values: list[tuple[float, float, float, float]], t_us: int, tol_us: int = 20_000
) -> tuple[float, float, float, float]:
    if t_us < 0 or not len(times_us):
        return (NAN, NAN, NAN, NAN)
    i = int(np.searchsorted(times_us, t_us))
    best = min((j for j in (i - 1, i) if 0 <= j < len(times_us)), key=lambda j: abs(int(times_us[j]) - t_us))
    return values[best] if abs(int(times_us[best]) - t_us) <= tol_us else (NAN, NAN, NAN, NAN)


def _df_dop(value: float) -> float:
    """ArduPilot logs 99.99 (its UINT16 9999 "unknown DOP") before the first fix: unknown = NaN."""
    v = float(value)
    return NAN if not math.isfinite(v) or v >= 99.99 else v


def _df_time_us(d: dict[str, Any]) -> int:
    if "TimeUS" in d:
        return int(d["TimeUS"])
    return int(d["TimeMS"]) * 1000


# ----------------------------------------------------------------------------------------------------
# MAVLink telemetry log .tlog (also the service's own flight record)


def _read_tlog(p: Path) -> LogData:
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise LogError(f"{p}: cannot read: {exc}") from exc
    notes: list[str] = []
    fast = _tlog_records_fast(data)
    if fast is not None:
        return _tlog_from(p, iter(fast), notes)
    # something did not frame or failed its CRC: pymavlink's robust parser resynchronises and counts
    return _tlog_from(p, _tlog_records_robust(data, notes), notes)


def _tlog_records_fast(data: bytes) -> list[tuple[Any, float]] | None:
    """(message, record time in us) of a clean tlog; None at the first record that is not a whole frame.

    Each record is an 8-byte big-endian time stamp and one MAVLink frame whose length the header gives,
    so frames are cut without pymavlink's byte-by-byte state machine; ``MAVLink.decode`` still checks
    every CRC. About twice as fast as ``mavlogfile``; any irregularity falls back to the robust parser.
    """
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    mav = mavlink.MAVLink(None)
    out: list[tuple[Any, float]] = []
    i, end = 0, len(data)
    while i < end:
        if i + 10 > end:
            return None
        magic = data[i + 8]
        if magic == 0xFD:  # MAVLink 2: 10-byte header, payload, CRC, optional 13-byte signature
            flen = 12 + data[i + 9] + (13 if data[i + 10] & 0x01 else 0)
        elif magic == 0xFE:  # MAVLink 1
            flen = 8 + data[i + 9]
        else:
            return None
        if i + 8 + flen > end:
            return None
        try:
            msg = mav.decode(bytearray(data[i + 8 : i + 8 + flen]))
        except Exception:  # CRC or unknown message: let the robust parser deal with the file
            return None
        out.append((msg, int.from_bytes(data[i : i + 8], "big") * 1.0))
        i += 8 + flen
    return out


def _tlog_records_robust(data: bytes, notes: list[str]) -> Iterator[tuple[Any, float]]:
    """pymavlink's ``mavlogfile`` reading loop on bytes in memory (no file handle to leak).

    For each record: read the 8-byte time stamp (after a BAD_DATA, scan forward byte by byte for one
    within 3 days of the last good one, as mavlogfile does), then feed ``bytes_needed()`` bytes to a
    robust ``MAVLink.parse_char`` until it returns a message or BAD_DATA.
    """
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    mav = mavlink.MAVLink(None)
    mav.robust_parsing = True
    f = io.BytesIO(data)
    last_good_us: float | None = None
    last_bad = False
    while True:
        tbuf = f.read(8)
        if len(tbuf) != 8:
            return
        t_us = float(int.from_bytes(tbuf, "big"))
        if last_bad and last_good_us is not None and abs(t_us - last_good_us) > _RESYNC_US:
            while abs(t_us - last_good_us) > _RESYNC_US:
                c = f.read(1)
                if not c:
                    break
                tbuf = tbuf[1:] + c
                t_us = float(int.from_bytes(tbuf, "big"))
        while True:
            chunk = f.read(mav.bytes_needed())
            try:
                msg = mav.parse_char(chunk)
            except Exception as exc:  # robust parsing returns BAD_DATA; anything else ends the file
                notes.append(f"stopped at an unreadable record: {exc}")
                return
            if msg is not None:
                last_bad = msg.get_type() == "BAD_DATA"
                if not last_bad:
                    last_good_us = t_us
                yield msg, t_us
                break
            if not chunk:
                return


_RESYNC_US = 3 * 24 * 3600 * 1e6  # mavlogfile's limit on a time-stamp jump after bad data


def _tlog_from(p: Path, records: Iterator[tuple[Any, float]], notes: list[str]) -> LogData:
    counts: dict[str, int] = {}
    rejected: dict[str, int] = {}
    imu: dict[str, list[tuple[float, ...]]] = {"HIGHRES_IMU": [], "SCALED_IMU": [], "RAW_IMU": []}
    att_euler: list[tuple[float, float, float, float]] = []
    att_quat: list[tuple[float, float, float, float, float]] = []
    gps: list[tuple[Any, float]] = []
    baro: list[tuple[float, float]] = []  # (t_us, press_abs hPa) of SCALED_PRESSURE
    offsets_us: list[float] = []  # record time minus message time, from the IMU stream
    origin: Origin | None = None
    autopilot: str | None = None
    for msg, rec_us in records:
        kind = msg.get_type()
        counts[kind] = counts.get(kind, 0) + 1
        if kind == "BAD_DATA":
            continue
        if kind == "HIGHRES_IMU":
            imu[kind].append((msg.time_usec, msg.xacc, msg.yacc, msg.zacc, msg.xgyro, msg.ygyro, msg.zgyro))
            if len(offsets_us) < 2000:
                offsets_us.append(rec_us - msg.time_usec)
        elif kind in ("SCALED_IMU", "RAW_IMU"):
            t_us = msg.time_boot_ms * 1000 if kind == "SCALED_IMU" else msg.time_usec
            imu[kind].append((t_us, msg.xacc, msg.yacc, msg.zacc, msg.xgyro, msg.ygyro, msg.zgyro))
            if len(offsets_us) < 2000:
                offsets_us.append(rec_us - t_us)
        elif kind == "ATTITUDE":
            att_euler.append((msg.time_boot_ms * 1000, msg.roll, msg.pitch, msg.yaw))
        elif kind == "ATTITUDE_QUATERNION":
            att_quat.append((msg.time_boot_ms * 1000, msg.q1, msg.q2, msg.q3, msg.q4))
        elif kind == "GPS_RAW_INT":
            gps.append((msg, rec_us))
        elif kind == "SCALED_PRESSURE":  # the first barometer (SCALED_PRESSURE2/3 are the others)
            baro.append((msg.time_boot_ms * 1000.0, float(msg.press_abs)))
        elif kind == "GPS_GLOBAL_ORIGIN" and origin is None:
            origin = Origin.from_deg(msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3)
        elif kind == "HEARTBEAT" and autopilot is None and msg.autopilot in _MAV_AUTOPILOT:
            autopilot = _MAV_AUTOPILOT[msg.autopilot]
    if counts.get("BAD_DATA"):
        rejected["bad_data"] = counts["BAD_DATA"]
    if any(n.startswith("stopped at an unreadable record") for n in notes):
        rejected["unparsable_tail"] = 1

    # one IMU stream only, the best one present (never mixed)
    imu_rows: list[tuple[float, ...]] = []
    if imu["HIGHRES_IMU"]:
        imu_rows = imu["HIGHRES_IMU"]
    elif imu["SCALED_IMU"] or imu["RAW_IMU"]:
        kind = "SCALED_IMU" if imu["SCALED_IMU"] else "RAW_IMU"
        if kind == "RAW_IMU" and autopilot != "ardupilot":
            notes.append("RAW_IMU holds raw sensor counts on this autopilot; IMU not read")
        else:  # milli-g and mrad/s (ArduPilot fills RAW_IMU in the same units as SCALED_IMU)
            a = np.asarray(imu[kind], dtype=np.float64)
            a[:, 1:4] *= G0_MPS2 * 1e-3
            a[:, 4:7] *= 1e-3
            imu_rows = [tuple(r) for r in a]
            notes.append(f"IMU from {kind} (int16 milli-g / mrad/s: coarse, may clip)")

    att_t: list[int] = []
    att_q: FloatArray | None = None
    if att_euler:
        a = np.asarray(att_euler, dtype=np.float64)
        att_t = [int(t) for t in a[:, 0]]
        att_q = quat_from_euler_zyx(a[:, 1:4])  # ATTITUDE: rad, Z-Y-X
    elif att_quat:
        a = np.asarray(att_quat, dtype=np.float64)
        att_t = [int(t) for t in a[:, 0]]
        att_q = a[:, 1:5]

    offset_us = float(np.median(offsets_us)) if offsets_us else NAN
    gnss: list[GnssGeodetic] = []
    remapped = 0
    for msg, rec_us in gps:
        t_us = int(msg.time_usec)
        by_record_us = rec_us - offset_us  # NaN when the record time or the IMU offset is unknown
        if t_us > _UNIX_US_THRESHOLD:  # Unix time (ArduPilot sends GPS epoch time), not boot time
            if not math.isfinite(by_record_us):
                rejected["gps_no_boot_time"] = rejected.get("gps_no_boot_time", 0) + 1
                continue
            t_us = round(by_record_us)
            remapped += 1
        elif t_us == 0 and math.isfinite(by_record_us) and abs(by_record_us) > 1e6:
            t_us = round(by_record_us)  # 0 = "no GPS time yet" on ArduPilot, unless boot really is now
            remapped += 1
        vel = None
        if msg.vel != 65535 and msg.cog != 65535:
            vel = _vel_from_course(msg.vel * 0.01, msg.cog * 0.01, NAN)  # no vertical velocity here
        gnss.append(
            GnssGeodetic(
                t_us=t_us,
                lat_deg=msg.lat * 1e-7,
                lon_deg=msg.lon * 1e-7,
                alt_m=msg.alt * 1e-3,
                vel_ned_mps=vel,
                fix_type=_fix_type(msg.fix_type),
                hdop=_nan_if(msg.eph, 65535) * 0.01,
                vdop=_nan_if(msg.epv, 65535) * 0.01,
                h_acc_m=_nan_if(getattr(msg, "h_acc", 0), 0) * 1e-3,
                v_acc_m=_nan_if(getattr(msg, "v_acc", 0), 0) * 1e-3,
                vel_acc_mps=_nan_if(getattr(msg, "vel_acc", 0), 0) * 1e-3,
                num_sats=-1 if msg.satellites_visible == 255 else int(msg.satellites_visible),
            )
        )
    if remapped:
        notes.append(f"{remapped} GPS_RAW_INT times were not boot time; placed by the record time stamps")
    if gnss:
        notes.append("GPS_RAW_INT has no vertical velocity: vel_ned_mps[2] is NaN")
    if not imu_rows and not gnss:
        raise LogError(f"{p}: no IMU or GPS messages in this telemetry log")
    b = np.asarray(baro, dtype=np.float64).reshape(-1, 2)
    baro_alt = _baro_from_pressure(b[:, 1] * 100.0, rejected)  # hPa -> Pa -> ISA pressure altitude
    return _build(
        p, "tlog", imu_rows, att_t, att_q, gnss,
        origin=origin, autopilot=autopilot, counts=counts, rejected=rejected, notes=notes,
        baro_rows=list(zip(b[:, 0].tolist(), baro_alt.tolist(), strict=True)), baro_source="SCALED_PRESSURE",
    )  # fmt: skip


# ----------------------------------------------------------------------------------------------------
# PX4: .ulg (pyulog) and pyulog's CSV export

Topics = dict[str, dict[str, FloatArray]]
_PX4_TOPICS = ("sensor_combined", "vehicle_attitude", "vehicle_gps_position", "sensor_gps", "vehicle_air_data")
_PX4_RELATIVE_TIMESTAMP_INVALID = 2**31 - 1  # PX4's RELATIVE_TIMESTAMP_INVALID: no such sample in this row


def _read_ulg(p: Path) -> LogData:
    from pyulog import ULog

    try:
        with p.open("rb") as fh:  # our handle: pyulog leaves its own open when it raises
            ulog = ULog(fh, list(_PX4_TOPICS))
    except Exception as exc:  # pyulog raises bare Exceptions (bad magic, short header, ...)
        raise LogError(f"{p}: not a readable ULog file: {exc}") from exc
    topics: Topics = {}
    for d in ulog.data_list:
        if d.multi_id == 0 and d.name not in topics:
            topics[d.name] = {k: np.asarray(v, dtype=np.float64) for k, v in d.data.items()}
    return _from_px4_topics(p, "ulg", topics, ["read from .ulg through pyulog"])


def _px4_csv_prefix_in(folder: Path) -> str:
    found = sorted(folder.glob("*_sensor_combined_0.csv"))
    if not found:
        raise LogError(f"{folder}: no *_sensor_combined_0.csv in this folder (not a pyulog CSV export)")
    return found[0].name[: -len("_sensor_combined_0.csv")]


def _read_px4_csv_folder(folder: Path, prefix: str) -> LogData:
    topics: Topics = {}
    for topic in _PX4_TOPICS:
        f = folder / f"{prefix}_{topic}_0.csv"
        if f.exists():
            topics[topic] = _read_csv_columns(f)
    return _from_px4_topics(folder, "ulog-csv", topics, [f"pyulog CSV export, prefix {prefix}"])


def _read_csv_columns(f: Path) -> dict[str, FloatArray]:
    try:
        with f.open(newline="", encoding="utf-8") as fh:
            header = next(csv.reader(fh), None)
            if not header:
                raise LogError(f"{f}: empty CSV")
            with warnings.catch_warnings():  # "input contained no data": an empty table is handled below
                warnings.simplefilter("ignore", UserWarning)
                data = np.loadtxt(fh, delimiter=",", dtype=np.float64, ndmin=2)
    except (ValueError, csv.Error) as exc:  # UnicodeDecodeError is a ValueError
        raise LogError(f"{f}: not a numeric CSV with one header line: {exc}") from exc
    if data.size == 0:
        data = np.zeros((0, len(header)))
    if data.shape[1] != len(header):
        raise LogError(f"{f}: {data.shape[1]} columns of data under {len(header)} names")
    return {name.strip(): data[:, i] for i, name in enumerate(header)}


def _col(t: dict[str, FloatArray], *names: str) -> FloatArray | None:
    for n in names:
        if n in t:
            return t[n]
    return None


def _from_px4_topics(p: Path, fmt: str, topics: Topics, notes: list[str]) -> LogData:
    counts = {k: len(next(iter(v.values()))) if v else 0 for k, v in topics.items()}
    rejected: dict[str, int] = {}
    sc = topics.get("sensor_combined")
    if sc is None:
        raise LogError(f"{p}: no sensor_combined topic")
    need = ["timestamp"] + [f"gyro_rad[{i}]" for i in range(3)] + [f"accelerometer_m_s2[{i}]" for i in range(3)]
    missing = [n for n in need if n not in sc]
    if missing:
        raise LogError(f"{p}: sensor_combined lacks {missing}")
    imu_t = sc["timestamp"]  # the gyro's time; accelerometer_timestamp_relative is a few us at most
    acc = np.stack([sc[f"accelerometer_m_s2[{i}]"] for i in range(3)], axis=1)
    gyro = np.stack([sc[f"gyro_rad[{i}]"] for i in range(3)], axis=1)

    att_t = np.zeros(0)
    att_q = np.zeros((0, 4))
    va = topics.get("vehicle_attitude")
    if va is not None and "q[0]" in va:
        att_t = va["timestamp"]
        att_q = np.stack([va[f"q[{i}]"] for i in range(4)], axis=1)  # PX4: body->NED, w first

    gnss: list[GnssGeodetic] = []
    gp = topics.get("vehicle_gps_position", topics.get("sensor_gps"))
    if gp is not None:
        gnss = _px4_gnss(gp, rejected)
    return _assemble(
        p, fmt, imu_t, acc, gyro, att_t, att_q, gnss,
        origin=None, autopilot="px4", counts=counts, rejected=rejected, notes=notes,
        baro=_px4_baro(sc, topics.get("vehicle_air_data"), notes),
        baro_source="baro_alt_meter in sensor_combined or vehicle_air_data",
    )  # fmt: skip


def _px4_baro(
    sc: dict[str, FloatArray], air: dict[str, FloatArray] | None, notes: list[str]
) -> tuple[FloatArray, FloatArray] | None:
    """(t_us, baro_alt_meter) of the vehicle's barometer: ``sensor_combined``'s (PX4 up to 1.9), else the
    ``vehicle_air_data`` topic (which replaced it), stamped with the sample's own time."""
    alt = _col(sc, "baro_alt_meter", "baro_alt_meter[0]")
    if alt is not None:
        if "baro_timestamp_relative" in sc:  # us relative to the row's timestamp (the gyro's)
            rel = sc["baro_timestamp_relative"]
            present = rel != _PX4_RELATIVE_TIMESTAMP_INVALID
            t = sc["timestamp"] + rel
        elif "baro_timestamp[0]" in sc:  # older layout: absolute us, 0 before the first sample
            t = sc["baro_timestamp[0]"]
            present = t != 0
        else:
            t = sc["timestamp"]
            present = np.ones(len(t), dtype=bool)
        t, alt = t[present], alt[present]
        # each sample repeats in every IMU-rate row until the next one arrives: keep its first row only
        first = _first_of_runs(t, alt)
        if len(t):
            notes.append(f"barometer: {int(first.sum())} distinct samples in {len(first)} sensor_combined rows")
        return t[first], alt[first]
    if air is not None and "baro_alt_meter" in air:
        t = air.get("timestamp_sample", air["timestamp"])
        t = np.where(t > 0, t, air["timestamp"])  # timestamp_sample 0 = not filled in
        return t, air["baro_alt_meter"]
    return None


def _px4_gnss(gp: dict[str, FloatArray], rejected: dict[str, int]) -> list[GnssGeodetic]:
    n = len(gp["timestamp"])
    nan = np.full(n, np.nan)

    def get(*names: str, scale: float = 1.0) -> FloatArray:
        c = _col(gp, *names)
        return nan if c is None else c * scale

    lat = _col(gp, "latitude_deg")
    lat = get("lat", scale=1e-7) if lat is None else lat
    lon = _col(gp, "longitude_deg")
    lon = get("lon", scale=1e-7) if lon is None else lon
    alt = _col(gp, "altitude_msl_m")
    alt = get("alt", scale=1e-3) if alt is None else alt
    vn, ve, vd = get("vel_n_m_s"), get("vel_e_m_s"), get("vel_d_m_s")
    vel_ok = get("vel_ned_valid")
    fix = get("fix_type")
    h_acc, v_acc, s_acc = get("eph"), get("epv"), get("s_variance_m_s")
    hdop, vdop = get("hdop"), get("vdop")
    sats = get("satellites_used")
    out: list[GnssGeodetic] = []
    for i in range(n):
        if not (np.isfinite(lat[i]) and np.isfinite(lon[i]) and np.isfinite(alt[i])):
            rejected["gps_non_finite"] = rejected.get("gps_non_finite", 0) + 1
            continue
        vel = None
        if (np.isnan(vel_ok[i]) or vel_ok[i] > 0) and np.isfinite(vn[i]) and np.isfinite(ve[i]):
            vel = np.array([vn[i], ve[i], vd[i]])
        out.append(
            GnssGeodetic(
                t_us=int(gp["timestamp"][i]),
                lat_deg=float(lat[i]),
                lon_deg=float(lon[i]),
                alt_m=float(alt[i]),
                vel_ned_mps=vel,
                fix_type=_fix_type(fix[i]) if np.isfinite(fix[i]) else FixType.NO_FIX,
                hdop=float(hdop[i]),
                vdop=float(vdop[i]),
                h_acc_m=float(h_acc[i]),
                v_acc_m=float(v_acc[i]),
                vel_acc_mps=float(s_acc[i]),
                num_sats=int(sats[i]) if np.isfinite(sats[i]) else -1,
            )
        )
    return out


# ----------------------------------------------------------------------------------------------------
# Paul Riseborough's InertialNav replay sets: a zip of whitespace-separated text tables, times in ms

# (file, fewest columns) that the reader uses; 0-based column indices as in the repository's own reader,
# code/main_closed_loop_float.cpp (readIMUData, readGpsData, readAhrsData, readAirData)
_INAV_FILES = {"IMU.txt": 8, "GPS.txt": 13, "GPSraw.txt": 7, "ATT.txt": 5, "NTUN.txt": 9}
_INAV_NTUN_BARO_COL = 8  # readAirData: baroHgt = tempAds[8] (column 7 is equivalent airspeed)
# what zipfile raises on damaged, truncated, encrypted or oddly compressed archives
_ZIP_ERRORS = (zipfile.BadZipFile, zipfile.LargeZipFile, zlib.error, EOFError, OSError, NotImplementedError,
               RuntimeError, ValueError)  # fmt: skip


def _read_inertialnav_zip(p: Path) -> LogData:
    try:
        with zipfile.ZipFile(p) as zf:
            members = {Path(n).name: n for n in zf.namelist()}
            raw = {name: zf.read(members[name]) for name in _INAV_FILES if name in members}
    except _ZIP_ERRORS as exc:
        raise LogError(f"{p}: not a readable zip archive: {exc}") from exc
    missing = [n for n in ("IMU.txt", "GPS.txt") if n not in raw]
    if missing:
        raise LogError(f"{p}: not an InertialNav replay set (no {', '.join(missing)} in the archive)")
    tables = {name: _inav_table(p, name, data) for name, data in raw.items()}
    counts = {name: len(t) for name, t in tables.items()}
    rejected: dict[str, int] = {}
    # the PX4 sets (f450, swiss) carry GPSraw.txt and GPOSonboard.txt; the ArduCopter exports do not
    px4 = "GPSraw.txt" in tables
    notes = [f"InertialNav replay set ({'PX4' if px4 else 'ArduPilot'} export)"]

    imu = tables["IMU.txt"]  # t_ms, t_ms, gyro x/y/z (rad/s), accel x/y/z (m/s^2)
    gnss = _inav_gnss(tables["GPS.txt"], tables.get("GPSraw.txt"), rejected, notes)

    att_t, att_q = np.zeros(0), np.zeros((0, 4))
    att = tables.get("ATT.txt")  # t_ms, t_ms, roll, pitch, yaw (deg)
    if att is not None and len(att):
        usable = _usable_time(att[:, 0] * 1e3) & np.all(np.isfinite(att[:, 2:5]), axis=1)
        _count(rejected, "attitude_invalid", int((~usable).sum()))
        att = att[usable]
    if att is not None and len(att):
        later = np.concatenate(([True], att[1:, 0] > np.maximum.accumulate(att[:, 0])[:-1]))
        if not later.all():
            notes.append(f"ATT.txt: {int((~later).sum())} rows repeat an earlier time; dropped")
            att = att[later]
        if np.max(np.sum(np.radians(att[:, 2:5]) ** 2, axis=1)) <= 1.0 + 1e-6:
            # f450: the "angles" are quaternion w, x, y times 180/pi (SOURCES.md); z is not in the file
            notes.append("ATT.txt holds three quaternion components, not Euler angles: attitude not read")
        else:
            att_t, att_q = att[:, 0] * 1e3, quat_from_euler_zyx(np.radians(att[:, 2:5]))

    baro = None
    ntun = tables.get("NTUN.txt")  # t_ms, t_ms, 0 x5, equivalent airspeed (m/s), baro height (m), 0
    if ntun is not None:
        t_b, h_b = ntun[:, 0] * 1e3, ntun[:, _INAV_NTUN_BARO_COL]
        if px4 and len(h_b):
            # the PX4 exports write NTUN at every IMU row, holding the last baro value: keep each value's
            # first row (the ArduCopter exports' NTUN is the 10 Hz record itself, whole)
            first = _first_of_runs(h_b)
            notes.append(f"barometer: {int(first.sum())} samples in {len(first)} NTUN rows (held repeats dropped)")
            t_b, h_b = t_b[first], h_b[first]
        baro = (t_b, h_b)
    return _assemble(
        p, "inertialnav", imu[:, 0] * 1e3, imu[:, 5:8], imu[:, 2:5], att_t, att_q, gnss,
        origin=None, autopilot="px4" if px4 else "ardupilot", counts=counts, rejected=rejected, notes=notes,
        baro=baro, baro_source="NTUN.txt baro height",
    )  # fmt: skip


def _inav_table(p: Path, name: str, data: bytes) -> FloatArray:
    try:
        with warnings.catch_warnings():  # "input contained no data": an empty table is handled below
            warnings.simplefilter("ignore", UserWarning)
            table = np.loadtxt(io.StringIO(data.decode("ascii")), dtype=np.float64, ndmin=2)
    except (ValueError, UnicodeDecodeError) as exc:
        raise LogError(f"{p}: {name} is not a table of numbers: {exc}") from exc
    if table.size == 0:
        table = np.zeros((0, _INAV_FILES[name]))
    if table.shape[1] < _INAV_FILES[name]:
        raise LogError(f"{p}: {name} has {table.shape[1]} columns, fewer than the {_INAV_FILES[name]} expected")
    return table


def _inav_gnss(
    gps: FloatArray, raw: FloatArray | None, rejected: dict[str, int], notes: list[str]
) -> list[GnssGeodetic]:
    """GPS.txt: t_ms, status, t_ms, 0, 0, 0, lat, lon (deg), height (m) twice, ground speed (m/s), course,
    velocity down (m/s). GPSraw.txt (PX4 sets): t_ms, lat, lon, alt, velocity N/E/D (m/s), same rows.

    The course is in degrees in the ArduCopter exports and in radians in the PX4 ones (SOURCES.md), whose
    velocities are therefore taken from GPSraw. The ArduCopter exports' height is the autopilot's height
    above home (RelAlt, which follows the baro), not a GNSS height. No DOP, accuracy or satellite count.
    """
    raw_by_ms = {} if raw is None else {float(r[0]): r for r in raw}
    out: list[GnssGeodetic] = []
    for r in gps:
        if not (np.all(np.isfinite(r[6:9])) and _usable_time(r[0:1] * 1e3)[0]):
            _count(rejected, "gps_non_finite", 1)
            continue
        if raw is None:
            vel = _vel_from_course(float(r[10]), float(r[11]), float(r[12]))
        else:
            rr = raw_by_ms.get(float(r[0]))
            vel = None if rr is None or not np.all(np.isfinite(rr[4:7])) else np.array(rr[4:7], dtype=np.float64)
        out.append(GnssGeodetic(
            t_us=round(float(r[0]) * 1e3), lat_deg=float(r[6]), lon_deg=float(r[7]), alt_m=float(r[8]),
            vel_ned_mps=vel, fix_type=_fix_type(r[1]),
        ))  # fmt: skip
    if raw is None and out:
        notes.append("GPS height is the autopilot's height above home (RelAlt), not MSL")
    return out


# ----------------------------------------------------------------------------------------------------
# plain CSV of IMU samples


def _read_plain_csv(p: Path) -> LogData:
    cols = _read_csv_columns(p)
    t_col = next((c for c in CSV_TIME_COLUMNS if c in cols), None)
    if t_col is None:
        raise LogError(f"{p}: no time column (one of {', '.join(CSV_TIME_COLUMNS)})")
    n = len(cols[t_col])
    triplets: dict[str, FloatArray] = {}
    for quantity, (names, aliases) in CSV_IMU_COLUMNS.items():
        for option in (names, aliases):
            if all(c in cols for c in option):
                triplets[quantity] = np.stack([cols[c] for c in option], axis=1)
                break
    if not triplets:
        raise LogError(
            f"{p}: no IMU columns; expected {', '.join(CSV_IMU_COLUMNS['acc'][0])} and/or "
            f"{', '.join(CSV_IMU_COLUMNS['gyro'][0])}"
        )
    notes = [f"plain CSV, time column {t_col}"]
    for quantity in CSV_IMU_COLUMNS:
        if quantity not in triplets:
            triplets[quantity] = np.full((n, 3), np.nan)
            notes.append(f"no {quantity} columns: {quantity} is NaN")
    t_us = cols[t_col] * CSV_TIME_COLUMNS[t_col]
    baro = None
    if CSV_BARO_COLUMN in cols:
        reading = ~np.isnan(cols[CSV_BARO_COLUMN])  # NaN: no reading in this row; +-inf: a bad one
        baro = (t_us[reading], cols[CSV_BARO_COLUMN][reading])
    return _assemble(
        p, "csv", t_us, triplets["acc"], triplets["gyro"], np.zeros(0), np.zeros((0, 4)), [],
        origin=None, autopilot=None, counts={"rows": n}, rejected={}, notes=notes,
        baro=baro, baro_source=f"{CSV_BARO_COLUMN} column", allow_nan_channel=True,
    )  # fmt: skip


def write_imu_csv(
    path: str | Path, t_us: Iterable[int], acc_body_mps2: FloatArray, gyro_body_radps: FloatArray
) -> None:
    """Write IMU samples in the plain CSV form :func:`read_log` reads (used by tests and tools)."""
    t = np.asarray(list(t_us), dtype=np.int64)
    data = np.column_stack([t.astype(np.float64), acc_body_mps2, gyro_body_radps])
    header = ",".join(["t_us", *CSV_IMU_COLUMNS["acc"][0], *CSV_IMU_COLUMNS["gyro"][0]])
    fmt = ["%d"] + ["%.9g"] * 6
    np.savetxt(path, data, delimiter=",", header=header, comments="", fmt=fmt)
