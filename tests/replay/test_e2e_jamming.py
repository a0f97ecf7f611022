"""End to end: the real service, spawned as a process, flown through a 15 s jamming episode.

The scripted autopilot (sitl.replay) plays the simulated helicopter over loopback UDP at a speed-up,
answers the service's commands, and records what it sends back. This is the CI gate of issue 6.
"""

from __future__ import annotations

import asyncio
import math
from pathlib import Path

import numpy as np
import pytest

from sitl.replay import ReplayResult, free_udp_port, run_online, spawn_service, stop_service
from sitl.replay_source import from_scenario

pytestmark = [pytest.mark.e2e, pytest.mark.slow]

SCENARIO = "hover-jam15"
SPEED = 4.0
# Set from the measured figure with margin (docs/replay.md): on hover-jam15 seed 2, with the vehicle's lever
# arm configured, the service measured 0.59 m RMS and 1.30 m at the end of the 15 s outage, 0.02 m
# horizontal and 0.03 m vertical in normal periods (2026-12-13); on 2026-12-17 the offline replay of the same
# input (the same estimates) gave 0.69 m, 1.31 m and 0.02 m (docs/replay.md, re-run by `sitl docs check`).
MAX_OUTAGE_H_RMS_M = 1.5
MAX_OUTAGE_H_END_M = 3.0
MAX_NORMAL_H_RMS_M = 0.25


@pytest.fixture(scope="module")
def replay(tmp_path_factory: pytest.TempPathFactory) -> ReplayResult:
    """Fly the scenario once through the real service; every test below reads the same run."""
    rec_dir: Path = tmp_path_factory.mktemp("record")
    inp = from_scenario(SCENARIO, seed=2)
    port = free_udp_port()
    proc = spawn_service(port, rec_dir, inp=inp)
    try:
        res = asyncio.run(run_online(inp, "127.0.0.1", port, speed=SPEED, progress=False))
    finally:
        res_exit = stop_service(proc)
    res.service_exit = res_exit
    return res


class TestJammingEpisode:
    """The service keeps the autopilot supplied through a jamming episode."""

    def test_estimates_flow_and_are_finite(self, replay: ReplayResult) -> None:
        """Estimates arrive at the configured rate and none is NaN or infinite."""
        s = replay.score
        assert s.n_estimates > 0
        assert s.nonfinite == 0
        assert 20.0 <= s.output_rate_hz <= 40.0

    def test_estimates_do_not_stop_during_outage(self, replay: ReplayResult) -> None:
        """No gap longer than 0.25 s (sensor time) in the estimates while GNSS is jammed."""
        assert replay.score.outages, "the scenario has an outage window"
        for o in replay.score.outages:
            assert o.max_gap_s < 0.25

    def test_estimates_stay_in_autopilot_time_base(self, replay: ReplayResult) -> None:
        """Every estimate is stamped with an IMU time the autopilot actually sent."""
        imu_t = {s.t_us for s in replay.inp.imu}
        assert replay.score.out_of_time_base == 0
        assert all(int(t) in imu_t for t in replay.estimates.t_us)

    def test_estimates_are_in_the_autopilot_frame(self, replay: ReplayResult) -> None:
        """Away from outages the estimate sits on the truth in the autopilot's local frame."""
        assert replay.score.normal_h_rms_m < MAX_NORMAL_H_RMS_M
        assert replay.score.normal_v_rms_m < 3 * MAX_NORMAL_H_RMS_M

    def test_outage_error_is_bounded(self, replay: ReplayResult) -> None:
        """Horizontal error over the 15 s outage stays under the threshold set from the measured run."""
        o = replay.score.outages[0]
        assert math.isfinite(o.h_rms_m)
        assert o.h_rms_m < MAX_OUTAGE_H_RMS_M
        assert o.h_end_m < MAX_OUTAGE_H_END_M

    def test_outage_is_announced_and_source_set_switched(self, replay: ReplayResult) -> None:
        """STATUSTEXT reports the outage and ArduPilot is switched to the external-nav source set and back."""
        texts = " ".join(replay.score.statustext).lower()
        assert "outage" in texts or "gnss lost" in texts
        sets = [s for _, s in replay.autopilot.source_set_changes]
        assert 2 in sets
        assert sets[-1] == 1, "switched back to the GNSS source set after recovery"

    def test_service_stops_cleanly(self, replay: ReplayResult) -> None:
        """SIGTERM after the run: exit code 0."""
        assert replay.service_exit == 0

    def test_rates_were_requested(self, replay: ReplayResult) -> None:
        """The service asked for IMU and GPS with MAV_CMD_SET_MESSAGE_INTERVAL (ArduPilot sends nothing unasked)."""
        requested = set(replay.score.extra["interval_requests"])
        assert "24" in requested
        assert requested & {"105", "26", "27"}

    def test_estimate_times_increase(self, replay: ReplayResult) -> None:
        """Estimate stamps strictly increase: no stale or repeated estimate is ever sent."""
        assert np.all(np.diff(replay.estimates.t_us) > 0)


def test_online_and_offline_give_the_same_estimates(replay: ReplayResult) -> None:
    """The same input through the running service and through its core offline: the same estimates."""
    from sitl.offline import run_offline

    # GIVEN the online run above WHEN the same input is fed offline THEN every estimate matches
    off = run_offline(replay.inp)
    on_t, off_t = replay.estimates.t_us, off.estimates.t_us
    # the spawned service is stopped when the replay ends: the last estimates in flight may not arrive
    # (measured: up to ~2 s on a loaded machine). Every estimate that did must be the offline one, and the
    # online run must reach past the outage and its recovery
    n = len(on_t)
    assert len(replay.received) > 0 and 0 < n <= len(off_t)
    assert (off_t[-1] - on_t[-1]) * 1e-6 <= 5.0, (off_t[-1] - on_t[-1]) * 1e-6
    assert on_t[-1] > max(b for _, b in replay.inp.outages) + 10_000_000
    assert np.array_equal(on_t, off_t[:n])
    np.testing.assert_allclose(replay.estimates.pos_ned_m, off.estimates.pos_ned_m[:n], rtol=0, atol=1e-4)
    # each start of the service begins reset_counter one above the last (persisted with the flight record,
    # which the offline core has not): the same changes at the same estimates, from different bases
    on_rc, off_rc = replay.estimates.reset_counter, off.estimates.reset_counter[:n]
    assert np.array_equal((on_rc - on_rc[0]) % 256, (off_rc - off_rc[0]) % 256)


def test_latency_is_measured_online_only(replay: ReplayResult) -> None:
    """Online the wall-clock latency is a figure; offline (one virtual clock for both ends) the table says it
    is not measured instead of printing 0.00 / 0.00 ms."""
    from sitl.offline import run_offline
    from sitl.scoring import table

    assert 0.0 < replay.score.latency_p50_ms <= replay.score.latency_p99_ms  # measured (its size depends on load)
    assert "input-to-output latency p50 / p99 (wall clock) | " in table(replay.score)
    off = run_offline(replay.inp).score
    assert math.isnan(off.latency_p50_ms) and math.isnan(off.latency_p99_ms)
    text = table(off)
    assert "not measured: an offline replay has no wall clock" in text and "0.00 / 0.00 ms" not in text
