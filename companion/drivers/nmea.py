"""NMEA 0183 receivers through pynmea2: GGA, GSA, GST, RMC, VTG with checksum checking.

Reference: protocols.md section 5 (pynmea2 1.19.0 API, attribute names and types).

``NmeaParser.feed(data) -> list[sentence]`` never raises: bytes are split into ``$...`` lines
(printable ASCII, at most ``MAX_LINE`` characters, ended by ``\\n``), each handed to
``pynmea2.parse(line, check=True)`` (a sentence without a checksum is rejected unless
``require_checksum=False``), then converted to frozen dataclasses ``Gga``, ``Gsa``, ``Gst``,
``Rmc``, ``Vtg``. Talkers accepted: GP, GN, GL, GA, GB (and BD, GQ, which some receivers use for
BeiDou/QZSS). Counters: ``frames_ok``, ``checksum_errors``, ``parse_errors``, ``garbage_bytes``,
``too_long``, ``unknown_messages`` (valid sentences of another type), ``unknown_talkers``.

``NmeaFixAssembler`` turns one epoch's sentences into a ``NmeaSolution``; see its docstring.
"""

from __future__ import annotations

import datetime as _dt
import math
import re
from dataclasses import dataclass

import pynmea2

from estimator.types import FixType

MAX_LINE = 120  # NMEA allows 82 characters; some receivers exceed it slightly
TALKERS = frozenset({"GP", "GN", "GL", "GA", "GB", "BD", "GQ"})
KNOTS_TO_MPS = 1852.0 / 3600.0

# GGA fix quality -> MAVLink fix type (protocols.md 5.2, NovAtel GPGGA definition)
_GGA_FIX = {0: FixType.NO_FIX, 1: FixType.FIX_3D, 2: FixType.DGPS, 3: FixType.FIX_3D, 4: FixType.RTK_FIXED,
            5: FixType.RTK_FLOAT, 6: FixType.NO_FIX, 7: FixType.NO_FIX, 8: FixType.FIX_3D, 9: FixType.DGPS}  # fmt: skip


@dataclass(frozen=True, slots=True)
class Gga:
    talker: str
    tod_ms: int | None  # UTC time of day, ms
    lat_deg: float
    lon_deg: float
    quality: int
    num_sats: int
    hdop: float
    alt_msl_m: float
    geo_sep_m: float


@dataclass(frozen=True, slots=True)
class Gsa:
    talker: str
    mode_fix: int  # 1 none, 2 2D, 3 3D
    pdop: float
    hdop: float
    vdop: float


@dataclass(frozen=True, slots=True)
class Gst:
    talker: str
    tod_ms: int | None
    rms: float
    sd_lat_m: float
    sd_lon_m: float
    sd_alt_m: float


@dataclass(frozen=True, slots=True)
class Rmc:
    talker: str
    tod_ms: int | None
    valid: bool
    lat_deg: float
    lon_deg: float
    speed_mps: float
    course_deg: float


@dataclass(frozen=True, slots=True)
class Vtg:
    talker: str
    course_deg: float
    speed_mps: float


NmeaSentence = Gga | Gsa | Gst | Rmc | Vtg


def checksum(body: str) -> int:
    """XOR of the characters between ``$`` and ``*`` (exclusive)."""
    c = 0
    for ch in body.encode("ascii"):
        c ^= ch
    return c


def sentence(body: str) -> bytes:
    """``$body*HH\\r\\n`` (used by the emulator and the tests)."""
    return f"${body}*{checksum(body):02X}\r\n".encode("ascii")


def _num(x: object) -> float:
    if x is None or x == "":
        return math.nan
    try:
        return float(x)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return math.nan


def _int(x: object, default: int = -1) -> int:
    v = _num(x)
    return int(v) if math.isfinite(v) else default


def _tod_ms(t: object) -> int | None:
    if not isinstance(t, _dt.time):
        return None
    return ((t.hour * 60 + t.minute) * 60 + t.second) * 1000 + t.microsecond // 1000


def _latlon(msg: pynmea2.NMEASentence) -> tuple[float, float]:
    if not getattr(msg, "lat", "") or not getattr(msg, "lon", ""):
        return math.nan, math.nan
    try:
        return float(msg.latitude), float(msg.longitude)
    except (ValueError, TypeError):
        return math.nan, math.nan


