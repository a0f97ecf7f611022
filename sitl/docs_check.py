"""``sitl docs check``: re-run the commands behind the figures in docs/ and README.md, and say which drifted.

A figure that a command printed carries a marker, an HTML comment (invisible in the rendered page) right
after the paragraph, table or code block that holds it::

    <!-- check: sitl replay ../shared/data/flightlogs/x.bin --offline --outage 130:15
         | outages.0.h_rms_m = 9.47 ± 0.1; /gnss_vel NIS ([0-9.]+) > 35.4/ = 77.4 -->

* ``check slow:`` instead of ``check:`` marks a figure whose command takes long (skipped by ``--quick``,
  which the test suite runs).
* The command is what a reader types, run from the repository root: ``sitl ...`` and ``companion ...``
  run in this process through the same command registry (``sitl replay`` gets a temporary ``--out`` and
  ``--no-plot``); ``python -c CODE`` too, other ``python ...`` with this interpreter; ``above`` runs the
  nearest fenced code block above the marker (``sh``/``bash`` with bash, ``python`` with this
  interpreter). Each distinct command runs once, however many figures it feeds.
* Each expectation is ``FIELD = VALUE`` with an optional ``± TOL`` (``+-`` also reads), default half a
  unit in VALUE's last written digit; ``VALUE %`` compares the command's fraction as a percentage. FIELD
  is a dotted path into the command's JSON (``sitl replay``: its ``<name>.score.json``; a command printing
  JSON: that), ``len(PATH)`` its length, ``/REGEX/`` the number in REGEX's first group, searched in what
  the command printed (stdout and stderr), or ``exit``, the exit code (a command that exits non-zero is an
  error unless an ``exit`` expectation says otherwise).
* VALUE must also be written in the block the marker follows (the lines up to the blank line above it),
  so the prose cannot be edited without the marker, nor the marker without the prose.
* A marker whose command names ``../shared/`` when that folder is missing is skipped, with the reason.
* A marker inside a fenced code block or inline code is an example, not a marker.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import math
import os
import re
import shlex
import subprocess
import sys
import tempfile
import textwrap
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"

MARKER_RE = re.compile(r"<!--\s*check(?P<slow>\s+slow)?\s*:(?P<body>.*?)-->", re.S)
_NUMBER = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
EXPECT_RE = re.compile(
    r"\s*(?P<field>/(?:[^/\\]|\\.)+/|len\([^)]*\)|[A-Za-z_][\w.]*)\s*=\s*(?P<value>" + _NUMBER + r")"
    r"(?P<pct>\s*%)?\s*(?:(?:±|\+-)\s*(?P<tol>" + _NUMBER + r")\s*%?)?\s*(?:;|$)"
)


@dataclass(frozen=True)
class Expect:
    field: str
    value_text: str  # as written in the marker, and to be found in the doc
    tol: float
    percent: bool = False  # `= 96.5 %`: the command's 0.965 is compared as 96.5

    @property
    def value(self) -> float:
        return float(self.value_text)


@dataclass
class Marker:
    path: Path
    line: int  # 1-based line of the marker's start
    command: str
    expects: list[Expect]
    slow: bool
    scope: list[tuple[int, str]]  # (line number, text) of the block the marker follows
    block: tuple[str, str] | None  # (language, code) of the nearest fenced block above, for `above`
    error: str = ""  # a malformed marker


@dataclass
class Run:
    text: str
    data: Any
    exit_code: int
    seconds: float
    error: str = ""


@dataclass
class Row:
    where: str  # file:line of the figure
    command_no: int
    field: str
    expected: str
    got: str
    tol: str
    verdict: str  # ok, DRIFT, NOT IN DOC, ERROR, skipped: ...

    @property
    def failed(self) -> bool:
        return self.verdict in ("DRIFT", "NOT IN DOC", "ERROR")


@dataclass
class Report:
    rows: list[Row] = field(default_factory=list)
    commands: list[tuple[str, float | None]] = field(default_factory=list)  # (command, seconds or None if not run)

    @property
    def failed(self) -> bool:
        return any(r.failed for r in self.rows)


def default_tolerance(value_text: str) -> float:
    """Half a unit in the last written digit: 9.47 -> 0.005, 7.78e-05 -> 5e-08, 7 -> 0.5."""
    mantissa, _, exponent = value_text.lower().partition("e")
    decimals = len(mantissa.partition(".")[2])
    return 0.5 * 10.0 ** (-decimals + (int(exponent) if exponent else 0))


def parse_expects(text: str) -> list[Expect]:
    out: list[Expect] = []
    pos, text = 0, text.strip()
    while pos < len(text):
        m = EXPECT_RE.match(text, pos)
        if not m or m.end() == pos:
            raise ValueError(f"cannot read the expectation at {text[pos:pos + 40]!r} "
                             "(expected FIELD = VALUE [± TOL]; ...)")
        tol = float(m.group("tol")) if m.group("tol") else default_tolerance(m.group("value"))
        out.append(Expect(m.group("field"), m.group("value"), tol, bool(m.group("pct"))))
        pos = m.end()
    if not out:
        raise ValueError("no expectation (expected `COMMAND | FIELD = VALUE [± TOL]; ...`)")
    return out


def _fenced_blocks(lines: list[str]) -> list[tuple[int, int, str]]:
    """(first code line index, end index exclusive, language) of each fenced block."""
    blocks, start, lang = [], -1, ""
    for i, line in enumerate(lines):
        s = line.strip()
        if s.startswith("```"):
            if start < 0:
                start, lang = i + 1, s[3:].strip()
            else:
                blocks.append((start, i, lang))
                start = -1
    return blocks


def parse_markers(path: Path, text: str | None = None) -> list[Marker]:
    text = path.read_text() if text is None else text
    lines = text.splitlines()
    blocks = _fenced_blocks(lines)
    found = list(MARKER_RE.finditer(text))
    marker_lines: set[int] = set()  # lines holding nothing but markers (stacked markers share the block above)
    for m in found:
        a, b = text.count("\n", 0, m.start()), text.count("\n", 0, m.end())
        if lines[a].lstrip().startswith("<!--"):
            marker_lines.update(range(a, b + 1))
    markers = []
    for m in found:
        first = text.count("\n", 0, m.start())  # 0-based line of the marker's start
        last = text.count("\n", 0, m.end())
        before = text[text.rfind("\n", 0, m.start()) + 1: m.start()]
        if any(s <= first < e for s, e, _ in blocks) or before.count("`") % 2:  # an example, in code
            continue
        # the scope: text before the marker on its line, then the block above up to a blank line
        scope = [(first + 1, lines[first][: m.start() - (text.rfind("\n", 0, m.start()) + 1)])]
        i = first - 1
        while i >= 0 and (not lines[i].strip() or i in marker_lines):
            i -= 1
        while i >= 0 and lines[i].strip() and i not in marker_lines:
            scope.append((i + 1, lines[i]))
            i -= 1
        scope.append((last + 1, lines[last][m.end() - (text.rfind("\n", 0, m.end()) + 1):]))
        scope.sort()
        above = [b for b in blocks if b[1] < first]
        block = None
        if above:
            s, e, lang = above[-1]
            block = (lang, "\n".join(lines[s:e]) + "\n")
        body = " ".join(m.group("body").split())
        command, bar, expects_text = body.partition(" | ")
        marker = Marker(path, first + 1, command.strip(), [], bool(m.group("slow")), scope, block)
        try:
            if not bar:
                raise ValueError("no ` | ` between the command and the expectations")
            marker.expects = parse_expects(expects_text)
        except ValueError as exc:
            marker.error = str(exc)
        markers.append(marker)
    return markers


def dig(data: Any, path: str) -> Any:
    for part in path.split("."):
        if isinstance(data, list):
            data = data[int(part)]
        elif isinstance(data, dict):
            data = data[part]
        else:
            raise KeyError(path)
    return data


def extract(run: Run, name: str) -> float:
    """The number FIELD names in a command's result (KeyError/IndexError/ValueError when there is none)."""
    if name == "exit":
        return float(run.exit_code)
    if name.startswith("/") and name.endswith("/"):
        m = re.search(name[1:-1], run.text)
        if not m:
            raise ValueError(f"{name} not found in the output")
        return float(m.group(1))
    if name.startswith("len(") and name.endswith(")"):
        return float(len(dig(run.data, name[4:-1])))
    value = dig(run.data, name)
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError(f"{name} is {value!r}, not a number")
    return float(value)


