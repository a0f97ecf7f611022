"""``sitl bench faults``: every injected fault, end to end against the running service, with a verdict.

A short cruise (hover to converge, forward flight at 6 m/s, a turn) is flown once clean and once per
fault of :data:`CASES` through `companion run` spawned on loopback UDP (``--offline``: the service's
sans-I/O core in-process, for every fault that does not need the transport). Each case states the
expected behaviour; the checks applied to every run are:

- the service never exits (its exit code after SIGTERM is 0) and never sends a non-finite estimate;
- never stale: estimate time stamps (mapped back onto the flight's time) strictly increase, none
  falls inside a window without IMU data, none is outside the flight's time base;
- honest: every step of the estimate larger than 1 m plus 15 m/s times the interval comes with a
  reset_counter change (a jump is either rejected, or taken with reset_counter);
- bounded: the whole-flight horizontal RMS error stays within the case's bound of the clean run's,
  and after the fault (from its end plus a settle time) within its bound of the clean run's there;
- the case's own expectations: estimates stopping across IMU silence, a reset_counter increment,
  STATUSTEXTs. ("IMU stream stopped" is sent after ``inputs.imu_timeout_s`` of *host* time without
  IMU, so at a speed-up it appears only for silences longer than the timeout times the speed-up; the
  cases do not require it.)

Printed: a Markdown table of fault, expected, observed, error vs clean run, verdict.
"""

from __future__ import annotations

import argparse
import asyncio
import math
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from sitl.replay import ReplayResult
    from sitl.replay_source import ReplayInput

# the fault starts at FAULT_S (s from the flight start); the flight lasts ~FLIGHT_S
FAULT_S = 15.0

SCENARIO = """
name = "fault-cruise"
description = "short cruise for the fault bench and tests: hover to converge, forward flight, a turn"
seed = 1
[origin]
lat_deg = 22.4196
lon_deg = 114.2068
alt_m = 20.0
[vehicle]
start_ned_m = [0.0, 0.0, -20.0]
heading_deg = 0.0
lever_arm_body_m = [0.10, 0.0, -0.35]
wander_m = 1.0
wander_yaw_deg = 3.0
[[segments]]
kind = "hover"
duration_s = 8.0
[[segments]]
kind = "straight"
duration_s = 12.0
speed_mps = 6.0
ramp_s = 3.0
[[segments]]
kind = "turn"
duration_s = {turn_s}
heading_change_deg = 90.0
[[segments]]
kind = "straight"
duration_s = {tail_s}
[imu]
class = "mti"
rate_hz = {imu_hz}
[ahrs]
rate_hz = 25.0
[gnss]
class = "rt2"
rate_hz = 10.0
"""


def scenario_text(flight_s: float = 32.0, imu_hz: float = 50.0) -> str:
    """The cruise scenario (TOML) lasting ``flight_s`` (>= 24 s), autopilot stream rates by default."""
    rest = max(4.0, flight_s - 20.0)
    turn = min(8.0, rest - 2.0)
    return SCENARIO.format(turn_s=f"{turn:.1f}", tail_s=f"{rest - turn:.1f}", imu_hz=f"{imu_hz:.1f}")


@dataclass(frozen=True, slots=True)
class Case:
    """One fault, what the service should do, and the bounds the run is checked against."""

    name: str
    specs: tuple[str, ...]
    expected: str
    rms_extra_m: float  # whole-flight H rms <= clean + this
    after_extra_m: float = 0.3  # H rms after the fault (end + settle) <= clean there + this
    settle_s: float = 6.0
    min_resets: int = 0  # reset_counter changes at least
    stops: bool = False  # estimates must stop in the window (IMU silence)
    texts: tuple[str, ...] = ()  # STATUSTEXT substrings that must appear
    no_texts: tuple[str, ...] = ()  # ... and that must not
    link: bool = False  # needs the UDP transport (online only)
    after: bool = True  # check the after-fault error (False: the fault lasts to the end)