def convert(msg: pynmea2.NMEASentence) -> NmeaSentence | None:
    """pynmea2 sentence -> our frozen record; None for a type we do not use."""
    talker = getattr(msg, "talker", "")
    kind = getattr(msg, "sentence_type", "")
    if kind == "GGA":
        lat, lon = _latlon(msg)
        return Gga(talker, _tod_ms(msg.timestamp), lat, lon, _int(msg.gps_qual, 0), _int(msg.num_sats),
                   _num(msg.horizontal_dil), _num(msg.altitude), _num(msg.geo_sep))  # fmt: skip
    if kind == "GSA":
        return Gsa(talker, _int(msg.mode_fix_type, 1), _num(msg.pdop), _num(msg.hdop), _num(msg.vdop))
    if kind == "GST":
        return Gst(talker, _tod_ms(msg.timestamp), _num(msg.rms), _num(msg.std_dev_latitude),
                   _num(msg.std_dev_longitude), _num(msg.std_dev_altitude))  # fmt: skip
    if kind == "RMC":
        lat, lon = _latlon(msg)
        return Rmc(talker, _tod_ms(msg.timestamp), msg.status == "A", lat, lon,
                   _num(msg.spd_over_grnd) * KNOTS_TO_MPS, _num(msg.true_course))  # fmt: skip
    if kind == "VTG":
        kmph = _num(msg.spd_over_grnd_kmph)
        spd = kmph / 3.6 if math.isfinite(kmph) else _num(msg.spd_over_grnd_kts) * KNOTS_TO_MPS
        return Vtg(talker, _num(msg.true_track), spd)
    return None


_LINE = re.compile(rb"\$([\x20-\x7e]{1,%d})\r?\n" % MAX_LINE)
_PARTIAL = re.compile(rb"\$[\x20-\x7e]{0,%d}\r?\Z" % MAX_LINE)


class NmeaParser:
    """Sans-I/O NMEA stream parser: ``feed(bytes) -> list[NmeaSentence]``; never raises."""

    __slots__ = ("_buf", "counters", "require_checksum")

    def __init__(self, *, require_checksum: bool = True) -> None:
        self._buf = bytearray()
        self.require_checksum = require_checksum
        self.counters: dict[str, int] = {
            "frames_ok": 0, "checksum_errors": 0, "parse_errors": 0, "garbage_bytes": 0, "too_long": 0,
            "unknown_messages": 0, "unknown_talkers": 0,
        }  # fmt: skip

    def feed(self, data: bytes | bytearray | memoryview) -> list[NmeaSentence]:
        buf = self._buf
        buf += data
        out: list[NmeaSentence] = []
        c = self.counters
        pos = 0
        n = len(buf)
        while pos < n:
            start = buf.find(b"$", pos)
            if start < 0:
                c["garbage_bytes"] += _garbage(buf, pos, n)
                pos = n
                break
            if start > pos:
                c["garbage_bytes"] += _garbage(buf, pos, start)
                pos = start
            m = _LINE.match(buf, pos)
            if m is None:
                if _PARTIAL.match(buf, pos):
                    break
                if n - pos > MAX_LINE and re.match(rb"\$[\x20-\x7e]{%d}" % MAX_LINE, buf[pos:]):
                    c["too_long"] += 1
                c["garbage_bytes"] += 1
                pos += 1
                continue
            line = m.group(1)
            nxt = line.find(b"$")
            if nxt >= 0:  # a line cut short by a new sentence: resync at the inner '$'
                c["garbage_bytes"] += nxt + 1
                pos += nxt + 1
                continue
            pos = m.end()
            rec = self._parse(line.decode("ascii"))
            if rec is not None:
                out.append(rec)
        if pos:
            del buf[:pos]
        return out

    def _parse(self, line: str) -> NmeaSentence | None:
        c = self.counters
        try:
            msg = pynmea2.parse(line, check=self.require_checksum)
        except pynmea2.ChecksumError:
            c["checksum_errors"] += 1
            return None
        except pynmea2.SentenceTypeError:
            c["unknown_messages"] += 1
            return None
        except Exception:  # ParseError, and anything pynmea2 raises on malformed fields
            c["parse_errors"] += 1
            return None
        talker = getattr(msg, "talker", None)
        if talker is None:  # proprietary / query sentences
            c["unknown_messages"] += 1
            return None
        try:
            rec = convert(msg)
        except Exception:
            c["parse_errors"] += 1
            return None
        if rec is None:
            c["unknown_messages"] += 1
            return None
        if talker not in TALKERS:
            c["unknown_talkers"] += 1
            return None
        c["frames_ok"] += 1
        return rec


def _garbage(buf: bytearray, a: int, b: int) -> int:
    """Bytes in buf[a:b] that are not line ends (line ends between sentences are not garbage)."""
    seg = buf[a:b]
    return len(seg) - seg.count(b"\r") - seg.count(b"\n")


@dataclass(frozen=True, slots=True)
class NmeaSolution:
    """One epoch assembled from GGA (+ RMC/VTG velocity, GSA DOPs, GST sigmas)."""

    tod_ms: int | None
    lat_deg: float
    lon_deg: float
    alt_msl_m: float
    fix_type: FixType
    num_sats: int
    hdop: float
    vdop: float
    h_acc_m: float
    v_acc_m: float
    vel_ned_mps: tuple[float, float, float] | None
    vd_derived: bool  # True when vD came from GGA altitude differences


