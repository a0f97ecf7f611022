"""Xsens MTi emulator: simulated ImuSample/AttitudeSample -> the Xbus byte stream of an MTi.

Two generations:

- ``"mk4"`` (MTi-1/10/100/600 series): MTData2 (0x36) with the items of the last
  SetOutputConfiguration (default: PacketCounter, SampleTimeFine, Quaternion, Acceleration,
  RateOfTurn, StatusWord at the sample rate), each at its configured frequency, in the precision
  (float32, fixed 12.20, fixed 16.32, float64) and coordinate system (ENU, NED, NWU) of its XDI.
  DeltaQ / DeltaV are the unit's strapdown integration between consecutive samples (``_increments``:
  the samples interpolated linearly, ``SDI_SUBSTEPS`` exact sub-steps), not our accumulator's formulas.
- ``"legacy"`` (first-generation MTi, the paper's unit): MTData (0x32) per SetOutputMode /
  SetOutputSettings (default calibrated data + quaternion + sample counter); SetOutputConfiguration
  is answered with Error 0x42 code 4 (not implemented), as such a unit does.

Commands answered as the device does: GoToConfig -> 0x31 (streaming stops), GoToMeasurement ->
0x11 (streaming resumes), SetOutputConfiguration -> 0xC1 echoing the configuration, SetPeriod /
SetOutputMode / SetOutputSettings / SetOutputSkipFactor -> MID+1, ReqDID -> DeviceID,
ReqConfiguration -> Configuration (118 bytes), ReqProductCode, ReqFWRev, Reset -> ack then WakeUp,
unknown MIDs -> Error 4. A real MTi powers up into measurement with its stored configuration, so
the emulator streams from the start; ``respond=False`` ignores every command.

Body FRD -> sensor axes (x fwd, y left, z up) and q_ned_from_body -> the XDI's frame: the inverse of
``companion.drivers.xbus.to_frd`` / ``q_ned_from_frd``, done here independently of them.
"""

from __future__ import annotations

import itertools
import math
import struct
from collections.abc import Iterable, Iterator, Sequence

from estimator.types import AttitudeSample, BaroSample, ImuSample
from sitl.emulators.pty import PtyEmulator

PRE, BID = 0xFA, 0xFF
_S = math.sqrt(0.5)
DEFAULT_ITEMS = [(0x1020, 0xFFFF), (0x1060, 0xFFFF), (0x2010, 0xFFFF), (0x4020, 0xFFFF), (0x8020, 0xFFFF),
                 (0xE020, 0xFFFF)]  # fmt: skip
GRAVITY_MPS2 = 9.80665
SDI_SUBSTEPS = 32  # sub-steps of the emulated strapdown integration per output interval (3.2 kHz at 100 Hz;
# divided among the internal intervals when the samples are given at the unit's internal rate, sdi_factor)


def _isa_pressure_pa(alt_m: float) -> float:
    """ICAO standard atmosphere below 11 km: the static pressure at a pressure altitude (written here, not
    taken from the estimator, so that the emulator checks the service's formula instead of sharing it)."""
    return float(101325.0 * (1.0 - 2.25577e-5 * alt_m) ** 5.25588)


def frame(mid: int, payload: bytes = b"") -> bytes:
    """Xbus frame; extended length for payloads of 255 bytes or more."""
    n = len(payload)
    head = bytes((BID, mid, n)) if n < 255 else bytes((BID, mid, 0xFF, n >> 8, n & 0xFF))
    body = head + payload
    return bytes((PRE,)) + body + bytes(((256 - sum(body) % 256) % 256,))


def _qmul(a: Sequence[float], b: Sequence[float]) -> tuple[float, float, float, float]:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw)  # fmt: skip


def _rotvec_quat(v: Sequence[float]) -> tuple[float, float, float, float]:
    ang = math.sqrt(sum(c * c for c in v))
    if ang < 1e-12:
        return (1.0, 0.5 * v[0], 0.5 * v[1], 0.5 * v[2])
    k = math.sin(0.5 * ang) / ang
    return (math.cos(0.5 * ang), k * v[0], k * v[1], k * v[2])


