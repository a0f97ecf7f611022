"""Scoring of a replay: outage errors, normal-period error, re-convergence, rate, gaps, latency.

Everything here works on arrays of what the service sent back, stamped in the autopilot's time
base, against the replay's reference (see ``sitl.replay_source``).
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from estimator.types import FloatArray
from sitl.replay_source import ReplayInput

# The one time axis of the replay's outputs: outage windows, estimate stamps, the figure, the live view.
SENSOR_CLOCK = "sensor clock (the autopilot's time base: t_us / 1e6; a log's own clock; a scenario's flight time "\
    "+ its start_time_s)"


@dataclass(slots=True)
class Estimates:
    """The service's estimates in arrival order (VISION_POSITION_ESTIMATE / ODOMETRY positions)."""

    t_us: np.ndarray  # int64 (N,), autopilot time of the IMU sample each belongs to
    pos_ned_m: FloatArray  # (N, 3)
    pos_sigma_m: FloatArray  # (N,) sqrt of the trace of the position covariance (NaN if none)
    reset_counter: np.ndarray  # (N,)
    rx_wall_s: FloatArray  # (N,) receive time on the replay's monotonic clock
    vel_t_us: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    vel_ned_mps: FloatArray = field(default_factory=lambda: np.zeros((0, 3)))
    pos_var_ne_m2: FloatArray = field(default_factory=lambda: np.zeros((0, 2)))  # (N, 2) sent north/east variance

    @classmethod
    def empty(cls) -> Estimates:
        return cls(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0), np.zeros(0, np.int64), np.zeros(0))


@dataclass(slots=True)
class OutageScore:
    start_s: float
    duration_s: float
    h_rms_m: float
    h_max_m: float
    h_end_m: float
    v_rms_m: float
    v_max_m: float
    v_end_m: float
    max_gap_s: float
    reconverge_s: float  # time after the window until the horizontal error is back under the threshold
    # the sent covariance against the truth (simulator only): horizontal NEES e_n^2/var_n + e_e^2/var_e
    # (2 dof: median 1.39 when honest), and the share of estimates above its 99 % point (9.21): how often the
    # autopilot was told a confidence the error broke
    h_nees_median: float = math.nan
    h_overconfident_share: float = math.nan


@dataclass(slots=True)
class Score:
    source: str
    reference: str
    n_estimates: int
    output_rate_hz: float
    max_gap_s: float
    normal_h_rms_m: float
    normal_v_rms_m: float
    outages: list[OutageScore]
    latency_p50_ms: float
    latency_p99_ms: float
    reset_counter_changes: int
    nonfinite: int
    out_of_time_base: int
    statustext: list[str]
    extra: dict[str, Any] = field(default_factory=dict)
    clock: str = SENSOR_CLOCK  # the time axis of every time in the score (outage start_s, gaps)

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=2, default=float, allow_nan=True)


def _rms(x: FloatArray) -> float:
    x = x[np.isfinite(x)]
    return float(np.sqrt(np.mean(x**2))) if x.size else math.nan


def _nanmax(x: FloatArray) -> float:
    x = x[np.isfinite(x)]
    return float(np.max(x)) if x.size else math.nan


NEES_H_99 = 9.21  # chi-square 2 dof, 99 %


def _nees_h(inp: ReplayInput, est: Estimates) -> FloatArray | None:
    """Horizontal NEES of each estimate against the truth with the covariance it was sent with; None unless
    the reference is the simulator's truth and the covariances were received."""
    if inp.reference.kind != "truth" or len(est.pos_var_ne_m2) != len(est.t_us) or not len(est.t_us):
        return None
    d = est.pos_ned_m[:, :2] - inp.reference.pos_at(est.t_us)[:, :2]
    var = est.pos_var_ne_m2
    with np.errstate(divide="ignore", invalid="ignore"):
        out: FloatArray = np.where((var > 0).all(axis=1), (d**2 / var).sum(axis=1), np.nan)
    return out


def _median(x: FloatArray) -> float:
    x = x[np.isfinite(x)]
    return float(np.median(x)) if x.size else math.nan


def _share_above(x: FloatArray, limit: float) -> float:
    x = x[np.isfinite(x)]
    return float(np.mean(x > limit)) if x.size else math.nan


def errors(inp: ReplayInput, est: Estimates) -> tuple[FloatArray, FloatArray]:
    """Horizontal and vertical error of each estimate against the reference (NaN where none)."""
    ref = inp.reference.pos_at(est.t_us)
    d = est.pos_ned_m - ref
    return np.hypot(d[:, 0], d[:, 1]), np.abs(d[:, 2])


