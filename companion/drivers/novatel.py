"""NovAtel OEM4/OEMV (RT-2) logs: sans-I/O parser for binary and ASCII BESTPOS, BESTVEL, PSRDOP.

Reference: protocols.md section 4 (long header 4.1, CRC-32 4.2, logs 4.3-4.5, enumerations 4.6,
ASCII 4.7) and section 7 (message-type byte is a bit field; BESTVEL latency).

``NovatelParser.feed(data) -> list[record]`` never raises. One stream may mix binary logs
(``AA 44 12``), ASCII logs (``#...*crc``) and abbreviated command responses (``<OK``); all are
recognised. Records: ``BestPos``, ``BestVel``, ``PsrDop`` (each with its ``Header``) and
``Response``. Counters: ``frames_ok``, ``crc_errors``, ``garbage_bytes``, ``too_long``,
``unknown_messages``, ``bad_payloads`` (a known log of the wrong length or with unparseable fields),
``responses``.

Resynchronisation: a frame that fails its CRC, has an absurd length or is not printable ASCII drops
only its first byte; scanning resumes at the next byte, so a valid frame inside it is still found.

The CRC is the reflected CRC-32 (0xEDB88320) with initial value 0 and no final XOR, computed here
with zlib's table-driven implementation (``zlib.crc32(data, 0xFFFFFFFF) ^ 0xFFFFFFFF``).

``commands(...)`` builds the receiver set-up (``LOG BESTPOSB ONTIME 0.05`` ...); ``NovatelFixAssembler``
combines a BESTPOS and the BESTVEL of the same GPS time (and the latest PSRDOP) into one solution.
"""

from __future__ import annotations

import math
import re
import struct
import zlib
from collections.abc import Iterable
from dataclasses import dataclass, field, replace

from estimator.types import FixType

SYNC = b"\xaa\x44\x12"
HEADER_LEN = 28
MAX_BODY = 4096  # no log we read comes close; larger length fields are counted as too_long
MAX_ASCII = 1024

ID_BESTPOS = 42
ID_BESTVEL = 99
ID_PSRDOP = 174

_HEADER = struct.Struct("<3sBHBBHHBBHIIHH")
_BESTPOS = struct.Struct("<IIdddfIfff4sffBBBBBBBB")
_BESTVEL = struct.Struct("<IIffdddf")
_PSRDOP = struct.Struct("<ffffffI")

SOL_STATUS = {0: "SOL_COMPUTED", 1: "INSUFFICIENT_OBS", 2: "NO_CONVERGENCE", 3: "SINGULARITY", 4: "COV_TRACE",
              5: "TEST_DIST", 6: "COLD_START", 7: "V_H_LIMIT", 8: "VARIANCE", 9: "RESIDUALS", 10: "DELTA_POS",
              11: "NEGATIVE_VAR", 13: "INTEGRITY_WARNING", 14: "INS_INACTIVE", 15: "INS_ALIGNING", 16: "INS_BAD",
              17: "IMU_UNPLUGGED", 18: "PENDING", 19: "INVALID_FIX", 20: "UNAUTHORIZED",
              22: "INVALID_RATE"}  # fmt: skip
POS_TYPE = {0: "NONE", 1: "FIXEDPOS", 2: "FIXEDHEIGHT", 4: "FLOATCONV", 5: "WIDELANE", 6: "NARROWLANE",
            8: "DOPPLER_VELOCITY", 16: "SINGLE", 17: "PSRDIFF", 18: "WAAS", 19: "PROPAGATED", 20: "OMNISTAR",
            32: "L1_FLOAT", 33: "IONOFREE_FLOAT", 34: "NARROW_FLOAT", 48: "L1_INT", 49: "WIDE_INT", 50: "NARROW_INT",
            51: "RTK_DIRECT_INS", 52: "INS", 53: "INS_PSRSP", 54: "INS_PSRDIFF", 55: "INS_RTKFLOAT",
            56: "INS_RTKFIXED", 64: "OMNISTAR_HP", 65: "OMNISTAR_XP", 66: "CDGPS", 68: "PPP_CONVERGING",
            69: "PPP"}  # fmt: skip
