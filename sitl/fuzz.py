"""``sitl fuzz``: coverage-guided fuzzing (atheris / libFuzzer) of every parser the service exposes to bytes.

Targets (``--parser``; default all, one after the other):

- ``xbus``: :meth:`companion.drivers.xbus.XbusParser.feed` (Xsens MTi), also with ``any_bid``;
- ``novatel``: :meth:`companion.drivers.novatel.NovatelParser.feed` (binary and ASCII logs);
- ``nmea``: :meth:`companion.drivers.nmea.NmeaParser.feed`;
- ``mavlink``: the service's MAVLink input handling: pymavlink ``parse_buffer`` with
  ``robust_parsing`` (as :class:`companion.service.Service` does), the ``companion.mavio`` decoders on
  every message, and :meth:`companion.service.Core.on_message` (plus ``tick``) on a Core built with
  the default configuration that has heard an autopilot and its EKF origin. Every estimate it emits
  must be finite.

Each input is either raw bytes or, chosen by the first byte, a structured one built with the input's
own bytes: valid frames (checksums right) with arbitrary field values (NaN, inf, huge, negative,
zero) spliced into garbage, then bit flips, truncation, duplicated pieces, absurd length fields.
Every target starts from a seed corpus of valid frames.

Each target runs in its own subprocess for ``--seconds`` (``atheris.Fuzz`` never returns), with a
per-input time limit (``-timeout``, default 2 s: a hang is a finding like a crash). Crashes and hangs
leave their input in ``--out``. Printed: inputs tried per parser, crashes, hangs; exit 1 on any.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import re
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

TARGETS = ("xbus", "novatel", "nmea", "mavlink")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--seconds", type=float, default=60.0, help="fuzzing time per parser (default 60 s)")
    parser.add_argument("--parser", choices=TARGETS, action="append", default=None,
                        help="fuzz only this parser (repeatable; default all)")
    parser.add_argument("--timeout", type=int, default=2, help="per-input time limit, s (a hang past it fails)")
    parser.add_argument("--max-len", type=int, default=4096, help="largest input in bytes")
    parser.add_argument("--out", type=Path, default=None, help="folder for crash/hang inputs and the corpora")
    parser.add_argument("--worker", choices=TARGETS, default=None, help=argparse.SUPPRESS)


# ============================================================================ input building
class InputBytes:
    """Consumes the fuzzer's input as the source of every choice (deterministic for one input)."""

    def __init__(self, data: bytes) -> None:
        self.data = data
        self.i = 0

    def left(self) -> int:
        return len(self.data) - self.i

    def u8(self) -> int:
        if self.i >= len(self.data):
            return 0
        self.i += 1
        return self.data[self.i - 1]

    def take(self, n: int) -> bytes:
        n = max(0, min(n, self.left()))
        self.i += n
        return self.data[self.i - n : self.i]

    def u32(self) -> int:
        return int.from_bytes(self.take(4).ljust(4, b"\0"), "little")

    def f64(self) -> float:
        """A float with a bias to the hostile ones: NaN, inf, huge, tiny, negative, zero."""
        k = self.u8()
        special = [math.nan, math.inf, -math.inf, 0.0, -0.0, 1e308, -1e308, 3.4e38, -3.4e38, 1e-320, 1.0]
        if k < len(special) * 8:
            return special[k % len(special)]
        return float(struct.unpack("<d", self.take(8).ljust(8, b"\0"))[0])


def mutate(stream: bytes, b: InputBytes) -> bytes:
    """Bit flips, truncation, duplicated slices, chosen by the input's bytes."""
    buf = bytearray(stream)
    for _ in range(b.u8() % 4):
        if buf:
            buf[b.u32() % len(buf)] ^= 1 << (b.u8() % 8)
    if buf and b.u8() % 4 == 0:
        del buf[b.u32() % len(buf):]
    if buf and b.u8() % 4 == 0:
        a = b.u32() % len(buf)
        buf[a:a] = buf[a : a + 1 + b.u8()]
    return bytes(buf)


