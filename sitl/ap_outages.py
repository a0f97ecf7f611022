"""``sitl ap-outages``: virtual GNSS outages cut into a flight record of ArduPilot's own firmware, so that
estimator settings are ranked over many onsets instead of one.

Why: a 30 s dead-reckoning error depends on the filter's tilt / accelerometer-bias split and heading at
the onset, which carry about 0.1 deg of error after a few manoeuvres; one flight (one onset) ranks two
settings by that noise (docs/accuracy.md: the same loss gave 1.7-5.2 m RMS on the same code). A kept
flight of ``sitl ardupilot`` (``--keep --out DIR``; the mission ``ap-survey`` turns at every leg with GNSS
good throughout) holds the companion's record and ArduPilot's own log with the simulator's truth. Here the
record is re-run through the service core (``sitl.offline.rerun_record``: the same decoding, gating,
outage detection and filter as in flight), once per onset and setting, with the GNSS reports in
[onset, onset + length] rewritten the way ArduPilot reports a lost receiver (``SIM_GPS1_ENABLE 0``: fix type
1, three satellites, the last fix's time and position), and our estimate is scored against the truth.

Open loop: the autopilot flew on its own GNSS; only a real flight shows what the loop does with a setting.
Onsets default to every leg start (the truth's ground speed rising through 1 m/s after a hover), which is
when the real missions lose GNSS (ap-loss30: at the start of the east leg, with a 90 deg turn).
"""

from __future__ import annotations

import argparse
import concurrent.futures
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sitl.ardupilot import (
    RADIUS_99_PER_SIGMA,
    HarnessError,
    Track,
    horizontal_error,
    read_flight_log,
    rerun_record,
)

IMU_TIMED = ("HIGHRES_IMU", "RAW_IMU", "SCALED_IMU", "SCALED_IMU2", "SCALED_IMU3")


@dataclass(frozen=True)
class OutageScore:
    onset_s: float
    rms_m: float
    max_m: float
    end_m: float
    pre_rms_m: float  # the 20 s before the onset (GNSS good): the filter's own accuracy
    # share of the outage's estimates whose error passed the 99 % radius of the horizontal sigma sent with them
    # (what the autopilot was told; a huge covariance when the service stopped vouching)
    overconfident_share: float = math.nan


class GnssCut:
    """A ``rerun_record`` transform: GPS_RAW_INT inside [t0, t1) (autopilot time, taken from the IMU stream
    that precedes it) reported as ArduPilot reports a disabled receiver: no fix, the last good fix frozen."""

    def __init__(self, t0_s: float, t1_s: float) -> None:
        self.t0_us, self.t1_us = int(t0_s * 1e6), int(t1_s * 1e6)
        self.now_us = 0
        self.last_good: dict[str, int] = {}
        self.cut = 0

    def __call__(self, m: Any) -> Any:
        kind = m.get_type()
        if kind in IMU_TIMED:
            from companion.mavio import imu_time_us

            self.now_us = max(self.now_us, imu_time_us(m))
            return m
        if kind != "GPS_RAW_INT":
            return m
        if not self.t0_us <= self.now_us < self.t1_us:
            if int(m.fix_type) >= 3:
                self.last_good = {k: int(getattr(m, k)) for k in ("time_usec", "lat", "lon", "alt")}
            return m
        self.cut += 1
        m.fix_type = 1
        m.satellites_visible = 3
        for k, v in self.last_good.items():
            setattr(m, k, v)
        return m


def leg_starts(truth: Track, *, min_hover_s: float = 2.0, speed_mps: float = 1.0) -> list[float]:
    """Times where the truth's horizontal ground speed rises through ``speed_mps`` after at least
    ``min_hover_s`` below half of it (the start of a leg after a hover)."""
    t = truth.t_s
    if len(t) < 3:
        return []
    v = np.hypot(np.gradient(truth.ned_m[:, 0], t), np.gradient(truth.ned_m[:, 1], t))
    out: list[float] = []
    slow_since: float | None = None
    for ti, vi in zip(t, v, strict=True):
        if vi < 0.5 * speed_mps:
            slow_since = ti if slow_since is None else slow_since
        elif vi >= speed_mps:
            if slow_since is not None and ti - slow_since >= min_hover_s:
                out.append(float(ti))
            slow_since = None
    return out


def _files(work: Path) -> tuple[list[Path], Path]:
    recs = sorted((work / "records").glob("companion-*.tlog"))
    logs = sorted((work / "logs").glob("*.BIN"))
    if not recs or not logs:
        raise HarnessError(f"{work}: needs records/companion-*.tlog and logs/*.BIN (fly with --keep --out DIR)")
    return recs, logs[-1]


