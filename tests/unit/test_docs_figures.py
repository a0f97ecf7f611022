"""The figures in docs/ that a command printed still come out of that command (`sitl docs check`, issue 19).

The unit tests run the checker on small pages written here, against real commands (the sensitivity
Monte Carlo runs in a fraction of a second), so that a doctored figure is shown to be reported; the
integration test runs every quick marker of README.md and docs/*.md on the shared flight logs.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from sitl.docs_check import ROOT, check, default_tolerance, doc_files, parse_expects, parse_markers, table

FLIGHTLOGS = ROOT.parent / "shared" / "data" / "flightlogs"

# `sitl analyze sensitivity` prints "horizontal (mean of north, east): attitude 0.029, acceleration 0.965"
SENSITIVITY = r"sitl analyze sensitivity | /horizontal \(mean of north, east\): attitude \S+, acceleration ([0-9.]+)/"


def _page(tmp_path: Path, text: str) -> Path:
    page = tmp_path / "page.md"
    page.write_text(text)
    return page


def test_expectations_parse_with_default_and_stated_tolerances() -> None:
    e = parse_expects(r"outages.0.h_rms_m = 9.47 ± 0.1; /NIS ([0-9.]+) > 35.4/ = 77.4; reset_counter_changes = 6;"
                      r" /share ([0-9.]+)/ = 96.5 %; gyro = 7.78e-05 +- 1e-6")
    assert [x.field for x in e] == ["outages.0.h_rms_m", "/NIS ([0-9.]+) > 35.4/", "reset_counter_changes",
                                    "/share ([0-9.]+)/", "gyro"]
    assert [x.tol for x in e] == pytest.approx([0.1, 0.05, 0.5, 0.05, 1e-6])
    assert [x.percent for x in e] == [False, False, False, True, False]
    assert default_tolerance("0.0016458") == pytest.approx(5e-8)
    assert default_tolerance("7.78e-05") == pytest.approx(5e-8)


def test_a_malformed_marker_is_an_error_not_ignored(tmp_path: Path) -> None:
    page = _page(tmp_path, "Some 0.965 figure.\n<!-- check: sitl analyze sensitivity | acceleration is 0.965 -->\n")
    report = check(parse_markers(page), root=tmp_path)
    assert [r.verdict for r in report.rows] == ["ERROR"]
    assert report.failed


def test_the_right_figure_passes_and_a_doctored_one_is_drift(tmp_path: Path) -> None:
    """The same command, two pages: the printed 96.5 % passes, a figure doctored to 97.5 % is DRIFT."""
    good = _page(tmp_path, f"The acceleration explains 96.5 % of it.\n<!-- check: {SENSITIVITY} = 96.5 % -->\n")
    report = check(parse_markers(good), root=tmp_path)
    assert [(r.verdict, r.got) for r in report.rows] == [("ok", "96.5")], table(report)
    assert not report.failed

    bad = _page(tmp_path, f"The acceleration explains 97.5 % of it.\n\n<!-- check: {SENSITIVITY} = 97.5 % -->\n")
    report = check(parse_markers(bad), root=tmp_path)
    assert [r.verdict for r in report.rows] == ["DRIFT"], table(report)
    assert report.rows[0].where.endswith("page.md:1")  # the line of the figure, not of the marker
    assert report.failed
    assert "DRIFT" in table(report)


def test_a_figure_edited_without_its_marker_is_reported(tmp_path: Path) -> None:
    """The marker says 96.5 but the text now says 96.6: the link between the two is broken."""
    page = _page(tmp_path, f"The acceleration explains 96.6 % of it.\n<!-- check: {SENSITIVITY} = 96.5 % -->\n")
    report = check(parse_markers(page), root=tmp_path)
    assert [r.verdict for r in report.rows] == ["NOT IN DOC"]


def test_a_slow_figure_is_still_tied_to_its_text_when_not_run(tmp_path: Path) -> None:
    """--quick does not run a `check slow:` command, but a figure missing from the text is reported anyway."""
    page = _page(tmp_path, f"The acceleration explains 96.6 % of it.\n<!-- check slow: {SENSITIVITY} = 96.5 % -->\n")
    report = check(parse_markers(page), root=tmp_path, quick=True)
    assert [r.verdict for r in report.rows] == ["NOT IN DOC"]
    assert report.commands == [(SENSITIVITY.partition(" | ")[0], None)]  # not run


def test_one_run_feeds_stacked_markers_and_exit_codes_are_checked(tmp_path: Path) -> None:
    page = _page(tmp_path, "| acc | 0.969 |\n| att | 0.028 |\n\n"
                 "<!-- check: sitl analyze sensitivity | /north: attitude \\S+, acceleration ([0-9.]+)/ = 0.969 -->\n"
                 "<!-- check: sitl analyze sensitivity | /north: attitude ([0-9.]+)/ = 0.028 -->\n"
                 "<!-- check: python -c \"raise SystemExit(3)\" | exit = 0 -->\n")
    report = check(parse_markers(page), root=tmp_path)
    assert [r.verdict for r in report.rows] == ["ok", "ok", "DRIFT"], table(report)
    assert [r.where for r in report.rows[:2]] == ["page.md:1", "page.md:2"]
    assert len(report.commands) == 2  # the sensitivity ran once


def test_markers_needing_the_shared_logs_are_skipped_without_them(tmp_path: Path) -> None:
    repo = tmp_path / "repo"  # no repo/../shared here
    repo.mkdir()
    page = _page(repo, "9.47 m\n<!-- check: sitl replay ../shared/data/flightlogs/x.bin --offline"
                 " | outages.0.h_rms_m = 9.47 -->\n")
    report = check(parse_markers(page), root=repo)
    assert [r.verdict for r in report.rows] == ["skipped: ../shared/data missing"]
    assert not report.failed


def test_every_marker_in_the_docs_parses() -> None:
    markers = [m for f in doc_files() for m in parse_markers(f)]
    assert len(markers) >= 10
    assert [(str(m.path), m.line, m.error) for m in markers if m.error] == []


@pytest.mark.slow
def test_quick_doc_figures_still_hold() -> None:
    """Every quick figure of README.md and docs/*.md is what its command prints today (~30 s of CPU)."""
    if not FLIGHTLOGS.is_dir():
        pytest.skip(f"the shared flight logs are missing ({FLIGHTLOGS}): the doc figures come from them")
    report = check([m for f in doc_files() for m in parse_markers(f)], quick=True)
    assert not report.failed, table(report)
    assert sum(r.verdict == "ok" for r in report.rows) >= 30
