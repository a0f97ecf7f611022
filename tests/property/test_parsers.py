"""Property tests: the device parsers never raise, and recover every valid frame from among garbage.

Garbage is arbitrary bytes except the one thing that would make it a frame start that a checksum
could accidentally accept: the Xbus preamble + master bus id pair (FA FF; the 8-bit checksum
passes 1 time in 256) and the NovAtel binary sync (AA 44 12). NMEA garbage is unrestricted.
"""

from __future__ import annotations

import itertools
import struct

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from companion.drivers import novatel as nv
from companion.drivers import xbus
from companion.drivers.nmea import NmeaParser

SETTINGS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _chunks(data: bytes, cuts: list[int]) -> list[bytes]:
    points = sorted({c % (len(data) + 1) for c in cuts} | {0, len(data)})
    return [data[a:b] for a, b in itertools.pairwise(points)]


# --- strategies ------------------------------------------------------------------------------------

xbus_frames = st.builds(
    lambda mid, payload: (mid, payload, xbus.build_frame(mid, payload)),
    st.sampled_from([0x31, 0x11, 0x01, 0x0D, 0x42, 0x1D, 0xC1, 0x99]),
    st.binary(max_size=300),
)


def _no_pair(b: bytes, pair: bytes) -> bytes:
    while pair in b:
        b = b.replace(pair, pair[:1])
    return b


xbus_garbage = st.binary(max_size=60).map(lambda b: _no_pair(b, b"\xfa\xff"))
nov_garbage = st.binary(max_size=60).map(lambda b: _no_pair(b, b"\xaa\x44\x12"))

_header = nv.Header(42, 0, 32, 0, 50.0, 180, 2200, 1000, 0, 16809)
bestpos = st.builds(
    lambda lat, lon, h, ms: nv.BestPos(nv.Header(42, 0, 32, 0, 50.0, 180, 2200, ms, 0, 16809), 0, 50, lat, lon, h,
                                       47.5, 61, 0.01, 0.01, 0.02, "0", 1.0, 0.0, 20, 18, 18, 17, 0, 0, 0x33),
    st.floats(-90, 90), st.floats(-180, 180), st.floats(-500, 9000), st.integers(0, 604_799_999),
)  # fmt: skip
bestvel = st.builds(
    lambda spd, trk, vs: nv.BestVel(nv.Header(99, 0, 32, 0, 50.0, 180, 2200, 1000, 0, 16809), 0, 8, 0.0, 0.0, spd,
                                    trk, vs),
    st.floats(0, 100), st.floats(0, 360), st.floats(-20, 20),
)  # fmt: skip
psrdop = st.builds(
    lambda h, prns: nv.PsrDop(nv.Header(174, 0, 32, 0, 50.0, 180, 2200, 1000, 0, 16809), 1.5, 1.2, h, 1.0, 0.8,
                              5.0, tuple(prns)),
    st.floats(0.5, 50), st.lists(st.integers(1, 200), max_size=24),
)  # fmt: skip
nov_records = st.one_of(bestpos, bestvel, psrdop)


class TestNeverRaise:
    """Arbitrary bytes, fed in arbitrary pieces, never raise and leave a bounded buffer."""

    @SETTINGS
    @given(st.binary(max_size=3000), st.lists(st.integers(0, 3000), max_size=8))
    def test_xbus(self, data: bytes, cuts: list[int]) -> None:
        p = xbus.XbusParser()
        for c in _chunks(data, cuts):
            p.feed(c)
        assert p.buffered <= xbus.MAX_PAYLOAD + 7

    @SETTINGS
    @given(st.binary(max_size=3000), st.lists(st.integers(0, 3000), max_size=8))
    def test_xbus_any_bid(self, data: bytes, cuts: list[int]) -> None:
        p = xbus.XbusParser(any_bid=True)
        for c in _chunks(data, cuts):
            p.feed(c)

    @SETTINGS
    @given(st.binary(max_size=3000), st.lists(st.integers(0, 3000), max_size=8))
    def test_novatel(self, data: bytes, cuts: list[int]) -> None:
        p = nv.NovatelParser()
        for c in _chunks(data, cuts):
            p.feed(c)
        assert p.buffered <= nv.MAX_BODY + 64 + nv.MAX_ASCII

    @SETTINGS
    @given(st.text(alphabet=st.characters(max_codepoint=127), max_size=600), st.lists(st.integers(0, 600), max_size=6))
    def test_novatel_ascii_like(self, text: str, cuts: list[int]) -> None:
        """Mostly-printable input with '#', '*', ';' and ',' exercises the ASCII path."""
        p = nv.NovatelParser()
        for c in _chunks(("#BESTPOSA," + text).encode(), cuts):
            p.feed(c)

    @SETTINGS
    @given(st.binary(max_size=2000), st.lists(st.integers(0, 2000), max_size=8))
    def test_nmea(self, data: bytes, cuts: list[int]) -> None:
        p = NmeaParser()
        for c in _chunks(data, cuts):
            p.feed(c)

    @SETTINGS
    @given(st.text(alphabet="$GPNAGSRMCVT,.*0123456789ABCDEFNSEW\r\n", max_size=400))
    def test_nmea_sentence_like(self, text: str) -> None:
        """Input made of NMEA's own characters exercises pynmea2's error paths."""
        NmeaParser(require_checksum=False).feed(text.encode())