def _rotate(q: Sequence[float], v: Sequence[float]) -> tuple[float, float, float]:
    """R(q) v for a unit quaternion (q ⊗ [0, v] ⊗ q*)."""
    w, x, y, z = q
    r = _qmul(_qmul((w, x, y, z), (0.0, v[0], v[1], v[2])), (w, -x, -y, -z))
    return (r[1], r[2], r[3])


def device_quaternion(q_ned_from_frd: Sequence[float], coord: int) -> tuple[float, float, float, float]:
    """q in the XDI's frame: ENU (q_enu_from_flu), NED (q_ned_from_frd) or NWU (q_nwu_from_flu)."""
    q = tuple(float(x) for x in q_ned_from_frd)
    if coord == 0x4:
        return q[0], q[1], q[2], q[3]
    flu_from_frd = (0.0, 1.0, 0.0, 0.0)
    glob = (0.0, _S, _S, 0.0) if coord in (0x0, 0xC) else (0.0, 1.0, 0.0, 0.0)  # enu_from_ned / nwu_from_ned
    return _qmul(_qmul(glob, q), flu_from_frd)


def device_vector(v_frd: Iterable[float], coord: int) -> tuple[float, float, float]:
    x, y, z = (float(a) for a in v_frd)
    return (x, y, z) if coord == 0x4 else (x, -y, -z)


def encode_reals(vals: Sequence[float], precision: int) -> bytes:
    if precision == 0:
        return struct.pack(f">{len(vals)}f", *vals)
    if precision == 3:
        return struct.pack(f">{len(vals)}d", *vals)
    if precision == 1:
        return struct.pack(f">{len(vals)}i", *(round(v * (1 << 20)) for v in vals))
    out = b""
    for v in vals:
        raw = round(v * (1 << 32))
        out += struct.pack(">Ih", raw & 0xFFFFFFFF, raw >> 32)
    return out


