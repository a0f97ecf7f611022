"""Xsens MTi Xbus protocol: sans-I/O framing, MTData2, legacy MTData, configuration messages.

Reference: protocols.md section 3 (framing 3.1, MIDs 3.2, MTData2 3.3, legacy 3.4-3.5) and section 7.

Frame: ``FA BID MID LEN [LEN_EXT(2, BE)] DATA CS``; the 8-bit sum of BID..CS is 0. LEN = 0xFF marks
the extended form (payload >= 255 bytes); the checksum then covers the 0xFF marker and both
extended-length bytes. All fields big-endian.

``XbusParser.feed(data) -> list[message]`` never raises. Messages are frozen dataclasses:
``MtData2`` (MID 0x36), ``MtData`` (legacy 0x32), ``XbusFrame`` (anything else, including acks and
``Error`` 0x42). Counters: ``frames_ok``, ``checksum_errors``, ``garbage_bytes``, ``too_long``,
``unknown_messages``, ``bad_payloads`` (an MTData2 packet running past the payload, a legacy MTData of
a length the configured output mode does not explain).

Frames: what the device sends is in its own coordinates. Vectors (acceleration, rate of turn,
magnetic field) of an upright unit are x forward, y left, z up (``flu``) with the default ENU
coordinate bits, x forward, y right, z down (``frd``) with the NED bits; the orientation is
``q_enu_from_flu`` (default), ``q_ned_from_frd`` or ``q_nwu_from_flu``. ``to_frd`` and
``q_ned_from_frd`` (below) are the one place where they are converted to the estimator's body FRD /
NED convention.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

PREAMBLE = 0xFA
BID_MASTER = 0xFF
EXTENDED = 0xFF
MAX_PAYLOAD = 2048  # larger length fields are absurd for any MTi output: counted as too_long

# --- message ids (protocols.md 3.2) ---
MID_REQ_DID = 0x00
MID_DEVICE_ID = 0x01
MID_SET_PERIOD = 0x04
MID_REQ_CONFIGURATION = 0x0C
MID_CONFIGURATION = 0x0D
MID_GOTO_MEASUREMENT = 0x10
MID_GOTO_MEASUREMENT_ACK = 0x11
MID_REQ_FW_REV = 0x12
MID_SET_BAUDRATE = 0x18
MID_REQ_PRODUCT_CODE = 0x1C
MID_PRODUCT_CODE = 0x1D
MID_GOTO_CONFIG = 0x30
MID_GOTO_CONFIG_ACK = 0x31
MID_MTDATA = 0x32
MID_REQ_DATA = 0x34
MID_MTDATA2 = 0x36
MID_WAKEUP = 0x3E
MID_WAKEUP_ACK = 0x3F
MID_RESET = 0x40
MID_ERROR = 0x42
MID_SET_OUTPUT_CONFIGURATION = 0xC0
MID_SET_OUTPUT_MODE = 0xD0
MID_SET_OUTPUT_SETTINGS = 0xD2
MID_SET_OUTPUT_SKIP_FACTOR = 0xD4

KNOWN_MIDS = frozenset(
    {
        0x00, 0x01, 0x04, 0x05, 0x0C, 0x0D, 0x0E, 0x0F, 0x10, 0x11, 0x12, 0x13, 0x18, 0x19, 0x1C, 0x1D,
        0x1E, 0x1F, 0x30, 0x31, 0x32, 0x34, 0x36, 0x3E, 0x3F, 0x40, 0x41, 0x42, 0x48, 0x49, 0x64, 0x65,
        0xA4, 0xA5, 0xC0, 0xC1, 0xD0, 0xD1, 0xD2, 0xD3, 0xD4, 0xD5, 0xEC, 0xED,
    }
)  # fmt: skip

ERROR_NAMES = {3: "invalid period", 4: "message invalid/not implemented", 30: "timer overflow",
               32: "baud rate out of range", 33: "invalid parameter", 40: "device error"}  # fmt: skip

# --- MTData2 data identifiers (protocols.md 3.3) ---
XDI_TEMPERATURE = 0x0810
XDI_UTC_TIME = 0x1010
XDI_PACKET_COUNTER = 0x1020
XDI_ITOW = 0x1030
XDI_SAMPLE_TIME_FINE = 0x1060
XDI_SAMPLE_TIME_COARSE = 0x1070
XDI_QUATERNION = 0x2010
XDI_ROTATION_MATRIX = 0x2020
XDI_EULER_ANGLES = 0x2030
XDI_BARO_PRESSURE = 0x3010  # uint32, Pa (MTi-7, MTi-100/G-710/600 series; not the MTi-1/2/3)
XDI_DELTA_V = 0x4010
XDI_ACCELERATION = 0x4020
XDI_FREE_ACCELERATION = 0x4030
XDI_ACCELERATION_HR = 0x4040
XDI_RATE_OF_TURN = 0x8020
XDI_DELTA_Q = 0x8030
XDI_RATE_OF_TURN_HR = 0x8040
XDI_MAGNETIC_FIELD = 0xC020
XDI_STATUS_BYTE = 0xE010
XDI_STATUS_WORD = 0xE020

FREQ_EVERY_PACKET = 0xFFFF

PRECISION_FLOAT32 = 0x0
PRECISION_FP1220 = 0x1
PRECISION_FP1632 = 0x2
PRECISION_FLOAT64 = 0x3
COORD_ENU = 0x0
COORD_NED = 0x4
COORD_NWU = 0x8
COORD_NAMES = {COORD_ENU: "enu", COORD_NED: "ned", COORD_NWU: "nwu", 0xC: "enu"}
_PRECISION_SIZE = {PRECISION_FLOAT32: 4, PRECISION_FP1220: 4, PRECISION_FP1632: 6, PRECISION_FLOAT64: 8}

STATUS_ORIENTATION_VALID = 0x2
STATUS_GPS_VALID = 0x4
STATUS_CLIP_MASK = 0x3F00 | 0x1C000

# --- legacy output mode / settings (protocols.md 3.4) ---
MODE_TEMP = 0x0001
MODE_CALIBRATED = 0x0002
MODE_ORIENTATION = 0x0004
MODE_AUXILIARY = 0x0008
MODE_POSITION = 0x0010
MODE_VELOCITY = 0x0020
MODE_STATUS = 0x0800
MODE_RAW_GPS = 0x1000
MODE_RAW = 0x4000
SETTINGS_TIMESTAMP_COUNTER = 0x1
SETTINGS_TIMESTAMP_UTC = 0x2
SETTINGS_ORIENT_QUATERNION = 0x0
SETTINGS_ORIENT_EULER = 0x4
SETTINGS_ORIENT_MATRIX = 0x8
SETTINGS_NO_ACC = 0x10
SETTINGS_NO_GYR = 0x20
SETTINGS_NO_MAG = 0x40
SETTINGS_FORMAT_MASK = 0x300
SETTINGS_NO_AIN1 = 0x400
SETTINGS_NO_AIN2 = 0x800
SETTINGS_NED = 0x80000000
LEGACY_DEFAULT_MODE = MODE_CALIBRATED | MODE_ORIENTATION
LEGACY_DEFAULT_SETTINGS = SETTINGS_TIMESTAMP_COUNTER
LEGACY_PERIOD_CLOCK_HZ = 115200  # SetPeriod unit: 1/115200 s

BAUD_IDS = {921600: 0x80, 460800: 0x00, 230400: 0x01, 115200: 0x02, 76800: 0x03, 57600: 0x04,
            38400: 0x05, 28800: 0x06, 19200: 0x07, 14400: 0x08, 9600: 0x09, 4800: 0x0B,
            2000000: 0x0C, 4000000: 0x0D}  # fmt: skip

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]


# ------------------------------------------------------------------------------------------------
# messages
# ------------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class XbusFrame:
    """One checksum-valid frame that is not a data message (acks, errors, replies, requests)."""

    bid: int
    mid: int
    payload: bytes

    @property
    def error_code(self) -> int | None:
        return self.payload[0] if self.mid == MID_ERROR and self.payload else None


@dataclass(frozen=True, slots=True)
class MtData2:
    """A decoded MTData2 message. Fields the device did not send are None.

    Vectors and the quaternion are as the device sent them, in ``coord`` ("enu" default, "ned",
    "nwu"; see the module docstring); convert with ``to_frd`` / ``q_ned_from_frd``.
    """

    packet_counter: int | None = None
    sample_time_fine: int | None = None  # 10 kHz ticks
    sample_time_coarse: int | None = None  # s
    quaternion_wxyz: Quat | None = None
    euler_deg: Vec3 | None = None  # roll, pitch, yaw
    acc_mps2: Vec3 | None = None
    free_acc_mps2: Vec3 | None = None
    gyro_radps: Vec3 | None = None
    mag_au: Vec3 | None = None
    temperature_c: float | None = None
    status_word: int | None = None
    coord: str = "enu"  # coordinate system of the orientation/vectors (XDI bits 2-3)
    unknown_xdis: tuple[int, ...] = field(default=())
    nbytes: int = field(default=0, compare=False)  # whole frame on the wire (for its transmission time)
    # the unit's own strapdown integration over the output interval (coning/sculling compensated inside it):
    # DeltaQ, the attitude change, and DeltaV, the velocity change, in the sensor frame of ``coord``
    delta_q_wxyz: Quat | None = None
    delta_v_mps: Vec3 | None = None
    baro_pa: int | None = None  # BaroPressure (0x3010), static pressure in Pa, as sent (0 from a unit without one)


@dataclass(frozen=True, slots=True)
class MtData:
    """A decoded legacy MTData message (first-generation MTi), per the output mode/settings."""

    mode: int
    settings: int
    temperature_c: float | None = None
    acc_mps2: Vec3 | None = None
    gyro_radps: Vec3 | None = None
    mag_au: Vec3 | None = None
    quaternion_wxyz: Quat | None = None
    euler_deg: Vec3 | None = None
    matrix: tuple[float, ...] | None = None
    status: int | None = None
    sample_counter: int | None = None
    coord: str = "enu"
    nbytes: int = field(default=0, compare=False)


@dataclass(frozen=True, slots=True)
class LegacyConfiguration:
    """The legacy Configuration reply (MID 0x0D, 118 bytes)."""

    master_id: int
    period: int
    skip_factor: int
    num_devices: int
    device_id: int
    data_length: int
    mode: int
    settings: int

    @property
    def rate_hz(self) -> float:
        return LEGACY_PERIOD_CLOCK_HZ / self.period if self.period else math.nan


XbusMessage = XbusFrame | MtData2 | MtData

_CONFIG_STRUCT = struct.Struct(">IHHHHI8s8s32x32xHIHHI8x")


def parse_configuration(payload: bytes) -> LegacyConfiguration | None:
    """Decode a legacy Configuration payload; None if it is not 118 bytes."""
    if len(payload) != _CONFIG_STRUCT.size:
        return None
    f = _CONFIG_STRUCT.unpack(payload)
    return LegacyConfiguration(f[0], f[1], f[2], f[8], f[9], f[10], f[11], f[12])


def build_configuration(cfg: LegacyConfiguration) -> bytes:
    return _CONFIG_STRUCT.pack(cfg.master_id, cfg.period, cfg.skip_factor, 0, 0, 0, b"", b"",
                               cfg.num_devices, cfg.device_id, cfg.data_length, cfg.mode, cfg.settings)  # fmt: skip


# ------------------------------------------------------------------------------------------------
# framing
# ------------------------------------------------------------------------------------------------


def checksum(body: bytes | bytearray | memoryview) -> int:
    """The CS byte for ``body`` = BID..last data byte: makes the 8-bit sum of BID..CS zero."""
    return (-sum(body)) & 0xFF


def build_frame(mid: int, payload: bytes = b"", bid: int = BID_MASTER) -> bytes:
    """Serialise one Xbus frame (standard or extended length)."""
    n = len(payload)
    if n > 0xFFFF:
        raise ValueError(f"Xbus payload too long: {n} bytes")
    head = bytes((bid, mid, n)) if n < EXTENDED else bytes((bid, mid, EXTENDED, n >> 8, n & 0xFF))
    body = head + payload
    return bytes((PREAMBLE,)) + body + bytes((checksum(body),))


def build_output_configuration(items: Iterable[tuple[int, int]]) -> bytes:
    """SetOutputConfiguration (0xC0) frame from (XDI, frequency Hz or 0xFFFF) pairs."""
    return build_frame(MID_SET_OUTPUT_CONFIGURATION, b"".join(struct.pack(">HH", x, f) for x, f in items))


def parse_output_configuration(payload: bytes) -> list[tuple[int, int]]:
    n = len(payload) // 4
    return [struct.unpack_from(">HH", payload, 4 * i) for i in range(n)]


def legacy_payload_length(mode: int, settings: int) -> int:
    """Payload length of a legacy MTData for an output mode/settings (protocols.md 3.5)."""
    fsize = {0x000: 4, 0x100: 4, 0x200: 6, 0x300: 8}[settings & SETTINGS_FORMAT_MASK]
    n = 0
    if mode & MODE_RAW:
        n += 20
    if mode & MODE_RAW_GPS:
        n += 44
    if mode & MODE_RAW:
        pass  # raw excludes calibrated/orientation/...
    else:
        if mode & MODE_TEMP:
            n += fsize
        if mode & MODE_CALIBRATED:
            n += 3 * fsize * sum(not settings & b for b in (SETTINGS_NO_ACC, SETTINGS_NO_GYR, SETTINGS_NO_MAG))
        if mode & MODE_ORIENTATION:
            n += {0x0: 4, 0x4: 3, 0x8: 9, 0xC: 4}[settings & 0xC] * fsize
        if mode & MODE_AUXILIARY:
            n += 2 * sum(not settings & b for b in (SETTINGS_NO_AIN1, SETTINGS_NO_AIN2))
        if mode & MODE_POSITION:
            n += 3 * fsize
        if mode & MODE_VELOCITY:
            n += 3 * fsize
        if mode & MODE_STATUS:
            n += 1
    if settings & SETTINGS_TIMESTAMP_COUNTER:
        n += 2
    if settings & SETTINGS_TIMESTAMP_UTC:
        n += 12
    return n


# the common legacy configurations, tried when the payload length does not match the configured one
_LEGACY_GUESSES = [
    (m, s)
    for m in (0x0006, 0x0002, 0x0004, 0x0806, 0x0007, 0x0807)
    for s in (0x1, 0x0, 0x80000001, 0x4 | 0x1, 0x8 | 0x1)
]


def _fixed(data: bytes | memoryview, off: int, fmt_bits: int, count: int) -> tuple[tuple[float, ...], int]:
    """``count`` reals at ``off`` in the given precision; returns (values, new offset)."""
    if fmt_bits == PRECISION_FLOAT32:
        return struct.unpack_from(f">{count}f", data, off), off + 4 * count
    if fmt_bits == PRECISION_FLOAT64:
        return struct.unpack_from(f">{count}d", data, off), off + 8 * count
    if fmt_bits == PRECISION_FP1220:
        raw = struct.unpack_from(f">{count}i", data, off)
        return tuple(v / 1048576.0 for v in raw), off + 4 * count
    vals = []
    for k in range(count):  # FP16.32: 4-byte fraction then 2-byte signed integer part
        frac, whole = struct.unpack_from(">Ih", data, off + 6 * k)
        vals.append(((whole << 32) | frac) / 4294967296.0)
    return tuple(vals), off + 6 * count


_U16 = struct.Struct(">H")
_U32 = struct.Struct(">I")
_F3 = struct.Struct(">3f")
_F4 = struct.Struct(">4f")
_D3 = struct.Struct(">3d")
_D4 = struct.Struct(">4d")


def _reals(data: bytes | memoryview, off: int, size: int, prec: int, count: int) -> tuple[float, ...] | None:
    if prec == PRECISION_FLOAT32:
        if size != 4 * count:
            return None
        return (_F3 if count == 3 else _F4).unpack_from(data, off) if count in (3, 4) else \
            struct.unpack_from(f">{count}f", data, off)  # fmt: skip
    if size != _PRECISION_SIZE[prec] * count:
        return None
    if prec == PRECISION_FLOAT64 and count in (3, 4):
        return (_D3 if count == 3 else _D4).unpack_from(data, off)
    return _fixed(data, off, prec, count)[0]


def decode_mtdata2(payload: bytes | memoryview, nbytes: int = 0) -> MtData2 | None:
    """Decode an MTData2 payload; None if a packet's size runs past the payload or is inconsistent."""
    n = len(payload)
    i = 0
    ints: dict[int, int] = {}  # the integer packets by kind (_INT_FMT)
    reals: dict[int, tuple[float, ...]] = {}  # the real-valued packets by kind (_COUNT), any precision
    sw = None
    coord = COORD_ENU
    unknown: list[int] = []
    while i < n:
        if i + 3 > n:
            return None
        xdi = (payload[i] << 8) | payload[i + 1]
        size = payload[i + 2]
        i += 3
        if i + size > n:
            return None
        kind = xdi & 0xFFF0
        if kind in _INT_FMT:
            st = _U16 if _INT_FMT[kind] == "H" else _U32
            if size != st.size:
                return None
            ints[kind] = st.unpack_from(payload, i)[0]
        elif kind in _COUNT:
            v = _reals(payload, i, size, xdi & 0x3, _COUNT[kind])
            if v is None:
                return None
            reals[kind] = v
            if kind in (XDI_QUATERNION, XDI_EULER_ANGLES):
                coord = xdi & 0xC
        elif kind == XDI_STATUS_BYTE and size == 1:
            sw = payload[i] if sw is None else sw
        else:
            unknown.append(xdi)
        i += size
    temp = reals.get(XDI_TEMPERATURE)
    return MtData2(ints.get(XDI_PACKET_COUNTER), ints.get(XDI_SAMPLE_TIME_FINE), ints.get(XDI_SAMPLE_TIME_COARSE),
                   reals.get(XDI_QUATERNION), reals.get(XDI_EULER_ANGLES), reals.get(XDI_ACCELERATION),  # type: ignore[arg-type]
                   reals.get(XDI_FREE_ACCELERATION), reals.get(XDI_RATE_OF_TURN), reals.get(XDI_MAGNETIC_FIELD),  # type: ignore[arg-type]
                   None if temp is None else temp[0], ints.get(XDI_STATUS_WORD, sw), COORD_NAMES[coord],
                   tuple(unknown), nbytes, reals.get(XDI_DELTA_Q), reals.get(XDI_DELTA_V),  # type: ignore[arg-type]
                   ints.get(XDI_BARO_PRESSURE))  # fmt: skip


