"""The replay player waits for a service that falls behind, instead of burying it (sitl.replay.run_online).

A slow peer on loopback UDP answers each HIGHRES_IMU with an estimate stamped with that sample's time, but
at only half the rate the player sends them (a starved service). With the back-pressure on, the
answers never lag more than the limit behind what was sent; without it they fall far behind. Either way
every sample is sent exactly once.
"""

from __future__ import annotations

import asyncio
from collections import deque
from pathlib import Path
from typing import Any

import pytest

from sitl.bench_faults import scenario_text
from sitl.replay import ReplayResult, _mav, free_udp_port, run_online
from sitl.replay_source import ReplayInput, from_scenario

SPEED = 8.0
ANSWERS_PER_S = 200.0  # half of what the player sends: 50 Hz IMU x 8 = 400 a second


class SlowService(asyncio.DatagramProtocol):
    """Answers heartbeats at once and IMU samples, in order, at ANSWERS_PER_S."""

    def __init__(self, answer_with: str = "VISION_POSITION_ESTIMATE") -> None:
        self.answer_with = answer_with
        self.mav = _mav()
        self.rx = _mav()
        self.transport: Any = None
        self.peer: Any = None
        self.backlog: deque[int] = deque()
        self.imu_seen: list[int] = []
        self.lag_us: list[int] = []  # newest sample sent minus the stamp answered, at each answer
        self.newest_us = 0

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport

    def datagram_received(self, data: bytes, addr: Any) -> None:
        first = self.peer is None
        self.peer = addr
        for m in self.rx.parse_buffer(data) or []:
            if m.get_type() == "HIGHRES_IMU":
                self.imu_seen.append(int(m.time_usec))
                self.backlog.append(int(m.time_usec))
                self.newest_us = max(self.newest_us, int(m.time_usec))
        if first:
            self.transport.sendto(self.mav.heartbeat_encode(18, 8, 0, 0, 0).pack(self.mav), addr)

    async def answer(self, stop: asyncio.Event) -> None:
        while not stop.is_set():
            await asyncio.sleep(1.0 / ANSWERS_PER_S)
            if self.backlog and self.peer is not None:
                t_us = self.backlog.popleft()
                self.lag_us.append(self.newest_us - t_us)
                if self.answer_with == "ODOMETRY":  # a PX4 set-up: ODOMETRY only, no VPE
                    msg = self.mav.odometry_encode(t_us, 1, 8, 0.0, 0.0, -10.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
                                                   0.0, 0.0, 0.0, [float("nan")] * 21, [float("nan")] * 21, 0, 0, 0)
                else:
                    msg = self.mav.vision_position_estimate_encode(t_us, 0.0, 0.0, -10.0, 0.0, 0.0, 0.0)
                self.transport.sendto(msg.pack(self.mav), self.peer)


@pytest.fixture(scope="module")
def flight(tmp_path_factory: pytest.TempPathFactory) -> ReplayInput:
    d: Path = tmp_path_factory.mktemp("pacing")
    (d / "cruise.toml").write_text(scenario_text(24.0))
    return from_scenario(str(d / "cruise.toml"), seed=1)


def _fly(inp: ReplayInput, behind_s: float | None,
         answer_with: str = "VISION_POSITION_ESTIMATE") -> tuple[SlowService, ReplayResult]:
    async def main() -> tuple[SlowService, ReplayResult]:
        loop = asyncio.get_running_loop()
        port = free_udp_port()
        svc = SlowService(answer_with)
        tr, _ = await loop.create_datagram_endpoint(lambda: svc, local_addr=("127.0.0.1", port))
        stop = asyncio.Event()
        answering = asyncio.create_task(svc.answer(stop))
        try:
            res = await run_online(inp, "127.0.0.1", port, speed=SPEED, progress=False, tail_s=0.2,
                                   max_service_behind_s=behind_s)
        finally:
            stop.set()
            await answering
            tr.close()
        return svc, res

    return asyncio.run(main())


@pytest.mark.parametrize("answer_with", ["VISION_POSITION_ESTIMATE", "ODOMETRY"])
def test_player_waits_for_a_service_that_falls_behind(flight: ReplayInput, answer_with: str) -> None:
    svc, res = _fly(flight, behind_s=1.0, answer_with=answer_with)
    sent = [s.t_us for s in flight.imu]
    assert sorted(svc.imu_seen) == sent  # nothing skipped, nothing twice
    assert float(res.score.extra["paused_s"]) > 1.0
    # the limit plus what one answer interval and the 0.5 s freshness window allow at this speed
    assert max(svc.lag_us) <= 1.0e6 + SPEED * 0.5e6


def test_without_the_limit_the_service_is_buried(flight: ReplayInput) -> None:
    svc, _ = _fly(flight, behind_s=None)
    assert sorted(svc.imu_seen) == [s.t_us for s in flight.imu]
    assert max(svc.lag_us) > 8.0e6  # 24 s sent in 3 s wall, answered at half that rate
