"""companion.signing against pymavlink's own MAVLink 2 signing, the key file rules, the [security] config."""

from __future__ import annotations

import argparse
import hashlib
import time
from pathlib import Path
from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.config import ConfigError, build_config, parse_sysids
from companion.params import ParamServer
from companion.signing import (
    NEW_STREAM_WINDOW,
    KeyFileError,
    LinkSigning,
    key_from_file,
    load_state,
    passphrase_to_key,
    save_state,
    signing_timestamp,
)

PASS = "s3cret passphrase for the test"
KEY = hashlib.sha256(PASS.encode()).digest()


def key_file(tmp_path: Path, content: bytes, mode: int = 0o600, name: str = "k") -> Path:
    p = tmp_path / name
    p.write_bytes(content)
    p.chmod(mode)
    return p


def signed_sender(key: bytes, sysid: int = 255, ts: int | None = None) -> Any:
    mav = mav2.MAVLink(None, srcSystem=sysid, srcComponent=190)
    mav.signing.secret_key = key
    mav.signing.link_id = 3
    mav.signing.timestamp = signing_timestamp(time.time()) if ts is None else ts
    mav.signing.sign_outgoing = True
    return mav


def param_set(mav: Any, value: float = 1.0) -> bytes:
    buf: bytes = mav.param_set_encode(1, 197, b"NAV_DOP_THRESH", value, 9).pack(mav)
    mav.seq = (mav.seq + 1) % 256
    return buf


class TestKeyFile:
    def test_passphrase_is_sha256_as_mavproxy(self, tmp_path: Path) -> None:
        """`signing setup <passphrase>` in MAVProxy: key = sha256(passphrase); the newline is not part of it."""
        assert key_from_file(key_file(tmp_path, (PASS + "\n").encode())) == KEY
        assert key_from_file(key_file(tmp_path, PASS.encode(), name="k2")) == KEY
        assert passphrase_to_key(PASS) == KEY

    def test_raw_32_bytes(self, tmp_path: Path) -> None:
        raw = bytes(range(1, 33))
        assert key_from_file(key_file(tmp_path, raw), "raw") == raw
        with pytest.raises(KeyFileError, match="exactly 32 bytes"):
            key_from_file(key_file(tmp_path, raw + b"\n", name="k2"), "raw")

    @pytest.mark.parametrize("mode", [0o644, 0o640, 0o604, 0o660, 0o602])
    def test_group_or_other_access_refused(self, tmp_path: Path, mode: int) -> None:
        """Readable or writable by group/others: refused, naming the mode and the fix, not the content."""
        p = key_file(tmp_path, PASS.encode(), mode)
        with pytest.raises(KeyFileError) as exc:
            key_from_file(p)
        msg = str(exc.value)
        assert f"{mode:04o}" in msg and "chmod 600" in msg
        assert PASS not in msg and KEY.hex() not in msg

    @pytest.mark.parametrize(("content", "why"), [
        (b"", "non-empty"), (b"\n", "non-empty"), (b"two\nsecretlines\n", "one non-empty line"),
        (b"\xff\xfe\x00", "not UTF-8"), (b"x" * 5000, "larger than"),
    ])
    def test_bad_content(self, tmp_path: Path, content: bytes, why: str) -> None:
        with pytest.raises(KeyFileError, match=why) as exc:
            key_from_file(key_file(tmp_path, content))
        assert "secretlines" not in str(exc.value) and "\\x" not in str(exc.value)  # content not echoed

    def test_missing_directory_zero_key(self, tmp_path: Path) -> None:
        with pytest.raises(KeyFileError, match="not found"):
            key_from_file(tmp_path / "absent")
        d = tmp_path / "dir"
        d.mkdir(mode=0o700)
        with pytest.raises(KeyFileError, match="not a regular file"):
            key_from_file(d)
        with pytest.raises(KeyFileError, match="all-zero"):
            key_from_file(key_file(tmp_path, bytes(32)), "raw")


