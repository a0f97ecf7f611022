"""``sitl bench speed``: the project's NavFilter and FilterPy's UnscentedKalmanFilter, side by side.

Both run, in this one process, the same 19-state model of Lau et al. (``estimator.model.propagate``
for the process, eqs. (21)-(22) for a 6-component GNSS position+velocity measurement), the same
100 Hz IMU stream and the same 10 Hz GNSS fixes, with the same sigma-point scaling
(alpha=1, beta=2, kappa=0), the same Q, R and initial P. FilterPy evaluates the model one sigma
point at a time (that is its API); the project evaluates the whole batch at once.

Configurations:
- ``default``: ``FilterConfig()`` with its AHRS-offset states off (additive noise, PPS; the 19 states
  of the paper). FilterPy: additive UKF on the 19 states.
- ``product``: ``FilterConfig()`` as shipped (22 states: the AHRS offset added); the project only.
- ``augmented``: ``FilterConfig.paper()`` (process noise in the sigma points, eqs. (23)-(24), and
  augmented measurement updates). FilterPy has no augmented form: it runs the equivalent augmented
  state (19 + the paper's non-zero process-noise terms; the noise block of P reset to Qn before
  each predict), with additive R.

Printed: IMU steps per second (process CPU time, one thread) for each, the ratio, and ``|dp|``: the
largest position difference between FilterPy and the project (PPS off, FilterPy has no PPS) at the
end of FilterPy's stream (they differ slightly because FilterPy reuses the predicted sigma points
for the update where the project redraws them). The final line is
``speed: project=<steps/s> filterpy=<steps/s> ratio=<x> product=<steps/s>``: the first three for the
19-state default (the same model on both sides), the last for the 22-state product.
"""

from __future__ import annotations

import argparse
import os
import time
from typing import Any

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # one core (only effective if numpy is not imported yet)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--seconds", type=float, default=60.0, help="simulated seconds for the project (default 60)")
    parser.add_argument(
        "--filterpy-seconds", type=float, default=5.0, help="simulated seconds for FilterPy (default 5)"
    )
    parser.add_argument("--no-filterpy", action="store_true", help="time the project only")
    parser.add_argument("--seed", type=int, default=0)


def _stream(seconds: float, seed: int, rate_hz: float = 100.0) -> tuple[list[Any], dict[int, Any]]:
    """A gently manoeuvring vehicle: IMU samples at ``rate_hz`` (100) and GNSS fixes (pos+vel) at 10 Hz."""
    import numpy as np

    from estimator.types import GnssFix, ImuSample

    rng = np.random.default_rng(seed)
    n = int(round(seconds * rate_hz))
    t = np.arange(1, n + 1) * (1.0 / rate_hz)
    acc = np.stack([0.3 * np.sin(0.4 * t), 0.2 * np.cos(0.3 * t), -9.80665 + 0.1 * np.sin(0.7 * t)], axis=1)
    gyro = np.stack([0.05 * np.sin(0.5 * t), 0.04 * np.cos(0.4 * t), 0.1 * np.ones_like(t)], axis=1)
    acc += 0.2 * rng.standard_normal((n, 3))
    gyro += 0.02 * rng.standard_normal((n, 3))
    imu = [ImuSample(int(round(ti * 1e6)), acc[k], gyro[k]) for k, ti in enumerate(t)]
    gnss = {}
    per_fix = int(round(rate_hz / 10.0))
    for k in range(per_fix - 1, n, per_fix):
        gnss[k] = GnssFix(imu[k].t_us, rng.standard_normal(3), 0.2 * rng.standard_normal(3), hdop=0.9, vdop=1.3)
    return imu, gnss


def _time_project(cfg: Any, imu: list[Any], gnss: dict[int, Any]) -> tuple[float, Any]:
    import numpy as np

    from estimator.filter import NavFilter

    f = NavFilter(cfg)
    f.initialize(0, np.zeros(3), np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]))
    predict, update = f.predict, f.update_gnss
    t0 = time.process_time()
    for k, s in enumerate(imu):
        predict(s)
        fix = gnss.get(k)
        if fix is not None:
            update(fix)
    el = time.process_time() - t0
    if not np.isfinite(f.x).all() or f.imu_steps != len(imu):
        raise RuntimeError("project filter did not run every step")
    return len(imu) / el, f.x