class TestRecovery:
    """Valid frames interleaved with garbage are all recovered, in order."""

    @SETTINGS
    @given(st.lists(st.tuples(xbus_garbage, xbus_frames), min_size=1, max_size=12), xbus_garbage,
           st.lists(st.integers(0, 5000), max_size=10))  # fmt: skip
    def test_xbus(self, parts: list[tuple[bytes, tuple[int, bytes, bytes]]], tail: bytes, cuts: list[int]) -> None:
        stream = b"".join(g + f[2] for g, f in parts) + tail
        p = xbus.XbusParser()
        got = [m for c in _chunks(stream, cuts) for m in p.feed(c)]
        want = [xbus.XbusFrame(0xFF, mid, payload) for _, (mid, payload, _) in parts]
        assert [m for m in got if isinstance(m, xbus.XbusFrame)] == want

    @SETTINGS
    @given(st.lists(st.tuples(nov_garbage, nov_records, st.booleans()), min_size=1, max_size=10), nov_garbage,
           st.lists(st.integers(0, 5000), max_size=10))  # fmt: skip
    def test_novatel(self, parts: list[tuple[bytes, nv.BestPos | nv.BestVel | nv.PsrDop, bool]], tail: bytes,
                     cuts: list[int]) -> None:  # fmt: skip
        stream = b"".join(g + (nv.encode_ascii(r) if asc else nv.encode_binary(r)) for g, r, asc in parts) + tail
        p = nv.NovatelParser()
        got = [r for c in _chunks(stream, cuts) for r in p.feed(c) if not isinstance(r, nv.Response)]
        assert [type(r) for r in got] == [type(r) for _, r, _ in parts]
        for (_, want, asc), r in zip(parts, got, strict=True):
            if not asc:  # binary is exact (floats as float32: compare re-encoded); ASCII rounded to its digits
                assert isinstance(r, nv.BestPos | nv.BestVel | nv.PsrDop)
                assert nv.encode_binary(r) == nv.encode_binary(want)
            elif isinstance(want, nv.BestPos):
                assert isinstance(r, nv.BestPos) and abs(r.lat_deg - want.lat_deg) < 1e-10

    @SETTINGS
    @given(st.lists(st.tuples(st.binary(max_size=40), st.integers(0, 86399), st.floats(-80, 80)), min_size=1,
                    max_size=12), st.lists(st.integers(0, 3000), max_size=8))  # fmt: skip
    def test_nmea(self, parts: list[tuple[bytes, int, float]], cuts: list[int]) -> None:
        def gga(tod: int, lat: float) -> bytes:
            a = abs(lat)
            body = (f"GPGGA,{tod // 3600:02d}{tod // 60 % 60:02d}{tod % 60:02d}.00,{int(a):02d}{(a % 1) * 60:07.4f},"
                    f"{'N' if lat >= 0 else 'S'},00800.0000,E,1,08,0.9,100.0,M,46.9,M,,")  # fmt: skip
            cs = 0
            for ch in body.encode():
                cs ^= ch
            return f"${body}*{cs:02X}\r\n".encode()

        stream = b"".join(g + gga(t, lat) for g, t, lat in parts)
        p = NmeaParser()
        got = [s for c in _chunks(stream, cuts) for s in p.feed(c)]
        tods = [getattr(s, "tod_ms", None) for s in got if type(s).__name__ == "Gga"]
        want = [t * 1000 for _, t, _ in parts]
        # every valid sentence is recovered in order; garbage may add (never remove) sentences
        it = iter(tods)
        assert all(any(x == w for x in it) for w in want)


_packet = st.one_of(
    st.builds(lambda v: struct.pack(">HBH", 0x1020, 2, v), st.integers(0, 65535)),
    st.builds(lambda v: struct.pack(">HBI", 0x1060, 4, v), st.integers(0, 2**32 - 1)),
    st.builds(lambda c, q: struct.pack(">HB4f", 0x2010 | c, 16, *q), st.sampled_from([0, 4, 8]),
              st.tuples(*[st.floats(-1, 1, width=32)] * 4)),
    st.builds(lambda q: struct.pack(">HB4d", 0x2013, 32, *q), st.tuples(*[st.floats(-1, 1)] * 4)),
    st.builds(lambda x, v: struct.pack(">HB3f", x, 12, *v), st.sampled_from([0x4020, 0x4030, 0x8020, 0xC020, 0x2030]),
              st.tuples(*[st.floats(-100, 100, width=32)] * 3)),
    st.builds(lambda v: struct.pack(">HB3i", 0x4021, 12, *v), st.tuples(*[st.integers(-2**31, 2**31 - 1)] * 3)),
    st.builds(lambda q: struct.pack(">HB4f", 0x8030, 16, *q), st.tuples(*[st.floats(-1, 1, width=32)] * 4)),
    st.builds(lambda v: struct.pack(">HB3d", 0x4013, 24, *v), st.tuples(*[st.floats(-10, 10)] * 3)),
    st.builds(lambda v: struct.pack(">HBI", 0xE020, 4, v), st.integers(0, 2**32 - 1)),
    st.builds(lambda b: struct.pack(">HB", 0x7777, len(b)) + b, st.binary(max_size=20)),
)  # fmt: skip


class TestMtData2FastPath:
    """The compiled-layout fast path decodes exactly as the general decoder."""

    @SETTINGS
    @given(st.lists(_packet, min_size=1, max_size=8), st.lists(_packet, min_size=1, max_size=8))
    def test_same_as_general(self, a: list[bytes], b: list[bytes]) -> None:
        for payload in (b"".join(a), b"".join(b), b"".join(a)):  # compile, other layout, reuse
            assert xbus.decode_mtdata2_fast(payload) == xbus.decode_mtdata2(payload)


def test_header_struct_size() -> None:
    """The long header is 28 bytes (a sanity check the strategies rely on)."""
    assert struct.calcsize("<3sBHBBHHBBHIIHH") == 28 and _header.message_id == 42
