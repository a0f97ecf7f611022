"""``sitl replay --set``: service configuration overrides reach the replayed service (offline here),
the source's own settings stay unless overridden, and a typo is a clear error before anything runs."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pytest

from sitl import replay
from sitl.bench_faults import scenario_text
from sitl.offline import offline_config
from sitl.replay_source import load_source

pytestmark = [pytest.mark.e2e]


def _args(source: Path, out: Path, *extra: str) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    replay.add_arguments(p)
    return p.parse_args([str(source), "--offline", "--no-plot", "--out", str(out), *extra])


@pytest.fixture(scope="module")
def source(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d: Path = tmp_path_factory.mktemp("replay-set")
    path = d / "set-cruise.toml"
    path.write_text(scenario_text(32.0))
    return path


def _estimates(out: Path) -> list[str]:
    return next(out.glob("*.estimates.csv")).read_text().splitlines()


def test_set_changes_the_estimates(source: Path, tmp_path: Path) -> None:
    assert replay.run(_args(source, tmp_path / "a")) == 0
    assert replay.run(_args(source, tmp_path / "b", "--set", "filter.attitude_offset=off")) == 0
    a, b = _estimates(tmp_path / "a"), _estimates(tmp_path / "b")
    assert len(a) == len(b) > 100 and a[0] == b[0]
    assert a[1:] != b[1:]  # the filter ran without the offset states
    score = json.loads(next((tmp_path / "b").glob("*.score.json")).read_text())
    assert score["nonfinite"] == 0


def test_source_settings_kept_and_overridable(source: Path) -> None:
    inp = load_source(str(source), outages_s=[], seed=1, autopilot=None)
    settings = inp.service_settings()
    assert settings, "the scenario gives the service its lever arm"
    key = next(iter(settings))
    cfg = offline_config(settings, ["filter.attitude_offset=off", f"{key}=0.0"])
    assert cfg[key] == 0.0  # --set wins over the source's setting
    cfg = offline_config(settings, ["filter.attitude_offset=off"])
    assert cfg[key] == settings[key] and cfg["filter.attitude_offset"] == "off"
    assert cfg["recorder.enabled"] is False


@pytest.mark.parametrize("text, why", [("filter.attitude_ofset=off", "unknown key"),
                                       ("filter.attitude_offset=maybe", "attitude_offset"),
                                       ("filter.attitude_offset", "expected section.key=value")])
def test_a_typo_is_a_clear_error(source: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], text: str,
                                 why: str) -> None:
    assert replay.run(_args(source, tmp_path / "c", "--set", text)) == 2
    err = capsys.readouterr().err
    assert "sitl replay:" in err and why in err
    assert not (tmp_path / "c").exists()