TIME_STATUS = {20: "UNKNOWN", 60: "APPROXIMATE", 80: "COARSEADJUSTING", 100: "COARSE", 120: "COARSESTEERING",
               130: "FREEWHEELING", 140: "FINEADJUSTING", 160: "FINE", 170: "FINEBACKUPSTEERING",
               180: "FINESTEERING", 200: "SATTIME"}  # fmt: skip
DATUM = {61: "WGS84", 63: "USER"}
PORTS = {1: "COM1_ALL", 2: "COM2_ALL", 3: "COM3_ALL", 6: "THISPORT_ALL", 32: "COM1", 64: "COM2", 96: "COM3",
         160: "USB1", 192: "THISPORT"}  # fmt: skip
_BY_NAME: dict[str, int] = {}
for _table in (SOL_STATUS, POS_TYPE, TIME_STATUS, DATUM):
    _BY_NAME.update({v: k for k, v in _table.items()})
_BY_NAME["PROPOGATED"] = 19  # the spelling of some sources and receivers
_PORT_BY_NAME = {v: k for k, v in PORTS.items()}
LOG_NAMES = {ID_BESTPOS: "BESTPOS", ID_BESTVEL: "BESTVEL", ID_PSRDOP: "PSRDOP"}
_ID_BY_NAME = {v: k for k, v in LOG_NAMES.items()}

# Mapping to MAVLink GPS_FIX_TYPE (protocols.md 4.6, as ArduPilot's NovAtel driver, extended with the
# INS and RT-20 types; WIDE_INT (wide-lane fixed, decimetre level) counts as float).
_FIX_OF_POS_TYPE = {
    16: FixType.FIX_3D, 53: FixType.FIX_3D, 52: FixType.FIX_3D,
    17: FixType.DGPS, 18: FixType.DGPS, 20: FixType.DGPS, 54: FixType.DGPS, 64: FixType.DGPS, 65: FixType.DGPS,
    66: FixType.DGPS, 68: FixType.DGPS, 69: FixType.DGPS,
    4: FixType.RTK_FLOAT, 5: FixType.RTK_FLOAT, 6: FixType.RTK_FLOAT, 32: FixType.RTK_FLOAT, 33: FixType.RTK_FLOAT,
    34: FixType.RTK_FLOAT, 49: FixType.RTK_FLOAT, 55: FixType.RTK_FLOAT,
    48: FixType.RTK_FIXED, 50: FixType.RTK_FIXED, 56: FixType.RTK_FIXED,
    1: FixType.STATIC, 2: FixType.FIX_2D,
}  # fmt: skip


def fix_type_of(sol_status: int, pos_type: int) -> FixType:
    """Fix quality of a BESTPOS: only a computed solution counts; NONE/PROPAGATED/unknown are NO_FIX."""
    if sol_status != 0:
        return FixType.NO_FIX
    return _FIX_OF_POS_TYPE.get(pos_type, FixType.NO_FIX)


def crc32(data: bytes | bytearray | memoryview) -> int:
    """NovAtel CalculateBlockCRC32 (reflected 0xEDB88320, init 0, no final XOR)."""
    return zlib.crc32(data, 0xFFFFFFFF) ^ 0xFFFFFFFF


# ------------------------------------------------------------------------------------------------
# records
# ------------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Header:
    """A log header (binary long header or the ASCII header fields)."""

    message_id: int
    message_type: int  # bit field: bits 5-6 format, bit 7 response (0 for ASCII logs)
    port: int
    sequence: int
    idle_time: float  # % CPU idle
    time_status: int
    gps_week: int
    gps_ms: int  # ms of week
    receiver_status: int
    sw_version: int
    ascii: bool = False

    @property
    def is_response(self) -> bool:
        return bool(self.message_type & 0x80)

    @property
    def gps_time_s(self) -> float:
        """Continuous GPS time in seconds since the GPS epoch."""
        return self.gps_week * 604800.0 + self.gps_ms * 1e-3