# --- MTData2 fast path ------------------------------------------------------------------------------
# A configured MTi sends the same packet layout in every frame. The first frame of a layout is decoded
# by ``decode_mtdata2`` and compiled into one struct covering the whole payload (packet headers
# included); later frames of the same length and first header are unpacked in one call, and the
# unpacked headers are compared with the compiled ones, so a different layout of equal length falls
# back to the general decoder. Fixed-point formats always take the general decoder.

_SLOT = {XDI_PACKET_COUNTER: 0, XDI_SAMPLE_TIME_FINE: 1, XDI_SAMPLE_TIME_COARSE: 2, XDI_QUATERNION: 3,
         XDI_EULER_ANGLES: 4, XDI_ACCELERATION: 5, XDI_FREE_ACCELERATION: 6, XDI_RATE_OF_TURN: 7,
         XDI_MAGNETIC_FIELD: 8, XDI_TEMPERATURE: 9, XDI_STATUS_WORD: 10, XDI_DELTA_Q: 11, XDI_DELTA_V: 12,
         XDI_BARO_PRESSURE: 13}  # fmt: skip
_SCALAR_SLOTS = (0, 1, 2, 9, 10, 13)  # the slots of one number (the rest are tuples)
_INT_FMT = {XDI_PACKET_COUNTER: "H", XDI_SAMPLE_TIME_FINE: "I", XDI_SAMPLE_TIME_COARSE: "I", XDI_STATUS_WORD: "I",
            XDI_BARO_PRESSURE: "I"}
