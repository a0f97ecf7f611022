"""Hypothesis properties of the quaternion helpers (estimator.quaternion) and the batched model kernels."""

from __future__ import annotations

import numpy as np
from hypothesis import example, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.spatial.transform import Rotation

from estimator import model as M
from estimator import quaternion as Q

finite = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False)
raw_quat = arrays(np.float64, (4,), elements=finite).filter(lambda q: float(q @ q) > 1e-3)
unit_quat = raw_quat.map(lambda q: q / np.linalg.norm(q))
vec3 = arrays(np.float64, (3,), elements=st.floats(-10.0, 10.0, allow_nan=False))
rotvec = arrays(np.float64, (3,), elements=st.floats(-3.0, 3.0, allow_nan=False)).filter(
    lambda r: float(np.linalg.norm(r)) < 3.1
)
euler = st.tuples(
    st.floats(-3.1, 3.1), st.floats(-1.5, 1.5), st.floats(-3.1, 3.1)
).map(lambda t: np.array(t))


def same_rotation(a: np.ndarray, b: np.ndarray, tol: float = 1e-9) -> bool:
    return bool(min(np.abs(a - b).max(), np.abs(a + b).max()) < tol)


@settings(max_examples=150, deadline=None)
@given(unit_quat, unit_quat, vec3)
def test_multiply_composes_rotations(a: np.ndarray, b: np.ndarray, v: np.ndarray) -> None:
    """rotate(a ⊗ b, v) == rotate(a, rotate(b, v)), and the product stays unit norm."""
    ab = Q.quat_multiply(a, b)
    assert abs(np.linalg.norm(ab) - 1.0) < 1e-12
    np.testing.assert_allclose(Q.quat_rotate(ab, v), Q.quat_rotate(a, Q.quat_rotate(b, v)), atol=1e-9)


@settings(max_examples=150, deadline=None)
@given(unit_quat, vec3)
def test_rotate_matches_dcm_eq14_and_scipy(q: np.ndarray, v: np.ndarray) -> None:
    """quat_rotate, eq. (14) DCM, the batched model kernels and scipy (xyzw) all agree."""
    c = Q.dcm_from_quat(q)
    np.testing.assert_allclose(c @ c.T, np.eye(3), atol=1e-12)
    assert abs(np.linalg.det(c) - 1.0) < 1e-12
    ref = Rotation.from_quat(Q.xyzw_from_wxyz(q)).apply(v)
    np.testing.assert_allclose(Q.quat_rotate(q, v), ref, atol=1e-9)
    np.testing.assert_allclose(c @ v, ref, atol=1e-9)
    np.testing.assert_allclose(M.dcm_batch(q[None])[0], c, atol=1e-12)
    np.testing.assert_allclose(M.rotate_batch(q[None], v[None])[0], ref, atol=1e-9)
    np.testing.assert_allclose(M.rotate_batch(q[None], v)[0], ref, atol=1e-9)
    np.testing.assert_allclose(Q.quat_rotate_inverse(q, Q.quat_rotate(q, v)), v, atol=1e-9)


@settings(max_examples=150, deadline=None)
@given(unit_quat)
def test_dcm_round_trip(q: np.ndarray) -> None:
    """quat_from_dcm(dcm_from_quat(q)) is q up to sign."""
    assert same_rotation(Q.quat_from_dcm(Q.dcm_from_quat(q)), q)


@settings(max_examples=150, deadline=None)
@given(raw_quat)
def test_scalar_order_round_trip(q: np.ndarray) -> None:
    """wxyz -> xyzw -> wxyz is the identity and matches scipy's scalar-last convention."""
    np.testing.assert_array_equal(Q.wxyz_from_xyzw(Q.xyzw_from_wxyz(q)), q)
    assert Q.xyzw_from_wxyz(q)[3] == q[0]


@settings(max_examples=150, deadline=None)
@given(rotvec)
def test_exp_log_round_trip(r: np.ndarray) -> None:
    """log(exp(r)) == r for |r| < pi; exp is unit norm; batched exp equals the scalar one."""
    q = Q.quat_exp(r)
    assert abs(np.linalg.norm(q) - 1.0) < 1e-12
    np.testing.assert_allclose(Q.quat_log(q), r, atol=1e-9)
    np.testing.assert_allclose(M.quat_exp_batch(r[None])[0], q, atol=1e-15)
    ref = Rotation.from_rotvec(r).as_quat()
    assert same_rotation(Q.wxyz_from_xyzw(ref), q)


