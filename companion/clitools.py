"""A small command registry shared by the ``companion`` and ``sitl`` console scripts.

Each command lives in its own module that defines::

    def add_arguments(parser: argparse.ArgumentParser) -> None: ...
    def run(args: argparse.Namespace) -> int: ...

Modules import their heavy dependencies inside ``run`` so that ``--help`` stays fast. A command whose
module cannot be imported is still listed and reports the import error when invoked.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence
from pathlib import Path


def entry_point(name: str) -> list[str]:
    """The command line that runs this project's ``name`` console script (``companion`` or ``sitl``).

    The script beside the running interpreter (the project's ``.venv/bin``), else ``python -m name.cli``.
    """
    exe = Path(sys.executable).with_name(name)
    return [str(exe)] if exe.exists() else [sys.executable, "-m", f"{name}.cli"]


def build_parser(prog: str, description: str, commands: Sequence[tuple[str, str, str]]) -> argparse.ArgumentParser:
    """``commands`` is a list of (``"name"`` or ``"group name"``, module path, help)."""
    parser = argparse.ArgumentParser(prog=prog, description=description)
    top = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    groups: dict[str, argparse._SubParsersAction[argparse.ArgumentParser]] = {}
    for name, module_name, help_text in commands:
        words = name.split()
        action = top
        if len(words) == 2:
            if words[0] not in groups:
                gp = top.add_parser(words[0], help=f"{words[0]} commands")
                groups[words[0]] = gp.add_subparsers(dest="subcommand", metavar="SUBCOMMAND", required=True)
            action = groups[words[0]]
        sub = action.add_parser(words[-1], help=help_text, description=help_text)
        try:
            module = importlib.import_module(module_name)
        except ImportError as exc:  # listed, but tells why it cannot run
            sub.set_defaults(_run=_unavailable(module_name, exc))
            continue
        module.add_arguments(sub)
        sub.set_defaults(_run=module.run)
    return parser


def _unavailable(module_name: str, exc: ImportError):  # type: ignore[no-untyped-def]
    def run(_args: argparse.Namespace) -> int:
        print(f"this command is not available: cannot import {module_name}: {exc}", file=sys.stderr)
        return 2

    return run


def dispatch(parser: argparse.ArgumentParser, argv: Sequence[str] | None) -> int:
    args = parser.parse_args(argv)
    try:
        return int(args._run(args))
    except KeyboardInterrupt:
        return 130
