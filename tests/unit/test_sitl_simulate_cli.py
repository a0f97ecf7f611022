"""`sitl simulate`: writes the truth and sensor streams of a scenario as CSV, NPZ and JSON."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from sitl.cli import main


class TestSimulateCommand:
    def test_writes_streams_that_match_the_flight(self, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
        """The command writes every stream with one row per sample and the outage window."""
        # GIVEN the ArduPilot-rate scenario (50 Hz IMU, 5 Hz GNSS, 120 s)
        out = tmp_path / "flight"
        # WHEN simulated with seed 4
        rc = main(["simulate", "ardupilot-cruise-jam30", "--seed", "4", "--out", str(out)])
        # THEN files and counts are consistent
        assert rc == 0
        assert "ardupilot-cruise-jam30 seed 4" in capsys.readouterr().out
        meta = json.loads((out / "meta.json").read_text(encoding="utf-8"))
        assert meta["counts"] == {"truth": 6001, "imu": 6001, "ahrs": 6001, "gnss": 601, "baro": 2401, "outages": 1}
        with (out / "imu.csv").open(encoding="utf-8") as fh:
            rows = list(csv.reader(fh))
        assert rows[0] == ["t_us", "acc_x_mps2", "acc_y_mps2", "acc_z_mps2", "gyro_x_radps", "gyro_y_radps",
                           "gyro_z_radps"]
        assert len(rows) == 6002 and int(rows[2][0]) - int(rows[1][0]) == 20000
        with (out / "outages.csv").open(encoding="utf-8") as fh:
            assert list(csv.reader(fh))[1] == ["70000000", "100000000"]
        npz = np.load(out / "flight.npz")
        assert npz["imu_acc_body_mps2"].shape == (6001, 3)
        assert float(npz["imu_acc_body_mps2"][0, 0]) == pytest.approx(float(rows[1][1]))
        assert np.all(npz["gnss_fix_type"][(npz["gnss_t_us"] >= 70_000_000) & (npz["gnss_t_us"] < 100_000_000)] == 1)

    def test_writes_the_barometer(self, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
        """baro.csv and flight.npz hold the barometer at 20 Hz, through the outage, as SCALED_PRESSURE carries it."""
        from estimator.baro import pressure_altitude_m

        # GIVEN the ArduPilot-rate scenario, simulated with seed 4
        out = tmp_path / "flight"
        assert main(["simulate", "ardupilot-cruise-jam30", "--seed", "4", "--out", str(out)]) == 0
        # WHEN the barometer files are read back
        with (out / "baro.csv").open(encoding="utf-8") as fh:
            rows = list(csv.reader(fh))
        npz = np.load(out / "flight.npz")
        # THEN one row per 50 ms sample, the outage [70, 100) s included, and pressure and altitude agree
        assert rows[0] == ["t_us", "alt_m", "press_hpa"] and len(rows) == 2402
        t_us = npz["baro_t_us"]
        assert set(np.diff(t_us).tolist()) == {50_000}
        assert int(((t_us >= 70_000_000) & (t_us < 100_000_000)).sum()) == 600
        assert float(rows[1][1]) == float(npz["baro_alt_m"][0])
        assert pressure_altitude_m(float(rows[1][2]) * 100.0) == float(rows[1][1])
        assert json.loads((out / "meta.json").read_text(encoding="utf-8"))["baro_rate_hz"] == 20.0

    def test_one_time_axis_for_outages(self, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
        """The scenario's outage (start_s 60 of flight time, start_time_s 10) is 70 s wherever it is printed:
        simulate's line, outages.csv, meta.json and the replay score, each saying it is the sensor clock."""
        from sitl.replay_source import from_scenario
        from sitl.scoring import Estimates, score, table

        out = tmp_path / "flight"
        assert main(["simulate", "ardupilot-cruise-jam30", "--out", str(out)]) == 0
        line = capsys.readouterr().out
        assert "outages [70, 100) s on the sensor clock (= the scenario's flight time + start_time_s 10 s)" in line
        with (out / "outages.csv").open(encoding="utf-8") as fh:
            start_us, end_us = (int(v) for v in list(csv.reader(fh))[1])
        meta = json.loads((out / "meta.json").read_text(encoding="utf-8"))
        assert meta["outages_s"] == [[start_us / 1e6, end_us / 1e6]] == [[70.0, 100.0]]
        assert "sensor clock" in meta["time_axis"]
        sc = score(from_scenario("ardupilot-cruise-jam30", seed=1), Estimates.empty())
        assert [(o.start_s, o.duration_s) for o in sc.outages] == [(70.0, 30.0)]
        assert "sensor clock" in sc.clock and "| start s (sensor clock) |" in table(sc)
        assert "| 1 | 70.0 | 30.0 |" in table(sc)

    def test_out_defaults_to_a_documented_folder(
        self, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
    ) -> None:
        """README's `sitl simulate SCENARIO` (no --out) works: out/simulate/NAME-seedN, said in the output."""
        monkeypatch.chdir(tmp_path)
        assert main(["simulate", "ardupilot-cruise-jam30"]) == 0
        out = Path("out/simulate/ardupilot-cruise-jam30-seed1")
        assert str(out) in capsys.readouterr().out
        assert (tmp_path / out / "imu.csv").is_file() and (tmp_path / out / "meta.json").is_file()

    def test_bad_scenario_is_a_clear_error(self, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
        """An unknown scenario exits 2 with the list of known ones."""
        assert main(["simulate", "nope", "--out", str(tmp_path)]) == 2
        assert "known scenarios" in capsys.readouterr().err
