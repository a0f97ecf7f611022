"""``sitl bench soak``: a long simulated flight with several outages through the real service.

A patrol flight of ``--hours`` (default 2) is built programmatically (take-off hover, square loops at
6 m/s with a hover each loop, jamming outages of 15-60 s of the three simulator profiles spread over
the flight), simulated, and replayed at ``--speed`` through `companion run` (spawned, loopback UDP,
flight recorder on). Printed figures:

- memory: the service's resident set (VmRSS from /proc/PID/status, sampled every 10 s of sensor
  time) at the end of the warm-up (the first 10 % of the flight, at most 10 min) and its growth after
  it (the largest sample after warm-up minus the warm-up value, and the last minus it); goal < 5 MB;
- covariance: the reported position sigma in GNSS-normal periods (outside outages and the 20 s after
  each): its median, 99th percentile and maximum per normal period; bounded means the maximum stays
  within 3x the first period's;
- error: the horizontal error RMS of each GNSS-normal period between outages against the first
  (clean) period; back to the clean level means within 1.5x + 5 cm of it;
- outages: the score of each (RMS, end and max error, re-convergence);
- flight record: VISION_POSITION_ESTIMATE packets in the service's .tlog (read back with pymavlink)
  against the estimates the scripted autopilot received; complete means equal;
- the service's own counters at exit (queue drops, IMU gaps), so a machine too slow for the speed-up
  shows as such and not as a service fault.

It is a benchmark, not a test: run it by hand (it takes ~20 min at the default --speed 8).
"""

from __future__ import annotations

import argparse
import asyncio
import gc
import json
import math
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

LEG = [("straight", 60.0, "speed_mps = 6.0\nramp_s = 5.0"), ("turn", 15.0, "heading_change_deg = 90.0")] * 4
LOOP = [*LEG, ("hover", 20.0, "")]
# (fraction of the flight, duration s, profile)
OUTAGES = [(0.125, 15.0, "repeat"), (0.29, 30.0, "silence"), (0.46, 60.0, "repeat"), (0.625, 20.0, "zeros"),
           (0.79, 45.0, "silence"), (0.92, 30.0, "repeat")]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--hours", type=float, default=2.0, help="simulated flight length (default 2 h)")
    parser.add_argument("--speed", type=float, default=8.0, help="replay speed-up (default 8)")
    parser.add_argument("--seed", type=int, default=7, help="simulation seed")
    parser.add_argument("--out", type=Path, default=None, help="folder for the scenario, record and figures")


def scenario_toml(hours: float) -> str:
    """The soak scenario as TOML (``sitl.scenario`` format)."""
    total_s = hours * 3600.0
    lines = ['name = "soak"', f'description = "{hours:g} h patrol loops with six jamming outages (sitl bench soak)"',
             "seed = 7", "", "[origin]", "lat_deg = 22.4196", "lon_deg = 114.2068", "alt_m = 20.0", "",
             "[vehicle]", "start_ned_m = [0.0, 0.0, -30.0]", "heading_deg = 0.0",
             "lever_arm_body_m = [0.10, 0.0, -0.35]", "wander_m = 1.0", "wander_yaw_deg = 3.0", "",
             "[[segments]]", 'kind = "hover"', "duration_s = 60.0", ""]
    t = 60.0
    while t < total_s - 0.5:
        for kind, d, extra in LOOP:
            d = min(d, total_s - t)
            if d < 0.5:
                break
            lines += ["[[segments]]", f'kind = "{kind}"', f"duration_s = {d:.1f}", *([extra] if extra else []), ""]
            t += d
    # autopilot-like stream rates (the service's defaults ask for 25 Hz attitude and 10 Hz GPS), so a
    # high speed-up stays within what a shared 2-core machine carries without dropping datagrams
    lines += ["[imu]", 'class = "mti"', "rate_hz = 50.0", "", "[ahrs]", "rate_hz = 25.0", "", "[gnss]",
              'class = "rt2"', "rate_hz = 10.0", ""]
    free_from = 60.0
    for frac, dur, profile in OUTAGES:
        start = frac * total_s
        if start + dur + 30.0 > total_s or start < free_from:
            continue  # a short soak keeps the outages that fit, with 40 s of clean GNSS between them
        free_from = start + dur + 40.0
        lines += ["[[outages]]", f"start_s = {start:.1f}", f"duration_s = {dur:.1f}", f'profile = "{profile}"']
        if profile == "repeat":
            lines += ["repeat_fix_type = 3", "degrade_s = 3.0", "dop_peak = 6.0", "recovery_s = 5.0"]
        lines.append("")
    return "\n".join(lines)


