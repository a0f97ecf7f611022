"""GNSS receiver model: healthy solutions, and what receivers report while being jammed.

Healthy epochs (``GnssConfig``) at ``rate_hz``: antenna position (IMU position + C_b^n lever arm,
Lau et al. eq. (21)) plus a correlated Gauss-Markov error and white noise; antenna velocity
(eq. (22)) plus white noise; HDOP/VDOP wobbling slowly with the satellite geometry; satellite
count; fix type (MAVLink numbering); reported accuracies ``acc_scale`` x the true 1-sigma.

Around each outage window ``[start, end)`` (``Outage``) a degradation level ``rho`` in [0, 1]
rises smoothly over ``degrade_s`` before the start, is 1 during the window and falls over
``recovery_s`` after it. With ``rho`` the DOP moves from nominal toward ``dop_peak``, the noise
grows in proportion to the DOP, the satellite count falls and the fix type steps down (RTK fixed ->
float -> DGPS -> 3D) with the metre-level correlated error of those fallback solutions
(``FALLBACK_SIGMA_H_M``), reported in h_acc/v_acc. Inside the window, per ``profile``:

- ``repeat``: reports keep coming at the receiver rate, repeating the last known solution (position
  and velocity frozen, as the paper describes its logs), with fix type ``repeat_fix_type`` (1, no
  fix), DOP 99.99, 0-3 satellites and accuracies 999 m;
- ``silence``: no reports at all;
- ``zeros``: reports with lat = lon = alt = 0, zero velocity, fix type 0 (no GPS), DOP 99.99.

On recovery the first fixes carry an extra horizontal offset of ``jump_m`` (random direction) that
decays with ``jump_tau_s``. Reports are stamped ``latency_s`` after the solution time (``age_s``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from estimator.geodesy import Origin, geodetic_from_ned
from estimator.types import FixType, GnssGeodetic
from sitl.imu_model import gauss_markov
from sitl.scenario import GnssConfig, Outage
from sitl.trajectory import smoothstep

FloatArray = npt.NDArray[np.float64]

NO_FIX_DOP = 99.99
NO_FIX_ACC_M = 999.0


@dataclass(frozen=True, slots=True)
class GnssTruth:
    """Per-epoch ground truth and model state behind the reports, for tests and plots."""

    t_s: FloatArray  # solution times (flight seconds)
    pos_ant_ned_m: FloatArray  # true antenna position
    vel_ant_ned_mps: FloatArray
    pos_err_ned_m: FloatArray  # error of the reported position on valid epochs (NaN otherwise)
    rho: FloatArray  # degradation level 0..1
    state: list[str]  # "ok", "degraded", "repeat", "silence", "zeros", "recovering"


def degradation(t_s: FloatArray, outages: tuple[Outage, ...]) -> tuple[FloatArray, FloatArray]:
    """(rho, inside) at ``t_s``: degradation level 0..1 and whether in an outage window."""
    rho = np.zeros_like(t_s)
    inside = np.zeros(t_s.shape, dtype=bool)
    for o in outages:
        up = smoothstep((t_s - (o.start_s - o.degrade_s)) / o.degrade_s) if o.degrade_s > 0 else \
            (t_s >= o.start_s).astype(float)
        down = 1.0 - smoothstep((t_s - o.end_s) / o.recovery_s) if o.recovery_s > 0 else \
            (t_s < o.end_s).astype(float)
        r = np.where(t_s < o.end_s, up, down)
        rho = np.maximum(rho, r)
        inside |= (t_s >= o.start_s) & (t_s < o.end_s)
    return rho, inside


# horizontal 1-sigma (m) of the solution a receiver falls back to when RTK is lost, by fix type
FALLBACK_SIGMA_H_M = {FixType.RTK_FLOAT: 0.3, FixType.DGPS: 0.7, FixType.FIX_3D: 1.5, FixType.FIX_2D: 2.5}
FALLBACK_TAU_S = 15.0  # correlation time of the fallback solution's error


def _fallback_sigma_h(cfg: GnssConfig, fix: FixType) -> float:
    """Extra horizontal error of a degraded solution of an RTK-class receiver (0 when at its nominal fix)."""
    if fix >= cfg.fix_type:
        return 0.0
    return FALLBACK_SIGMA_H_M.get(fix, 0.0) if cfg.fix_type >= FixType.RTK_FLOAT else 0.0


def _fix_type(cfg: GnssConfig, rho: float) -> FixType:
    nominal = FixType(cfg.fix_type)
    if nominal >= FixType.RTK_FLOAT:
        ladder = [FixType.RTK_FIXED, FixType.RTK_FLOAT, FixType.DGPS, FixType.FIX_3D]
        level = 0 if rho < 0.15 else 1 if rho < 0.4 else 2 if rho < 0.7 else 3
        return min(nominal, ladder[level]) if nominal != FixType.RTK_FIXED else ladder[level]
    if rho > 0.9 and nominal >= FixType.FIX_3D:
        return FixType.FIX_2D if rho > 0.97 else FixType.FIX_3D
    return nominal


def simulate_gnss(
    rng: np.random.Generator,
    cfg: GnssConfig,
    outages: tuple[Outage, ...],
    duration_s: float,
    start_time_s: float,
    origin: Origin,
    antenna_truth: Callable[[FloatArray], tuple[FloatArray, FloatArray]],
) -> tuple[list[GnssGeodetic], GnssTruth]:
    """Receiver reports over the flight. ``antenna_truth(t_s) -> (pos (N,3), vel (N,3))``."""
    n = int(math.floor(duration_s * cfg.rate_hz + 1e-9)) + 1
    t = np.arange(n) / cfg.rate_hz
    t = t[t <= duration_s + 1e-9]
    n = t.size
    pos_true, vel_true = antenna_truth(t)
    dt = 1.0 / cfg.rate_hz
    r_gm, r_white, r_q, r_jump = rng.spawn(4)
    gm = gauss_markov(r_gm, n, dt, 1.0, cfg.pos_tau_s) * np.array([cfg.pos_gm_h_m, cfg.pos_gm_h_m,
                                                                      cfg.pos_gm_v_m])
    white_p = r_white.standard_normal((n, 3)) * np.array([cfg.pos_white_h_m, cfg.pos_white_h_m,
                                                           cfg.pos_white_v_m])
    white_v = r_white.standard_normal((n, 3)) * np.array([cfg.vel_white_h_mps, cfg.vel_white_h_mps,
                                                           cfg.vel_white_v_mps])
    rho, inside = degradation(t, outages)
    wob_phase = r_q.uniform(0.0, 2.0 * np.pi, size=2)
    wobble = 1.0 + cfg.dop_wobble_frac * np.sin(2.0 * np.pi * t / np.array([[900.0], [1300.0]]) +
                                                wob_phase[:, None])
    peak = np.ones(n) * cfg.hdop
    for o in outages:
        sel = (t >= o.start_s - o.degrade_s) & (t < o.end_s + o.recovery_s)
        peak[sel] = o.dop_peak
    hdop = cfg.hdop * wobble[0] * (1.0 - rho) + peak * rho
    vdop = hdop * (cfg.vdop / cfg.hdop) * wobble[1] / wobble[0]
    scale = hdop / cfg.hdop  # noise grows with the DOP
    err = (gm + white_p) * scale[:, None]
    # an RTK receiver losing its fix falls back to float/DGPS/single solutions: metre-level error
    fixes = [_fix_type(cfg, float(r)) for r in rho]
    fallback = np.array([_fallback_sigma_h(cfg, fx) for fx in fixes])
    if np.any(fallback > 0.0):
        unit = gauss_markov(r_gm, n, dt, 1.0, FALLBACK_TAU_S) * np.array([1.0, 1.0, 1.5])
        err += unit * fallback[:, None]
    # position jump at recovery: an offset that appears with the first fix after the window and decays
    for o in outages:
        if o.jump_m <= 0.0:
            continue
        ang = r_jump.uniform(0.0, 2.0 * np.pi)
        off = o.jump_m * np.array([math.cos(ang), math.sin(ang), 0.0])
        after = t >= o.end_s
        err[after] += off[None] * np.exp(-(t[after] - o.end_s) / o.jump_tau_s)[:, None]
    vel_err = white_v * scale[:, None]
    sats_drop = np.rint(rho * (cfg.num_sats - 5)).astype(int)
    sats_flicker = r_q.integers(-1, 2, size=n) * (r_q.random(n) < 0.02)
    sats = np.clip(cfg.num_sats - sats_drop + sats_flicker, 4, 40)
    sig_h = math.hypot(cfg.pos_gm_h_m, cfg.pos_white_h_m)
    sig_v = math.hypot(cfg.pos_gm_v_m, cfg.pos_white_v_m)

    reports: list[GnssGeodetic] = []
    states: list[str] = []
    err_out = np.full((n, 3), np.nan)
    last: GnssGeodetic | None = None
    t0_us = round(start_time_s * 1e6)
    for k in range(n):
        stamp_us = t0_us + round((t[k] + cfg.latency_s) * 1e6)
        if inside[k]:
            o = next(o for o in outages if o.start_s <= t[k] < o.end_s)
            states.append(o.profile)
            if o.profile == "silence":
                continue
            if o.profile == "zeros":
                reports.append(GnssGeodetic(
                    t_us=stamp_us, lat_deg=0.0, lon_deg=0.0, alt_m=0.0, vel_ned_mps=np.zeros(3),
                    fix_type=FixType.NO_GPS, hdop=NO_FIX_DOP, vdop=NO_FIX_DOP, h_acc_m=NO_FIX_ACC_M,
                    v_acc_m=NO_FIX_ACC_M, vel_acc_mps=NO_FIX_ACC_M, num_sats=0, age_s=cfg.latency_s))
                continue
            # "repeat": the receiver keeps sending its last known solution
            if last is None:
                continue
            reports.append(GnssGeodetic(
                t_us=stamp_us, lat_deg=last.lat_deg, lon_deg=last.lon_deg, alt_m=last.alt_m,
                vel_ned_mps=None if last.vel_ned_mps is None else last.vel_ned_mps.copy(),
                fix_type=FixType(o.repeat_fix_type), hdop=NO_FIX_DOP, vdop=NO_FIX_DOP,
                h_acc_m=NO_FIX_ACC_M, v_acc_m=NO_FIX_ACC_M, vel_acc_mps=NO_FIX_ACC_M,
                num_sats=int(r_q.integers(0, 4)), age_s=cfg.latency_s))
            continue
        p = pos_true[k] + err[k]
        err_out[k] = err[k]
        lat, lon, alt = geodetic_from_ned(origin, p)
        after_outage = any(o.end_s <= t[k] < o.end_s + max(o.recovery_s, 1e-9) for o in outages)
        states.append("recovering" if after_outage else ("degraded" if rho[k] > 1e-6 else "ok"))
        g = GnssGeodetic(
            t_us=stamp_us, lat_deg=math.degrees(lat), lon_deg=math.degrees(lon), alt_m=alt,
            vel_ned_mps=vel_true[k] + vel_err[k], fix_type=fixes[k],
            hdop=round(float(hdop[k]), 2), vdop=round(float(vdop[k]), 2),
            h_acc_m=cfg.acc_scale * math.hypot(sig_h * float(scale[k]), fallback[k]),
            v_acc_m=cfg.acc_scale * math.hypot(sig_v * float(scale[k]), 1.5 * fallback[k]),
            vel_acc_mps=cfg.acc_scale * cfg.vel_white_h_mps * float(scale[k]), num_sats=int(sats[k]),
            age_s=cfg.latency_s)
        reports.append(g)
        last = g
    truth = GnssTruth(t_s=t, pos_ant_ned_m=pos_true, vel_ant_ned_mps=vel_true, pos_err_ned_m=err_out, rho=rho,
                      state=states)
    return reports, truth
