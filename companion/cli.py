"""``companion``: the service and its tools."""

from __future__ import annotations

from collections.abc import Sequence

from companion.clitools import build_parser, dispatch

COMMANDS = [
    ("run", "companion.service_cli", "run the navigation service against an autopilot link"),
    ("demo", "companion.demo", "fly the simulated helicopter through a jamming episode, end to end"),
    ("config", "companion.config_cli", "print or check the configuration"),
    ("allan", "companion.allan_cli", "Allan-variance analysis of a static IMU recording"),
]


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser("companion", "GNSS-outage robust navigation companion for MAVLink vehicles", COMMANDS)
    return dispatch(parser, argv)


if __name__ == "__main__":  # `python -m companion.cli` / `python -m sitl.cli`, the fallback of entry_point()
    import sys

    sys.exit(main())