def _xbus_stream(b: InputBytes) -> bytes:
    from companion.drivers import xbus

    out = bytearray()
    while b.left() > 2 and len(out) < 3000:
        k = b.u8() % 5
        if k == 0:
            out += b.take(b.u8() % 40)  # garbage
        elif k == 1:  # MTData2 with arbitrary packets
            packets = []
            for _ in range(1 + b.u8() % 6):
                did = int.from_bytes(b.take(2).ljust(2, b"\0"), "big")
                packets.append((did, b.take(b.u8() % 40)))
            out += xbus.build_frame(0x36, xbus.build_mtdata2(packets))
        elif k == 2:
            out += xbus.build_frame(b.u8(), b.take(b.u8()))
        elif k == 3:  # absurd extended length (0xFF + 2 bytes), then whatever follows
            out += bytes([0xFA, 0xFF, 0x36, 0xFF]) + b.take(2) + b.take(b.u8())
        else:  # a real-looking data packet of doubles (NaN / inf / huge)
            vals = [b.f64() for _ in range(4)]
            out += xbus.build_frame(0x36, xbus.build_mtdata2([(0x2013, struct.pack(">4d", *vals))]))
    return mutate(bytes(out), b)


def _novatel_stream(b: InputBytes) -> bytes:
    from companion.drivers import novatel as nv

    out = bytearray()
    while b.left() > 2 and len(out) < 3000:
        k = b.u8() % 5
        hdr = nv.Header(42, 0, 32, 0, 50.0, 180, 2200, b.u32() % 604_800_000, 0, 16809)
        if k == 0:
            out += b.take(b.u8() % 40)
        elif k in (1, 2):
            rec = nv.BestPos(hdr, b.u8() % 30, b.u8(), b.f64(), b.f64(), b.f64(), b.f64(), 61, b.f64(), b.f64(),
                             b.f64(), "0", b.f64(), 0.0, b.u8(), b.u8(), 18, 17, 0, 0, 0x33)
            try:
                out += nv.encode_binary(rec) if k == 1 else nv.encode_ascii(rec)
            except (ValueError, OverflowError, struct.error):
                out += b"#BESTPOSA," + b.take(60)
        elif k == 3:  # binary header with an absurd message length
            out += b"\xaa\x44\x12\x1c" + b.take(4) + struct.pack("<H", 0xFFFF - b.u8()) + b.take(b.u8())
        else:
            out += b"#" + b.take(b.u8() % 80) + b"*" + b.take(8) + b"\r\n"
    return mutate(bytes(out), b)


def _nmea_stream(b: InputBytes) -> bytes:
    from companion.drivers.nmea import sentence

    out = bytearray()
    talkers = ["GPGGA", "GNGGA", "GPRMC", "GNGSA", "GPGST", "GPVTG", "GNRMC"]
    while b.left() > 2 and len(out) < 3000:
        k = b.u8() % 3
        if k == 0:
            out += b.take(b.u8() % 60)
        else:
            fields = []
            for _ in range(b.u8() % 16):
                c = b.u8() % 4
                fields.append(repr(b.f64()) if c == 0 else str(b.u32()) if c == 1 else
                              b.take(b.u8() % 12).decode("latin-1") if c == 2 else "")
            body = talkers[b.u8() % len(talkers)] + "," + ",".join(fields)
            try:
                out += sentence(body) if k == 1 else ("$" + body + "\r\n").encode("latin-1", "replace")
            except (ValueError, UnicodeError):
                out += body.encode("latin-1", "replace")
    return mutate(bytes(out), b)


MAV_KINDS = ("HIGHRES_IMU", "ATTITUDE_QUATERNION", "ATTITUDE", "GPS_RAW_INT", "GPS2_RAW", "SCALED_IMU", "RAW_IMU",
              "GPS_GLOBAL_ORIGIN", "SYSTEM_TIME", "TIMESYNC", "HEARTBEAT", "COMMAND_ACK", "COMMAND_LONG", "PARAM_SET",
              "PARAM_REQUEST_READ", "PARAM_REQUEST_LIST", "STATUSTEXT")