@dataclass(frozen=True, slots=True)
class BestPos:
    header: Header
    sol_status: int
    pos_type: int
    lat_deg: float
    lon_deg: float
    hgt_msl_m: float  # height above mean sea level
    undulation_m: float  # ellipsoidal height = hgt_msl_m + undulation_m
    datum_id: int
    lat_sd_m: float
    lon_sd_m: float
    hgt_sd_m: float
    station_id: str
    diff_age_s: float
    sol_age_s: float
    num_svs: int
    num_soln_svs: int
    num_soln_l1_svs: int
    num_soln_multi_svs: int
    ext_sol_stat: int
    sig_mask_galbds: int
    sig_mask_gpsglo: int
    nbytes: int = field(default=0, compare=False)  # the frame on the wire (for its transmission time)

    @property
    def fix_type(self) -> FixType:
        return fix_type_of(self.sol_status, self.pos_type)


@dataclass(frozen=True, slots=True)
class BestVel:
    header: Header
    sol_status: int
    vel_type: int
    latency_s: float  # time of validity = log time - latency
    diff_age_s: float
    hor_spd_mps: float
    trk_gnd_deg: float
    vert_spd_mps: float  # positive up
    nbytes: int = field(default=0, compare=False)

    @property
    def vel_ned_mps(self) -> tuple[float, float, float]:
        """vN = hor cos(trk), vE = hor sin(trk), vD = -vert (protocols.md 4.4)."""
        trk = math.radians(self.trk_gnd_deg)
        return (self.hor_spd_mps * math.cos(trk), self.hor_spd_mps * math.sin(trk), -self.vert_spd_mps)


@dataclass(frozen=True, slots=True)
class PsrDop:
    header: Header
    gdop: float
    pdop: float
    hdop: float
    htdop: float
    tdop: float
    cutoff_deg: float
    prns: tuple[int, ...]
    nbytes: int = field(default=0, compare=False)

    @property
    def vdop(self) -> float:
        """PSRDOP has no VDOP: derived as sqrt(PDOP^2 - HDOP^2) (protocols.md 4.5); NaN if PDOP < HDOP."""
        d = self.pdop * self.pdop - self.hdop * self.hdop
        return math.sqrt(d) if d >= 0.0 and math.isfinite(d) else math.nan


@dataclass(frozen=True, slots=True)
class Response:
    """A command response: abbreviated ``<OK`` / ``<ERROR:...`` (or ``#...A;OK``)."""

    text: str

    @property
    def ok(self) -> bool:
        return self.text.strip().upper().startswith("OK")


NovatelRecord = BestPos | BestVel | PsrDop | Response


# ------------------------------------------------------------------------------------------------
# binary encode/decode
# ------------------------------------------------------------------------------------------------


def decode_header(frame: bytes | memoryview) -> Header:
    f = _HEADER.unpack_from(frame, 0)
    return Header(f[2], f[3], f[4], f[6], f[7] / 2.0, f[8], f[9], f[10], f[11], f[13])


def encode_header(h: Header, body_len: int) -> bytes:
    return _HEADER.pack(SYNC, HEADER_LEN, h.message_id, h.message_type, h.port, body_len, h.sequence,
                        min(200, max(0, round(h.idle_time * 2))), h.time_status, h.gps_week, h.gps_ms,
                        h.receiver_status, 0, h.sw_version)  # fmt: skip


def _decode_body(h: Header, body: bytes, nbytes: int = 0) -> NovatelRecord | None:
    mid = h.message_id
    if mid == ID_BESTPOS:
        if len(body) != _BESTPOS.size:
            return None
        f = _BESTPOS.unpack(body)
        stn = f[10].split(b"\0", 1)[0].decode("ascii", "replace")
        return BestPos(h, f[0], f[1], f[2], f[3], f[4], f[5], f[6], f[7], f[8], f[9], stn, f[11], f[12],
                       f[13], f[14], f[15], f[16], f[18], f[19], f[20], nbytes)  # fmt: skip
    if mid == ID_BESTVEL:
        if len(body) != _BESTVEL.size:
            return None
        f = _BESTVEL.unpack(body)
        return BestVel(h, f[0], f[1], f[2], f[3], f[4], f[5], f[6], nbytes)
    if mid == ID_PSRDOP:
        if len(body) < _PSRDOP.size:
            return None
        f = _PSRDOP.unpack_from(body)
        nprn = f[6]
        if len(body) != _PSRDOP.size + 4 * nprn:
            return None
        prns = struct.unpack_from(f"<{nprn}I", body, _PSRDOP.size)
        return PsrDop(h, f[0], f[1], f[2], f[3], f[4], f[5], prns, nbytes)
    return None


