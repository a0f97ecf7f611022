"""MAVProxy itself on the service's GCS link (issue 17): what an integrator sees first.

The service and a pymavlink autopilot peer (with a GNSS outage in its flight) run in this process on
127.0.0.1; MAVProxy (the dev extra's ``mavproxy.py``) runs headless as a subprocess with
``--master=udpout:`` to the GCS link and its commands written to its standard input, one at a time,
each waiting for the line MAVProxy prints in answer. Everything is bounded (``DEADLINE_S``) and
MAVProxy is killed at the end whatever happened.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import re
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from companion.config import KEYS, SCHEMA
from tests.replay.test_service_peer import T0_US, Flight, Peer, fly, open_peer, start_service, wait_port

pytestmark = [pytest.mark.e2e, pytest.mark.slow]

MAVPROXY = Path(sys.executable).parent / "mavproxy.py"
N_PARAMS = sum(1 for k in SCHEMA if k.param)
SPEED = 2.0  # sensor time per wall time (MAVProxy parses every message in Python too)
DEADLINE_S = 90.0
FETCH_WITHIN_S = 2.0


@dataclass
class MavProxy:
    """MAVProxy's output lines with the monotonic time each was read."""

    proc: asyncio.subprocess.Process
    lines: list[tuple[float, str]] = field(default_factory=list)

    async def read(self) -> None:
        assert self.proc.stdout is not None
        while line := await self.proc.stdout.readline():
            self.lines.append((time.monotonic(), line.decode("utf-8", "replace").rstrip()))

    async def command(self, text: str) -> float:
        assert self.proc.stdin is not None
        t = time.monotonic()
        self.proc.stdin.write(text.encode() + b"\n")
        await self.proc.stdin.drain()
        return t

    async def expect(self, pattern: str, since: float, timeout_s: float = 10.0) -> tuple[float, re.Match[str]]:
        """The first line since ``since`` matching ``pattern`` (regex), and when it was read."""
        rx = re.compile(pattern)
        deadline = time.monotonic() + timeout_s
        while True:
            for t, line in self.lines:
                if t >= since and (m := rx.search(line)):
                    return t, m
            if time.monotonic() > deadline:
                tail = "\n".join(line for _, line in self.lines[-30:])
                raise AssertionError(f"MAVProxy never printed /{pattern}/; its last lines:\n{tail}")
            await asyncio.sleep(0.02)


@dataclass
class Seen:
    figures: dict[str, float]
    values: dict[str, float]
    lines: list[str]


