"""NovAtel OEMV (RT-2) emulator: simulated GnssGeodetic -> BESTPOS/BESTVEL/PSRDOP logs on a pty.

The card streams the logs it has been told to (``LOG [port] <name>B|A <trigger> [period]``;
``UNLOGALL`` clears them); before any command it streams its saved configuration
(``initial_logs``, default BESTPOSB and BESTVELB on every epoch and PSRDOPB on change), as a unit
that was set up once and powers up logging. Each command is answered ``<OK`` (or ``<ERROR:...``
for an unknown log or command), in the abbreviated-ASCII response form, followed by the
``[COM1]`` prompt.

Mapping of a simulated report (the inverse of what a driver does, written independently):
fix type -> (solution status, position type) (NO_FIX/NO_GPS -> INSUFFICIENT_OBS/NONE, 2D ->
FIXEDHEIGHT, 3D -> SINGLE, DGPS -> PSRDIFF, RTK float -> NARROW_FLOAT, RTK fixed -> NARROW_INT);
altitude -> hgt (MSL), ``undulation_m`` constant; h_acc -> lat/lon sigma (each), v_acc -> hgt sigma;
velocity NED -> horizontal speed, track over ground, vertical speed (up); HDOP/VDOP -> PSRDOP
(PDOP = sqrt(HDOP^2 + VDOP^2), TDOP = ``tdop``, HTDOP = sqrt(HDOP^2 + TDOP^2)). GPS time = ``week0``
/ ``tow0_ms`` plus the sample time. A velocity latency can be declared (``vel_latency_s``).
"""

from __future__ import annotations

import math
import struct
import zlib
from collections.abc import Iterator, Sequence

from estimator.types import FixType, GnssGeodetic
from sitl.emulators.pty import PtyEmulator

ID = {"BESTPOS": 42, "BESTVEL": 99, "PSRDOP": 174}
SOL = {0: "SOL_COMPUTED", 1: "INSUFFICIENT_OBS"}
POS = {0: "NONE", 2: "FIXEDHEIGHT", 16: "SINGLE", 17: "PSRDIFF", 34: "NARROW_FLOAT", 50: "NARROW_INT"}
_FIX = {FixType.NO_GPS: (1, 0), FixType.NO_FIX: (1, 0), FixType.FIX_2D: (0, 2), FixType.FIX_3D: (0, 16),
        FixType.DGPS: (0, 17), FixType.RTK_FLOAT: (0, 34), FixType.RTK_FIXED: (0, 50), FixType.STATIC: (0, 16),
        FixType.PPP: (0, 17)}  # fmt: skip


def crc32_novatel(data: bytes) -> int:
    # reflected 0xEDB88320, init 0, no final XOR (protocols.md 4.2)
    return zlib.crc32(data, 0xFFFFFFFF) ^ 0xFFFFFFFF


def _nan(x: float, default: float) -> float:
    return x if math.isfinite(x) else default


