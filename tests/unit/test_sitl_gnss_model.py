"""sitl.gnss_model: healthy receiver statistics and the jamming profiles (degrade, repeat, silence, zeros, recovery)."""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
import pytest

from estimator.geodesy import fix_from_geodetic
from estimator.types import FixType, GnssGeodetic
from sitl.scenario import Outage, Scenario, load_scenario
from sitl.sim import SimFlight, simulate


@functools.cache
def _flight(profile: str, *, jump_m: float = 0.0, gnss_class: str = "rt2", seed: int = 1) -> SimFlight:
    sc = load_scenario("hover-jam15")
    gnss = sc.gnss if gnss_class == "rt2" else dataclasses.replace(
        load_scenario("ardupilot-cruise-jam30").gnss)
    out = Outage(start_s=60.0, duration_s=15.0, profile=profile, degrade_s=3.0, dop_peak=6.0, recovery_s=5.0,
                 jump_m=jump_m, jump_tau_s=4.0)
    sc2: Scenario = dataclasses.replace(sc, outages=(out,), gnss=gnss)
    return simulate(sc2, seed)


def _split(f: SimFlight) -> tuple[list[GnssGeodetic], list[GnssGeodetic], list[GnssGeodetic]]:
    start, end = f.outages[0]
    before = [g for g in f.gnss if g.t_us < start]
    inside = [g for g in f.gnss if start <= g.t_us < end]
    after = [g for g in f.gnss if g.t_us >= end]
    return before, inside, after


def _pos_err(f: SimFlight, reports: list[GnssGeodetic]) -> np.ndarray:
    t = np.array([g.t_us for g in reports])
    kin = f.kinematics(t)
    ant = kin.pos_ned_m + np.einsum("nij,j->ni", kin.rot_ned_from_body, f.lever_arm_body_m)
    pos = np.array([fix_from_geodetic(f.origin, g).pos_ned_m for g in reports], dtype=np.float64)
    out: np.ndarray = pos - ant
    return out


class TestHealthy:
    def test_rt2_reports_cm_level_rtk_fixes_at_20hz(self) -> None:
        """RT2 class: 20 Hz, RTK fixed, cm-level error, reported accuracy of the same order."""
        f = _flight("repeat")
        healthy = [g for g in f.gnss if (g.t_us - f.t0_us) < 55e6]
        dt = np.diff([g.t_us for g in healthy])
        assert set(dt.tolist()) == {50000}
        assert {g.fix_type for g in healthy} == {FixType.RTK_FIXED}
        err = _pos_err(f, healthy)
        rms_h = float(np.sqrt(np.mean(err[:, :2] ** 2)))
        assert 0.003 < rms_h < 0.03
        assert np.median([g.h_acc_m for g in healthy]) == pytest.approx(1.2 * np.hypot(0.008, 0.005), rel=0.2)
        assert all(12 <= g.num_sats <= 17 and 0.5 < g.hdop < 1.0 and g.vdop > g.hdop for g in healthy)

    def test_autopilot_class_has_metre_level_correlated_error(self) -> None:
        """Autopilot class: 5 Hz 3D fixes with a slowly varying metre-level error."""
        f = _flight("repeat", gnss_class="autopilot")
        healthy = [g for g in f.gnss if (g.t_us - f.t0_us) < 55e6]
        assert len(healthy) == pytest.approx(55 * 5, abs=1)
        assert {g.fix_type for g in healthy} == {FixType.FIX_3D}
        err = _pos_err(f, healthy)
        step = np.diff(err[:, 0])
        assert np.std(step) < 0.4 * np.std(err[:, 0]) + 0.25  # correlated: epoch-to-epoch change is small
        assert 0.1 < np.sqrt(np.mean(err[:, :2] ** 2)) < 3.0

    def test_velocity_is_the_antenna_velocity_plus_noise(self) -> None:
        """Reported velocity matches the antenna velocity (lever arm x body rate included) to noise level."""
        f = _flight("repeat")
        healthy = [g for g in f.gnss if (g.t_us - f.t0_us) < 55e6]
        t = np.array([g.t_us for g in healthy])
        i = np.searchsorted(f.gnss_truth.t_s, f.flight_s(t) - 1e-9)
        vel = np.array([g.vel_ned_mps for g in healthy])
        err = vel - f.gnss_truth.vel_ant_ned_mps[i]
        assert np.std(err[:, 0]) == pytest.approx(0.02, rel=0.15)

    def test_latency_stamps_reports_after_the_solution_time(self) -> None:
        """With latency_s the report is stamped later than the solution it carries, and says so in age_s."""
        sc = load_scenario("cruise-jam15")
        sc2 = dataclasses.replace(sc, gnss=dataclasses.replace(sc.gnss, latency_s=0.1), outages=())
        f = simulate(sc2, 1)
        g = f.gnss[600]  # 30 s in, flying at 8 m/s
        assert g.t_us == f.t0_us + 30_100_000 and g.age_s == pytest.approx(0.1)
        kin = f.kinematics(np.array([g.t_us - 100_000]))
        ant = kin.pos_ned_m[0] + kin.rot_ned_from_body[0] @ f.lever_arm_body_m
        pos = fix_from_geodetic(f.origin, g).pos_ned_m
        assert pos is not None and np.linalg.norm(pos - ant) < 0.1


