"""The PX4 harness's own logic, without the firmware: missions, PX4's local frame, parameter encoding, scoring."""

from __future__ import annotations

import math
import struct
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from sitl.ap_scenario import ApScenarioError, Limits, list_px4_scenarios, load_px4_scenario, parse_ap_scenario
from sitl.ardupilot import Live, Track, check_limits, score_tracks, table
from sitl.px4 import (
    MAV_PARAM_TYPE_INT32,
    MAV_PARAM_TYPE_REAL32,
    find_tarball,
    latlon_from_ne_px4,
    ne_from_latlon_px4,
    param_float,
    param_value,
    pre_window_rms_m,
    px4_mode_name,
    udp_ports,
)

STEPS: list[dict[str, Any]] = [{"goto_ned_m": [10.0, 0.0, -15.0], "until": "arrived"},
                               {"inject": "gps off", "window": "start", "for_s": 30.0},
                               {"inject": "gps ok", "window": "end", "for_s": 10.0}]


class TestMissions:
    """The PX4 missions use the ArduPilot format, strictly, plus failure injection."""

    def test_shipped_missions_parse(self) -> None:
        assert {"px4-loss30", "px4-inject30"} <= set(list_px4_scenarios())
        loss = load_px4_scenario("px4-loss30")
        assert loss.steps[1].set_params == {"SIM_GPS_USED": 0.0} and loss.steps[2].set_params == {"SIM_GPS_USED": 10}
        inj = load_px4_scenario("px4-inject30")
        assert inj.steps[1].inject == (4, 1) and inj.steps[2].inject == (4, 0)  # FAILURE_UNIT_SENSOR_GPS, OFF/OK
        assert inj.params["SYS_FAILURE_EN"] == 1
        for sc in (loss, inj):
            assert sc.limits == Limits(rms_m=2.0, end_from_waypoint_m=3.0, return_jump_m=2.0)  # issue 18

    def test_injection_parses(self) -> None:
        sc = parse_ap_scenario({"steps": STEPS}, autopilot="px4")
        assert [s.inject for s in sc.steps] == [None, (4, 1), (4, 0)]

    @pytest.mark.parametrize("bad, message", [
        ({"steps": STEPS, "takeof_alt_m": 10}, "unknown key"),
        ({"steps": [STEPS[0], {**STEPS[1], "inject": "gps of"}, STEPS[2]]}, "UNIT TYPE"),
        ({"steps": [STEPS[0], {**STEPS[1], "inject": "gnss off"}, STEPS[2]]}, "UNIT TYPE"),
        ({"steps": [STEPS[0], {**STEPS[1], "injet": "gps off"}, STEPS[2]]}, "unknown key"),
        ({"steps": [STEPS[0], {"set": {"sim_gps_used": 0}, "window": "start"}, STEPS[2]]}, "not a PX4 parameter"),
        ({"steps": STEPS, "ci": {"rms": 2}}, "unknown key"),
    ])
    def test_a_typo_is_an_error(self, bad: dict[str, Any], message: str) -> None:
        with pytest.raises(ApScenarioError, match=message):
            parse_ap_scenario(bad, autopilot="px4")

    def test_injection_is_px4_only(self) -> None:
        """ArduPilot's missions have no MAV_CMD_INJECT_FAILURE step: a stray ``inject`` is an unknown key there."""
        with pytest.raises(ApScenarioError, match="unknown key"):
            parse_ap_scenario({"steps": STEPS})

    def test_unknown_mission_names_the_known_ones(self) -> None:
        with pytest.raises(ApScenarioError, match=r"PX4 mission 'px4-los30' not found.*px4-loss30"):
            load_px4_scenario("px4-los30")