def _time_filterpy(cfg: Any, imu: list[Any], gnss: dict[int, Any], augmented: bool) -> tuple[float, Any]:
    """FilterPy's UnscentedKalmanFilter on the same model (one sigma point per fx/hx call)."""
    import numpy as np
    from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter

    from estimator import model as M
    from estimator.filter import NavFilter

    ref = NavFilter(cfg)  # for the identical Q/Qn/P0/gravity tables
    ref.initialize(0, np.zeros(3), np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]))
    ref._noise_tables(0.01)
    n = M.N_STATE
    nidx = ref._noise_idx
    nw = len(nidx) if augmented else 0
    dim = n + nw
    grav, lever = ref._grav, ref._lever
    awnb, scale = cfg.awnb, cfg.accel_scale
    noise_full = np.zeros(M.N_NOISE)

    def fx(x: Any, dt: float, acc: Any, gyro: Any) -> Any:
        if augmented:
            w = noise_full.copy()
            w[nidx] = x[n:]
            out = np.zeros(dim)
            out[:n] = M.propagate(x[None, :n], acc, gyro, dt, grav, awnb=awnb, accel_scale=scale, W=w[None])[0]
            return out
        return M.propagate(x[None, :], acc, gyro, dt, grav, awnb=awnb, accel_scale=scale)[0]

    def hx(x: Any, gyro: Any) -> Any:
        X = x[None, :n]
        return np.concatenate([M.h_gnss_vel(X, lever, gyro)[0], M.h_gnss_pos(X, lever, 0.0)[0]])

    def x_mean(sigmas: Any, Wm: Any) -> Any:
        x = Wm @ sigmas
        x[6:10] /= np.linalg.norm(x[6:10])
        return x

    points = MerweScaledSigmaPoints(dim, alpha=cfg.ukf_alpha, beta=cfg.ukf_beta, kappa=cfg.ukf_kappa)
    ukf = UnscentedKalmanFilter(dim, 6, 0.01, hx, fx, points, x_mean_fn=x_mean)
    ukf.x = np.zeros(dim)
    ukf.x[:n] = ref.x
    ukf.P = np.zeros((dim, dim))
    ukf.P[:n, :n] = ref.P
    Qn = ref._Qn
    R = np.diag(np.r_[np.full(3, cfg.gnss_vel_sigma_mps**2), [cfg.gnss_pos_h_sigma_m**2] * 2,
                      cfg.gnss_pos_v_sigma_m**2])
    t0 = time.process_time()
    last_t = 0
    for k, s in enumerate(imu):
        dt = (s.t_us - last_t) * 1e-6
        last_t = s.t_us
        if augmented:
            ukf.x[n:] = 0.0
            ukf.P[n:, :] = 0.0
            ukf.P[:, n:] = 0.0
            ukf.P[n:, n:] = Qn
            Q = np.zeros((dim, dim))
            Q[n:, n:] = Qn  # FilterPy redraws sigma points after predict: the noise block must stay PD
            q = ukf.x[6:10]
            Q[6:10, 6:10] = cfg.quat_jitter * np.outer(q, q)
        else:
            Q = ref._additive_Q(ukf.x[6:10])
        ukf.Q = Q
        ukf.predict(dt=dt, acc=s.acc_body_mps2, gyro=s.gyro_body_radps)
        fix = gnss.get(k)
        if fix is not None:
            ukf.update(np.concatenate([fix.vel_ned_mps, fix.pos_ned_m]), R=R, gyro=s.gyro_body_radps)
            ukf.x[6:10] /= np.linalg.norm(ukf.x[6:10])
    el = time.process_time() - t0
    if not np.isfinite(ukf.x).all():
        raise RuntimeError("FilterPy diverged")
    return len(imu) / el, ukf.x[: M.N_STATE]


