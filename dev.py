#!/usr/bin/env python3
"""Project set-up and entry points, needing only Python 3.11+ on the machine.

    python3 dev.py demo [ARGS]   create/refresh .venv, then run `companion demo` (the main job)
    python3 dev.py test          create/refresh .venv, then lint (ruff), types (mypy), tests (pytest)

Both create the virtual environment in .venv/ at the project root and install the project into it
(editable, with the extras each job needs); nothing is installed outside .venv/.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
import venv
from pathlib import Path

ROOT = Path(__file__).resolve().parent
VENV = ROOT / ".venv"
BIN = VENV / "bin"
STAMP = VENV / ".installed"


def _run(*cmd: str | os.PathLike[str]) -> None:
    print("+", " ".join(str(c) for c in cmd), flush=True)
    subprocess.run([str(c) for c in cmd], cwd=ROOT, check=True)


def ensure_venv(extras: str) -> None:
    """Create .venv if missing and (re)install the project when pyproject.toml or the extras change."""
    if sys.version_info < (3, 11):  # noqa: UP036 (dev.py is what tells an older interpreter why not)
        sys.exit(f"Python 3.11 or newer is needed, this is {sys.version.split()[0]}")
    if not (BIN / "python").exists():
        venv.EnvBuilder(with_pip=True, clear=True).create(VENV)
    digest = hashlib.sha256((ROOT / "pyproject.toml").read_bytes() + extras.encode()).hexdigest()
    if STAMP.exists() and STAMP.read_text().strip() == digest and (BIN / "companion").exists():
        return
    _run(BIN / "python", "-m", "pip", "install", "--quiet", "--upgrade", "pip")
    _run(BIN / "python", "-m", "pip", "install", "--quiet", "-e", f".[{extras}]")
    STAMP.write_text(digest)


def ensure_test_tools() -> None:
    """The unit-file test needs `systemd-analyze`; install Debian's systemd package if it is missing."""
    if shutil.which("systemd-analyze") or not shutil.which("apt-get") or os.geteuid() != 0:
        return
    env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
    print("+ apt-get install systemd (for systemd-analyze verify)", flush=True)
    subprocess.run(["apt-get", "install", "-y", "-q", "--no-install-recommends", "systemd"], env=env, check=False)


def main(argv: list[str]) -> int:
    if not argv or argv[0] not in {"demo", "test", "setup"}:
        print(__doc__)
        return 2
    job, rest = argv[0], argv[1:]
    ensure_venv("dev,plot")
    if job == "setup":
        return 0
    if job == "demo":
        return subprocess.call([str(BIN / "companion"), "demo", *rest], cwd=ROOT)
    ensure_test_tools()
    _run(BIN / "ruff", "check", ".")
    _run(BIN / "mypy", "companion", "estimator", "sitl", "tests")
    return subprocess.call([str(BIN / "python"), "-m", "pytest", *rest], cwd=ROOT)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
