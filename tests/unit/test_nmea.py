"""NMEA sentences (through pynmea2) against hand-written lines with a hand-computed XOR checksum."""

from __future__ import annotations

import math

import pytest

from companion.drivers import nmea
from estimator.types import FixType


def line(body: str, *, cs: int | None = None) -> bytes:
    x = 0
    for ch in body:
        x ^= ord(ch)
    return f"${body}*{(x if cs is None else cs):02X}\r\n".encode()


GGA = "GPGGA,123519.00,4807.0380,N,01131.0000,E,4,08,0.9,545.4,M,46.9,M,1.0,0000"
GSA = "GNGSA,A,3,04,05,,09,12,,,24,,,,,2.5,1.3,2.1"
GST = "GPGST,123519.00,0.006,0.023,0.020,273.6,0.030,0.040,0.050"
RMC = "GPRMC,123519.00,A,4807.0380,N,01131.0000,E,019.4,084.4,131226,003.1,W,A"
VTG = "GLVTG,054.7,T,034.4,M,005.5,N,010.2,K,A"


class TestSentences:
    """Each sentence type decodes to our record with converted units."""

    def test_gga(self) -> None:
        """GGA: position, quality, satellites, HDOP, MSL altitude, geoid separation, UTC time of day."""
        (g,) = nmea.NmeaParser().feed(line(GGA))
        assert isinstance(g, nmea.Gga)
        assert g.talker == "GP" and g.tod_ms == ((12 * 60 + 35) * 60 + 19) * 1000
        assert g.lat_deg == pytest.approx(48 + 7.038 / 60) and g.lon_deg == pytest.approx(11 + 31.0 / 60)
        assert (g.quality, g.num_sats, g.hdop, g.alt_msl_m, g.geo_sep_m) == (4, 8, 0.9, 545.4, 46.9)

    def test_gsa_gst(self) -> None:
        """GSA DOPs and GST sigmas."""
        a, s = nmea.NmeaParser().feed(line(GSA) + line(GST))
        assert isinstance(a, nmea.Gsa) and isinstance(s, nmea.Gst)
        assert (a.mode_fix, a.pdop, a.hdop, a.vdop) == (3, 2.5, 1.3, 2.1)
        assert (s.sd_lat_m, s.sd_lon_m, s.sd_alt_m) == (0.03, 0.04, 0.05)

    def test_rmc_vtg(self) -> None:
        """RMC speed in knots -> m/s; VTG km/h -> m/s."""
        r, v = nmea.NmeaParser().feed(line(RMC) + line(VTG))
        assert isinstance(r, nmea.Rmc) and isinstance(v, nmea.Vtg)
        assert r.valid and r.speed_mps == pytest.approx(19.4 * 1852 / 3600) and r.course_deg == 84.4
        assert v.speed_mps == pytest.approx(10.2 / 3.6) and v.course_deg == 54.7 and v.talker == "GL"

    @pytest.mark.parametrize("talker", ["GP", "GN", "GL", "GA", "GB"])
    def test_talkers(self, talker: str) -> None:
        """All constellations' talker ids are accepted."""
        (g,) = nmea.NmeaParser().feed(line(talker + GGA[2:]))
        assert isinstance(g, nmea.Gga) and g.talker == talker

    def test_unknown_talker(self) -> None:
        """A talker outside the list (e.g. II, instruments) is counted, not used."""
        p = nmea.NmeaParser()
        assert p.feed(line("II" + GGA[2:])) == []
        assert p.counters["unknown_talkers"] == 1