def vmrss_kb(pid: int) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


class _Sampler:
    """on_rx hook of run_online: RSS every 10 s of sensor time, progress every 10 min."""

    def __init__(self, pid: int, t0_us: int, t1_us: int) -> None:
        self.pid = pid
        self.t0_us = t0_us
        self.t1_us = t1_us
        self.rss: list[tuple[float, int]] = []  # (sensor s from start, kB)
        self._next_us = t0_us
        self._next_prog_us = t0_us + 600_000_000
        self.wall0 = time.monotonic()

    def on_rx(self, r: Any) -> None:
        m = r.msg
        if m.get_type() != "VISION_POSITION_ESTIMATE" or m.usec < self._next_us:
            return
        self._next_us = m.usec + 10_000_000
        kb = vmrss_kb(self.pid)
        if kb is not None:
            self.rss.append(((m.usec - self.t0_us) / 1e6, kb))
        if m.usec >= self._next_prog_us:
            self._next_prog_us += 600_000_000
            done = (m.usec - self.t0_us) / max(1, self.t1_us - self.t0_us)
            print(f"soak: {100 * done:5.1f}% ({(m.usec - self.t0_us) / 60e6:.0f} min sensor time, "
                  f"{time.monotonic() - self.wall0:.0f} s wall), service RSS {kb} kB", file=sys.stderr, flush=True)

    def done(self) -> None:
        pass


def count_tlog(paths: list[Path], kind: str = "VISION_POSITION_ESTIMATE") -> tuple[int, int]:
    """(packets of ``kind``, all packets) in the flight record, read back with pymavlink."""
    from pymavlink import mavutil

    n_kind = n_all = 0
    for p in sorted(paths):
        mlog = mavutil.mavlink_connection(str(p), robust_parsing=True)
        try:
            while True:
                m = mlog.recv_match()
                if m is None:
                    break
                n_all += 1
                if m.get_type() == kind:
                    n_kind += 1
        finally:
            mlog.close()
    return n_kind, n_all


def periods(outages: list[tuple[int, int]], t0: int, t1: int, settle_us: int = 20_000_000) -> list[tuple[int, int]]:
    """GNSS-normal periods: between outages, after a settle time."""
    out, start = [], t0 + 60_000_000  # after take-off convergence
    for a, b in outages:
        if a > start:
            out.append((start, a))
        start = b + settle_us
    if t1 > start:
        out.append((start, t1))
    return out


