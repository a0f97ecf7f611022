"""The configuration schema, the TOML loader's validation, and the `companion config` / `run` CLI errors."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from companion import config_cli
from companion.cli import main as companion_main
from companion.config import (
    KEYS,
    PARAM_KEYS,
    SCHEMA,
    ConfigError,
    build_config,
    default_toml,
    load_toml,
    markdown_table,
)


class TestSchema:
    """The schema is complete, self-consistent and documented."""

    def test_defaults_are_valid(self) -> None:
        """Every default passes its own key's validation; every key has a description."""
        for k in SCHEMA:
            assert k.validate(k.default) == k.default
            assert k.description
        assert len(KEYS) == len(SCHEMA)  # no duplicate paths

    def test_param_ids_fit_mavlink(self) -> None:
        """MAVLink parameter ids are unique and at most 16 characters; tunables are numbers."""
        ids = [k.param for k in SCHEMA if k.param]
        assert len(ids) == len(set(ids)) == len(PARAM_KEYS)
        assert all(len(i) <= 16 for i in ids)
        assert all(PARAM_KEYS[i].type in (int, float) for i in ids)

    def test_print_default_round_trips(self, tmp_path: Path) -> None:
        """The printed default file loads back to exactly the defaults, with units in comments."""
        text = default_toml()
        p = tmp_path / "d.toml"
        p.write_text(text)
        values = load_toml(p)
        assert values == {k.path: k.default for k in SCHEMA}
        assert "[s]" in text and "[Hz]" in text

    def test_markdown_has_every_key(self) -> None:
        """`companion config --markdown`: one table row per key, with its default and unit."""
        md = markdown_table()
        for k in SCHEMA:
            assert f"`{k.path}`" in md
        assert md.count("\n") == len(SCHEMA) + 2


class TestValidation:
    """Bad files are refused with an error naming the key, the value and what was expected."""

    @pytest.mark.parametrize(
        ("text", "needles"),
        [
            ("[outage]\ndop_threshold = -1\n", ["outage.dop_threshold", "-1", "[0.5, 100]"]),
            ("[outage]\ndop_threshold = \"high\"\n", ["outage.dop_threshold", "'high'", "a number"]),
            ("[outage]\ndop = 3\n", ["outage.dop", "unknown key", "dop_threshold"]),
            ("[nosuch]\nx = 1\n", ["[nosuch]", "unknown section"]),
            ("[output]\nodometry = 1\n", ["output.odometry", "a boolean"]),
            ("[mavlink]\ncompid = 2.5\n", ["mavlink.compid", "2.5", "an integer"]),
            ("[frames]\nconvention = \"enu\"\n", ["frames.convention", "'enu'", "'ardupilot'"]),
            ("[ekf_source]\noutage_set = 1\n", ["ekf_source.outage_set", "normal_set"]),
            ("[outage\n", ["invalid TOML"]),
            ("[link]\nautopilot = \"udpin:127.0.0.1\"\n", ["link.autopilot", "ADDR:PORT"]),
            ("[inputs]\ngps = \"ublox:/dev/ttyS0\"\n", ["inputs.gps", "nmea:DEV"]),
            # issue 19: each of these used to pass `config --check` (the typo became a serial device)
            ("[link]\nautopilot = \"udpn:127.0.0.1:14598\"\n", ["link.autopilot", "unknown scheme 'udpn:'",
                                                                "udpin:ADDR:PORT", "tcpin:ADDR:PORT"]),
            ("[link]\nautopilot = \"/dev/ttyS1:abc\"\n", ["link.autopilot", "baud rate 'abc'"]),
            ("[link]\nautopilot = \"udpin:0.0.0.0:14550:7\"\n", ["link.autopilot", "'0.0.0.0:14550'",
                                                                 "udpin:ADDR:PORT"]),
            ("[link]\nautopilot = \"blah:1:2:3\"\n", ["link.autopilot", "unknown scheme 'blah:'"]),
            ("[link]\ngcs = \"nonsense\"\n", ["link.gcs", "'nonsense' is not a serial device", "udpout:ADDR:PORT"]),
            ("[inputs]\nimu = \"mti:/dev/ttyUSB0:-5\"\n", ["inputs.imu", "baud rate '-5'", "mti:DEV[:BAUD]"]),
            ("[inputs]\ngps = \"novatel:/dev/ttyS1:10\"\n", ["inputs.gps", "baud rate 10 out of range"]),
            ("[inputs]\ngps = \"nmea:/dev/ttyS1,rate=5\"\n", ["inputs.gps", "unknown option 'rate'"]),
        ],
    )
    def test_errors_name_key_value_expectation(self, tmp_path: Path, text: str, needles: list[str]) -> None:
        """Each kind of mistake gives one ConfigError whose text says what is wrong."""
        p = tmp_path / "c.toml"
        p.write_text(text)
        with pytest.raises(ConfigError) as exc:
            build_config(p)
        for n in needles:
            assert n in str(exc.value)

    def test_precedence(self, tmp_path: Path) -> None:
        """File < --set < flags; integers are accepted for float keys."""
        p = tmp_path / "c.toml"
        p.write_text("[output]\nrate_hz = 20\n[outage]\nrecover_s = 7\n")
        cfg = build_config(p, {"output.rate_hz": 50.0}, ["outage.recover_s=9", "output.odometry=on"])
        assert cfg["output.rate_hz"] == 50.0
        assert cfg["outage.recover_s"] == 9.0
        assert cfg["output.odometry"] is True
        with pytest.raises(ConfigError, match=r"output\.rate_hz"):
            build_config(None, None, ["output.rate_hz=fast"])

    def test_live_set_validated(self) -> None:
        """Config.set refuses an out-of-range value and keeps the old one; listeners see accepted changes."""
        cfg = build_config()
        seen: list[str] = []
        cfg.on_change(seen.append)
        with pytest.raises(ConfigError):
            cfg.set("outage.recover_s", -1.0)
        assert cfg["outage.recover_s"] == 5.0 and seen == []
        cfg.set("outage.recover_s", 2.0)
        assert cfg["outage.recover_s"] == 2.0 and seen == ["outage.recover_s"]


