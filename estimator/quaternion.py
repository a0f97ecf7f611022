"""Quaternion and attitude helpers: the one module for every attitude conversion.

Conventions:
- quaternions are scalar first, ``wxyz`` (MAVLink order); scipy's ``Rotation`` uses ``xyzw``:
  convert only with :func:`wxyz_from_xyzw` / :func:`xyzw_from_wxyz`;
- ``q_ned_from_body`` rotates a body (FRD) vector into NED: ``v_ned = rotate(q, v_body)``;
  its matrix is Lau et al. eq. (14), ``C_b^n``;
- Euler angles are ZYX (yaw, then pitch, then roll), returned as ``(roll, pitch, yaw)`` in rad;
- small attitude errors are body-frame rotation vectors: ``q_true = q_est ⊗ exp(dtheta_body)``.

Every function accepts a single quaternion/vector (shape ``(4,)``/``(3,)``) or a batch of rows
(``(N, 4)``/``(N, 3)``) and returns the matching shape; no Python loops over rows.
"""

from __future__ import annotations

import numpy as np

from estimator.types import FloatArray

__all__ = [
    "dcm_from_quat",
    "euler_cov_from_rotvec_cov",
    "euler_rate_matrix",
    "euler_zyx_from_quat",
    "normalize",
    "omega_matrix",
    "quat_conj",
    "quat_exp",
    "quat_from_dcm",
    "quat_from_euler_zyx",
    "quat_log",
    "quat_multiply",
    "quat_rotate",
    "quat_rotate_inverse",
    "rotvec_cov_from_quat_cov",
    "wxyz_from_xyzw",
    "xi_matrix",
    "xyzw_from_wxyz",
]


def _f(a: FloatArray | list[float] | tuple[float, ...]) -> FloatArray:
    return np.asarray(a, dtype=np.float64)


def wxyz_from_xyzw(q_xyzw: FloatArray) -> FloatArray:
    """scipy order (scalar last) -> MAVLink/our order (scalar first)."""
    q = _f(q_xyzw)
    return np.concatenate([q[..., 3:4], q[..., 0:3]], axis=-1)


def xyzw_from_wxyz(q_wxyz: FloatArray) -> FloatArray:
    """Our order (scalar first) -> scipy order (scalar last)."""
    q = _f(q_wxyz)
    return np.concatenate([q[..., 1:4], q[..., 0:1]], axis=-1)


def normalize(q: FloatArray) -> FloatArray:
    """Unit quaternion(s) with a non-negative scalar part (the canonical sign)."""
    q = _f(q)
    n = np.sqrt(np.sum(q * q, axis=-1, keepdims=True))
    out: FloatArray = q / n
    return np.where(out[..., 0:1] < 0.0, -out, out)


def quat_conj(q: FloatArray) -> FloatArray:
    """Conjugate (the inverse rotation for a unit quaternion)."""
    out = _f(q).copy()
    out[..., 1:] *= -1.0
    return out


def quat_multiply(a: FloatArray, b: FloatArray) -> FloatArray:
    """Hamilton product ``a ⊗ b`` (rotate by ``b`` first, then ``a``)."""
    a, b = _f(a), _f(b)
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def _cross(u: FloatArray, v: FloatArray) -> FloatArray:
    return np.stack(
        [
            u[..., 1] * v[..., 2] - u[..., 2] * v[..., 1],
            u[..., 2] * v[..., 0] - u[..., 0] * v[..., 2],
            u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0],
        ],
        axis=-1,
    )


def quat_rotate(q: FloatArray, v: FloatArray) -> FloatArray:
    """``C(q) v``: a body vector into the reference frame (v + 2w(u×v) + 2u×(u×v))."""
    q, v = _f(q), _f(v)
    u = q[..., 1:4]
    t = 2.0 * _cross(u, v)
    return v + q[..., 0:1] * t + _cross(u, t)


def quat_rotate_inverse(q: FloatArray, v: FloatArray) -> FloatArray:
    """``C(q)^T v``: a reference-frame vector into the body frame."""
    return quat_rotate(quat_conj(q), v)


