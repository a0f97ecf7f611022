"""``sitl bench logs``: GNSS-outage errors on the real flight logs of ``../shared/data/flightlogs``.

For every ArduPilot DataFlash ``.bin`` and every telemetry ``.tlog``, a 15 s and a 60 s outage are
placed in flight (where the log's usable window allows; the placements follow SOURCES.md's
suggestions) and three navigators are compared on the same cut input:

- ``default``: the product, i.e. the service's processing core fed the scripted autopilot's MAVLink
  offline (``sitl replay --offline``), with its outage detection, gating and recovery;
- ``benchmark [12]``: the van der Merwe SPKF (``FilterConfig.benchmark()``), fed the GNSS as reported
  (the jammed receiver's frozen no-fix reports included), through the same loop as ``sitl bench accuracy``;
- ``free DR``: strapdown dead reckoning from the reference state at the outage start (GNSS position and
  velocity, the log's own attitude), with no bias knowledge.

The reference during a cut window is the held-back real GNSS (1-2 m itself); none of these logs has a
better truth, and none is from a helicopter. The f450 log carries a real GPS glitch: its figures
measure robustness, not accuracy. Numbers are printed as they come out.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from companion.logsource import flightlog_dir
from estimator.types import FloatArray

DATA = flightlog_dir()

# (start_s, duration_s) per log stem, on the log's own clock; from SOURCES.md's suggested windows.
PLACEMENTS: dict[str, list[tuple[float, float]]] = {
    "ardupilot-copter-quad-ac33dev-2015-log171": [(130.0, 15.0), (120.0, 60.0)],
    "inertialnav-quad-2014-quad122a": [(200.0, 15.0), (295.0, 60.0)],
    "inertialnav-quad-2014-optflow-lowalt": [(300.0, 15.0), (100.0, 60.0)],
    "inertialnav-quad-f450-2015-gpsglitch": [(80.0, 15.0), (60.0, 60.0)],
    "inertialnav-px4-plane-2014-swiss": [(68.0, 15.0), (30.0, 60.0)],
    "px4-quad-aquaquad-2016-09-17": [(130.0, 15.0), (140.0, 60.0)],
}


def default_logs() -> list[Path]:
    return sorted(DATA.glob("*.bin")) + sorted((DATA / "tlog").glob("*.tlog"))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("logs", nargs="*", type=Path, help="logs to run (default: every .bin and .tlog in the data)")
    parser.add_argument("--durations", nargs="+", type=float, default=[15.0, 60.0], help="outage lengths (s)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the jamming ramp noise")
    parser.add_argument("--variant", action="append", default=[], metavar="K=V[,K=V...]",
                        help="the product again with these service --set keys, in its own columns; repeatable")


@dataclass
class _LogFlight:
    """Duck-types the simulator's SimFlight for ``sitl.bench_accuracy.run_filter``."""

    imu: list[Any]
    ahrs: list[Any]
    gnss: list[Any]
    origin: Any
    outages: list[tuple[int, int]]
    lever_arm_body_m: FloatArray
    trajectory: Any

    def in_outage(self, t_us: int) -> bool:
        return any(a <= t_us < b for a, b in self.outages)


@dataclass
class _Gravity:
    g_ned_mps2: FloatArray


PX4_VOUCH = {"safety.px4_outage": "vouch"}  # see run_one


def _horizontal(inp: Any, t_us: np.ndarray, pos: FloatArray, window: tuple[int, int]) -> dict[str, float]:
    """RMS / max / final horizontal error over the window, and ``covered``: the share of the window between
    the first and the last scored estimate (a track that stops early is not scored as if it had flown it)."""
    sel = (t_us >= window[0]) & (t_us < window[1]) & np.all(np.isfinite(pos), axis=1)
    if not np.any(sel):
        return {"rms": math.nan, "max": math.nan, "final": math.nan, "covered": 0.0}
    from sitl.bench_accuracy import horizontal_errors

    ref = inp.reference.pos_at(t_us[sel])
    ok = np.all(np.isfinite(ref), axis=1)  # estimates outside the reference's span are not scored
    out = horizontal_errors(pos[sel][ok], ref[ok])
    ts = t_us[sel][ok]
    out["covered"] = float((ts[-1] - window[0]) / (window[1] - window[0])) if ts.size else 0.0
    return out


def _free_dr(inp: Any, window: tuple[int, int]) -> tuple[np.ndarray, FloatArray]:
    from estimator.geodesy import gravity_mps2
    from sitl.trajectory import integrate_strapdown

    a, b = window
    imu = [s for s in inp.imu if a <= s.t_us < b]
    ref = inp.reference
    k = int(np.searchsorted(ref.t_us, a, side="right")) - 1
    if k < 0 or not imu or not inp.attitude:
        return np.zeros(0, np.int64), np.zeros((0, 3))
    p0 = ref.pos_at(np.array([a]))[0]
    v0 = ref.vel_ned_mps[k] if ref.vel_ned_mps is not None else np.zeros(3)
    v0 = np.where(np.isfinite(v0), v0, 0.0)
    att_t = np.array([s.t_us for s in inp.attitude])
    j = max(0, int(np.searchsorted(att_t, a, side="right")) - 1)
    q0 = inp.attitude[j].q_ned_from_body_wxyz
    t = np.array([s.t_us for s in imu], dtype=np.int64)
    acc = np.array([s.acc_body_mps2 for s in imu])
    gyro = np.array([s.gyro_body_radps for s in imu])
    lat = inp.origin.lat_rad
    pos, _, _ = integrate_strapdown((t - t[0]) * 1e-6, acc, gyro, p0, v0, q0, lat, gravity_mps2(lat, inp.origin.alt_m))
    return t, pos