F = f"{FAULT_S:g}"
CASES: list[Case] = [
    Case("loss 10 %", ("loss:0.1",), "estimates continue; lost samples predicted over", 0.5, link=True),
    Case("loss 30 % bursts", ("loss:0.3:8",), "estimates continue (gaps < 1 s); bounded error", 1.5, after_extra_m=1.0,
         link=True),
    Case("duplication 20 %", ("dup:0.2",), "duplicates ignored; as clean", 0.1, link=True),
    Case("reordering 10 %", ("reorder:0.1:3",), "late samples rejected; continues", 0.5, link=True),
    Case("delay jitter 0-20 ms", ("jitter:20",), "late samples rejected; continues", 0.8, after_extra_m=0.8, link=True),
    Case("corrupted bytes 5 %", ("corrupt:0.05:3",), "CRC rejects them; continues", 0.5, link=True),
    Case("link lost 3 s", (f"linkdown:{F}:3",), "estimates stop, resume after re-initialisation (reset_counter)",
         0.5, min_resets=1, stops=True, texts=("re-initialised",), link=True),
    Case("IMU gap 0.3 s", (f"imugap:{F}:0.3",), "estimates continue across the gap; bounded error; GNSS not "
         "declared lost", 1.0, after_extra_m=1.0, no_texts=("GNSS outage",)),
    Case("IMU gap 0.8 s", (f"imugap:{F}:0.8",), "no estimate in the gap; restart from the next fix (reset_counter); "
         "bounded error", 1.0, after_extra_m=1.0, min_resets=1, stops=True),
    Case("IMU gap 3 s", (f"imugap:{F}:3",), "estimates stop; filter re-initialised with reset_counter", 0.3,
         min_resets=1, stops=True, texts=("re-initialised",)),
    Case("time jump +5 s", (f"timejump:{F}:5",), "re-initialised with reset_counter; back to clean", 0.3,
         min_resets=1),
    Case("time jump -2 s", (f"timejump:{F}:-2",), "autopilot restart detected; fresh filter, reset_counter", 0.3,
         min_resets=1, texts=("autopilot restarted",)),
    Case("autopilot reboot", (f"reboot:{F}:3",), "estimates stop; restart detected; fresh filter, reset_counter", 0.3,
         min_resets=1, stops=True, texts=("autopilot restarted",)),
    Case("fix of zeros 5 s", (f"zeros:{F}:5",), "zeros rejected (outage); dead reckoning; back to clean", 0.5,
         texts=("fix of zeros",)),
    Case("frozen fix 5 s", (f"freeze:{F}:5",), "frozen fix detected by the gate; dead reckoning", 1.0,
         texts=("GNSS outage",)),
    Case("jamming 5 s", (f"jam:{F}:5",), "outage declared; dead reckoning; recovery", 1.0, after_extra_m=1.0,
         settle_s=9.0, texts=("GNSS outage",)),
    Case("spoof jump 30 m", (f"spoof:{F}:30",), "jump refused: outside the growth bound of an outage that has "
         "just begun (safety.return_n_sigma), so not followed for the rest of the flight", 2.0, after=False,
         texts=("GNSS outage", "GNSS refused")),
    Case("pull-off 1 m/s", (f"pulloff:{F}:1",), "detected by the gate; refused while outside the growth bound "
         "(not followed for the 17 s left; a longer pull-off is taken once the bound allows it)", 2.0, after=False,
         texts=("GNSS refused",)),
]


@dataclass(slots=True)
class Outcome:
    case: Case
    ok: bool
    observed: str
    error: str
    problems: list[str] = field(default_factory=list)
    h_rms_m: float = math.nan
    h_after_m: float = math.nan
    h_max_m: float = math.nan
    wall_s: float = 0.0


def _h_err(inp: Any, t_us: np.ndarray, pos: np.ndarray) -> np.ndarray:
    ref = inp.reference.pos_at(t_us)
    out: np.ndarray = np.hypot(pos[:, 0] - ref[:, 0], pos[:, 1] - ref[:, 1])
    return out


def _rms(x: np.ndarray) -> float:
    x = x[np.isfinite(x)]
    return float(np.sqrt(np.mean(x**2))) if x.size else math.nan


