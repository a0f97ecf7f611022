"""Link faults end to end: `companion run` spawned on loopback UDP, the scripted autopilot's transport faulty.

Loss, duplication, reordering, delay jitter and corrupted bytes together on one flight, then the link
lost for 3 s and back; checked as ``sitl bench faults`` checks them (sitl.bench_faults.evaluate):
the service never exits, never sends a stale or non-finite estimate, the error stays within the
stated bound of the clean run; across the lost link the estimates stop and come back re-initialised
with reset_counter incremented.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from sitl.bench_faults import CASES, Case, evaluate, fly, scenario_text
from sitl.replay import ReplayResult
from sitl.replay_source import ReplayInput, from_scenario

pytestmark = [pytest.mark.e2e, pytest.mark.slow]

SEED = 3
SPEED = 8.0

MIXED = Case("mixed link faults", ("loss:0.1:3", "dup:0.1", "reorder:0.05:3", "jitter:10", "corrupt:0.03:3"),
             "estimates continue; duplicates, late and corrupted datagrams rejected; bounded error", 1.0,
             after_extra_m=0.5, link=True)


@pytest.fixture(scope="module")
def flight(tmp_path_factory: pytest.TempPathFactory) -> tuple[ReplayInput, Path]:
    d: Path = tmp_path_factory.mktemp("faults-link")
    (d / "fault-cruise.toml").write_text(scenario_text(30.0))
    return from_scenario(str(d / "fault-cruise.toml"), seed=SEED), d


@pytest.fixture(scope="module")
def clean(flight: tuple[ReplayInput, Path]) -> ReplayResult:
    """The clean reference: offline gives the online estimates for a clean link (test_replay_harness checks)."""
    inp, d = flight
    return fly(inp, None, offline=True, speed=SPEED, seed=SEED, work=d)


class TestLinkFaults:
    def test_mixed_link_faults(self, flight: tuple[ReplayInput, Path], clean: ReplayResult) -> None:
        """10 % bursty loss, 10 % duplicates, 5 % reordered, 0-10 ms jitter, 3 % corrupted, all at once."""
        inp, d = flight
        res = fly(inp, MIXED, offline=False, speed=SPEED, seed=SEED, work=d)
        o = evaluate(MIXED, res, clean)
        print(f"{o.observed} | {o.error}")
        assert o.ok, "; ".join(o.problems)
        stats = res.score.extra["link_faults"]
        assert stats["dropped"] > 100 and stats["duplicated"] > 100 and stats["corrupted"] > 20
        assert stats["reordered"] > 50

    def test_link_lost_and_back(self, flight: tuple[ReplayInput, Path], clean: ReplayResult) -> None:
        """3 s without the link: the estimates stop, then resume re-initialised with reset_counter."""
        inp, d = flight
        case = next(c for c in CASES if c.name == "link lost 3 s")
        res = fly(inp, case, offline=False, speed=SPEED, seed=SEED, work=d)
        o = evaluate(case, res, clean)
        print(f"{o.observed} | {o.error}")
        assert o.ok, "; ".join(o.problems)
        stats = res.score.extra["link_faults"]
        assert stats["down_dropped_tx"] > 100  # sensor data the autopilot could not send
        assert stats["down_dropped_rx"] > 0  # what the service sent meanwhile was lost