class TestErrors:
    """Checksums, garbage, unknown and malformed sentences are counted, never raised."""

    def test_bad_checksum(self) -> None:
        """A wrong checksum is a checksum error; the next sentence is still parsed."""
        p = nmea.NmeaParser()
        good = line(GGA)
        bad = line(GGA, cs=int(good[-4:-2], 16) ^ 0x5A)
        assert len(p.feed(bad + good)) == 1
        assert p.counters["checksum_errors"] == 1

    def test_missing_checksum_rejected_by_default(self) -> None:
        """Without a checksum the sentence is rejected unless require_checksum=False."""
        raw = f"${GGA}\r\n".encode()
        p = nmea.NmeaParser()
        assert p.feed(raw) == [] and p.counters["checksum_errors"] == 1
        assert len(nmea.NmeaParser(require_checksum=False).feed(raw)) == 1

    def test_garbage_and_cut_lines(self) -> None:
        """Binary garbage and a sentence cut by a new '$' are skipped; the complete ones survive."""
        p = nmea.NmeaParser()
        stream = b"\x00\xff\xfe" + line(GGA)[:30] + line(RMC) + b"\x01\x02$$" + line(GSA)
        out = p.feed(stream)
        assert [type(r) for r in out] == [nmea.Rmc, nmea.Gsa]
        assert p.counters["garbage_bytes"] > 0

    def test_unknown_type_and_proprietary(self) -> None:
        """A valid sentence of an unused type (ZDA) and a proprietary sentence are unknown_messages."""
        p = nmea.NmeaParser()
        out = p.feed(line("GPZDA,123519.00,13,12,2026,00,00") + line("PUBX,00,123519.00"))
        assert out == [] and p.counters["unknown_messages"] == 2

    def test_malformed_fields(self) -> None:
        """Malformed latitude gives NaN position, not an exception."""
        p = nmea.NmeaParser()
        (g,) = p.feed(line("GPGGA,123519.00,48x7.0380,N,01131.0000,E,1,08,0.9,545.4,M,46.9,M,,"))
        assert isinstance(g, nmea.Gga) and math.isnan(g.lat_deg)

    def test_overlong_line(self) -> None:
        """A '$' line longer than MAX_LINE without an end is dropped."""
        p = nmea.NmeaParser()
        assert p.feed(b"$GPGGA," + b"1" * 300 + b"\r\n" + line(RMC)) != []
        assert p.counters["too_long"] >= 1


class TestAssembler:
    """Epochs: GGA + RMC (same UTC time) or VTG, with GSA DOPs and GST sigmas."""

    def _epoch(self, hms: str, alt: float, qual: int = 4) -> bytes:
        return (line(f"GNGGA,{hms},4807.0380,N,01131.0000,E,{qual},08,0.9,{alt},M,46.9,M,,") + line(GSA) + line(GST)
                + line(f"GNRMC,{hms},A,4807.0380,N,01131.0000,E,010.0,090.0,131226,,,A") + line(VTG))  # fmt: skip

    def test_two_epochs(self) -> None:
        """The second epoch has vD from the altitude change; velocity east from RMC; DOPs and sigmas."""
        p, a = nmea.NmeaParser(), nmea.NmeaFixAssembler()
        sols = [s for r in p.feed(self._epoch("120000.00", 500.0) + self._epoch("120000.20", 501.0))
                for s in a.push(r)]  # fmt: skip
        assert len(sols) == 2
        first, second = sols
        assert first.vel_ned_mps is None  # no previous altitude for vD
        assert second.vel_ned_mps == pytest.approx((0.0, 10.0 * 1852 / 3600, -5.0), abs=1e-9)
        assert second.fix_type == FixType.RTK_FIXED and second.hdop == 1.3 and second.vdop == 2.1
        assert second.h_acc_m == pytest.approx(math.sqrt((0.03**2 + 0.04**2) / 2)) and second.v_acc_m == 0.05

    def test_rmc_first_receiver(self) -> None:
        """RMC before GGA of the same epoch also pairs."""
        p, a = nmea.NmeaParser(), nmea.NmeaFixAssembler()
        data = b""
        for k, alt in enumerate((100.0, 100.5, 101.0)):
            hms = f"1200{k:02d}.00"
            data += line(f"GPRMC,{hms},A,4807.0380,N,01131.0000,E,001.0,000.0,131226,,,A")
            data += line(f"GPGGA,{hms},4807.0380,N,01131.0000,E,1,08,0.9,{alt},M,46.9,M,,")
        sols = [s for r in p.feed(data) for s in a.push(r)]
        assert [s.vel_ned_mps is not None for s in sols] == [False, True, True]
        assert sols[2].vel_ned_mps == pytest.approx((1852 / 3600, 0.0, -0.5))

    def test_no_fix(self) -> None:
        """Quality 0 -> NO_FIX."""
        p, a = nmea.NmeaParser(), nmea.NmeaFixAssembler()
        sols = [s for r in p.feed(self._epoch("120000.00", 500.0, qual=0)) for s in a.push(r)]
        assert sols[0].fix_type == FixType.NO_FIX
