"""Barometer model: the autopilot's static-pressure altitude, as ArduPilot streams it in SCALED_PRESSURE.

Samples (``BaroConfig``) at ``rate_hz`` on the IMU's clock (sample ``k`` at ``start_time_s + k / rate_hz``,
the IMU's first instant), as ISA pressure altitude (m, up; ``estimator.baro``):

    alt = h_true + offset + b_rw(t) + k_v |v_h|^2 + n_white, quantised to SCALED_PRESSURE's float32 hPa

- ``h_true``: the true height of the IMU above MSL (the geodetic height of the truth, the same height the
  GNSS reports are made from; it differs from ``origin alt - down`` by the Earth's curvature, 8 cm at 1 km).
  The simulated atmosphere is the ISA itself, so the pressure altitude of the true static pressure is that
  height; a real atmosphere 15 K off ISA scales height differences by 5 %, which is not modelled;
- ``offset``: constant per seed, N(0, ``offset_sigma_m``), default 5 m: a barometer never agrees with the
  GNSS height (QNH, sensor calibration, the downwash's mean pressure at the static port). The service has to
  estimate it (its barometer bias state); a simulator whose baro matched GNSS height would flatter it;
- ``b_rw``: random walk from zero, ``bias_rw_m_rts`` m/sqrt(s) (weather and sensor temperature drift);
- ``k_v |v_h|^2``: static-port error in forward flight, proportional to the dynamic pressure, with
  ``|v_h|`` the horizontal speed (the simulator has no wind, so ground speed is airspeed). A positive
  ``speed_coef_m_per_mps_sq`` (default 0.01, 1 m at 10 m/s) reads **high**: the port sees a static pressure
  below ambient, as multirotor and helicopter logs show. In ArduPilot's terms (``BAROn_WCF_FWD``, "the ratio
  of static pressure error to dynamic pressure ... if the baro height estimate rises during forwards flight,
  then this will be a negative number") the default is ``-k_v rho g / (rho / 2) = -2 g k_v`` = -0.2. The term
  is correlated with the manoeuvre, so a filter cannot average it away: it shows in any outage in cruise;
- ``n_white``: Gaussian, ``noise_m`` 1-sigma per sample (default 0.3 m: an MS5611 on a Pixhawk in a
  helicopter's downwash and vibration);
- quantisation: the altitude is converted to pressure (ISA), rounded to the float32 hPa that SCALED_PRESSURE's
  ``press_abs`` carries and converted back, so the samples are exactly what the service decodes from the
  replay's messages (``sitl.replay.build_timeline`` re-encodes them to the same float32). Near sea level that
  is 6e-5 hPa, 0.5 mm: far below the noise; it is there for exactness, not as an error source.

The barometer is independent of the GNSS: jamming does not touch it, so it keeps running through every
outage (the vertical aid of issue 14 point 5). Each component draws from its own child stream of ``rng``, so
changing one parameter (or the rate) leaves the others' draws alone.

ArduPilot's SITL barometer (``libraries/AP_Baro/AP_Baro_SITL.cpp``, parameters ``SIM_BARO_*`` from
``SIM::BaroParm`` in ``libraries/SITL``), and how this one compares:

============================  ============================================  ==========================================
effect                        ArduPilot SITL                                here
============================  ============================================  ==========================================
rate                          100 Hz sensor (10 ms timer); GCS gets         20 Hz (``rate_hz``): what reaches a
                              SCALED_PRESSURE at the ``SRn_RAW_SENS`` rate  companion over MAVLink
white noise                   ``SIM_BARO_RND`` (default 0.2 m) x            Gaussian, 0.3 m 1-sigma
                              ``rand_float()``: **uniform** in +-0.2 m,
                              1-sigma 0.2 / sqrt(3) = 0.12 m
drift                         ``SIM_BARO_DRIFT`` m/s, a deterministic       random walk 0.02 m/sqrt(s) (zero mean:
                              linear ramp (default 0)                       0.2 m in 100 s, 1.2 m in an hour)
offset to the true height     none (baro and GPS agree; AP zeroes the baro  N(0, 5 m) per seed
                              at boot, so it rarely matters there)
forward-flight error          ``SIM_BARO_WCF_FWD/BAK/RGT/LFT/UP/DN``:       ``k_v |v_h|^2`` on horizontal speed,
                              per body-axis coefficient x dynamic pressure  default 1 m at 10 m/s (WCF_FWD -0.2)
                              of the airspeed (default 0)
rotor wash                    ``SIM_BARO_PWASH`` (newer firmware): a bias   the mean wash is part of the offset
                              that follows the motor command
temperature                   board warm-up (``SIM_TEMP_*``) moving the     the random walk stands for it
                              pressure (``SIM_TEMP_BFACTOR``)
glitch                        ``SIM_BARO_GLITCH`` m: a step added to every  not modelled (a fault: ``sitl.faults``
                              reading while set                             is the place for it)
disable / freeze / delay      ``SIM_BARO_DISABLE``, ``_FREEZE``, ``_DELAY``  ``enabled = false`` gives no samples;
                              (ms)                                          no freeze, no delay (stamped at the
                                                                            sample instant)
============================  ============================================  ==========================================
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from estimator.baro import pressure_altitude_m, pressure_pa
from estimator.geodesy import Origin, geodetic_from_ned
from estimator.types import BaroSample
from sitl.imu_model import random_walk
from sitl.scenario import BaroConfig

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class BaroTruth:
    """Per-sample truth and error components behind the barometer stream, for tests and plots."""

    t_s: FloatArray  # sample times (flight seconds)
    height_m: FloatArray  # true height above MSL (geodetic height of the IMU), m
    offset_m: float  # constant offset drawn for this seed
    bias_rw_m: FloatArray  # random-walk part of the bias (starts at 0)
    speed_err_m: FloatArray  # static-port error k_v |v_h|^2
    noise_m: FloatArray  # white noise
    alt_m: FloatArray  # the reported pressure altitude (after quantisation)


def quantise_scaled_pressure(alt_m: float) -> float:
    """The pressure altitude that survives SCALED_PRESSURE: ISA pressure rounded to float32 hPa and back."""
    press_hpa = float(np.float32(pressure_pa(alt_m) / 100.0))
    return pressure_altitude_m(press_hpa * 100.0)


def simulate_baro(
    rng: np.random.Generator,
    cfg: BaroConfig,
    duration_s: float,
    start_time_s: float,
    origin: Origin,
    truth: Callable[[FloatArray], tuple[FloatArray, FloatArray]],
) -> tuple[list[BaroSample], BaroTruth]:
    """Barometer samples over the flight. ``truth(t_s) -> (pos_ned_m (N,3), vel_ned_mps (N,3))`` of the IMU."""
    if not cfg.enabled:
        empty = np.zeros(0)
        return [], BaroTruth(t_s=empty, height_m=empty, offset_m=0.0, bias_rw_m=empty, speed_err_m=empty,
                             noise_m=empty, alt_m=empty)
    n = int(math.floor(duration_s * cfg.rate_hz + 1e-9)) + 1
    t0_us = round(start_time_s * 1e6)
    t_us = t0_us + np.rint(np.arange(n) * (1e6 / cfg.rate_hz)).astype(np.int64)
    t_s = (t_us - t0_us) * 1e-6
    pos, vel = truth(t_s)
    height = np.array([geodetic_from_ned(origin, p)[2] for p in pos])
    r_off, r_rw, r_white = rng.spawn(3)
    offset = float(r_off.standard_normal()) * cfg.offset_sigma_m
    bias_rw = random_walk(r_rw, n, 1.0 / cfg.rate_hz, cfg.bias_rw_m_rts, dims=1)[:, 0]
    speed_err = cfg.speed_coef_m_per_mps_sq * (vel[:, 0] ** 2 + vel[:, 1] ** 2)
    noise = r_white.standard_normal(n) * cfg.noise_m
    raw = height + offset + bias_rw + speed_err + noise
    alt = np.array([quantise_scaled_pressure(float(a)) for a in raw])
    samples = [BaroSample(int(t_us[k]), float(alt[k])) for k in range(n)]
    return samples, BaroTruth(t_s=t_s, height_m=height, offset_m=offset, bias_rw_m=bias_rw, speed_err_m=speed_err,
                              noise_m=noise, alt_m=alt)