def _in_process(prog: str, argv: list[str]) -> Run:
    from companion.clitools import build_parser, dispatch

    if prog == "sitl":
        from sitl.cli import COMMANDS
    else:
        from companion.cli import COMMANDS
    out, err = io.StringIO(), io.StringIO()
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="docs-check-") as tmp:
        if argv[:1] == ["replay"]:
            argv = [*argv, "--out", tmp, "--no-plot"]
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                code = dispatch(build_parser(prog, prog, COMMANDS), argv)
            except SystemExit as exc:  # argparse
                code = exc.code if isinstance(exc.code, int) else 2
        data: Any = None
        scores = sorted(Path(tmp).glob("*.score.json"))
        if scores:
            data = json.loads(scores[0].read_text())
        else:
            with contextlib.suppress(ValueError):
                data = json.loads(out.getvalue())
    return Run(out.getvalue() + err.getvalue(), data, code, time.perf_counter() - t0)


def _python_code(code: str) -> Run:
    """``python -c CODE`` in this process (the docs' one-liners import the project: no second start-up)."""
    out = io.StringIO()
    t0 = time.perf_counter()
    with contextlib.chdir(ROOT), contextlib.redirect_stdout(out):
        try:
            exec(compile(code, "<docs check>", "exec"), {"__name__": "__main__"})  # the docs' own code
            code_ = 0
        except SystemExit as exc:
            code_ = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
        except Exception as exc:
            return Run(out.getvalue(), None, 1, time.perf_counter() - t0, f"{type(exc).__name__}: {exc}")
    data: Any = None
    with contextlib.suppress(ValueError):
        data = json.loads(out.getvalue())
    return Run(out.getvalue(), data, code_, time.perf_counter() - t0)