_COUNT = {XDI_QUATERNION: 4, XDI_EULER_ANGLES: 3, XDI_ACCELERATION: 3, XDI_FREE_ACCELERATION: 3,
          XDI_RATE_OF_TURN: 3, XDI_MAGNETIC_FIELD: 3, XDI_TEMPERATURE: 1, XDI_DELTA_Q: 4, XDI_DELTA_V: 3}  # fmt: skip


class _Layout:
    __slots__ = ("coord", "fields", "hdr_get", "hdr_vals", "st", "unknown")

    def __init__(self, st: struct.Struct, hdr_idx: list[int], hdr_vals: tuple[int, ...],
                 fields: list[tuple[int, int, int]], coord: str, unknown: tuple[int, ...]) -> None:  # fmt: skip
        import operator

        self.st = st
        self.hdr_get = operator.itemgetter(*hdr_idx)
        self.hdr_vals = hdr_vals if len(hdr_idx) > 1 else hdr_vals[0]
        self.fields = fields
        self.coord = coord
        self.unknown = unknown

    def decode(self, payload: bytes, nbytes: int) -> MtData2 | None:
        v = self.st.unpack(payload)
        if self.hdr_get(v) != self.hdr_vals:
            return None
        args: list[object] = [None] * 14
        for slot, a, b in self.fields:
            args[slot] = v[a] if b == a + 1 and slot in _SCALAR_SLOTS else v[a:b]
        return MtData2(*args[:11], self.coord, self.unknown, nbytes, *args[11:])  # type: ignore[arg-type, call-arg]