def mav_message(mav: Any, kind: str, b: InputBytes) -> Any:
    """One message of ``kind`` with field values from the input (floats hostile, ints within their type)."""
    cls = getattr(sys.modules[type(mav).__module__], f"MAVLink_{kind.lower()}_message")
    args: list[Any] = []
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
    for name, t in zip(cls.fieldnames, cls.fieldtypes, strict=True):
        length = int(lengths.get(name, 0))
        n = max(1, length)
        vals: list[Any] = []
        for _ in range(n):
            if t in ("float", "double"):
                v: Any = b.f64()
                if t == "float" and math.isfinite(v) and abs(v) > 3.4e38:
                    v = math.copysign(math.inf, v)
                vals.append(v)
            elif t == "char":
                vals.append(b.take(1) or b"a")
            else:
                bits = int(re.sub(r"\D", "", t) or 8)
                raw = int.from_bytes(b.take(bits // 8).ljust(bits // 8, b"\0"), "little")
                if t.startswith("int"):
                    raw -= (1 << bits) if raw >= 1 << (bits - 1) else 0
                vals.append(raw)
        if t == "char":
            args.append(b"".join(vals)[: max(1, length)])
        else:
            args.append(vals if length else vals[0])
    return cls(*args)


def mav_decoders() -> dict[str, Any]:
    """The companion.mavio decoder of each input message kind (they decode or raise DecodeError)."""
    from companion import mavio

    return {
        "HIGHRES_IMU": mavio.decode_imu, "SCALED_IMU": mavio.decode_imu, "RAW_IMU": mavio.decode_imu,
        "ATTITUDE_QUATERNION": mavio.decode_attitude, "ATTITUDE": mavio.decode_attitude,
        "GPS_RAW_INT": mavio.decode_gps, "GPS2_RAW": mavio.decode_gps, "GPS_GLOBAL_ORIGIN": mavio.decode_origin,
    }


def _mavlink_stream(b: InputBytes, mav: Any) -> bytes:
    try:
        return _mavlink_frames(b, mav)
    except (ValueError, TypeError, OverflowError, struct.error):  # the generator's limits, not the service's
        return b.data


def _mavlink_frames(b: InputBytes, mav: Any) -> bytes:
    out = bytearray()
    while b.left() > 2 and len(out) < 3000:
        k = b.u8() % 4
        if k == 0:
            out += b.take(b.u8() % 40)
        elif k == 1:  # a message with a wrong length byte (absurd length), checksum recomputed or not
            frame = bytearray(mav_message(mav, MAV_KINDS[b.u8() % len(MAV_KINDS)], b).pack(mav))
            frame[1] = b.u8()
            out += frame
        else:
            out += mav_message(mav, MAV_KINDS[b.u8() % len(MAV_KINDS)], b).pack(mav)
    return mutate(bytes(out), b)


# ============================================================================ targets
def _make_target(name: str) -> Any:
    import atheris

    with atheris.instrument_imports(include=["companion"]):
        from companion.drivers import novatel as nv
        from companion.drivers import xbus
        from companion.drivers.nmea import NmeaParser

    if name == "xbus":
        def one(data: bytes) -> None:
            stream = data[1:] if not data or data[0] < 128 else _xbus_stream(InputBytes(data[1:]))
            for any_bid in (False, True):
                p = xbus.XbusParser(any_bid=any_bid)
                for i in range(0, len(stream), 512):
                    p.feed(stream[i : i + 512])
                assert p.buffered <= xbus.MAX_PAYLOAD + 7
        return one
    if name == "novatel":
        def one(data: bytes) -> None:
            stream = data[1:] if not data or data[0] < 128 else _novatel_stream(InputBytes(data[1:]))
            p = nv.NovatelParser()
            for i in range(0, len(stream), 512):
                p.feed(stream[i : i + 512])
            assert p.buffered <= nv.MAX_BODY + 64 + nv.MAX_ASCII
        return one
    if name == "nmea":
        def one(data: bytes) -> None:
            stream = data[1:] if not data or data[0] < 128 else _nmea_stream(InputBytes(data[1:]))
            for strict in (True, False):
                p = NmeaParser(require_checksum=strict)
                for i in range(0, len(stream), 256):
                    p.feed(stream[i : i + 256])
        return one
    return _mavlink_target()


def _mavlink_target() -> Any:
    import atheris

    with atheris.instrument_imports(include=["companion"]):
        from companion import mavio
        from companion.config import build_config
        from companion.logs import QuietLog
        from companion.service import Core
    from pymavlink.dialects.v20 import ardupilotmega as mav2

    bad: list[str] = []

    def emit(dest: str, msg: Any) -> None:
        kind = msg.get_type()
        if kind in ("VISION_POSITION_ESTIMATE", "VISION_SPEED_ESTIMATE", "ODOMETRY"):
            vals = [msg.x, msg.y, msg.z]
            if kind == "VISION_POSITION_ESTIMATE":
                vals += [msg.roll, msg.pitch, msg.yaw]
            if not all(math.isfinite(v) for v in vals):
                bad.append(f"non-finite {kind}: {vals}")
        msg.pack(core.enc.mav)  # every message the core emits must encode

    core = Core(build_config(), QuietLog(), emit)
    ap = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
    host = [1_000_000]
    # the core has heard an autopilot and knows its origin, so position inputs reach the filter
    for m in (ap.heartbeat_encode(mav2.MAV_TYPE_HELICOPTER, mav2.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 4),
              ap.gps_global_origin_encode(224196000, 1142068000, 20000, 0)):
        core.on_message(mav2.MAVLink(None).parse_buffer(m.pack(ap))[0], host[0])
    gen = mav2.MAVLink(None, srcSystem=1, srcComponent=1)

    decoders = mav_decoders()

    def one(data: bytes) -> None:
        stream = data[1:] if not data or data[0] < 128 else _mavlink_stream(InputBytes(data[1:]), gen)
        parser = mav2.MAVLink(None, srcSystem=0, srcComponent=0)
        parser.robust_parsing = True
        for i in range(0, len(stream), 280):  # datagram-sized pieces, as the UDP link delivers them
            for m in parser.parse_buffer(stream[i : i + 280]) or []:
                dec = decoders.get(m.get_type())
                if dec is not None:
                    with contextlib.suppress(mavio.DecodeError):
                        dec(m)
                host[0] += 2_000
                core.on_message(m, host[0], "autopilot" if m.get_srcComponent() == 1 else "gcs")
            host[0] += 50_000
            core.tick(host[0])
        if bad:
            raise AssertionError(bad[0])

    return one


def _seed_corpus(name: str, folder: Path) -> None:
    """A few valid frames per target, so the fuzzer starts from inputs that parse."""
    from companion.drivers import novatel as nv
    from companion.drivers import xbus
    from companion.drivers.nmea import sentence

    folder.mkdir(parents=True, exist_ok=True)
    seeds: list[bytes] = []
    if name == "xbus":
        seeds = [xbus.build_frame(0x36, xbus.build_mtdata2([(0x2010, struct.pack(">4f", 1, 0, 0, 0)),
                                                            (0x4020, struct.pack(">3f", 0, 0, -9.8))])),
                 xbus.build_frame(0x32, b"\0" * 60), xbus.build_frame(0x3F)]
    elif name == "novatel":
        h = nv.Header(42, 0, 32, 0, 50.0, 180, 2200, 1000, 0, 16809)
        rec = nv.BestPos(h, 0, 50, 22.4, 114.2, 20.0, 0.0, 61, 0.01, 0.01, 0.02, "0", 1.0, 0.0, 20, 18, 18, 17, 0, 0,
                         0x33)
        seeds = [nv.encode_binary(rec), nv.encode_ascii(rec)]
    elif name == "nmea":
        seeds = [sentence("GPGGA,123519.00,2225.1760,N,11412.4080,E,4,12,0.9,20.0,M,0.0,M,1.0,0000"),
                 sentence("GPRMC,123519.00,A,2225.1760,N,11412.4080,E,0.1,45.0,131226,,,A")]
    else:
        from pymavlink.dialects.v20 import ardupilotmega as mav2

        ap = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
        seeds = [ap.highres_imu_encode(1_000_000, 0, 0, -9.8, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0x3F).pack(ap),
                 ap.gps_raw_int_encode(1_000_000, 3, 224196000, 1142068000, 20000, 80, 120, 0, 0, 14).pack(ap),
                 ap.attitude_quaternion_encode(1000, 1, 0, 0, 0, 0, 0, 0).pack(ap)]
    for i, s in enumerate(seeds):
        (folder / f"seed-{i}-raw").write_bytes(b"\x00" + s)
        (folder / f"seed-{i}-built").write_bytes(b"\xff" + s)


def worker(name: str, seconds: float, timeout: int, max_len: int, out: Path) -> int:
    import atheris

    target = _make_target(name)  # first: the instrumented imports must be the first imports of companion
    corpus = out / f"corpus-{name}"
    _seed_corpus(name, corpus)
    argv = [sys.argv[0], f"-max_total_time={max(1, int(seconds))}", f"-timeout={timeout}", f"-max_len={max_len}",
            f"-artifact_prefix={out}/{name}-", "-print_final_stats=1", str(corpus)]
    atheris.Setup(argv, target)
    atheris.Fuzz()
    return 0  # not reached: libFuzzer exits the process


def run(args: argparse.Namespace) -> int:
    if args.worker:
        return worker(args.worker, args.seconds, args.timeout, args.max_len, args.out)
    if not (args.seconds > 0 and args.timeout >= 1):
        print("sitl fuzz: --seconds must be positive and --timeout >= 1", file=sys.stderr)
        return 2
    try:
        import atheris  # noqa: F401
    except ImportError:
        print("sitl fuzz: atheris is not installed (pip install -e '.[dev]')", file=sys.stderr)
        return 2
    out = args.out or Path(tempfile.mkdtemp(prefix="sitl-fuzz-"))
    out.mkdir(parents=True, exist_ok=True)
    rows: list[tuple[Any, ...]] = []
    for name in args.parser or TARGETS:
        cmd = [sys.executable, "-c", "import sys; from sitl.fuzz import main; sys.exit(main())", "--worker", name,
               "--seconds", str(args.seconds), "--timeout", str(args.timeout), "--max-len", str(args.max_len),
               "--out", str(out)]
        t = time.monotonic()
        log = out / f"{name}.log"
        with log.open("wb") as fh:
            proc = subprocess.run(cmd, stdout=fh, stderr=subprocess.STDOUT, timeout=args.seconds + 120,
                                  env={**os.environ, "PYTHONHASHSEED": "0"}, check=False)
        text = log.read_text(errors="replace")
        runs = re.findall(r"Done (\d+) runs", text) or re.findall(r"stat::number_of_executed_units: (\d+)", text)
        crashes = sorted(p.name for p in out.glob(f"{name}-crash-*"))
        hangs = sorted(p.name for p in out.glob(f"{name}-timeout-*"))
        cov = re.findall(r"cov: (\d+)", text)
        rows.append((name, int(runs[-1]) if runs else 0, time.monotonic() - t, int(cov[-1]) if cov else 0,
                     crashes, hangs, proc.returncode))
        print(f"{name}: {rows[-1][1]} inputs in {rows[-1][2]:.0f} s, exit {proc.returncode}", file=sys.stderr,
              flush=True)
    print(f"\n## sitl fuzz: {args.seconds:g} s per parser, per-input limit {args.timeout} s\n")
    print("| parser | inputs tried | inputs/s | coverage (edges) | crashes | hangs | exit |")
    print("|---|---|---|---|---|---|---|")
    for name, n, wall, cov, crashes, hangs, code in rows:
        print(f"| {name} | {n} | {n / max(wall, 1e-9):.0f} | {cov} | {len(crashes)} | {len(hangs)} | {code} |")
    bad = [r for r in rows if r[4] or r[5] or r[6] != 0 or r[1] == 0]
    for row in bad:
        print(f"{row[0]}: {', '.join(row[4] + row[5]) or 'no inputs run'} (see {out}/{row[0]}.log)")
    print(f"\nout: {out}")
    return 1 if bad else 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="sitl fuzz", description=__doc__.split("\n")[0])
    add_arguments(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
