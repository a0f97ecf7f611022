"""End to end with direct serial sensors: ``companion run --imu mti:PTY --gps novatel:PTY --autopilot udpin:...``.

The simulated helicopter is played through an MTi emulator and a NovAtel emulator on pseudo-terminals
(the service opens them through pyserial as it would /dev/ttyUSB0) in real time, with a short hover
and a GNSS jamming outage. The autopilot is sitl.replay's scripted autopilot on loopback UDP: it streams
no sensors, only HEARTBEAT and the EKF origin, answers TIMESYNC on a boot clock that runs with the
emulators' sample time, and records the estimates the service sends back, which are scored against
the truth exactly as the MAVLink-input end-to-end test scores them.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import os
import subprocess
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from companion.clitools import entry_point
from sitl.emulators import MtiEmulator, NovatelEmulator
from sitl.replay import Player, ReplayResult, ScriptedAutopilot, finish, free_udp_port, run_online, stop_service
from sitl.replay_source import ReplayInput, from_scenario

pytestmark = [pytest.mark.e2e, pytest.mark.slow]

# a short version of hover-jam15: 10 s to converge, 6 s outage, 6 s after (real time: ~25 s for the
# direct-sensor run, ~6 s for the MAVLink reference run at 4x)
SCENARIO = """
name = "hover-direct"
description = "short hover with a jamming outage, for the direct-sensor end-to-end test"
seed = 1
[origin]
lat_deg = 22.4196
lon_deg = 114.2068
alt_m = 20.0
[vehicle]
start_ned_m = [0.0, 0.0, -15.0]
heading_deg = 30.0
lever_arm_body_m = [0.10, 0.0, -0.35]
wander_m = 2.0
wander_yaw_deg = 6.0
[[segments]]
kind = "hover"
duration_s = 22.0
[imu]
class = "mti"
rate_hz = 100.0
[gnss]
class = "rt2"
rate_hz = 20.0
[[outages]]
start_s = 10.0
duration_s = 6.0
profile = "silence"
"""

MAX_NORMAL_H_RMS_M = 1.5
MAX_OUTAGE_H_RMS_M = 3.0
MAX_OUTAGE_H_END_M = 6.0


async def _fly(inp: ReplayInput, port: int, mti: MtiEmulator, nov: NovatelEmulator) -> ScriptedAutopilot:
    loop = asyncio.get_running_loop()
    proto = ScriptedAutopilot(inp)
    transport, _ = await loop.create_datagram_endpoint(lambda: proto, remote_addr=("127.0.0.1", port))
    t0 = inp.span_us[0]
    from pymavlink.dialects.v20 import ardupilotmega as mav2

    hb = proto.mav.heartbeat_encode(mav2.MAV_TYPE_HELICOPTER, mav2.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0,
                                    mav2.MAV_STATE_ACTIVE)  # fmt: skip
    try:
        deadline = time.monotonic() + 20.0
        while not proto.service_seen.is_set():
            assert time.monotonic() < deadline, "the service did not answer on the autopilot link"
            proto.send(hb)
            proto.send_origin()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(proto.service_seen.wait(), 0.25)
        # the sensors start 1 s from now; the autopilot's boot clock is the sample time from then on
        at = time.monotonic() + 1.0
        mti.start(at=at, t0_us=t0)
        nov.start(at=at, t0_us=t0)
        end_us = inp.span_us[1]
        next_hb = next_origin = 0.0
        while True:
            now = time.monotonic()
            proto.now_us = t0 + int((now - at) * 1e6)
            if proto.now_us > end_us + 1_000_000:
                break
            if now >= next_hb:
                proto.send(hb)
                next_hb = now + 1.0
            if now >= next_origin:
                proto.send_origin()
                next_origin = now + 5.0
            await asyncio.sleep(0.005)
    finally:
        transport.close()
    return proto


def _service_cmd(port: int, d: Path, extra: list[str]) -> list[str]:
    return [*entry_point("companion"), "run", "--autopilot", f"udpin:127.0.0.1:{port}", "--record-dir", str(d), *extra]


@pytest.fixture(scope="module")
def scenario_input(tmp_path_factory: pytest.TempPathFactory) -> ReplayInput:
    d: Path = tmp_path_factory.mktemp("scenario")
    (d / "hover-direct.toml").write_text(SCENARIO)
    return from_scenario(str(d / "hover-direct.toml"), seed=2)


@pytest.fixture(scope="module")
def flown_mavlink(tmp_path_factory: pytest.TempPathFactory, scenario_input: ReplayInput) -> ReplayResult:
    """The same flight with the sensors over MAVLink (the reference behaviour), at a 4x speed-up."""
    d: Path = tmp_path_factory.mktemp("mavlink")
    port = free_udp_port()
    env = {**os.environ, "COMPANION_LOG_FORMAT": "json"}
    with (d / "service.log").open("wb") as logf:
        proc = subprocess.Popen(_service_cmd(port, d, []), stdout=logf, stderr=subprocess.STDOUT, env=env)
        try:
            res = asyncio.run(run_online(scenario_input, "127.0.0.1", port, speed=4.0, progress=False))
        finally:
            res.service_exit = stop_service(proc)
    return res


@pytest.fixture(scope="module")
def flown(tmp_path_factory: pytest.TempPathFactory, scenario_input: ReplayInput) -> tuple[
        ReplayResult, dict[str, object]]:  # fmt: skip
    """Fly the short scenario once through the real service process with direct sensors."""
    d: Path = tmp_path_factory.mktemp("direct")
    inp = scenario_input
    mti = MtiEmulator(inp.imu, inp.attitude, baro=inp.baro)  # an MTi-G-710 class unit: it has a barometer
    nov = NovatelEmulator(inp.gnss)
    port = free_udp_port()
    cmd = _service_cmd(port, d, ["--imu", f"mti:{mti.path}:115200", "--gps", f"novatel:{nov.path}:115200"])
    env = {**os.environ, "COMPANION_LOG_FORMAT": "json"}
    with (d / "service.log").open("wb") as logf:
        proc = subprocess.Popen(cmd, stdout=logf, stderr=subprocess.STDOUT, env=env)
        try:
            proto = asyncio.run(_fly(inp, port, mti, nov))
        finally:
            code = stop_service(proc)
            stats: dict[str, object] = {"mti": dict(mti.stats), "novatel": dict(nov.stats),
                                        "mti_commands": list(mti.commands), "novatel_commands": list(nov.commands)}
            mti.close()
            nov.close()
    res = finish(proto, Player(proto), mode="direct")  # no IMU over MAVLink: no latency figures
    res.service_exit = code
    stats["log"] = (d / "service.log").read_text(errors="replace")
    stats["record_dir"] = str(d)
    s = res.score
    print(f"direct sensors: {s.n_estimates} estimates at {s.output_rate_hz:.1f} Hz, normal h/v RMS "
          f"{s.normal_h_rms_m:.2f}/{s.normal_v_rms_m:.2f} m, outage " +
          ", ".join(f"h RMS {o.h_rms_m:.2f} m end {o.h_end_m:.2f} m max gap {o.max_gap_s:.3f} s" for o in s.outages))
    return res, stats


class TestDirectSensors:
    """The service on direct MTi + NovAtel sensors keeps the autopilot supplied."""

    def test_devices_were_configured(self, flown: tuple[ReplayResult, dict[str, object]]) -> None:
        """The service sent the MTi and NovAtel set-ups and both emulators streamed."""
        _, stats = flown
        assert stats["mti_commands"] == [0x30, 0xC0, 0x10]
        assert stats["novatel_commands"][:2] == ["UNLOGALL", "LOG BESTPOSB ONTIME 0.05"]  # type: ignore[index]
        assert stats["mti"]["frames"] > 1000  # type: ignore[index]

    def test_the_mti_barometer_is_the_vertical_aid(self, flown: tuple[ReplayResult, dict[str, object]]) -> None:
        """inputs.baro_source auto with a direct MTi: its BaroPressure is asked for in the set-up and fused
        (its own clock, through the queue and the record); no reading of it left unused."""
        _, stats = flown
        log = str(stats["log"])
        assert '"mti_configured"' in log and '"baro_hz": 10.0' in log, _tail(stats)
        assert '"baro_on"' in log, _tail(stats)
        stop = [json.loads(line) for line in log.splitlines() if '"service_stop"' in line]
        assert stop and stop[-1].get("baro_fused", 0) > 50, _tail(stats)
        assert stop[-1].get("baro_direct_unused", 0) == 0

    def test_estimates_flow_and_are_finite(self, flown: tuple[ReplayResult, dict[str, object]]) -> None:
        """Estimates come back at the output rate, all finite."""
        res, stats = flown
        s = res.score
        assert s.n_estimates > 100, _tail(stats)
        assert s.nonfinite == 0
        assert 15.0 <= s.output_rate_hz <= 40.0

    def test_estimates_track_the_truth(self, flown: tuple[ReplayResult, dict[str, object]]) -> None:
        """With GNSS, the estimate sits on the simulated truth (autopilot frame, autopilot time base)."""
        res, stats = flown
        assert res.score.normal_h_rms_m < MAX_NORMAL_H_RMS_M, _tail(stats)
        assert res.score.normal_v_rms_m < 2 * MAX_NORMAL_H_RMS_M

    def test_outage(self, flown: tuple[ReplayResult, dict[str, object]]) -> None:
        """Through the GNSS silence the estimates continue and the error stays bounded."""
        res, _ = flown
        (o,) = res.score.outages
        assert o.max_gap_s < 0.3
        assert math.isfinite(o.h_rms_m) and o.h_rms_m < MAX_OUTAGE_H_RMS_M
        assert o.h_end_m < MAX_OUTAGE_H_END_M

    def test_outage_as_with_mavlink_inputs(self, flown: tuple[ReplayResult, dict[str, object]],
                                           flown_mavlink: ReplayResult) -> None:  # fmt: skip
        """Through the outage the direct-sensor estimate behaves as the MAVLink-input one (same flight)."""
        res, _ = flown
        (o_direct,) = res.score.outages
        (o_mav,) = flown_mavlink.score.outages
        print(f"outage h RMS direct {o_direct.h_rms_m:.2f} m vs MAVLink {o_mav.h_rms_m:.2f} m; end "
              f"{o_direct.h_end_m:.2f} vs {o_mav.h_end_m:.2f} m; normal {res.score.normal_h_rms_m:.2f} vs "
              f"{flown_mavlink.score.normal_h_rms_m:.2f} m")  # fmt: skip
        assert o_direct.h_rms_m < max(2.0 * o_mav.h_rms_m, o_mav.h_rms_m + 1.0)
        assert o_direct.h_end_m < max(2.0 * o_mav.h_end_m, o_mav.h_end_m + 2.0)
        assert res.score.normal_h_rms_m < max(2.0 * flown_mavlink.score.normal_h_rms_m, 0.5)
        assert o_mav.max_gap_s < 0.3 and o_direct.max_gap_s < 0.3

    def test_the_record_replays_to_the_same_estimates(self, flown: tuple[ReplayResult, dict[str, object]]) -> None:
        """One input path (issue 15): the MTi's and the NovAtel's bytes are in the flight record (SERIAL_CONTROL,
        with their arrival times on the service's clock), and the record fed back through the same drivers
        and a new core gives the estimates the autopilot received in flight."""
        from sitl.offline import offline_config, rerun_record

        res, stats = flown
        recs = sorted(Path(str(stats["record_dir"])).glob("companion-*.tlog"))
        assert recs and all(r.with_suffix(".clock.json").exists() for r in recs)
        sent: list[tuple[int, float, float, float]] = []

        def emit(dest: str, msg: Any) -> None:
            if msg.get_type() == "VISION_POSITION_ESTIMATE":
                sent.append((int(msg.usec), msg.x, msg.y, msg.z))

        core = rerun_record(recs, offline_config(sets=["inputs.imu=mti:/dev/null", "inputs.gps=novatel:/dev/null"]),
                            emit)
        assert core.counters.get("direct_sample_before_time_sync", 0) < 50
        flown_est = {int(t): p for t, p in zip(res.estimates.t_us, res.estimates.pos_ned_m, strict=True)}
        again = {t: (x, y, z) for t, x, y, z in sent}
        common = sorted(set(flown_est) & set(again))
        assert len(common) > 0.95 * len(flown_est), (len(common), len(flown_est), len(again))
        worst = max(float(np.abs(np.array(again[t]) - flown_est[t]).max()) for t in common)
        assert worst < 1e-4, worst  # float32 on the wire both times: the same numbers

    def test_service_exits_cleanly(self, flown: tuple[ReplayResult, dict[str, object]]) -> None:
        """SIGTERM stops the service with exit code 0."""
        res, stats = flown
        assert res.service_exit == 0, _tail(stats)


def _tail(stats: dict[str, object]) -> str:
    lines = str(stats.get("log", "")).splitlines()
    keep = [ln for ln in lines if any(k in ln for k in ("warning", "error", "serial", "mti", "novatel"))]
    with contextlib.suppress(Exception):
        keep = [json.dumps(json.loads(ln)) for ln in keep]
    return "\n".join(keep[-30:]) or "\n".join(lines[-30:])

