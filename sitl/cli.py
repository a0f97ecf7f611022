"""``sitl``: simulation, replay, benchmarks and analyses."""

from __future__ import annotations

from collections.abc import Sequence

from companion.clitools import build_parser, dispatch

COMMANDS = [
    ("simulate", "sitl.simulate_cli", "simulate a scenario and write truth and sensor streams"),
    ("replay", "sitl.replay", "play the autopilot side of a scenario or real log to the service"),
    ("ardupilot", "sitl.ardupilot", "fly ArduPilot's own TradHeli SITL (real EKF3) through a GNSS event, scored"),
    ("ap-outages", "sitl.ap_outages", "virtual GNSS outages cut into a kept ArduPilot flight, settings ranked"),
    ("px4", "sitl.px4", "fly PX4's own SIH quadrotor SITL (real EKF2) through a GNSS loss, scored"),
    ("bench speed", "sitl.bench_speed", "filter speed, side by side with FilterPy"),
    ("bench accuracy", "sitl.bench_accuracy", "Table I: variants vs the benchmark [12] over scenarios"),
    ("bench logs", "sitl.bench_logs", "outage errors on the real flight logs"),
    ("bench service", "sitl.bench_service", "service latency and throughput"),
    ("bench parsers", "sitl.bench_parsers", "device parser throughput"),
    ("bench allan", "sitl.bench_allan", "Allan deviation speed, side by side with allantools"),
    ("bench faults", "sitl.bench_faults", "every injected fault end to end: expected, observed, error vs clean run"),
    ("bench soak", "sitl.bench_soak", "long simulated flight: memory, covariance, error after outages, record"),
    ("analyze sensitivity", "sitl.analyze_sensitivity", "Monte Carlo sensitivity of eqs. (3)-(4), Fig. 3"),
    ("analyze divergence", "sitl.analyze_divergence", "Fig. 5/6: static integration vs random processes"),
    ("fuzz", "sitl.fuzz", "coverage-guided fuzzing of every parser"),
    ("docs check", "sitl.docs_check", "re-run the commands behind the doc figures marked `<!-- check: ... -->`"),
]


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser("sitl", "Simulated helicopter, replay harness and benchmarks", COMMANDS)
    return dispatch(parser, argv)


if __name__ == "__main__":  # `python -m companion.cli` / `python -m sitl.cli`, the fallback of entry_point()
    import sys

    sys.exit(main())
