"""The real drivers, opened through pyserial on the emulators' pty paths, receive correct samples.

Each test plays a short synthetic stream (about a second of real time) through an emulator and
checks the samples that come out of ``open_source(...)`` against the samples that went in.
"""

from __future__ import annotations

import asyncio
import contextlib
import datetime as dt
import itertools
import math
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
import structlog

from companion.drivers import open_source
from companion.drivers.sources import SpecError, parse_spec
from companion.drivers.timing import DeviceAttitudeSample, DeviceGnssSample, DeviceImuIncrement, DeviceImuSample
from estimator.types import AttitudeSample, FixType, GnssGeodetic, ImuIncrement, ImuSample
from sitl.emulators import MtiEmulator, NmeaEmulator, NovatelEmulator


def imu_stream(n: int, hz: float = 100.0, seed: int = 0) -> tuple[list[ImuSample], list[AttitudeSample]]:
    rng = np.random.default_rng(seed)
    imu, att = [], []
    for k in range(n):
        t = round(k * 1e6 / hz)
        imu.append(ImuSample(t, np.array([0.3, -0.2, -9.8]) + rng.normal(0, 0.05, 3), rng.normal(0, 0.1, 3)))
        yaw, pitch = 0.01 * k, 0.1 * math.sin(0.05 * k)
        q = np.array([math.cos(yaw / 2) * math.cos(pitch / 2), -math.sin(yaw / 2) * math.sin(pitch / 2),
                      math.cos(yaw / 2) * math.sin(pitch / 2), math.sin(yaw / 2) * math.cos(pitch / 2)])  # fmt: skip
        att.append(AttitudeSample(t, q / np.linalg.norm(q)))
    return imu, att