def dcm_from_quat(q: FloatArray) -> FloatArray:
    """Lau et al. eq. (14): C_b^n from q = [e0 e1 e2 e3]; shape (..., 3, 3)."""
    q = _f(q)
    e0, e1, e2, e3 = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    rows = [
        [0.5 - e2 * e2 - e3 * e3, e1 * e2 - e0 * e3, e1 * e3 + e0 * e2],
        [e1 * e2 + e0 * e3, 0.5 - e1 * e1 - e3 * e3, e2 * e3 - e0 * e1],
        [e1 * e3 - e0 * e2, e2 * e3 + e0 * e1, 0.5 - e1 * e1 - e2 * e2],
    ]
    return 2.0 * np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)


def quat_from_dcm(c: FloatArray) -> FloatArray:
    """Inverse of :func:`dcm_from_quat` (Shepperd's method, numerically safe for every angle)."""
    c = _f(c)
    single = c.ndim == 2
    m = c.reshape(-1, 3, 3)
    tr = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    cand = np.stack([tr, m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]], axis=-1)
    k = np.argmax(cand, axis=-1)
    out = np.empty((m.shape[0], 4))
    for case in range(4):  # four branches, vectorised over rows (not a loop over rows)
        sel = k == case
        if not np.any(sel):
            continue
        s = m[sel]
        if case == 0:
            r = np.sqrt(1.0 + tr[sel]) * 2.0
            out[sel] = np.stack(
                [0.25 * r, (s[:, 2, 1] - s[:, 1, 2]) / r, (s[:, 0, 2] - s[:, 2, 0]) / r,
                 (s[:, 1, 0] - s[:, 0, 1]) / r], axis=-1)
        elif case == 1:
            r = np.sqrt(1.0 + s[:, 0, 0] - s[:, 1, 1] - s[:, 2, 2]) * 2.0
            out[sel] = np.stack(
                [(s[:, 2, 1] - s[:, 1, 2]) / r, 0.25 * r, (s[:, 0, 1] + s[:, 1, 0]) / r,
                 (s[:, 0, 2] + s[:, 2, 0]) / r], axis=-1)
        elif case == 2:
            r = np.sqrt(1.0 + s[:, 1, 1] - s[:, 0, 0] - s[:, 2, 2]) * 2.0
            out[sel] = np.stack(
                [(s[:, 0, 2] - s[:, 2, 0]) / r, (s[:, 0, 1] + s[:, 1, 0]) / r, 0.25 * r,
                 (s[:, 1, 2] + s[:, 2, 1]) / r], axis=-1)
        else:
            r = np.sqrt(1.0 + s[:, 2, 2] - s[:, 0, 0] - s[:, 1, 1]) * 2.0
            out[sel] = np.stack(
                [(s[:, 1, 0] - s[:, 0, 1]) / r, (s[:, 0, 2] + s[:, 2, 0]) / r,
                 (s[:, 1, 2] + s[:, 2, 1]) / r, 0.25 * r], axis=-1)
    res = normalize(out)
    return res[0] if single else res


def quat_exp(rotvec: FloatArray) -> FloatArray:
    """Exponential map: the unit quaternion of rotation vector ``rotvec`` (rad), exact for any angle.

    This is the closed-form solution of Lau et al. eqs. (15)-(16) over one step with constant rate:
    ``q(t+dt) = q(t) ⊗ exp(omega_bar dt)``.
    """
    r = _f(rotvec)
    theta = np.sqrt(np.sum(r * r, axis=-1, keepdims=True))
    half = 0.5 * theta
    # sin(half)/theta = 0.5 * sinc(half/pi) (numpy's sinc is sin(pi x)/(pi x)): no 0/0 at rest
    k = 0.5 * np.sinc(half / np.pi)
    return np.concatenate([np.cos(half), k * r], axis=-1)


def quat_log(q: FloatArray) -> FloatArray:
    """Rotation vector (rad) of a unit quaternion, angle in [0, pi] (sign-canonical)."""
    q = normalize(q)
    v = q[..., 1:4]
    s = np.sqrt(np.sum(v * v, axis=-1, keepdims=True))
    angle = 2.0 * np.arctan2(s, q[..., 0:1])
    # angle / s -> 2 as s -> 0 (w -> 1)
    scale = np.where(s > 1e-12, angle / np.where(s > 1e-12, s, 1.0), 2.0 / np.maximum(q[..., 0:1], 1e-300))
    out: FloatArray = scale * v
    return out


