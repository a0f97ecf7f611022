"""The integrator docs name what the code has: config keys, NAMED_VALUE_FLOAT names, STATUSTEXT and STATUS texts."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import pytest

from companion.config import KEYS, build_config

ROOT = Path(__file__).resolve().parents[2]
DOCS = ["quickstart.md", "operations.md", "autopilot-setup.md", "architecture.md", "tuning.md", "configuration.md"]
SECTIONS = {k.split(".")[0] for k in KEYS}


def _doc(name: str) -> str:
    return " ".join((ROOT / "docs" / name).read_text().split())  # whitespace normalised (texts wrap lines)


def _code_patterns(path: str, prefix: str) -> list[re.Pattern[str]]:
    """String literals (plain or f-strings) starting with ``prefix`` as regexes; each {field} matches anything."""
    src = (ROOT / path).read_text()
    out = []
    for m in re.finditer(r'f?"(' + re.escape(prefix) + r'[^"]*)"', src):
        parts = re.split(r"\{[^}]*\}", m.group(1))
        out.append(re.compile(".*".join(re.escape(p) for p in parts) + "$"))
    return out


@pytest.mark.parametrize("doc", DOCS)
def test_config_keys_exist(doc: str) -> None:
    """Every `section.key` and `[section] key` a doc mentions is in the schema."""
    text = _doc(doc)
    prose = re.sub(r"```.*?```", " ", text, flags=re.S)  # code (Python attributes, file names) is not a key
    named = {m.group(0) for m in re.finditer(r"\b([a-z_]+)\.([a-z_0-9]+)\b(?![.*])", prose)
             if m.group(1) in SECTIONS and m.group(2) not in ("py", "md", "toml")}
    named |= {f"{m.group(1)}.{m.group(2)}" for m in re.finditer(r"\[([a-z_]+)\] `?([a-z_0-9]+)\b(?![*])", text)
              if m.group(1) in SECTIONS}
    assert sorted(n for n in named if n not in KEYS) == []


class _Log:
    def info(self, *a: Any, **k: Any) -> None: ...
    def warning(self, *a: Any, **k: Any) -> None: ...
    def error(self, *a: Any, **k: Any) -> None: ...
    def debug(self, *a: Any, **k: Any) -> None: ...


def test_named_value_floats_documented() -> None:
    """operations.md's NAMED_VALUE_FLOAT table lists exactly the names the service sends, MODE values included."""
    from companion.service import MODE_VALUE, Core

    sent: list[Any] = []
    core = Core(build_config(None, {"recorder.enabled": False}, ["mavlink.sysid=1"]), _Log(),
                lambda dest, m: sent.append(m))
    core.tick(1_000_000)
    names = {m.name for m in sent if m.get_type() == "NAMED_VALUE_FLOAT"}
    text = (ROOT / "docs" / "operations.md").read_text()
    table = text.split("**NAMED_VALUE_FLOAT diagnostics", 1)[1].split("\n\n", 2)[1]
    documented = set(re.findall(r"^\| `([A-Z_]+)` \|", table, re.M))
    assert names and documented == names
    mode_row = next(ln for ln in table.splitlines() if ln.startswith("| `MODE`"))
    for health, value in MODE_VALUE.items():
        assert re.search(rf"\b{int(value)} [A-Za-z ]*\b{health.value}\b", mode_row), health


def test_statustexts_documented_are_sent() -> None:
    """Every `Nav: ...` text in operations.md matches a STATUSTEXT the code sends (placeholders aside)."""
    patterns = _code_patterns("companion/service.py", "Nav: ")
    texts = re.findall(r"`(Nav: [^`]+)`", _doc("operations.md"))
    assert len(texts) >= 15
    missing = [t for t in texts if not any(p.match(t) for p in patterns)]
    assert missing == []


def test_statustexts_sent_are_documented() -> None:
    """Every STATUSTEXT the service sends has a row in operations.md (a new one must be explained)."""
    doc_texts = re.findall(r"`(Nav: [^`]+)`", _doc("operations.md"))
    # the doc's placeholders (<reason>, N, x ...) stand for the code's {fields}
    undocumented = [p.pattern for p in _code_patterns("companion/service.py", "Nav: ")
                    if not any(p.match(t) for t in doc_texts)]
    assert undocumented == []


def test_systemd_status_texts_documented() -> None:
    """Each mode line of companion/notify.py's mode_text appears in operations.md."""
    src = (ROOT / "companion" / "notify.py").read_text().split("def mode_text", 1)[1]
    literals = [m.group(1) for m in re.finditer(r'return f?"([^"]+)"', src)]
    assert len(literals) >= 8
    doc = _doc("operations.md")
    shown = re.findall(r"`([^`]+)`", doc)
    for lit in literals:
        pat = re.compile(".*".join(re.escape(p) for p in re.split(r"\{[^}]*\}", lit)) + "$")
        assert any(pat.match(s) for s in shown), lit