def encode_body(rec: BestPos | BestVel | PsrDop) -> bytes:
    if isinstance(rec, BestPos):
        return _BESTPOS.pack(rec.sol_status, rec.pos_type, rec.lat_deg, rec.lon_deg, rec.hgt_msl_m,
                             rec.undulation_m, rec.datum_id, rec.lat_sd_m, rec.lon_sd_m, rec.hgt_sd_m,
                             rec.station_id.encode("ascii")[:4], rec.diff_age_s, rec.sol_age_s, rec.num_svs,
                             rec.num_soln_svs, rec.num_soln_l1_svs, rec.num_soln_multi_svs, 0, rec.ext_sol_stat,
                             rec.sig_mask_galbds, rec.sig_mask_gpsglo)  # fmt: skip
    if isinstance(rec, BestVel):
        return _BESTVEL.pack(rec.sol_status, rec.vel_type, rec.latency_s, rec.diff_age_s, rec.hor_spd_mps,
                             rec.trk_gnd_deg, rec.vert_spd_mps, 0.0)  # fmt: skip
    return _PSRDOP.pack(rec.gdop, rec.pdop, rec.hdop, rec.htdop, rec.tdop, rec.cutoff_deg, len(rec.prns)) + \
        struct.pack(f"<{len(rec.prns)}I", *rec.prns)  # fmt: skip


def encode_binary(rec: BestPos | BestVel | PsrDop) -> bytes:
    """A complete binary log frame (header + body + CRC, little-endian)."""
    body = encode_body(rec)
    h = replace(rec.header, message_id=_id_of(rec), message_type=rec.header.message_type & ~0x60)
    data = encode_header(h, len(body)) + body
    return data + struct.pack("<I", crc32(data))


def _id_of(rec: BestPos | BestVel | PsrDop) -> int:
    return ID_BESTPOS if isinstance(rec, BestPos) else ID_BESTVEL if isinstance(rec, BestVel) else ID_PSRDOP


# ------------------------------------------------------------------------------------------------
# ASCII encode/decode (protocols.md 4.7)
# ------------------------------------------------------------------------------------------------


def _f(x: float, nd: int) -> str:
    return f"{x:.{nd}f}"


def encode_ascii(rec: BestPos | BestVel | PsrDop, port_name: str = "COM1") -> bytes:
    """The ASCII form (``#BESTPOSA,...;...*crc\\r\\n``)."""
    h = rec.header
    head = ",".join([LOG_NAMES[_id_of(rec)] + "A", port_name, str(h.sequence), _f(h.idle_time, 1),
                     TIME_STATUS.get(h.time_status, str(h.time_status)), str(h.gps_week), _f(h.gps_ms / 1000.0, 3),
                     f"{h.receiver_status:08x}", "0000", str(h.sw_version)])  # fmt: skip
    if isinstance(rec, BestPos):
        body = [SOL_STATUS.get(rec.sol_status, str(rec.sol_status)), POS_TYPE.get(rec.pos_type, str(rec.pos_type)),
                _f(rec.lat_deg, 11), _f(rec.lon_deg, 11), _f(rec.hgt_msl_m, 4), _f(rec.undulation_m, 4),
                DATUM.get(rec.datum_id, str(rec.datum_id)), _f(rec.lat_sd_m, 4), _f(rec.lon_sd_m, 4),
                _f(rec.hgt_sd_m, 4), f'"{rec.station_id}"', _f(rec.diff_age_s, 3), _f(rec.sol_age_s, 3),
                str(rec.num_svs), str(rec.num_soln_svs), str(rec.num_soln_l1_svs), str(rec.num_soln_multi_svs),
                "00", f"{rec.ext_sol_stat:02x}", f"{rec.sig_mask_galbds:02x}",
                f"{rec.sig_mask_gpsglo:02x}"]  # fmt: skip
    elif isinstance(rec, BestVel):
        body = [SOL_STATUS.get(rec.sol_status, str(rec.sol_status)), POS_TYPE.get(rec.vel_type, str(rec.vel_type)),
                _f(rec.latency_s, 3), _f(rec.diff_age_s, 3), _f(rec.hor_spd_mps, 4), _f(rec.trk_gnd_deg, 6),
                _f(rec.vert_spd_mps, 4), "0.0"]  # fmt: skip
    else:
        body = [_f(rec.gdop, 4), _f(rec.pdop, 4), _f(rec.hdop, 4), _f(rec.htdop, 4), _f(rec.tdop, 4),
                _f(rec.cutoff_deg, 1), str(len(rec.prns)), *(str(p) for p in rec.prns)]  # fmt: skip
    text = (head + ";" + ",".join(body)).encode("ascii")
    return b"#" + text + b"*" + f"{crc32(text):08x}".encode() + b"\r\n"