def _subprocess(cmd: list[str], stdin: str | None = None) -> Run:
    env = dict(os.environ, PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}")
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=ROOT, input=stdin, capture_output=True, text=True, env=env, timeout=900)
    data: Any = None
    with contextlib.suppress(ValueError):
        data = json.loads(proc.stdout)
    return Run(proc.stdout + proc.stderr, data, proc.returncode, time.perf_counter() - t0)


def run_command(marker: Marker) -> Run:
    if marker.command == "above":
        if marker.block is None:
            return Run("", None, -1, 0.0, "no fenced code block above the marker")
        lang, code = marker.block[0], textwrap.dedent(marker.block[1])
        if lang in ("python", "py"):
            return _subprocess([sys.executable, "-"], stdin=code)
        return _subprocess(["bash", "-euo", "pipefail", "-s"], stdin=code)
    words = shlex.split(marker.command)
    words = [w for w in words if w != "$"] if words[:1] == ["$"] else words
    if not words:
        return Run("", None, -1, 0.0, "empty command")
    prog = words[0].rsplit("/", 1)[-1]
    if prog in ("sitl", "companion"):
        with contextlib.chdir(ROOT):
            return _in_process(prog, words[1:])
    if prog in ("python", "python3") and len(words) == 3 and words[1] == "-c":
        return _python_code(words[2])
    if prog in ("python", "python3"):
        return _subprocess([sys.executable, *words[1:]])
    return _subprocess(words)


def _needs_shared(marker: Marker) -> bool:
    text = marker.command if marker.command != "above" else (marker.block or ("", ""))[1]
    return "../shared/" in text or "/shared/data/" in text


def _figure_re(value_text: str) -> re.Pattern[str]:
    return re.compile(r"(?<![\d.])" + re.escape(value_text.lstrip("+")) + r"(?!\d|\.\d)")


def _figure_line(marker: Marker, value_text: str) -> int | None:
    """The line of the marker's block where ``value_text`` is written; of several, the one holding most of
    the marker's other figures (a table row rather than a 6 in another row)."""
    pats = [_figure_re(e.value_text) for e in marker.expects]

    def count(line: str) -> int:
        return sum(bool(p.search(line)) for p in pats)

    lines = [(no, line.replace("\u2212", "-")) for no, line in marker.scope]
    pat = _figure_re(value_text)
    hits = [(no, line) for no, line in lines if pat.search(line)]
    return max(hits, key=lambda h: count(h[1]))[0] if hits else None