def score(
    inp: ReplayInput,
    est: Estimates,
    *,
    latencies_s: FloatArray | None = None,
    statustext: list[str] | None = None,
    reconverge_threshold_m: float | None = None,
) -> Score:
    t = est.t_us
    n = len(t)
    finite = np.all(np.isfinite(est.pos_ned_m), axis=1) if n else np.zeros(0, bool)
    t0, t1 = inp.span_us
    out_of_base = int(np.sum((t < t0) | (t > t1))) if n else 0
    eh, ev = errors(inp, est) if n else (np.zeros(0), np.zeros(0))
    nees = _nees_h(inp, est)
    in_any = np.zeros(n, dtype=bool)
    for a, b in inp.outages:
        in_any |= (t >= a) & (t < b)
    # normal periods: outside outages and outside the 20 s after each (re-convergence)
    after = np.zeros(n, dtype=bool)
    for _a, b in inp.outages:
        after |= (t >= b) & (t < b + 20_000_000)
    normal = ~in_any & ~after
    normal_h = _rms(eh[normal]) if n else math.nan
    thr = reconverge_threshold_m or max(1.0, 3.0 * (normal_h if math.isfinite(normal_h) else 0.3))
    gaps = np.diff(t) / 1e6 if n > 1 else np.zeros(0)
    outages: list[OutageScore] = []
    for a, b in inp.outages:
        m = (t >= a) & (t < b)
        inside_t = t[m]
        gap = float(np.max(np.diff(np.concatenate([[a], inside_t, [b]])))) / 1e6 if n else (b - a) / 1e6
        post = (t >= b) & (t < b + 60_000_000)
        rec = math.nan
        if np.any(post):
            ok = eh[post] < thr
            # first time after which it stays under the threshold for 2 s
            tp = t[post]
            for i in range(len(tp)):
                if ok[i] and np.all(ok[i : i + int(np.searchsorted(tp, tp[i] + 2_000_000) - i)]):
                    rec = (tp[i] - b) / 1e6
                    break
        end_idx = np.nonzero(m)[0]
        outages.append(
            OutageScore(
                start_s=a / 1e6,
                duration_s=(b - a) / 1e6,
                h_rms_m=_rms(eh[m]),
                h_max_m=_nanmax(eh[m]),
                h_end_m=float(eh[end_idx[-1]]) if end_idx.size else math.nan,
                v_rms_m=_rms(ev[m]),
                v_max_m=_nanmax(ev[m]),
                v_end_m=float(ev[end_idx[-1]]) if end_idx.size else math.nan,
                max_gap_s=gap,
                reconverge_s=rec,
                h_nees_median=_median(nees[m]) if nees is not None else math.nan,
                h_overconfident_share=_share_above(nees[m], NEES_H_99) if nees is not None else math.nan,
            )
        )
    span_s = (t[-1] - t[0]) / 1e6 if n > 1 else math.nan
    lat = latencies_s if latencies_s is not None and len(latencies_s) else np.array([math.nan])
    return Score(
        source=inp.name,
        reference=inp.reference.kind,
        n_estimates=n,
        output_rate_hz=(n - 1) / span_s if n > 1 and span_s > 0 else 0.0,
        max_gap_s=float(np.max(gaps)) if gaps.size else math.nan,
        normal_h_rms_m=normal_h,
        normal_v_rms_m=_rms(ev[normal]) if n else math.nan,
        outages=outages,
        latency_p50_ms=float(np.nanpercentile(lat, 50) * 1e3) if np.any(np.isfinite(lat)) else math.nan,
        latency_p99_ms=float(np.nanpercentile(lat, 99) * 1e3) if np.any(np.isfinite(lat)) else math.nan,
        reset_counter_changes=int(np.sum(np.diff(est.reset_counter) != 0)) if n > 1 else 0,
        nonfinite=int(np.sum(~finite)),
        out_of_time_base=out_of_base,
        statustext=list(statustext or []),
    )


