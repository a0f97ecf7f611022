"""``companion run``: the navigation service against an autopilot link.

Flags override the config file; with no config file at all the defaults work against an autopilot
that streams (or is asked for) IMU, attitude and GPS over MAVLink, e.g.
``companion run --autopilot udpin:127.0.0.1:14550 --record-dir DIR`` (under systemd the flight record
goes to $STATE_DIRECTORY without ``--record-dir``; elsewhere a folder or ``--no-record`` is needed).
"""

from __future__ import annotations

import argparse
import os
import sys


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", metavar="FILE", help="TOML configuration (see `companion config --print-default`)")
    parser.add_argument("--autopilot", metavar="URL",
                        help="autopilot link: udpin:ADDR:PORT, udpout:ADDR:PORT, tcp:ADDR:PORT, tcpin:ADDR:PORT, "
                             "DEVICE[:BAUD] (default udpin:0.0.0.0:14550)")
    parser.add_argument("--gcs", metavar="URL", help="ground-station link (routed both ways)")
    parser.add_argument("--imu", metavar="SOURCE", help="mavlink (default) or mti:DEV[:BAUD]")
    parser.add_argument("--gps", metavar="SOURCE", help="mavlink (default), novatel:DEV[:BAUD] or nmea:DEV[:BAUD]")
    parser.add_argument("--record-dir", metavar="DIR",
                        help="flight-recorder folder (recorder.folder; default auto = $STATE_DIRECTORY, which "
                             "systemd sets; elsewhere this or --no-record is needed)")
    parser.add_argument("--no-record", action="store_true", help="do not write a .tlog")
    parser.add_argument("--set", metavar="KEY=VALUE", action="append", default=[],
                        help="override one config key, e.g. --set output.rate_hz=50 (repeatable)")
    parser.add_argument("--log-format", choices=["auto", "console", "json"],
                        help="log format (default: config, or $COMPANION_LOG_FORMAT)")
    parser.add_argument("--log-level", choices=["debug", "info", "warning", "error"], help="log level")


def run(args: argparse.Namespace) -> int:
    import asyncio

    from companion.config import ConfigError, build_config
    from companion.logs import setup_logging

    overrides: dict[str, object] = {
        "link.autopilot": args.autopilot,
        "link.gcs": args.gcs,
        "inputs.imu": args.imu,
        "inputs.gps": args.gps,
        "recorder.folder": args.record_dir,
        "log.format": args.log_format or os.environ.get("COMPANION_LOG_FORMAT") or None,
        "log.level": args.log_level,
    }
    if args.no_record:
        overrides["recorder.enabled"] = False
    try:
        cfg = build_config(args.config, overrides, args.set)
    except ConfigError as exc:
        print(f"companion run: config error: {exc}", file=sys.stderr)
        return 2
    from companion.recorder import Recorder, RecordFolderError, record_folder

    if cfg["recorder.enabled"]:
        try:
            folder = record_folder(str(cfg["recorder.folder"]))
        except RecordFolderError as exc:
            print(f"companion run: {exc}", file=sys.stderr)
            return 2
        cfg.set("recorder.folder", str(folder), notify=False)  # the service keeps .reset_counter next to it

    log = setup_logging(cfg["log.level"], cfg["log.format"])
    limited = limit_blas_threads()
    if limited:
        log.debug("blas_threads", libraries=limited)

    from companion.notify import Notifier
    from companion.service import Service

    recorder = None
    if cfg["recorder.enabled"]:
        folder = cfg["recorder.folder"]
        try:
            recorder = Recorder(folder, int(cfg["recorder.max_file_mb"] * (1 << 20)), int(cfg["recorder.max_files"]))
        except OSError as exc:
            print(f"companion run: cannot write the flight record in {folder}: {exc}", file=sys.stderr)
            return 2
        log.info("recorder", path=str(recorder.path))
    notifier = Notifier()

    async def main() -> int:
        service = Service(cfg, log, notifier=notifier, recorder=recorder)
        return await service.run()

    try:
        return asyncio.run(main())
    except RuntimeError as exc:
        print(f"companion run: {exc}", file=sys.stderr)
        if recorder is not None:
            recorder.close()
        return 2
    finally:
        notifier.close()


def limit_blas_threads() -> list[str]:
    """One BLAS thread: the filter's 19x19 algebra is far too small to gain from threads, and OpenBLAS's
    spinning worker threads cost CPU and latency (measured: 9 -> 7 % of a core at 100 Hz, in-process p99
    1.1 -> 0.8 ms). numpy is already loaded by the command registry, so the environment variable is too
    late; call the bundled OpenBLAS libraries' own setters (numpy's and scipy's). Best effort."""
    import ctypes
    import glob
    import importlib.util

    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    done: list[str] = []
    for pkg in ("numpy", "scipy"):
        spec = importlib.util.find_spec(pkg)
        if spec is None or not spec.submodule_search_locations:
            continue
        base = os.path.dirname(next(iter(spec.submodule_search_locations)))
        for path in glob.glob(os.path.join(base, f"{pkg}.libs", "*openblas*.so*")):
            try:
                lib = ctypes.CDLL(path)
            except OSError:
                continue
            for name in ("scipy_openblas_set_num_threads64_", "scipy_openblas_set_num_threads",
                         "openblas_set_num_threads64_", "openblas_set_num_threads"):
                fn = getattr(lib, name, None)
                if fn is not None:
                    fn(1)
                    done.append(os.path.basename(path))
                    break
    return done