def gnss_stream(n: int, hz: float = 20.0) -> list[GnssGeodetic]:
    out = []
    for k in range(n):
        fix = FixType.RTK_FIXED if k < n - 3 else FixType.NO_FIX
        out.append(GnssGeodetic(round(k * 1e6 / hz), 47.397742 + 1e-6 * k, 8.545594 - 2e-6 * k, 488.0 + 0.05 * k,
                                np.array([1.5, -2.5, -0.5]), fix, hdop=0.7 + 0.01 * (k // 5), vdop=1.1,
                                h_acc_m=0.02, v_acc_m=0.04, num_sats=15))  # fmt: skip
    return out


async def collect(spec: str, until: Callable[[list[Any]], bool], timeout_s: float = 6.0, **opts: Any) -> tuple[
        list[Any], Any]:  # fmt: skip
    got: list[Any] = []
    src = open_source(spec, on_sample=got.append, log=structlog.get_logger("test"), **opts)
    task = asyncio.create_task(src.run())
    try:
        for _ in range(int(timeout_s / 0.01)):
            if until(got):
                break
            await asyncio.sleep(0.01)
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
    return got, src


def _same_q(a: np.ndarray, b: np.ndarray, tol: float = 1e-6) -> bool:
    return bool(min(np.abs(a - b).max(), np.abs(a + b).max()) < tol)


class TestMti:
    """MTi emulator + MtiSource."""

    def _check_values(self, got: list[Any], imu: list[ImuSample], att: list[AttitudeSample], counter0: int,
                      increments: bool = False) -> None:  # fmt: skip
        kind = DeviceImuIncrement if increments else DeviceImuSample
        if increments:  # what the unit streamed before SetOutputConfiguration took effect may be rates
            first = next(i for i, s in enumerate(got) if isinstance(s, DeviceImuIncrement))
            assert not any(isinstance(s, DeviceImuSample) for s in got[first:])
        else:
            assert not any(isinstance(s, DeviceImuIncrement) for s in got)
        imus = [s for s in got if isinstance(s, kind)]
        atts = [s for s in got if isinstance(s, DeviceAttitudeSample)]
        # (with increments, the first frame or two may still be the unit's stored rates: counted above, not here)
        assert len(imus) >= (27 if increments else 30) and len(atts) >= 30
        for s in imus:
            k = (s.packet_counter - counter0) % 65536
            if increments and k > 0:
                # the unit's integration between samples k-1 and k (rates linear in between): the rotation is the
                # mean rate's plus the coning of a linear rate, h^2/12 w0 x w1 (Savage 1998); the specific
                # force's equivalent is the mean to second order in the rotation over the 10 ms
                assert isinstance(s, ImuIncrement) and s.dt_us == 10_000
                w0, w1 = imu[k - 1].gyro_body_radps, imu[k].gyro_body_radps
                mean_w = 0.5 * (w0 + w1) + 1e-2 / 12.0 * np.cross(w0, w1)
                np.testing.assert_allclose(s.gyro_body_radps, mean_w, atol=2e-7)
                # the specific force in the interval's mid frame: its mean plus, to first order in the rotation,
                # (1/h) [∫ θ(τ) × f(τ) dτ - ½ φ × ∫ f dτ] (a midpoint sum here, independent of the emulator's)
                f0, f1 = imu[k - 1].acc_body_mps2, imu[k].acc_body_mps2
                u = ((np.arange(64) + 0.5) / 64)[:, None]
                f_u, theta_u = f0 + (f1 - f0) * u, 1e-2 * (w0 * u + (w1 - w0) * u**2 / 2)
                phi = 1e-2 * 0.5 * (w0 + w1)
                a_mid = f_u.mean(0) + np.cross(theta_u, f_u).mean(0) - 0.5 * np.cross(phi, f_u.mean(0))
                np.testing.assert_allclose(s.acc_body_mps2, a_mid, atol=1e-5)
                w_dt = np.asarray(s.gyro_body_radps) * 1e-2
                np.testing.assert_allclose(np.asarray(s.dq_body_wxyz)[1:], 0.5 * w_dt, atol=1e-6)
            elif not increments:
                np.testing.assert_allclose(s.acc_body_mps2, imu[k].acc_body_mps2, atol=2e-6)
                np.testing.assert_allclose(s.gyro_body_radps, imu[k].gyro_body_radps, atol=2e-7)
            assert isinstance(s, ImuSample)
        for a in atts:
            k = (a.packet_counter - counter0) % 65536
            assert _same_q(a.q_ned_from_body_wxyz, att[k].q_ned_from_body_wxyz)
        t = np.array([s.t_us for s in imus])
        dev = np.array([s.device_time_us for s in imus])
        assert np.all(np.diff(t) > 0) and np.all(np.diff(dev) > 0)
        # one time base: mapped device time, never after arrival (and not far before it)
        assert all(0 <= s.arrival_us - s.t_us < 500_000 for s in imus)
        # the mapped spacing is the device's (10 ms, or a multiple where frames were lost), not the
        # arrival jitter; a reopen restarts the mapping (one step)
        step_err = np.abs(np.diff(t) - np.diff(dev))
        assert np.median(step_err) < 100 and np.mean(step_err > 1000) < 0.05

    @pytest.mark.parametrize("output", ["increments", "rates"])
    def test_mk4_setup_and_values(self, output: str) -> None:
        """GoToConfig, SetOutputConfiguration (DeltaQ/DeltaV by default, Acceleration/RateOfTurn with
        imu_output=rates), GoToMeasurement are acknowledged; values round-trip."""
        imu, att = imu_stream(120)
        with MtiEmulator(imu, att, counter0=65_500) as emu:
            opt = "" if output == "increments" else ",imu_output=rates"
            got, src = asyncio.run(collect(f"mti:{emu.path}:115200{opt}", lambda g: len(g) >= 120))
            assert emu.commands == [0x30, 0xC0, 0x10]
            inertial = {x & 0xFFF0 for x, _ in emu.items} & {0x4010, 0x8030, 0x4020, 0x8020}
        assert inertial == ({0x4010, 0x8030} if output == "increments" else {0x4020, 0x8020})
        assert src.configured and src.generation == "mk4"
        self._check_values(got, imu, att, 65_500, increments=output == "increments")
        c = src.counters
        assert c["checksum_errors"] == 0 and c["setup_timeouts"] == 0 and c["opens"] == 1
        assert c["increments_invalid"] == 0 and (c["imu_increments"] > 0) == (output == "increments")

    def test_bad_imu_output_option(self) -> None:
        """GIVEN a typo in imu_output WHEN the source is built THEN a clear error names the choices."""
        with pytest.raises(SpecError, match=r"imu_output.*increments, rates"):
            open_source("mti:/dev/ttyUSB0,imu_output=rate", on_sample=lambda s: None)

    def test_invalid_increments_counted(self) -> None:
        """GIVEN a unit whose DeltaQ is not a rotation (a corrupted float that passed the checksum) WHEN
        parsed THEN counted in increments_invalid and not emitted; the attitude still is."""
        imu, att = imu_stream(60)
        emu = MtiEmulator(imu, att, respond=False)
        emu.items = [(0x1020, 0xFFFF), (0x1060, 0xFFFF), (0x2010, 0xFFFF), (0x8030, 0xFFFF), (0x4010, 0xFFFF)]
        emu._increments = lambda prev, s: ((2.0, 0.0, 0.0, 0.0), (0.0, 0.0, -0.098))  # type: ignore[method-assign]
        with emu:  # streams from here, already with these items
            got, src = asyncio.run(collect(f"mti:{emu.path},setup=0", lambda g: len(g) >= 40))
        assert src.counters["increments_invalid"] >= 40 and src.counters["imu_increments"] == 0
        assert not any(isinstance(s, ImuSample) for s in got) and len(got) >= 40

    def test_legacy_unit(self) -> None:
        """A first-generation MTi refuses SetOutputConfiguration; the legacy set-up and MTData follow."""
        imu, att = imu_stream(120)
        with MtiEmulator(imu, att, generation="legacy", counter0=10) as emu:
            got, src = asyncio.run(collect(f"mti:{emu.path}", lambda g: len(g) >= 120))
            assert emu.commands == [0x30, 0xC0, 0x04, 0xD0, 0xD2, 0x0C, 0x10]
            assert emu.period == 1152
        assert src.configured and src.generation == "legacy" and src.counters["xbus_errors"] == 1
        self._check_values(got, imu, att, 10)

    def test_preconfigured_unit_that_does_not_answer(self) -> None:
        """No acknowledgement: a warning, then whatever the unit streams is parsed."""
        imu, att = imu_stream(120)
        with MtiEmulator(imu, att, respond=False) as emu, structlog.testing.capture_logs() as logs:
            got, src = asyncio.run(collect(f"mti:{emu.path},ack_timeout_s=0.2", lambda g: len(g) >= 80))
        assert not src.configured and src.counters["setup_timeouts"] == 1
        assert any(e["event"] == "mti_no_ack" and e["log_level"] == "warning" for e in logs)
        self._check_values(got, imu, att, 65_000)

    @pytest.mark.parametrize("increments", [False, True])
    @pytest.mark.parametrize("xdi_q", [0x2010, 0x2014, 0x2018, 0x2013])
    def test_coordinate_systems_and_precision(self, xdi_q: int, increments: bool) -> None:
        """Orientation and the inertial data (rates, or DeltaQ/DeltaV) sent in ENU, NED, NWU or float64 come
        out as the same q_ned_from_body and body FRD samples."""
        imu, att = imu_stream(60)
        xdis = (0x4010, 0x8030) if increments else (0x4020, 0x8020)
        emu = MtiEmulator(imu, att, respond=False)
        emu.items = [(0x1020, 0xFFFF), (0x1060, 0xFFFF), (xdi_q, 0xFFFF),
                     (xdis[0] | (xdi_q & 0xF), 0xFFFF), (xdis[1] | (xdi_q & 0xF), 0xFFFF)]  # fmt: skip
        with emu:  # streams from here, already with these items
            got, _ = asyncio.run(collect(f"mti:{emu.path},setup=0", lambda g: len(g) >= 60))
        self._check_values(got, imu, att, 65_000, increments=increments)

    def test_garbage_and_corruption_are_counted(self) -> None:
        """Injected garbage and corrupted frames: every intact frame is still delivered."""
        imu, att = imu_stream(150)
        with MtiEmulator(imu, att, respond=False, garbage_every=5, corrupt_every=9, seed=4) as emu:
            got, src = asyncio.run(collect(f"mti:{emu.path},setup=0", lambda g: emu.done.is_set()))
            stats = dict(emu.stats)
        c = src.counters
        assert stats["corrupted"] > 5 and stats["garbage_injected"] > 10
        assert c["checksum_errors"] + c["bad_payloads"] >= 1 and c["garbage_bytes"] > 0
        imus = [s for s in got if isinstance(s, DeviceImuSample)]
        # all frames but the corrupted ones (and those flushed at open) arrive
        assert len(imus) >= stats["frames"] - stats["corrupted"] - 10
        self._check_values(got, imu, att, 65_000)

    @pytest.mark.slow
    def test_unplug_replug(self) -> None:
        """Pull the MTi out and plug it back: the source reopens (with backoff), reconfigures, streams again."""
        imu, att = imu_stream(400)

        async def scenario(emu: MtiEmulator) -> tuple[list[Any], Any]:
            got: list[Any] = []
            src = open_source(f"mti:{emu.path},backoff_min_s=0.05,backoff_max_s=0.2", on_sample=got.append,
                              log=structlog.get_logger("test"))  # fmt: skip
            task = asyncio.create_task(src.run())
            try:
                while len(got) < 40:
                    await asyncio.sleep(0.01)
                emu.unplug()
                await asyncio.sleep(0.5)
                n_during = len(got)
                assert src.counters["disconnects"] == 1 and src.counters["open_failures"] >= 1
                emu.replug()
                while len(got) < n_during + 60:
                    await asyncio.sleep(0.01)
            finally:
                task.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await task
            return got, src

        with MtiEmulator(imu, att) as emu:
            got, src = asyncio.run(asyncio.wait_for(scenario(emu), 10.0))
            assert emu.commands.count(0x30) == 2 and emu.stats["unplugs"] == 1
        assert src.counters["opens"] == 2 and src.configured
        self._check_values(got, imu, att, 65_000, increments=True)


class TestNovatel:
    """NovAtel emulator + NovatelSource."""

    def _check(self, got: list[Any], gnss: list[GnssGeodetic], *, corrupted: bool = False) -> None:
        fixes = [s for s in got if isinstance(s, DeviceGnssSample)]
        assert len(fixes) >= 10
        tow0 = 345_600_000
        for f in fixes:
            k = round((f.gps_tow_ms - tow0) / 50)
            g = gnss[k]
            assert isinstance(f, GnssGeodetic)
            assert (f.lat_deg, f.lon_deg) == pytest.approx((g.lat_deg, g.lon_deg), abs=1e-9)
            assert f.alt_m == pytest.approx(g.alt_m, abs=1e-4)
            assert f.fix_type == g.fix_type
            if g.fix_type == FixType.RTK_FIXED:
                if f.vel_ned_mps is None:  # only when its BESTVEL was corrupted
                    assert corrupted
                    continue
                assert g.vel_ned_mps is not None
                np.testing.assert_allclose(np.asarray(f.vel_ned_mps), np.asarray(g.vel_ned_mps), atol=1e-4)
                assert f.h_acc_m == pytest.approx(0.02, abs=1e-4) and f.v_acc_m == pytest.approx(0.04, abs=1e-4)
                assert f.num_sats == 15
            else:
                assert f.vel_ned_mps is None
            if math.isfinite(f.hdop) and not corrupted:  # a corrupted PSRDOP leaves the previous DOPs
                assert f.hdop == pytest.approx(g.hdop, abs=1e-4) and f.vdop == pytest.approx(g.vdop, abs=1e-4)
        # the first epochs may precede the first PSRDOP (logged last by the set-up)
        assert sum(math.isfinite(f.hdop) for f in fixes) >= len(fixes) - (5 if corrupted else 2)
        t = [f.t_us for f in fixes]
        assert all(b > a for a, b in itertools.pairwise(t))

    def test_binary_setup_and_values(self) -> None:
        """The LOG commands are answered <OK; binary BESTPOS/BESTVEL/PSRDOP become correct fixes."""
        gnss = gnss_stream(25)
        with NovatelEmulator(gnss) as emu:
            got, src = asyncio.run(collect(f"novatel:{emu.path}:115200", lambda g: emu.done.is_set()))
            assert emu.commands == ["UNLOGALL", "LOG BESTPOSB ONTIME 0.05", "LOG BESTVELB ONTIME 0.05",
                                    "LOG PSRDOPB ONCHANGED"]  # fmt: skip
        assert src.configured and src.counters["crc_errors"] == 0 and src.counters["garbage_bytes"] == 0
        self._check(got, gnss)

    def test_ascii_logs(self) -> None:
        """binary=0 asks for the ASCII logs, which decode to the same fixes."""
        gnss = gnss_stream(25)
        with NovatelEmulator(gnss) as emu:
            got, src = asyncio.run(collect(f"novatel:{emu.path},binary=0", lambda g: emu.done.is_set()))
            assert emu.logs["BESTPOS"][0] == "A"
        assert src.configured
        self._check(got, gnss)

    def test_no_answer_and_bad_crcs(self) -> None:
        """A card that ignores commands still streams; corrupted frames are CRC errors and skipped."""
        gnss = gnss_stream(30)
        with NovatelEmulator(gnss, respond=False, corrupt_every=4, garbage_every=3, seed=2) as emu, \
                structlog.testing.capture_logs() as logs:  # fmt: skip
            got, src = asyncio.run(collect(f"novatel:{emu.path},ack_timeout_s=0.2", lambda g: emu.done.is_set()))
            corrupted = emu.stats["corrupted"]
        assert not src.configured and any(e["event"] == "novatel_no_ack" for e in logs)
        assert src.counters["crc_errors"] >= 1 and corrupted >= 3
        self._check(got, gnss, corrupted=True)


class TestNmea:
    """NMEA emulator + NmeaSource."""

    def test_values(self) -> None:
        """GGA/GSA/GST/RMC/VTG at 10 Hz become fixes with position, velocity (vD from altitude), DOPs, sigmas."""
        gnss = gnss_stream(20, hz=10.0)
        utc0 = dt.datetime(2026, 12, 13, 23, 59, 59, 500_000, tzinfo=dt.UTC)
        with NmeaEmulator(gnss, utc0=utc0) as emu:
            got, src = asyncio.run(collect(f"nmea:{emu.path}:115200", lambda g: emu.done.is_set()))
        fixes = [s for s in got if isinstance(s, DeviceGnssSample)]
        assert len(fixes) >= 8 and src.counters["checksum_errors"] == 0
        for f in fixes:
            tod0 = (23 * 60 + 59) * 60_000 + 59_500
            k = round(((f.utc_tod_ms - tod0) % 86_400_000) / 100)
            g = gnss[k]
            assert (f.lat_deg, f.lon_deg) == pytest.approx((g.lat_deg, g.lon_deg), abs=2e-9)
            assert f.alt_m == pytest.approx(g.alt_m, abs=1e-3) and f.fix_type == g.fix_type
            assert f.hdop == pytest.approx(g.hdop, abs=0.006) and f.h_acc_m == pytest.approx(0.02, abs=1e-3)
            if f.vel_ned_mps is not None and g.fix_type != FixType.NO_FIX:
                np.testing.assert_allclose(f.vel_ned_mps, [1.5, -2.5, -0.5], atol=2e-3)
        # the epoch clock wraps at midnight (utc0 = 23:59:59.5): mapped times keep increasing
        assert any(f.utc_tod_ms < 1000 for f in fixes) and any(f.utc_tod_ms > 86_399_000 for f in fixes)
        t = [f.t_us for f in fixes]
        assert all(b > a for a, b in itertools.pairwise(t))


class TestSpec:
    """The spec string of open_source."""

    def test_parse(self) -> None:
        """KIND:DEVICE[:BAUD][,k=v...]."""
        assert parse_spec("mti:/dev/ttyUSB0") == ("mti", "/dev/ttyUSB0", 115200, {})
        assert parse_spec("novatel:/dev/ttyS1:57600,pos_period_s=0.1") == (
            "novatel", "/dev/ttyS1", 57600, {"pos_period_s": "0.1"})  # fmt: skip
        assert parse_spec("nmea:/dev/ttyACM0")[2] == 9600

    @pytest.mark.parametrize("spec", ["gps:/dev/x", "mti:", "mti:/dev/x,oops", "mavlink", "mti:/dev/ttyUSB0:-5",
                                      "novatel:/dev/ttyS1:abc", "nmea:ttyACM0"])
    def test_bad_specs(self, spec: str) -> None:
        """Unknown kinds, missing devices and malformed options are clear errors."""
        with pytest.raises(SpecError):
            parse_spec(spec)

    def test_common_rates(self) -> None:
        """The service's configured rates map onto each kind's options; the spec's options win."""
        mti = open_source("mti:/dev/null,att_hz=50", on_sample=lambda s: None, imu_rate_hz=200.0,
                          attitude_rate_hz=25.0, gps_rate_hz=10.0)  # fmt: skip
        assert mti.options == {"imu_hz": 200.0, "att_hz": 50.0}
        nov = open_source("novatel:/dev/null", on_sample=lambda s: None, imu_rate_hz=200.0, gps_rate_hz=20.0)
        assert nov.options == {"pos_period_s": 0.05, "vel_period_s": 0.05}
        nmea = open_source("nmea:/dev/null", on_sample=lambda s: None, gps_rate_hz=5.0, attitude_rate_hz=None)
        assert nmea.options == {}

    def test_unknown_option(self) -> None:
        """An option the source does not know is refused at construction."""
        with pytest.raises(SpecError, match="unknown option"):
            open_source("mti:/dev/null,rate=5", on_sample=lambda s: None)