class MtiEmulator(PtyEmulator):
    """An MTi on a pty (see the module docstring)."""

    name = "mti"

    def __init__(self, imu: Sequence[ImuSample], ahrs: Sequence[AttitudeSample] | None = None, *,
                 generation: str = "mk4", stf0: int = 12_345_678, counter0: int = 65_000,
                 status_word: int = 0x3 | 0x18, sdi_factor: int = 1, baro: Sequence[BaroSample] | None = None,
                 has_baro: bool = True, **kw: object) -> None:  # fmt: skip
        if generation not in ("mk4", "legacy"):
            raise ValueError(f"generation must be 'mk4' or 'legacy', not {generation!r}")
        if sdi_factor < 1:
            raise ValueError(f"sdi_factor must be >= 1, not {sdi_factor!r}")
        # ``imu`` at the unit's internal rate, ``sdi_factor`` samples per output: every sdi_factor-th sample
        # is sent (its rates instantaneous, as a unit's decimated output is), DeltaQ / DeltaV cover all of them
        self.sdi_factor = int(sdi_factor)
        self.internal = list(imu)
        self.imu = self.internal[::self.sdi_factor]
        self.ahrs = list(ahrs) if ahrs is not None else []
        # BaroPressure (0x3010) when configured: the latest of ``baro`` (ISA pressure of its altitude), as an
        # MTi-7/100/600 sends it; ``has_baro=False`` is an MTi-1/2/3, which refuses a configuration asking for it
        self.baro = list(baro) if baro is not None else []
        self.has_baro = has_baro
        self.generation = generation
        self.stf0 = stf0
        self.counter0 = counter0
        self.status_word = status_word
        self.items: list[tuple[int, int]] = list(DEFAULT_ITEMS)
        self.mode = 0x0006
        self.settings = 0x00000001
        self.period = 1152  # 100 Hz in 1/115200 s
        self.skip_factor = 0
        self.config_state_entries = 0
        self.commands: list[int] = []
        self._rxbuf = bytearray()
        self.rate_hz = self._rate()
        super().__init__(**kw)  # type: ignore[arg-type]

    def _rate(self) -> float:
        if len(self.imu) < 2:
            return 100.0
        return 1e6 * (len(self.imu) - 1) / (self.imu[-1].t_us - self.imu[0].t_us)

    # --- output -----------------------------------------------------------------------------------

    def frames(self) -> Iterator[tuple[int, bytes]]:
        ahrs = self.ahrs
        j = 0
        q = (1.0, 0.0, 0.0, 0.0)
        t_first = self.imu[0].t_us if self.imu else 0
        baro = self.baro
        b = 0
        press_pa: int | None = None
        for k, s in enumerate(self.imu):
            while j < len(ahrs) and ahrs[j].t_us <= s.t_us:
                q = tuple(float(x) for x in ahrs[j].q_ned_from_body_wxyz)  # type: ignore[assignment]
                j += 1
            while b < len(baro) and baro[b].t_us <= s.t_us:
                press_pa = round(_isa_pressure_pa(baro[b].alt_m))
                b += 1
            stf = (self.stf0 + (s.t_us - t_first) // 100) & 0xFFFFFFFF
            counter = (self.counter0 + k) & 0xFFFF
            if self.generation == "mk4":
                yield s.t_us, self._mtdata2(k, counter, stf, s, q, press_pa)
            else:
                yield s.t_us, self._mtdata(counter, s, q)

    def _output_increments(self, k: int) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """DeltaQ / DeltaV of output sample k: its internal intervals composed (q ⊗ dq, dv + C(q) dv_i); the
        first sample's, which has none before it, held over one output period."""
        n = self.sdi_factor
        if k == 0:
            return self._increments(None, self.imu[0])
        q: tuple[float, ...] = (1.0, 0.0, 0.0, 0.0)
        dv = (0.0, 0.0, 0.0)
        sub = self.internal[n * (k - 1): n * k + 1]
        for a, b in itertools.pairwise(sub):
            dq_i, dv_i = self._increments(a, b)
            r = _rotate(q, dv_i)
            dv = (dv[0] + r[0], dv[1] + r[1], dv[2] + r[2])
            q = _qmul(q, dq_i)
        return q, dv

    def _increments(self, prev: ImuSample | None, s: ImuSample) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """DeltaQ / DeltaV (body FRD) over the interval ending at ``s``, as the unit's strapdown integration
        makes them: rate and specific force interpolated linearly between the samples, integrated in
        ``SDI_SUBSTEPS`` sub-steps (exact rotation per sub-step; dv in the interval's start frame)."""
        if prev is None:
            prev, h_s = s, 1.0 / self.rate_hz
        else:
            h_s = (s.t_us - prev.t_us) * 1e-6
        w0, w1 = [float(v) for v in prev.gyro_body_radps], [float(v) for v in s.gyro_body_radps]
        f0, f1 = [float(v) for v in prev.acc_body_mps2], [float(v) for v in s.acc_body_mps2]
        n = max(2, SDI_SUBSTEPS // self.sdi_factor)  # samples given at the internal rate need fewer
        h = h_s / n
        q = (1.0, 0.0, 0.0, 0.0)
        dv = [0.0, 0.0, 0.0]
        for i in range(n):
            u = (i + 0.5) / n
            w = [a + (b - a) * u for a, b in zip(w0, w1, strict=True)]
            f = [a + (b - a) * u for a, b in zip(f0, f1, strict=True)]
            half = _rotvec_quat([0.5 * h * c for c in w])
            rf = _rotate(_qmul(q, half), f)  # the specific force at the sub-step's middle, in the start frame
            dv = [d + h * c for d, c in zip(dv, rf, strict=True)]
            q = _qmul(q, _rotvec_quat([h * c for c in w]))
        return q, tuple(dv)

    def _mtdata2(self, k: int, counter: int, stf: int, s: ImuSample, q: Sequence[float],
                 press_pa: int | None = None) -> bytes:
        out = bytearray()
        inc: tuple[tuple[float, ...], tuple[float, ...]] | None = None
        for xdi, freq in self.items:
            if freq not in (0, 0xFFFF) and freq < self.rate_hz:
                div = max(1, round(self.rate_hz / freq))
                if k % div:
                    continue
            kind, prec, coord = xdi & 0xFFF0, xdi & 0x3, xdi & 0xC
            if kind == 0x1020:
                data = struct.pack(">H", counter)
            elif kind == 0x1060:
                data = struct.pack(">I", stf)
            elif kind == 0x1070:
                data = struct.pack(">I", stf // 10000)
            elif kind == 0x2010:
                data = encode_reals(device_quaternion(q, coord), prec)
            elif kind == 0x2030:
                data = encode_reals(_euler_deg(device_quaternion(q, coord)), prec)
            elif kind == 0x4020:
                data = encode_reals(device_vector(s.acc_body_mps2, coord), prec)
            elif kind == 0x4030:  # free acceleration: acc in the global frame minus gravity
                data = encode_reals(self._free_acc(s, q, coord), prec)
            elif kind == 0x8020:
                data = encode_reals(device_vector(s.gyro_body_radps, coord), prec)
            elif kind in (0x8030, 0x4010):  # DeltaQ, DeltaV
                inc = inc or self._output_increments(k)
                dq, dv = inc
                data = encode_reals((dq[0], *device_vector(dq[1:], coord)) if kind == 0x8030 else
                                    device_vector(dv, coord), prec)  # fmt: skip
            elif kind == 0xC020:
                data = encode_reals((0.4, 0.05, -0.8), prec)
            elif kind == 0x0810:
                data = encode_reals((25.0,), prec)
            elif kind == 0xE020:
                data = struct.pack(">I", self.status_word)
            elif kind == 0x3010:
                if press_pa is None:  # no barometer reading yet
                    continue
                data = struct.pack(">I", press_pa)
            else:
                continue
            out += struct.pack(">HB", xdi, len(data)) + data
        return frame(0x36, bytes(out))

    @staticmethod
    def _free_acc(s: ImuSample, q: Sequence[float], coord: int) -> tuple[float, float, float]:
        w, x, y, z = q
        a = [float(v) for v in s.acc_body_mps2]
        r = [[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
             [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
             [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]]  # fmt: skip
        n, e, d = (sum(r[i][k] * a[k] for k in range(3)) for i in range(3))
        d += GRAVITY_MPS2
        if coord == 0x4:
            return (n, e, d)
        return (e, n, -d) if coord in (0x0, 0xC) else (n, -e, -d)

    def _mtdata(self, counter: int, s: ImuSample, q: Sequence[float]) -> bytes:
        mode, st = self.mode, self.settings
        out = bytearray()
        if mode & 0x0001:
            out += struct.pack(">f", 25.0)
        ned = 0x4 if st & 0x80000000 else 0x0
        if mode & 0x0002:
            if not st & 0x10:
                out += struct.pack(">3f", *device_vector(s.acc_body_mps2, ned))
            if not st & 0x20:
                out += struct.pack(">3f", *device_vector(s.gyro_body_radps, ned))
            if not st & 0x40:
                out += struct.pack(">3f", 0.4, 0.05, -0.8)
        if mode & 0x0004:
            qd = device_quaternion(q, ned)
            o = st & 0xC
            if o == 0x4:
                out += struct.pack(">3f", *_euler_deg(qd))
            elif o == 0x8:
                out += struct.pack(">9f", *_matrix(qd))
            else:
                out += struct.pack(">4f", *qd)
        if mode & 0x0800:
            out += bytes((0x01,))
        if st & 0x1:
            out += struct.pack(">H", counter)
        return frame(0x32, bytes(out))

    # --- commands ---------------------------------------------------------------------------------

    def on_unplug(self) -> None:
        self._rxbuf.clear()

    def on_replug(self) -> None:
        self.streaming = True  # powers up into measurement with the stored configuration

    def on_rx(self, data: bytes) -> bytes:
        buf = self._rxbuf
        buf += data
        replies = bytearray()
        while True:
            i = buf.find(bytes((PRE,)))
            if i < 0:
                buf.clear()
                break
            del buf[:i]
            if len(buf) < 5:
                break
            n, hdr = buf[3], 4
            if n == 0xFF:
                if len(buf) < 7:
                    break
                n, hdr = (buf[4] << 8) | buf[5], 6
            end = hdr + n + 1
            if len(buf) < end:
                break
            if sum(buf[1:end]) % 256:
                del buf[:1]
                continue
            mid, payload = buf[2], bytes(buf[hdr : end - 1])
            del buf[:end]
            self.commands.append(mid)
            replies += self._command(mid, payload)
        return bytes(replies)

    def _command(self, mid: int, payload: bytes) -> bytes:
        if mid == 0x30:
            self.streaming = False
            self.config_state_entries += 1
            return frame(0x31)
        if mid == 0x10:
            self.streaming = True
            return frame(0x11)
        if mid == 0x3F:  # WakeUpAck
            return b""
        if mid == 0x40:
            self.streaming = True
            return frame(0x41) + frame(0x3E)
        if mid == 0x00:
            return frame(0x01, struct.pack(">I", 0x00500123 if self.generation == "legacy" else 0x01700123))
        if mid == 0x1C:
            return frame(0x1D, b"MTi-28A53G35" if self.generation == "legacy" else b"MTi-G-710-2A8G4")
        if mid == 0x12:
            return frame(0x13, bytes((2, 8, 1)) if self.generation == "legacy" else bytes((1, 8, 2)))
        if mid == 0xC0:
            if self.generation == "legacy":
                return frame(0x42, bytes((4,)))
            if payload:
                items = [struct.unpack_from(">HH", payload, 4 * i) for i in range(len(payload) // 4)]
                if not self.has_baro and any(x & 0xFFF0 == 0x3010 for x, _ in items):
                    return frame(0x42, bytes((0x20,)))  # an output this unit does not have: the whole set refused
                self.items = [(x, f) for x, f in items if x != 0]
            return frame(0xC1, struct.pack(f">{2 * len(self.items)}H", *(v for it in self.items for v in it)))
        if self.generation == "legacy" or mid in (0x04, 0x0C):
            if mid == 0x04:
                if len(payload) == 2:
                    self.period = struct.unpack(">H", payload)[0]
                    self.rate_hz = 115200.0 / self.period
                return frame(0x05, struct.pack(">H", self.period) if not payload else b"")
            if mid == 0xD0:
                if len(payload) == 2:
                    self.mode = struct.unpack(">H", payload)[0]
                return frame(0xD1, struct.pack(">H", self.mode) if not payload else b"")
            if mid == 0xD2:
                if len(payload) == 4:
                    self.settings = struct.unpack(">I", payload)[0]
                return frame(0xD3, struct.pack(">I", self.settings) if not payload else b"")
            if mid == 0xD4:
                if len(payload) == 2:
                    self.skip_factor = struct.unpack(">H", payload)[0]
                return frame(0xD5)
            if mid == 0x0C:
                length = len(self._mtdata(0, _ZERO_IMU, (1.0, 0.0, 0.0, 0.0))) - 5
                cfg = struct.pack(">IHHHHI8s8s32x32xHIHHI8x", 0x00500123, self.period, self.skip_factor,
                                  0, 0, 0, b"20260101", b"12000000", 1, 0x00500123, length, self.mode,
                                  self.settings)  # fmt: skip
                return frame(0x0D, cfg)
        return frame(0x42, bytes((4,)))


class _ZeroImu:
    t_us = 0
    acc_body_mps2 = (0.0, 0.0, 0.0)
    gyro_body_radps = (0.0, 0.0, 0.0)


_ZERO_IMU: ImuSample = _ZeroImu()  # type: ignore[assignment]


def _euler_deg(q: Sequence[float]) -> tuple[float, float, float]:
    w, x, y, z = q
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return (math.degrees(roll), math.degrees(pitch), math.degrees(yaw))


def _matrix(q: Sequence[float]) -> tuple[float, ...]:
    w, x, y, z = q
    return (1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y))  # fmt: skip