def _compile_layout(payload: bytes) -> _Layout | None:
    fmt = [">"]
    hdr_idx: list[int] = []
    hdr_vals: list[int] = []
    fields: list[tuple[int, int, int]] = []
    unknown: list[int] = []
    coord = COORD_ENU
    i = k = 0
    n = len(payload)
    while i < n:
        if i + 3 > n:
            return None
        xdi = (payload[i] << 8) | payload[i + 1]
        size = payload[i + 2]
        kind, prec = xdi & 0xFFF0, xdi & 0x3
        fmt.append("HB")
        hdr_idx += [k, k + 1]
        hdr_vals += [xdi, size]
        k += 2
        if kind in _INT_FMT:
            f = _INT_FMT[kind]
            if size != struct.calcsize(">" + f):
                return None
            fmt.append(f)
            fields.append((_SLOT[kind], k, k + 1))
            k += 1
        elif kind in _COUNT:
            cnt = _COUNT[kind]
            if prec not in (PRECISION_FLOAT32, PRECISION_FLOAT64) or size != cnt * _PRECISION_SIZE[prec]:
                return None
            fmt.append(f"{cnt}{'f' if prec == PRECISION_FLOAT32 else 'd'}")
            fields.append((_SLOT[kind], k, k + cnt))
            k += cnt
            if kind in (XDI_QUATERNION, XDI_EULER_ANGLES):
                coord = xdi & 0xC
        elif kind == XDI_STATUS_BYTE:
            return None
        else:
            fmt.append(f"{size}x")
            unknown.append(xdi)
        i += 3 + size
    if i != n or not fields:
        return None
    return _Layout(struct.Struct("".join(fmt)), hdr_idx, tuple(hdr_vals), fields, COORD_NAMES[coord], tuple(unknown))


