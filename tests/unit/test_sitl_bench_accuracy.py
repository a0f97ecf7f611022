"""sitl.bench_accuracy: references, the filter driver and the Table I formatting behave as documented."""

from __future__ import annotations

import dataclasses
import functools
import math
from pathlib import Path

import numpy as np
import pytest

from estimator.geodesy import fix_from_geodetic
from estimator.types import FixType
from sitl.bench_accuracy import (
    FilterRun,
    acceptance,
    aggregate,
    consistency,
    horizontal_errors,
    improvement,
    markdown,
    reference_dr,
    reference_hold,
    run_filter,
    variant_config,
)
from sitl.cli import main
from sitl.scenario import SCENARIO_DIR, Outage, Segment, load_scenario
from sitl.sim import SimFlight, simulate


@functools.cache
def _short_flight(perfect_imu: bool = False) -> SimFlight:
    """25 s of hover-jam15 with a 5 s 'repeat' outage at 15 s."""
    sc = load_scenario("hover-jam15")
    imu = sc.imu
    if perfect_imu:
        imu = dataclasses.replace(
            imu, acc_noise_density_mps2_rthz=0.0, acc_turn_on_bias_mps2=0.0, acc_bias_rw_mps2_rts=0.0,
            acc_bias_instability_mps2=0.0, acc_quant_mps2=0.0, gyro_noise_density_radps_rthz=0.0,
            gyro_turn_on_bias_radps=0.0, gyro_bias_rw_radps_rts=0.0, gyro_bias_instability_radps=0.0,
            gyro_quant_radps=0.0, vibration=dataclasses.replace(imu.vibration, enabled=False))
    sc = dataclasses.replace(sc, segments=(Segment(kind="hover", duration_s=25.0),), imu=imu,
                             outages=(Outage(start_s=15.0, duration_s=5.0, profile="repeat", degrade_s=1.0,
                                             recovery_s=2.0, repeat_fix_type=3),))
    return simulate(sc, 2)


class TestReferences:
    def test_free_dr_from_the_true_state_is_exact_with_a_perfect_imu(self) -> None:
        """Free DR integrates from the true state: with a perfect IMU it stays on the truth."""
        f = _short_flight(perfect_imu=True)
        a, b = f.outages[0]
        t, pos, _ = reference_dr(f, a, b)
        sel = (f.truth.t_us >= a) & (f.truth.t_us < b)
        assert np.array_equal(t, f.truth.t_us[sel])
        assert np.abs(pos - f.truth.pos_ned_m[sel]).max() < 1e-3

    def test_free_dr_drifts_with_the_real_imu(self) -> None:
        """With MTi errors the same DR drifts away (the reference is not trivially zero)."""
        f = _short_flight()
        a, b = f.outages[0]
        _, pos, _ = reference_dr(f, a, b)
        sel = (f.truth.t_us >= a) & (f.truth.t_us < b)
        assert horizontal_errors(pos, f.truth.pos_ned_m[sel])["final"] > 0.05

    def test_hold_is_the_last_good_fix_before_the_outage(self) -> None:
        """The hold reference is the last healthy fix before the window, moved to the IMU by the lever arm."""
        f = _short_flight()
        a, _ = f.outages[0]
        last = [g for g in f.gnss if g.t_us < a and g.fix_type >= FixType.FIX_3D][-1]
        assert last.t_us == a - 50_000
        kin = f.kinematics(np.array([last.t_us]))
        fix = fix_from_geodetic(f.origin, last).pos_ned_m
        assert fix is not None
        held = reference_hold(f, a)
        np.testing.assert_allclose(held, fix - kin.rot_ned_from_body[0] @ f.lever_arm_body_m, atol=1e-9)
        assert np.abs(held - kin.pos_ned_m[0]).max() < 6.0  # a degraded (3D) fix: metre-level

    def test_horizontal_errors(self) -> None:
        """RMS, max and final of the horizontal error; NaN when the estimate is missing."""
        est = np.array([[3.0, 4.0, 9.0], [0.0, 0.0, 0.0], [6.0, 8.0, 0.0]])
        m = horizontal_errors(est, np.zeros((3, 3)))
        assert m == {"rms": pytest.approx(math.sqrt(125.0 / 3.0)), "max": 10.0, "final": 10.0}
        assert math.isnan(horizontal_errors(np.full((2, 3), np.nan), np.zeros((2, 3)))["rms"])


