"""The replay harness's own pieces: log jamming, MAVLink encoding of the autopilot side, scoring."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from estimator.baro import pressure_altitude_m
from estimator.geodesy import Origin
from estimator.types import AttitudeSample, BaroSample, FixType, GnssGeodetic, ImuSample
from sitl.replay import Received, _mav, build_timeline, gps_raw_int
from sitl.replay_source import Reference, ReplayInput, check_outages_inside, jam_reports, parse_outage
from sitl.scoring import Estimates, score, table


def _fix(t_s: float, lat: float = -35.0, hdop: float = 0.9) -> GnssGeodetic:
    return GnssGeodetic(
        t_us=int(t_s * 1e6), lat_deg=lat, lon_deg=149.0, alt_m=600.0, vel_ned_mps=np.array([3.0, 4.0, -0.5]),
        fix_type=FixType.FIX_3D, hdop=hdop, vdop=1.4, h_acc_m=0.8, v_acc_m=1.2, vel_acc_mps=0.2, num_sats=11,
    )


class TestJamReports:
    """Real GNSS is cut the way a jammed receiver behaves."""

    def test_window_repeats_last_fix_with_no_fix(self) -> None:
        """Inside the window: NO_FIX, the last good position repeated, DOP large."""
        reports = [_fix(0.2 * i, lat=-35.0 + 1e-6 * i) for i in range(100)]
        out = jam_reports(reports, [(10_000_000, 15_000_000)], ramp_s=2.0)
        inside = [g for g in out if 10_000_000 <= g.t_us < 15_000_000]
        assert inside and all(g.fix_type == FixType.NO_FIX for g in inside)
        assert len({g.lat_deg for g in inside}) == 1
        assert all(g.hdop >= 10 for g in inside)
        last_before = [g for g in out if g.t_us < 10_000_000][-1]
        assert inside[0].lat_deg == last_before.lat_deg

    def test_dop_rises_before_and_falls_after(self) -> None:
        """DOP ramps up in the seconds before the loss and back down after it; far away it is untouched."""
        reports = [_fix(0.2 * i) for i in range(150)]
        out = jam_reports(reports, [(10_000_000, 15_000_000)], ramp_s=3.0)
        by_t = {g.t_us: g for g in out}
        assert by_t[2_000_000].hdop == pytest.approx(0.9)
        assert by_t[9_800_000].hdop > by_t[7_400_000].hdop > 0.9
        assert by_t[15_200_000].hdop > by_t[17_600_000].hdop
        assert by_t[25_000_000].hdop == pytest.approx(0.9)

    def test_parse_outage_rejects_bad_text(self) -> None:
        """START:DURATION is checked with a message naming the problem."""
        assert parse_outage("120:15") == (120.0, 15.0)
        for bad in ("120", "a:b", "10:-5", "nan:3"):
            with pytest.raises(ValueError, match="--outage"):
                parse_outage(bad)

    def test_outage_outside_the_data_is_refused(self, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
        """`sitl replay LOG --outage 300:30` on a record whose data ends at 215 s exits 2 with the data's span
        on the log clock (it used to exit 0 with a row of NaN); a window inside it is still accepted."""
        from companion.logsource import flightlog_dir
        from sitl.cli import main

        log = flightlog_dir() / "tlog" / "ardupilot-copter-quad-ac33dev-2015-log171.tlog"
        assert main(["replay", str(log), "--offline", "--outage", "300:30", "--out", str(tmp_path)]) == 2
        err = capsys.readouterr().err
        assert "--outage 300:30 (300-330 s on the log clock) is not inside" in err
        assert "84.01-215.00 s on the log clock" in err
        assert list(tmp_path.iterdir()) == []  # refused before anything ran
        check_outages_inside([(130_000_000, 145_000_000)], (84_010_000, 215_000_000), "log")
        for window in ((80_000_000, 90_000_000), (210_000_000, 216_000_000)):
            with pytest.raises(ValueError, match="not inside"):
                check_outages_inside([window], (84_010_000, 215_000_000), "log")


class TestAutopilotEncoding:
    """What the scripted autopilot sends decodes, through pymavlink, to the same values and units."""

    def test_gps_raw_int_units(self) -> None:
        """lat/lon degE7, alt mm, eph/epv DOPx100, vel cm/s and cog cdeg, accuracies mm."""
        mav = _mav()
        msg = gps_raw_int(mav, _fix(12.0))
        back = _mav().parse_buffer(msg.pack(mav))[0]
        assert back.time_usec == 12_000_000
        assert back.lat == -350_000_000 and back.lon == 1_490_000_000 and back.alt == 600_000
        assert back.eph == 90 and back.epv == 140
        assert back.vel == 500 and back.cog == pytest.approx(math.degrees(math.atan2(4, 3)) * 100, abs=1)
        assert back.h_acc == 800 and back.v_acc == 1200 and back.vel_acc == 200
        assert back.fix_type == 3 and back.satellites_visible == 11

    def test_unknown_dop_is_65535(self) -> None:
        """NaN DOP goes out as the protocol's 'unknown', never as a number."""
        mav = _mav()
        g = GnssGeodetic(1, -35.0, 149.0, 600.0, None, FixType.NO_FIX)
        back = _mav().parse_buffer(gps_raw_int(mav, g).pack(mav))[0]
        assert back.eph == 65535 and back.epv == 65535 and back.vel == 65535

    def test_timeline_is_time_ordered_with_heartbeats(self) -> None:
        """IMU, attitude, GPS, HEARTBEAT and SYSTEM_TIME are merged in time order."""
        imu = [ImuSample(i * 10_000, np.array([0.0, 0.0, -9.8]), np.zeros(3)) for i in range(300)]
        att = [AttitudeSample(i * 20_000, np.array([1.0, 0.0, 0.0, 0.0])) for i in range(150)]
        gnss = [_fix(0.2 * i) for i in range(15)]
        inp = _input(imu, att, gnss)
        tl = build_timeline(inp, _mav())
        times = [t for t, _ in tl]
        assert times == sorted(times)
        kinds = [m.get_type() for _, m in tl]
        assert kinds.count("HIGHRES_IMU") == 300
        assert kinds.count("ATTITUDE_QUATERNION") == 150
        assert kinds.count("GPS_RAW_INT") == 15
        assert kinds.count("HEARTBEAT") == 3 and kinds.count("SYSTEM_TIME") == 3

    def test_baro_goes_out_as_scaled_pressure(self) -> None:
        """ReplayInput.baro is streamed as SCALED_PRESSURE (hPa, time_boot_ms) that pymavlink decodes back to
        the same ISA altitude within 1 cm, in time order with the rest."""
        # GIVEN a 10 Hz barometer climbing from -300 m to 4000 m pressure altitude
        imu = [ImuSample(i * 10_000, np.array([0.0, 0.0, -9.8]), np.zeros(3)) for i in range(300)]
        alts = np.linspace(-300.0, 4000.0, 30)
        baro = [BaroSample(5_000 + 100_000 * k, float(a)) for k, a in enumerate(alts)]
        inp = _input(imu, [], [])
        inp.baro = baro
        # WHEN the timeline is built and its SCALED_PRESSURE packed and parsed again
        mav = _mav()
        tl = build_timeline(inp, mav)
        sent = [(t, m) for t, m in tl if m.get_type() == "SCALED_PRESSURE"]
        back = [_mav().parse_buffer(m.pack(mav))[0] for _, m in sent]
        # THEN every sample is there, stamped in ms of the same clock, at the same altitude
        assert [t for t, _ in sent] == [b.t_us for b in baro]
        assert [m.time_boot_ms for m in back] == [b.t_us // 1000 for b in baro]
        got = np.array([pressure_altitude_m(m.press_abs * 100.0) for m in back])
        assert np.max(np.abs(got - alts)) < 0.01
        assert [t for t, _ in tl] == sorted(t for t, _ in tl)


def _input(imu: list[ImuSample], att: list[AttitudeSample], gnss: list[GnssGeodetic]) -> ReplayInput:
    t = np.arange(0, 3_000_001, 100_000, dtype=np.int64)
    ref = Reference("truth", t, np.column_stack([t / 1e6, np.zeros(len(t)), np.zeros(len(t))]), None)
    origin = Origin.from_deg(-35, 149, 600)
    return ReplayInput("unit", imu, att, gnss, origin, "ardupilot", ref, [(1_000_000, 2_000_000)])


class TestFromLog:
    """A real log's barometer reaches the replay, restricted like the IMU to the usable window."""

    def test_log171_baro_in_window(self) -> None:
        """from_log(log171.bin) carries its 10 Hz BARO from 1 s before the window to its end, uncut by the outage."""
        from companion.logsource import flightlog_dir, read_log
        from sitl.replay_source import from_log

        path = flightlog_dir() / "ardupilot-copter-quad-ac33dev-2015-log171.bin"
        if not path.exists():
            pytest.skip(f"{path.name} is not in the shared flight-log folder")
        # GIVEN log171 (usable window 85-215 s) WHEN it is prepared for replay with a 15 s outage
        inp = from_log(path, [(130.0, 15.0)])
        log = read_log(path)
        # THEN the baro is the log's own, from 84 s to 215 s, with no hole at the outage
        want = [b for b in log.baro if 84_000_000 <= b.t_us <= 215_000_000]
        assert inp.baro == want and len(want) > 1250
        assert inp.imu[0].t_us <= inp.baro[0].t_us < inp.imu[0].t_us + 200_000
        assert np.max(np.diff([b.t_us for b in inp.baro])) < 200_000
        # AND the whole log when the window is not applied
        assert len(from_log(path, [(130.0, 15.0)], window_only=False).baro) == len(log.baro)


class TestScoring:
    """Outage metrics are computed from the estimates against the reference."""

    def test_outage_rms_max_end_and_gap(self) -> None:
        """A known 1 m east offset in the outage and none outside gives RMS = max = end = 1 m."""
        imu = [ImuSample(0, np.zeros(3), np.zeros(3)), ImuSample(3_000_000, np.zeros(3), np.zeros(3))]
        inp = _input(imu, [], [])
        t = np.arange(0, 3_000_000, 50_000, dtype=np.int64)
        pos = np.column_stack([t / 1e6, np.zeros(len(t)), np.zeros(len(t))])
        inside = (t >= 1_000_000) & (t < 2_000_000)
        pos[inside, 1] = 1.0
        est = Estimates(t, pos, np.full(len(t), 0.5), np.zeros(len(t), np.int64), t / 1e6)
        s = score(inp, est)
        o = s.outages[0]
        assert o.h_rms_m == pytest.approx(1.0) and o.h_max_m == pytest.approx(1.0) and o.h_end_m == pytest.approx(1.0)
        assert o.max_gap_s == pytest.approx(0.05)
        assert o.reconverge_s == pytest.approx(0.0)
        assert s.output_rate_hz == pytest.approx(20.0, rel=0.02)
        assert s.nonfinite == 0 and s.out_of_time_base == 0
        assert "| 1 |" in table(s)

    def test_nan_and_out_of_base_are_counted(self) -> None:
        """Non-finite estimates and stamps outside the IMU span are counted, not hidden."""
        imu = [ImuSample(0, np.zeros(3), np.zeros(3)), ImuSample(3_000_000, np.zeros(3), np.zeros(3))]
        inp = _input(imu, [], [])
        t = np.array([0, 100_000, 9_000_000], dtype=np.int64)
        pos = np.array([[0.0, 0, 0], [np.nan, 0, 0], [0.0, 0, 0]])
        s = score(inp, Estimates(t, pos, np.zeros(3), np.zeros(3, np.int64), np.zeros(3)))
        assert s.nonfinite == 1
        assert s.out_of_time_base == 1


class TestStatusTextAndCli:
    """What the service says reaches the live view as one line per text; the command line says its defaults."""

    @staticmethod
    def _received(texts: list[str]) -> list[Received]:
        """The service's own encoder (50-character chunks sharing an id), packed and parsed as on the wire."""
        from companion.mavio import Encoder

        enc, rx = Encoder(1, 197), _mav()
        out: list[Received] = []
        for text in texts:
            for msg in enc.statustext(4, text):
                out += [Received(0.0, m) for m in rx.parse_buffer(enc.pack(msg)) or []]
        return out

    def test_live_view_joins_chunks(self) -> None:
        """A 120-character text (3 chunks) is one live line; so is a 100-character one (no short last chunk),
        printed at the latest when the next text starts or the run ends."""
        import io

        from sitl.replay import LiveStatus, statustexts

        long_text, even_text = "GNSS outage: " + "x" * 107, "y" * 100
        received = self._received([long_text, "short one", even_text])
        assert len(received) == 6
        stream = io.StringIO()
        live = LiveStatus(from_scenario_stub(), stream=stream)
        for r in received:
            live.on_rx(r)
        live.done()
        assert stream.getvalue().splitlines() == [f"[service] {long_text}", "[service] short one",
                                                  f"[service] {even_text}"]
        assert statustexts(received) == [f"4: {long_text}", "4: short one", f"4: {even_text}"]

    def test_help_states_the_default_output_folder(self, capsys: pytest.CaptureFixture[str]) -> None:
        """`sitl replay --help` says where the files go without --out."""
        from sitl.cli import main

        with pytest.raises(SystemExit):
            main(["replay", "--help"])
        assert "default out/replay" in " ".join(capsys.readouterr().out.split())

    def test_replay_md_synopsis_lists_every_option(self) -> None:
        """Every option of `sitl replay` appears in docs/replay.md's synopsis block (--fault was missing)."""
        import argparse
        import re

        from sitl.replay import add_arguments

        doc = (Path(__file__).resolve().parents[2] / "docs" / "replay.md").read_text(encoding="utf-8")
        synopsis = doc.split("```", 2)[1]
        parser = argparse.ArgumentParser()
        add_arguments(parser)
        options = {o for a in parser._actions for o in a.option_strings if o.startswith("--") and o != "--help"}
        missing = {o for o in options if not re.search(re.escape(o) + r"\b", synopsis)}
        assert not missing, f"docs/replay.md synopsis lacks {sorted(missing)}"


def from_scenario_stub() -> ReplayInput:
    """A ReplayInput with nothing in it: the live view needs one only for position lines."""
    ref = Reference("gnss", np.zeros(1, np.int64), np.zeros((1, 3)), None)
    return ReplayInput("stub", [], [], [], None, "ardupilot", ref, [])
