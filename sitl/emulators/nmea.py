"""NMEA 0183 receiver emulator: simulated GnssGeodetic -> GGA/GSA/GST/RMC/VTG sentences on a pty.

Sentences are written independently of pynmea2 (the driver parses them with it). Per epoch, in
the order of ``sentences`` (default GGA, GSA, GST, RMC, VTG), with talker ``talker`` (default GN).
UTC time = ``utc0`` + sample time. Fix type -> GGA quality (NO_FIX 0, 3D 1, DGPS 2, RTK fixed 4,
RTK float 5) and GSA mode (1/2/3); h_acc -> GST latitude/longitude sigmas, v_acc -> altitude sigma;
velocity NED -> RMC/VTG speed and course (NMEA has no vertical speed). An NMEA receiver takes no
commands here (vendors configure them with their own binary protocols): input is ignored.
"""

from __future__ import annotations

import datetime as dt
import math
from collections.abc import Iterator, Sequence

from estimator.types import FixType, GnssGeodetic
from sitl.emulators.pty import PtyEmulator

_QUAL = {FixType.NO_GPS: 0, FixType.NO_FIX: 0, FixType.FIX_2D: 1, FixType.FIX_3D: 1, FixType.DGPS: 2,
         FixType.RTK_FLOAT: 5, FixType.RTK_FIXED: 4, FixType.STATIC: 1, FixType.PPP: 2}  # fmt: skip
MPS_TO_KNOTS = 3600.0 / 1852.0


def nmea_sentence(body: str) -> bytes:
    c = 0
    for ch in body.encode("ascii"):
        c ^= ch
    return f"${body}*{c:02X}\r\n".encode("ascii")


def _lat(lat_deg: float) -> tuple[str, str]:
    a = abs(lat_deg)
    d = int(a)
    return f"{d:02d}{(a - d) * 60.0:010.7f}", "N" if lat_deg >= 0 else "S"


def _lon(lon_deg: float) -> tuple[str, str]:
    a = abs(lon_deg)
    d = int(a)
    return f"{d:03d}{(a - d) * 60.0:010.7f}", "E" if lon_deg >= 0 else "W"


def _f(x: float, nd: int) -> str:
    return f"{x:.{nd}f}" if math.isfinite(x) else ""


class NmeaEmulator(PtyEmulator):
    """An NMEA receiver on a pty (see the module docstring)."""

    name = "nmea"

    def __init__(self, gnss: Sequence[GnssGeodetic], *, talker: str = "GN",
                 sentences: Sequence[str] = ("GGA", "GSA", "GST", "RMC", "VTG"),
                 utc0: dt.datetime | None = None, geo_sep_m: float = 47.5, **kw: object) -> None:  # fmt: skip
        self.gnss = list(gnss)
        self.talker = talker
        self.sentences = tuple(sentences)
        self.utc0 = utc0 or dt.datetime(2026, 12, 13, 23, 59, 50, tzinfo=dt.UTC)
        self.geo_sep_m = geo_sep_m
        super().__init__(**kw)  # type: ignore[arg-type]

    def epoch(self, g: GnssGeodetic, t0_us: int) -> bytes:
        t = self.utc0 + dt.timedelta(microseconds=g.t_us - t0_us)
        hms = f"{t.hour:02d}{t.minute:02d}{t.second:02d}.{t.microsecond // 10000:02d}"
        fix = FixType(int(g.fix_type))
        qual = _QUAL.get(fix, 0)
        lat, ns = _lat(g.lat_deg)
        lon, ew = _lon(g.lon_deg)
        nsat = g.num_sats if g.num_sats >= 0 else 12
        tk = self.talker
        out = bytearray()
        for kind in self.sentences:
            if kind == "GGA":
                age = "1.0" if fix in (FixType.DGPS, FixType.RTK_FLOAT, FixType.RTK_FIXED) else ""
                stn = "0000" if age else ""
                out += nmea_sentence(f"{tk}GGA,{hms},{lat},{ns},{lon},{ew},{qual},{nsat:02d},{_f(g.hdop, 2)},"
                                     f"{g.alt_m:.3f},M,{self.geo_sep_m:.3f},M,{age},{stn}")  # fmt: skip
            elif kind == "GSA":
                mode = 1 if qual == 0 else 2 if fix == FixType.FIX_2D else 3
                svs = [f"{i:02d}" for i in range(1, min(nsat, 12) + 1)] + [""] * (12 - min(nsat, 12))
                pdop = math.hypot(g.hdop, g.vdop)
                out += nmea_sentence(f"{tk}GSA,A,{mode},{','.join(svs)},{_f(pdop, 2)},{_f(g.hdop, 2)},{_f(g.vdop, 2)}")
            elif kind == "GST":
                h = g.h_acc_m if math.isfinite(g.h_acc_m) else 1.5
                v = g.v_acc_m if math.isfinite(g.v_acc_m) else 3.0
                out += nmea_sentence(f"{tk}GST,{hms},{0.8 * h:.3f},{h:.3f},{h:.3f},0.0,{h:.3f},{h:.3f},{v:.3f}")
            elif kind in ("RMC", "VTG"):
                if g.vel_ned_mps is not None:
                    vn, ve = float(g.vel_ned_mps[0]), float(g.vel_ned_mps[1])
                else:
                    vn = ve = math.nan
                spd = math.hypot(vn, ve)
                crs = math.degrees(math.atan2(ve, vn)) % 360.0 if math.isfinite(spd) else math.nan
                if kind == "RMC":
                    status = "A" if qual else "V"
                    date = f"{t.day:02d}{t.month:02d}{t.year % 100:02d}"
                    modei = {0: "N", 1: "A", 2: "D", 4: "R", 5: "F"}[qual]
                    out += nmea_sentence(f"{tk}RMC,{hms},{status},{lat},{ns},{lon},{ew},{_f(spd * MPS_TO_KNOTS, 3)},"
                                         f"{_f(crs, 2)},{date},,,{modei}")  # fmt: skip
                else:
                    out += nmea_sentence(f"{tk}VTG,{_f(crs, 2)},T,,M,{_f(spd * MPS_TO_KNOTS, 3)},N,"
                                         f"{_f(spd * 3.6, 3)},K,{'A' if qual else 'N'}")  # fmt: skip
        return bytes(out)

    def frames(self) -> Iterator[tuple[int, bytes]]:
        if not self.gnss:
            return
        t0 = self.gnss[0].t_us
        for g in self.gnss:
            yield g.t_us, self.epoch(g, t0)
