"""The service core with a 400 Hz IMU and the filter at 100 Hz (filter.rate_hz): estimates keep their rate and
IMU time stamps, holes in the stream (lost samples, bridged gaps) are handled, accuracy is kept."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from sitl.faults import FaultPlan
from sitl.offline import offline_config, run_offline
from sitl.replay import ReplayResult
from sitl.replay_source import ReplayInput, from_scenario

SCENARIO = Path(__file__).resolve().parents[2] / "sitl" / "scenarios" / "hover-jam15.toml"


@pytest.fixture(scope="module")
def flight(tmp_path_factory: pytest.TempPathFactory) -> ReplayInput:
    """hover-jam15 with its MTi at 400 Hz, shortened to 32 s (outage 18-26 s)."""
    text = SCENARIO.read_text()
    text = text.replace("rate_hz = 100.0", "rate_hz = 400.0", 1).replace("duration_s = 105.0", "duration_s = 32.0")
    text = text.replace("start_s = 60.0", "start_s = 18.0").replace("duration_s = 15.0", "duration_s = 8.0")
    path = tmp_path_factory.mktemp("scenario") / "hover-400hz.toml"
    path.write_text(text)
    inp = from_scenario(str(path), seed=2)
    assert 390.0 < 1e6 / float(np.median(np.diff([s.t_us for s in inp.imu]))) < 410.0
    return inp


def _fly(inp: ReplayInput, sets: list[str], faults: list[str] = ()) -> ReplayResult:  # type: ignore[assignment]
    plan = FaultPlan.parse(list(faults), seed=1)
    cfg = offline_config(inp.service_settings(), sets)
    return run_offline(plan.apply_input(inp), cfg=cfg, faults=plan if faults else None)


@pytest.fixture(scope="module")
def runs(flight: ReplayInput) -> dict[str, ReplayResult]:
    holes = ["imugap:12:0.1", "imugap:21:0.4"]  # lost samples with GNSS (below max_imu_gap_s); bridged in the outage
    return {
        "per_sample": _fly(flight, ["filter.rate_hz=400"]),
        "increments": _fly(flight, []),
        "per_sample_holes": _fly(flight, ["filter.rate_hz=400"], holes),
        "increments_holes": _fly(flight, [], holes),
    }


class TestFilterAt100HzWith400HzInput:
    """filter.rate_hz = 100 (default) on a 400 Hz stream."""

    def test_estimates_keep_rate_and_imu_time_stamps(self, flight: ReplayInput, runs: dict[str, ReplayResult]) -> None:
        """GIVEN 400 Hz input WHEN filtered at 100 Hz THEN estimates come at 30 Hz, each stamped with an IMU
        sample's time, like the per-sample path's."""
        imu_t = {s.t_us for s in flight.imu}
        for name in ("per_sample", "increments"):
            r = runs[name]
            assert 29.0 < r.score.output_rate_hz < 31.0, name
            assert all(int(t) in imu_t for t in r.estimates.t_us), name
            assert r.score.nonfinite == 0

    def test_accuracy_as_per_sample(self, runs: dict[str, ReplayResult]) -> None:
        """GIVEN the same flight WHEN filtered on increments THEN the normal and outage errors are within 10 cm of
        the per-sample filter's."""
        a, b = runs["per_sample"].score, runs["increments"].score
        print(a.normal_h_rms_m, b.normal_h_rms_m, a.outages[0].h_rms_m, b.outages[0].h_rms_m)
        assert abs(b.normal_h_rms_m - a.normal_h_rms_m) < 0.1
        assert abs(b.outages[0].h_rms_m - a.outages[0].h_rms_m) < 0.1

    def test_holes_flush_and_continue(self, flight: ReplayInput, runs: dict[str, ReplayResult]) -> None:
        """GIVEN a 0.1 s hole with GNSS and a 0.4 s one in the outage WHEN filtered on increments THEN estimates
        continue after both, nothing is non-finite, and resets and the outage error are those of the per-sample
        path with the same holes (within 0.3 m)."""
        r, ref = runs["increments_holes"], runs["per_sample_holes"]
        t = r.estimates.t_us
        t0 = flight.span_us[0]
        assert r.score.nonfinite == 0
        assert r.score.reset_counter_changes == ref.score.reset_counter_changes
        after_first = (t > t0 + 13_000_000) & (t < t0 + 16_000_000)
        after_bridge = (t > t0 + 22_000_000) & (t < t0 + 25_000_000)
        assert after_first.sum() > 80 and after_bridge.sum() > 80
        print(r.score.outages[0].h_rms_m, ref.score.outages[0].h_rms_m, r.score.reset_counter_changes)
        assert abs(r.score.outages[0].h_rms_m - ref.score.outages[0].h_rms_m) < 0.3
