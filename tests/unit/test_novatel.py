"""NovAtel binary/ASCII logs against hand-built frames with a bitwise CRC-32 (the parser's is zlib/table)."""

from __future__ import annotations

import math
import struct

import pytest

from companion.drivers import novatel as nv
from estimator.types import FixType


def crc_bitwise(data: bytes) -> int:
    """CalculateBlockCRC32 written bit by bit from protocols.md 4.2 (reflected 0xEDB88320, init 0, no XOR)."""
    crc = 0
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = (crc >> 1) ^ 0xEDB88320 if crc & 1 else crc >> 1
    return crc


def header(msg_id: int, body_len: int, *, week: int = 2200, ms: int = 345_600_000, msg_type: int = 0x02) -> bytes:
    """The 28-byte long header, field by field from protocols.md 4.1."""
    return (b"\xaa\x44\x12" + bytes([28]) + struct.pack("<H", msg_id) + bytes([msg_type, 32])
            + struct.pack("<HH", body_len, 0) + bytes([160, 180]) + struct.pack("<HI", week, ms)
            + struct.pack("<I", 0x02000040) + struct.pack("<HH", 0, 16809))  # fmt: skip


def binary_frame(msg_id: int, body: bytes, **kw: int) -> bytes:
    data = header(msg_id, len(body), **kw) + body
    return data + struct.pack("<I", crc_bitwise(data))


BESTPOS_BODY = (
    struct.pack("<II", 0, 50) + struct.pack("<ddd", 47.3977419, 8.5455938, 488.1234) + struct.pack("<f", 47.5)
    + struct.pack("<I", 61) + struct.pack("<fff", 0.012, 0.009, 0.021) + b"0\0\0\0" + struct.pack("<ff", 1.0, 0.0)
    + bytes([22, 20, 20, 19, 0, 1, 0, 0x33])
)  # fmt: skip
BESTVEL_BODY = struct.pack("<II", 0, 8) + struct.pack("<ff", 0.15, 0.0) + struct.pack("<ddd", 5.0, 90.0, 1.5) + bytes(4)
PSRDOP_BODY = struct.pack("<6f", 1.9, 1.6, 0.9, 1.1, 0.8, 5.0) + struct.pack("<I", 3) + struct.pack("<3I", 2, 5, 12)

# from protocols.md 4.7 (CRC computed there with the same algorithm)
BESTPOSA = (
    b"#BESTPOSA,COM1,0,80.0,FINESTEERING,2200,345600.000,02000040,0000,16809;SOL_COMPUTED,NARROW_INT,"
    b"47.39774190000,8.54559380000,488.1234,47.5000,WGS84,0.0120,0.0090,0.0210,\"0\",1.000,0.000,22,20,20,19,"
    b"00,01,00,33*0efb6ad8\r\n"
)


def ascii_log(text: str) -> bytes:
    return b"#" + text.encode() + b"*" + f"{crc_bitwise(text.encode()):08x}".encode() + b"\r\n"


class TestCrc:
    """The parser's CRC equals the bitwise reference."""

    def test_reference_vectors(self) -> None:
        """Bitwise and table CRC agree, and reproduce the reference ASCII example's CRC."""
        text = BESTPOSA[1 : BESTPOSA.index(b"*")]
        assert crc_bitwise(text) == 0x0EFB6AD8 == nv.crc32(text)
        for data in (b"", b"\x00", b"123456789", bytes(range(256))):
            assert nv.crc32(data) == crc_bitwise(data)