class NmeaFixAssembler:
    """Groups sentences into epochs by UTC time; releases an epoch once GGA and RMC/VTG are in.

    - Position, fix quality, satellites, altitude (MSL) from GGA; a GSA reporting mode 1 (no fix)
      downgrades the fix to NO_FIX, mode 2 to FIX_2D.
    - DOPs from the latest GSA (HDOP falls back to GGA's); h_acc/v_acc from the latest GST (horizontal =
      RMS of the latitude and longitude sigmas, vertical = the altitude sigma).
    - Horizontal velocity from RMC (speed in knots, course) or VTG; NMEA has no vertical speed, so vD is
      derived from consecutive GGA altitudes when the epochs are less than 1.5 s apart, else the
      velocity is reported as None (``vd_derived`` tells which).
    - RMC is matched to GGA by UTC time; VTG (no time) is used only when the receiver sends no RMC, and
      belongs to the GGA before it (or the next one). If no RMC/VTG has come for the current epoch when
      the next epoch's GGA arrives, the epoch is released without velocity.
    """

    __slots__ = ("_gga", "_gsa", "_gst", "_hvel", "_prev_alt", "_prev_tod", "_seen_rmc", "counters")

    def __init__(self) -> None:
        self._gga: Gga | None = None
        self._hvel: tuple[float, float, int | None] | None = None  # speed, course, UTC ms of day
        self._seen_rmc = False
        self._gsa: Gsa | None = None
        self._gst: Gst | None = None
        self._prev_alt: float | None = None
        self._prev_tod: int | None = None
        self.counters = {"solutions": 0, "without_velocity": 0}

    def push(self, s: NmeaSentence) -> list[NmeaSolution]:
        out: list[NmeaSolution] = []
        if isinstance(s, Gga):
            if self._gga is not None:
                out.append(self._release())
            self._gga = s
            hv = self._hvel
            if hv is not None and (hv[2] is None or hv[2] == s.tod_ms):
                out.append(self._release())
            else:
                self._hvel = None  # a stale velocity of another epoch
        elif isinstance(s, Gsa):
            self._gsa = s
        elif isinstance(s, Gst):
            self._gst = s
        elif isinstance(s, Rmc):
            self._seen_rmc = True
            if s.valid and math.isfinite(s.speed_mps):
                self._set_hvel(s.speed_mps, s.course_deg, s.tod_ms, out)
        elif isinstance(s, Vtg) and not self._seen_rmc and math.isfinite(s.speed_mps):
            self._set_hvel(s.speed_mps, s.course_deg, None, out)  # VTG is used only without RMC
        return out

    def _set_hvel(self, spd: float, course: float, tod: int | None, out: list[NmeaSolution]) -> None:
        self._hvel = (spd, course if math.isfinite(course) else 0.0, tod)
        g = self._gga
        if g is not None and (tod is None or tod == g.tod_ms):
            out.append(self._release())
        elif g is not None:  # RMC of the next epoch before its GGA: release the current one without it
            hv = self._hvel
            self._hvel = None
            out.append(self._release())
            self._hvel = hv

    def _release(self) -> NmeaSolution:
        g = self._gga
        assert g is not None
        hv, self._hvel, self._gga = self._hvel, None, None
        fix = _GGA_FIX.get(g.quality, FixType.NO_FIX)
        if not (math.isfinite(g.lat_deg) and math.isfinite(g.lon_deg)):
            fix = FixType.NO_FIX
        gsa = self._gsa
        if gsa is not None and fix >= FixType.FIX_2D:
            if gsa.mode_fix == 1:
                fix = FixType.NO_FIX
            elif gsa.mode_fix == 2 and fix == FixType.FIX_3D:
                fix = FixType.FIX_2D
        hdop = gsa.hdop if gsa is not None and math.isfinite(gsa.hdop) else g.hdop
        vdop = gsa.vdop if gsa is not None else math.nan
        gst = self._gst
        h_acc = v_acc = math.nan
        if gst is not None:
            h_acc = math.sqrt(0.5 * (gst.sd_lat_m**2 + gst.sd_lon_m**2))
            v_acc = gst.sd_alt_m
        vel: tuple[float, float, float] | None = None
        vd = math.nan
        if (self._prev_tod is not None and g.tod_ms is not None and self._prev_alt is not None
                and math.isfinite(g.alt_msl_m)):  # fmt: skip
            dt = ((g.tod_ms - self._prev_tod) % 86_400_000) * 1e-3
            if 0.0 < dt < 1.5:
                vd = -(g.alt_msl_m - self._prev_alt) / dt
        if hv is not None and math.isfinite(vd):
            spd, course, _ = hv
            c = math.radians(course)
            vel = (spd * math.cos(c), spd * math.sin(c), vd)
        else:
            self.counters["without_velocity"] += 1
        self._prev_tod, self._prev_alt = g.tod_ms, g.alt_msl_m
        self.counters["solutions"] += 1
        return NmeaSolution(g.tod_ms, g.lat_deg, g.lon_deg, g.alt_msl_m, fix, g.num_sats, hdop, vdop,
                            h_acc, v_acc, vel, vel is not None)  # fmt: skip
