"""Hypothesis properties of the frame helpers: geodetic <-> NED, earth rate, Euler/covariance frames."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from estimator.geodesy import EARTH_RATE_RADPS, Origin, earth_rate_ned_radps, geodetic_from_ned, ned_from_geodetic
from estimator.quaternion import dcm_from_quat, euler_zyx_from_quat, quat_from_euler_zyx

lat = st.floats(-80.0, 80.0)
lon = st.floats(-179.0, 179.0)
offset = arrays(np.float64, (3,), elements=st.floats(-5000.0, 5000.0, allow_nan=False))


@settings(max_examples=100, deadline=None)
@given(lat, lon, st.floats(-100.0, 3000.0), offset, st.sampled_from(["wgs84", "ardupilot"]))
def test_ned_geodetic_round_trip(lat_deg: float, lon_deg: float, alt: float, d: np.ndarray, conv: str) -> None:
    """geodetic_from_ned(ned_from_geodetic(.)) returns the NED offset to 1 mm in both conventions."""
    o = Origin.from_deg(lat_deg, lon_deg, alt)
    la, lo, al = geodetic_from_ned(o, d, conv)  # type: ignore[arg-type]
    back = ned_from_geodetic(o, la, lo, al, conv)  # type: ignore[arg-type]
    np.testing.assert_allclose(back, d, atol=1e-3)


@settings(max_examples=100, deadline=None)
@given(lat)
def test_earth_rate_eq18(lat_deg: float) -> None:
    """omega_e^n of eq. (18): the earth-rate magnitude, no east part, north Ω cos(lat) and down -Ω sin(lat):
    the earth's axis points north and, in the northern hemisphere, up (-D); down in the southern."""
    phi = math.radians(lat_deg)
    w = earth_rate_ned_radps(phi)
    assert abs(np.linalg.norm(w) - EARTH_RATE_RADPS) < 1e-15
    assert w[1] == 0.0 and w[0] >= 0.0
    np.testing.assert_allclose(w, [EARTH_RATE_RADPS * math.cos(phi), 0.0, -EARTH_RATE_RADPS * math.sin(phi)],
                               rtol=0, atol=1e-18)
    if abs(lat_deg) > 1e-3:
        assert math.copysign(1.0, w[2]) == -math.copysign(1.0, lat_deg)  # up in the north, down in the south


@settings(max_examples=100, deadline=None)
@given(st.floats(-3.1, 3.1), st.floats(-1.5, 1.5), st.floats(-3.1, 3.1))
def test_body_axes_in_ned(roll: float, pitch: float, yaw: float) -> None:
    """The body x axis (FRD forward) maps to NED as (cos p cos y, cos p sin y, -sin p) for ZYX Euler."""
    q = quat_from_euler_zyx(np.array([roll, pitch, yaw]))
    fwd = dcm_from_quat(q)[:, 0]
    exp = np.array([math.cos(pitch) * math.cos(yaw), math.cos(pitch) * math.sin(yaw), -math.sin(pitch)])
    np.testing.assert_allclose(fwd, exp, atol=1e-12)
    np.testing.assert_allclose(euler_zyx_from_quat(q), [roll, pitch, yaw], atol=1e-9)
