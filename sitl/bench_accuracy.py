"""``sitl bench accuracy``: the paper's Table I on the simulated helicopter, with references.

For every scenario and seed the flight is simulated once and each filter variant is fed the same
streams in time order: ``predict`` on every IMU sample, ``update_attitude`` on every AHRS sample,
``update_gnss`` on every GNSS report (converted with ``estimator.geodesy.fix_from_geodetic``). At
equal time stamps the IMU step comes first. Each filter starts at the first good fix (fix type >= 3):
position = fix - C(q_ahrs) lever arm, velocity = fix velocity, attitude = the latest AHRS sample.
All variants get the scenario's lever arm, origin latitude (gravity, Earth rate on) and nothing else.

Variants (the Table I columns; each toggles one thing of ``FilterConfig.paper()``, which already has
eq. (25) DOP switching on, so "DOP switching alone" isolates what the switching itself gives):

- ``benchmark [12]``: ``FilterConfig.benchmark()`` (van der Merwe SPKF, fuses GNSS as reported);
- ``PPS``: paper without AWNB; ``AWNB``: paper without PPS; ``PPS+AWNB``: ``FilterConfig.paper()``;
- ``AS``: paper with the acceleration scale instead of AWNB, without PPS; ``PPS+AS``: with PPS;
- ``DOP switching``: the benchmark with eq. (25) switching only;
- ``default``: ``FilterConfig()`` (the product configuration).

References: ``last-fix hold`` (the position of the last good fix before the outage, held) and
``free DR`` (strapdown dead reckoning of the noisy IMU from the **true** state at the outage start,
no bias knowledge; ``sitl.trajectory.integrate_strapdown``).

Metrics per outage window ``[start, end)``, on the IMU samples inside it: horizontal position error
RMS, max and final (m), mean over seeds with the standard deviation over seeds. Improvement over the
benchmark (Table I's "Delta p improvement %") = 100 (RMS_bench - RMS_variant) / RMS_bench, from the
seed-mean RMS. Figures: ``fig11-<scenario>.png`` (N/E/D position and velocity, estimate vs truth vs
benchmark, outage shaded) and, for outages of 30 s or more, ``fig12-<scenario>.png`` (position of
the paper's method vs the GNSS it would have had vs what it was fed, and the body-x acceleration).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

DEFAULT_SCENARIOS = ["hover-jam15", "cruise-jam15", "cruise-jam60", "figure8-jam60", "ardupilot-cruise-jam30"]
TABLE_VARIANTS = ["PPS", "AWNB", "PPS+AWNB", "AS", "PPS+AS", "DOP switching"]
ALL_VARIANTS = ["benchmark [12]", *TABLE_VARIANTS, "default"]
REFERENCES = ["last-fix hold", "free DR"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenarios", nargs="+", default=DEFAULT_SCENARIOS, metavar="NAME",
                        help="scenario names or TOML paths (default: the five of the issue)")
    parser.add_argument("--seeds", type=int, default=5, help="number of seeds per scenario (0..N-1; default 5)")
    parser.add_argument("--first-seed", type=int, default=0, help="first seed (default 0)")
    parser.add_argument("--variants", nargs="+", default=ALL_VARIANTS, metavar="VARIANT",
                        help="filter variants to run (default: all): " + ", ".join(repr(v) for v in ALL_VARIANTS))
    parser.add_argument("--out", type=Path, default=Path("bench-accuracy"), help="folder for the PNG figures")
    parser.add_argument("--no-figures", action="store_true", help="skip the figures")
    parser.add_argument("--jobs", type=int, default=1, choices=(1, 2),
                        help="worker processes (at most 2: the machine is shared)")
    parser.add_argument("--path", choices=("filter", "service"), default="filter",
                        help="filter: each variant is the bare NavFilter fed every stream as reported (fast); "
                             "service: each variant runs inside the service's own core, offline (the MAVLink "
                             "streams, the outage detector, the gate, the lever arm, the paper's fusion through "
                             "the outage), scored on the estimates it sends; about a minute per flight and variant, "
                             "no figures")


# ---- running the filter ------------------------------------------------------------------------------


@dataclass
class FilterRun:
    t_us: npt.NDArray[np.int64]
    pos_ned_m: FloatArray
    vel_ned_mps: FloatArray
    outage_mode: npt.NDArray[np.bool_]
    faults: int = 0
    resets: int = 0
    counters: dict[str, int] = field(default_factory=dict)
    # consistency (issue 14 point 2): the horizontal position covariance after every IMU sample, and the NIS of
    # every fused GNSS update per channel outside the outages
    pos_cov_h: FloatArray | None = None
    nis: dict[str, list[float]] = field(default_factory=dict)


def variant_config(name: str, flight: Any) -> Any:
    """The FilterConfig of a variant, with the scenario's lever arm, latitude and gravity."""
    from estimator.filter import FilterConfig

    common = {
        "origin_lat_rad": flight.origin.lat_rad,
        "earth_rate": True,
        "gravity_mps2": float(flight.trajectory.g_ned_mps2[2]),
        "lever_arm_body_m": tuple(float(x) for x in flight.lever_arm_body_m),
    }
    paper = FilterConfig.paper().replace(**common)
    bench = FilterConfig.benchmark().replace(**common)
    no_awnb = {"awnb": False, "init_awnb_sigma": 1e-3}
    table = {
        "benchmark [12]": bench,
        "PPS": paper.replace(**no_awnb),
        "AWNB": paper.replace(pps=False),
        "PPS+AWNB": paper,
        "AS": paper.replace(pps=False, accel_scale=True),
        "PPS+AS": paper.replace(accel_scale=True),
        "DOP switching": bench.replace(dop_switching=True),
        "default": FilterConfig().replace(**common),
    }
    if name not in table:
        raise ValueError(f"unknown variant {name!r} (known: {', '.join(table)})")
    return table[name]