_LAYOUTS: dict[tuple[int, bytes], _Layout | None] = {}


def decode_mtdata2_fast(payload: bytes, nbytes: int = 0) -> MtData2 | None:
    """``decode_mtdata2`` with the compiled-layout fast path (same results)."""
    key = (len(payload), payload[:3])
    lay = _LAYOUTS.get(key, False)
    if lay is False:
        if len(_LAYOUTS) > 256:
            _LAYOUTS.clear()
        lay = _LAYOUTS[key] = _compile_layout(payload)
    if lay is not None:
        m = lay.decode(payload, nbytes)  # type: ignore[union-attr]
        if m is not None:
            return m
    return decode_mtdata2(payload, nbytes)


def decode_mtdata(payload: bytes | memoryview, mode: int, settings: int, nbytes: int = 0) -> MtData | None:
    """Decode a legacy MTData payload for ``mode``/``settings``; None if the length does not match."""
    if len(payload) != legacy_payload_length(mode, settings):
        return None
    fmt_bits = (settings & SETTINGS_FORMAT_MASK) >> 8
    off = 0
    if mode & MODE_RAW:
        off += 20
    if mode & MODE_RAW_GPS:
        off += 44
    temp = acc = gyro = mag = quat = euler = matrix = None
    status = counter = None
    if not mode & MODE_RAW:
        if mode & MODE_TEMP:
            v, off = _fixed(payload, off, fmt_bits, 1)
            temp = v[0]
        if mode & MODE_CALIBRATED:
            if not settings & SETTINGS_NO_ACC:
                acc, off = _fixed(payload, off, fmt_bits, 3)
            if not settings & SETTINGS_NO_GYR:
                gyro, off = _fixed(payload, off, fmt_bits, 3)
            if not settings & SETTINGS_NO_MAG:
                mag, off = _fixed(payload, off, fmt_bits, 3)
        if mode & MODE_ORIENTATION:
            o = settings & 0xC
            if o == SETTINGS_ORIENT_EULER:
                euler, off = _fixed(payload, off, fmt_bits, 3)
            elif o == SETTINGS_ORIENT_MATRIX:
                matrix, off = _fixed(payload, off, fmt_bits, 9)
            else:
                quat, off = _fixed(payload, off, fmt_bits, 4)
        if mode & MODE_AUXILIARY:
            off += 2 * sum(not settings & b for b in (SETTINGS_NO_AIN1, SETTINGS_NO_AIN2))
        if mode & MODE_POSITION:
            off += 3 * _PRECISION_SIZE[fmt_bits]
        if mode & MODE_VELOCITY:
            off += 3 * _PRECISION_SIZE[fmt_bits]
        if mode & MODE_STATUS:
            status = payload[off]
            off += 1
    if settings & SETTINGS_TIMESTAMP_COUNTER:
        counter = _U16.unpack_from(payload, off)[0]
        off += 2
    coord = "ned" if settings & SETTINGS_NED else "enu"
    return MtData(mode, settings, temp, acc, gyro, mag, quat, euler, matrix, status, counter, coord, nbytes)  # type: ignore[arg-type]


