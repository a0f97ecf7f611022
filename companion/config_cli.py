"""``companion config``: print the default configuration, its reference table, or check a file."""

from __future__ import annotations

import argparse
import sys


def add_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_mutually_exclusive_group(required=True)
    group.add_argument("--print-default", action="store_true", help="print every key with its default and unit (TOML)")
    group.add_argument("--markdown", action="store_true", help="print the configuration table (docs/configuration.md)")
    group.add_argument("--check", metavar="FILE", help="validate a TOML config file; exit 1 naming the bad key")


def run(args: argparse.Namespace) -> int:
    from companion.config import ConfigError, build_config, default_toml, markdown_table

    if args.print_default:
        sys.stdout.write(default_toml())
        return 0
    if args.markdown:
        sys.stdout.write(markdown_table())
        return 0
    try:
        build_config(args.check)
    except ConfigError as exc:
        print(f"config error: {exc}", file=sys.stderr)
        return 1
    print(f"{args.check}: ok")
    return 0