def _events(flight: Any) -> list[tuple[int, int, int]]:
    """(t_us, kind, index) in time order; kind 0 IMU, 1 AHRS, 2 GNSS (IMU first at equal times)."""
    ev = [(s.t_us, 0, i) for i, s in enumerate(flight.imu)]
    ev += [(a.t_us, 1, i) for i, a in enumerate(flight.ahrs)]
    ev += [(g.t_us, 2, i) for i, g in enumerate(flight.gnss)]
    ev.sort()
    return ev


def run_filter(flight: Any, cfg: Any) -> FilterRun:
    """Feed one filter the flight's streams in time order; the estimate after every IMU sample."""
    from estimator import model as M
    from estimator.filter import FilterFault, NavFilter
    from estimator.geodesy import fix_from_geodetic
    from estimator.types import FixType, Mode
    from sitl.trajectory import rot_from_quat

    nf = NavFilter(cfg)
    lever = np.asarray(flight.lever_arm_body_m, dtype=float)
    n = len(flight.imu)
    t_out = np.array([s.t_us for s in flight.imu], dtype=np.int64)
    pos = np.full((n, 3), np.nan)
    vel = np.full((n, 3), np.nan)
    mode = np.zeros(n, dtype=bool)
    cov_h = np.full((n, 2, 2), np.nan)
    nis: dict[str, list[float]] = {"gnss_vel": [], "gnss_pos": []}
    last_q: FloatArray | None = None
    last_good = None
    faults = 0
    for t, kind, i in _events(flight):
        if kind == 1:
            last_q = flight.ahrs[i].q_ned_from_body_wxyz
            if nf.initialized:
                try:
                    nf.update_attitude(flight.ahrs[i])
                except FilterFault:
                    faults += 1
            continue
        if kind == 2:
            fix = fix_from_geodetic(flight.origin, flight.gnss[i])
            good = fix.fix_type >= FixType.FIX_3D and fix.pos_ned_m is not None and fix.vel_ned_mps is not None \
                and not flight.in_outage(t)
            if good:
                last_good = fix
            if not nf.initialized:
                if good and last_q is not None:
                    c = rot_from_quat(np.asarray(last_q)[None])[0]
                    assert fix.pos_ned_m is not None and fix.vel_ned_mps is not None
                    nf.initialize(t, fix.pos_ned_m - c @ lever, fix.vel_ned_mps, last_q)
                continue
            try:
                for rep in nf.update_gnss(fix):
                    if rep.fused and not flight.in_outage(t) and math.isfinite(rep.nis):
                        nis.setdefault(rep.source, []).append(float(rep.nis))
            except FilterFault:
                faults += 1
                if last_good is not None and last_good.vel_ned_mps is not None and last_q is not None:
                    assert last_good.pos_ned_m is not None
                    c = rot_from_quat(np.asarray(last_q)[None])[0]
                    nf.reset(t, last_good.pos_ned_m - c @ lever, last_good.vel_ned_mps, last_q, keep_biases=True)
            continue
        if not nf.initialized:
            continue
        try:
            nf.predict(flight.imu[i])
        except FilterFault:
            faults += 1
        x = nf.x
        pos[i] = x[M.POS]
        vel[i] = x[M.VEL]
        cov_h[i] = nf.P[0:2, 0:2]
        mode[i] = nf.mode is Mode.OUTAGE
    return FilterRun(t_out, pos, vel, mode, faults=faults, resets=nf.reset_count, counters=nf.counters(),
                     pos_cov_h=cov_h, nis=nis)