class TestBinary:
    """Binary BESTPOS (72 B), BESTVEL (44 B), PSRDOP (variable) with the long header."""

    def test_bestpos(self) -> None:
        """All BESTPOS fields at their offsets; message type 0x02 (measurement source bits) is accepted."""
        assert len(BESTPOS_BODY) == 72
        p = nv.NovatelParser()
        (r,) = p.feed(binary_frame(42, BESTPOS_BODY))
        assert isinstance(r, nv.BestPos)
        assert r.header.message_type == 0x02 and not r.header.is_response
        assert r.header.gps_week == 2200 and r.header.gps_ms == 345_600_000 and r.header.idle_time == 80.0
        assert (r.sol_status, r.pos_type, r.datum_id) == (0, 50, 61)
        assert (r.lat_deg, r.lon_deg, r.hgt_msl_m) == (47.3977419, 8.5455938, 488.1234)
        assert r.undulation_m == pytest.approx(47.5)
        assert (r.lat_sd_m, r.lon_sd_m, r.hgt_sd_m) == pytest.approx((0.012, 0.009, 0.021))
        assert r.station_id == "0" and r.diff_age_s == 1.0
        assert (r.num_svs, r.num_soln_svs, r.num_soln_l1_svs, r.num_soln_multi_svs) == (22, 20, 20, 19)
        assert (r.ext_sol_stat, r.sig_mask_galbds, r.sig_mask_gpsglo) == (1, 0, 0x33)
        assert r.fix_type == FixType.RTK_FIXED
        assert p.counters["frames_ok"] == 1 and p.counters["crc_errors"] == 0

    def test_bestvel(self) -> None:
        """BESTVEL: latency, speed, track, vertical speed; NED velocity derived."""
        assert len(BESTVEL_BODY) == 44
        (r,) = nv.NovatelParser().feed(binary_frame(99, BESTVEL_BODY))
        assert isinstance(r, nv.BestVel)
        assert r.latency_s == pytest.approx(0.15) and r.vel_type == 8
        assert r.vel_ned_mps == pytest.approx((0.0, 5.0, -1.5), abs=1e-12)

    def test_psrdop(self) -> None:
        """PSRDOP with 3 PRNs; VDOP derived as sqrt(PDOP^2 - HDOP^2)."""
        (r,) = nv.NovatelParser().feed(binary_frame(174, PSRDOP_BODY))
        assert isinstance(r, nv.PsrDop)
        assert r.prns == (2, 5, 12)
        assert (r.pdop, r.hdop, r.htdop) == pytest.approx((1.6, 0.9, 1.1))
        assert r.vdop == pytest.approx(math.sqrt(1.6**2 - 0.9**2), rel=1e-6)

    def test_bad_crc_counted_and_next_frame_kept(self) -> None:
        """A frame with a bad CRC is counted, skipped; the frame after it is decoded."""
        bad = bytearray(binary_frame(42, BESTPOS_BODY))
        bad[-2] ^= 0x10
        p = nv.NovatelParser()
        out = p.feed(bytes(bad) + binary_frame(99, BESTVEL_BODY))
        assert [type(r) for r in out] == [nv.BestVel]
        assert p.counters["crc_errors"] == 1

    def test_frame_inside_corrupt_frame_found(self) -> None:
        """A valid frame that starts inside a frame whose header is corrupt is recovered."""
        good = binary_frame(99, BESTVEL_BODY)
        head = bytearray(header(42, 72))
        p = nv.NovatelParser()
        out = p.feed(bytes(head[:20]) + good + bytes(80))
        assert [type(r) for r in out] == [nv.BestVel]

    def test_absurd_length(self) -> None:
        """A message length above MAX_BODY is too_long; scanning resumes at the next byte."""
        h = bytearray(header(42, 72))
        h[8:10] = struct.pack("<H", 60000)
        p = nv.NovatelParser()
        out = p.feed(bytes(h) + binary_frame(99, BESTVEL_BODY))
        assert [type(r) for r in out] == [nv.BestVel] and p.counters["too_long"] == 1

    def test_unknown_and_wrong_length(self) -> None:
        """An unknown log ID is counted as unknown; a known log of the wrong length as a bad payload."""
        p = nv.NovatelParser()
        assert p.feed(binary_frame(43, bytes(10)) + binary_frame(42, bytes(70))) == []
        assert p.counters["unknown_messages"] == 1 and p.counters["bad_payloads"] == 1
        assert p.counters["frames_ok"] == 2

    def test_round_trip_encoder(self) -> None:
        """encode_binary reproduces the hand-built frame (except the message-type byte we set to 0x02)."""
        (r,) = nv.NovatelParser().feed(binary_frame(42, BESTPOS_BODY))
        assert isinstance(r, nv.BestPos)
        assert nv.encode_binary(r) == binary_frame(42, BESTPOS_BODY)

    def test_split_anywhere(self) -> None:
        """Feeding in two pieces at every split point gives the same single record."""
        frame = binary_frame(174, PSRDOP_BODY)
        for k in range(len(frame) + 1):
            p = nv.NovatelParser()
            out = p.feed(frame[:k]) + p.feed(frame[k:])
            assert len(out) == 1 and p.buffered == 0