def build_mtdata2(packets: Sequence[tuple[int, bytes]]) -> bytes:
    """An MTData2 frame from (XDI, already-encoded data) packets."""
    return build_frame(MID_MTDATA2, b"".join(struct.pack(">HB", x, len(d)) + d for x, d in packets))


class XbusParser:
    """Sans-I/O Xbus stream parser. ``feed(bytes) -> list[XbusMessage]``; never raises.

    Resynchronisation: on a checksum error or an absurd length the parser drops only the preamble
    byte and rescans from the next byte, so a valid frame that starts inside a corrupt one is found.
    A frame starts with ``FA FF`` (preamble + master bus id, what an MTi on a serial port sends);
    ``any_bid=True`` accepts any bus id (Xbus Master systems), at the cost of more false starts.
    ``legacy_mode``/``legacy_settings`` decode legacy MTData (set by the driver after configuring the
    device, or learnt from a Configuration reply); a legacy payload of another length is decoded with
    the first common configuration of that length, or counted in ``bad_payloads``.
    """

    __slots__ = ("_buf", "any_bid", "counters", "legacy_mode", "legacy_settings", "max_payload")

    def __init__(self, *, legacy_mode: int = LEGACY_DEFAULT_MODE, legacy_settings: int = LEGACY_DEFAULT_SETTINGS,
                 max_payload: int = MAX_PAYLOAD, any_bid: bool = False) -> None:  # fmt: skip
        self._buf = bytearray()
        self.any_bid = any_bid
        self.legacy_mode = legacy_mode
        self.legacy_settings = legacy_settings
        self.max_payload = max_payload
        self.counters: dict[str, int] = {
            "frames_ok": 0, "checksum_errors": 0, "garbage_bytes": 0, "too_long": 0,
            "unknown_messages": 0, "bad_payloads": 0, "data_messages": 0,
        }  # fmt: skip

    @property
    def buffered(self) -> int:
        return len(self._buf)

    def feed(self, data: bytes | bytearray | memoryview) -> list[XbusMessage]:
        buf = self._buf
        buf += data
        out: list[XbusMessage] = []
        c = self.counters
        pos = 0
        n = len(buf)
        maxp = self.max_payload
        while True:
            start = buf.find(0xFA, pos)
            if start < 0:
                c["garbage_bytes"] += n - pos
                pos = n
                break
            if start > pos:
                c["garbage_bytes"] += start - pos
                pos = start
            if n - pos < 5:
                if n - pos >= 2 and buf[pos + 1] != BID_MASTER and not self.any_bid:
                    c["garbage_bytes"] += 1
                    pos += 1
                    continue
                break
            if buf[pos + 1] != BID_MASTER and not self.any_bid:
                c["garbage_bytes"] += 1
                pos += 1
                continue
            ln = buf[pos + 3]
            if ln == EXTENDED:
                if n - pos < 7:
                    break
                ln = (buf[pos + 4] << 8) | buf[pos + 5]
                hdr = 6
                if ln > maxp:
                    c["too_long"] += 1
                    c["garbage_bytes"] += 1
                    pos += 1
                    continue
            else:
                hdr = 4
            end = pos + hdr + ln + 1
            if end > n:
                break
            if sum(memoryview(buf)[pos + 1 : end]) & 0xFF:
                c["checksum_errors"] += 1
                c["garbage_bytes"] += 1
                pos += 1
                continue
            pos0 = pos
            bid = buf[pos + 1]
            mid = buf[pos + 2]
            payload = bytes(buf[pos + hdr : end - 1])
            c["frames_ok"] += 1
            pos = end
            msg = self._decode(bid, mid, payload, end - pos0)
            if msg is not None:
                out.append(msg)
        if pos:
            del buf[:pos]
        return out

    def _decode(self, bid: int, mid: int, payload: bytes, nbytes: int) -> XbusMessage | None:
        c = self.counters
        if mid == MID_MTDATA2:
            m2 = decode_mtdata2_fast(payload, nbytes)
            if m2 is None:
                c["bad_payloads"] += 1
                return None
            c["data_messages"] += 1
            return m2
        if mid == MID_MTDATA:
            m = decode_mtdata(payload, self.legacy_mode, self.legacy_settings, nbytes)
            if m is None:
                for mode, settings in _LEGACY_GUESSES:
                    if legacy_payload_length(mode, settings) == len(payload):
                        m = decode_mtdata(payload, mode, settings, nbytes)
                        break
            if m is None:
                c["bad_payloads"] += 1
                return None
            c["data_messages"] += 1
            return m
        if mid == MID_CONFIGURATION:
            cfg = parse_configuration(payload)
            if cfg is not None:
                self.legacy_mode, self.legacy_settings = cfg.mode, cfg.settings
        if mid not in KNOWN_MIDS:
            c["unknown_messages"] += 1
        return XbusFrame(bid, mid, payload)