def consistency(run: FilterRun, true_pos_ned_m: FloatArray, sel: npt.NDArray[np.bool_]) -> dict[str, float]:
    """Median horizontal NEES over ``sel`` (the filter's own 2x2 position covariance against the truth;
    a consistent filter has the 2-dof chi-square median, 1.39) and the medians of the fused GNSS updates' NIS
    per channel over the whole flight outside the outages (3-dof: 2.37)."""
    out = {"nees": math.nan, "nis_vel": math.nan, "nis_pos": math.nan}
    if run.pos_cov_h is not None and sel.any():
        e = (run.pos_ned_m[sel] - true_pos_ned_m[sel])[:, :2]
        c = run.pos_cov_h[sel]
        ok = np.isfinite(e).all(axis=1) & np.isfinite(c).all(axis=(1, 2))
        if ok.any():
            vals = np.einsum("ni,ni->n", e[ok], np.linalg.solve(c[ok], e[ok][..., None])[..., 0])
            out["nees"] = float(np.median(vals))
    for key, ch in (("nis_vel", "gnss_vel"), ("nis_pos", "gnss_pos")):
        v = run.nis.get(ch, [])
        if v:
            out[key] = float(np.median(v))
    return out


def reference_hold(flight: Any, start_us: int) -> FloatArray:
    """IMU position implied by the last good fix before ``start_us`` (antenna minus the true lever arm)."""
    from estimator.geodesy import fix_from_geodetic
    from estimator.types import FixType

    last = None
    for g in flight.gnss:
        if g.t_us >= start_us:
            break
        if g.fix_type >= FixType.FIX_3D and not flight.in_outage(g.t_us):
            last = g
    if last is None:
        return np.full(3, np.nan)
    fix = fix_from_geodetic(flight.origin, last)
    kin = flight.kinematics(np.array([last.t_us]))
    out: FloatArray = fix.pos_ned_m - kin.rot_ned_from_body[0] @ flight.lever_arm_body_m
    return out


