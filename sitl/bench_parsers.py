"""``sitl bench parsers``: device parser throughput vs each device's maximum output rate (goal >= 50x).

For each parser a byte stream of realistic frames is built once (the emulators' encoders), then fed
to a fresh parser in 4 KiB reads (what the serial transport hands over), timed in CPU time of the
process (``time.process_time``: the core's time actually spent parsing, so that other work on a
shared machine does not count); the best of ``--repeat`` runs is reported. The goal is judged
on the "decode" rows (the parsers); the other rows are printed for information. "decode" counts frames
out of ``feed`` (framing, checksum, field decoding into frozen dataclasses); "+samples" runs the
real source's receive path (``SensorSource._on_data``: parser, conversion into the
estimator's sample types, time mapping, ``on_sample``) without a port. "dirty" is a stream with
~10 % garbage bytes and 2 % corrupted frames (the cost of resynchronisation).

Maximum output rates assumed (frames per second the device can emit):
- MTi MTData2: 2000 (MTi 100/600-series inertial data at 2 kHz);
- MTi legacy MTData: 512 (first-generation MTi; unverified);
- NovAtel: 300 (BESTPOS + BESTVEL + PSRDOP at 100 Hz, OEM7 maximum; an OEMV RT-2 gives 20-50 Hz);
- NMEA: 250 (GGA, GSA, GST, RMC, VTG at 50 Hz).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import time
from collections.abc import Callable
from typing import Any

GOAL = 50.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--frames", type=int, default=20000, help="frames per stream (default 20000)")
    parser.add_argument("--repeat", type=int, default=3, help="runs per figure; the best is reported")
    parser.add_argument("--chunk", type=int, default=4096, help="bytes per feed() call (default 4096)")


def _streams(n: int, seed: int) -> dict[str, tuple[bytes, bytes, float, Callable[[], Any], str]]:
    import math

    import numpy as np

    from companion.drivers import novatel as nv
    from companion.drivers import xbus
    from companion.drivers.nmea import NmeaParser
    from estimator.types import AttitudeSample, FixType, GnssGeodetic, ImuSample
    from sitl.emulators.mti import MtiEmulator
    from sitl.emulators.nmea import NmeaEmulator
    from sitl.emulators.novatel import NovatelEmulator

    rng = np.random.default_rng(seed)
    m = max(1, n // 10)
    g = np.array([0.0, 0.0, -9.8])
    imu = [ImuSample(k * 10_000, rng.normal(0, 1, 3) + g, rng.normal(0, 0.1, 3)) for k in range(m)]
    att = [AttitudeSample(k * 10_000, np.array([math.cos(0.001 * k), 0, 0, math.sin(0.001 * k)])) for k in range(m)]
    gnss = [GnssGeodetic(k * 50_000, 47.0 + 1e-7 * k, 8.0, 500.0, np.array([1.0, 2.0, -0.1]), FixType.RTK_FIXED,
                         hdop=0.8 + 0.01 * (k % 7), vdop=1.2, h_acc_m=0.02, v_acc_m=0.03, num_sats=14)
            for k in range(m)]  # fmt: skip

    def frames_of(emu: Any) -> list[bytes]:
        try:
            return [f for _, f in emu.frames()]
        finally:
            emu.close()

    def repeat_to(frames: list[bytes], count: int) -> list[bytes]:
        return [frames[i % len(frames)] for i in range(count)]

    mk4 = repeat_to(frames_of(MtiEmulator(imu, att)), n)
    legacy = repeat_to(frames_of(MtiEmulator(imu, att, generation="legacy")), n)
    nov_epochs = frames_of(NovatelEmulator(gnss))
    nov = repeat_to(nov_epochs, max(1, n // 2))  # ~2 logs per epoch (PSRDOP on change)
    nmea_epochs = frames_of(NmeaEmulator(gnss))
    nmea = repeat_to(nmea_epochs, max(1, n // 5))  # 5 sentences per epoch

    def dirty(frames: list[bytes]) -> bytes:
        out = bytearray()
        for f in frames:
            if rng.random() < 0.02:
                b = bytearray(f)
                b[int(rng.integers(1, len(b)))] ^= 0x40
                f = bytes(b)
            out += f
            if rng.random() < 0.3:
                out += rng.integers(0, 256, int(rng.integers(1, len(f) // 3 + 2)), dtype=np.uint8).tobytes()
        return bytes(out)

    return {
        "Xbus MTData2": (b"".join(mk4), dirty(mk4), 2000.0, xbus.XbusParser, "mti"),
        "Xbus legacy MTData": (b"".join(legacy), dirty(legacy), 512.0, xbus.XbusParser, "mti"),
        "NovAtel binary": (b"".join(nov), dirty(nov), 300.0, nv.NovatelParser, "novatel"),
        "NovAtel ASCII": (_ascii_novatel(gnss, n // 2), b"", 300.0, nv.NovatelParser, "novatel"),
        "NMEA (pynmea2)": (b"".join(nmea), dirty(nmea), 250.0, NmeaParser, "nmea"),
    }


def _ascii_novatel(gnss: list[Any], count: int) -> bytes:
    from sitl.emulators.novatel import NovatelEmulator

    emu = NovatelEmulator(gnss, initial_logs={"BESTPOS": ("A", 0.0), "BESTVEL": ("A", 0.0), "PSRDOP": ("A", -1.0)})
    try:
        epochs = [f for _, f in emu.frames()]
    finally:
        emu.close()
    out = bytearray()
    i = 0
    while out.count(b"\n") < count:
        out += epochs[i % len(epochs)]
        i += 1
    return bytes(out)


def _time(data: bytes, make: Callable[[], Any], chunk: int, repeat: int) -> tuple[float, int]:
    best = float("inf")
    frames = 0
    for _ in range(repeat):
        p = make()
        frames = 0
        t0 = time.process_time()
        for i in range(0, len(data), chunk):
            frames += len(p.feed(data[i : i + chunk]))
        best = min(best, time.process_time() - t0)
    return frames / best if best > 0 else float("inf"), frames


def _time_source(data: bytes, kind: str, chunk: int, repeat: int) -> tuple[float, int]:
    """The real source's receive path (parser + conversion + time mapping + on_sample), without a port."""
    import structlog

    from companion.drivers import open_source

    best = float("inf")
    frames = 0
    for _ in range(repeat):
        src = open_source(f"{kind}:/dev/null:115200", on_sample=lambda s: None, log=structlog.get_logger("bench"))
        t0 = time.process_time()
        arrival = 1_000_000
        for i in range(0, len(data), chunk):
            arrival += 10_000
            src._on_data(data[i : i + chunk], arrival)
        best = min(best, time.process_time() - t0)
        frames = src.counters["frames_ok"]
    return frames / best if best > 0 else float("inf"), frames


