"""Faults that do not involve the transport, through the service's core (``--offline``: same estimates).

Each case of :data:`sitl.bench_faults.CASES` states the service's expected behaviour (see that
module); here it is checked on a 32 s cruise written into tmp_path, against the clean run of the
same flight: never a non-finite or stale estimate, every jump flagged with reset_counter, the error
within the case's bound of the clean run, estimates stopping across IMU silence, re-initialisation
with reset_counter where the time base breaks. The link faults run online in test_faults_link.py.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from sitl.bench_faults import CASES, Case, Outcome, evaluate, scenario_text
from sitl.faults import FaultPlan, parse_fault
from sitl.offline import run_offline
from sitl.replay import ReplayResult
from sitl.replay_source import ReplayInput, from_scenario

pytestmark = [pytest.mark.e2e, pytest.mark.slow]

SEED = 2


@pytest.fixture(scope="module")
def flight(tmp_path_factory: pytest.TempPathFactory) -> ReplayInput:
    d: Path = tmp_path_factory.mktemp("faults")
    (d / "fault-cruise.toml").write_text(scenario_text(32.0))
    return from_scenario(str(d / "fault-cruise.toml"), seed=SEED)


@pytest.fixture(scope="module")
def clean(flight: ReplayInput) -> ReplayResult:
    return run_offline(flight)


_FLOWN: dict[tuple[str, ...], ReplayResult] = {}


def _fly(flight: ReplayInput, case: Case) -> ReplayResult:
    """The flight with the case's faults through the core (each case flown once per session)."""
    if case.specs not in _FLOWN:
        plan = FaultPlan.parse(list(case.specs), seed=SEED)
        _FLOWN[case.specs] = run_offline(plan.apply_input(flight), faults=plan)
    return _FLOWN[case.specs]


def _case(name: str) -> Case:
    return next(c for c in CASES if c.name == name)


def _check(o: Outcome) -> None:
    print(f"{o.case.name}: {o.observed} | {o.error}")
    assert o.ok, "; ".join(o.problems)


OFFLINE = ["IMU gap 3 s", "time jump +5 s", "time jump -2 s", "autopilot reboot", "fix of zeros 5 s",
           "frozen fix 5 s", "jamming 5 s", "spoof jump 30 m", "pull-off 1 m/s"]


class TestCleanRun:
    def test_clean_run_is_the_baseline(self, clean: ReplayResult) -> None:
        """The clean flight: finite estimates at the output rate, decimetre error, no resets."""
        s = clean.score
        assert s.n_estimates > 600 and s.nonfinite == 0
        assert s.normal_h_rms_m < 0.5
        assert s.reset_counter_changes == 0


class TestTimelineAndGnssFaults:
    @pytest.mark.parametrize("name", OFFLINE)
    def test_fault(self, flight: ReplayInput, clean: ReplayResult, name: str) -> None:
        """The service behaves as the case states (see sitl.bench_faults.CASES)."""
        case = _case(name)
        _check(evaluate(case, _fly(flight, case), clean))

    def test_spoof_rejected_before_taken(self, flight: ReplayInput, clean: ReplayResult) -> None:
        """A 30 m jump with good DOP and no outage before it is not followed (issue 13: not within its first
        15 s): the estimate dead-reckons on the true track to the end of the flight (17 s), no reset."""
        import numpy as np

        case = _case("spoof jump 30 m")
        res = _fly(flight, case)
        est = res.estimates
        t_fault = flight.span_us[0] + int(15.0 * 1e6)
        ref = flight.reference.pos_at(est.t_us)
        eh = np.hypot(*(est.pos_ned_m[:, :2] - ref[:, :2]).T)
        after = est.t_us >= t_fault
        assert est.t_us[after][-1] - t_fault > 15_000_000
        assert eh[after].max() < 2.0  # dead reckoning while the fixes are refused
        assert len(set(est.reset_counter[after].tolist())) == 1

    def test_reboot_restores_time_base(self, flight: ReplayInput) -> None:
        """After a reboot the estimates carry the autopilot's new (restarted) boot time."""
        res = _fly(flight, _case("autopilot reboot"))
        # mapped back onto the flight's time they all fit, and the later ones start after the silence
        t = res.estimates.t_us
        assert (t >= 0).all()
        t0 = flight.span_us[0]
        assert ((t >= t0 + 15_000_000) & (t < t0 + 18_000_000)).sum() == 0
        assert (t >= t0 + 18_000_000).sum() > 200


class TestImuGaps:
    """IMU gaps longer than inputs.max_imu_gap_s (0.2 s) restart the filter from the next trusted fix."""

    def test_gap_0_8_s_bounded(self, flight: ReplayInput, clean: ReplayResult) -> None:
        """A 0.8 s IMU gap: estimates stop and resume with the error within 1 m of the clean run."""
        case = _case("IMU gap 0.8 s")
        _check(evaluate(case, _fly(flight, case), clean))

    def test_gap_0_3_s_keeps_gnss(self, flight: ReplayInput, clean: ReplayResult) -> None:
        """A 0.3 s IMU gap: estimates continue and the GNSS is not declared lost."""
        case = _case("IMU gap 0.3 s")
        _check(evaluate(case, _fly(flight, case), clean))


class TestFaultSpecs:
    @pytest.mark.parametrize("bad", ["nosuch:1", "loss:0.5", "loss", "imugap:10", "imugap:10:-1", "dup:x",
                                     "jitter:-3", "spoof:nan:3"])
    def test_bad_spec_is_a_clear_error(self, bad: str) -> None:
        with pytest.raises(ValueError, match="--fault"):
            parse_fault(bad)

    def test_link_faults_refused_offline(self, flight: ReplayInput) -> None:
        with pytest.raises(ValueError, match="UDP"):
            run_offline(flight, faults=FaultPlan.parse(["loss:0.1"]))