def reference_dr(flight: Any, start_us: int, end_us: int) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Free inertial DR of the noisy IMU from the true state at ``start_us``: (t_us, pos, vel)."""
    from sitl.trajectory import integrate_strapdown

    t_us = flight.truth.t_us
    sel = np.flatnonzero((t_us >= start_us) & (t_us < end_us))
    acc = np.array([flight.imu[k].acc_body_mps2 for k in sel])
    gyro = np.array([flight.imu[k].gyro_body_radps for k in sel])
    tr = flight.truth
    k0 = sel[0]
    pos, vel, _ = integrate_strapdown((t_us[sel] - t_us[k0]) * 1e-6, acc, gyro, tr.pos_ned_m[k0], tr.vel_ned_mps[k0],
                                      tr.q_ned_from_body_wxyz[k0], flight.origin.lat_rad,
                                      float(flight.trajectory.g_ned_mps2[2]))
    return t_us[sel], pos, vel


def horizontal_errors(est_ne: FloatArray, true_ne: FloatArray) -> dict[str, float]:
    e = np.linalg.norm(est_ne[:, :2] - true_ne[:, :2], axis=1)
    if e.size == 0 or not np.all(np.isfinite(e)):
        return {"rms": math.nan, "max": math.nan, "final": math.nan}
    return {"rms": float(np.sqrt(np.mean(e**2))), "max": float(e.max()), "final": float(e[-1])}


def reference_metrics(flight: Any) -> dict[str, list[dict[str, float]]]:
    """The references' errors per outage: the last good fix held, and free dead reckoning from the truth."""
    truth = flight.truth
    hold, dr = [], []
    for a, b in flight.outages:
        sel = (truth.t_us >= a) & (truth.t_us < b)
        held = reference_hold(flight, a)
        hold.append(horizontal_errors(np.tile(held, (int(sel.sum()), 1)), truth.pos_ned_m[sel]))
        _, p_dr, _ = reference_dr(flight, a, b)
        dr.append(horizontal_errors(p_dr, truth.pos_ned_m[sel]))
    return {"last-fix hold": hold, "free DR": dr}


def run_job(job: tuple[str, int, list[str], bool]) -> dict[str, Any]:
    """One scenario and seed: metrics of every variant and reference (and series for the figures)."""
    name, seed, variants, keep_series = job
    from sitl.scenario import load_scenario
    from sitl.sim import simulate

    t0 = time.perf_counter()
    sc = load_scenario(name)
    flight = simulate(sc, seed)
    truth = flight.truth
    metrics: dict[str, list[dict[str, float]]] = {}
    series: dict[str, Any] = {}
    faults: dict[str, int] = {}
    for v in variants:
        run = run_filter(flight, variant_config(v, flight))
        faults[v] = run.faults
        per = []
        for a, b in flight.outages:
            sel = (run.t_us >= a) & (run.t_us < b)
            per.append(horizontal_errors(run.pos_ned_m[sel], truth.pos_ned_m[sel])
                       | consistency(run, truth.pos_ned_m, sel))
        metrics[v] = per
        if keep_series:
            series[v] = (run.t_us, run.pos_ned_m, run.vel_ned_mps, run.outage_mode)
    metrics.update(reference_metrics(flight))
    out: dict[str, Any] = {"scenario": sc.name, "seed": seed, "metrics": metrics, "faults": faults,
                           "seconds": time.perf_counter() - t0,
                           "outages_s": [(o.start_s, o.end_s) for o in sc.outages]}
    if keep_series:
        out["series"] = series
        out["flight"] = _plot_data(flight)
    return out


def run_job_service(job: tuple[str, int, list[str], bool]) -> dict[str, Any]:
    """One scenario and seed through the service path: each variant's FilterConfig is the base of the
    service's core (``Core(filter_base=...)``; the service's own keys still apply: its lever arm, its DOP
    threshold, its origin), ``default`` is the service as shipped but for ``safety.stop_action = "inflate"``
    (every variant keeps sending through the outage, so each is scored on all of it); scored on the estimates
    the service sends (30 Hz) against the truth, over the same outage windows."""
    name, seed, variants, _ = job
    from sitl.offline import offline_config, run_offline
    from sitl.replay_source import from_scenario
    from sitl.scenario import load_scenario
    from sitl.sim import simulate

    t0 = time.perf_counter()
    sc = load_scenario(name)
    flight = simulate(sc, seed)
    inp = from_scenario(name, seed=seed)
    metrics: dict[str, list[dict[str, float]]] = {}
    faults: dict[str, int] = {}
    for v in variants:
        base = None if v == "default" else variant_config(v, flight)
        # the safety net keeps sending (with its largest covariance) where it would stop vouching, so that the
        # estimator is scored over the whole outage: with "silence" a diverging variant sends nothing and its
        # few early estimates score well (the benchmark on cruise-jam15: 0.88 m over the first 4 s of 15)
        res = run_offline(inp, cfg=offline_config(inp.service_settings(), sets=["safety.stop_action=inflate"]),
                          filter_base=base)
        nis = res.score.extra.get("nis_median", {})
        # the NEES here is of the covariance the service *sent* (floors, the safety net's bound), not the filter's
        metrics[v] = [{"rms": o.h_rms_m, "max": o.h_max_m, "final": o.h_end_m, "nees": o.h_nees_median,
                       "nis_vel": float(nis.get("gnss_vel", math.nan)), "nis_pos": float(nis.get("gnss_pos", math.nan))}
                      for o in res.score.outages]
        faults[v] = int(res.score.extra.get("core_counters", {}).get("filter_fault", 0))
    metrics.update(reference_metrics(flight))
    return {"scenario": sc.name, "seed": seed, "metrics": metrics, "faults": faults,
            "seconds": time.perf_counter() - t0, "outages_s": [(o.start_s, o.end_s) for o in sc.outages]}