# ------------------------------------------------------------------------------------------------
# frames: device coordinates -> body FRD / NED (the one place)
# ------------------------------------------------------------------------------------------------

_S = math.sqrt(0.5)
Q_NED_FROM_ENU: Quat = (0.0, _S, _S, 0.0)  # 180 deg about (N+E)/sqrt2: swaps x/y, negates z
Q_FLU_FROM_FRD: Quat = (0.0, 1.0, 0.0, 0.0)  # 180 deg about x
Q_NED_FROM_NWU: Quat = (0.0, 1.0, 0.0, 0.0)  # 180 deg about north


def quat_mul(a: Quat, b: Quat) -> Quat:
    """Hamilton product a*b (wxyz)."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def _canon(q: Quat) -> Quat:
    w, x, y, z = q
    nrm = math.sqrt(w * w + x * x + y * y + z * z)
    if not nrm > 0.0 or not math.isfinite(nrm):
        return (math.nan, math.nan, math.nan, math.nan)
    s = (1.0 if w >= 0.0 else -1.0) / nrm
    return (w * s, x * s, y * s, z * s)


def to_frd(v: Vec3, coord: str) -> Vec3:
    """A body vector from the device's sensor axes to body FRD."""
    if coord == "ned":
        return v
    return (v[0], -v[1], -v[2])  # x fwd, y left, z up -> x fwd, y right, z down


