"""What the scripted autopilot plays: a simulated scenario or a real log, with its reference.

A :class:`ReplayInput` holds the sensor streams exactly as the autopilot would report them (IMU,
attitude, GNSS with any jamming already applied), the EKF origin it announces, and the reference the
estimates are scored against, expressed in the autopilot's own local frame convention:

- for a scenario, the simulator's truth (converted from the simulator's WGS84 tangent plane to the
  autopilot's convention through latitude/longitude, so a flat-earth ArduPilot frame is scored fairly);
- for a real log, the held-back real GNSS during each cut window (the logs have no better truth), and
  the real GNSS outside the windows.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Literal

import numpy as np

from estimator.geodesy import Convention, Origin, geodetic_from_ned, ned_from_geodetic
from estimator.types import AttitudeSample, BaroSample, FixType, FloatArray, GnssGeodetic, ImuSample

Autopilot = Literal["ardupilot", "px4"]


@dataclass(frozen=True, slots=True)
class Reference:
    """Reference trajectory in the autopilot's local NED frame (``t_us`` sorted)."""

    kind: Literal["truth", "gnss"]
    t_us: np.ndarray  # int64 (N,)
    pos_ned_m: FloatArray  # (N, 3)
    vel_ned_mps: FloatArray | None  # (N, 3) or None

    def pos_at(self, t_us: np.ndarray) -> FloatArray:
        """Linear interpolation of the reference position at ``t_us`` (NaN outside the span)."""
        t = np.asarray(t_us, dtype=np.float64)
        ref_t = self.t_us.astype(np.float64)
        out = np.column_stack([np.interp(t, ref_t, self.pos_ned_m[:, k]) for k in range(3)])
        out[(t < ref_t[0]) | (t > ref_t[-1])] = np.nan
        return out


@dataclass(slots=True)
class ReplayInput:
    name: str
    imu: list[ImuSample]
    attitude: list[AttitudeSample]
    gnss: list[GnssGeodetic]
    origin: Origin | None
    autopilot: Autopilot
    reference: Reference
    outages: list[tuple[int, int]]
    gnss_input_ned_m: FloatArray = field(default_factory=lambda: np.zeros((0, 4)))  # t_us, n, e, d of GNSS sent
    gnss_truth: list[GnssGeodetic] = field(default_factory=list)  # a real log's GNSS before the cut
    lever_arm_body_m: tuple[float, float, float] | None = None  # GNSS antenna in body FRD, when known
    # a simulated vehicle's IMU class and GNSS stamping lag (what its integrator would configure); None for a
    # real log, which runs on the service's defaults
    imu_class: str | None = None
    gnss_latency_s: float | None = None
    # the barometer as the autopilot streams it (SCALED_PRESSURE); empty when the source has none
    baro: list[BaroSample] = field(default_factory=list)

    def service_settings(self) -> dict[str, float | str]:
        """What an integrator would configure for this vehicle: the antenna lever arm, when known; for a
        simulated one also its IMU class and how late its GPS_RAW_INT is stamped."""
        out: dict[str, float | str] = {}
        if self.lever_arm_body_m is not None:
            x, y, z = self.lever_arm_body_m
            out.update({"frames.lever_arm_x_m": x, "frames.lever_arm_y_m": y, "frames.lever_arm_z_m": z})
        if self.imu_class is not None:
            out["filter.imu_class"] = self.imu_class
            if self.imu_class == "mti":
                # the simulated MTi's own attitude output, relayed as ATTITUDE_QUATERNION by the scripted
                # autopilot, which never fuses our estimate: an independent AHRS, fused as the paper does
                out["filter.autopilot_attitude"] = "always"
        if self.gnss_latency_s is not None:
            out["inputs.gps_delay_s"] = self.gnss_latency_s
        return out

    def service_args(self) -> list[str]:
        """:meth:`service_settings` as ``companion run --set`` arguments."""
        return [a for k, v in self.service_settings().items()
                for a in ("--set", f"{k}={v}" if isinstance(v, str) else f"{k}={v!r}")]

    @property
    def convention(self) -> Convention:
        return "ardupilot" if self.autopilot == "ardupilot" else "wgs84"

    @property
    def span_us(self) -> tuple[int, int]:
        return self.imu[0].t_us, self.imu[-1].t_us


def _gnss_as_ned(origin: Origin | None, gnss: list[GnssGeodetic], conv: Convention) -> FloatArray:
    if origin is None or not gnss:
        return np.zeros((0, 4))
    rows = []
    for g in gnss:
        if g.fix_type < FixType.FIX_3D and g.lat_deg == 0.0 and g.lon_deg == 0.0:
            continue
        p = ned_from_geodetic(origin, math.radians(g.lat_deg), math.radians(g.lon_deg), g.alt_m, conv)
        rows.append((g.t_us, *p))
    return np.array(rows, dtype=np.float64).reshape(-1, 4)