def score_outage(work: Path, sets: list[str], onset_s: float, length_s: float) -> OutageScore:
    """Re-run the record with a GNSS cut at ``onset_s`` for ``length_s`` and score our estimate."""
    _, log = _files(work)
    truth = read_flight_log(log)["truth"]
    cut = GnssCut(onset_s, onset_s + length_s)
    track = rerun_record(work, sets, transform=cut)
    if len(track.t_s) == 0 or cut.cut == 0:
        return OutageScore(onset_s, math.nan, math.nan, math.nan, math.nan)
    err = horizontal_error(truth, track)
    win = (track.t_s >= onset_s) & (track.t_s <= onset_s + length_s)
    pre = (track.t_s >= onset_s - 20.0) & (track.t_s < onset_s)
    if not win.any():
        return OutageScore(onset_s, math.nan, math.nan, math.nan, math.nan)
    e = err[win]
    pre_rms = float(np.sqrt(np.mean(err[pre] ** 2))) if pre.any() else math.nan
    assert track.sigma_m is not None
    sig = track.sigma_m[win]
    ok = np.isfinite(sig) & (sig > 0)
    over = float(np.mean(e[ok] > RADIUS_99_PER_SIGMA * sig[ok])) if ok.any() else math.nan
    return OutageScore(onset_s, float(np.sqrt(np.mean(e**2))), float(e.max()), float(e[-1]), pre_rms, over)


def _job(args: tuple[str, list[str], float, float]) -> OutageScore:
    work, sets, onset, length = args
    return score_outage(Path(work), sets, onset, length)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("work", type=Path, nargs="+",
                        help="a kept flight's work folder (sitl ardupilot --keep --out DIR: DIR/MISSION.work)")
    parser.add_argument("--length", type=float, default=30.0, help="outage length, s")
    parser.add_argument("--onsets", default="legs",
                        help='"legs" (every leg start after a hover), or comma-separated times in s')
    parser.add_argument("--variant", action="append", default=[], metavar="K=V[,K=V...]",
                        help="a setting to compare with the default (service --set keys); repeatable")
    parser.add_argument("--jobs", type=int, default=0, help="worker processes (0: one per CPU)")


def run(args: argparse.Namespace) -> int:
    variants: list[tuple[str, list[str]]] = [("default", [])]
    for v in args.variant:
        variants.append((v, [s.strip() for s in v.split(",") if s.strip()]))
    jobs: list[tuple[str, list[str], float, float]] = []
    plan: list[tuple[Path, float]] = []
    for work in args.work:
        _, log = _files(work)
        truth = read_flight_log(log)["truth"]
        end_s = float(truth.t_s[-1])
        onsets = (leg_starts(truth) if args.onsets == "legs"
                  else [float(x) for x in str(args.onsets).split(",") if x.strip()])
        onsets = [t for t in onsets if t + args.length <= end_s - 1.0]
        if not onsets:
            print(f"{work}: no onset with {args.length:g} s of flight after it")
            continue
        for t in onsets:
            plan.append((work, t))
            for _, sets in variants:
                jobs.append((str(work), sets, t, float(args.length)))
    if not plan:
        return 1
    n = args.jobs or (os.cpu_count() or 1)
    print(f"{len(plan)} onsets x {len(variants)} settings = {len(jobs)} re-runs of the record(s), {n} at a time",
          flush=True)
    with concurrent.futures.ProcessPoolExecutor(max_workers=n) as ex:
        results = list(ex.map(_job, jobs))
    k = len(variants)
    table: list[list[OutageScore]] = [results[i * k:(i + 1) * k] for i in range(len(plan))]
    print(outage_table(plan, variants, table, args.length))
    return 0


def outage_table(plan: list[tuple[Path, float]], variants: list[tuple[str, list[str]]],
                 table: list[list[OutageScore]], length_s: float) -> str:
    """Per onset: RMS / end error per setting; then the mean, median and worst over onsets, and each
    setting's mean RMS as a ratio to the default's."""
    names = [name for name, _ in variants]
    lines = [f"virtual {length_s:g} s GNSS outages, horizontal error of the service's estimate vs truth "
             "(RMS / at the end, m; open loop on the record)",
             "| flight | onset (s) | " + " | ".join(names) + " |",
             "|---|---:|" + "---:|" * len(names)]
    for (work, t), scores in zip(plan, table, strict=True):
        cells = [f"{s.rms_m:.2f} / {s.end_m:.2f}" for s in scores]
        lines.append(f"| {work.name} | {t:.1f} | " + " | ".join(cells) + " |")
    rms = np.array([[s.rms_m for s in scores] for scores in table])
    end = np.array([[s.end_m for s in scores] for scores in table])
    pre = np.array([[s.pre_rms_m for s in scores] for scores in table])
    over = np.array([[s.overconfident_share for s in scores] for scores in table])

    def row(label: str, vals: Any, fmt: str = "{:.2f}") -> str:
        return f"| {label} | | " + " | ".join(fmt.format(v) for v in vals) + " |"

    lines.append(row("mean RMS", np.nanmean(rms, axis=0)))
    lines.append(row("median RMS", np.nanmedian(rms, axis=0)))
    lines.append(row("worst RMS", np.nanmax(rms, axis=0)))
    lines.append(row("mean end", np.nanmean(end, axis=0)))
    lines.append(row("onsets with RMS <= 2 m", (rms <= 2.0).sum(axis=0), "{:d}"))
    lines.append(row("mean RMS / default's", np.nanmean(rms, axis=0) / np.nanmean(rms[:, 0]), "{:.2f}x"))
    lines.append(row("pre-onset RMS (GNSS good)", np.nanmean(pre, axis=0)))
    lines.append(row("error beyond the sent 99 % radius (mean share)", 100.0 * np.nanmean(over, axis=0), "{:.1f} %"))
    lines.append(row("onsets where it happened", (over > 0).sum(axis=0), "{:d}"))
    return "\n".join(lines)
