"""``companion allan INPUT``: Allan-variance analysis of a static IMU recording (Lau et al. Fig. 4).

INPUT is anything :func:`companion.logsource.read_log` reads. The recording must be static (vehicle
still on the ground, engine off or on as in flight, as you want the filter tuned). Without
``--window`` the log's known static stretch is used when there is one (log171: 11.46-70 s), else the
whole file. Gaps in the samples break the Allan estimator's equal spacing, so the longest gap-free
stretch of the window is analysed (said so on stderr).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from typing import Any

import numpy as np

from companion.logsource import IntArray
from estimator.types import FloatArray

_GAP_FACTOR = 2.5  # an interval above 2.5 x the median is a hole; shorter irregularity is jitter
# K bound when the walk is invisible: a walk of density K reaches the flat level (0.664 B)^2 at tau when
# K^2 tau / 3 = (0.664 B)^2, so K <= 0.664 B sqrt(3 / tau_min) keeps it below the curve at its minimum.
BIAS_TO_WALK = 0.664 * math.sqrt(3.0)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("input", help="static recording: .bin, .tlog, .ulg, PX4 CSV folder or IMU CSV")
    parser.add_argument("--channels", default="acc,gyro", help="acc, gyro or acc,gyro (default both)")
    parser.add_argument("--json", action="store_true", help="print the curves and coefficients as JSON (SI)")
    parser.add_argument("--plot", metavar="FILE.png", help="write the log-log plot with error bars and fits")
    parser.add_argument("--config-snippet", action="store_true", help="print the filter's noise settings as TOML")
    parser.add_argument("--window", metavar="START:END", help="seconds on the log's clock (default: known static)")
    parser.add_argument("--per-decade", type=int, default=10, help="cluster times per decade (default 10)")


def parse_window(text: str) -> tuple[int, int]:
    start, sep, end = text.partition(":")
    try:
        a = float(start) if start.strip() else -math.inf
        b = float(end) if end.strip() else math.inf
    except ValueError:
        raise ValueError(f"--window {text!r}: expected START:END in seconds") from None
    if not sep or not a < b:
        raise ValueError(f"--window {text!r}: expected START:END with START < END")
    lo = -(2**62) if math.isinf(a) else round(a * 1e6)
    hi = 2**62 if math.isinf(b) else round(b * 1e6)
    return lo, hi


def window_vs_data(window_us: tuple[int, int], imu_t_us: IntArray) -> tuple[bool, str] | None:
    """None when ``--window`` lies within the IMU data; else (fatal, message with the log's IMU span):
    fatal when no sample is in it, a warning when it is clamped to the data."""
    if not len(imu_t_us):
        return True, "the log has no IMU samples"
    t0, t1 = int(imu_t_us[0]), int(imu_t_us[-1])
    lo, hi = window_us
    shown = f"{_secs(lo)}:{_secs(hi)}"
    span = f"the IMU data of this log spans {t0 / 1e6:.2f}-{t1 / 1e6:.2f} s on the log clock"
    if hi <= t0 or lo > t1:
        return True, f"--window {shown} holds no IMU sample: {span}"
    if (lo < t0 and abs(lo) < 2**62) or (t1 < hi < 2**62):  # an open end (START: or :END) is no mistake
        a, b = max(lo, t0), min(hi, t1)
        return False, f"--window {shown} reaches past the data ({span}): analysing {a / 1e6:.2f}-{b / 1e6:.2f} s"
    return None


def _secs(t_us: int) -> str:
    return "" if abs(t_us) >= 2**62 else f"{t_us / 1e6:g}"


def longest_gap_free(t_us: IntArray) -> tuple[slice, float, int]:
    """(slice of the longest evenly sampled stretch, rate in Hz, number of gaps found)."""
    if len(t_us) < 3:
        return slice(0, len(t_us)), math.nan, 0
    dt = np.diff(t_us)
    med = float(np.median(dt))
    if med <= 0:
        return slice(0, len(t_us)), math.nan, 0
    gaps = np.flatnonzero((dt > _GAP_FACTOR * med) | (dt <= 0))
    bounds = np.concatenate([[0], gaps + 1, [len(t_us)]])
    lengths = np.diff(bounds)
    i = int(np.argmax(lengths))
    sl = slice(int(bounds[i]), int(bounds[i + 1]))
    seg = t_us[sl]
    rate = (len(seg) - 1) / ((seg[-1] - seg[0]) * 1e-6) if len(seg) > 1 else math.nan
    return sl, float(rate), len(gaps)


# What the snippet fills, found in companion/config.py's schema by section, unit and sensor word (the
# key names are the service engineer's); the fallback name is used, commented, when no key matches.
_SETTINGS = (
    # (sensor prefix, coefficient, unit of the config key, fallback key name)
    ("acc", "N", "m/s^2/sqrt(Hz)", "acc_noise_density_mps2_per_rthz"),
    ("acc", "K", "m/s^3/sqrt(Hz)", "acc_bias_rw_mps3_per_rthz"),
    ("gyro", "N", "rad/s/sqrt(Hz)", "gyro_noise_density_radps_per_rthz"),
    ("gyro", "K", "rad/s^2/sqrt(Hz)", "gyro_bias_rw_radps2_per_rthz"),
)


def _config_key_for(keys: dict[str, Any], prefix: str, unit: str) -> str | None:
    word = "acc" if prefix == "acc" else "gyr"
    for key in keys.values():
        if key.section == "filter" and key.unit.replace(" ", "") == unit and word in key.name:
            return str(key.name)
    return None


# a still IMU: log171 on the ground shows 0.0005 rad/s and 0.01 m/s^2; handling it shows 0.03-0.3 rad/s
STILL_GYRO_STD_RADPS = 0.01
# chi-square per degree of freedom above which a fit is reported as poor (synthetic white noise plus
# random walk gives 0.1-0.3; log171's still gyros 5-10; a vibration line or motion gives hundreds)
POOR_FIT_CHI2 = 20.0
STILL_ACC_NORM_STD_MPS2 = 0.1


def static_warnings(acc: FloatArray, gyro: FloatArray) -> list[str]:
    """Reasons to think the recording is not static (the Allan analysis would measure motion)."""
    out = []
    if np.isfinite(gyro).all() and len(gyro) > 1:
        g = float(np.max(np.std(gyro, axis=0)))
        if g > STILL_GYRO_STD_RADPS:
            out.append(
                f"gyro std {g:.3g} rad/s > {STILL_GYRO_STD_RADPS} rad/s: the vehicle seems to move; use --window"
            )
    if np.isfinite(acc).all() and len(acc) > 1:
        a = float(np.std(np.linalg.norm(acc, axis=1)))
        if a > STILL_ACC_NORM_STD_MPS2:
            out.append(
                f"specific-force norm std {a:.3g} m/s^2 > {STILL_ACC_NORM_STD_MPS2}: not static (or strong vibration)"
            )
    return out


def config_snippet(results: list[Any], rate_hz: float) -> str:
    """TOML of the filter's noise settings (the worst axis of each sensor), checked by companion.config."""
    import tomllib

    keys: dict[str, Any] = {}
    flatten: Any = None
    try:
        from companion import config as service_config

        keys, flatten = dict(service_config.KEYS), service_config.flatten
    except ImportError:  # pragma: no cover - the config module is part of the project
        pass

    lines = [
        f"# from `companion allan` on a static recording at {rate_hz:.1f} Hz (worst axis of each sensor)",
        "# N: white-noise density (Allan slope -1/2 at tau = 1 s); K: bias random-walk density (+1/2 at 3 s)",
        "[filter]",
    ]
    for prefix, coef, unit, fallback in _SETTINGS:
        fits = [r.fit for r in results if r.name.startswith(prefix)]
        if not fits:
            continue
        value = max(getattr(f, coef) for f in fits)
        resolved = all(f.resolved(coef) for f in fits)
        note = "fitted" if resolved else "not resolved on every axis"
        if coef == "K" and not resolved:
            # the walk is not visible in this recording: bound it by the curve's minimum (BIAS_TO_WALK)
            bound = max(f.B_from_min * BIAS_TO_WALK / math.sqrt(max(f.tau_min_s, 1.0 / rate_hz)) for f in fits)
            note = f"not resolved (fit {value:.3g}); upper bound from the curve's minimum"
            value = max(value, bound)
        elif not resolved:
            note += ": check that the recording is static"
        name = _config_key_for(keys, prefix, unit)
        line = f"{name or fallback} = {value:.6g}"
        if name is None or flatten is None:
            lines.append(f"# {line}  # {unit}; {note} (no such key in companion/config.py yet)")
            continue
        try:
            flatten(tomllib.loads(f"[filter]\n{line}\n"))
        except Exception as exc:  # out of the key's bounds: shown commented, with the reason
            lines.append(f"# {line}  # {unit}; {note}; rejected by companion/config.py: {exc}")
            continue
        lines.append(f"{line}  # {unit}; {note}")
    return "\n".join(lines) + "\n"


def run(args: argparse.Namespace) -> int:
    from companion.allan import UNITS, AllanError, analyse_channels
    from companion.logsource import LogError, read_log

    wanted = {c.strip() for c in str(args.channels).split(",") if c.strip()}
    if not wanted or not wanted <= {"acc", "gyro"}:
        print(f"--channels {args.channels!r}: use acc, gyro or acc,gyro", file=sys.stderr)
        return 2
    try:
        window = parse_window(args.window) if args.window else None
        log = read_log(args.input)
    except (ValueError, LogError) as exc:
        print(f"companion allan: {exc}", file=sys.stderr)
        return 2
    how = "--window"
    if window is not None:
        problem = window_vs_data(window, log.imu_t_us)
        if problem is not None:
            fatal, text = problem
            print(f"companion allan: {text}" if fatal else f"warning: {text}", file=sys.stderr)
            if fatal:
                return 2
    elif log.static_window_us is not None:
        window, how = log.static_window_us, "the known static window of this log"
    t_us, acc, gyro = log.imu_arrays(window)
    sl, rate_hz, n_gaps = longest_gap_free(t_us)
    t_us, acc, gyro = t_us[sl], acc[sl], gyro[sl]
    if len(t_us) < 16 or not math.isfinite(rate_hz):
        t_all = log.imu_t_us
        span = f"{t_all[0] / 1e6:.2f}-{t_all[-1] / 1e6:.2f} s" if len(t_all) else "none"
        print(f"companion allan: only {len(t_us)} evenly spaced IMU samples in the window (the log's IMU data: "
              f"{span} on the log clock)", file=sys.stderr)
        return 2
    span = f"{t_us[0] / 1e6:.2f}-{t_us[-1] / 1e6:.2f} s"
    note = f"{log.path.name}: {len(t_us)} samples at {rate_hz:.2f} Hz, {span}"
    note += f" ({how})" if window is not None else " (whole file)"
    if n_gaps:
        note += f"; {n_gaps} hole(s) in the window: longest stretch without one used"
    dt_ms = np.diff(t_us) / 1e3
    if dt_ms.max() > 1.2 * np.median(dt_ms):
        note += f"; interval jitter {dt_ms.min():.1f}-{dt_ms.max():.1f} ms, taken as evenly spaced at the mean rate"
    print(note, file=sys.stderr)
    for warning in static_warnings(acc, gyro):
        print(f"warning: {warning}", file=sys.stderr)
    use_acc: FloatArray | None = acc if "acc" in wanted and np.isfinite(acc).all() else None
    use_gyro: FloatArray | None = gyro if "gyro" in wanted and np.isfinite(gyro).all() else None
    if use_acc is None and use_gyro is None:
        print("companion allan: no finite channel to analyse", file=sys.stderr)
        return 2
    try:
        results = analyse_channels(use_acc, use_gyro, rate_hz, per_decade=args.per_decade)
    except AllanError as exc:
        print(f"companion allan: {exc}", file=sys.stderr)
        return 2

    if args.json:
        doc = {
            "channels": {
                r.name: {
                    "tau_s": [float(v) for v in r.curve.tau_s],
                    "adev": [float(v) for v in r.curve.adev],
                    "N": r.fit.N,
                    "B": r.fit.B,
                    "K": r.fit.K,
                }
                for r in results
            }
        }
        print(json.dumps(doc))
    elif not args.config_snippet:
        print(_table(results, UNITS))
    if args.config_snippet:
        print(config_snippet(results, rate_hz), end="")
    if args.plot:
        _plot(results, args.plot, title=note)
        print(f"plot written to {args.plot}", file=sys.stderr)
    return 0


def _table(results: list[Any], units: dict[str, dict[str, str]]) -> str:
    head = (
        f"{'channel':8} {'N (-1/2, at 1 s)':>24} {'B (flat)':>22} {'K (+1/2, at 3 s)':>24} "
        f"{'Q (-1)':>20} {'B=min/0.664':>12} {'tau_min':>8}"
    )
    rows = [head]
    for r in results:
        f = r.fit

        def pm(v: float, s: float, resolved: bool) -> str:
            return f"{v:.3g} ± {s:.2g}{'' if resolved else ' ?'}"

        rows.append(
            f"{r.name:8} {pm(f.N, f.N_sigma, f.resolved('N')):>24} {pm(f.B, f.B_sigma, f.resolved('B')):>22} "
            f"{pm(f.K, f.K_sigma, f.resolved('K')):>24} {pm(f.Q, f.Q_sigma, f.resolved('Q')):>20} "
            f"{f.B_from_min:12.3g} {f.tau_min_s:7.3g}s"
        )
    poor = [f"{r.name} (chi2/dof {r.fit.chi2_per_dof:.0f})" for r in results if r.fit.chi2_per_dof > POOR_FIT_CHI2]
    if poor:
        rows.append(
            "poor fit, the noise model does not describe the curve (vibration line, motion, filtering?): "
            + ", ".join(poor)
        )
    rows.append(
        "units (SI): " + "; ".join(f"{s}: " + ", ".join(f"{k} {v}" for k, v in u.items()) for s, u in units.items())
    )
    rows.append("'?' = not resolved (coefficient below twice its 1-sigma uncertainty); fit over "
                f"tau {results[0].fit.tau_fit_s[0]:.3g}-{results[0].fit.tau_fit_s[1]:.3g} s")  # fmt: skip
    conv = []
    for r in results:
        if r.name.startswith("acc"):
            conv.append(
                f"{r.name}: N = {r.fit.N / 9.80665e-6:.0f} ug/sqrt(Hz), B = {r.fit.B_from_min / 9.80665e-6:.0f} ug"
            )
        else:
            n_dph, b_dph = math.degrees(r.fit.N) * 60, math.degrees(r.fit.B_from_min) * 3600
            conv.append(f"{r.name}: N = {n_dph:.3g} deg/sqrt(h), B = {b_dph:.3g} deg/h")
    rows.append("common units: " + "; ".join(conv))
    return "\n".join(rows)


def _plot(results: list[Any], path: str, *, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = [g for g in ("acc", "gyro") if any(r.name.startswith(g) for r in results)]
    fig, axes = plt.subplots(1, len(groups), figsize=(6.5 * len(groups), 5), squeeze=False)
    colours = {"x": "tab:blue", "y": "tab:orange", "z": "tab:green"}
    for ax, g in zip(axes[0], groups, strict=True):
        for r in (r for r in results if r.name.startswith(g)):
            c = colours[r.name[-1]]
            cu, f = r.curve, r.fit
            yerr = np.vstack([cu.adev - cu.adev_low, cu.adev_high - cu.adev])
            ax.errorbar(cu.tau_s, cu.adev, yerr=yerr, fmt="o", ms=3, color=c, elinewidth=0.7, capsize=1.5,
                        label=f"{r.name}  N={f.N:.2g} B={f.B:.2g} K={f.K:.2g}")  # fmt: skip
            tau = np.logspace(np.log10(cu.tau_s[0]), np.log10(cu.tau_s[-1]), 200)
            ax.loglog(tau, f.adev_model(tau), "-", color=c, lw=1.2)
            terms = f.avar_terms(tau)
            for name, style in (("N", ":"), ("K", "--"), ("B", "-.")):
                if getattr(f, name) > 0:
                    ax.loglog(tau, np.sqrt(terms[name]), style, color=c, lw=0.7, alpha=0.6)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("cluster time tau (s)")
        ax.set_ylabel("Allan deviation (" + ("m/s^2" if g == "acc" else "rad/s") + ")")
        ax.set_title(f"{'accelerometer' if g == 'acc' else 'gyro'}: points ± eps (Fig. 4), fit (solid), "
                     "N ':' K '--' B '-.'", fontsize=8)  # fmt: skip
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