def from_scenario(name_or_path: str, *, seed: int = 1, autopilot: Autopilot = "ardupilot") -> ReplayInput:
    """Simulate a scenario (``sitl/scenarios/NAME.toml`` or a path) and wrap it for replay."""
    from sitl.scenario import load_scenario
    from sitl.sim import simulate

    scenario = load_scenario(name_or_path)
    flight = simulate(scenario, seed=seed)
    origin: Origin = flight.origin
    conv: Convention = "ardupilot" if autopilot == "ardupilot" else "wgs84"
    truth = flight.truth
    t_us = np.asarray(truth.t_us, dtype=np.int64)
    # Scoring at 50 Hz is plenty and keeps the geodetic conversion cheap.
    step = max(1, int(round(len(t_us) / max(1.0, (t_us[-1] - t_us[0]) / 1e6 * 50.0))))
    idx = np.arange(0, len(t_us), step)
    pos_sim = np.asarray(truth.pos_ned_m, dtype=np.float64)[idx]
    vel = np.asarray(truth.vel_ned_mps, dtype=np.float64)[idx]
    sim_conv: Convention = getattr(flight, "convention", "wgs84")
    if sim_conv == conv:
        pos_ref = pos_sim
    else:
        pos_ref = np.array(
            [ned_from_geodetic(origin, *geodetic_from_ned(origin, p, sim_conv), conv) for p in pos_sim]
        )
    ref = Reference("truth", t_us[idx], pos_ref, vel)
    name = Path(name_or_path).stem
    return ReplayInput(
        name=f"{name}#seed{seed}",
        imu=list(flight.imu),
        attitude=list(flight.ahrs),
        gnss=list(flight.gnss),
        origin=origin,
        autopilot=autopilot,
        reference=ref,
        outages=[(int(a), int(b)) for a, b in flight.outages],
        gnss_input_ned_m=_gnss_as_ned(origin, list(flight.gnss), conv),
        lever_arm_body_m=tuple(float(v) for v in flight.lever_arm_body_m),  # type: ignore[arg-type]
        imu_class="autopilot" if scenario.imu.cls == "autopilot" else "mti",
        gnss_latency_s=float(scenario.gnss.latency_s),
        baro=list(flight.baro),
    )


def parse_outage(text: str) -> tuple[float, float]:
    """``START:DURATION`` in seconds (log time), e.g. ``120:15``."""
    try:
        start_s, dur_s = (float(x) for x in text.split(":"))
    except ValueError as exc:
        raise ValueError(f"--outage expects START:DURATION in seconds, got {text!r}") from exc
    if not (math.isfinite(start_s) and math.isfinite(dur_s)) or dur_s <= 0:
        raise ValueError(f"--outage needs a finite start and a positive duration, got {text!r}")
    return start_s, dur_s


def jam_reports(
    reports: list[GnssGeodetic],
    windows_us: list[tuple[int, int]],
    *,
    ramp_s: float = 3.0,
    seed: int = 0,
) -> list[GnssGeodetic]:
    """Cut real GNSS reports the way a jammed receiver does (cf. the simulator's outage profiles).

    Before each window the DOP rises over ``ramp_s`` and noise grows; inside the window the receiver
    reports NO_FIX while repeating the last known position (as Lau et al. describe) with a large
    DOP; after the window DOP falls back over ``ramp_s``. Outside the ramps the reports are untouched.
    """
    rng = np.random.default_rng(seed)
    out: list[GnssGeodetic] = []
    last_good: GnssGeodetic | None = None
    ramp_us = int(ramp_s * 1e6)
    for g in reports:
        t = g.t_us
        inside = next(((a, b) for a, b in windows_us if a <= t < b), None)
        before = next(((a, b) for a, b in windows_us if a - ramp_us <= t < a), None)
        after = next(((a, b) for a, b in windows_us if b <= t < b + ramp_us), None)
        hdop = g.hdop if math.isfinite(g.hdop) else 1.2
        vdop = g.vdop if math.isfinite(g.vdop) else 1.8
        if inside is not None:
            frozen = last_good or g
            out.append(
                replace(
                    frozen,
                    t_us=t,
                    fix_type=FixType.NO_FIX,
                    hdop=25.0,
                    vdop=40.0,
                    h_acc_m=float("nan"),
                    v_acc_m=float("nan"),
                    vel_acc_mps=float("nan"),
                    vel_ned_mps=None if frozen.vel_ned_mps is None else np.asarray(frozen.vel_ned_mps),
                    num_sats=max(0, min(g.num_sats, 3)) if g.num_sats >= 0 else 3,
                )
            )
            continue
        if before is not None or after is not None:
            frac = (t - (before[0] - ramp_us)) / ramp_us if before else 1.0 - (t - after[1]) / ramp_us  # type: ignore[index]
            frac = float(np.clip(frac, 0.0, 1.0))
            scale = 1.0 + 6.0 * frac
            noise_m = 1.5 * frac * rng.standard_normal(2)
            dlat = noise_m[0] / 111_320.0
            dlon = noise_m[1] / (111_320.0 * max(math.cos(math.radians(g.lat_deg)), 0.01))
            g = replace(g, lat_deg=g.lat_deg + dlat, lon_deg=g.lon_deg + dlon, hdop=hdop * scale, vdop=vdop * scale)
        out.append(g)
        if g.fix_type >= FixType.FIX_3D:
            last_good = g
    return out


