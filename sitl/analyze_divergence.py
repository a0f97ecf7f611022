"""``sitl analyze divergence``: Lau et al. Fig. 5 and 6 — what integrating a static IMU does.

Three kinds of acceleration are integrated twice with the time-step (Euler) integration of section
II-C, eq. (7): (a) a static stretch of a real recording, (b) a simulated random walk, (c) simulated
white noise. The real data are cut into consecutive series of ``--length`` seconds, each axis of each
piece one series (log171's still stretch, 28.5-72.5 s at 50 Hz, gives 4 x 3 = 12 series of 10 s).

Mean removal (``--remove-mean``): a static accelerometer reads gravity plus biases, so something must be
subtracted before integrating. The default, ``first``, subtracts each series' mean over its first
``--level-s`` seconds (2 s) — what an initial levelling/bias calibration does; the drift that remains
is what the filter must model. ``all`` subtracts the whole-series mean (the velocity then returns to
zero at the end, an optimistic hindsight), ``none`` subtracts nothing (only sensible on simulated data).
The simulated series get the same treatment.

Matching magnitude: the white noise has the standard deviation of the real series after mean removal
(pooled over series); the random walk's step is chosen so that its RMS over a series equals the same
value (RMS^2 of a walk of n steps of sigma_w is sigma_w^2 (n + 1) / 2).

Growth laws (mean removal ``none``): the position spread of double-integrated white noise grows as
T^1.5 and that of a random-walk acceleration as T^2.5; a constant bias gives T^2 (eq. (7)).
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from companion.logsource import flightlog_dir

FloatArray = npt.NDArray[np.float64]

DEFAULT_LOG = flightlog_dir() / "ardupilot-copter-quad-ac33dev-2015-log171.bin"


def integrate(acc: FloatArray, dt_s: float) -> tuple[FloatArray, FloatArray]:
    """Velocity and position of each series (rows) by Euler time steps, both starting at zero."""
    vel = np.cumsum(acc, axis=-1) * dt_s  # Lau et al. eq. (7), inner integral
    pos = np.cumsum(vel, axis=-1) * dt_s  # eq. (7), outer integral
    return vel, pos


def remove_mean(acc: FloatArray, how: str, first_n: int) -> FloatArray:
    if how == "none":
        return acc.copy()
    if how == "all":
        out: FloatArray = acc - acc.mean(axis=-1, keepdims=True)
        return out
    if how == "first":
        out = acc - acc[..., : max(first_n, 1)].mean(axis=-1, keepdims=True)
        return out
    raise ValueError(f"--remove-mean {how!r}: use first, all or none")


def simulate_white(series: int, n: int, sigma: float, rng: np.random.Generator) -> FloatArray:
    out: FloatArray = rng.standard_normal((series, n)) * sigma
    return out


def simulate_random_walk(series: int, n: int, sigma_rms: float, rng: np.random.Generator) -> FloatArray:
    """A random walk from zero whose RMS over the n samples is ``sigma_rms`` (in expectation)."""
    step = sigma_rms * math.sqrt(2.0 / (n + 1))
    out: FloatArray = np.cumsum(rng.standard_normal((series, n)) * step, axis=-1)
    return out


def growth_exponent(pos: FloatArray, t_s: FloatArray, t_from_s: float) -> float:
    """Slope of log(RMS over series of the position) against log(t), for t >= t_from_s."""
    rms = np.sqrt(np.mean(pos**2, axis=0))
    sel = (t_s >= t_from_s) & (rms > 0)
    if sel.sum() < 3:
        return math.nan
    return float(np.polyfit(np.log(t_s[sel]), np.log(rms[sel]), 1)[0])


@dataclass(frozen=True)
class Divergence:
    name: str
    t_s: FloatArray  # (n,)
    acc: FloatArray  # (S, n) after mean removal
    vel: FloatArray
    pos: FloatArray
    axes: list[str]  # axis label of each series

    def final_rms(self) -> tuple[float, float]:
        return float(np.sqrt(np.mean(self.vel[:, -1] ** 2))), float(np.sqrt(np.mean(self.pos[:, -1] ** 2)))


def real_series(
    t_us: npt.NDArray[np.int64], acc_body_mps2: FloatArray, length_s: float
) -> tuple[FloatArray, list[str], float]:
    """Cut (N, 3) accelerations into consecutive pieces of ``length_s``: rows = pieces x axes."""
    dt_s = float(np.mean(np.diff(t_us))) * 1e-6
    n = int(round(length_s / dt_s))
    pieces = len(t_us) // n if n > 0 else 0
    if pieces < 1:
        raise ValueError(f"the window holds {len(t_us) * dt_s:.1f} s: shorter than one series of {length_s:g} s")
    rows, labels = [], []
    for p in range(pieces):
        for axis, name in enumerate("xyz"):
            rows.append(acc_body_mps2[p * n : (p + 1) * n, axis])
            labels.append(name)
    return np.asarray(rows), labels, dt_s


def analyse(
    acc_rows: FloatArray, axes: list[str], dt_s: float, *, how: str, level_s: float, sim_series: int, seed: int
) -> list[Divergence]:
    rng = np.random.default_rng(seed)
    n = acc_rows.shape[1]
    first_n = int(round(level_s / dt_s))
    real = remove_mean(acc_rows, how, first_n)
    sigma = float(np.sqrt(np.mean((real - real.mean(axis=-1, keepdims=True)) ** 2)))
    t = np.arange(1, n + 1) * dt_s
    out = []
    sims = {
        "random walk": remove_mean(simulate_random_walk(sim_series, n, sigma, rng), how, first_n),
        "white noise": remove_mean(simulate_white(sim_series, n, sigma, rng), how, first_n),
    }
    for name, a, labels in (("static recording", real, axes), *((k, v, ["sim"] * sim_series) for k, v in sims.items())):
        vel, pos = integrate(a, dt_s)
        out.append(Divergence(name, t, a, vel, pos, labels))
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "input", nargs="?", help=f"static recording (any log read_log reads; default {DEFAULT_LOG.name})"
    )
    parser.add_argument("--window", metavar="START:END", help="seconds on the log's clock (default: known static)")
    parser.add_argument("--length", type=float, default=10.0, help="seconds per series (default 10)")
    parser.add_argument("--remove-mean", choices=("first", "all", "none"), default="first",
                        help="subtract the mean of each series' first --level-s s (default), all, or none")  # fmt: skip
    parser.add_argument("--level-s", type=float, default=2.0, help="seconds averaged by --remove-mean first")
    parser.add_argument("--sim-series", type=int, default=10, help="simulated series per process (default 10)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--plot", metavar="FILE.png", help="write Fig. 5/6: velocity and position, three kinds")


def run(args: argparse.Namespace) -> int:
    from companion.allan_cli import longest_gap_free, parse_window
    from companion.logsource import LogError, read_log

    path = Path(args.input) if args.input else DEFAULT_LOG
    try:
        log = read_log(path)
        window = parse_window(args.window) if args.window else log.static_window_us
    except (LogError, ValueError) as exc:
        print(f"sitl analyze divergence: {exc}", file=sys.stderr)
        return 2
    t_us, acc, _gyro = log.imu_arrays(window)
    sl, _rate, _gaps = longest_gap_free(t_us)
    t_us, acc = t_us[sl], acc[sl]
    if len(t_us) < 10 or not np.isfinite(acc).all():
        print("sitl analyze divergence: no usable accelerometer samples in the window", file=sys.stderr)
        return 2
    try:
        rows, labels, dt_s = real_series(t_us, acc, args.length)
        results = analyse(rows, labels, dt_s, how=args.remove_mean, level_s=args.level_s,
                          sim_series=args.sim_series, seed=args.seed)  # fmt: skip
    except ValueError as exc:
        print(f"sitl analyze divergence: {exc}", file=sys.stderr)
        return 2
    where = f"{t_us[0] / 1e6:.2f}-{t_us[-1] / 1e6:.2f} s" + ("" if window else " (whole file)")
    print(f"{log.path.name}: {where}, {rows.shape[0]} series of {args.length:g} s "
          f"({rows.shape[0] // 3} pieces x 3 axes) at {1 / dt_s:.1f} Hz; mean removed: {args.remove_mean}"
          + (f" (first {args.level_s:g} s of each series)" if args.remove_mean == "first" else ""))  # fmt: skip
    sigma = float(np.std(results[0].acc - results[0].acc.mean(axis=-1, keepdims=True)))
    print(f"matched magnitude: sigma = {sigma:.4g} m/s^2 (white noise std; random walk RMS over a series)")
    print(f"{'acceleration':>17} {'RMS v(T) m/s':>13} {'RMS p(T) m':>11} {'p growth exp.':>14}")
    for r in results:
        v, p = r.final_rms()
        expo = growth_exponent(r.pos, r.t_s, 0.2 * r.t_s[-1])
        print(f"{r.name:>17} {v:13.4g} {p:11.4g} {expo:14.2f}")
    print("growth exponent: slope of log RMS position vs log t over the last 80 % of T "
          "(theory without mean removal: white noise 1.5, constant bias 2, random walk 2.5)")  # fmt: skip
    if args.plot:
        plot(results, args.plot, title=f"{log.path.name} {where}, mean removed: {args.remove_mean}")
        print(f"plot written to {args.plot}")
    return 0


def plot(results: list[Divergence], path: str, *, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    fig, axes = plt.subplots(2, 3, figsize=(13, 7), sharex=True)
    colours = {"x": "tab:blue", "y": "tab:orange", "z": "tab:green", "sim": "tab:gray"}
    for col, r in enumerate(results):
        for row, (data, unit) in enumerate(((r.vel, "velocity (m/s)"), (r.pos, "position (m)"))):
            ax = axes[row, col]
            for k in range(data.shape[0]):
                ax.plot(r.t_s, data[k], lw=0.8, color=colours.get(r.axes[k], "tab:gray"))
            ax.set_title(f"Fig. {5 + row} ({'abc'[col]}) {r.name}", fontsize=9)
            ax.set_ylabel(unit)
            ax.grid(True, alpha=0.3)
            if row == 1:
                ax.set_xlabel("time (s)")
    axes[0, 0].legend(
        handles=[Line2D([], [], color=c, label=f"axis {a}") for a, c in colours.items() if a != "sim"], fontsize=7
    )
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
