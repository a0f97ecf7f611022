"""``sitl analyze sensitivity``: the Monte Carlo sensitivity analysis of Lau et al. section II-A (Fig. 3).

Model: the velocity-error equation (3)-(4) under the paper's assumptions (gravity error small, no
Coriolis or transport rate, products of error terms dropped, static states v = 0):

    delta_v_dot = (I + Gamma) C (delta_a_b + a_b) - C a_b  ~=  Gamma C a_b + C delta_a_b     (eq. 4)

with Gamma the skew matrix of the attitude error (roll, pitch, yaw) and a_b the specific force of the
vehicle at rest (C a_b = (0, 0, -g) in NED). Each Monte Carlo draw holds its errors constant over the
horizon T, so eq. (2) integrated twice gives the position error  delta_p = delta_v_dot T^2 / 2.
``--exact`` keeps the products and uses the rotation R_x R_y R_z of eq. (5) instead of I + Gamma.

Inputs (zero-mean Gaussian, as the paper assumes): attitude errors (roll, pitch, yaw) and
accelerometer errors (body x, y, z). Outputs: position error north, east, down. Printed: Pearson
correlation of each output with each input (the "diagonal line" of Fig. 3), and variance-based
first-order Sobol indices S_i (and total indices S_Ti) per input and per input group, from the Saltelli
(2010) estimator S_i = mean(f(B) (f(A_B^i) - f(A))) / Var(Y) and Jansen's S_Ti; the model is nearly
additive, so S_i ~= S_Ti and the first-order indices sum to ~1 (printed as a check).

Default magnitudes: attitude 0.5 deg roll/pitch and 1 deg yaw (1 sigma; the Xsens MTi's static accuracy
that the paper quotes); acceleration 0.5 m/s^2 per axis. The paper gives no number for the latter: 0.5
m/s^2 is our assumption for the vibration-corrupted accelerometer of a two-stroke helicopter (Fig. 5(a));
a quiet bench MEMS accelerometer (~0.02 m/s^2) makes the attitude dominate instead: the cross-over is at
sigma_acc ~= g sigma_tilt (0.086 m/s^2 for 0.5 deg).
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

G_MPS2 = 9.80665
INPUTS = ("roll", "pitch", "yaw", "acc_x", "acc_y", "acc_z")
OUTPUTS = ("north", "east", "down")
GROUPS = {"attitude": (0, 1, 2), "acceleration": (3, 4, 5)}
PAPER_SIGMA_ATT_DEG = (0.5, 0.5, 1.0)
DEFAULT_SIGMA_ACC_MPS2 = (0.5, 0.5, 0.5)


def _rot_x(a: FloatArray) -> FloatArray:
    c, s, o, z = np.cos(a), np.sin(a), np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([o, z, z], -1), np.stack([z, c, -s], -1), np.stack([z, s, c], -1)], -2)


def _rot_y(a: FloatArray) -> FloatArray:
    c, s, o, z = np.cos(a), np.sin(a), np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([c, z, s], -1), np.stack([z, o, z], -1), np.stack([-s, z, c], -1)], -2)


def _rot_z(a: FloatArray) -> FloatArray:
    c, s, o, z = np.cos(a), np.sin(a), np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)


def rot_ned_from_body(attitude_rad: FloatArray) -> FloatArray:
    """C_b^n of Z-Y-X Euler angles (roll, pitch, yaw)."""
    r, p, y = (np.asarray(attitude_rad[i], dtype=np.float64) for i in range(3))
    out: FloatArray = _rot_z(y) @ _rot_y(p) @ _rot_x(r)
    return out


def position_error(
    X: FloatArray, duration_s: float, attitude_rad: FloatArray | None = None, *, exact: bool = False
) -> FloatArray:
    """delta_p (n, 3) NED for inputs X (n, 6) = (roll, pitch, yaw errors in rad, accel errors in m/s^2)."""
    C = rot_ned_from_body(np.zeros(3) if attitude_rad is None else attitude_rad)
    f_ned = np.array([0.0, 0.0, -G_MPS2])  # static: the specific force cancels gravity
    a_body = C.T @ f_ned
    att, dacc = X[:, 0:3], X[:, 3:6]
    if exact:
        # eq. (4) without dropping products, with the rotation of eq. (5)
        R = _rot_x(att[:, 0]) @ _rot_y(att[:, 1]) @ _rot_z(att[:, 2])
        dv_dot = np.einsum("nij,nj->ni", R, (dacc + a_body) @ C.T) - f_ned
    else:
        # Lau et al. eq. (4), products of errors dropped: Gamma C a_b + C delta_a_b
        dv_dot = np.cross(att, f_ned) + dacc @ C.T
    out: FloatArray = 0.5 * dv_dot * duration_s**2  # eq. (2) integrated twice, errors constant over T
    return out


@dataclass(frozen=True)
class Sensitivity:
    samples: int
    X: FloatArray  # the base sample A (n, 6)
    Y: FloatArray  # delta_p of A (n, 3)
    corr: FloatArray  # (3 outputs, 6 inputs) Pearson r
    first_order: FloatArray  # (3, 6) Saltelli S_i
    total: FloatArray  # (3, 6) Jansen S_Ti
    group_first: dict[str, FloatArray]  # group -> (3,) S of the group of inputs
    spread_m: FloatArray  # (3,) std of delta_p


def analyse(
    samples: int,
    sigma_att_rad: FloatArray,
    sigma_acc_mps2: FloatArray,
    duration_s: float,
    *,
    attitude_rad: FloatArray | None = None,
    exact: bool = False,
    seed: int = 0,
) -> Sensitivity:
    """Monte Carlo correlations and Saltelli/Jansen Sobol indices (module docstring)."""
    rng = np.random.default_rng(seed)
    sigma = np.concatenate([np.asarray(sigma_att_rad, float), np.asarray(sigma_acc_mps2, float)])

    def draw() -> FloatArray:
        out: FloatArray = rng.standard_normal((samples, 6)) * sigma
        return out

    A, B = draw(), draw()

    def f(X: FloatArray) -> FloatArray:
        return position_error(X, duration_s, attitude_rad, exact=exact)

    fA, fB = f(A), f(B)
    var = np.var(np.concatenate([fA, fB]), axis=0)
    var_safe = np.where(var > 0, var, np.nan)

    def indices(cols: tuple[int, ...]) -> tuple[FloatArray, FloatArray]:
        ABi = A.copy()
        ABi[:, cols] = B[:, cols]
        fABi = f(ABi)
        s1: FloatArray = np.mean(fB * (fABi - fA), axis=0) / var_safe  # Saltelli et al. (2010), table 2 (b)
        st: FloatArray = 0.5 * np.mean((fA - fABi) ** 2, axis=0) / var_safe  # Jansen (1999), table 2 (f)
        return s1, st

    first = np.zeros((3, 6))
    total = np.zeros((3, 6))
    for i in range(6):
        first[:, i], total[:, i] = indices((i,))
    groups = {name: indices(cols)[0] for name, cols in GROUPS.items()}
    corr = np.zeros((3, 6))
    for o in range(3):
        for i in range(6):
            sy, sx = fA[:, o].std(), A[:, i].std()
            corr[o, i] = np.nan if sy == 0 or sx == 0 else np.corrcoef(fA[:, o], A[:, i])[0, 1]
    return Sensitivity(samples, A, fA, corr, first, total, groups, np.sqrt(var))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--samples", type=int, default=20_000, help="Monte Carlo samples per matrix (default 20000)")
    parser.add_argument("--sigma-acc", default=",".join(map(str, DEFAULT_SIGMA_ACC_MPS2)),
                        help="accelerometer error 1 sigma, m/s^2: one value or x,y,z (default 0.5)")  # fmt: skip
    parser.add_argument("--sigma-att-deg", default=",".join(map(str, PAPER_SIGMA_ATT_DEG)),
                        help="attitude 1 sigma, deg: one or roll,pitch,yaw (default 0.5,0.5,1 = MTi)")  # fmt: skip
    parser.add_argument("--duration", type=float, default=15.0, help="horizon T in s (default 15, the paper's outage)")
    parser.add_argument("--attitude-deg", default="0,0,0", help="the static vehicle's roll,pitch,yaw (default level)")
    parser.add_argument("--exact", action="store_true", help="keep error products; rotation of eq. (5)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--plot", metavar="FILE.png", help="write the Fig. 3 scatter plots")


def _triple(text: str, what: str) -> FloatArray:
    try:
        v = [float(x) for x in text.split(",")]
    except ValueError:
        raise ValueError(f"{what} {text!r}: expected a number or three comma-separated numbers") from None
    if len(v) == 1:
        v = v * 3
    if len(v) != 3 or not all(math.isfinite(x) and x >= 0 for x in v):
        raise ValueError(f"{what} {text!r}: expected one or three non-negative numbers")
    return np.array(v)


def run(args: argparse.Namespace) -> int:
    import sys

    try:
        sigma_acc = _triple(args.sigma_acc, "--sigma-acc")
        sigma_att = np.radians(_triple(args.sigma_att_deg, "--sigma-att-deg"))
        attitude = np.radians([float(x) for x in str(args.attitude_deg).split(",")])
        if attitude.shape != (3,):
            raise ValueError("--attitude-deg: expected roll,pitch,yaw")
    except ValueError as exc:
        print(f"sitl analyze sensitivity: {exc}", file=sys.stderr)
        return 2
    if args.samples < 100 or not args.duration > 0:
        print("sitl analyze sensitivity: need --samples >= 100 and --duration > 0", file=sys.stderr)
        return 2
    res = analyse(args.samples, sigma_att, sigma_acc, args.duration, attitude_rad=attitude, exact=args.exact,
                  seed=args.seed)  # fmt: skip
    print(report(res, sigma_att, sigma_acc, args.duration, args.exact))
    if args.plot:
        plot(res, args.plot, sigma_att, sigma_acc, args.duration)
        print(f"plot written to {args.plot}")
    return 0


def report(res: Sensitivity, sigma_att: FloatArray, sigma_acc: FloatArray, duration_s: float, exact: bool) -> str:
    lines = [
        f"Monte Carlo sensitivity of eqs. (3)-(4) ({'exact, eq. (5) rotation' if exact else 'linearised'}), "
        f"T = {duration_s:g} s, {res.samples} samples x (2 + 6 + 2) evaluations",
        f"inputs (1 sigma): attitude roll/pitch/yaw = {', '.join(f'{math.degrees(s):g}' for s in sigma_att)} deg; "
        f"acceleration x/y/z = {', '.join(f'{s:g}' for s in sigma_acc)} m/s^2",
        "",
        f"{'output':>6} {'spread':>9} | " + " ".join(f"{n:>8}" for n in INPUTS),
    ]
    for o, name in enumerate(OUTPUTS):
        lines.append(f"{name:>6} {res.spread_m[o]:8.3g}m | r   " + " ".join(f"{v:8.3f}" for v in res.corr[o]))
        lines.append(f"{'':>6} {'':>9} | S_i " + " ".join(f"{v:8.3f}" for v in res.first_order[o]))
        lines.append(f"{'':>6} {'':>9} | S_Ti" + " ".join(f"{v:8.3f}" for v in res.total[o]))
    lines.append("")
    lines.append("first-order index of each input group (share of the position-error variance):")
    for o, name in enumerate(OUTPUTS):
        g = {k: float(v[o]) for k, v in res.group_first.items()}
        s = res.first_order[o]
        dominant = max(g, key=lambda k: g[k]) if all(math.isfinite(v) for v in g.values()) else "-"
        lines.append(
            f"  {name:>5}: attitude {g['attitude']:.3f}, acceleration {g['acceleration']:.3f} "
            f"(sum of S_i {np.nansum(s):.3f}); dominant: {dominant}"
        )
    horiz = {k: float(np.nanmean(v[:2])) for k, v in res.group_first.items()}
    lines.append(
        f"horizontal (mean of north, east): attitude {horiz['attitude']:.3f}, acceleration {horiz['acceleration']:.3f}"
    )
    return "\n".join(lines)


def plot(res: Sensitivity, path: str, sigma_att: FloatArray, sigma_acc: FloatArray, duration_s: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    # one row per position channel, one column per input: Fig. 3 (a) is an acceleration column, (b) an
    # attitude column; the strongest input of each kind is framed
    n_show = min(len(res.X), 3000)
    fig, axes = plt.subplots(3, 6, figsize=(19, 9), sharey="row")
    for o, name in enumerate(OUTPUTS):
        strongest = {
            3 + int(np.argmax(np.abs(np.nan_to_num(res.corr[o, 3:])))),
            int(np.argmax(np.abs(np.nan_to_num(res.corr[o, :3])))),
        }
        for i, input_name in enumerate(INPUTS):
            ax = axes[o, i]
            unit, scale = ("deg", math.degrees(1.0)) if i < 3 else ("m/s^2", 1.0)
            ax.plot(res.X[:n_show, i] * scale, res.Y[:n_show, o], ".", ms=1.2, alpha=0.5,
                    color="tab:blue" if i >= 3 else "tab:red")  # fmt: skip
            ax.set_title(f"r = {res.corr[o, i]:.2f}, S = {res.first_order[o, i]:.2f}", fontsize=8)
            ax.grid(True, alpha=0.3)
            if o == 2:
                ax.set_xlabel(f"{input_name} error ({unit})", fontsize=8)
            if i == 0:
                ax.set_ylabel(f"{name} position error (m)", fontsize=8)
            if i in strongest:
                for spine in ax.spines.values():
                    spine.set_linewidth(2.0)
    fig.suptitle(
        f"Lau et al. Fig. 3: position error after T = {duration_s:g} s against each attitude (red) and acceleration "
        "(blue) error; "
        f"sigma_att = {np.degrees(sigma_att).round(2).tolist()} deg, sigma_acc = {sigma_acc.tolist()} m/s^2",
        fontsize=9,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