KNOWN_AUTOPILOT = {"ardupilot": "ardupilot", "px4": "px4"}


def from_log(
    path: str | Path, outages_s: list[tuple[float, float]], *, seed: int = 0, window_only: bool = True
) -> ReplayInput:
    """A real flight log with GNSS cut in ``outages_s`` windows (log time, seconds)."""
    from companion.logsource import read_log

    log = read_log(Path(path))
    autopilot: Autopilot = "px4" if log.autopilot == "px4" else "ardupilot"
    conv: Convention = "ardupilot" if autopilot == "ardupilot" else "wgs84"
    imu, att, gnss, baro = list(log.imu), list(log.attitude), list(log.gnss), list(log.baro)
    if window_only and log.window_us is not None:
        a, b = log.window_us
        # keep 1 s of lead-in before the usable window so the service can align
        imu = [s for s in imu if a - 1_000_000 <= s.t_us <= b]
        att = [s for s in att if a - 1_000_000 <= s.t_us <= b]
        gnss = [s for s in gnss if a - 1_000_000 <= s.t_us <= b]
        baro = [s for s in baro if a - 1_000_000 <= s.t_us <= b]
    if not imu or not gnss:
        raise ValueError(f"{path}: no IMU or GNSS data in the usable window")
    origin = log.origin
    if origin is None:
        first = next(g for g in gnss if g.fix_type >= FixType.FIX_3D)
        origin = Origin.from_deg(first.lat_deg, first.lon_deg, first.alt_m)
    windows_us = [(int(s * 1e6), int((s + d) * 1e6)) for s, d in outages_s]
    check_outages_inside(windows_us, (imu[0].t_us, imu[-1].t_us), Path(path).name)
    ref = reference_from_gnss(gnss, origin, conv)
    jammed = jam_reports(gnss, windows_us, seed=seed)
    return ReplayInput(
        name=Path(path).stem,
        imu=imu,
        attitude=att,
        gnss=jammed,
        origin=origin,
        autopilot=autopilot,
        reference=ref,
        outages=windows_us,
        gnss_input_ned_m=_gnss_as_ned(origin, jammed, conv),
        gnss_truth=gnss,
        baro=baro,  # the autopilot's barometer, never cut: it is the vertical aid through the outage
    )


def check_outages_inside(windows_us: list[tuple[int, int]], span_us: tuple[int, int], name: str) -> None:
    """ValueError, with the data's span on the log clock, for a window not wholly inside it: a cut past
    the record's end (or before its start) has nothing to score and would give a row of NaN."""
    a0, b0 = span_us
    for a, b in windows_us:
        if a < a0 or b > b0:
            raise ValueError(
                f"--outage {a / 1e6:g}:{(b - a) / 1e6:g} ({a / 1e6:g}-{b / 1e6:g} s on the log clock) is not inside "
                f"the data replayed from {name}: {a0 / 1e6:.2f}-{b0 / 1e6:.2f} s on the log clock; choose START >= "
                f"{a0 / 1e6:.2f} and START + DURATION <= {b0 / 1e6:.2f}"
            )


def reference_from_gnss(gnss: list[GnssGeodetic], origin: Origin, conv: Convention) -> Reference:
    """The real GNSS track (3-D fixes only) as a reference in the ``conv`` local frame of ``origin``."""
    good = [g for g in gnss if g.fix_type >= FixType.FIX_3D]
    if not good:
        raise ValueError("no 3-D GNSS fix to use as the reference")
    rows = [
        (g.t_us, *ned_from_geodetic(origin, math.radians(g.lat_deg), math.radians(g.lon_deg), g.alt_m, conv))
        for g in good
    ]
    arr = np.array(rows, dtype=np.float64)
    vel = np.array([np.full(3, np.nan) if g.vel_ned_mps is None else np.asarray(g.vel_ned_mps, dtype=float)
                    for g in good])
    return Reference("gnss", arr[:, 0].astype(np.int64), arr[:, 1:], vel)


def load_source(
    source: str, *, outages_s: list[tuple[float, float]], seed: int, autopilot: Autopilot | None
) -> ReplayInput:
    """A scenario name/TOML path, or a real log (.bin, .tlog, .ulg, InertialNav .zip, CSV folder)."""
    p = Path(source)
    is_log = p.suffix.lower() in {".bin", ".tlog", ".ulg", ".zip", ".csv"} or p.is_dir()
    if is_log:
        if not outages_s:
            raise ValueError("a real log needs at least one --outage START:DURATION to cut the GNSS")
        return from_log(p, outages_s, seed=seed)
    if outages_s:
        raise ValueError("--outage applies to real logs; a scenario file defines its own outage windows")
    return from_scenario(source, seed=seed, autopilot=autopilot or "ardupilot")