class TestAscii:
    """ASCII logs (#...A;...*crc) and responses."""

    def test_reference_bestposa(self) -> None:
        """The reference BESTPOSA line decodes to the same values as the binary log."""
        p = nv.NovatelParser()
        (r,) = p.feed(BESTPOSA)
        (b,) = nv.NovatelParser().feed(binary_frame(42, BESTPOS_BODY))
        assert isinstance(r, nv.BestPos) and isinstance(b, nv.BestPos)
        assert r.header.ascii and r.header.time_status == 180
        assert (r.lat_deg, r.lon_deg, r.hgt_msl_m, r.pos_type) == (b.lat_deg, b.lon_deg, b.hgt_msl_m, b.pos_type)
        assert r.sig_mask_gpsglo == 0x33 and p.counters["garbage_bytes"] == 0
        assert nv.encode_ascii(r) == BESTPOSA

    def test_bestvela_and_psrdopa(self) -> None:
        """BESTVELA (8 fields) and PSRDOPA (7 + N fields)."""
        vel = ascii_log("BESTVELA,COM1,0,80.0,FINESTEERING,2200,345600.050,02000040,0000,16809;"
                        "SOL_COMPUTED,DOPPLER_VELOCITY,0.150,0.000,3.0000,180.000000,-0.5000,0.0")  # fmt: skip
        dop = ascii_log("PSRDOPA,COM1,0,80.0,FINESTEERING,2200,345600.000,02000040,0000,16809;"
                        "1.9000,1.6000,0.9000,1.1000,0.8000,5.0,2,7,9")  # fmt: skip
        v, d = nv.NovatelParser().feed(vel + dop)
        assert isinstance(v, nv.BestVel) and isinstance(d, nv.PsrDop)
        assert v.header.gps_ms == 345_600_050
        assert v.vel_ned_mps == pytest.approx((-3.0, 0.0, 0.5), abs=1e-9)
        assert d.prns == (7, 9) and d.hdop == pytest.approx(0.9)

    def test_ascii_bad_crc(self) -> None:
        """One wrong character makes the CRC fail: counted, nothing decoded."""
        bad = BESTPOSA.replace(b"488.1234", b"488.1235")
        p = nv.NovatelParser()
        assert p.feed(bad) == []
        assert p.counters["crc_errors"] == 1

    def test_responses_and_prompt(self) -> None:
        """<OK and <ERROR responses; the [COM1] prompt is not garbage."""
        p = nv.NovatelParser()
        out = p.feed(b"<OK\r\n[COM1]<ERROR:Invalid Message ID\r\n[COM1]")
        assert out == [nv.Response("OK"), nv.Response("ERROR:Invalid Message ID")]
        assert isinstance(out[0], nv.Response) and isinstance(out[1], nv.Response)
        assert out[0].ok and not out[1].ok
        assert p.counters["garbage_bytes"] == 0

    def test_mixed_stream(self) -> None:
        """Binary, ASCII and responses interleaved with garbage are all found."""
        stream = b"\x00\xff#junk" + binary_frame(42, BESTPOS_BODY) + b"\x13" + BESTPOSA + b"<OK\r\n"
        out = nv.NovatelParser().feed(stream)
        assert [type(r) for r in out] == [nv.BestPos, nv.BestPos, nv.Response]


class TestMapping:
    """Fix type mapping, BESTPOS/BESTVEL pairing and set-up commands."""

    @pytest.mark.parametrize(
        ("sol", "pos", "fix"),
        [(0, 50, FixType.RTK_FIXED), (0, 48, FixType.RTK_FIXED), (0, 34, FixType.RTK_FLOAT),
         (0, 32, FixType.RTK_FLOAT), (0, 16, FixType.FIX_3D), (0, 17, FixType.DGPS), (0, 18, FixType.DGPS),
         (0, 0, FixType.NO_FIX), (0, 19, FixType.NO_FIX), (1, 50, FixType.NO_FIX), (0, 999, FixType.NO_FIX)],
    )  # fmt: skip
    def test_fix_type(self, sol: int, pos: int, fix: FixType) -> None:
        """Solution status and position type map to MAVLink fix types; not computed -> NO_FIX."""
        assert nv.fix_type_of(sol, pos) == fix

    def test_assembler_pairs_by_time(self) -> None:
        """A BESTPOS and the BESTVEL of the same GPS ms make one solution carrying the latest DOPs."""
        p = nv.NovatelParser()
        recs = p.feed(binary_frame(174, PSRDOP_BODY) + binary_frame(42, BESTPOS_BODY, ms=1000)
                      + binary_frame(99, BESTVEL_BODY, ms=1000) + binary_frame(42, BESTPOS_BODY, ms=1050)
                      + binary_frame(42, BESTPOS_BODY, ms=1100))  # fmt: skip
        a = nv.NovatelFixAssembler()
        sols = [s for r in recs for s in a.push(r)]
        assert len(sols) == 2
        assert sols[0].vel is not None and sols[0].pos.header.gps_ms == 1000 and sols[0].hdop == pytest.approx(0.9)
        assert sols[1].vel is None and sols[1].pos.header.gps_ms == 1050
        assert a.counters["pos_without_vel"] == 1
        assert len(a.flush()) == 1

    def test_commands(self) -> None:
        """The default set-up: UNLOGALL, BESTPOSB/BESTVELB every 0.05 s, PSRDOPB on change."""
        assert nv.commands() == [b"UNLOGALL\r\n", b"LOG BESTPOSB ONTIME 0.05\r\n", b"LOG BESTVELB ONTIME 0.05\r\n",
                                 b"LOG PSRDOPB ONCHANGED\r\n"]  # fmt: skip
        last = nv.commands(binary=False, dop="1", unlog_first=False, port="COM2")[-1]
        assert last == b"LOG COM2 PSRDOPA ONTIME 1\r\n"