class TestOutageProfiles:
    def test_dop_rises_and_noise_grows_before_the_loss(self) -> None:
        """In the 3 s before the outage HDOP climbs toward dop_peak and the fix type steps down."""
        f = _flight("repeat")
        start, _ = f.outages[0]
        deg = [g for g in f.gnss if start - 3_000_000 <= g.t_us < start]
        hdop = np.array([g.hdop for g in deg])
        assert hdop[0] < 1.0 and hdop[-1] > 5.0
        assert np.all(np.diff(hdop) >= -0.02)
        assert deg[0].fix_type == FixType.RTK_FIXED and deg[-1].fix_type == FixType.FIX_3D
        assert deg[-1].h_acc_m > 5 * deg[0].h_acc_m
        assert deg[-1].num_sats < deg[0].num_sats

    def test_repeat_keeps_the_last_known_position_with_no_fix(self) -> None:
        """'repeat': reports keep coming, frozen at the last known solution, fix type 1, DOP 99.99."""
        f = _flight("repeat")
        before, inside, _ = _split(f)
        last = before[-1]
        assert len(inside) == 15 * 20
        assert all((g.lat_deg, g.lon_deg, g.alt_m) == (last.lat_deg, last.lon_deg, last.alt_m) for g in inside)
        assert last.vel_ned_mps is not None
        assert all(g.vel_ned_mps is not None and np.array_equal(g.vel_ned_mps, last.vel_ned_mps) for g in inside)
        assert {g.fix_type for g in inside} == {FixType.NO_FIX}
        assert all(g.hdop == 99.99 and g.num_sats <= 3 for g in inside)
        # meanwhile the helicopter moved (hover wander), so the frozen position goes stale
        stale = _pos_err(f, inside)
        assert np.abs(stale[-1, :2]).max() > 0.3

    def test_silence_sends_nothing_then_resumes(self) -> None:
        """'silence': no report inside the window; reports resume at the first epoch after it."""
        f = _flight("silence")
        before, inside, after = _split(f)
        assert inside == []
        assert after[0].t_us == f.outages[0][1]
        assert before[-1].t_us == f.outages[0][0] - 50_000

    def test_zeros_report_no_gps(self) -> None:
        """'zeros': lat/lon/alt zero, zero velocity, fix type 0 (no GPS)."""
        f = _flight("zeros")
        _, inside, _ = _split(f)
        assert len(inside) == 300
        assert all(g.lat_deg == 0.0 and g.lon_deg == 0.0 and g.alt_m == 0.0 for g in inside)
        assert all(g.fix_type == FixType.NO_GPS and not np.any(g.vel_ned_mps) for g in inside)

    def test_recovery_with_gradual_dop_fall_and_position_jump(self) -> None:
        """After the window DOP falls back over recovery_s and the first fix is jump_m off, decaying."""
        f = _flight("repeat", jump_m=3.0)
        _, _, after = _split(f)
        hdop = np.array([g.hdop for g in after[:100]])
        assert hdop[0] > 5.0 and hdop[-1] < 1.0
        assert np.all(np.diff(hdop) <= 0.02)
        # the jump is what the same receiver (same seed) reports in addition to its no-jump error
        _, _, plain = _split(_flight("repeat"))
        jump = _pos_err(f, after[:400]) - _pos_err(f, plain[:400])
        h = np.linalg.norm(jump[:, :2], axis=1)
        assert h[0] == pytest.approx(3.0, abs=1e-6)
        assert h[200] == pytest.approx(3.0 * np.exp(-10.0 / 4.0), abs=1e-3)  # decays with jump_tau_s
        assert np.abs(jump[:, 2]).max() < 1e-6
        assert after[0].fix_type == FixType.FIX_3D and after[-1].fix_type == FixType.RTK_FIXED

    def test_lost_rtk_falls_back_to_metre_level_solutions(self) -> None:
        """While RTK is lost (float/DGPS/3D) the error is metre-level and h_acc says so."""
        errs, accs = [], []
        for seed in range(1, 7):
            f = _flight("repeat", seed=seed)
            start, end = f.outages[0]
            fallback = [g for g in f.gnss if start - 1_000_000 <= g.t_us < start or end <= g.t_us < end + 1_000_000]
            assert {g.fix_type for g in fallback} == {FixType.FIX_3D}
            errs.append(_pos_err(f, fallback)[:, 0])
            accs += [g.h_acc_m for g in fallback]
        assert 0.7 < float(np.std(np.concatenate(errs))) < 3.0
        assert 1.5 < float(np.median(accs)) < 3.0

    def test_shipped_scenarios_use_the_profiles(self) -> None:
        """The shipped 60 s scenarios cover 'repeat' with a recovery jump and 'silence'."""
        assert load_scenario("cruise-jam60").outages[0].jump_m > 0
        assert load_scenario("figure8-jam60").outages[0].profile == "silence"
        assert load_scenario("cruise-zeros15").outages[0].profile == "zeros"