class TestCli:
    """`companion config --check` and `companion run --config` report bad files and exit non-zero."""

    def test_check_ok_and_bad(self, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
        """--check: 0 and 'ok' for a good file; 1 and the key for a bad one."""
        good = tmp_path / "g.toml"
        good.write_text(default_toml())
        assert config_cli.run(argparse.Namespace(print_default=False, markdown=False, check=str(good))) == 0
        bad = tmp_path / "b.toml"
        bad.write_text("[link]\nqueue_size = 3\n")
        assert config_cli.run(argparse.Namespace(print_default=False, markdown=False, check=str(bad))) == 1
        err = capsys.readouterr().err
        assert "link.queue_size" in err and "3" in err

    def test_run_refuses_bad_config(self, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
        """`companion run --config` with an unknown key exits 2 before opening anything."""
        bad = tmp_path / "b.toml"
        bad.write_text("[output]\nrate = 3\n")
        assert companion_main(["run", "--config", str(bad)]) == 2
        assert "output.rate" in capsys.readouterr().err

    def test_run_refuses_bad_url_and_source(self, capsys: pytest.CaptureFixture[str]) -> None:
        """A malformed --autopilot URL or --imu source is a config error naming the key."""
        assert companion_main(["run", "--autopilot", "udpin:127.0.0.1:notaport", "--no-record"]) == 2
        assert "link.autopilot" in capsys.readouterr().err
        assert companion_main(["run", "--imu", "gyro:/dev/x", "--no-record"]) == 2
        assert "inputs.imu" in capsys.readouterr().err

    def test_run_never_records_into_the_current_folder(
        self, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
    ) -> None:
        """Outside systemd (no $STATE_DIRECTORY) the default recorder.folder = auto is refused with what to
        do, before anything is opened, and nothing is written into the current folder."""
        monkeypatch.delenv("STATE_DIRECTORY", raising=False)
        monkeypatch.chdir(tmp_path)
        assert companion_main(["run", "--autopilot", "udpin:127.0.0.1:0"]) == 2
        err = capsys.readouterr().err
        assert "STATE_DIRECTORY" in err and "--record-dir" in err and "--no-record" in err
        assert list(tmp_path.iterdir()) == []

    def test_record_folder(self) -> None:
        """auto = the first entry of $STATE_DIRECTORY; an explicit folder is taken as given; '' is an error."""
        from companion.recorder import RecordFolderError, record_folder

        assert record_folder("auto", {"STATE_DIRECTORY": "/var/lib/companion:/var/lib/other"}) == Path(
            "/var/lib/companion")
        assert record_folder("/srv/rec", {"STATE_DIRECTORY": "/var/lib/companion"}) == Path("/srv/rec")
        for setting, env in (("auto", {}), ("auto", {"STATE_DIRECTORY": ""}), ("  ", {"STATE_DIRECTORY": "/x"})):
            with pytest.raises(RecordFolderError):
                record_folder(setting, env)

    def test_run_refuses_scheme_typo(self, capsys: pytest.CaptureFixture[str]) -> None:
        """`companion run --autopilot udpn:...` exits 2 at once instead of retrying a serial device for ever."""
        assert companion_main(["run", "--autopilot", "udpn:127.0.0.1:14598", "--no-record"]) == 2
        err = capsys.readouterr().err
        assert "link.autopilot" in err and "unknown scheme 'udpn:'" in err and "udpin:ADDR:PORT" in err

    @pytest.mark.parametrize(
        ("key", "value"),
        [("link.autopilot", "udpin:0.0.0.0:14550"), ("link.autopilot", "udp:127.0.0.1:14551"),
         ("link.autopilot", "tcp:127.0.0.1:5760"), ("link.autopilot", "tcpin:0.0.0.0:5760"),
         ("link.autopilot", "/dev/ttyAMA0:921600"), ("link.autopilot", "/dev/ttyUSB0,57600"),
         ("link.autopilot", "serial:/dev/ttyS1:9600"), ("link.gcs", "udpout:192.168.1.10:14550"),
         ("inputs.imu", "mti:/dev/ttyUSB0:115200"), ("inputs.imu", "mti:/dev/ttyUSB0,setup=0"),
         ("inputs.gps", "novatel:/dev/ttyUSB1:115200"), ("inputs.gps", "novatel:/dev/ttyS1:57600,pos_period_s=0.1"),
         ("inputs.gps", "nmea:/dev/ttyACM0")],
    )
    def test_documented_forms_still_pass(self, key: str, value: str) -> None:
        """Every link and source form the docs and tests use is still accepted."""
        assert build_config(None, {key: value})[key] == value
