"""Nothing lost: the flight record across SIGKILL, SIGTERM and a restart of `companion run`.

One flight is played by the scripted autopilot over loopback UDP. At a random (seeded) moment the
service is killed with SIGKILL and at once started again on the same port and record folder, while
the autopilot keeps streaming; at the end the second service gets SIGTERM. Checked:

- after SIGKILL the first .tlog is readable by pymavlink, and every estimate the autopilot received
  more than one second before the kill is in it (the recorder flushes every 0.5 s);
- after SIGTERM the second .tlog is complete: exactly the estimates the autopilot received from it,
  and the service exits with 0;
- the restarted service says it started fresh (STATUSTEXT "estimator initialised") and its estimates
  carry a reset_counter different from the last one of the killed service, so the autopilot's EKF
  sees the discontinuity.
"""

from __future__ import annotations

import asyncio
import json
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from sitl.bench_faults import scenario_text
from sitl.replay import Received, ReplayResult, free_udp_port, run_online, spawn_service, stop_service
from sitl.replay_source import from_scenario

pytestmark = [pytest.mark.e2e, pytest.mark.slow]

SEED = 11
SPEED = 4.0


@dataclass
class Flown:
    res: ReplayResult
    kill_mono: float
    restart_mono: float
    rec: Path
    exit_b: int
    tlogs_a: list[Path] = field(default_factory=list)
    tlogs_b: list[Path] = field(default_factory=list)


def _estimates(received: list[Received], lo: float, hi: float) -> list[Any]:
    return [r.msg for r in received if r.msg.get_type() == "VISION_POSITION_ESTIMATE" and lo <= r.wall_s < hi]


def _read_tlog(path: Path) -> tuple[list[Any], int]:
    """(VISION_POSITION_ESTIMATE messages, all messages) read back with pymavlink."""
    from pymavlink import mavutil

    mlog = mavutil.mavlink_connection(str(path), robust_parsing=True)
    vpe, n = [], 0
    try:
        while True:
            m = mlog.recv_match()
            if m is None:
                break
            n += 1
            if m.get_type() == "VISION_POSITION_ESTIMATE":
                vpe.append(m)
    finally:
        mlog.close()
    return vpe, n


@pytest.fixture(scope="module")
def flown(tmp_path_factory: pytest.TempPathFactory) -> Flown:
    d: Path = tmp_path_factory.mktemp("kill")
    (d / "cruise.toml").write_text(scenario_text(40.0))
    inp = from_scenario(str(d / "cruise.toml"), seed=SEED)
    rec = d / "record"
    rec.mkdir()
    port = free_udp_port()
    kill_after_s = float(np.random.default_rng(SEED).uniform(3.0, 4.5))  # wall time into the flight
    times: dict[str, float] = {}
    tlogs_a: list[Path] = []
    procs: dict[str, Any] = {"a": spawn_service(port, rec, inp=inp)}

    async def main() -> ReplayResult:
        task = asyncio.create_task(run_online(inp, "127.0.0.1", port, speed=SPEED, progress=False, tail_s=1.0))
        # the flight starts once the service answers; kill at a seeded moment after that
        t_wait = time.monotonic()
        while not any(p.suffix == ".tlog" and p.stat().st_size > 2000 for p in rec.iterdir()):
            assert time.monotonic() - t_wait < 30.0, "the service never recorded anything"
            await asyncio.sleep(0.05)
        await asyncio.sleep(kill_after_s)
        procs["a"].send_signal(signal.SIGKILL)
        times["kill"] = time.monotonic()
        await asyncio.to_thread(procs["a"].wait)
        # What the killed service sent before it died may still sit in the autopilot's socket: let the
        # autopilot read it, so that nothing it receives after "restart" can come from the first service.
        await asyncio.sleep(0.3)
        tlogs_a.extend(sorted(rec.glob("*.tlog")))
        (rec / "service.log").rename(rec / "service-a.log")
        times["restart"] = time.monotonic()
        procs["b"] = spawn_service(port, rec, inp=inp)
        return await task

    try:
        res = asyncio.run(main())
    finally:
        for p in procs.values():
            if p.poll() is None and p is not procs.get("b"):
                p.kill()
        exit_b = stop_service(procs["b"]) if "b" in procs else -1
    flown = Flown(res, times["kill"], times["restart"], rec, exit_b, tlogs_a=tlogs_a)
    flown.tlogs_b = [p for p in sorted(rec.glob("*.tlog")) if p not in tlogs_a]
    return flown


class TestKill:
    def test_two_records(self, flown: Flown) -> None:
        """Each service start writes its own .tlog in the record folder."""
        assert len(flown.tlogs_a) == 1 and len(flown.tlogs_b) == 1, [p.name for p in flown.rec.iterdir()]

    def test_sigkill_record_readable_up_to_one_second_before(self, flown: Flown) -> None:
        """After SIGKILL the record parses, and holds every estimate received > 1 s before the kill."""
        vpe, n_all = _read_tlog(flown.tlogs_a[0])
        assert n_all > 100
        received = _estimates(flown.res.received, 0.0, flown.kill_mono - 1.0)
        assert len(received) > 50, "the kill came too early to test anything"
        recorded = {m.usec for m in vpe}
        missing = [m.usec for m in received if m.usec not in recorded]
        print(f"killed after {len(received)} estimates (> 1 s before), {len(vpe)} recorded, {len(missing)} missing")
        assert not missing

    def test_sigterm_record_complete(self, flown: Flown) -> None:
        """After SIGTERM the restarted service's record holds exactly the estimates the autopilot received."""
        assert flown.exit_b == 0
        vpe, _ = _read_tlog(flown.tlogs_b[0])
        received = _estimates(flown.res.received, flown.restart_mono, float("inf"))
        assert len(received) > 100
        assert sorted(m.usec for m in vpe) == sorted(m.usec for m in received)
        stop = [json.loads(x) for x in (flown.rec / "service.log").read_text().splitlines() if "service_stop" in x]
        assert stop and stop[-1]["estimates"] == len(vpe)

    def test_restart_says_it_started_fresh(self, flown: Flown) -> None:
        """The restarted service announces a freshly initialised estimator."""
        texts = [r.msg.text for r in flown.res.received
                 if r.msg.get_type() == "STATUSTEXT" and r.wall_s >= flown.restart_mono]
        assert any("estimator initialised" in t for t in texts), texts

    def test_restart_changes_reset_counter(self, flown: Flown) -> None:
        """The restarted service's first estimates carry a reset_counter different from the last before the kill."""
        before = _estimates(flown.res.received, 0.0, flown.kill_mono)
        after = _estimates(flown.res.received, flown.restart_mono, float("inf"))
        assert before and after
        assert after[0].reset_counter != before[-1].reset_counter