def _plot_data(flight: Any) -> dict[str, Any]:
    from estimator.geodesy import fix_from_geodetic

    g_t = np.array([g.t_us for g in flight.gnss], dtype=np.int64)
    g_pos = np.array([fix_from_geodetic(flight.origin, g).pos_ned_m for g in flight.gnss]).reshape(-1, 3)
    g_vel = np.array([np.full(3, np.nan) if g.vel_ned_mps is None else g.vel_ned_mps
                      for g in flight.gnss]).reshape(-1, 3)
    return {
        "t0_us": flight.t0_us,
        "truth_t_us": flight.truth.t_us,
        "truth_pos": flight.truth.pos_ned_m,
        "truth_vel": flight.truth.vel_ned_mps,
        "truth_ant": flight.truth.pos_ant_ned_m,
        "gnss_t_us": g_t,
        "gnss_pos": g_pos,
        "gnss_vel": g_vel,
        "acc_x": np.array([s.acc_body_mps2[0] for s in flight.imu]),
        "outages": flight.outages,
        "lever": flight.lever_arm_body_m,
    }


# ---- aggregation and output -----------------------------------------------------------------------------


def aggregate(results: list[dict[str, Any]]) -> dict[str, dict[str, dict[str, tuple[float, float]]]]:
    """scenario -> row -> metric -> (mean over seeds and outages, std over seeds)."""
    out: dict[str, dict[str, dict[str, tuple[float, float]]]] = {}
    by_sc: dict[str, list[dict[str, Any]]] = {}
    for r in results:
        by_sc.setdefault(r["scenario"], []).append(r)
    for sc, rs in by_sc.items():
        rows: dict[str, dict[str, tuple[float, float]]] = {}
        for row in rs[0]["metrics"]:
            rows[row] = {}
            for m in ("rms", "max", "final", *CONSISTENCY):
                if m in CONSISTENCY and any(m not in w for w in rs[0]["metrics"][row]):
                    continue  # the references have no covariance
                per_seed = np.array([np.mean([w[m] for w in r["metrics"][row]]) for r in rs])
                rows[row][m] = (float(np.mean(per_seed)), float(np.std(per_seed)))
        out[sc] = rows
    return out


CONSISTENCY = ("nees", "nis_vel", "nis_pos")


def _fmt(mean: float, std: float) -> str:
    if not math.isfinite(mean):
        return "n/a"
    return f"{mean:.2f} ± {std:.2f}" if mean < 100 else f"{mean:.0f} ± {std:.0f}"


def improvement(rows: dict[str, dict[str, tuple[float, float]]], variant: str) -> float:
    b = rows.get("benchmark [12]", {}).get("rms", (math.nan, 0.0))[0]
    v = rows.get(variant, {}).get("rms", (math.nan, 0.0))[0]
    return 100.0 * (b - v) / b if b > 0 and math.isfinite(v) else math.nan