def run_one(path: Path, window_s: tuple[float, float], seed: int,
            variants: list[list[str]] | None = None) -> dict[str, Any]:
    from estimator.filter import FilterConfig
    from estimator.geodesy import gravity_mps2
    from sitl.bench_accuracy import run_filter
    from sitl.offline import offline_config, run_offline
    from sitl.replay_source import from_log, reference_from_gnss

    inp = from_log(path, [window_s], seed=seed)
    w = inp.outages[0]
    out: dict[str, Any] = {"log": path.stem, "start_s": window_s[0], "duration_s": window_s[1]}
    t0 = time.perf_counter()
    # the navigator's estimate through the whole cut: on a PX4 log the default stops vouching (sends nothing)
    # at the outage start, a closed-loop safety policy (docs/autopilot-setup.md) that left a bench row scoring
    # the first few estimates only (0.0 m on aquaquad); so the product is run with PX4_VOUCH
    base = {**inp.service_settings(), **PX4_VOUCH}
    for i, sets in enumerate([[], *(variants or [])]):
        name = "default" if i == 0 else f"variant{i - 1}"
        rv = run_offline(inp, cfg=offline_config(base, sets=sets))
        out[name] = _horizontal(inp, rv.estimates.t_us, rv.estimates.pos_ned_m, w)
        out[f"{name}_resets"] = rv.score.reset_counter_changes
        out[f"{name}_nis_vel"] = rv.score.extra["nis_median"].get("gnss_vel", math.nan)
    origin = inp.origin
    assert origin is not None  # from_log always sets one
    g = gravity_mps2(origin.lat_rad, origin.alt_m)
    # GPS_RAW_INT has no vertical velocity (NaN down); the benchmark loop needs a 3-D velocity: feed 0 m/s down
    gnss = [replace(f, vel_ned_mps=np.nan_to_num(np.asarray(f.vel_ned_mps, dtype=float)))
            if f.vel_ned_mps is not None else f for f in inp.gnss]
    flight = _LogFlight(inp.imu, inp.attitude, gnss, origin, inp.outages, np.zeros(3),
                        _Gravity(np.array([0.0, 0.0, g])))
    bench_cfg = FilterConfig.benchmark().replace(origin_lat_rad=origin.lat_rad, gravity_mps2=g)
    # bench_accuracy's loop works in the exact WGS84 tangent plane: score it (and free DR) in that frame
    inp_w = replace(inp, reference=reference_from_gnss(inp.gnss_truth, origin, "wgs84"))
    run = run_filter(flight, bench_cfg)
    out["benchmark [12]"] = _horizontal(inp_w, run.t_us, run.pos_ned_m, w)
    t_dr, p_dr = _free_dr(inp_w, w)
    out["free DR"] = _horizontal(inp_w, t_dr, p_dr, w)
    out["format"] = path.suffix.lstrip(".")
    out["seconds"] = time.perf_counter() - t0
    return out


def _cell(d: dict[str, float]) -> str:
    text = " / ".join("-" if not math.isfinite(d[k]) else f"{d[k]:.1f}" for k in ("rms", "max", "final"))
    covered = d.get("covered", 1.0)
    return text if covered >= 0.95 else f"{text} (only {100 * covered:.0f} % of the cut)"


def run(args: argparse.Namespace) -> int:
    logs = args.logs or default_logs()
    if not logs:
        print(f"sitl bench logs: no logs found under {DATA}", file=sys.stderr)
        return 2
    variants = [[x.strip() for x in v.split(",") if x.strip()] for v in args.variant]
    rows = []
    for path in logs:
        placements = PLACEMENTS.get(path.stem)
        if placements is None:
            print(f"sitl bench logs: {path.name}: no outage placement known, skipped", file=sys.stderr)
            continue
        for start, dur in placements:
            if not any(abs(dur - d) < 1e-9 for d in args.durations):
                continue
            try:
                row = run_one(path, (start, dur), args.seed, variants)
            except Exception as exc:  # one bad log must not hide the others' figures
                print(f"sitl bench logs: {path.name} {start:.0f}:{dur:.0f}: {exc}", file=sys.stderr)
                continue
            rows.append(row)
            print(f"  {path.name} {start:.0f}+{dur:.0f} s done in {row['seconds']:.1f} s", file=sys.stderr, flush=True)
    print("Horizontal error during the cut window, RMS / max / final (m); reference = held-back real GNSS; "
          "product = the service core offline, with safety.px4_outage = vouch (scored through the whole cut)")
    print()
    names = ["default"] + [f"variant{i}" for i in range(len(variants))]
    for i, v in enumerate(args.variant):
        print(f"variant{i}: {v}")
    extra = "".join(f" {n} |" for n in names[1:])
    print("| log | format | outage | default (product) | benchmark [12] | free DR | resets (product) |"
          f" velocity NIS median (product; ~1.4 consistent) |{extra}")
    print("|---|---|---|---|---|---|---|---|" + "---|" * len(variants))
    for r in rows:
        resets = " / ".join(str(r[f"{n}_resets"]) for n in names)
        nis = " / ".join("-" if not math.isfinite(r[f"{n}_nis_vel"]) else f"{r[f'{n}_nis_vel']:.2f}" for n in names)
        cells = "".join(f" {_cell(r[n])} |" for n in names[1:])
        print(f"| {r['log']} | {r['format']} | {r['start_s']:.0f}+{r['duration_s']:.0f} s | {_cell(r['default'])} "
              f"| {_cell(r['benchmark [12]'])} | {_cell(r['free DR'])} | {resets} | {nis} |{cells}")
    return 0