def _enum(tok: str) -> int:
    tok = tok.strip()
    v = _BY_NAME.get(tok)
    return v if v is not None else int(tok)


def _decode_ascii(text: str, nbytes: int = 0) -> tuple[Header, NovatelRecord | None] | None:
    """``text`` is between ``#`` and ``*``. Returns None if the header is unreadable."""
    head_s, sep, body_s = text.partition(";")
    if not sep:
        return None
    hf = head_s.split(",")
    if len(hf) < 10:
        return None
    name = hf[0].upper()
    if not name.endswith("A"):
        return None
    mid = _ID_BY_NAME.get(name[:-1], -1)
    try:
        ms = round(float(hf[6]) * 1000.0)
        h = Header(mid, 0x20, _PORT_BY_NAME.get(hf[1], 0), int(hf[2]), float(hf[3]),
                   _BY_NAME.get(hf[4], 20) if not hf[4].isdigit() else int(hf[4]), int(hf[5]), ms,
                   int(hf[7], 16), int(hf[9]), ascii=True)  # fmt: skip
    except ValueError:
        return None
    b = body_s.split(",")
    try:
        if mid == ID_BESTPOS and len(b) == 21:
            return h, BestPos(h, _enum(b[0]), _enum(b[1]), float(b[2]), float(b[3]), float(b[4]), float(b[5]),
                              _enum(b[6]), float(b[7]), float(b[8]), float(b[9]), b[10].strip('"'), float(b[11]),
                              float(b[12]), int(b[13]), int(b[14]), int(b[15]), int(b[16]), int(b[18], 16),
                              int(b[19], 16), int(b[20], 16), nbytes)  # fmt: skip
        if mid == ID_BESTVEL and len(b) == 8:
            return h, BestVel(h, _enum(b[0]), _enum(b[1]), float(b[2]), float(b[3]), float(b[4]), float(b[5]),
                              float(b[6]), nbytes)  # fmt: skip
        if mid == ID_PSRDOP and len(b) >= 7:
            n = int(b[6])
            if len(b) != 7 + n:
                return h, None
            return h, PsrDop(h, float(b[0]), float(b[1]), float(b[2]), float(b[3]), float(b[4]), float(b[5]),
                             tuple(int(p) for p in b[7:]), nbytes)  # fmt: skip
    except (ValueError, IndexError):
        return h, None
    return h, None


_ASCII_FULL = re.compile(rb"#([\x20-\x29\x2b-\x7e]{1,1022})\*([0-9a-fA-F]{8})\r?\n?")
_ASCII_PARTIAL = re.compile(rb"#[\x20-\x29\x2b-\x7e]{0,1022}(?:\*[0-9a-fA-F]{0,7})?\Z")
# response text: printable, without the characters that start or end a log (# < * $)
_RESP_FULL = re.compile(rb"<([\x20-\x22\x25-\x29\x2b-\x3b\x3d-\x7e]{0,200})\r?\n")
_RESP_PARTIAL = re.compile(rb"<[\x20-\x22\x25-\x29\x2b-\x3b\x3d-\x7e]{0,200}\r?\Z")
# a command prompt such as [COM1] is consumed silently, it is not garbage
_STARTS = re.compile(rb"\xaa\x44\x12|[#<]|\[[A-Z0-9_]{1,16}\]")