class NovatelEmulator(PtyEmulator):
    """A NovAtel card on a pty (see the module docstring)."""

    name = "novatel"

    def __init__(self, gnss: Sequence[GnssGeodetic], *, week0: int = 2200, tow0_ms: int = 345_600_000,
                 undulation_m: float = 47.5, vel_latency_s: float = 0.0, tdop: float = 0.9,
                 initial_logs: dict[str, tuple[str, float]] | None = None, **kw: object) -> None:  # fmt: skip
        self.gnss = list(gnss)
        self.week0 = week0
        self.tow0_ms = tow0_ms
        self.undulation_m = undulation_m
        self.vel_latency_s = vel_latency_s
        self.tdop = tdop
        # name -> (format "B"/"A", period s; 0 = every epoch, -1 = on change)
        self.logs: dict[str, tuple[str, float]] = dict(
            initial_logs if initial_logs is not None else {"BESTPOS": ("B", 0.0), "BESTVEL": ("B", 0.0),
                                                           "PSRDOP": ("B", -1.0)})  # fmt: skip
        self.commands: list[str] = []
        self._rxbuf = bytearray()
        self._last_dop: tuple[float, float] | None = None
        self._last_emit: dict[str, int] = {}
        super().__init__(**kw)  # type: ignore[arg-type]

    # --- output -----------------------------------------------------------------------------------

    def _header(self, name: str, body_len: int, week: int, ms: int) -> bytes:
        return struct.pack("<3sBHBBHHBBHIIHH", b"\xaa\x44\x12", 28, ID[name], 0x02, 32, body_len, 0, 160, 180,
                           week, ms, 0x02000040, 0, 16809)  # fmt: skip

    def _gps_time(self, t_us: int, t0_us: int) -> tuple[int, int]:
        total = self.tow0_ms + (t_us - t0_us) // 1000
        return self.week0 + total // 604_800_000, total % 604_800_000

    def _bodies(self, g: GnssGeodetic) -> dict[str, tuple[bytes, list[str]]]:
        sol, pos = _FIX.get(FixType(int(g.fix_type)), (1, 0))
        h_sd = _nan(g.h_acc_m, 1.5 * _nan(g.hdop, 1.0))
        v_sd = _nan(g.v_acc_m, 2.0 * h_sd)
        nsat = max(0, g.num_sats if g.num_sats >= 0 else 12)
        bp = struct.pack("<IIdddfIfff4sffBBBBBBBB", sol, pos, g.lat_deg, g.lon_deg, g.alt_m, self.undulation_m, 61,
                         h_sd, h_sd, v_sd, b"0\0\0\0", 0.0, 0.0, nsat + 2, nsat, nsat, nsat, 0, 0, 0, 0x33)  # fmt: skip
        bp_a = [SOL[sol], POS[pos], f"{g.lat_deg:.11f}", f"{g.lon_deg:.11f}", f"{g.alt_m:.4f}",
                f"{self.undulation_m:.4f}", "WGS84", f"{h_sd:.4f}", f"{h_sd:.4f}", f"{v_sd:.4f}", '"0"', "0.000",
                "0.000", str(nsat + 2), str(nsat), str(nsat), str(nsat), "00", "00", "00", "33"]  # fmt: skip
        if g.vel_ned_mps is not None and sol == 0:
            vn, ve, vd = (float(v) for v in g.vel_ned_mps)
            vsol, vtype = 0, 8  # DOPPLER_VELOCITY
        else:
            vn = ve = vd = 0.0
            vsol, vtype = 1, 0
        hor = math.hypot(vn, ve)
        trk = math.degrees(math.atan2(ve, vn)) % 360.0
        bv = struct.pack("<IIffdddf", vsol, vtype, self.vel_latency_s, 0.0, hor, trk, -vd, 0.0)
        bv_a = [SOL[vsol], "DOPPLER_VELOCITY" if vtype == 8 else "NONE", f"{self.vel_latency_s:.3f}", "0.000",
                f"{hor:.4f}", f"{trk:.6f}", f"{-vd:.4f}", "0.0"]  # fmt: skip
        hdop = _nan(g.hdop, 99.0)
        vdop = _nan(g.vdop, 99.0)
        pdop = math.hypot(hdop, vdop)
        prns = list(range(1, nsat + 1))
        bd = struct.pack("<ffffffI", math.hypot(pdop, self.tdop), pdop, hdop, math.hypot(hdop, self.tdop), self.tdop,
                         5.0, len(prns)) + struct.pack(f"<{len(prns)}I", *prns)  # fmt: skip
        bd_a = [f"{math.hypot(pdop, self.tdop):.4f}", f"{pdop:.4f}", f"{hdop:.4f}",
                f"{math.hypot(hdop, self.tdop):.4f}", f"{self.tdop:.4f}", "5.0", str(len(prns)),
                *map(str, prns)]  # fmt: skip
        return {"BESTPOS": (bp, bp_a), "BESTVEL": (bv, bv_a), "PSRDOP": (bd, bd_a)}

    def encode(self, name: str, fmt: str, body: bytes, fields: list[str], week: int, ms: int) -> bytes:
        if fmt == "B":
            data = self._header(name, len(body), week, ms) + body
            return data + struct.pack("<I", crc32_novatel(data))
        head = f"{name}A,COM1,0,80.0,FINESTEERING,{week},{ms / 1000.0:.3f},02000040,0000,16809"
        text = (head + ";" + ",".join(fields)).encode("ascii")
        return b"#" + text + b"*" + f"{crc32_novatel(text):08x}".encode() + b"\r\n"

    def frames(self) -> Iterator[tuple[int, bytes]]:
        if not self.gnss:
            return
        t0 = self.gnss[0].t_us
        self._last_dop = None
        self._last_emit.clear()
        for g in self.gnss:
            week, ms = self._gps_time(g.t_us, t0)
            bodies = self._bodies(g)
            out = bytearray()
            dop = (g.hdop, g.vdop)
            for name in ("PSRDOP", "BESTPOS", "BESTVEL"):  # a DOP change is logged before the epoch's fix
                spec = self.logs.get(name)
                if spec is None:
                    continue
                fmt, period = spec
                if period < 0:
                    if self._last_dop is not None and _same(dop, self._last_dop):
                        continue
                    self._last_dop = dop
                elif period > 0:
                    last = self._last_emit.get(name)
                    if last is not None and (g.t_us - last) < period * 1e6 - 500:
                        continue
                self._last_emit[name] = g.t_us
                body, fields = bodies[name]
                out += self.encode(name, fmt, body, fields, week, ms)
            if out:
                yield g.t_us, bytes(out)

    # --- commands ---------------------------------------------------------------------------------

    def on_unplug(self) -> None:
        self._rxbuf.clear()

    def on_rx(self, data: bytes) -> bytes:
        buf = self._rxbuf
        buf += data
        out = bytearray()
        while True:
            idx = [i for i in (buf.find(b"\r"), buf.find(b"\n")) if i >= 0]
            if not idx:
                if len(buf) > 512:
                    buf.clear()
                break
            i = min(idx)
            line = buf[:i].decode("ascii", "replace").strip()
            del buf[: i + 1]
            if not line:
                continue
            self.commands.append(line)
            out += self._command(line).encode("ascii") + b"\r\n[COM1]"
        return bytes(out)

    def _command(self, line: str) -> str:
        words = line.upper().split()
        if words[0] == "UNLOGALL":
            self.logs.clear()
            return "<OK"
        if words[0] == "UNLOG" and len(words) >= 2:
            self.logs.pop(words[-1][:-1], None)
            return "<OK"
        if words[0] == "LOG" and len(words) >= 2:
            args = words[1:]
            if args[0].startswith(("COM", "USB", "THISPORT")) and len(args) > 1:
                args = args[1:]
            full = args[0]
            name, fmt = full[:-1], full[-1]
            if name not in ID or fmt not in "AB":
                return "<ERROR:Invalid Message ID"
            trig = args[1] if len(args) > 1 else "ONCE"
            if trig == "ONTIME":
                try:
                    period = float(args[2])
                except (IndexError, ValueError):
                    return "<ERROR:Invalid Message. Field = 4"
            elif trig in ("ONCHANGED", "ONNEW"):
                period = -1.0
                self._last_dop = None  # an ONCHANGED log is output once at once, then on change
            else:
                period = 0.0
            self.logs[name] = (fmt, period)
            return "<OK"
        return "<ERROR:Invalid Message. Field = 1"


def _same(a: tuple[float, float], b: tuple[float, float]) -> bool:
    return all((x == y) or (math.isnan(x) and math.isnan(y)) for x, y in zip(a, b, strict=True))