def run(args: argparse.Namespace) -> int:
    streams = _streams(args.frames, seed=1)
    print(f"parser throughput (CPU time, one core), {args.chunk}-byte reads, best of {args.repeat} "
          f"(goal: >= {GOAL:g}x the device's maximum output rate)")  # fmt: skip
    head = f"{'parser':<20} {'stream':<8} {'frames':>7} {'frames/s':>11} {'device max/s':>12} {'ratio':>8}  goal"
    print(head)
    print("-" * len(head))
    ok_all = True
    for name, (clean, dirty, max_rate, make, kind) in streams.items():
        rows = [("decode", clean), ("+samples", clean)]
        if dirty:
            rows.append(("dirty", dirty))
        for label, data in rows:
            if label == "+samples":
                fps, frames = _time_source(data, kind, args.chunk, args.repeat)
            else:
                fps, frames = _time(data, make, args.chunk, args.repeat)
            ratio = fps / max_rate
            ok = ratio >= GOAL
            if label == "decode":  # the goal is the parser's; the other rows are for information
                ok_all &= ok
                verdict = "ok" if ok else "MISSED"
            else:
                verdict = "(info)"
            print(f"{name:<20} {label:<8} {frames:>7} {fps:>11,.0f} {max_rate:>12,.0f} {ratio:>7.0f}x  {verdict}")
    print("all parsers meet the goal" if ok_all else "some parsers miss the goal")
    with contextlib.suppress(OSError):
        print(f"(load average during the run: {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores; CPU-time "
              "figures still drop somewhat on a loaded machine: shared caches, frequency)")
    return 0
