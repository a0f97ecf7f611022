"""Xbus framing, MTData2, legacy MTData and frame conversions against hand-built byte strings."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest

from companion.drivers import xbus


def hand_frame(mid: int, payload: bytes) -> bytes:
    """Built from protocols.md 3.1 by hand: FA FF MID LEN [LEN_EXT] DATA CS (sum BID..CS == 0 mod 256)."""
    if len(payload) < 255:
        head = bytes([0xFF, mid, len(payload)])
    else:
        head = bytes([0xFF, mid, 0xFF, len(payload) // 256, len(payload) % 256])
    total = 0
    for b in head + payload:
        total += b
    cs = (256 - total % 256) % 256
    return b"\xfa" + head + payload + bytes([cs])


# the worked MTData2 example of protocols.md 3.3, as printed there
EXAMPLE_MTDATA2 = bytes.fromhex(
    "FAFF3644"
    "102002" "04D2"
    "106004" "000186A0"
    "201010" "3F800000" + "00" * 12 +
    "40200C" "00000000" "00000000" "411CF5C3"
    "80200C" + "00" * 12 +
    "E02004" "00000003"
    "B1"
)  # fmt: skip


class TestFraming:
    """Frames are recognised, checksums verified and garbage counted."""

    @pytest.mark.parametrize(
        ("mid", "hex_frame"),
        [(0x30, "FAFF3000D1"), (0x10, "FAFF1000F1"), (0x00, "FAFF000001"), (0x40, "FAFF4000C1")],
    )
    def test_worked_command_frames(self, mid: int, hex_frame: str) -> None:
        """The worked frames of the reference are what build_frame produces and what the parser reads."""
        # GIVEN the reference bytes WHEN built and parsed THEN they agree
        assert xbus.build_frame(mid).hex().upper() == hex_frame
        msgs = xbus.XbusParser().feed(bytes.fromhex(hex_frame))
        assert msgs == [xbus.XbusFrame(0xFF, mid, b"")]

    def test_output_configuration_example(self) -> None:
        """SetOutputConfiguration of the reference example is byte-identical."""
        ref = "FAFFC0181020FFFF1060FFFF2010006440200064802000 64E020FFFF33".replace(" ", "")
        items = [(0x1020, 0xFFFF), (0x1060, 0xFFFF), (0x2010, 100), (0x4020, 100), (0x8020, 100), (0xE020, 0xFFFF)]
        assert xbus.build_output_configuration(items).hex().upper() == ref
        assert xbus.parse_output_configuration(bytes.fromhex(ref)[4:-1]) == items

    def test_example_mtdata2(self) -> None:
        """The 73-byte MTData2 example decodes to counter 1234, STF 100000, identity, acc (0,0,9.81), status 3."""
        assert len(EXAMPLE_MTDATA2) == 73
        (m,) = xbus.XbusParser().feed(EXAMPLE_MTDATA2)
        assert isinstance(m, xbus.MtData2)
        assert m.packet_counter == 1234 and m.sample_time_fine == 100000
        assert m.quaternion_wxyz == (1.0, 0.0, 0.0, 0.0)
        assert m.acc_mps2 == pytest.approx((0.0, 0.0, 9.81), abs=1e-6)
        assert m.gyro_radps == (0.0, 0.0, 0.0)
        assert m.status_word == 3 and m.coord == "enu"

    @pytest.mark.parametrize("n", [0, 1, 254, 255, 256, 600, 2048])
    def test_extended_length_frames(self, n: int) -> None:
        """Payloads of 255 bytes and more use LEN=0xFF + 2-byte length, and the checksum covers them."""
        payload = bytes((7 * i + 3) % 256 for i in range(n))
        ref = hand_frame(0x1D, payload)
        assert len(ref) == n + (7 if n >= 255 else 5)
        assert xbus.build_frame(0x1D, payload) == ref
        p = xbus.XbusParser()
        assert p.feed(b"\x00\x11" + ref + b"\xfa") == [xbus.XbusFrame(0xFF, 0x1D, payload)]
        assert p.counters["frames_ok"] == 1 and p.counters["checksum_errors"] == 0
        assert p.counters["garbage_bytes"] == 2

    def test_extended_mtdata2_with_many_packets(self) -> None:
        """An MTData2 longer than 254 bytes (extended length) is decoded, unknown XDIs skipped by size."""
        pkts = b"".join(struct.pack(">HB", 0x7777, 60) + bytes(60) for _ in range(5))
        pkts += struct.pack(">HBH", 0x1020, 2, 42)
        (m,) = xbus.XbusParser().feed(hand_frame(0x36, pkts))
        assert isinstance(m, xbus.MtData2)
        assert m.packet_counter == 42 and m.unknown_xdis == (0x7777,) * 5

    def test_byte_by_byte_feed(self) -> None:
        """A frame fed one byte at a time comes out once, at its last byte."""
        p = xbus.XbusParser()
        out = []
        for i in range(len(EXAMPLE_MTDATA2)):
            got = p.feed(EXAMPLE_MTDATA2[i : i + 1])
            assert (len(got) == 1) == (i == len(EXAMPLE_MTDATA2) - 1)
            out += got
        assert p.buffered == 0

    def test_bad_checksum_resyncs_inside_frame(self) -> None:
        """A corrupt frame is counted and a valid frame starting inside it is still found."""
        good = hand_frame(0x31, b"")
        bad = bytearray(hand_frame(0x0D, good + bytes(5)))
        bad[-1] ^= 0xFF
        p = xbus.XbusParser()
        msgs = p.feed(bytes(bad) + good)
        assert msgs == [xbus.XbusFrame(0xFF, 0x31, b"")] * 2
        assert p.counters["checksum_errors"] == 1

    def test_absurd_length_is_skipped(self) -> None:
        """An extended length above MAX_PAYLOAD is counted as too_long; the next frame is read at once."""
        p = xbus.XbusParser()
        msgs = p.feed(b"\xfa\xff\x36\xff\xff\xf0" + hand_frame(0x11, b""))
        assert msgs == [xbus.XbusFrame(0xFF, 0x11, b"")]
        assert p.counters["too_long"] == 1

    def test_unknown_mid_counted_and_returned(self) -> None:
        """An unknown MID is a valid frame: returned as XbusFrame and counted."""
        p = xbus.XbusParser()
        assert p.feed(hand_frame(0x99, b"\x01")) == [xbus.XbusFrame(0xFF, 0x99, b"\x01")]
        assert p.counters["unknown_messages"] == 1

    def test_error_message(self) -> None:
        """Error 0x42 carries its code."""
        (m,) = xbus.XbusParser().feed(hand_frame(0x42, b"\x04"))
        assert isinstance(m, xbus.XbusFrame) and m.error_code == 4

    def test_mtdata2_packet_overrun_counted(self) -> None:
        """A packet whose size runs past the payload makes the message a bad payload, not a crash."""
        p = xbus.XbusParser()
        assert p.feed(hand_frame(0x36, struct.pack(">HB", 0x4020, 12) + bytes(6))) == []
        assert p.counters["bad_payloads"] == 1


class TestPrecisions:
    """Every float format of the XDI precision bits decodes to the same values."""

    VALUES = (0.5, -1.25, 9.80665)

    @staticmethod
    def _encode(vals: tuple[float, ...], prec: int) -> bytes:
        if prec == 0:
            return struct.pack(">3f", *vals)
        if prec == 3:
            return struct.pack(">3d", *vals)
        if prec == 1:
            return b"".join(struct.pack(">i", round(v * 2**20)) for v in vals)
        out = b""
        for v in vals:  # 16.32: 32-bit fraction word then 16-bit signed integer word
            raw = round(v * 2**32)
            out += struct.pack(">I", raw % 2**32) + struct.pack(">h", math.floor(raw / 2**32))
        return out

    @pytest.mark.parametrize(("prec", "tol"), [(0, 1e-6), (1, 2e-6), (2, 1e-9), (3, 1e-15)])
    def test_acceleration_formats(self, prec: int, tol: float) -> None:
        """Acceleration in float32 / FP12.20 / FP16.32 / float64."""
        data = self._encode(self.VALUES, prec)
        payload = struct.pack(">HB", 0x4020 | prec, len(data)) + data
        (m,) = xbus.XbusParser().feed(hand_frame(0x36, payload))
        assert isinstance(m, xbus.MtData2)
        assert m.acc_mps2 == pytest.approx(self.VALUES, abs=tol)

    def test_float64_quaternion_ned(self) -> None:
        """0x2017 = quaternion, NED, float64 (32 bytes)."""
        q = (0.5, 0.5, -0.5, 0.5)
        payload = struct.pack(">HB4d", 0x2017, 32, *q)
        (m,) = xbus.XbusParser().feed(hand_frame(0x36, payload))
        assert isinstance(m, xbus.MtData2)
        assert m.quaternion_wxyz == q and m.coord == "ned"


    @pytest.mark.parametrize("prec", [0, 3])
    def test_delta_q_and_delta_v(self, prec: int) -> None:
        """DeltaQ (0x8030) and DeltaV (0x4010), float32 and float64, by the general decoder and the
        compiled-layout fast path alike (the second frame of a layout takes the fast path)."""
        dq, dv = (0.9999995, 0.0005, -0.0003, 0.0008), (0.002, -0.001, -0.0981)
        f = ">4f" if prec == 0 else ">4d"
        g = ">3f" if prec == 0 else ">3d"
        payload = (struct.pack(">HBH", 0x1020, 2, 7) + struct.pack(">HB", 0x8030 | prec, struct.calcsize(f)) +
                   struct.pack(f, *dq) + struct.pack(">HB", 0x4010 | prec, struct.calcsize(g)) + struct.pack(g, *dv))
        tol = 1e-7 if prec == 0 else 0.0
        for m in (xbus.decode_mtdata2(payload), xbus.decode_mtdata2_fast(payload), xbus.decode_mtdata2_fast(payload)):
            assert m is not None and m.packet_counter == 7
            assert m.delta_q_wxyz == pytest.approx(dq, abs=tol) and m.delta_v_mps == pytest.approx(dv, abs=tol)
            assert m.acc_mps2 is None and m.gyro_radps is None and m.unknown_xdis == ()


class TestLegacy:
    """Legacy MTData (first-generation MTi) decoding per output mode/settings."""

    def test_calibrated_quaternion_counter_54_bytes(self) -> None:
        """Mode 0x0006, settings 0x1: acc, gyr, mag, quaternion, counter = 54 bytes, frame 59 bytes."""
        acc, gyr, mag, q = (0.1, 0.2, 9.7), (0.01, 0.02, 0.03), (0.3, 0.0, -0.5), (1.0, 0.0, 0.0, 0.0)
        payload = struct.pack(">3f3f3f4fH", *acc, *gyr, *mag, *q, 777)
        frame = hand_frame(0x32, payload)
        assert len(payload) == 54 and len(frame) == 59
        assert xbus.legacy_payload_length(0x0006, 0x1) == 54
        (m,) = xbus.XbusParser().feed(frame)
        assert isinstance(m, xbus.MtData)
        assert m.acc_mps2 == pytest.approx(acc) and m.gyro_radps == pytest.approx(gyr)
        assert m.quaternion_wxyz == q and m.sample_counter == 777

    def test_euler_temperature_status(self) -> None:
        """Mode temp+calibrated(no mag)+orientation+status, Euler, counter."""
        mode, settings = 0x0001 | 0x0002 | 0x0004 | 0x0800, 0x1 | 0x4 | 0x40
        payload = struct.pack(">f3f3f3fBH", 31.5, 0, 0, 9.8, 0, 0, 0.1, 10.0, -5.0, 90.0, 0x7, 65535)
        p = xbus.XbusParser(legacy_mode=mode, legacy_settings=settings)
        (m,) = p.feed(hand_frame(0x32, payload))
        assert isinstance(m, xbus.MtData)
        assert m.temperature_c == 31.5 and m.mag_au is None and m.euler_deg == pytest.approx((10.0, -5.0, 90.0))
        assert m.status == 7 and m.sample_counter == 65535

    def test_configuration_teaches_the_parser(self) -> None:
        """A Configuration reply (118 bytes) sets the mode/settings used for later MTData."""
        cfg = struct.pack(">IHHHHI8s8s32x32xHIHHI8x", 1, 1152, 0, 0, 0, 0, b"", b"", 1, 1, 16, 0x0004, 0x0)
        assert len(cfg) == 118
        p = xbus.XbusParser()
        (c,) = p.feed(hand_frame(0x0D, cfg))
        assert isinstance(c, xbus.XbusFrame)
        parsed = xbus.parse_configuration(c.payload)
        assert parsed is not None and parsed.rate_hz == 100.0
        assert (p.legacy_mode, p.legacy_settings) == (0x0004, 0x0)
        (m,) = p.feed(hand_frame(0x32, struct.pack(">4f", 0.0, 1.0, 0.0, 0.0)))
        assert isinstance(m, xbus.MtData) and m.quaternion_wxyz == (0.0, 1.0, 0.0, 0.0)

    def test_unexplained_length_is_counted(self) -> None:
        """A legacy payload no known configuration explains is a bad payload."""
        p = xbus.XbusParser()
        assert p.feed(hand_frame(0x32, bytes(3))) == []
        assert p.counters["bad_payloads"] == 1


class TestFrames:
    """Sensor axes (x fwd, y left, z up) and ENU orientation become body FRD and NED."""

    def test_at_rest_specific_force(self) -> None:
        """An upright unit at rest reads +9.81 on z; body FRD reads -9.81 on z."""
        assert xbus.to_frd((0.0, 0.0, 9.81), "enu") == (0.0, -0.0, -9.81)
        assert xbus.to_frd((1.0, 2.0, 3.0), "ned") == (1.0, 2.0, 3.0)

    def test_facing_north_is_identity(self) -> None:
        """Unit x to north: in ENU that is a +90 deg yaw of the sensor; in NED/FRD the identity."""
        c = math.sqrt(0.5)
        q = xbus.q_ned_from_frd((c, 0.0, 0.0, c), "enu")
        assert q == pytest.approx((1.0, 0.0, 0.0, 0.0), abs=1e-12)

    def test_facing_east_is_yaw_90(self) -> None:
        """ENU identity = unit x to east = NED yaw +90 deg."""
        c = math.sqrt(0.5)
        assert xbus.q_ned_from_frd((1.0, 0.0, 0.0, 0.0), "enu") == pytest.approx((c, 0.0, 0.0, c), abs=1e-12)

    def test_rotation_of_a_vector_is_consistent(self) -> None:
        """Rotating a body vector with the converted quaternion equals converting the ENU-rotated vector."""
        rng = np.random.default_rng(3)
        for _ in range(20):
            q = rng.normal(size=4)
            q /= np.linalg.norm(q)
            v = rng.normal(size=3)
            v_enu = _rot(tuple(q), tuple(v))  # sensor FLU vector into ENU
            v_ned_expected = (v_enu[1], v_enu[0], -v_enu[2])
            v_frd = xbus.to_frd(tuple(v), "enu")
            v_ned = _rot(xbus.q_ned_from_frd(tuple(q), "enu"), v_frd)
            assert v_ned == pytest.approx(v_ned_expected, abs=1e-12)

    def test_nwu(self) -> None:
        """NWU identity (x north, y west, z up) is NED identity."""
        assert xbus.q_ned_from_frd((1.0, 0.0, 0.0, 0.0), "nwu") == pytest.approx((1.0, 0.0, 0.0, 0.0))

    def test_inverse_for_the_emulator(self) -> None:
        """q_enu_from_flu inverts q_ned_from_frd."""
        q = (0.9, 0.1, -0.3, 0.2)
        n = math.sqrt(sum(x * x for x in q))
        qn = tuple(x / n for x in q)
        back = xbus.q_ned_from_frd(xbus.q_enu_from_flu(qn), "enu")  # type: ignore[arg-type]
        assert back == pytest.approx(qn, abs=1e-12)

    def test_euler_and_matrix(self) -> None:
        """Euler (ZYX, deg) and matrix forms give the same quaternion."""
        q = xbus.euler_deg_to_q(10.0, 20.0, 30.0)
        w, x, y, z = q
        m = [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
             2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
             2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]  # fmt: skip
        assert xbus.matrix_to_q(m) == pytest.approx(q, abs=1e-12)
        # yaw only: rotation about z
        assert xbus.euler_deg_to_q(0, 0, 90) == pytest.approx((math.sqrt(0.5), 0, 0, math.sqrt(0.5)))


def _rot(q: tuple[float, ...], v: tuple[float, ...]) -> tuple[float, float, float]:
    w, x, y, z = q
    r = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                  [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                  [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])  # fmt: skip
    out = r @ np.array(v)
    return (float(out[0]), float(out[1]), float(out[2]))
