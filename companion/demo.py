"""``companion demo``: the whole system on loopback, with no hardware and no network.

It starts the real service (``companion run``) and the scripted autopilot (``sitl replay``) as two
processes talking MAVLink over loopback UDP, flies the default simulated helicopter through a jamming
episode in real time (or ``--speed N``), shows a live status line (mode, time in outage, position
sigma, error against truth) and ends with the score table and the figure's path.

The demo drives ``sitl`` as a separate process on purpose: ``companion`` (the product) never imports
the simulator.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

from companion.clitools import entry_point

DEFAULT_SCENARIO = "cruise-jam15"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", default=DEFAULT_SCENARIO, help=f"scenario to fly (default {DEFAULT_SCENARIO})")
    parser.add_argument("--speed", type=float, default=1.0, help="speed-up over real time (default 1)")
    parser.add_argument("--seed", type=int, default=1, help="simulation seed")
    parser.add_argument("--out", type=Path, default=Path("out/demo"), help="folder for the score, CSV and figure")


def run(args: argparse.Namespace) -> int:
    if args.speed <= 0:
        print("companion demo: --speed must be positive", file=sys.stderr)
        return 2
    cmd = [
        *entry_point("sitl"), "replay", args.scenario, "--spawn", "--live",
        "--speed", str(args.speed), "--seed", str(args.seed), "--out", str(args.out),
    ]
    print(f"companion demo: flying {args.scenario} through a GNSS jamming episode "
          f"({'real time' if args.speed == 1 else f'{args.speed:g}x real time'}); Ctrl-C stops it", flush=True)
    try:
        return subprocess.call(cmd)
    except KeyboardInterrupt:
        return 130
