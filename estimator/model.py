"""The navigation model of Lau et al.: 19-state layout, batched process and measurement functions.

State (rows of the sigma-point batch, columns below; units SI, frames per ``estimator.types``):

====== ========= ======================================================================
slice  columns   meaning
====== ========= ======================================================================
POS    0:3       p, position of the IMU in NED, m
VEL    3:6       v, velocity of the IMU in NED, m/s
QUAT   6:10      q_ned_from_body, wxyz (additive in the filter; the mean is renormalised every
                 step, sigma points keep their norm and every use normalises them)
ACC_B  10:13     a_b, accelerometer random-walk bias, body, m/s^2 (eqs. 8-9)
ACC_W  13:16     a_w, acceleration white noise bias, body, m/s^2 (eqs. 10-11); dimensionless
                 scale factor in the AS variant
GYR_B  16:19     omega_b, gyro random-walk bias, body, rad/s (eqs. 17, 19-20)
AHRS_O 19:22     optional (``FilterConfig.ahrs_offset``, not in the paper): the slowly varying offset
                 of the IMU's own attitude output, body-frame small angles, rad (first-order
                 Gauss-Markov); present only in a filter built with it (22 states)
GYR_D  3 columns optional (``FilterConfig.gyro_drift``, not in the paper): the drift rate of the gyro
                 bias, body, rad/s^2 (omega_b' = d, d a random walk); after AHRS_O when both are present
BARO_B 1 column  optional (``FilterConfig.baro``, not in the paper): the barometer bias b, m (the pressure
                 altitude of the NED origin, y_baro = -p_d + b; a random walk); the very last state, after
                 GYR_D when both are present (then GYR_D is the 3 before it)
====== ========= ======================================================================

Process noise rows of the augmented form (``NOISE_*``, 15 columns): accelerometer white noise
n_b (3, the paper's n_b, eq. 10), gyro white noise n_omega (3, eq. 17), then the increments of a_b,
a_w and omega_b over the step (3 each).

Every function takes the whole batch ``X`` ``(N, 19)``; there is no loop over sigma points.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from estimator.types import FloatArray

MeasBatchFn = Callable[[FloatArray], FloatArray]

N_STATE = 19
POS = slice(0, 3)
VEL = slice(3, 6)
QUAT = slice(6, 10)
ACC_B = slice(10, 13)
ACC_W = slice(13, 16)
GYR_B = slice(16, 19)
AHRS_O = slice(19, 22)
N_STATE_AHRS_OFFSET = 22

N_NOISE = 15
NOISE_ACC = slice(0, 3)
NOISE_GYR = slice(3, 6)
NOISE_ACC_B = slice(6, 9)
NOISE_ACC_W = slice(9, 12)
NOISE_GYR_B = slice(12, 15)

# q ⊗ p = R(p) q: R(p) built from p by an index pattern and a sign pattern (no Python loop)
_IDX_R = np.array([[0, 1, 2, 3], [1, 0, 3, 2], [2, 3, 0, 1], [3, 2, 1, 0]])
_SGN_R = np.array([[1.0, -1, -1, -1], [1, 1, 1, -1], [1, -1, 1, 1], [1, 1, -1, 1]])

# Lau et al. eq. (14) as a quadratic form: vec(C) = vec(q q^T) @ _DCM_QUAD (exact for unit q; for a
# near-unit q it is |q|^2 C, i.e. the 0.5 terms of eq. (14) are written as (e0^2+e1^2-e2^2-e3^2)/2).
_DCM_QUAD = np.zeros((16, 9))


def _fill_dcm_quad() -> None:
    def add(row: int, col: int, i: int, j: int, c: float) -> None:
        _DCM_QUAD[4 * i + j, 3 * row + col] += c

    # diagonal: e0^2 + e_k^2 - e_l^2 - e_m^2
    for d, k in ((0, 1), (1, 2), (2, 3)):
        for e in range(4):
            add(d, d, e, e, 1.0 if e in (0, k) else -1.0)
    # off-diagonal, 2 (e_i e_j -/+ e0 e_k), split over the symmetric qq^T entries
    pairs = [
        (0, 1, (1, 2), (0, 3), -1.0), (1, 0, (1, 2), (0, 3), 1.0),
        (0, 2, (1, 3), (0, 2), 1.0), (2, 0, (1, 3), (0, 2), -1.0),
        (1, 2, (2, 3), (0, 1), -1.0), (2, 1, (2, 3), (0, 1), 1.0),
    ]
    for r, c, (i, j), (k, l), s in pairs:
        add(r, c, i, j, 1.0)
        add(r, c, j, i, 1.0)
        add(r, c, k, l, s)
        add(r, c, l, k, s)


_fill_dcm_quad()


def dcm_batch(q: FloatArray) -> FloatArray:
    """C_b^n of eq. (14) for rows of q ``(N, 4)`` (normalised: rows need not be unit): ``(N, 3, 3)``."""
    n = q.shape[0]
    qq = (q[:, :, None] * q[:, None, :]).reshape(n, 16)
    out: FloatArray = (qq @ _DCM_QUAD / np.einsum("ij,ij->i", q, q)[:, None]).reshape(n, 3, 3)
    return out


def rotate_batch(q: FloatArray, v: FloatArray) -> FloatArray:
    """Rows ``C(q_i / |q_i|) v_i`` (v ``(N,3)`` or ``(3,)``); q rows need not be unit."""
    n = q.shape[0]
    qq = (q[:, :, None] * q[:, None, :]).reshape(n, 16)
    n2 = np.einsum("ij,ij->i", q, q)[:, None]
    if v.ndim == 1:
        out: FloatArray = qq @ (_LEVER_TENSOR @ v) / n2
        return out
    out = (qq[:, :, None] * v[:, None, :]).reshape(n, 48) @ _ROT_TRILIN / n2
    return out


def cross_batch(a: FloatArray, b: FloatArray) -> FloatArray:
    """Row-wise a × b for ``(N,3)``/``(3,)`` operands."""
    return np.stack(
        [
            a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1],
            a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
            a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0],
        ],
        axis=-1,
    )


def quat_exp_batch(theta: FloatArray) -> FloatArray:
    """Exponential map of rotation vectors ``(N,3)`` -> unit quaternions ``(N,4)`` (eqs. (15)-(16))."""
    ang = np.sqrt(np.einsum("ij,ij->i", theta, theta))
    half = 0.5 * ang
    out = np.empty((theta.shape[0], 4))
    out[:, 0] = np.cos(half)
    out[:, 1:] = theta * (0.5 * np.sinc(half / math.pi))[:, None]  # sin(|θ|/2)/|θ|, safe at 0
    return out


def quat_right_multiply(q: FloatArray, p: FloatArray) -> FloatArray:
    """Rows ``q_i ⊗ p_i`` computed as ``R(p_i) q_i``."""
    r = p[:, _IDX_R] * _SGN_R
    out: FloatArray = np.einsum("nij,nj->ni", r, q)
    return out


def normalize_rows(q: FloatArray) -> FloatArray:
    """Unit-norm rows (sign kept: sigma points of one mean never straddle the antipode)."""
    out: FloatArray = q / np.sqrt(np.einsum("ij,ij->i", q, q))[:, None]
    return out


def corrected_acc(
    X: FloatArray, acc_body_mps2: FloatArray, awnb: bool, accel_scale: bool, n_acc: FloatArray | None
) -> FloatArray:
    """a_bar of eq. (10): the bias-compensated specific force, body frame, one row per sigma point.

    - AWNB (paper): ``a~ - a_b - n_b - a_w``;
    - AS (paper's alternative): ``a~ ⊙ (1 + a_w) - a_b - n_b`` (a_w a per-axis scale factor);
    - neither (benchmark [12]): ``a~ - a_b - n_b``.
    """
    if accel_scale:
        a = acc_body_mps2 * (1.0 + X[:, ACC_W]) - X[:, ACC_B]
    elif awnb:
        a = acc_body_mps2 - X[:, ACC_B] - X[:, ACC_W]
    else:
        a = acc_body_mps2 - X[:, ACC_B]
    if n_acc is not None:
        a = a - n_acc
    return a


def propagate(
    X: FloatArray,
    acc_body_mps2: FloatArray,
    gyro_body_radps: FloatArray,
    dt_s: float,
    grav_ned_mps2: FloatArray,
    *,
    awnb: bool = True,
    accel_scale: bool = False,
    rate_corr_body_radps: FloatArray | None = None,
    acc_corr_ned_mps2: FloatArray | None = None,
    W: FloatArray | None = None,
    offset_phi: float = 1.0,
    gyro_drift: slice | None = None,
) -> FloatArray:
    """Discrete process model of eq. (13) over one IMU step, every sigma point at once.

    - attitude: ``q+ = q ⊗ exp(omega_bar dt)`` (exact exponential map of eqs. (15)-(16)), with
      ``omega_bar = w~ - omega_b - n_omega - C^T omega_ie^n`` (eq. (17); the earth/transport-rate term
      is passed precomputed as ``rate_corr_body_radps``); |q_i| is kept (see the note below);
    - velocity: ``v+ = v + (C_b^n(q_mid) a_bar + g + acc_corr) dt`` with q_mid the exact half-way
      attitude of the step (``q + q+`` normalised) -- eq. (13);
      ``acc_corr`` carries the optional Coriolis/transport terms of eq. (1);
    - position: trapezoid ``p+ = p + 0.5 (v + v+) dt``;
    - biases: eqs. (9), (11), (20): constant over the step, plus the noise increments ``W`` (augmented).

    ``W`` ``(N, 15)`` holds the process-noise rows of the augmented form (None: additive form).
    ``gyro_drift``: the columns of the gyro bias drift rate d, if present: omega_b += d dt (not in the paper).
    With the AHRS-offset columns (``X`` ``(N, 22)``) they decay by ``offset_phi`` = e^(-dt/tau).
    The products are written as outer products times constant tensors (``_XI_BILIN``,
    ``_ROT_TRILIN``): about 35 numpy calls per step for the whole batch (the hot path).
    """
    n = X.shape[0]
    # Work on the transposed copy Z (19, N): every state block is then a contiguous row block, which
    # halves the per-call cost of numpy on these small arrays. Rows in, rows out.
    Z = X.T.copy()
    wbar = gyro_body_radps[:, None] - Z[GYR_B]  # Lau et al. eq. (17)
    if rate_corr_body_radps is not None:
        wbar -= rate_corr_body_radps[:, None]
    if W is not None:
        WT = W.T
        wbar -= WT[NOISE_GYR]
    theta = wbar * dt_s
    # exp(θ) = [cos(|θ|/2), sin(|θ|/2)/|θ| θ] (eqs. (15)-(16) integrated exactly at constant rate)
    half = np.sqrt(_QUARTER3 @ (theta * theta))  # (1, N): |θ|/2
    k = np.sin(half) / np.maximum(half, 1e-300)  # 2 sin(|θ|/2)/|θ|; the 1/2 is in _XI_BILIN_T
    q = Z[QUAT]
    # q ⊗ [c, u] = c q + Ξ(q) u: linear in q, so the quaternion part of the sigma-point cloud is
    # propagated exactly (no per-point renormalisation, which would shrink the attitude spread by
    # ~(γσ)^2/3 per step); |q_i| is preserved, only the mean is renormalised (``state_mean``).
    q_new = np.cos(half) * q + _XI_BILIN_T @ (q[:, None, :] * (theta * k)[None, :, :]).reshape(12, n)
    if accel_scale:
        a_bar = acc_body_mps2[:, None] * (1.0 + Z[ACC_W]) - Z[ACC_B]  # AS variant of eq. (10)
    else:
        a_bar = acc_body_mps2[:, None] - (_SEL_AB_AW_T if awnb else _SEL_AB_T) @ Z[:N_STATE]  # Lau et al. eq. (10)
    if W is not None:
        a_bar -= WT[NOISE_ACC]  # n_b
    # C_b^n at the middle of the step: q + q+ (|q| = |q+|) is the exact half-way rotation, so
    # C(q_mid) = C_quad(q + q+) / |q + q+|^2 with eq. (14) as a quadratic form (trilinear with a_bar)
    qm = q + q_new
    acc_ned = _ROT_TRILIN_T @ ((qm[:, None, :] * qm[None, :, :]).reshape(16, 1, n) * a_bar[None, :, :]).reshape(48, n)
    acc_ned /= _ONES4 @ (qm * qm)
    acc_ned += grav_ned_mps2[:, None]  # Lau et al. eq. (13)
    if acc_corr_ned_mps2 is not None:
        acc_ned += acc_corr_ned_mps2[:, None]
    dv = acc_ned * dt_s
    Z[POS] += (Z[VEL] + 0.5 * dv) * dt_s  # trapezoid: p + 0.5 (v + v+) dt
    Z[VEL] += dv
    Z[QUAT] = q_new
    if W is not None:  # eqs. (9), (11), (20): bias increments (otherwise carried over unchanged)
        Z[ACC_B] += WT[NOISE_ACC_B]
        Z[ACC_W] += WT[NOISE_ACC_W]
        Z[GYR_B] += WT[NOISE_GYR_B]
    if offset_phi != 1.0 and Z.shape[0] > N_STATE:
        Z[AHRS_O] *= offset_phi  # first-order Gauss-Markov AHRS offset (not in the paper)
    if gyro_drift is not None:
        Z[GYR_B] += Z[gyro_drift] * dt_s  # the bias drifts at rate d (integrated random walk, not in the paper)
    out: FloatArray = Z.T
    return out


def _build_tensors() -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    xi = np.zeros((12, 4))  # Ξ(q) u = vec(q u^T) @ xi
    for i in range(4):
        e = np.zeros(4)
        e[i] = 1.0
        r = quat_right_multiply(np.zeros((3, 4)) + e, np.hstack([np.zeros((3, 1)), np.eye(3)]))
        for j in range(3):
            xi[3 * i + j] = r[j]  # e_i ⊗ [0, e_j]
    cr = np.zeros((9, 3))  # 0.5 θ × a = vec(θ a^T) @ cr
    for i, j, kk, sgn in ((0, 1, 2, 1), (1, 2, 0, 1), (2, 0, 1, 1), (1, 0, 2, -1), (2, 1, 0, -1), (0, 2, 1, -1)):
        cr[3 * i + j, kk] = 0.5 * sgn
    rot = np.zeros((48, 3))  # C(q) a = vec(q q^T a^T) @ rot
    for i in range(4):
        for j in range(4):
            for kk in range(3):
                for r_ in range(3):
                    rot[(4 * i + j) * 3 + kk, r_] = _DCM_QUAD[4 * i + j, 3 * r_ + kk]
    lever = np.zeros((16, 3, 3))  # C(q) r = vec(q q^T) @ (lever @ r)
    for r_ in range(3):
        for kk in range(3):
            lever[:, r_, kk] = _DCM_QUAD[:, 3 * r_ + kk]
    return xi, cr, rot, lever


def state_mean(X: FloatArray, Wm: FloatArray) -> FloatArray:
    """Weighted mean of state rows with the quaternion renormalised (the UKF ``mean_fn`` hook)."""
    x: FloatArray = Wm @ X
    q = x[QUAT]
    x[QUAT] = q / math.sqrt(float(q @ q))
    return x


def h_gnss_pos(X: FloatArray, lever_body_m: FloatArray, latency_s: float) -> FloatArray:
    """Lau et al. eq. (21): antenna position ``p + C_b^n r`` (minus ``v * latency`` for a late fix)."""
    y = X[:, POS] + rotate_batch(X[:, QUAT], lever_body_m)
    if latency_s != 0.0:
        y = y - latency_s * X[:, VEL]
    return y


def h_gnss_vel(X: FloatArray, lever_body_m: FloatArray, gyro_body_radps: FloatArray,
               dv_latency_ned_mps: FloatArray | None = None) -> FloatArray:
    """Lau et al. eq. (22): antenna velocity ``v + C_b^n (omega × r)`` with omega = w~ - omega_b.

    ``dv_latency_ned_mps``: for a late fix, the velocity change since its time (not in the paper;
    ``NavFilter._dv_over``), subtracted as ``h_gnss_pos`` subtracts ``v * latency``.
    """
    w = gyro_body_radps - X[:, GYR_B]
    out: FloatArray = X[:, VEL] + rotate_batch(X[:, QUAT], cross_batch(w, lever_body_m))
    if dv_latency_ned_mps is not None:
        out = out - dv_latency_ned_mps
    return out


def h_attitude(X: FloatArray, q_meas_wxyz: FloatArray, ahrs_offset: bool | None = None) -> FloatArray:
    """The y^q channel as a residual: rotation vector of ``conj(q_meas) ⊗ q`` (body frame, rad).

    The measurement value is then 0 (3 components instead of a 4-component quaternion whose norm
    direction carries no information); sign-aligned by construction (the log takes |w|).
    With the AHRS-offset columns the unit is modelled as reporting ``q ⊗ exp(o)``, so ``o`` is added
    (the residual of ``conj(q ⊗ exp(o)) ⊗ q`` is ``-o``).
    """
    qc = np.array([q_meas_wxyz[0], -q_meas_wxyz[1], -q_meas_wxyz[2], -q_meas_wxyz[3]])
    # rows conj(q_meas) ⊗ q_i = L(qc) q_i
    lm = qc[_IDX_L] * _SGN_L
    d = X[:, QUAT] @ lm.T
    s = np.sqrt(np.einsum("ij,ij->i", d[:, 1:], d[:, 1:]))
    w = d[:, 0]
    ang = 2.0 * np.arctan2(s, np.abs(w))
    scale = np.where(s > 1e-12, ang / np.maximum(s, 1e-300), 2.0) * np.where(w < 0.0, -1.0, 1.0)
    out: FloatArray = d[:, 1:] * scale[:, None]
    if X.shape[1] > N_STATE if ahrs_offset is None else ahrs_offset:
        out = out + X[:, AHRS_O]
    return out


# p ⊗ q = L(p) q
_IDX_L = np.array([[0, 1, 2, 3], [1, 0, 3, 2], [2, 3, 0, 1], [3, 2, 1, 0]])
_SGN_L = np.array([[1.0, -1, -1, -1], [1, 1, -1, 1], [1, 1, 1, -1], [1, -1, 1, 1]])


_SEL_AB = np.zeros((N_STATE, 3))
_SEL_AB[ACC_B] = np.eye(3)
_SEL_AB_AW = _SEL_AB.copy()
_SEL_AB_AW[ACC_W] = np.eye(3)
_XI_BILIN, _CROSS_BILIN, _ROT_TRILIN, _LEVER_TENSOR = _build_tensors()  # _CROSS_BILIN: cross_batch's tensor
# transposed forms for the column-major hot path of ``propagate``
_XI_BILIN_T = np.ascontiguousarray(0.5 * _XI_BILIN.T)
_ROT_TRILIN_T = np.ascontiguousarray(_ROT_TRILIN.T)
_SEL_AB_T = np.ascontiguousarray(_SEL_AB.T)
_SEL_AB_AW_T = np.ascontiguousarray(_SEL_AB_AW.T)
_QUARTER3 = np.full((1, 3), 0.25)
_ONES4 = np.ones((1, 4))