@pytest.fixture(scope="module")
def seen(tmp_path_factory: pytest.TempPathFactory) -> Seen:
    if not MAVPROXY.exists():
        pytest.fail(f"{MAVPROXY} is missing: MAVProxy is in the dev extra (python3 dev.py setup)")
    cwd = tmp_path_factory.mktemp("mavproxy")

    async def main() -> Seen:
        svc, _log = await start_service(gcs=True)
        task = asyncio.create_task(svc.run())
        peer = await open_peer(await wait_port(svc), Peer(Flight(outage_us=(T0_US + 24_000_000, T0_US + 40_000_000))))
        gport = await wait_port(svc, "gcs")
        flying = asyncio.create_task(fly(peer, DEADLINE_S * SPEED, speed=SPEED))
        proc = await asyncio.create_subprocess_exec(
            sys.executable, str(MAVPROXY), f"--master=udpout:127.0.0.1:{gport}", "--no-state",
            "--target-system=1", "--target-component=197", "--default-modules=param,ftp,link,cmdlong",
            stdin=asyncio.subprocess.PIPE, stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.STDOUT,
            env=dict(os.environ, PYTHONUNBUFFERED="1", HOME=str(cwd)), cwd=cwd)
        mp = MavProxy(proc)
        reader = asyncio.create_task(mp.read())
        figures: dict[str, float] = {}
        values: dict[str, float] = {}
        try:
            async with asyncio.timeout(DEADLINE_S):
                t0 = time.monotonic()
                await mp.expect(r"Detected vehicle 1:1 ", t0, 30.0)
                t197, _ = await mp.expect(r"Detected vehicle 1:197 ", t0, 30.0)
                # MAVProxy fetches the target's parameters by itself: by FTP first, then (after our NAK)
                # with PARAM_REQUEST_LIST, polled by its 1 Hz parameter task
                t_all, m = await mp.expect(r"Received (\d+) parameters", t197, 15.0)
                figures["auto_fetch_s"] = t_all - t197
                figures["auto_fetch_count"] = float(m.group(1))
                await asyncio.sleep(2.1)  # pymavlink's param_fetch_all ignores a second call within 2 s
                t = await mp.command("param fetch")
                t_all, m = await mp.expect(r"Received (\d+) parameters", t, 15.0)
                figures["fetch_s"] = t_all - t
                figures["fetch_count"] = float(m.group(1))
                t = await mp.command("param set NAV_JUMP_S 9")
                await mp.expect(r"Nav: NAV_JUMP_S set to 9 by 255/\d+ \(gcs\)", t)
                values["jump"] = float(svc.core.cfg["outage.jump_after_s"])
                t = await mp.command("param set NAV_OUT_RATE 5000")
                await mp.expect(r"Nav: NAV_OUT_RATE: 5000 is out of range, expected a number in \[1, 1000\]", t)
                values["rate"] = float(svc.core.cfg["output.rate_hz"])
                # the bypass: MAVProxy speaking with the vehicle's own system id on the GCS link
                # (MAVProxy repeats an unconfirmed set until it gives up: only then back to 255, or the
                # repetition would be a legitimate set)
                await mp.command("set source_system 1")
                t = await mp.command("param set NAV_DOP_THRESH 11")
                await mp.expect(r"Nav: NAV_DOP_THRESH: refused, the vehicle's own sysid 1 is not accepted", t)
                await mp.expect(r"Failed to set NAV_DOP_THRESH to 11", t)
                await mp.command("set source_system 255")
                await mp.expect(r"Nav: GNSS outage: ", t0, 40.0)
                t = await mp.command("link")
                _, m = await mp.expect(r"link 1 OK \((\d+) packets, (\d+) bytes, .*?(\d+) lost, ([\d.]+)% loss, "
                                       r"rate:(\d+)B/s", t)
                figures["packets"], figures["lost"] = float(m.group(1)), float(m.group(3))
                figures["loss_pct"], figures["rate_Bps"] = float(m.group(4)), float(m.group(5))
            values["dop"] = float(svc.core.cfg["outage.dop_threshold"])
        finally:
            proc.kill()
            with contextlib.suppress(ProcessLookupError):
                await proc.wait()
            reader.cancel()
            flying.cancel()
            svc.stop()
            await asyncio.wait_for(task, 5.0)
            peer.close()
        print("MAVProxy figures:", figures)
        return Seen(figures, values, [line for _, line in mp.lines])

    return asyncio.run(main())


class TestMavProxy:
    """A real MAVProxy on the GCS link."""

    def test_fetches_all_parameters_within_2_s(self, seen: Seen) -> None:
        """Its own fetch at connection (FTP refused at once, then the list) and `param fetch`: all in < 2 s."""
        f = seen.figures
        assert f["auto_fetch_count"] == N_PARAMS and f["fetch_count"] == N_PARAMS
        assert f["auto_fetch_s"] < FETCH_WITHIN_S and f["fetch_s"] < FETCH_WITHIN_S, f
        assert not [line for line in seen.lines if "FTP: request timed out" in line]

    def test_set_and_refusals(self, seen: Seen) -> None:
        """A set takes effect; an out-of-range value and the vehicle's sysid from the GCS link do not."""
        assert seen.values["jump"] == 9.0
        assert seen.values["rate"] == float(KEYS["output.rate_hz"].default)
        assert seen.values["dop"] == float(KEYS["outage.dop_threshold"].default)

    def test_no_packet_loss_and_a_radio_sized_stream(self, seen: Seen) -> None:
        """MAVProxy's own link figures: nothing lost on loopback, at a rate a 57,600-baud radio carries."""
        f = seen.figures
        assert f["packets"] > 200 and f["lost"] == 0 and f["loss_pct"] == 0.0, f
        assert f["rate_Bps"] <= 3000, f