class TestFilterDriver:
    @pytest.mark.slow
    def test_default_filter_tracks_truth_and_flags_the_outage(self) -> None:
        """Fed in time order, the default filter starts at the first fix, tracks the truth and enters OUTAGE."""
        f = _short_flight()
        run = run_filter(f, variant_config("default", f))
        assert run.faults == 0
        started = np.isfinite(run.pos_ned_m[:, 0])
        assert started[5] and not started[0]  # first IMU samples come before the first fix
        before = (run.t_us > f.t0_us + 5_000_000) & (run.t_us < f.outages[0][0] - 2_000_000)
        err = np.linalg.norm(run.pos_ned_m[before] - f.truth.pos_ned_m[before], axis=1)
        assert err.max() < 0.2
        a, b = f.outages[0]
        assert run.outage_mode[(run.t_us >= a) & (run.t_us < b)].all()
        assert not run.outage_mode[before].any()

    @pytest.mark.slow
    def test_the_run_carries_its_consistency(self) -> None:
        """The driver keeps the filter's horizontal covariance and the fused updates' NIS (issue 14 point 2): on
        the simulated hover both are finite and the outage NEES is a sane number."""
        f = _short_flight()
        run = run_filter(f, variant_config("default", f))
        a, b = f.outages[0]
        c = consistency(run, f.truth.pos_ned_m, (run.t_us >= a) & (run.t_us < b))
        assert len(run.nis["gnss_vel"]) > 100 and len(run.nis["gnss_pos"]) > 100
        assert all(math.isfinite(v) and v > 0 for v in c.values())
        assert c["nees"] < 50.0

    def test_nees_catches_a_covariance_told_too_small(self) -> None:
        """The same errors against a covariance 100x smaller: the median NEES is 100x larger (and a consistent
        one sits near the 2-dof median)."""
        rng = np.random.default_rng(3)
        n = 4000
        err = rng.normal(0.0, 2.0, (n, 3))
        cov = np.tile(np.diag([4.0, 4.0]), (n, 1, 1))
        run = FilterRun(np.arange(n, dtype=np.int64), err, np.zeros((n, 3)), np.zeros(n, dtype=bool),
                        pos_cov_h=cov, nis={"gnss_vel": [1.0, 2.0, 3.0]})
        sel = np.ones(n, dtype=bool)
        honest = consistency(run, np.zeros((n, 3)), sel)
        assert honest["nees"] == pytest.approx(2.0 * math.log(2.0), rel=0.1)
        assert honest["nis_vel"] == 2.0 and math.isnan(honest["nis_pos"])
        told = consistency(dataclasses.replace(run, pos_cov_h=cov / 100.0), np.zeros((n, 3)), sel)
        assert told["nees"] == pytest.approx(100.0 * honest["nees"], rel=1e-9)

    def test_variant_configs(self) -> None:
        """Each Table I variant toggles what its name says, with the scenario's lever arm and latitude."""
        f = _short_flight()
        cfg = {v: variant_config(v, f) for v in ["benchmark [12]", "PPS", "AWNB", "PPS+AWNB", "AS", "PPS+AS",
                                                 "DOP switching", "default"]}
        assert (cfg["PPS"].pps, cfg["PPS"].awnb, cfg["PPS"].dop_switching) == (True, False, True)
        assert (cfg["AWNB"].pps, cfg["AWNB"].awnb) == (False, True)
        assert cfg["AS"].accel_scale and not cfg["AS"].pps and cfg["PPS+AS"].pps
        assert cfg["DOP switching"].dop_switching and not cfg["benchmark [12]"].dop_switching
        assert all(c.lever_arm_body_m == tuple(f.lever_arm_body_m) and c.earth_rate for c in cfg.values())
        with pytest.raises(ValueError, match="unknown variant"):
            variant_config("EKF", f)


