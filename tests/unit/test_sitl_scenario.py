"""sitl.scenario: shipped scenarios load; bad files are refused naming the key, the value and the expectation."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

import pytest

from sitl.scenario import SCENARIO_DIR, ScenarioError, list_scenarios, load_scenario, parse_scenario
from sitl.simulate_cli import add_arguments  # noqa: F401  (the command module imports cleanly)

REQUIRED = ["hover-jam15", "cruise-jam15", "cruise-jam60", "figure8-jam60", "ardupilot-cruise-jam30"]


def _base() -> dict[str, Any]:
    return tomllib.loads((SCENARIO_DIR / "cruise-jam15.toml").read_text(encoding="utf-8"))


def _error(data: dict[str, Any]) -> str:
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(data, source="bad.toml")
    return str(exc.value)


class TestShipped:
    def test_required_scenarios_exist_and_load(self) -> None:
        """Every scenario the issue names is shipped and valid."""
        names = list_scenarios()
        for name in REQUIRED:
            assert name in names
            sc = load_scenario(name)
            assert sc.name == name and sc.outages and sc.duration_s <= 160.0

    def test_ardupilot_scenario_uses_autopilot_rates(self) -> None:
        """The ArduPilot-style scenario has a 50 Hz IMU and a 5 Hz metre-level GNSS."""
        sc = load_scenario("ardupilot-cruise-jam30")
        assert (sc.imu.rate_hz, sc.gnss.rate_hz, sc.gnss.cls, sc.gnss.fix_type) == (50.0, 5.0, "autopilot", 3)

    def test_outage_durations_and_convergence_time(self) -> None:
        """Each scenario flies 60 s before its outage and at least 30 s after it."""
        for name, dur in [("hover-jam15", 15), ("cruise-jam15", 15), ("cruise-jam60", 60), ("figure8-jam60", 60),
                          ("ardupilot-cruise-jam30", 30)]:
            sc = load_scenario(name)
            o = sc.outages[0]
            assert (o.start_s, o.duration_s) == (60.0, dur)
            assert sc.duration_s - o.end_s >= 30.0

    def test_load_by_path(self, tmp_path: Path) -> None:
        """A scenario file elsewhere loads by its path (its name need not match the file name)."""
        p = tmp_path / "mine.toml"
        p.write_text((SCENARIO_DIR / "hover-jam15.toml").read_text(encoding="utf-8"), encoding="utf-8")
        assert load_scenario(p).name == "hover-jam15"
        assert load_scenario(str(p)).source == str(p)


class TestValidation:
    def test_unknown_top_level_key(self) -> None:
        """A misspelt key is an error listing the allowed keys."""
        d = _base()
        d["sed"] = 3
        msg = _error(d)
        assert "unknown key 'sed'" in msg and "seed" in msg and "bad.toml" in msg

    def test_unknown_sensor_key(self) -> None:
        """Unknown keys inside sensor tables are refused too (no silent default)."""
        d = _base()
        d["imu"]["acc_noise_densty"] = 0.001
        assert "[imu]: unknown key 'acc_noise_densty'" in _error(d)
        d = _base()
        d["imu"]["vibration"] = {"rotor_rmp": 1500}
        assert "[imu].vibration: unknown key 'rotor_rmp'" in _error(d)

    def test_wrong_type(self) -> None:
        """A string where a number belongs names the key, the value and its type."""
        d = _base()
        d["gnss"]["rate_hz"] = "20"
        msg = _error(d)
        assert "[gnss]: rate_hz: expected a finite number, got '20' (str)" in msg
        d = _base()
        d["vehicle"]["lever_arm_body_m"] = [0.1, 0.2]
        assert "lever_arm_body_m: expected a list of 3 finite numbers, got [0.1, 0.2] (list)" in _error(d)
        d = _base()
        d["imu"]["vibration"] = {"enabled": 1}
        assert "enabled: expected true or false, got 1 (int)" in _error(d)

    def test_negative_duration(self) -> None:
        """A segment with a negative duration is refused with its index."""
        d = _base()
        d["segments"][2]["duration_s"] = -5.0
        assert "segments[2]: duration_s: expected a number > 0, got -5.0 (float)" in _error(d)

    def test_outage_outside_the_flight(self) -> None:
        """An outage ending after the last segment is refused."""
        d = _base()
        d["outages"][0]["start_s"] = 100.0
        msg = _error(d)
        assert "outages[0]" in msg and "outside the flight" in msg and "105" in msg

    def test_overlapping_outages(self) -> None:
        """Two outage windows must not overlap (including the first one's recovery)."""
        d = _base()
        d["outages"].append(dict(d["outages"][0], start_s=68.0))
        assert "after the previous outage" in _error(d)

    def test_bad_choices(self) -> None:
        """Unknown segment kinds, outage profiles and sensor classes list the valid ones."""
        d = _base()
        d["segments"][0]["kind"] = "loop"
        assert "kind: expected one of 'hover', 'straight', 'turn', got 'loop'" in _error(d)
        d = _base()
        d["outages"][0]["profile"] = "spoof"
        assert "profile: expected one of 'repeat', 'silence', 'zeros'" in _error(d)
        d = _base()
        d["gnss"]["class"] = "rtk"
        assert "class: expected one of 'rt2', 'autopilot'" in _error(d)

    def test_turn_needs_one_rate(self) -> None:
        """A turn needs exactly one of turn_rate_dps and heading_change_deg; hover refuses speed_mps."""
        d = _base()
        d["segments"][2]["turn_rate_dps"] = 5.0
        assert "exactly one of turn_rate_dps or heading_change_deg" in _error(d)
        d = _base()
        d["segments"][0]["speed_mps"] = 3.0
        assert "segments[0]: unknown key 'speed_mps'" in _error(d)

    def test_impossible_manoeuvre(self) -> None:
        """A turn that needs more tilt than the helicopter's limit is refused with the tilt and time."""
        d = _base()
        d["segments"][2]["heading_change_deg"] = 900.0
        msg = _error(d)
        assert "deg of tilt" in msg and "max_tilt_deg" in msg

    def test_missing_required(self) -> None:
        """Missing origin latitude or segments are named."""
        d = _base()
        del d["origin"]["lat_deg"]
        assert "[origin]: lat_deg: required key is missing" in _error(d)
        d = _base()
        d["segments"] = []
        assert "segments: expected a non-empty array" in _error(d)

    def test_missing_file_and_bad_toml(self, tmp_path: Path) -> None:
        """An unknown name lists the known scenarios; broken TOML says so."""
        with pytest.raises(ScenarioError, match=r"known scenarios: .*hover-jam15"):
            load_scenario("no-such-flight")
        p = tmp_path / "broken.toml"
        p.write_text("name = \n", encoding="utf-8")
        with pytest.raises(ScenarioError, match="not valid TOML"):
            load_scenario(p)