@settings(max_examples=150, deadline=None)
@given(euler)
def test_euler_round_trip(e: np.ndarray) -> None:
    """Euler ZYX (roll, pitch, yaw) -> q -> Euler is the identity away from gimbal lock, matches scipy."""
    q = Q.quat_from_euler_zyx(e)
    np.testing.assert_allclose(Q.euler_zyx_from_quat(q), e, atol=1e-9)
    ref = Rotation.from_euler("ZYX", [e[2], e[1], e[0]]).as_quat()
    assert same_rotation(Q.wxyz_from_xyzw(ref), q)


@settings(max_examples=100, deadline=None)
@given(unit_quat, vec3)
def test_kernels_match_reference(q: np.ndarray, w: np.ndarray) -> None:
    """Batched right-multiply, Ξ and Ω(w) of eq. (16) agree with the Hamilton product."""
    p = Q.quat_exp(0.01 * w)
    np.testing.assert_allclose(M.quat_right_multiply(q[None], p[None])[0], Q.quat_multiply(q, p), atol=1e-14)
    np.testing.assert_allclose(Q.xi_matrix(q) @ w, Q.quat_multiply(q, np.r_[0.0, w]), atol=1e-12)
    np.testing.assert_allclose(Q.omega_matrix(w) @ q, Q.quat_multiply(q, np.r_[0.0, w]), atol=1e-12)
    xi = Q.xi_matrix(q)
    np.testing.assert_allclose(xi @ xi.T, np.eye(4) - np.outer(q, q), atol=1e-12)


@settings(max_examples=100, deadline=None)
@given(unit_quat, rotvec)
def test_attitude_residual_is_rotation_vector(q: np.ndarray, r: np.ndarray) -> None:
    """h_attitude(q ⊗ exp(r); q) returns r (body-frame error), for either sign of the measurement."""
    x = np.zeros((1, M.N_STATE))
    x[0, M.QUAT] = Q.quat_multiply(q, Q.quat_exp(r))
    np.testing.assert_allclose(M.h_attitude(x, q)[0], r, atol=1e-8)
    np.testing.assert_allclose(M.h_attitude(x, -q)[0], r, atol=1e-8)


@settings(max_examples=100, deadline=None)
@given(unit_quat, arrays(np.float64, (3,), elements=st.floats(0.01, 1.0)))
@example(np.array([0.5**0.5, 0.0, 0.5**0.5, 0.0]), np.array([0.01171875, 0.99414062, 0.8125]))  # pitch 90 deg
def test_small_angle_covariance_mapping(q: np.ndarray, sd: np.ndarray) -> None:
    """A body rotation-vector covariance mapped into quaternion form (dq = ½Ξ dθ) maps back exactly."""
    cov = np.diag(sd**2)
    xi = Q.xi_matrix(q)
    p_qq = 0.25 * xi @ cov @ xi.T + 1e-9 * np.outer(q, q)  # the norm-direction jitter drops out
    np.testing.assert_allclose(Q.rotvec_cov_from_quat_cov(q, p_qq), cov, atol=1e-12)
    ec = Q.euler_cov_from_rotvec_cov(q, cov)
    np.testing.assert_allclose(ec, ec.T, atol=1e-12)
    # positive semi-definite to rounding: relative to its largest eigenvalue, which near pitch +-90 deg
    # (E's tan(pitch) terms) reaches 1e12 (hypothesis found q = (0.707, 0, 0.707, 0): -1.9e-9 against 1.3e12)
    eig = np.linalg.eigvalsh(ec)
    assert eig.min() > -1e-12 * max(1.0, eig.max())


@settings(max_examples=50, deadline=None)
@given(unit_quat, vec3)
def test_propagation_keeps_unit_norm(q: np.ndarray, w: np.ndarray) -> None:
    """One process step keeps every sigma point's quaternion at unit norm (to 1e-12)."""
    X = np.zeros((5, M.N_STATE))
    X[:, M.QUAT] = q
    X[:, M.GYR_B] = np.linspace(-0.1, 0.1, 5)[:, None]
    out = M.propagate(X, np.array([0.0, 0.0, -9.8]), w, 0.01, np.array([0.0, 0.0, 9.8]))
    np.testing.assert_allclose(np.linalg.norm(out[:, M.QUAT], axis=1), 1.0, atol=1e-12)