def evaluate(case: Case, res: Any, clean: Any) -> Outcome:
    """Check one fault run against the expectations of its case and the clean run."""
    from sitl.faults import parse_fault

    inp = res.inp
    est = res.estimates
    t0 = inp.span_us[0]
    t = est.t_us
    problems: list[str] = []
    valid = t >= 0
    s = res.score
    if res.service_exit not in (None, 0):
        problems.append(f"service exit {res.service_exit}")
    if s.nonfinite:
        problems.append(f"{s.nonfinite} non-finite estimates")
    if s.n_estimates == 0:
        problems.append("no estimates")
    if not np.all(valid):
        problems.append(f"{int(np.sum(~valid))} estimates not on the flight's time")
    tv, pv, rc = t[valid], est.pos_ned_m[valid], est.reset_counter[valid]
    if tv.size > 1 and not np.all(np.diff(tv) > 0):
        problems.append(f"{int(np.sum(np.diff(tv) <= 0))} stale/repeated time stamps")
    faults = [parse_fault(x) for x in case.specs]
    windows: list[tuple[int, int]] = []
    silent: list[tuple[int, int]] = []  # windows without IMU data reaching the service
    for f in faults:
        w = f.window_s
        if w is None or not math.isfinite(w[1]):
            continue
        ab = (t0 + int(w[0] * 1e6), t0 + int(w[1] * 1e6))
        windows.append(ab)
        if f.name in ("imugap", "linkdown", "reboot"):
            silent.append(ab)
    for a, b in silent:
        inside = int(np.sum((tv >= a) & (tv < b)))
        if inside:
            problems.append(f"{inside} estimates stamped inside the IMU silence")
    if case.stops:  # stopped: none inside (checked above); resumed: some after, within 3 s
        for _a, b in silent:
            later = tv[tv >= b]
            if later.size == 0 or later[0] > b + 3_000_000:
                problems.append("estimates did not resume within 3 s after the IMU silence")
    # honest: large steps carry a reset_counter change
    if tv.size > 1:
        step = np.hypot(np.diff(pv[:, 0]), np.diff(pv[:, 1]))
        allowed = 1.0 + 15.0 * np.diff(tv) / 1e6
        unflagged = (step > allowed) & (np.diff(rc) == 0)
        if np.any(unflagged):
            problems.append(f"{int(np.sum(unflagged))} position jumps without a reset_counter change")
    resets = int(np.sum(np.diff(rc) != 0)) if rc.size > 1 else 0
    if resets < case.min_resets:
        problems.append(f"reset_counter changed {resets} times, expected >= {case.min_resets}")
    for text in case.texts:
        if not any(text in x for x in s.statustext):
            problems.append(f"no STATUSTEXT '{text}'")
    for text in case.no_texts:
        if any(text in x for x in s.statustext):
            problems.append(f"STATUSTEXT '{text}'")
    eh = _h_err(inp, tv, pv)
    ceh = _h_err(clean.inp, clean.estimates.t_us, clean.estimates.pos_ned_m)
    h_rms, c_rms = _rms(eh), _rms(ceh)
    if not h_rms <= c_rms + case.rms_extra_m:
        problems.append(f"H rms {h_rms:.2f} m > clean {c_rms:.2f} + {case.rms_extra_m:g} m")
    end_us = max((b for _, b in windows), default=t0 + int(FAULT_S * 1e6)) + int(case.settle_s * 1e6)
    h_after = c_after = math.nan
    if case.after:
        h_after = _rms(eh[tv >= end_us])
        c_after = _rms(ceh[clean.estimates.t_us >= end_us])
        if not h_after <= c_after + case.after_extra_m:
            problems.append(f"H rms after {h_after:.2f} m > clean {c_after:.2f} + {case.after_extra_m:g} m")
    gaps = np.diff(tv) / 1e6 if tv.size > 1 else np.zeros(1)
    h_max = float(np.nanmax(eh)) if eh.size else math.nan
    notable = [x.split(": ", 1)[-1] for x in s.statustext
               if any(k in x for k in ("outage", "reset", "restarted", "stopped", "re-init", "zeros"))]
    link = s.extra.get("link_faults")
    link_txt = ""
    if link:
        link_txt = "; link: " + ", ".join(f"{k} {v}" for k, v in link.items() if v and k != "sent")
    observed = (f"{s.n_estimates} est, max gap {gaps.max():.2f} s, resets {resets}, non-finite {s.nonfinite}"
                f"{link_txt}" + (f"; {'; '.join(dict.fromkeys(notable))[:160]}" if notable else ""))
    error = (f"H rms {h_rms:.2f} (clean {c_rms:.2f}), max {h_max:.2f} m"
             + (f", after {h_after:.2f} (clean {c_after:.2f})" if case.after else ""))
    return Outcome(case, not problems, observed, error, problems, h_rms, h_after, h_max)