def table(s: Score) -> str:
    """The score as a Markdown table (one row per outage, then the run's figures)."""
    lines = [
        f"Replay of `{s.source}` (reference: {s.reference}); times on the {s.clock}",
        "",
        "| outage | start s (sensor clock) | dur s | H rms m | H max m | H end m | V rms m | V max m | V end m "
        "| max gap s | reconverge s |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for i, o in enumerate(s.outages, 1):
        lines.append(
            f"| {i} | {o.start_s:.1f} | {o.duration_s:.1f} | {o.h_rms_m:.2f} | {o.h_max_m:.2f} | {o.h_end_m:.2f} "
            f"| {o.v_rms_m:.2f} | {o.v_max_m:.2f} | {o.v_end_m:.2f} | {o.max_gap_s:.3f} | {o.reconverge_s:.1f} |"
        )
    lines += [
        "",
        "| figure | value |",
        "|---|---|",
        f"| estimates received | {s.n_estimates} |",
        f"| output rate (sensor time) | {s.output_rate_hz:.1f} Hz |",
        f"| largest output gap | {s.max_gap_s:.3f} s |",
        f"| normal-period error H / V rms | {s.normal_h_rms_m:.2f} / {s.normal_v_rms_m:.2f} m |",
        _nis_row(s),
        _nees_row(s),
        _latency_row(s),
        f"| reset_counter changes | {s.reset_counter_changes} |",
        f"| non-finite estimates | {s.nonfinite} |",
        f"| estimates outside the autopilot time base | {s.out_of_time_base} |",
        f"| STATUSTEXT seen | {len(s.statustext)} |",
    ]
    for text in s.statustext[:20]:
        lines.append(f"|  | {text} |")
    return "\n".join(lines)


def _nees_row(s: Score) -> str:
    name = "| sent covariance vs truth in each outage: horizontal NEES median / share above its 99 % point |"
    vals = [(o.h_nees_median, o.h_overconfident_share) for o in s.outages]
    if not vals or not any(math.isfinite(m) for m, _ in vals):
        return f"{name} simulator only (needs the truth and the covariance sent) |"
    return name + " " + "; ".join(f"{m:.2f} / {100 * f:.0f} %" for m, f in vals) + " (honest: 1.39 / 1 %) |"


def _nis_row(s: Score) -> str:
    name = ("| NIS median GNSS velocity / position / attitude / barometer (filter's normal set; consistent "
            "~1.4 / 2.4 / 2.4 / 0.45) |")
    nis = s.extra.get("nis_median")
    if not isinstance(nis, dict):
        return f"{name} offline only (the service's NIS_VEL / NIS_POS diagnostics carry it live) |"

    def f(ch: str) -> str:
        v = nis.get(ch, math.nan)
        return "-" if not (isinstance(v, float) and math.isfinite(v)) else f"{v:.2f}"

    return f"{name} {f('gnss_vel')} / {f('gnss_pos')} / {f('attitude')} / {f('baro')} |"


def _latency_row(s: Score) -> str:
    name = "| input-to-output latency p50 / p99 (wall clock) |"
    if math.isfinite(s.latency_p50_ms):
        return f"{name} {s.latency_p50_ms:.2f} / {s.latency_p99_ms:.2f} ms |"
    if s.extra.get("mode") == "offline":
        return f"{name} not measured: an offline replay has no wall clock (use --spawn) |"
    return f"{name} not measured |"


def write_csv(path: Path, inp: ReplayInput, est: Estimates) -> None:
    eh, ev = errors(inp, est) if len(est.t_us) else (np.zeros(0), np.zeros(0))
    ref = inp.reference.pos_at(est.t_us) if len(est.t_us) else np.zeros((0, 3))
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(
            ["t_us", "n_m", "e_m", "d_m", "sigma_m", "reset_counter", "ref_n_m", "ref_e_m", "ref_d_m", "err_h_m",
             "err_v_m", "in_outage"]
        )
        for i in range(len(est.t_us)):
            t = int(est.t_us[i])
            out = any(a <= t < b for a, b in inp.outages)
            w.writerow(
                [t, *(f"{v:.4f}" for v in est.pos_ned_m[i]), f"{est.pos_sigma_m[i]:.4f}", int(est.reset_counter[i]),
                 *(f"{v:.4f}" for v in ref[i]), f"{eh[i]:.4f}", f"{ev[i]:.4f}", int(out)]
            )


def figure(path: Path, inp: ReplayInput, est: Estimates, title: str = "") -> Path:
    """Fig. 11 style: N, E, D of the estimate, the reference and the GNSS input, outages shaded."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t0 = 0  # absolute seconds on the autopilot/log clock, so --outage START reads off the axis
    fig, axes = plt.subplots(4, 1, figsize=(10, 10), sharex=True)
    labels = ["north (m)", "east (m)", "down (m)"]
    rt = (inp.reference.t_us - t0) / 1e6
    et = (est.t_us - t0) / 1e6
    gi = inp.gnss_input_ned_m
    for k, ax in enumerate(axes[:3]):
        ax.plot(rt, inp.reference.pos_ned_m[:, k], "k-", lw=1.0, label=f"reference ({inp.reference.kind})")
        if len(gi):
            ax.plot((gi[:, 0] - t0) / 1e6, gi[:, k + 1], ".", color="tab:orange", ms=2, label="GNSS input")
        ax.plot(et, est.pos_ned_m[:, k], "-", color="tab:blue", lw=1.0, label="companion estimate")
        ax.set_ylabel(labels[k])
    eh, _ = errors(inp, est) if len(est.t_us) else (np.zeros(0), np.zeros(0))
    axes[3].plot(et, eh, color="tab:red", lw=1.0, label="horizontal error")
    if len(est.pos_sigma_m):
        axes[3].plot(et, 3 * est.pos_sigma_m, "--", color="tab:gray", lw=0.8, label="3 sigma (reported)")
    axes[3].set_ylabel("error (m)")
    axes[3].set_xlabel("time (s, sensor clock: the autopilot's time base)")
    for ax in axes:
        for a, b in inp.outages:
            ax.axvspan((a - t0) / 1e6, (b - t0) / 1e6, color="0.85", zorder=0)
        ax.grid(True, lw=0.3)
    axes[0].legend(loc="best", fontsize=8)
    axes[3].legend(loc="best", fontsize=8)
    fig.suptitle(title or f"{inp.name}: estimate vs reference, GNSS outage shaded")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