def omega_matrix(omega_body_radps: FloatArray) -> FloatArray:
    """Lau et al. eq. (16) written for scalar-first q: ``q_dot = 0.5 * Omega(w) q`` = ``0.5 q ⊗ [0, w]``.

    (The paper's printed matrix uses the transposed sign pattern of ref. [28]; this is the form that
    matches eq. (14) with a body-frame rate, verified against :func:`quat_multiply` in the tests.)
    """
    w = _f(omega_body_radps)
    p, q, r = w[..., 0], w[..., 1], w[..., 2]
    z = np.zeros_like(p)
    return np.stack(
        [
            np.stack([z, -p, -q, -r], axis=-1),
            np.stack([p, z, r, -q], axis=-1),
            np.stack([q, -r, z, p], axis=-1),
            np.stack([r, q, -p, z], axis=-1),
        ],
        axis=-2,
    )


def xi_matrix(q: FloatArray) -> FloatArray:
    """Ξ(q), shape (..., 4, 3): ``q ⊗ [0, v] = Ξ(q) v``; a small body rotation dθ moves q by 0.5 Ξ dθ."""
    q = _f(q)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        [
            np.stack([-x, -y, -z], axis=-1),
            np.stack([w, -z, y], axis=-1),
            np.stack([z, w, -x], axis=-1),
            np.stack([-y, x, w], axis=-1),
        ],
        axis=-2,
    )


def euler_zyx_from_quat(q: FloatArray) -> FloatArray:
    """(roll, pitch, yaw) in rad, ZYX convention; pitch clipped to [-pi/2, pi/2]."""
    q = _f(q)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    n2 = w * w + x * x + y * y + z * z
    roll = np.arctan2(2.0 * (w * x + y * z), n2 - 2.0 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2.0 * (w * y - z * x) / n2, -1.0, 1.0))
    yaw = np.arctan2(2.0 * (w * z + x * y), n2 - 2.0 * (y * y + z * z))
    return np.stack([roll, pitch, yaw], axis=-1)


def quat_from_euler_zyx(euler_rad: FloatArray) -> FloatArray:
    """q_ned_from_body for (roll, pitch, yaw) in rad, ZYX convention (canonical sign)."""
    e = _f(euler_rad)
    cr, sr = np.cos(0.5 * e[..., 0]), np.sin(0.5 * e[..., 0])
    cp, sp = np.cos(0.5 * e[..., 1]), np.sin(0.5 * e[..., 1])
    cy, sy = np.cos(0.5 * e[..., 2]), np.sin(0.5 * e[..., 2])
    q = np.stack(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ],
        axis=-1,
    )
    return normalize(q)


def euler_rate_matrix(euler_rad: FloatArray) -> FloatArray:
    """E such that d(roll, pitch, yaw) = E dθ_body (ZYX kinematics); singular at pitch = ±90°."""
    e = _f(euler_rad)
    sr, cr = np.sin(e[..., 0]), np.cos(e[..., 0])
    cp = np.cos(e[..., 1])
    cp = np.where(np.abs(cp) < 1e-6, np.copysign(1e-6, cp), cp)
    tp = np.sin(e[..., 1]) / cp
    one, zero = np.ones_like(sr), np.zeros_like(sr)
    return np.stack(
        [
            np.stack([one, sr * tp, cr * tp], axis=-1),
            np.stack([zero, cr, -sr], axis=-1),
            np.stack([zero, sr / cp, cr / cp], axis=-1),
        ],
        axis=-2,
    )


def rotvec_cov_from_quat_cov(q: FloatArray, p_qq: FloatArray) -> FloatArray:
    """Small-angle mapping of a 4x4 quaternion covariance to the 3x3 body rotation-vector covariance.

    dθ = 2 Ξ(q)^T dq, so Σ_θ = 4 Ξ^T P_qq Ξ (the norm direction, which is not a rotation, drops out).
    """
    xi = xi_matrix(q)
    out: FloatArray = 4.0 * np.swapaxes(xi, -1, -2) @ _f(p_qq) @ xi
    return out


def euler_cov_from_rotvec_cov(q: FloatArray, cov_rotvec: FloatArray) -> FloatArray:
    """Roll/pitch/yaw covariance (rad^2) from a body rotation-vector covariance: E Σ E^T."""
    e = euler_rate_matrix(euler_zyx_from_quat(q))
    out: FloatArray = e @ _f(cov_rotvec) @ np.swapaxes(e, -1, -2)
    return out