class TestConfig:
    def test_security_keys_defaults(self) -> None:
        cfg = build_config()
        assert cfg["security.gcs_signing_key_file"] == ""
        assert cfg["security.gcs_require_signing"] is True
        assert cfg["security.param_sysids"] == "255,vehicle"

    def test_open_key_file_is_a_config_error(self, tmp_path: Path) -> None:
        p = key_file(tmp_path, PASS.encode(), 0o644)
        with pytest.raises(ConfigError, match=r"security.gcs_signing_key_file: .*0644.*chmod 600") as exc:
            build_config(None, {"security.gcs_signing_key_file": str(p), "link.gcs": "udpin:127.0.0.1:0"})
        assert PASS not in str(exc.value)

    def test_run_refuses_to_start(self, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
        """`companion run` with a group-readable key file: exit 2, a clear message, the key not shown."""
        from companion import service_cli

        p = key_file(tmp_path, PASS.encode(), 0o640)
        parser = argparse.ArgumentParser()
        service_cli.add_arguments(parser)
        args = parser.parse_args(["--autopilot", "udpin:127.0.0.1:0", "--gcs", "udpin:127.0.0.1:0", "--no-record",
                                  "--set", f"security.gcs_signing_key_file={p}"])
        assert service_cli.run(args) == 2
        err = capsys.readouterr().err
        assert "config error" in err and "chmod 600" in err and PASS not in err

    def test_check_with_key_prints_no_key(self, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
        from companion import config_cli

        p = key_file(tmp_path, PASS.encode())
        toml = tmp_path / "c.toml"
        toml.write_text(f'[security]\ngcs_signing_key_file = "{p}"\n')
        assert config_cli.run(argparse.Namespace(print_default=False, markdown=False, check=str(toml))) == 0
        out = capsys.readouterr()
        assert PASS not in out.out + out.err and KEY.hex() not in out.out + out.err

    @pytest.mark.parametrize(("text", "ids", "vehicle"), [
        ("255,vehicle", {255}, True), ("", set(), False), (" 1, 2 ,255 ", {1, 2, 255}, False), ("VEHICLE", set(), True),
    ])
    def test_sysids(self, text: str, ids: set[int], vehicle: bool) -> None:
        assert parse_sysids(text) == (frozenset(ids), vehicle)

    @pytest.mark.parametrize("text", ["0", "256", "-1", "gcs", "1;2", "1.5"])
    def test_bad_sysids(self, text: str) -> None:
        with pytest.raises(ConfigError, match=r"security\.param_sysids"):
            build_config(None, {"security.param_sysids": text})


class TestSignOutgoing:
    def test_pymavlink_accepts_our_signature(self) -> None:
        """A frame packed unsigned, signed here, verifies in pymavlink with the key (and fails without it)."""
        enc = mav2.MAVLink(None, srcSystem=1, srcComponent=197)
        s = LinkSigning(KEY, link_id=7)
        rx = mav2.MAVLink(None)
        rx.signing.secret_key = KEY
        for i in range(5):
            frame = s.sign(enc.heartbeat_encode(18, 8, 0, 0, 4).pack(enc))
            assert frame is not None
            (m,) = rx.parse_buffer(frame)
            assert m.get_type() == "HEARTBEAT" and m.get_signed() and m.get_link_id() == 7, i
        bad = mav2.MAVLink(None)
        bad.robust_parsing = True
        bad.signing.secret_key = hashlib.sha256(b"other").digest()
        (m,) = bad.parse_buffer(s.sign(enc.heartbeat_encode(18, 8, 0, 0, 4).pack(enc)) or b"")
        assert m.get_type() == "BAD_DATA"

    def test_resign_keeps_content_and_timestamps_increase(self) -> None:
        """A frame already signed with another key is re-signed; timestamps strictly increase."""
        other = signed_sender(hashlib.sha256(b"autopilot key").digest(), sysid=1)
        s = LinkSigning(KEY, clock=lambda: 1.6e9)
        rx = mav2.MAVLink(None)
        rx.signing.secret_key = KEY
        stamps = []
        for v in (1.0, 2.0, 3.0):
            out = s.sign(param_set(other, v))
            assert out is not None
            stamps.append(int.from_bytes(out[-12:-6], "little"))
            (m,) = rx.parse_buffer(out)
            assert m.get_signed() and m.param_value == v and m.get_srcSystem() == 1
        assert stamps == sorted(set(stamps)) and stamps[0] > signing_timestamp(1.6e9)

    def test_unsignable(self) -> None:
        from pymavlink.dialects.v10 import ardupilotmega as mav1

        v1 = mav1.MAVLink(None, srcSystem=1, srcComponent=1)
        s = LinkSigning(KEY)
        assert s.sign(v1.heartbeat_encode(2, 3, 0, 0, 4).pack(v1)) is None
        assert s.sign(b"\xfd\x01\x00") is None
        assert s.sign(b"\xfd\x01\x00\x00\x00\x01\x01\x34\x12\x00\x00\x00\x00") is None  # unknown message id

    def test_repr_has_no_key(self) -> None:
        s = LinkSigning(KEY)
        text = repr(s) + str(s) + f"{s!r}"
        assert KEY.hex() not in text and repr(KEY) not in text and str(list(KEY)) not in text


class TestCheckIncoming:
    def test_verdicts(self) -> None:
        s = LinkSigning(KEY)
        good = signed_sender(KEY)
        f1 = param_set(good)
        assert s.check(f1) == "signed"
        assert s.check(f1) == "replay"  # the same frame again
        assert s.check(param_set(good)) == "signed"
        assert s.check(param_set(signed_sender(hashlib.sha256(b"wrong").digest()))) == "bad_signature"
        plain = mav2.MAVLink(None, srcSystem=255, srcComponent=190)
        assert s.check(param_set(plain)) == "unsigned"
        tampered = bytearray(param_set(good, 5.0))
        tampered[12] ^= 0x40
        assert s.check(bytes(tampered)) == "bad_signature"
        assert s.check(param_set(good)[:-13]) == "bad_signature"  # signature cut off, flag kept
        assert s.check(b"\xfd\x00\x01" + bytes(9)) == "bad_signature"

    def test_old_new_stream_rejected(self) -> None:
        """A new stream more than a minute behind our clock is a replay; within the minute it is accepted."""
        now = 1.7e9
        s = LinkSigning(KEY, clock=lambda: now)
        t_now = signing_timestamp(now)
        assert s.check(param_set(signed_sender(KEY, ts=t_now - NEW_STREAM_WINDOW - 10))) == "replay"
        assert s.check(param_set(signed_sender(KEY, sysid=1, ts=t_now - NEW_STREAM_WINDOW + 100))) == "signed"

    def test_forged_future_timestamp_does_not_poison_the_stream(self) -> None:
        """A wrong-key frame with a far-future timestamp is not remembered (pymavlink's parser would)."""
        s = LinkSigning(KEY)
        far = signing_timestamp(time.time()) + 10**12
        assert s.check(param_set(signed_sender(hashlib.sha256(b"x").digest(), ts=far))) == "bad_signature"
        assert s.check(param_set(signed_sender(KEY))) == "signed"

    def test_streams_bounded(self) -> None:
        s = LinkSigning(KEY, max_streams=8)
        for sysid in range(1, 40):
            assert s.check(param_set(signed_sender(KEY, sysid=sysid))) == "signed"
        assert "streams=8" in repr(s)

    def test_admits_unsigned(self) -> None:
        assert not LinkSigning(KEY, require=True).admits_unsigned("GPS_RAW_INT")
        loose = LinkSigning(KEY, require=False)
        assert loose.admits_unsigned("PARAM_REQUEST_LIST") and loose.admits_unsigned("HEARTBEAT")
        for kind in ("PARAM_SET", "COMMAND_LONG", "COMMAND_INT", "FILE_TRANSFER_PROTOCOL", "LOG_ERASE"):
            assert not loose.admits_unsigned(kind)


class TestParamCheckHook:
    def test_check_refuses_with_old_value(self) -> None:
        """ParamServer asks the check before committing; a reason refuses and keeps the old value."""
        cfg = build_config()
        asked: list[tuple[str, object]] = []

        def check(path: str, value: object) -> str:
            asked.append((path, value))
            return "unsafe for the test" if value == 7.0 else ""

        ps = ParamServer(cfg, check=check)
        pv, why = ps.set("NAV_DOP_THRESH", 7.0)
        assert pv is not None and pv.value == cfg["outage.dop_threshold"] and "unsafe for the test" in why
        pv, why = ps.set("NAV_DOP_THRESH", 6.0)
        assert pv is not None and pv.value == 6.0 and why == ""
        assert asked == [("outage.dop_threshold", 7.0), ("outage.dop_threshold", 6.0)]
        _, why = ps.set("NAV_DOP_THRESH", 1000.0)  # out of range: refused before the check is asked
        assert "expected" in why and len(asked) == 2


class TestPersistence:
    """The replay memory survives a restart through ``state``/``restore`` and a mode-600 JSON file."""

    def test_a_frame_from_before_the_restart_is_a_replay_after_it(self, tmp_path: Path) -> None:
        frame = param_set(signed_sender(KEY))
        before = LinkSigning(KEY)
        assert before.check(frame) == "signed"
        path = tmp_path / "signing-gcs.json"
        save_state(path, before.state())
        assert LinkSigning(KEY).check(frame) == "signed"  # what a restart without the file accepts
        after = LinkSigning(KEY)
        assert after.restore(load_state(path)) == 1
        assert after.check(frame) == "replay"
        assert after.check(param_set(signed_sender(KEY))) == "signed"  # a fresh frame of that stream

    def test_file_is_owner_only_and_holds_no_key(self, tmp_path: Path) -> None:
        s = LinkSigning(KEY)
        s.check(param_set(signed_sender(KEY)))
        s.sign(param_set(mav2.MAVLink(None, srcSystem=1, srcComponent=197)))
        path = tmp_path / "signing-gcs.json"
        save_state(path, s.state())
        assert path.stat().st_mode & 0o777 == 0o600
        data = path.read_bytes()
        assert KEY not in data and KEY.hex().encode() not in data and PASS.encode() not in data
        assert not list(tmp_path.glob("*.tmp"))

    def test_outgoing_timestamps_keep_increasing_when_the_clock_starts_behind(self, tmp_path: Path) -> None:
        """A mini-PC without an RTC may boot with an old clock: signatures still go forward."""
        first = LinkSigning(KEY, clock=lambda: 1.7e9)
        out1 = first.sign(param_set(mav2.MAVLink(None, srcSystem=1, srcComponent=197)))
        assert out1 is not None
        path = tmp_path / "s.json"
        save_state(path, first.state())
        second = LinkSigning(KEY, clock=lambda: 1.6e9)  # three years behind
        second.restore(load_state(path))
        out2 = second.sign(param_set(mav2.MAVLink(None, srcSystem=1, srcComponent=197)))
        assert out2 is not None
        assert int.from_bytes(out2[-12:-6], "little") > int.from_bytes(out1[-12:-6], "little")

    @pytest.mark.parametrize("content", [b"", b"{", b"[]", b'{"version": 2}', b'{"version": 1, "timestamp": -1, '
                                         b'"streams": []}', b'{"version": 1, "timestamp": 5, "streams": [[1, 2]]}',
                                         b'{"version": 1, "timestamp": 5, "streams": [[1, 2, 300, 4]]}',
                                         b'{"version": 1, "timestamp": true, "streams": []}', b"\xff\xfe"])
    def test_bad_files_are_a_clear_error_and_change_nothing(self, tmp_path: Path, content: bytes) -> None:
        path = tmp_path / "s.json"
        path.write_bytes(content)
        s = LinkSigning(KEY)
        s.check(param_set(signed_sender(KEY)))
        before = s.state()
        with pytest.raises(ValueError):
            s.restore(load_state(path))
        assert s.state() == before

    def test_missing_file_is_none(self, tmp_path: Path) -> None:
        assert load_state(tmp_path / "none.json") is None