class TestFrame:
    """PX4's local frame is an azimuthal equidistant projection on a 6371 km sphere, not a WGS84 tangent plane."""

    ORIGIN = (47.3977436, 8.545594)

    def test_round_trip(self) -> None:
        for n, e in ((40.0, 0.0), (40.0, 40.0), (-1234.5, 987.6), (0.0, 0.0)):
            lat, lon = latlon_from_ne_px4(self.ORIGIN, n, e)
            n2, e2 = ne_from_latlon_px4(self.ORIGIN, lat, lon)
            assert abs(float(n2) - n) < 1e-6 and abs(float(e2) - e) < 1e-6

    def test_a_degree_of_latitude_on_the_sphere(self) -> None:
        n, e = ne_from_latlon_px4(self.ORIGIN, self.ORIGIN[0] + 0.001, self.ORIGIN[1])
        assert float(n) == pytest.approx(6371000.0 * math.radians(0.001), rel=1e-9) and abs(float(e)) < 1e-9

    def test_differs_from_the_wgs84_tangent_plane_east(self) -> None:
        """At 47.4 deg the sphere's east scale is 0.29 % short of WGS84's (prime vertical 6 389.7 km)."""
        from estimator.geodesy import Origin, ned_from_geodetic

        lat, lon = self.ORIGIN[0], self.ORIGIN[1] + 0.01
        _, e_px4 = ne_from_latlon_px4(self.ORIGIN, lat, lon)
        ned = ned_from_geodetic(Origin.from_deg(lat, self.ORIGIN[1], 489.0), math.radians(lat), math.radians(lon),
                                489.0, "wgs84")
        assert (float(ned[1]) - float(e_px4)) / float(e_px4) == pytest.approx(0.0029, abs=0.0002)


class TestParams:
    """INT32 parameters travel bytewise in PARAM_SET's float field (PX4), REAL32 as themselves."""

    def test_int32_bytewise(self) -> None:
        raw = param_float(5, MAV_PARAM_TYPE_INT32)
        assert struct.pack("<f", raw) == struct.pack("<i", 5)
        assert raw != 5.0 and param_value(raw, MAV_PARAM_TYPE_INT32) == 5.0
        assert param_value(param_float(-1, MAV_PARAM_TYPE_INT32), MAV_PARAM_TYPE_INT32) == -1.0

    def test_a_float_cast_would_store_a_different_int(self) -> None:
        """docs/autopilot-setup.md: a float 5.0 read bytewise is 1084227584."""
        assert param_value(5.0, MAV_PARAM_TYPE_INT32) == 1084227584

    def test_real32_and_non_integers(self) -> None:
        assert param_float(0.25, MAV_PARAM_TYPE_REAL32) == 0.25
        with pytest.raises(RuntimeError, match="not an integer"):
            param_float(2.5, MAV_PARAM_TYPE_INT32)


def test_modes_and_ports() -> None:
    """PX4's custom mode (main << 16 | sub << 24) and SITL instance N's UDP ports."""
    assert px4_mode_name((4 << 16) | (3 << 24)) == "AUTO.LOITER"
    assert px4_mode_name((4 << 16) | (6 << 24)) == "AUTO.LAND"
    assert px4_mode_name(3 << 16) == "POSCTL"
    assert udp_ports(3) == {"gcs": 18573, "onboard_local": 14583, "onboard": 14543}
    with pytest.raises(RuntimeError, match=r"only 0\.\.9"):
        udp_ports(10)  # px4-rc.mavlink sends every onboard link from instance 10 on to 14549