def fly(inp: ReplayInput, case: Case | None, *, offline: bool, speed: float, seed: int, work: Path) -> ReplayResult:
    """One run of ``inp`` with the case's faults (None: clean), online through a spawned service or offline."""
    from sitl.faults import FaultPlan
    from sitl.offline import run_offline
    from sitl.replay import free_udp_port, run_online, spawn_service, stop_service

    plan = FaultPlan.parse(list(case.specs) if case else [], seed=seed)
    finp = plan.apply_input(inp)
    if offline and not plan.needs_transport:
        return run_offline(finp, faults=plan)
    port = free_udp_port()
    rec = work / f"rec-{time.monotonic_ns()}"
    rec.mkdir(parents=True)
    proc = spawn_service(port, rec, inp=finp)
    try:
        res = asyncio.run(run_online(finp, "127.0.0.1", port, speed=speed, progress=False, faults=plan,
                                     tail_s=0.5))
    finally:
        code = stop_service(proc)
    res.service_exit = code
    return res


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--speed", type=float, default=4.0, help="replay speed-up for the online runs (default 4)")
    parser.add_argument("--offline", action="store_true",
                        help="run the non-transport faults through the in-process core (faster)")
    parser.add_argument("--only", default="", help="comma-separated substrings of the case names to run")
    parser.add_argument("--seconds", type=float, default=40.0, help="flight length (default 40 s)")
    parser.add_argument("--seed", type=int, default=2, help="simulation and fault seed")


def table(outcomes: list[Outcome]) -> str:
    lines = ["| fault | injected | expected | observed | error vs clean run (m) | verdict |",
             "|---|---|---|---|---|---|"]
    for o in outcomes:
        verdict = "ok" if o.ok else "FAIL: " + "; ".join(o.problems)
        lines.append(f"| {o.case.name} | `{' '.join(o.case.specs)}` | {o.case.expected} | {o.observed} | {o.error} "
                     f"| {verdict} |")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from sitl.replay_source import from_scenario

    if not (args.speed > 0 and args.seconds >= 24):
        print("sitl bench faults: --speed > 0 and --seconds >= 24 needed", file=sys.stderr)
        return 2
    work = Path(tempfile.mkdtemp(prefix="bench-faults-"))
    path = work / "fault-cruise.toml"
    path.write_text(scenario_text(args.seconds))
    inp = from_scenario(str(path), seed=args.seed)
    wanted = [c for c in CASES if not args.only or any(w.strip() in c.name for w in args.only.split(","))]
    t = time.monotonic()
    clean_on = fly(inp, None, offline=False, speed=args.speed, seed=args.seed, work=work)
    clean_off = fly(inp, None, offline=True, speed=args.speed, seed=args.seed, work=work) if args.offline else None
    print(f"clean run: {clean_on.score.n_estimates} estimates, H rms {clean_on.score.normal_h_rms_m:.2f} m "
          f"({time.monotonic() - t:.0f} s)", file=sys.stderr, flush=True)
    outcomes = []
    for c in wanted:
        t = time.monotonic()
        offline = args.offline and not c.link
        res = fly(inp, c, offline=offline, speed=args.speed, seed=args.seed, work=work)
        o = evaluate(c, res, clean_off if offline and clean_off is not None else clean_on)
        o.wall_s = time.monotonic() - t
        outcomes.append(o)
        print(f"{c.name}: {'ok' if o.ok else 'FAIL ' + '; '.join(o.problems)} ({o.wall_s:.0f} s)", file=sys.stderr,
              flush=True)
    mode = "offline core for the non-link faults" if args.offline else f"spawned service, UDP, {args.speed:g}x"
    print(f"\n## sitl bench faults: {args.seconds:g} s cruise, fault at {FAULT_S:g} s ({mode})\n")
    print(table(outcomes))
    n_ok = sum(o.ok for o in outcomes)
    print(f"\n{n_ok}/{len(outcomes)} faults behave as expected")
    return 0 if n_ok == len(outcomes) else 1


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="sitl bench faults", description=__doc__.split("\n")[0])
    add_arguments(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