class NovatelParser:
    """Sans-I/O NovAtel stream parser (binary, ASCII and responses mixed). ``feed(bytes) -> list``."""

    __slots__ = ("_buf", "counters")

    def __init__(self) -> None:
        self._buf = bytearray()
        self.counters: dict[str, int] = {
            "frames_ok": 0, "crc_errors": 0, "garbage_bytes": 0, "too_long": 0, "unknown_messages": 0,
            "bad_payloads": 0, "responses": 0,
        }  # fmt: skip

    @property
    def buffered(self) -> int:
        return len(self._buf)

    def feed(self, data: bytes | bytearray | memoryview) -> list[NovatelRecord]:
        buf = self._buf
        buf += data
        out: list[NovatelRecord] = []
        c = self.counters
        pos = 0
        n = len(buf)
        while pos < n:
            m = _STARTS.search(buf, pos)
            if m is None:
                # keep a possible partial sync at the tail
                keep = 2 if buf.endswith(b"\xaa\x44") else 1 if buf.endswith(b"\xaa") else 0
                c["garbage_bytes"] += n - keep - pos
                pos = n - keep
                break
            start = m.start()
            if start > pos:
                c["garbage_bytes"] += start - pos
                pos = start
            lead = buf[pos]
            if lead == 0xAA:
                if n - pos < HEADER_LEN:
                    break
                hlen = buf[pos + 3]
                blen = buf[pos + 8] | (buf[pos + 9] << 8)
                if hlen < HEADER_LEN or blen > MAX_BODY:
                    c["too_long" if blen > MAX_BODY else "garbage_bytes"] += 1
                    if blen > MAX_BODY:
                        c["garbage_bytes"] += 1
                    pos += 1
                    continue
                end = pos + hlen + blen + 4
                if end > n:
                    break
                mv = memoryview(buf)
                crc = mv[end - 4] | (mv[end - 3] << 8) | (mv[end - 2] << 16) | (mv[end - 1] << 24)
                if crc32(mv[pos : end - 4]) != crc:
                    mv.release()
                    c["crc_errors"] += 1
                    c["garbage_bytes"] += 1
                    pos += 1
                    continue
                h = decode_header(mv[pos : pos + HEADER_LEN])
                body = bytes(mv[pos + hlen : end - 4])
                mv.release()
                pos0, pos = pos, end
                c["frames_ok"] += 1
                self._emit(out, h, _decode_body(h, body, end - pos0) if not h.is_response else None, body)
            elif lead == 0x23:  # '#'
                fm = _ASCII_FULL.match(buf, pos)
                if fm is None:
                    if _ASCII_PARTIAL.match(buf, pos):
                        if n - pos > MAX_ASCII:
                            c["too_long"] += 1
                            c["garbage_bytes"] += 1
                            pos += 1
                            continue
                        break
                    c["garbage_bytes"] += 1
                    pos += 1
                    continue
                text = fm.group(1)
                if crc32(text) != int(fm.group(2), 16):
                    c["crc_errors"] += 1
                    c["garbage_bytes"] += 1
                    pos += 1
                    continue
                pos0, pos = pos, fm.end()
                c["frames_ok"] += 1
                dec = _decode_ascii(text.decode("ascii"), pos - pos0)
                if dec is None:
                    c["bad_payloads"] += 1
                    continue
                h, rec = dec
                if h.message_id < 0 and text.split(b";", 1)[-1].strip().upper().startswith(b"OK"):
                    c["responses"] += 1
                    out.append(Response(text.split(b";", 1)[-1].decode("ascii")))
                    continue
                self._emit(out, h, rec, b"")
            elif lead == 0x5B:  # '[' prompt
                pos = m.end()
            else:  # '<' abbreviated response
                rm = _RESP_FULL.match(buf, pos)
                if rm is None:
                    if _RESP_PARTIAL.match(buf, pos):
                        break
                    c["garbage_bytes"] += 1
                    pos += 1
                    continue
                pos = rm.end()
                c["responses"] += 1
                out.append(Response(rm.group(1).decode("ascii").strip()))
        if pos:
            del buf[:pos]
        return out

    def _emit(self, out: list[NovatelRecord], h: Header, rec: NovatelRecord | None, body: bytes) -> None:
        if rec is not None:
            out.append(rec)
        elif h.message_id in LOG_NAMES and not h.is_response:
            self.counters["bad_payloads"] += 1
        else:
            self.counters["unknown_messages"] += 1


# ------------------------------------------------------------------------------------------------
# set-up commands
# ------------------------------------------------------------------------------------------------