def markdown(agg: dict[str, dict[str, dict[str, tuple[float, float]]]], n_seeds: int,
             outages: dict[str, list[tuple[float, float]]], path: str = "filter") -> str:
    lines: list[str] = []
    scs = list(agg)
    how = "through the service path" if path == "service" else "bare filter"
    lines.append(f"### Table I (simulated, {how}): Δp improvement % over the benchmark [12], horizontal RMS over the "
                 f"outage, mean of {n_seeds} seeds")
    lines.append("")
    present = [v for v in [*TABLE_VARIANTS, "default"] if any(v in agg[s] for s in scs)]
    lines.append("| scenario | " + " | ".join(present) + " |")
    lines.append("|---|" + "---:|" * len(present))
    for s in scs:
        lines.append(f"| {s} | " + " | ".join(
            f"{improvement(agg[s], v):.1f}" if v in agg[s] else "" for v in present) + " |")
    lines.append("| paper Table I (real flight) | " + " | ".join({"PPS": "8.06", "AWNB": "18.47", "PPS+AWNB": "35.78",
                                                   "AS": "13.95", "PPS+AS": "19.98"}.get(v, "") for v in present)
                 + " |")
    lines.append("")
    for s in scs:
        win = ", ".join(f"{a:g}-{b:g} s" for a, b in outages.get(s, []))
        lines.append(f"### {s}: horizontal position error during the outage ({win}), m, mean ± std over seeds")
        lines.append("")
        lines.append("| estimator | RMS | max | final | RMS / free DR | RMS / hold | NEES h (1.39) | NIS vel (2.37) "
                     "| NIS pos (2.37) |")
        lines.append("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
        dr = agg[s].get("free DR", {}).get("rms", (math.nan, 0.0))[0]
        hold = agg[s].get("last-fix hold", {}).get("rms", (math.nan, 0.0))[0]
        for row in [*ALL_VARIANTS, *REFERENCES]:
            if row not in agg[s]:
                continue
            m = agg[s][row]
            rms = m["rms"][0]
            cons = " | ".join(f"{m[k][0]:.2f}" if k in m and math.isfinite(m[k][0]) else "" for k in CONSISTENCY)
            lines.append(f"| {row} | {_fmt(*m['rms'])} | {_fmt(*m['max'])} | {_fmt(*m['final'])} | "
                         f"{rms / dr:.2f} | {rms / hold:.2f} | {cons} |")
        lines.append("")
        lines.append("NEES h: median over the outage of the horizontal position error squared against the covariance "
                     "(bare filter: the filter's own; service path: what the service sent); NIS: medians of the "
                     "fused GNSS updates outside the outages; in brackets the chi-square medians of a consistent "
                     "filter. Below: under-confident, above: over-confident.")
        lines.append("")
    return "\n".join(lines)


def acceptance(agg: dict[str, dict[str, dict[str, tuple[float, float]]]],
               outages: dict[str, list[tuple[float, float]]]) -> list[str]:
    """The issue's acceptance checks on the default configuration, one line each."""
    out = []
    for s, rows in agg.items():
        if "default" not in rows:
            continue
        rms = rows["default"]["rms"][0]
        dr = rows["free DR"]["rms"][0]
        hold = rows["last-fix hold"]["rms"][0]
        bench = rows.get("benchmark [12]", {}).get("rms", (math.nan, 0.0))[0]
        long = any(b - a >= 30.0 for a, b in outages.get(s, []))
        checks = [("<= 1/2 free DR", rms <= 0.5 * dr)]
        checks.append(("<= 1/2 hold", rms <= 0.5 * hold) if long else ("<= 1/10 hold", rms <= 0.1 * hold))
        if math.isfinite(bench) and not long:  # the issue asks this of the 15 s scenarios
            checks.append(("beats benchmark", rms < bench))
        verdict = ", ".join(f"{c}: {'yes' if ok else 'NO'}" for c, ok in checks)
        out.append(f"- {s}: default RMS {rms:.2f} m (free DR {dr:.2f}, hold {hold:.2f}, benchmark {bench:.2f}): "
                   + verdict)
    return out


def figures(results: list[dict[str, Any]], out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    for r in results:
        if "series" not in r:
            continue
        fd = r["flight"]
        t0 = fd["t0_us"]
        (a, b) = fd["outages"][0]
        lo, hi = a - 20_000_000, b + 15_000_000

        def sec(t: Any, t0: int = t0) -> Any:
            return (np.asarray(t) - t0) * 1e-6

        tt = fd["truth_t_us"]
        win = (tt >= lo) & (tt <= hi)
        gw = (fd["gnss_t_us"] >= lo) & (fd["gnss_t_us"] <= hi)
        fig, axes = plt.subplots(2, 3, figsize=(15, 7.5), sharex=True)
        for row, (key, gkey, unit) in enumerate([("truth_pos", "gnss_pos", "m"), ("truth_vel", "gnss_vel", "m/s")]):
            for ax_i in range(3):
                ax = axes[row, ax_i]
                for s_a, s_b in fd["outages"]:
                    ax.axvspan(sec(s_a), sec(s_b), color="0.85", zorder=0)
                truth = fd[key][:, ax_i]
                ax.plot(sec(tt[win]), truth[win], "k-", lw=1.6, label="truth")
                gy = fd[gkey][gw, ax_i]
                gsel = np.abs(gy) < 1e5
                ax.plot(sec(fd["gnss_t_us"][gw])[gsel], gy[gsel], ".", color="tab:gray", ms=2,
                        label="GNSS as reported (antenna)")
                for name, style in (("benchmark [12]", "tab:red"), ("PPS+AWNB", "tab:blue"), ("default", "tab:green")):
                    if name not in r["series"]:
                        continue
                    t_us, pos, vel, _ = r["series"][name]
                    w2 = (t_us >= lo) & (t_us <= hi)
                    y = (pos if row == 0 else vel)[w2, ax_i]
                    label = {"PPS+AWNB": "paper (PPS+AWNB)", "default": "default"}.get(name, name)
                    ax.plot(sec(t_us[w2]), y, "-", color=style, lw=1.0, label=label)
                ax.set_title(f"{'position' if row == 0 else 'velocity'} {'NED'[ax_i]} ({unit})")
                ax.grid(True, alpha=0.3)
                if row == 1:
                    ax.set_xlabel("flight time (s)")
                # limits: the truth and the estimates (not the far-off "zeros" reports), padded
                lo_y, hi_y = float(np.nanmin(truth[win])), float(np.nanmax(truth[win]))
                for name in ("benchmark [12]", "PPS+AWNB", "default"):
                    if name in r["series"]:
                        t_us, pos, vel, _ = r["series"][name]
                        y = (pos if row == 0 else vel)[(t_us >= lo) & (t_us <= hi), ax_i]
                        y = y[np.isfinite(y) & (np.abs(y - 0.5 * (lo_y + hi_y)) < 500.0)]
                        if y.size:
                            lo_y, hi_y = min(lo_y, float(y.min())), max(hi_y, float(y.max()))
                pad = max(0.08 * (hi_y - lo_y), 0.5 if row == 0 else 0.2)
                ax.set_ylim(lo_y - pad, hi_y + pad)
        axes[0, 0].legend(loc="best", fontsize=7)
        fig.suptitle(f"{r['scenario']} seed {r['seed']}: estimates through the GNSS outage (shaded), cf. Fig. 11")
        fig.tight_layout()
        p = out / f"fig11-{r['scenario']}.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        written.append(p)
        if (b - a) >= 30_000_000 and "PPS+AWNB" in r["series"]:
            fig, axes = plt.subplots(4, 1, figsize=(11, 10), sharex=True,
                                     gridspec_kw={"height_ratios": [2, 2, 2, 1.3]})
            t_us, pos, _, _ = r["series"]["PPS+AWNB"]
            w2 = (t_us >= lo) & (t_us <= hi)
            for ax_i in range(3):
                ax = axes[ax_i]
                for s_a, s_b in fd["outages"]:
                    ax.axvspan(sec(s_a), sec(s_b), color="0.85", zorder=0)
                ax.plot(sec(t_us[w2]), pos[w2, ax_i], "-", color="tab:blue", lw=1.3, label="PPS+AWNB estimate")
                ax.plot(sec(tt[win]), fd["truth_ant"][win, ax_i], "--", color="k", lw=1.0,
                        label="GNSS without jamming (true antenna)")
                gy = fd["gnss_pos"][gw, ax_i].copy()
                gt = sec(fd["gnss_t_us"][gw])
                gy[np.abs(gy) >= 1e5] = np.nan  # "zeros" reports: far away, not drawn
                gaps = np.flatnonzero(np.diff(gt) > 1.0)  # silence: do not draw across it
                gt, gy = np.insert(gt, gaps + 1, np.nan), np.insert(gy, gaps + 1, np.nan)
                ax.plot(gt, gy, "-.", color="tab:orange", lw=1.0, label="input to the filter")
                ax.set_ylabel(f"{'NED'[ax_i]} (m)")
                ax.grid(True, alpha=0.3)
            axes[0].legend(loc="best", fontsize=8)
            axes[3].plot(sec(tt[win]), fd["acc_x"][win], "-", color="tab:gray", lw=0.4)
            axes[3].set_ylabel("acc x body (m/s²)")
            axes[3].set_xlabel("flight time (s)")
            axes[3].grid(True, alpha=0.3)
            fig.suptitle(f"{r['scenario']} seed {r['seed']}: long outage, cf. Fig. 12")
            fig.tight_layout()
            p = out / f"fig12-{r['scenario']}.png"
            fig.savefig(p, dpi=110)
            plt.close(fig)
            written.append(p)
    return written


def run(args: argparse.Namespace) -> int:
    from sitl.scenario import ScenarioError, load_scenario

    try:
        names = [load_scenario(s).name if not s.endswith(".toml") else s for s in args.scenarios]
    except ScenarioError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    bad = [v for v in args.variants if v not in ALL_VARIANTS]
    if bad:
        print(f"error: unknown variant {bad[0]!r} (known: {', '.join(ALL_VARIANTS)})", file=sys.stderr)
        return 2
    variants = list(dict.fromkeys(["benchmark [12]", *args.variants]))  # the benchmark is the reference
    if args.seeds < 1:
        print("error: --seeds must be >= 1", file=sys.stderr)
        return 2
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    service = args.path == "service"
    jobs = [(n, s, variants, (s == seeds[0]) and not args.no_figures and not service) for n in names for s in seeds]
    worker = run_job_service if service else run_job
    t0 = time.perf_counter()
    results: list[dict[str, Any]] = []
    if service:
        print("(through the service path: each variant inside the service's core, scored on what it sends)",
              file=sys.stderr)
    if args.jobs > 1 and len(jobs) > 1:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(args.jobs) as pool:
            for r in pool.imap_unordered(worker, jobs):
                results.append(r)
                print(f"  {r['scenario']} seed {r['seed']}: {r['seconds']:.1f} s", file=sys.stderr)
    else:
        for j in jobs:
            r = worker(j)
            results.append(r)
            print(f"  {r['scenario']} seed {r['seed']}: {r['seconds']:.1f} s", file=sys.stderr)
    results.sort(key=lambda r: (names.index(r["scenario"]) if r["scenario"] in names else 0, r["seed"]))
    agg = aggregate(results)
    outages = {r["scenario"]: r["outages_s"] for r in results}
    print(markdown(agg, len(seeds), outages, args.path))
    print("### Acceptance (issue 3), default configuration")
    print("")
    for line in acceptance(agg, outages):
        print(line)
    faults = {(r["scenario"], r["seed"]): {k: v for k, v in r["faults"].items() if v} for r in results}
    faults = {k: v for k, v in faults.items() if v}
    if faults:
        print("")
        print("FilterFault counts: " + "; ".join(f"{s} seed {sd}: {v}" for (s, sd), v in faults.items()))
    if not args.no_figures and not service:
        written = figures(results, args.out)
        print("")
        print("Figures: " + ", ".join(str(p) for p in written))
    print(f"\n({len(jobs)} flights x {len(variants)} filters in {time.perf_counter() - t0:.0f} s)", file=sys.stderr)
    return 0


__all__ = ["aggregate", "markdown", "reference_dr", "reference_hold", "run_filter", "run_job_service", "variant_config"]
