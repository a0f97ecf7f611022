"""Geodetic <-> local NED conversions about an origin (pure numerics).

Two conventions are provided because the autopilots differ:

- ``"wgs84"``: the exact local tangent plane (ECEF difference rotated into NED at the origin);
  this is what PX4's map projection approximates closely at short range.
- ``"ardupilot"``: ArduPilot's flat-earth offsets (``Location::get_distance_NE``): 0.011131884502145034 m
  per 1e-7 degree of latitude, longitude scaled by the cosine of the mid latitude, altitude difference
  as down. Positions sent to an ArduPilot must use this one or they step at each source switch
  (protocols.md section 6.1).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from estimator.types import FloatArray, GnssFix, GnssGeodetic

WGS84_A_M = 6378137.0
WGS84_F = 1.0 / 298.257223563
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)
EARTH_RATE_RADPS = 7.2921151467e-5

# ArduPilot AP_Common/Location.cpp: LOCATION_SCALING_FACTOR (m per 1e-7 deg of latitude)
ARDUPILOT_M_PER_DEGE7 = 0.011131884502145034

Convention = Literal["wgs84", "ardupilot"]


def _ecef_from_geodetic(lat_rad: float, lon_rad: float, alt_m: float) -> FloatArray:
    s, c = math.sin(lat_rad), math.cos(lat_rad)
    n = WGS84_A_M / math.sqrt(1.0 - WGS84_E2 * s * s)
    return np.array(
        [
            (n + alt_m) * c * math.cos(lon_rad),
            (n + alt_m) * c * math.sin(lon_rad),
            (n * (1.0 - WGS84_E2) + alt_m) * s,
        ]
    )


def _rot_ned_from_ecef(lat_rad: float, lon_rad: float) -> FloatArray:
    sl, cl = math.sin(lat_rad), math.cos(lat_rad)
    so, co = math.sin(lon_rad), math.cos(lon_rad)
    return np.array(
        [
            [-sl * co, -sl * so, cl],
            [-so, co, 0.0],
            [-cl * co, -cl * so, -sl],
        ]
    )


def _geodetic_from_ecef(p: FloatArray) -> tuple[float, float, float]:
    """Bowring/iterative inverse; converges to < 1e-9 rad in a few iterations near the surface."""
    x, y, z = float(p[0]), float(p[1]), float(p[2])
    lon = math.atan2(y, x)
    r = math.hypot(x, y)
    lat = math.atan2(z, r * (1.0 - WGS84_E2))
    alt = 0.0
    for _ in range(8):
        s = math.sin(lat)
        n = WGS84_A_M / math.sqrt(1.0 - WGS84_E2 * s * s)
        alt = r / math.cos(lat) - n if abs(lat) < math.radians(80) else z / s - n * (1.0 - WGS84_E2)
        lat = math.atan2(z, r * (1.0 - WGS84_E2 * n / (n + alt)))
    return lat, lon, alt


@dataclass(frozen=True, slots=True)
class Origin:
    """The local frame's origin: WGS84 latitude/longitude (rad) and altitude (m, MSL datum as given)."""

    lat_rad: float
    lon_rad: float
    alt_m: float

    @classmethod
    def from_deg(cls, lat_deg: float, lon_deg: float, alt_m: float) -> Origin:
        return cls(math.radians(lat_deg), math.radians(lon_deg), alt_m)


def ned_from_geodetic(
    origin: Origin, lat_rad: float, lon_rad: float, alt_m: float, convention: Convention = "wgs84"
) -> FloatArray:
    """Position of (lat, lon, alt) in the origin's local NED frame, metres."""
    if convention == "ardupilot":
        dlat_e7 = math.degrees(lat_rad - origin.lat_rad) * 1e7
        dlon_e7 = math.degrees(_wrap_pi(lon_rad - origin.lon_rad)) * 1e7
        scale = max(math.cos(0.5 * (lat_rad + origin.lat_rad)), 0.01)
        return np.array(
            [dlat_e7 * ARDUPILOT_M_PER_DEGE7, dlon_e7 * ARDUPILOT_M_PER_DEGE7 * scale, origin.alt_m - alt_m]
        )
    d = _ecef_from_geodetic(lat_rad, lon_rad, alt_m) - _ecef_from_geodetic(
        origin.lat_rad, origin.lon_rad, origin.alt_m
    )
    out: FloatArray = _rot_ned_from_ecef(origin.lat_rad, origin.lon_rad) @ d
    return out


def geodetic_from_ned(
    origin: Origin, pos_ned_m: FloatArray, convention: Convention = "wgs84"
) -> tuple[float, float, float]:
    """Inverse of :func:`ned_from_geodetic`: (lat_rad, lon_rad, alt_m)."""
    if convention == "ardupilot":
        lat = origin.lat_rad + math.radians(float(pos_ned_m[0]) / ARDUPILOT_M_PER_DEGE7 * 1e-7)
        scale = max(math.cos(0.5 * (lat + origin.lat_rad)), 0.01)
        lon = origin.lon_rad + math.radians(float(pos_ned_m[1]) / (ARDUPILOT_M_PER_DEGE7 * scale) * 1e-7)
        return lat, _wrap_pi(lon), origin.alt_m - float(pos_ned_m[2])
    ecef = _ecef_from_geodetic(origin.lat_rad, origin.lon_rad, origin.alt_m) + _rot_ned_from_ecef(
        origin.lat_rad, origin.lon_rad
    ).T @ np.asarray(pos_ned_m, dtype=float)
    return _geodetic_from_ecef(ecef)


def earth_rate_ned_radps(lat_rad: float) -> FloatArray:
    """omega_e^n of Lau et al. eq. (18): Earth rate expressed in NED at latitude ``lat_rad``."""
    return np.array([EARTH_RATE_RADPS * math.cos(lat_rad), 0.0, -EARTH_RATE_RADPS * math.sin(lat_rad)])


def gravity_mps2(lat_rad: float, alt_m: float = 0.0) -> float:
    """Normal gravity magnitude (WGS84 Somigliana with free-air correction), m/s^2."""
    s2 = math.sin(lat_rad) ** 2
    g0 = 9.7803253359 * (1 + 0.00193185265241 * s2) / math.sqrt(1 - WGS84_E2 * s2)
    return g0 - 3.086e-6 * alt_m


def _wrap_pi(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def fix_from_geodetic(origin: Origin, g: GnssGeodetic, convention: Convention = "wgs84") -> GnssFix:
    """The local-frame :class:`GnssFix` of a geodetic report (same time, quality figures and velocity)."""
    pos = ned_from_geodetic(origin, math.radians(g.lat_deg), math.radians(g.lon_deg), g.alt_m, convention)
    return GnssFix(
        t_us=g.t_us,
        pos_ned_m=pos,
        vel_ned_mps=None if g.vel_ned_mps is None else np.asarray(g.vel_ned_mps, dtype=float),
        fix_type=g.fix_type,
        hdop=g.hdop,
        vdop=g.vdop,
        h_acc_m=g.h_acc_m,
        v_acc_m=g.v_acc_m,
        vel_acc_mps=g.vel_acc_mps,
        num_sats=g.num_sats,
        age_s=g.age_s,
    )