def commands(*, pos_period_s: float = 0.05, vel_period_s: float = 0.05, dop: str = "onchanged",
             binary: bool = True, unlog_first: bool = True, port: str = "") -> list[bytes]:
    """Receiver set-up: ``LOG BESTPOSB ONTIME 0.05``, ``LOG BESTVELB ONTIME 0.05``, ``LOG PSRDOPB ONCHANGED``.

    ``dop`` is a trigger (``onchanged``) or a period in seconds (``"1"`` -> ``ONTIME 1``); ``port``
    (e.g. ``COM1``) is placed before the log name when given.
    """
    s = "B" if binary else "A"
    p = f"{port} " if port else ""
    out = [b"UNLOGALL\r\n"] if unlog_first else []
    out.append(f"LOG {p}BESTPOS{s} ONTIME {pos_period_s:g}\r\n".encode())
    out.append(f"LOG {p}BESTVEL{s} ONTIME {vel_period_s:g}\r\n".encode())
    trig = dop.upper() if not _is_number(dop) else f"ONTIME {float(dop):g}"
    out.append(f"LOG {p}PSRDOP{s} {trig}\r\n".encode())
    return out


def _is_number(s: str) -> bool:
    try:
        float(s)
    except ValueError:
        return False
    return True


# ------------------------------------------------------------------------------------------------
# BESTPOS + BESTVEL (+ PSRDOP) -> one solution
# ------------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class NovatelSolution:
    """One epoch: a BESTPOS, the BESTVEL of the same GPS time (None if it never came), latest DOPs."""

    pos: BestPos
    vel: BestVel | None
    hdop: float
    vdop: float


class NovatelFixAssembler:
    """Pairs BESTPOS and BESTVEL by GPS time (in either order), as ArduPilot's NovAtel driver does.

    ``push(record) -> list[NovatelSolution]``. A BESTPOS whose BESTVEL has not come by the time the
    next BESTPOS arrives is released without velocity (``pos_without_vel``); a BESTVEL for which no
    BESTPOS came is dropped (``vel_without_pos``). The latest PSRDOP's HDOP/VDOP go with every epoch.
    """

    __slots__ = ("_pos", "_vel", "counters", "hdop", "vdop")

    def __init__(self) -> None:
        self._pos: BestPos | None = None
        self._vel: BestVel | None = None
        self.hdop = math.nan
        self.vdop = math.nan
        self.counters = {"solutions": 0, "pos_without_vel": 0, "vel_without_pos": 0}

    def push(self, rec: NovatelRecord) -> list[NovatelSolution]:
        out: list[NovatelSolution] = []
        if isinstance(rec, PsrDop):
            self.hdop, self.vdop = rec.hdop, rec.vdop
        elif isinstance(rec, BestPos):
            if self._pos is not None:
                self.counters["pos_without_vel"] += 1
                out.append(self._solution(self._pos, None))
            self._pos = rec
            if self._vel is not None and self._vel.header.gps_time_s == rec.header.gps_time_s:
                out.append(self._solution(rec, self._vel))
                self._pos = self._vel = None
            else:
                if self._vel is not None:
                    self.counters["vel_without_pos"] += 1
                self._vel = None
        elif isinstance(rec, BestVel):
            if self._pos is not None and self._pos.header.gps_time_s == rec.header.gps_time_s:
                out.append(self._solution(self._pos, rec))
                self._pos = None
            else:
                if self._vel is not None:
                    self.counters["vel_without_pos"] += 1
                self._vel = rec
        return out

    def flush(self) -> list[NovatelSolution]:
        if self._pos is None:
            return []
        pos, self._pos = self._pos, None
        self.counters["pos_without_vel"] += 1
        return [self._solution(pos, None)]

    def _solution(self, pos: BestPos, vel: BestVel | None) -> NovatelSolution:
        self.counters["solutions"] += 1
        return NovatelSolution(pos, vel, self.hdop, self.vdop)


def records_bytes(records: Iterable[BestPos | BestVel | PsrDop], *, ascii_form: bool = False) -> bytes:
    """Serialise records (tests, emulator)."""
    return b"".join(encode_ascii(r) if ascii_form else encode_binary(r) for r in records)