def _health_fraction(log: Path, t0_us: int, t1_us: int) -> str:
    """Share of the flight in each GNSS health state, from the service's ``gnss_health`` log lines."""
    spans: dict[str, float] = {}
    state, since = "waiting", t0_us
    for line in log.read_text(errors="replace").splitlines():
        try:
            r = json.loads(line)
        except ValueError:
            continue
        if r.get("event") != "gnss_health" or r.get("old") == r.get("new"):
            continue
        t = int(r.get("t_us", since))
        spans[state] = spans.get(state, 0.0) + max(0, t - since)
        state, since = str(r.get("new")), t
    spans[state] = spans.get(state, 0.0) + max(0, t1_us - since)
    total = max(1.0, sum(spans.values()))
    return ", ".join(f"{k} {100 * v / total:.1f} %" for k, v in sorted(spans.items()))


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from sitl.replay import free_udp_port, run_online, spawn_service, stop_service
    from sitl.replay_source import from_scenario
    from sitl.scoring import errors

    if not (args.hours > 0 and args.speed > 0):
        print("sitl bench soak: --hours and --speed must be positive", file=sys.stderr)
        return 2
    out = args.out or Path(tempfile.mkdtemp(prefix="soak-"))
    out.mkdir(parents=True, exist_ok=True)
    scen = out / "soak.toml"
    scen.write_text(scenario_toml(args.hours))
    t = time.monotonic()
    print(f"soak: simulating {args.hours:g} h ...", file=sys.stderr, flush=True)
    inp = from_scenario(str(scen), seed=args.seed)
    print(f"soak: simulated in {time.monotonic() - t:.0f} s: {len(inp.imu)} IMU samples, {len(inp.gnss)} fixes, "
          f"{len(inp.outages)} outages", file=sys.stderr, flush=True)
    rec = out / "record"
    rec.mkdir(exist_ok=True)
    port = free_udp_port()
    # The replay holds ~10^6 message objects: a full cyclic-GC pass over them stalls the player for
    # seconds, and the catch-up burst overflows the service's socket buffer (tens of seconds of IMU
    # lost). Freeze what exists and collect no more during the replay (this process only).
    gc.collect()
    gc.freeze()
    gc.disable()
    proc = spawn_service(port, rec, inp=inp)
    sampler = _Sampler(proc.pid, *inp.span_us)
    wall0 = time.monotonic()
    try:
        res = asyncio.run(run_online(inp, "127.0.0.1", port, speed=args.speed, live=sampler, tail_s=5.0,  # type: ignore[arg-type]
                                     max_lag_s=0.2))
    finally:
        code = stop_service(proc, timeout_s=30.0)
        gc.enable()
    wall = time.monotonic() - wall0
    wall_paused = float(res.score.extra.get("paused_s", 0.0))
    counters: dict[str, Any] = {}
    for line in (rec / "service.log").read_text(errors="replace").splitlines():
        try:
            r = json.loads(line)
        except ValueError:
            continue
        if r.get("event") == "service_stop":
            counters = r
    est = res.estimates
    eh, ev = errors(inp, est)
    t0, t1 = inp.span_us
    health = _health_fraction(rec / "service.log", t0, t1)
    # memory
    rss = np.array(sampler.rss, dtype=float).reshape(-1, 2)
    warm_s = min(600.0, 0.1 * (t1 - t0) / 1e6)
    warm = rss[rss[:, 0] <= warm_s]
    after = rss[rss[:, 0] > warm_s]
    rss_warm = float(warm[-1, 1]) if len(warm) else math.nan
    growth_max = float(after[:, 1].max() - rss_warm) / 1024 if len(after) else math.nan
    growth_end = float(after[-1, 1] - rss_warm) / 1024 if len(after) else math.nan
    # normal periods: sigma and error
    rows = []
    for a, b in periods(inp.outages, t0, t1):
        m = (est.t_us >= a) & (est.t_us < b)
        if not np.any(m):
            continue
        sig = est.pos_sigma_m[m]
        sig = sig[np.isfinite(sig)]
        e = eh[m][np.isfinite(eh[m])]
        v = ev[m][np.isfinite(ev[m])]
        nan = math.nan
        rows.append(((a - t0) / 60e6, (b - t0) / 60e6, float(np.sqrt(np.mean(e**2))) if e.size else nan,
                     float(np.median(sig)) if sig.size else nan, float(np.percentile(sig, 99)) if sig.size else nan,
                     float(sig.max()) if sig.size else nan, float(np.sqrt(np.mean(v**2))) if v.size else nan,
                     float(np.max(v)) if v.size else nan, int(np.sum(np.diff(est.reset_counter[m]) != 0))))
    clean = rows[0][2] if rows else math.nan
    sig_ref = rows[0][5] if rows else math.nan
    tlogs = sorted(rec.glob("*.tlog"))
    n_rec, n_all = count_tlog(tlogs)
    n_rx = int(len(est.t_us))
    s = res.score
    print(f"\n## sitl bench soak: {args.hours:g} h simulated flight at {args.speed:g}x ({wall / 60:.1f} min wall)\n")
    print("| figure | value | goal |")
    print("|---|---|---|")
    print(f"| service RSS after warm-up ({warm_s / 60:.0f} min) | {rss_warm / 1024:.1f} MB | |")
    print(f"| RSS growth after warm-up: max / at end | {growth_max:.2f} / {growth_end:.2f} MB | < 5 MB |")
    print(f"| RSS samples | {len(rss)} | |")
    print(f"| estimates received / in the flight record | {n_rx} / {n_rec} | equal |")
    print(f"| packets in the flight record ({len(tlogs)} file(s)) | {n_all} | |")
    print(f"| non-finite estimates | {s.nonfinite} | 0 |")
    print(f"| largest output gap (sensor time) | {s.max_gap_s:.3f} s | |")
    print(f"| reset_counter changes | {s.reset_counter_changes} | |")
    print(f"| service exit code | {code} | 0 |")
    print(f"| replay paused (this process starved) | {wall_paused:.1f} s wall | |")
    keys = ("dropped", "imu_gap", "handler_error", "filter_fault", "bad_data", "estimates", "rx_messages")
    print(f"| service counters at exit | {', '.join(f'{k}={counters.get(k, 0)}' for k in keys)} | dropped=0 |")
    print("\nGNSS-normal periods (20 s settle after each outage):\n")
    print("| period | from min | to min | H rms m | vs first | V rms m | V max m | sigma median m | sigma p99 m "
          "| sigma max m | resets |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for i, (p_from, p_to, p_err, med, p99, mx, v_rms, v_max, n_res) in enumerate(rows, 1):
        print(f"| {i} | {p_from:.1f} | {p_to:.1f} | {p_err:.3f} | {p_err / clean:.2f}x | {v_rms:.2f} | {v_max:.1f} "
              f"| {med:.3f} | {p99:.3f} | {mx:.3f} | {n_res} |")
    print(f"\nGNSS health by sensor time (from the service's transitions): {health}")
    print("\nOutages:\n")
    print("| start min | dur s | H rms m | H end m | H max m | reconverge s |")
    print("|---|---|---|---|---|---|")
    for o in s.outages:
        print(f"| {(o.start_s - t0 / 1e6) / 60:.1f} | {o.duration_s:.0f} | {o.h_rms_m:.2f} | {o.h_end_m:.2f} "
              f"| {o.h_max_m:.2f} | {o.reconverge_s:.1f} |")
    v_clean = rows[0][6] if rows else math.nan
    back = all(r[2] <= 1.5 * clean + 0.05 and r[6] <= 1.5 * v_clean + 0.1 for r in rows[1:])
    bounded = all(r[5] <= 3.0 * sig_ref for r in rows[1:])
    verdict = {"memory_ok": bool(growth_max < 5.0), "record_complete": n_rec == n_rx, "error_back": back,
               "sigma_bounded": bounded, "finite": s.nonfinite == 0, "exit_ok": code == 0}
    print("\n" + ", ".join(f"{k}: {'yes' if v else 'NO'}" for k, v in verdict.items()))
    (out / "soak.json").write_text(json.dumps({"rss": sampler.rss, "periods": rows, "verdict": verdict,
                                               "counters": counters, "n_rx": n_rx, "n_rec": n_rec}, default=float))
    print(f"\nout: {out}")
    return 0 if all(verdict.values()) else 1


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="sitl bench soak", description=__doc__.split("\n")[0])
    add_arguments(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