def test_find_tarball(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    (tmp_path / "px4-sitl.tar.gz").write_bytes(b"")
    monkeypatch.setenv("PX4_SITL", str(tmp_path))
    assert find_tarball() == (tmp_path / "px4-sitl.tar.gz").resolve()
    assert find_tarball(str(tmp_path / "px4-sitl.tar.gz")) == (tmp_path / "px4-sitl.tar.gz").resolve()


def _flight(err_ekf_m: float, err_comp_m: float, valid_from_s: float = 0.0) -> tuple[Live, dict[str, Track]]:
    """A 100 s flight along north at 1 m/s; the window is 40-70 s; EKF2 and the companion off by fixed errors
    east in the window (0.1 m outside); EKF2 invalid from ``valid_from_s`` on if > 0."""
    t = np.arange(0.0, 100.0, 0.1)
    truth = np.column_stack([t, np.zeros_like(t), np.full_like(t, -15.0)])
    inw = (t >= 40.0) & (t <= 70.0)
    live = Live(window=[40.0, 70.0], window_goto_ned_m=(70.0, 0.0, -15.0), completed=True)

    def off(err: float) -> np.ndarray:
        east: np.ndarray = np.where(inw, err, 0.1)
        out: np.ndarray = truth + np.column_stack([np.zeros_like(t), east, np.zeros_like(t)])
        return out

    return live, {"truth": Track(t, truth), "ekf2": Track(t, off(err_ekf_m)), "companion": Track(t, off(err_comp_m))}


class TestScore:
    """EKF2 and the companion scored as on ArduPilot, with EKF2's xy_valid as its health."""

    def test_good_flight_meets_the_issue(self) -> None:
        live, tr = _flight(0.5, 0.4)
        sc = load_px4_scenario("px4-loss30")
        s = score_tracks(sc, live, tr["truth"], tr["ekf2"], tr["companion"], np.ones(len(tr["ekf2"].t_s), bool),
                         baseline=False, speedup=1.0, ekf_name="EKF2")
        assert s.ekf3 is not None and s.ekf3.rms_m == pytest.approx(0.5, abs=1e-9)
        assert s.companion is not None and s.companion.return_jump_m == pytest.approx(0.3, abs=1e-9)
        assert s.end_from_waypoint_m == pytest.approx(0.0, abs=1e-9)
        assert check_limits(s, sc.limits) == []
        assert "EKF2 + companion" in table(s) and "| EKF2 |" in table(s)
        assert pre_window_rms_m(tr, "ekf2", 40.0) == pytest.approx(0.1)

    def test_invalid_local_position_and_failsafe_are_counted(self) -> None:
        live, tr = _flight(5.0, 5.0)
        t = tr["ekf2"].t_s
        live.add(45.0, "failsafe", "Failsafe activated", echo=False)
        s = score_tracks(load_px4_scenario("px4-loss30"), live, tr["truth"], tr["ekf2"], None, t < 45.0,
                         baseline=True, speedup=1.0, ekf_name="EKF2")
        assert s.ekf3_unhealthy_s == pytest.approx(25.0, abs=0.2)
        assert s.ekf3_error_at_failsafe_m == pytest.approx(5.0)
        missed = check_limits(s, load_px4_scenario("px4-loss30").limits)
        assert any("failsafe at 45.0" in m for m in missed)
        assert any("EKF2 without a good horizontal position for 25" in m for m in missed)
        assert any("RMS over the window 5.00 m > 2 m" in m for m in missed)
        assert "EKF2 alone" in table(s)


def test_pre_window_limit() -> None:
    """[ci] can hold EKF2 to its accuracy before the GNSS event (what fusing our estimate must not spoil)."""
    live, tr = _flight(0.5, 0.4)
    sc = load_px4_scenario("px4-loss30")
    s = score_tracks(sc, live, tr["truth"], tr["ekf2"], tr["companion"], np.ones(len(tr["ekf2"].t_s), bool),
                     baseline=False, speedup=1.0, ekf_name="EKF2")
    assert s.ekf3_pre_window_rms_m == pytest.approx(0.1)
    assert check_limits(s, Limits(pre_window_rms_m=0.2)) == []
    assert any("0.10 m RMS before the GNSS event > 0.05 m" in m for m in check_limits(s, Limits(pre_window_rms_m=0.05)))


def test_ci_limits_of_px4_loss30_hold_the_safety_behaviour() -> None:
    """px4-loss30's [ci]: the service stops vouching at the outage start on a PX4, so EKF2 must fail safe before
    15 m of error and never call its position good at 50 m; and it must be within 1.5 m before the loss."""
    sc = load_px4_scenario("px4-loss30")
    ok = np.ones(1000, bool)

    def scored(err_ekf_m: float, failsafe_at_s: float | None) -> list[str]:
        live, tr = _flight(err_ekf_m, 0.3)
        if failsafe_at_s is not None:
            live.add(failsafe_at_s, "failsafe", "Failsafe activated", echo=False)
        s = score_tracks(sc, live, tr["truth"], tr["ekf2"], tr["companion"], ok, baseline=False, speedup=1.0,
                         ekf_name="EKF2")
        return check_limits(s, sc.ci_limits)

    assert scored(5.0, 46.0) == []  # as flown: Failsafe +6.2 s at 5.1 m
    assert any("did not fail safe" in m for m in scored(5.0, None))  # vouched through: a flyaway
    assert any("m of error > 15 m" in m for m in scored(40.0, 46.0))  # failed safe too late
    live, tr = _flight(5.0, 0.3)
    live.add(46.0, "failsafe", "Failsafe activated", echo=False)
    live.completed, live.abort_reason = False, "timed out"
    s2 = score_tracks(sc, live, tr["truth"], tr["ekf2"], tr["companion"], None, baseline=False, speedup=1.0,
                      ekf_name="EKF2")
    assert any("not completed" in m for m in check_limits(s2, sc.ci_limits))