def run(args: argparse.Namespace) -> int:
    from estimator.filter import FilterConfig

    if args.seconds <= 0 or args.filterpy_seconds <= 0:
        print("--seconds and --filterpy-seconds must be > 0")
        return 2
    have_filterpy = not args.no_filterpy
    if have_filterpy:
        try:
            import filterpy  # noqa: F401
        except ImportError:
            print("filterpy is not installed: timing the project only")
            have_filterpy = False
    imu, gnss = _stream(args.seconds, args.seed)
    imu_fp, gnss_fp = _stream(args.filterpy_seconds, args.seed)
    print(f"19-state model (22 in the product row), IMU 100 Hz, GNSS pos+vel 10 Hz; project {args.seconds:g} s, "
          f"FilterPy {args.filterpy_seconds:g} s of data; IMU steps per CPU second (one thread)")
    print(f"{'configuration':<34} {'project':>10} {'filterpy':>10} {'ratio':>8} {'|dp| m':>8}")
    results: dict[str, tuple[float, float]] = {}
    for name, cfg, aug in (
        ("default (FilterConfig())", FilterConfig().replace(ahrs_offset=False), False),
        ("product (22 states)", FilterConfig(), False),
        ("augmented (FilterConfig.paper())", FilterConfig.paper(), True),
    ):
        proj, _ = _time_project(cfg, imu, gnss)
        fp, dp = float("nan"), float("nan")
        if have_filterpy and not cfg.ahrs_offset:
            fp, x_fp = _time_filterpy(cfg, imu_fp, gnss_fp, aug)
            # same model check: the project (PPS off, as FilterPy has no PPS) on FilterPy's stream
            _, x_pr = _time_project(cfg.replace(pps=False), imu_fp, gnss_fp)
            dp = float(abs(x_fp[0:3] - x_pr[0:3]).max())
        results[name] = (proj, fp)
        print(f"{name:<34} {proj:>10.0f} {fp:>10.0f} {proj / fp:>8.1f} {dp:>8.1e}")
    proj, fp = results["default (FilterConfig())"]
    product = results["product (22 states)"][0]
    print()
    print("product filter, 400 Hz IMU input (GNSS 10 Hz): input samples per CPU second and CPU per sample")
    imu4, gnss4 = _stream(min(args.seconds, 20.0), args.seed, rate_hz=400.0)
    per_sample = _time_project(FilterConfig(), imu4, gnss4)[0]
    increments = _time_increments(FilterConfig(), imu4, gnss4, step_us=10_000)
    for label, rate in (("per sample (filter at 400 Hz)", per_sample), ("increments (filter at 100 Hz)", increments)):
        print(f"{label:<34} {rate:>10.0f} samples/s {1e6 / rate:>8.1f} us/sample")
    print(f"speed: project={proj:.0f} filterpy={fp:.0f} ratio={proj / fp:.1f} product={product:.0f} "
          f"product_400hz_per_sample={per_sample:.0f} product_400hz_increments={increments:.0f}")
    return 0


def _time_increments(cfg: Any, imu: list[Any], gnss: dict[int, Any], step_us: int) -> float:
    """Input samples per CPU second through ``estimator.imu_deltas`` with the filter at 1/step_us."""
    import numpy as np

    from estimator.filter import NavFilter
    from estimator.imu_deltas import DeltaAccumulator

    f = NavFilter(cfg)
    f.initialize(0, np.zeros(3), np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]))
    acc = DeltaAccumulator(step_us)
    predict, update, push = f.predict, f.update_gnss, acc.push
    t0 = time.process_time()
    for k, s in enumerate(imu):
        step = push(s)
        if step is not None:
            predict(step)
        fix = gnss.get(k)
        if fix is not None:
            update(fix)
    el = time.process_time() - t0
    if not np.isfinite(f.x).all() or abs(f.imu_steps - len(imu) * 2_500 / step_us) > 2:
        raise RuntimeError("the filter did not step at the filter rate")
    return len(imu) / el