def check(markers: Iterable[Marker], *, quick: bool = False, root: Path = ROOT,
          progress: Any = None) -> Report:
    report = Report()
    cache: dict[tuple[str, str], int] = {}  # (command, block code) -> command number
    runs: list[Run | None] = []
    for mk in markers:
        rel = mk.path.resolve().relative_to(root.resolve()) if mk.path.resolve().is_relative_to(root.resolve()) \
            else mk.path
        if mk.error:
            report.rows.append(Row(f"{rel}:{mk.line}", 0, "(marker)", "", mk.error, "", "ERROR"))
            continue
        key = (mk.command, (mk.block or ("", ""))[1] if mk.command == "above" else "")
        skip = ""
        if mk.slow and quick:
            skip = "skipped: slow (--quick)"
        elif _needs_shared(mk) and not (root.parent / "shared" / "data").is_dir():
            skip = "skipped: ../shared/data missing"
        if key not in cache:
            cache[key] = len(runs) + 1
            runs.append(None)
            report.commands.append((mk.command if mk.command != "above" else f"above ({rel}:{mk.line})", None))
        no = cache[key]
        if not skip and runs[no - 1] is None:
            if progress:
                print(f"[{no}] {report.commands[no - 1][0]}", file=progress, flush=True)
            try:
                runs[no - 1] = run_command(mk)
            except Exception as exc:  # a crashing command is a failed check, said, not a traceback
                runs[no - 1] = Run("", None, -1, 0.0, f"{type(exc).__name__}: {exc}")
            report.commands[no - 1] = (report.commands[no - 1][0], runs[no - 1].seconds)  # type: ignore[union-attr]
        run = runs[no - 1]
        wants_exit = any(e.field == "exit" for e in mk.expects)
        for e in mk.expects:
            line = _figure_line(mk, e.value_text)
            where = f"{rel}:{line or mk.line}"
            tol = f"{e.tol:.3g}"
            if line is None and e.field != "exit":  # an exit code is not a figure of the doc; checked unrun too
                report.rows.append(Row(where, no, e.field, e.value_text, "", tol, "NOT IN DOC"))
                continue
            if skip or run is None:
                report.rows.append(Row(where, no, e.field, e.value_text, "", tol, skip or "skipped"))
                continue
            if run.error or (run.exit_code != 0 and not wants_exit):
                why = run.error or f"exit {run.exit_code}: {run.text.strip().splitlines()[-1:] or ''}"
                report.rows.append(Row(where, no, e.field, e.value_text, str(why)[:80], tol, "ERROR"))
                continue
            try:
                got = extract(run, e.field) * (100.0 if e.percent else 1.0)
            except (KeyError, IndexError, ValueError, TypeError) as exc:
                report.rows.append(Row(where, no, e.field, e.value_text, f"no value ({exc})"[:80], tol, "ERROR"))
                continue
            ok = math.isfinite(got) and abs(got - e.value) <= e.tol * (1 + 1e-9)
            report.rows.append(Row(where, no, e.field, e.value_text, f"{got:.6g}", tol, "ok" if ok else "DRIFT"))
    return report


def doc_files(root: Path = ROOT) -> list[Path]:
    return [root / "README.md", *sorted((root / "docs").glob("*.md"))]


def table(report: Report) -> str:
    out = ["commands (each run once):"]
    for i, (cmd, secs) in enumerate(report.commands, 1):
        out.append(f"  [{i}] {cmd}  ({'not run' if secs is None else f'{secs:.1f} s'})")
    out += ["", "| doc:line | cmd | field | expected | got | tolerance | verdict |", "|---|---|---|---|---|---|---|"]
    for r in report.rows:
        cells = [r.where, str(r.command_no or ""), f"`{r.field}`", r.expected, r.got, f"±{r.tol}", r.verdict]
        out.append("| " + " | ".join(cells) + " |")
    n_fail = sum(r.failed for r in report.rows)
    n_ok = sum(r.verdict == "ok" for r in report.rows)
    n_skip = len(report.rows) - n_fail - n_ok
    out += ["", f"{n_ok} ok, {n_fail} failed, {n_skip} skipped"]
    return "\n".join(out)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("files", nargs="*", type=Path,
                        help="markdown files to check (default README.md and docs/*.md)")
    parser.add_argument("--quick", action="store_true",
                        help="skip the markers written `check slow:` (what the test suite runs)")
    parser.add_argument("--list", action="store_true", help="list the markers without running anything")


def run(args: argparse.Namespace) -> int:
    files: Sequence[Path] = args.files or doc_files()
    markers = [m for f in files for m in parse_markers(f)]
    if args.list:
        for m in markers:
            exp = "; ".join(f"{e.field} = {e.value_text} ± {e.tol:.3g}" for e in m.expects)
            print(f"{m.path}:{m.line}{' (slow)' if m.slow else ''}: {m.command} | {exp or m.error}")
        return 0
    t0 = time.perf_counter()
    report = check(markers, quick=args.quick, progress=sys.stderr)
    print(table(report))
    print(f"{len(markers)} markers in {len(files)} files, {time.perf_counter() - t0:.1f} s")
    return 1 if report.failed else 0