def q_ned_from_frd(q_dev: Quat, coord: str) -> Quat:
    """The device orientation as q_ned_from_body_wxyz (scalar first, w >= 0, unit norm)."""
    if coord == "ned":
        return _canon(q_dev)
    if coord == "nwu":  # q_nwu_from_flu
        return _canon(quat_mul(quat_mul(Q_NED_FROM_NWU, q_dev), Q_FLU_FROM_FRD))
    # q_enu_from_flu: Q_NED_FROM_ENU * q * Q_FLU_FROM_FRD, multiplied out (the hot path at 2 kHz)
    w, x, y, z = q_dev
    return _canon((_S * (w + z), _S * (x + y), _S * (x - y), _S * (w - z)))


def q_enu_from_flu(q_ned_from_body: Quat) -> Quat:
    """Inverse of ``q_ned_from_frd`` for the default ENU output (used by the emulator)."""
    # both fixed rotations are 180-degree turns, i.e. their own inverses
    return _canon(quat_mul(quat_mul(Q_NED_FROM_ENU, q_ned_from_body), Q_FLU_FROM_FRD))


def euler_deg_to_q(roll_deg: float, pitch_deg: float, yaw_deg: float) -> Quat:
    """Xsens Euler angles (ZYX, degrees) of the sensor in its global frame -> quaternion wxyz."""
    r, p, y = (math.radians(a) / 2.0 for a in (roll_deg, pitch_deg, yaw_deg))
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)  # fmt: skip


def matrix_to_q(m: Sequence[float]) -> Quat:
    """Row-major 3x3 rotation matrix -> quaternion wxyz (Shepperd's method)."""
    a, b, c, d, e, f, g, h, i = m
    tr = a + e + i
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        return (0.25 * s, (h - f) / s, (c - g) / s, (d - b) / s)
    if a > e and a > i:
        s = math.sqrt(1.0 + a - e - i) * 2
        return ((h - f) / s, 0.25 * s, (b + d) / s, (c + g) / s)
    if e > i:
        s = math.sqrt(1.0 + e - a - i) * 2
        return ((c - g) / s, (b + d) / s, 0.25 * s, (f + h) / s)
    s = math.sqrt(1.0 + i - a - e) * 2
    return ((d - b) / s, (c + g) / s, (f + h) / s, 0.25 * s)