class TestTable:
    def _results(self) -> list[dict[str, object]]:
        def m(rms: float) -> list[dict[str, float]]:
            return [{"rms": rms, "max": 2 * rms, "final": 2 * rms}]

        return [
            {"scenario": "s", "seed": seed, "metrics": {"benchmark [12]": m(4.0 + seed), "PPS": m(3.0 + seed),
                                                         "default": m(1.0), "last-fix hold": m(20.0),
                                                         "free DR": m(3.0)}}
            for seed in (0, 1)
        ]

    def test_the_table_prints_the_consistency_columns(self) -> None:
        rs = self._results()
        for r in rs:
            r["metrics"]["default"][0].update({"nees": 1.5, "nis_vel": 0.8, "nis_pos": 3.0})  # type: ignore[index]
        text = markdown(aggregate(rs), 2, {"s": [(60.0, 75.0)]})
        assert "| estimator | RMS | max | final | RMS / free DR | RMS / hold | NEES h (1.39) |" in text
        assert "| 0.33 | 0.05 | 1.50 | 0.80 | 3.00 |" in text
        assert "| free DR | 3.00 ± 0.00 | 6.00 ± 0.00 | 6.00 ± 0.00 | 1.00 | 0.15 |  |  |  |" in text

    def test_aggregate_improvement_and_markdown(self) -> None:
        """Seeds are averaged, the improvement is relative to the benchmark, and the table prints it."""
        agg = aggregate(self._results())
        assert agg["s"]["benchmark [12]"]["rms"] == (4.5, 0.5)
        assert improvement(agg["s"], "PPS") == pytest.approx(100.0 * 1.0 / 4.5)
        text = markdown(agg, 2, {"s": [(60.0, 75.0)]})
        assert "| s | 22.2 |" in text and "| paper Table I (real flight) | 8.06 |" in text
        assert "| default | 1.00 ± 0.00 | 2.00 ± 0.00 | 2.00 ± 0.00 | 0.33 | 0.05 |" in text
        lines = acceptance(agg, {"s": [(60.0, 75.0)]})
        assert lines == ["- s: default RMS 1.00 m (free DR 3.00, hold 20.00, benchmark 4.50): <= 1/2 free DR: yes, "
                         "<= 1/10 hold: yes, beats benchmark: yes"]


class TestCommand:
    @pytest.mark.slow
    def test_bench_prints_the_table_and_writes_figures(
        self, tmp_path: Path, capsys: pytest.CaptureFixture[str]
    ) -> None:
        """`sitl bench accuracy` on a short scenario prints Table I, the outage errors and the acceptance lines."""
        # GIVEN a 25 s hover with a 5 s outage (a scenario file outside sitl/scenarios)
        text = (SCENARIO_DIR / "hover-jam15.toml").read_text(encoding="utf-8")
        text = text.replace("duration_s = 105.0", "duration_s = 25.0").replace("start_s = 60.0", "start_s = 15.0")
        text = text.replace("duration_s = 15.0", "duration_s = 5.0")
        path = tmp_path / "short.toml"
        path.write_text(text, encoding="utf-8")
        # WHEN the benchmark and the default filter run on one seed
        rc = main(["bench", "accuracy", "--scenarios", str(path), "--seeds", "1", "--variants", "default",
                   "--out", str(tmp_path / "figs")])
        # THEN the Markdown table, the references and a Fig. 11 PNG come out
        out = capsys.readouterr().out
        assert rc == 0
        assert "| hover-jam15 |" in out and "| last-fix hold |" in out and "| free DR |" in out
        assert "- hover-jam15: default RMS" in out
        png = tmp_path / "figs" / "fig11-hover-jam15.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
