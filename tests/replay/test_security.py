"""Security of the running service (issue 9, Security), end to end over loopback UDP with pymavlink peers.

One service with a flight recorder and a signed ground-station link; an autopilot peer streaming; and
four ground stations on their own sockets: one signing with the right key (sysid 255), one with the
right key but sysid 42 (not in ``security.param_sysids``), one unsigned and one signing with a wrong
key. Each phase sends its messages and waits for the service's answer (or for nothing to change).
"""

from __future__ import annotations

import asyncio
import functools
import hashlib
import io
import json
import logging
import math
import os
import struct
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
import structlog
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.config import build_config
from companion.recorder import Recorder
from companion.service import Service, wait_until
from companion.signing import signing_timestamp
from tests.replay.test_service_peer import SPEED, Gcs, Peer, fly, open_peer, wait_port

pytestmark = [pytest.mark.e2e, pytest.mark.slow]

PASSPHRASE = "correct horse battery staple 9"
KEY = hashlib.sha256(PASSPHRASE.encode()).digest()  # MAVProxy: `signing setup <passphrase>`
WRONG_KEY = hashlib.sha256(b"not the passphrase").digest()
REAL32 = mav2.MAV_PARAM_TYPE_REAL32


@dataclass
class Station(Gcs):
    """A ground station that also checks the companion's signatures with the right key (unsigned frames are
    let through, get_signed() False, so that the test sees them)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        self.rx.signing.secret_key = KEY
        self.rx.signing.allow_unsigned_callback = lambda _mav, _msg_id: True

    def param(self, name: str, since: float) -> list[float]:
        return [m.param_value for m in self.of_type("PARAM_VALUE", since) if m.param_id == name]

    def texts(self, since: float) -> str:
        """The STATUSTEXTs since then, joined (long ones arrive in 50-byte chunks)."""
        return "".join(m.text for m in self.of_type("STATUSTEXT", since))


@dataclass
class Run:
    svc: Service
    peer: Peer
    good: Station
    other: Station
    unsigned: Station
    wrong: Station
    marks: dict[str, float]
    values: dict[str, float]
    log_text: str
    folder: Path
    before: set[str]
    tlog: bytes
    alive_after_files: bool
    task_done_early: bool


async def _param_answer(st: Station, name: str, since: float) -> bool:
    return await wait_until(lambda: bool(st.param(name, since)), 3.0)


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Run:
    tmp = tmp_path_factory.mktemp("security")
    key_file = tmp / "gcs.key"
    key_file.write_text(PASSPHRASE + "\n")
    key_file.chmod(0o600)
    folder = tmp / "records"
    cfg = build_config(None, {
        "link.autopilot": "udpin:127.0.0.1:0", "link.gcs": "udpin:127.0.0.1:0",
        "recorder.folder": str(folder), "security.gcs_signing_key_file": str(key_file),
    })
    buf = io.StringIO()
    log = structlog.wrap_logger(
        structlog.PrintLogger(buf),
        processors=[structlog.processors.add_log_level, structlog.processors.JSONRenderer()],
        wrapper_class=structlog.make_filtering_bound_logger(logging.DEBUG), cache_logger_on_first_use=False,
    )
    recorder = Recorder(folder, 64 << 20, 0)

    async def main() -> Run:
        svc = Service(cfg, log, recorder=recorder, reset_counter_start=0)
        task = asyncio.create_task(svc.run())
        loop = asyncio.get_running_loop()
        port = await wait_port(svc)
        gport = await wait_port(svc, "gcs")
        peer = await open_peer(port, Peer())
        stations = [Station(255, KEY), Station(42, KEY), Station(255, None), Station(255, WRONG_KEY)]
        for st in stations:
            await loop.create_datagram_endpoint(functools.partial(lambda s: s, st), remote_addr=("127.0.0.1", gport))
        good, other, unsigned, wrong = stations
        flying = asyncio.create_task(fly(peer, 60.0, speed=SPEED))
        await wait_until(lambda: svc.core.ap_sysid is not None and svc.core.filter is not None, 5.0)
        marks: dict[str, float] = {}
        values: dict[str, float] = {}
        hb = (mav2.MAV_TYPE_GCS, mav2.MAV_AUTOPILOT_INVALID, 0, 0, 0)

        # --- the signed GCS is the peer of the UDP link; its PARAM_SET works
        good.send(good.mav.heartbeat_encode(*hb))
        marks["good"] = time.monotonic()
        good.send(good.mav.param_set_encode(1, 197, b"NAV_DOP_THRESH", 6.0, REAL32))
        await _param_answer(good, "NAV_DOP_THRESH", marks["good"])
        good.send(good.mav.command_long_encode(1, 1, mav2.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0))
        good.send(good.mav.param_set_encode(1, 1, b"GOOD_AP_PARAM", 1.0, REAL32))
        replayable = good.send(good.mav.param_set_encode(1, 197, b"NAV_GPS_TOUT", 2.0, REAL32))
        good.send(good.mav.param_set_encode(1, 197, b"NAV_GPS_TOUT", 1.5, REAL32))
        await wait_until(lambda: good.param("NAV_GPS_TOUT", marks["good"])[-1:] == [1.5], 3.0)

        # --- unsigned and wrongly signed: PARAM_SET, COMMAND_LONG to us and to the autopilot, HEARTBEAT
        marks["attack"] = time.monotonic()
        for st, value in ((unsigned, 7.0), (wrong, 8.0)):
            st.send(st.mav.heartbeat_encode(*hb))
            st.send(st.mav.param_set_encode(1, 197, b"NAV_DOP_THRESH", value, REAL32))
            st.send(st.mav.param_request_list_encode(1, 197))
            st.send(st.mav.command_long_encode(1, 197, mav2.MAV_CMD_REQUEST_MESSAGE, 0, 0, 0, 0, 0, 0, 0, 0))
            st.send(st.mav.command_long_encode(1, 1, mav2.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))
            st.send(st.mav.param_set_encode(1, 1, b"EVIL_AP_PARAM", value, REAL32))
        unsigned.transport.sendto(replayable)  # a recorded good frame sent again
        c = svc.core.counters
        await wait_until(lambda: c["gcs_replay_rejected"] >= 1 and c["gcs_bad_signature_rejected"] >= 5
                         and c["gcs_unsigned_rejected"] >= 5, 3.0)
        await asyncio.sleep(0.3)  # anything wrongly accepted would have been answered by now
        values["dop_after_attack"] = float(svc.core.cfg["outage.dop_threshold"])
        values["gps_tout_after_replay"] = float(svc.core.cfg["outage.gps_timeout_s"])

        # --- the filter's safety: refused with the old value and a STATUSTEXT saying why
        good.send(good.mav.heartbeat_encode(*hb))
        for name, bad in (("NAV_GPS_HNSE", -1.0), ("NAV_ACC_NSE", math.nan), ("NAV_GYR_NSE", math.inf),
                          ("NAV_MIN_PSIG", 0.0), ("NAV_LEVER_X", 11.0), ("NAV_OUT_RATE", 0.0)):
            marks[name] = time.monotonic()
            good.send(good.mav.param_set_encode(1, 197, name.encode(), bad, REAL32))
            await _param_answer(good, name, marks[name])

        # --- a correctly signed station whose sysid is not allowed: refused, told so
        marks["other"] = time.monotonic()
        other.send(other.mav.param_set_encode(1, 197, b"NAV_JUMP_S", 9.0, REAL32))
        await _param_answer(other, "NAV_JUMP_S", marks["other"])
        other.send(other.mav.command_long_encode(1, 197, mav2.MAV_CMD_REQUEST_MESSAGE, 0, 0, 0, 0, 0, 0, 0, 0))
        await wait_until(lambda: bool(other.of_type("COMMAND_ACK", marks["other"])), 3.0)
        values["jump_after_other"] = float(svc.core.cfg["outage.jump_after_s"])

        # --- files: FTP and log download/erase addressed to the companion (nothing exists to serve them)
        good.send(good.mav.heartbeat_encode(*hb))
        marks["files"] = time.monotonic()
        for opcode, path in ((4, b"/etc/passwd"), (6, b"../../evil.txt"), (6, str(tmp / "evil2.txt").encode()),
                             (10, b"../records"), (14, b"/etc/hostname\x00x"), (8, b"/")):
            payload = bytearray(251)
            struct.pack_into("<HBBBBBBI", payload, 0, 1, 0, opcode, len(path), 0, 0, 0, 0)
            payload[12:12 + len(path)] = path
            for st in (good, unsigned):
                st.send(st.mav.file_transfer_protocol_encode(0, 1, 197, list(payload)))
        for st in (good, unsigned):
            st.send(st.mav.log_request_list_encode(1, 197, 0, 0xFFFF))
            st.send(st.mav.log_request_data_encode(1, 197, 1, 0, 0xFFFFFFFF))
            st.send(st.mav.log_erase_encode(1, 197))
            st.send(st.mav.log_request_end_encode(1, 197))
            st.send(st.mav.command_long_encode(1, 197, mav2.MAV_CMD_PREFLIGHT_STORAGE, 0, 2, 2, 0, 0, 0, 0, 0))
            st.send(st.mav.command_long_encode(1, 197, mav2.MAV_CMD_LOGGING_START, 0, 0, 0, 0, 0, 0, 0, 0))
        await wait_until(lambda: len(good.of_type("COMMAND_ACK", marks["files"])) >= 2, 3.0)
        marks["alive"] = time.monotonic()
        alive = await wait_until(
            lambda: any(m.get_srcComponent() == 197 for m in good.of_type("HEARTBEAT", marks["alive"])), 3.0)

        task_done_early = task.done()
        flying.cancel()
        svc.stop()
        await asyncio.wait_for(task, 5.0)
        for st in stations:
            st.transport.close()
        peer.close()
        before = {p.name for p in folder.iterdir()}
        tlog = b"".join(p.read_bytes() for p in sorted(folder.glob("*.tlog")))
        return Run(svc, peer, good, other, unsigned, wrong, marks, values, buf.getvalue(), folder, before, tlog,
                   alive, task_done_early)

    return asyncio.run(main())


class TestSigning:
    """Only correctly signed ground-station traffic is acted on or routed; what the service sends is signed."""

    def test_signed_peer_sets_a_parameter(self, run: Run) -> None:
        """The right key: PARAM_SET NAV_DOP_THRESH=6 confirmed by PARAM_VALUE and in effect."""
        assert run.good.param("NAV_DOP_THRESH", run.marks["good"])[:1] == [pytest.approx(6.0)]
        assert run.values["dop_after_attack"] == pytest.approx(6.0)

    def test_unsigned_and_wrong_key_cannot(self, run: Run) -> None:
        """Unsigned and wrong-key PARAM_SET do not change the value, and the counters rise."""
        c = run.svc.core.counters
        assert run.values["dop_after_attack"] == pytest.approx(6.0)
        assert c["gcs_unsigned_rejected"] >= 5 and c["gcs_bad_signature_rejected"] >= 5
        assert c["gcs_unsigned_ignored"] >= 1  # the unsigned HEARTBEAT: counted, not routed
        assert 7.0 not in run.good.param("NAV_DOP_THRESH", 0) and 8.0 not in run.good.param("NAV_DOP_THRESH", 0)
        texts = run.good.texts(run.marks["attack"])
        assert "unsigned PARAM_SET from sysid 255 rejected" in texts
        assert "wrongly signed HEARTBEAT from sysid 255 rejected" in texts

    def test_replayed_frame_rejected(self, run: Run) -> None:
        """A recorded, correctly signed PARAM_SET sent again is a replay: the later value stays."""
        assert run.svc.core.counters["gcs_replay_rejected"] >= 1
        assert run.values["gps_tout_after_replay"] == pytest.approx(1.5)

    def test_rejected_not_routed_to_autopilot(self, run: Run) -> None:
        """The autopilot gets the signed GCS's command and PARAM_SET, none of the attackers'."""
        cmds = [m.command for m in run.peer.commands if m.get_srcSystem() == 255]
        assert mav2.MAV_CMD_REQUEST_MESSAGE in cmds
        assert mav2.MAV_CMD_COMPONENT_ARM_DISARM not in cmds
        ids = {m.param_id for m in run.peer.of_type("PARAM_SET")}
        assert "GOOD_AP_PARAM" in ids and "EVIL_AP_PARAM" not in ids
        hb = [m for m in run.peer.of_type("HEARTBEAT") if m.get_srcSystem() == 255]
        assert hb and all(m._header.incompat_flags & 1 for m in hb)  # only the signed GCS's heartbeats

    def test_attackers_get_nothing(self, run: Run) -> None:
        """The UDP reply address follows signed datagrams only: no answers, no telemetry to the others."""
        assert not run.unsigned.received
        assert not run.wrong.received

    def test_outgoing_signed(self, run: Run) -> None:
        """Everything reaching the GCS (the companion's own and the autopilot's routed) checks with the key."""
        msgs = [m for _, m in run.good.received]
        assert len(msgs) > 50
        assert all(m.get_signed() for m in msgs), {m.get_type() for m in msgs if not m.get_signed()}
        assert any(m.get_srcComponent() == 1 for m in msgs) and any(m.get_srcComponent() == 197 for m in msgs)
        assert run.svc.signing["gcs"].signed_out >= len(msgs)


class TestParameterSafety:
    """Values that would make the filter unsafe are refused with the old value and a STATUSTEXT."""

    @pytest.mark.parametrize(("name", "old", "why"), [
        ("NAV_GPS_HNSE", 0.0, "expected a number in [0, 100]"), ("NAV_ACC_NSE", 0.0, "not a number"),
        ("NAV_GYR_NSE", 0.0, "inf"), ("NAV_MIN_PSIG", 0.2, "[0.001, 100]"), ("NAV_LEVER_X", 0.0, "[-10, 10]"),
        ("NAV_OUT_RATE", 30.0, "[1, 1000]"),
    ])
    def test_refused_with_old_value(self, run: Run, name: str, old: float, why: str) -> None:
        since = run.marks[name]
        assert run.good.param(name, since)[:1] == [pytest.approx(old)]
        texts = run.good.texts(since)
        assert name in texts and why in texts, texts


class TestSysidAllowList:
    """security.param_sysids (default 255 and the vehicle's own id)."""

    def test_param_set_from_other_sysid_refused(self, run: Run) -> None:
        """Sysid 42, correctly signed: PARAM_VALUE with the old value, STATUSTEXT why, value unchanged."""
        since = run.marks["other"]
        assert run.other.param("NAV_JUMP_S", since)[:1] == [pytest.approx(30.0)]  # the default, unchanged
        assert run.values["jump_after_other"] == pytest.approx(30.0)
        assert "Nav: NAV_JUMP_S: refused, sysid 42 is not in security.param_sysids" in run.other.texts(since)
        assert run.svc.core.counters["param_set_sysid_refused"] == 1

    def test_command_from_other_sysid_denied(self, run: Run) -> None:
        """COMMAND_LONG to the companion from sysid 42: COMMAND_ACK DENIED."""
        acks = run.other.of_type("COMMAND_ACK", run.marks["other"])
        assert acks and acks[0].result == mav2.MAV_RESULT_DENIED and acks[0].target_system == 42


class TestNothingFromMessages:
    """FTP, log download/erase and storage commands addressed to the companion do nothing."""

    def test_no_files_written_or_read(self, run: Run, tmp_path_factory: pytest.TempPathFactory) -> None:
        """The record folder holds only the flight record (with its clock sidecar) and the reset counter; no file
        appears elsewhere."""
        assert run.before and all(n.endswith((".tlog", ".clock.json")) for n in run.before)
        assert any(n.endswith(".tlog") for n in run.before)
        base = run.folder.parent
        assert not (base / "evil2.txt").exists()
        assert not list(base.rglob("evil*.txt"))
        assert not (Path.cwd().parent.parent / "evil.txt").exists() and not (Path.cwd() / "evil.txt").exists()
        since = run.marks["files"]
        served = [m for t, m in run.good.received if t >= since and m.get_type() in ("LOG_ENTRY", "LOG_DATA")]
        assert not served
        # FTP requests are answered at once (companion/ftp.py), each with a NAK and no data
        ftp = [bytes(m.payload) for m in run.good.of_type("FILE_TRANSFER_PROTOCOL", since)]
        assert len(ftp) == 6 and {p[3] for p in ftp} == {129} and {p[4] for p in ftp} == {1}
        assert {p[5]: p[12] for p in ftp} == {4: 10, 6: 9, 10: 9, 14: 10, 8: 9}  # FileNotFound / FileProtected
        acks = run.good.of_type("COMMAND_ACK", since)
        assert {a.result for a in acks if a.get_srcComponent() == 197} == {mav2.MAV_RESULT_UNSUPPORTED}
        assert b"root:" not in run.tlog  # /etc/passwd was not read into anything sent

    def test_service_keeps_running(self, run: Run) -> None:
        """Heartbeats from the companion after all of it, no handler error, no early exit."""
        assert run.alive_after_files and not run.task_done_early
        assert run.svc.core.counters["handler_error"] == 0


class TestKeyNeverWritten:
    """The key appears nowhere: not in the log, the flight record, or the printed configuration."""

    def needles(self) -> list[bytes]:
        return [KEY, KEY.hex().encode(), KEY.hex().upper().encode(), PASSPHRASE.encode()]

    def test_not_in_tlog(self, run: Run) -> None:
        assert len(run.tlog) > 10_000
        for n in self.needles():
            assert n not in run.tlog

    def test_not_in_log(self, run: Run) -> None:
        assert "gcs_signing" in run.log_text and "input_rejected" in run.log_text
        # the start-up record of the non-default settings names the key file, never its content
        start = next(json.loads(ln) for ln in run.log_text.splitlines() if '"config_not_default"' in ln)
        assert start["security.gcs_signing_key_file"].endswith("gcs.key") and "link.gcs" in start
        text = run.log_text.encode()
        for n in self.needles():
            assert n not in text
        assert repr(KEY) not in run.log_text and str(list(KEY)) not in run.log_text

    def test_not_in_printed_config(self, run: Run, capsys: pytest.CaptureFixture[str]) -> None:
        import argparse

        from companion import config_cli

        assert config_cli.run(argparse.Namespace(print_default=True, markdown=False, check=None)) == 0
        out = capsys.readouterr().out
        assert "gcs_signing_key_file" in out
        for n in self.needles():
            assert n.decode("latin-1") not in out

    def test_tlog_holds_no_rejected_frame(self, run: Run, tmp_path: Path) -> None:
        """The recorder skips refused frames: no attacker PARAM_SET is in the record to be replayed later."""
        p = tmp_path / "all.tlog"
        p.write_bytes(run.tlog)
        conn = mavutil.mavlink_connection(str(p))
        seen: list[Any] = []
        while (m := conn.recv_match(type="PARAM_SET")) is not None:
            seen.append(m)
        conn.close()
        assert {m.param_id for m in seen} >= {"NAV_DOP_THRESH", "GOOD_AP_PARAM"}
        assert "EVIL_AP_PARAM" not in {m.param_id for m in seen}
        assert all(m.param_value not in (7.0, 8.0) for m in seen if m.param_id == "NAV_DOP_THRESH")
        assert os.path.getsize(p) == len(run.tlog)


def test_lenient_signing_and_vehicle_only_sysids(tmp_path: Path) -> None:
    """gcs_require_signing=false: unsigned reads answered, unsigned writes and bad signatures still refused;
    param_sysids="vehicle": the GCS (255) is refused even signed, the autopilot's own id may set."""
    key_file = tmp_path / "raw.key"
    key_file.write_bytes(KEY)
    key_file.chmod(0o400)
    cfg = build_config(None, {
        "link.autopilot": "udpin:127.0.0.1:0", "link.gcs": "udpin:127.0.0.1:0", "recorder.enabled": False,
        "security.gcs_signing_key_file": str(key_file), "security.signing_key_format": "raw",
        "security.gcs_require_signing": False, "security.param_sysids": "vehicle",
    })

    async def main() -> dict[str, Any]:
        from tests.replay.test_service_peer import NullLog

        svc = Service(cfg, NullLog(), reset_counter_start=0)
        task = asyncio.create_task(svc.run())
        loop = asyncio.get_running_loop()
        port = await wait_port(svc)
        gport = await wait_port(svc, "gcs")
        peer = await open_peer(port, Peer())
        unsigned, wrong, good = Station(255, None), Station(255, WRONG_KEY), Station(255, KEY)
        for st in (unsigned, wrong, good):
            await loop.create_datagram_endpoint(functools.partial(lambda s: s, st), remote_addr=("127.0.0.1", gport))
        flying = asyncio.create_task(fly(peer, 30.0, speed=SPEED))
        await wait_until(lambda: svc.core.ap_sysid is not None, 5.0)
        c = svc.core.counters
        t0 = time.monotonic()
        unsigned.send(unsigned.mav.param_request_read_encode(1, 197, b"NAV_DOP_THRESH", -1))
        read_ok = await _param_answer(unsigned, "NAV_DOP_THRESH", t0)
        unsigned.send(unsigned.mav.param_set_encode(1, 197, b"NAV_DOP_THRESH", 7.0, REAL32))
        unsigned.send(unsigned.mav.command_long_encode(1, 1, mav2.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0,
                                                       0, 0))
        wrong.send(wrong.mav.param_request_read_encode(1, 197, b"NAV_DOP_THRESH", -1))
        await wait_until(lambda: c["gcs_unsigned_rejected"] >= 2 and c["gcs_bad_signature_rejected"] >= 1, 3.0)
        t1 = time.monotonic()
        good.send(good.mav.param_set_encode(1, 197, b"NAV_DOP_THRESH", 6.0, REAL32))
        await _param_answer(good, "NAV_DOP_THRESH", t1)
        good.send(good.mav.command_long_encode(1, 197, mav2.MAV_CMD_REQUEST_MESSAGE, 0, 0, 0, 0, 0, 0, 0, 0))
        await wait_until(lambda: bool(good.of_type("COMMAND_ACK", t1)), 3.0)
        peer.send(peer.mav.param_set_encode(1, 197, b"NAV_JUMP_S", 9.0, REAL32))  # the vehicle's own id
        await wait_until(lambda: svc.core.cfg["outage.jump_after_s"] == 9.0, 3.0)
        res = {"read_ok": read_ok, "counters": dict(c), "dop": svc.core.cfg["outage.dop_threshold"],
               "jump": svc.core.cfg["outage.jump_after_s"], "good_pv": good.param("NAV_DOP_THRESH", t1),
               "ack": [a.result for a in good.of_type("COMMAND_ACK", t1)],
               "arm": [m for m in peer.commands if m.command == mav2.MAV_CMD_COMPONENT_ARM_DISARM],
               "unsigned_msgs": [m for _, m in unsigned.received]}
        flying.cancel()
        svc.stop()
        await asyncio.wait_for(task, 5.0)
        for st in (unsigned, wrong, good):
            st.transport.close()
        peer.close()
        return res

    res = asyncio.run(main())
    assert res["read_ok"] and res["counters"]["gcs_unsigned_accepted"] >= 1
    assert res["counters"]["gcs_unsigned_rejected"] >= 2 and res["counters"]["gcs_bad_signature_rejected"] >= 1
    assert not res["arm"]  # the unsigned command was not routed to the autopilot
    default_dop = float(build_config()["outage.dop_threshold"])
    assert res["dop"] == default_dop and res["good_pv"][:1] == [default_dop]  # signed, but 255 is not in "vehicle"
    assert res["ack"] == [mav2.MAV_RESULT_DENIED]
    assert res["jump"] == 9.0  # the autopilot's own system id is allowed
    assert res["counters"]["param_set_sysid_refused"] == 1


def test_autopilot_link_signing(tmp_path: Path) -> None:
    """security.autopilot_signing_key_file: a signing autopilot is flown as usual (estimates go out signed);
    an unsigned sender on the autopilot port cannot set parameters nor receive anything."""
    key_file = tmp_path / "ap.key"
    key_file.write_text(PASSPHRASE + "\n")
    key_file.chmod(0o600)
    cfg = build_config(None, {
        "link.autopilot": "udpin:127.0.0.1:0", "recorder.enabled": False,
        "security.autopilot_signing_key_file": str(key_file),
    })

    async def main() -> dict[str, Any]:
        from tests.replay.test_service_peer import NullLog

        svc = Service(cfg, NullLog(), reset_counter_start=0)
        task = asyncio.create_task(svc.run())
        loop = asyncio.get_running_loop()
        port = await wait_port(svc)
        ap = Peer()
        ap.mav.signing.secret_key = KEY
        ap.mav.signing.link_id = 0
        ap.mav.signing.timestamp = signing_timestamp(time.time())
        ap.mav.signing.sign_outgoing = True
        peer = await open_peer(port, ap)
        spoofer = Station(1, None)  # claims to be the autopilot's system, unsigned
        await loop.create_datagram_endpoint(lambda: spoofer, remote_addr=("127.0.0.1", port))
        flying = asyncio.create_task(fly(peer, 30.0, speed=SPEED))
        await wait_until(lambda: len(peer.of_type("VISION_POSITION_ESTIMATE")) > 20, 8.0)
        spoofer.send(spoofer.mav.param_set_encode(1, 197, b"NAV_DOP_THRESH", 7.0, REAL32))
        spoofer.send(spoofer.mav.heartbeat_encode(mav2.MAV_TYPE_QUADROTOR, mav2.MAV_AUTOPILOT_PX4, 0, 0, 4))
        c = svc.core.counters
        await wait_until(lambda: c["autopilot_unsigned_rejected"] >= 1 and c["autopilot_unsigned_ignored"] >= 1, 3.0)
        await asyncio.sleep(0.2)
        check = mav2.MAVLink(None)
        check.signing.secret_key = KEY
        check.robust_parsing = True
        out = [m for _, m in peer.received]
        verified = [v for m in out for v in check.parse_buffer(bytes(m.get_msgbuf())) or []]
        res = {"n_out": len(out), "verified": [v.get_signed() for v in verified],
               "vpe": len(peer.of_type("VISION_POSITION_ESTIMATE")), "dop": svc.core.cfg["outage.dop_threshold"],
               "kind": svc.core.ap_kind, "counters": dict(c), "spoofer_rx": len(spoofer.received)}
        flying.cancel()
        svc.stop()
        await asyncio.wait_for(task, 5.0)
        spoofer.transport.close()
        peer.close()
        return res

    res = asyncio.run(main())
    assert res["vpe"] > 20 and res["n_out"] > 20
    assert len(res["verified"]) == res["n_out"] and all(res["verified"])
    # unchanged from the default; the spoofed PX4 heartbeat was not taken
    assert res["dop"] == float(build_config()["outage.dop_threshold"]) and res["kind"] == "ardupilot"
    assert res["counters"]["autopilot_unsigned_rejected"] >= 1 and res["spoofer_rx"] == 0


def test_replay_memory_survives_a_restart(tmp_path: Path) -> None:
    """security.signing_state_folder: a signed PARAM_SET captured before a restart is a replay after it
    (the second run refuses it and keeps the value set later); with the folder empty it would be taken."""
    key_file = tmp_path / "gcs.key"
    key_file.write_text(PASSPHRASE + "\n")
    key_file.chmod(0o600)
    state = tmp_path / "state"
    base = {"link.autopilot": "udpin:127.0.0.1:0", "link.gcs": "udpin:127.0.0.1:0", "recorder.enabled": False,
            "security.gcs_signing_key_file": str(key_file)}

    async def one_run(cfg: Any, frames: list[bytes], send_new: float | None) -> dict[str, Any]:
        from tests.replay.test_service_peer import NullLog

        svc = Service(cfg, NullLog(), reset_counter_start=0)
        task = asyncio.create_task(svc.run())
        loop = asyncio.get_running_loop()
        gport = await wait_port(svc, "gcs")
        st = Station(255, KEY)
        await loop.create_datagram_endpoint(functools.partial(lambda s: s, st), remote_addr=("127.0.0.1", gport))
        t0 = time.monotonic()
        if send_new is not None:
            frames.append(st.send(st.mav.param_set_encode(1, 197, b"NAV_GPS_TOUT", send_new, REAL32)))
            await _param_answer(st, "NAV_GPS_TOUT", t0)
        else:
            for f in frames:
                st.transport.sendto(f)
            c = svc.core.counters
            await wait_until(lambda: c["gcs_replay_rejected"] >= 1 or svc.core.cfg["outage.gps_timeout_s"] == 2.5,
                             3.0)
            await asyncio.sleep(0.2)
        out = {"counters": dict(svc.core.counters), "tout": svc.core.cfg["outage.gps_timeout_s"]}
        svc.stop()
        await asyncio.wait_for(task, 5.0)
        st.transport.close()
        return out

    frames: list[bytes] = []
    def cfg() -> Any:  # a fresh one per run: a PARAM_SET changes the Config object it is applied to
        return build_config(None, {**base, "security.signing_state_folder": str(state)})

    first = asyncio.run(one_run(cfg(), frames, 2.5))
    assert first["tout"] == 2.5 and len(frames) == 1
    saved = state / "signing-gcs.json"
    assert saved.exists() and saved.stat().st_mode & 0o777 == 0o600
    again = asyncio.run(one_run(cfg(), frames, None))  # the captured frame, replayed after the restart
    assert again["counters"]["gcs_replay_rejected"] == 1, again["counters"]
    assert again["tout"] == float(build_config()["outage.gps_timeout_s"])  # not applied
    forgetful = asyncio.run(one_run(build_config(None, {**base, "security.signing_state_folder": ""}), frames, None))
    assert forgetful["counters"].get("gcs_replay_rejected", 0) == 0  # the limit the state file removes
    assert forgetful["tout"] == 2.5
    # a damaged state file is counted and logged; the service starts and the frame is taken (memory lost)
    saved.write_bytes(b'{"version": 1, "timestamp": "soon"')
    damaged = asyncio.run(one_run(cfg(), frames, None))
    assert damaged["counters"]["signing_state_bad"] == 1 and damaged["tout"] == 2.5
    assert saved.read_bytes().startswith(b'{"version":1')  # rewritten whole at the next save


def test_state_folder_auto_is_systemds_state_directory(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """`auto` = $STATE_DIRECTORY (what StateDirectory=companion gives the unit); unset = not kept, said in the log."""
    from tests.replay.test_service_peer import NullLog

    key_file = tmp_path / "gcs.key"
    key_file.write_text(PASSPHRASE + "\n")
    key_file.chmod(0o600)
    cfg = {"link.autopilot": "udpin:127.0.0.1:0", "link.gcs": "udpin:127.0.0.1:0", "recorder.enabled": False,
           "security.gcs_signing_key_file": str(key_file)}
    monkeypatch.setenv("STATE_DIRECTORY", str(tmp_path / "state"))
    svc = Service(build_config(None, cfg), NullLog(), reset_counter_start=0)
    assert svc._signing_state_path("gcs") == tmp_path / "state" / "signing-gcs.json"
    monkeypatch.delenv("STATE_DIRECTORY")
    buf = io.StringIO()
    log = structlog.wrap_logger(structlog.PrintLogger(buf), processors=[structlog.processors.JSONRenderer()])
    svc = Service(build_config(None, cfg), log, reset_counter_start=0)
    assert svc._signing_state_path("gcs") is None
    assert "signing_state_not_kept" in buf.getvalue()
