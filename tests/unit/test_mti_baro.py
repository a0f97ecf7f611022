"""The MTi's barometer (BaroPressure, XDI 0x3010) on the direct serial path: decoded by both MTData2 decoders,
asked for in the set-up, emitted on the IMU's clock, refused by a unit without one (an MTi-1/2/3) without
losing the IMU, and fused by the core as the barometer when ``inputs.baro_source`` names it."""

from __future__ import annotations

import asyncio
import struct

import numpy as np
import pytest

from companion.config import build_config
from companion.drivers import xbus
from companion.drivers.timing import DeviceAttitudeSample, DeviceBaroSample, DeviceImuIncrement
from companion.streams import baro_source
from estimator.baro import pressure_altitude_m
from estimator.types import BaroSample
from sitl.emulators import MtiEmulator
from tests.unit.test_emulators import collect, imu_stream


def _payload(press_pa: int, size: int = 4) -> bytes:
    pc = struct.pack(">HBH", xbus.XDI_PACKET_COUNTER, 2, 7)
    acc = struct.pack(">HB3f", xbus.XDI_ACCELERATION | 0x4, 12, 0.1, -0.2, -9.8)
    baro = struct.pack(">HB", xbus.XDI_BARO_PRESSURE, size) + struct.pack(">I", press_pa)[:size]
    return pc + acc + baro


def test_both_decoders_read_baro_pressure() -> None:
    p = _payload(95_123)
    slow = xbus.decode_mtdata2(p)
    fast = xbus.decode_mtdata2_fast(p)
    assert slow is not None and fast is not None
    assert slow.baro_pa == fast.baro_pa == 95_123
    assert slow == fast
    again = xbus.decode_mtdata2_fast(_payload(95_200))  # the compiled layout on the next frame
    assert again is not None and again.baro_pa == 95_200


def test_a_baro_packet_of_the_wrong_size_is_malformed() -> None:
    assert xbus.decode_mtdata2(_payload(95_123, size=2)) is None


def _baro_stream(imu_t_us: list[int], alt0_m: float = 584.0) -> list[BaroSample]:
    return [BaroSample(t, alt0_m + 0.5 * i / len(imu_t_us)) for i, t in enumerate(imu_t_us[::10])]


def test_driver_asks_for_it_and_emits_it_on_the_imu_clock() -> None:
    imu, att = imu_stream(150)
    baro = _baro_stream([s.t_us for s in imu])
    with MtiEmulator(imu, att, baro=baro) as emu:
        got, src = asyncio.run(collect(f"mti:{emu.path}:115200", lambda g: sum(
            isinstance(s, DeviceBaroSample) for s in g) >= 5, baro_rate_hz=10.0))
        asked = {x & 0xFFF0: f for x, f in emu.items}
    assert asked.get(xbus.XDI_BARO_PRESSURE) == 10
    bar = [s for s in got if isinstance(s, DeviceBaroSample)]
    imus = {s.packet_counter: s.t_us for s in got if isinstance(s, DeviceImuIncrement)}
    assert len(bar) >= 5 and src.counters["baro_samples"] == len(bar) and src.counters["baro_invalid"] == 0
    for b in bar:
        # the pressure the unit sent, and its ISA altitude within the emulator's 1 Pa rounding (~0.09 m)
        assert b.alt_m == pytest.approx(pressure_altitude_m(b.press_pa))
        assert 583.5 < b.alt_m < 585.0
        assert b.packet_counter in imus and b.t_us == imus[b.packet_counter]  # the same packet, the same time
    alts = np.array([b.alt_m for b in bar])
    assert np.all(np.diff(alts) >= -0.1)  # follows the climbing stream


def test_a_unit_without_a_barometer_keeps_its_imu() -> None:
    """An MTi-3 refuses a configuration that asks for BaroPressure: the driver configures it again without,
    and the IMU and attitude still flow (not taken for a first-generation unit)."""
    imu, att = imu_stream(120)
    with MtiEmulator(imu, att, has_baro=False) as emu:
        got, src = asyncio.run(collect(f"mti:{emu.path}:115200", lambda g: len(g) >= 100, baro_rate_hz=10.0))
        asked = {x & 0xFFF0 for x, _ in emu.items}
        commands = list(emu.commands)
    assert commands.count(0xC0) == 2 and xbus.XDI_BARO_PRESSURE not in asked
    assert src.generation == "mk4" and src.configured and src.baro_refused
    assert not any(isinstance(s, DeviceBaroSample) for s in got)
    assert sum(isinstance(s, DeviceImuIncrement) for s in got) >= 30
    assert sum(isinstance(s, DeviceAttitudeSample) for s in got) >= 30


def test_an_absent_pressure_is_counted_not_emitted() -> None:
    from companion.drivers.sources import MtiSource, open_source

    got: list[object] = []
    src = open_source("mti:/dev/null:115200", on_sample=got.append)
    assert isinstance(src, MtiSource)
    m = xbus.decode_mtdata2(_payload(0))
    assert m is not None and m.baro_pa == 0
    src._data(m, 1_000_000)
    assert src.counters["baro_invalid"] == 1 and not any(isinstance(s, DeviceBaroSample) for s in got)


@pytest.mark.parametrize(("imu", "key", "expected"), [
    ("mavlink", "auto", "autopilot"),
    ("mti:/dev/ttyUSB0", "auto", "imu"),
    ("mti:/dev/ttyUSB0", "autopilot", "autopilot"),
    ("mavlink", "imu", "imu"),
])
def test_which_barometer(imu: str, key: str, expected: str) -> None:
    cfg = build_config(overrides={"inputs.imu": imu, "inputs.baro_source": key})
    assert baro_source(cfg) == expected
    off = build_config(overrides={"inputs.imu": imu, "inputs.baro_source": key, "inputs.baro": "off"})
    assert baro_source(off) == ""


def test_core_fuses_the_direct_barometer_and_ignores_the_other() -> None:
    """With a direct MTi the core fuses its barometer and not SCALED_PRESSURE (two barometers have different
    offsets); with inputs.baro_source = autopilot, the MTi's readings are counted and not used."""
    from companion.logs import QuietLog
    from companion.service import Core

    for source, fused_direct in (("auto", True), ("autopilot", False)):
        cfg = build_config(overrides={"inputs.imu": "mti:/dev/ttyUSB0", "inputs.baro_source": source,
                                      "recorder.enabled": False})
        core = Core(cfg, QuietLog(), lambda dest, msg: None)
        core.mapper.observe(1_000_000, 5_000_000)  # host and autopilot clocks known (no TIMESYNC here)
        core.last_imu_us = 5_000_000
        core.on_direct_sample(DeviceBaroSample(1_000_000, 600.0, 94_000.0), 1_000_000)
        if fused_direct:
            assert core.baro_on and core.last_baro is not None and core.counters["baro_direct_unused"] == 0
        else:
            assert not core.baro_on and core.counters["baro_direct_unused"] == 1


def test_scaled_pressure_is_asked_for_only_from_the_barometer_in_use() -> None:
    from companion.mavio import Encoder
    from companion.streams import StreamRequests

    for imu, asked in (("mavlink", True), ("mti:/dev/ttyUSB0", False)):
        cfg = build_config(overrides={"inputs.imu": imu})
        sr = StreamRequests(cfg, Encoder(1, 197), emit=lambda dest, msg: None, log=None, counters={})
        wanted = sr.wanted(imu_preference=("HIGHRES_IMU",), imu_family=("HIGHRES_IMU",),
                           direct_imu=imu != "mavlink", direct_gps=False)
        assert any(name == "SCALED_PRESSURE" for name, _, _ in wanted) == asked
