"""The simulated helicopter's true motion: smooth segments, a rotorcraft attitude, exact IMU truth.

Frames and conventions (those of ``estimator.types``): the navigation frame ``ned`` is the local
tangent plane at the scenario origin, rotating with the Earth; body ``body`` is FRD; quaternions
``wxyz``. Time ``t_s`` here is seconds since the flight start (the simulator adds the time base).

How the truth is built, and why the IMU integrates back to it:

- The pilot's commands (ground speed ``V``, course rate ``r``, climb rate ``w``) change only through
  C3 smooth steps (7th-order smoothstep), so every command has continuous derivatives up to the
  third. Course ``chi`` is the analytic integral of ``r``. The velocity is
  ``v_ned = [V cos chi, V sin chi, -w] + d/dt wander(t)``, with a small hover wander made of
  sinusoids. Acceleration and jerk are the analytic derivatives.
- Position is the integral of that velocity by 4-point Gauss-Legendre quadrature on a 10 ms grid
  (truncation error below 1e-12 m), so position, velocity and acceleration are mutually exact.
- Attitude of a rotorcraft: thrust acts along body -z, so body z points along minus the specific
  force ``f_ned = a_ned + 2 Omega_ie x v_ned - g_ned`` (Coriolis included); heading ``psi`` (course
  plus yaw wander, or the commanded yaw in hover) fixes the rotation about it. Body rates come from
  the analytic derivative of that rotation matrix (``[w x] = C^T dC/dt``), not from differencing.
- Specific force ``f_body = C_n^b f_ned`` and gyro ``omega_ib^b = omega_nb^b + C_n^b Omega_ie^n``
  (the Earth rate, which Lau et al. eq. (17)-(18) remove). Transport rate and the variation of
  gravity over the flight (a few km) are neglected: the world is the rotating tangent plane with
  constant normal gravity at the origin.

IMU sample convention (what ``ImuSample`` means in the simulator): the **instantaneous** specific
force and angular rate at ``t_us`` (no averaging over the interval). ``integrate_strapdown`` is the
matching reference mechanisation (RK4 with cubic interpolation between samples).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from numpy.polynomial import Polynomial

from estimator.geodesy import earth_rate_ned_radps, gravity_mps2

FloatArray = npt.NDArray[np.float64]

# 7th-order smoothstep S(x) = 35x^4 - 84x^5 + 70x^6 - 20x^7: S(0)=0, S(1)=1, S', S'', S''' vanish at both ends.
_S = Polynomial([0.0, 0.0, 0.0, 0.0, 35.0, -84.0, 70.0, -20.0])
_S1 = _S.deriv(1)
_S2 = _S.deriv(2)
_S_INT = _S.integ()  # integral from 0; equals 1/2 at x = 1
_S_INT_1 = float(_S_INT(1.0))

_GL_X, _GL_W = np.polynomial.legendre.leggauss(4)
_QUAD_STEP_S = 0.01


def smoothstep(x: FloatArray) -> FloatArray:
    """C3 step from 0 (x <= 0) to 1 (x >= 1); used by the GNSS model for DOP ramps too."""
    xc = np.clip(x, 0.0, 1.0)
    out: FloatArray = _S(xc)
    return out


@dataclass(frozen=True, slots=True)
class Step:
    """One smooth change of a command: ``value += delta * S((t - t_start_s) / ramp_s)``."""

    t_start_s: float
    ramp_s: float
    delta: float


class SmoothCommand:
    """A scalar command made of smooth steps: value and derivatives up to 2nd, and its integral."""

    def __init__(self, initial: float, steps: list[Step]) -> None:
        self.initial = float(initial)
        self.steps = [s for s in steps if s.delta != 0.0]

    def eval(self, t_s: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """(integral from 0, value, first derivative, second derivative) at ``t_s``."""
        t = np.asarray(t_s, dtype=float)
        val = np.full(t.shape, self.initial)
        integ = self.initial * t
        d1 = np.zeros(t.shape)
        d2 = np.zeros(t.shape)
        for s in self.steps:
            x = (t - s.t_start_s) / s.ramp_s
            inside = (x > 0.0) & (x < 1.0)
            xc = np.clip(x, 0.0, 1.0)
            val = val + s.delta * _S(xc)
            integ_x = np.where(x >= 1.0, _S_INT_1 + (x - 1.0), _S_INT(xc))
            integ = integ + s.delta * s.ramp_s * np.where(x <= 0.0, 0.0, integ_x)
            d1 = d1 + np.where(inside, s.delta * _S1(xc) / s.ramp_s, 0.0)
            d2 = d2 + np.where(inside, s.delta * _S2(xc) / s.ramp_s**2, 0.0)
        return integ, val, d1, d2


@dataclass(frozen=True, slots=True)
class Wander:
    """Small pilot/gust motion: per axis a sum of sinusoids (amplitude m, angular rate rad/s, phase)."""

    amp_m: FloatArray  # (K, 3)
    omega_radps: FloatArray  # (K, 3)
    phase_rad: FloatArray  # (K, 3)
    yaw_amp_rad: FloatArray  # (K,)
    yaw_omega_radps: FloatArray  # (K,)
    yaw_phase_rad: FloatArray  # (K,)

    @classmethod
    def make(cls, pos_m: float, yaw_rad: float, seed: int) -> Wander:
        rng = np.random.default_rng(seed)
        periods_s = np.array([37.0, 17.0, 9.0])
        k = periods_s.size
        # amplitudes fall with frequency so the wander's acceleration stays gentle
        amp = pos_m * np.array([0.7, 0.25, 0.1])[:, None] * rng.uniform(0.7, 1.3, size=(k, 3))
        amp[:, 2] *= 0.3  # height holds better than the horizontal position
        omega = 2.0 * np.pi / (periods_s[:, None] * rng.uniform(0.85, 1.15, size=(k, 3)))
        phase = rng.uniform(0.0, 2.0 * np.pi, size=(k, 3))
        yaw_amp = yaw_rad * np.array([0.8, 0.3, 0.1])
        yaw_omega = 2.0 * np.pi / (periods_s * rng.uniform(0.85, 1.15, size=k))
        yaw_phase = rng.uniform(0.0, 2.0 * np.pi, size=k)
        return cls(amp, omega, phase, yaw_amp, yaw_omega, yaw_phase)

    def pos(self, t: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """Displacement and its first three derivatives, each (N, 3)."""
        arg = t[:, None, None] * self.omega_radps[None] + self.phase_rad[None]
        a, w = self.amp_m[None], self.omega_radps[None]
        s, c = np.sin(arg), np.cos(arg)
        return (
            (a * s).sum(1) - (a * np.sin(self.phase_rad[None])).sum(1),
            (a * w * c).sum(1),
            -(a * w**2 * s).sum(1),
            -(a * w**3 * c).sum(1),
        )

    def yaw(self, t: FloatArray) -> tuple[FloatArray, FloatArray]:
        arg = t[:, None] * self.yaw_omega_radps[None] + self.yaw_phase_rad[None]
        return (
            (self.yaw_amp_rad * (np.sin(arg) - np.sin(self.yaw_phase_rad))).sum(1),
            (self.yaw_amp_rad * self.yaw_omega_radps * np.cos(arg)).sum(1),
        )


@dataclass(frozen=True, slots=True)
class Kinematics:
    """Truth at a set of times (all arrays have first dimension N)."""

    t_s: FloatArray
    pos_ned_m: FloatArray
    vel_ned_mps: FloatArray
    acc_ned_mps2: FloatArray
    rot_ned_from_body: FloatArray  # (N, 3, 3), C_b^n
    q_ned_from_body_wxyz: FloatArray  # (N, 4), w >= 0 canonical form
    acc_body_mps2: FloatArray  # specific force f_b (what a perfect accelerometer reads)
    gyro_body_radps: FloatArray  # omega_ib^b (what a perfect gyro reads, Earth rate included)
    omega_nb_body_radps: FloatArray  # body rate relative to the navigation frame


class Trajectory:
    """Analytic truth of one flight; evaluate at any times with :meth:`at`."""

    def __init__(
        self,
        *,
        duration_s: float,
        start_pos_ned_m: FloatArray,
        heading0_rad: float,
        speed: SmoothCommand,
        course_rate: SmoothCommand,
        climb: SmoothCommand,
        wander: Wander | None,
        lat_rad: float,
        alt_m: float,
    ) -> None:
        self.duration_s = float(duration_s)
        self.start_pos_ned_m = np.asarray(start_pos_ned_m, dtype=float)
        self.heading0_rad = float(heading0_rad)
        self.speed, self.course_rate, self.climb = speed, course_rate, climb
        self.wander = wander
        self.omega_ie_ned_radps = earth_rate_ned_radps(lat_rad)
        self.g_ned_mps2 = np.array([0.0, 0.0, gravity_mps2(lat_rad, alt_m)])
        # position of the commanded (non-wander) motion on a fine grid, integrated by Gauss-Legendre
        n = int(math.ceil(self.duration_s / _QUAD_STEP_S)) + 2
        grid: FloatArray = np.arange(n + 1, dtype=np.float64) * _QUAD_STEP_S
        self._grid_s = grid
        steps = self._quad(grid[:-1], np.full(n, _QUAD_STEP_S))
        self._grid_pos = np.vstack([np.zeros(3), np.cumsum(steps, axis=0)])

    # ---- commanded motion -------------------------------------------------------------------------
    def _cmd_vel(self, t: FloatArray) -> FloatArray:
        _, v, _, _ = self.speed.eval(t)
        chi = self.heading0_rad + self.course_rate.eval(t)[0]
        _, w, _, _ = self.climb.eval(t)
        return np.stack([v * np.cos(chi), v * np.sin(chi), -w], axis=-1)

    def _quad(self, t0: FloatArray, h: FloatArray) -> FloatArray:
        """Integral of the commanded velocity over [t0, t0 + h], 4-point Gauss-Legendre, (N, 3)."""
        nodes = t0[:, None] + 0.5 * h[:, None] * (_GL_X[None] + 1.0)
        vel = self._cmd_vel(nodes.ravel()).reshape(*nodes.shape, 3)
        out: FloatArray = 0.5 * h[:, None] * np.einsum("k,nkj->nj", _GL_W, vel)
        return out

    def _cmd_pos(self, t: FloatArray) -> FloatArray:
        k = np.clip(np.floor(t / _QUAD_STEP_S).astype(int), 0, self._grid_s.size - 1)
        t0 = self._grid_s[k]
        out: FloatArray = self._grid_pos[k] + self._quad(t0, t - t0)
        return out

    # ---- full truth -------------------------------------------------------------------------------
    def at(self, t_s: FloatArray | float) -> Kinematics:
        t = np.atleast_1d(np.asarray(t_s, dtype=float))
        _, spd, spd_d, spd_dd = self.speed.eval(t)
        chi_int, chi_rate, chi_rate_d, _ = self.course_rate.eval(t)
        chi = self.heading0_rad + chi_int
        _, w, w_d, w_dd = self.climb.eval(t)
        c, s = np.cos(chi), np.sin(chi)
        zero = np.zeros_like(t)
        vel = np.stack([spd * c, spd * s, -w], axis=-1)
        # a = dV/dt [c, s] + V chi' [-s, c]
        acc = np.stack([spd_d * c - spd * chi_rate * s, spd_d * s + spd * chi_rate * c, -w_d], axis=-1)
        jerk = np.stack(
            [
                spd_dd * c - 2 * spd_d * chi_rate * s - spd * chi_rate_d * s - spd * chi_rate**2 * c,
                spd_dd * s + 2 * spd_d * chi_rate * c + spd * chi_rate_d * c - spd * chi_rate**2 * s,
                -w_dd,
            ],
            axis=-1,
        )
        pos = self.start_pos_ned_m + self._cmd_pos(t)
        psi, psi_d = chi, chi_rate
        if self.wander is not None:
            wp, wv, wa, wj = self.wander.pos(t)
            pos, vel, acc, jerk = pos + wp, vel + wv, acc + wa, jerk + wj
            yp, yd = self.wander.yaw(t)
            psi, psi_d = psi + yp, psi_d + yd
        del zero
        om = self.omega_ie_ned_radps
        f_ned = acc + 2.0 * np.cross(om, vel) - self.g_ned_mps2  # specific force, rotating tangent frame
        f_ned_d = jerk + 2.0 * np.cross(om, acc)
        rot, rot_d = _rotorcraft_attitude(f_ned, f_ned_d, psi, psi_d)
        rot_t = np.transpose(rot, (0, 2, 1))
        skew = rot_t @ rot_d  # [omega_nb^b x]
        omega_nb = np.stack([skew[:, 2, 1] - skew[:, 1, 2], skew[:, 0, 2] - skew[:, 2, 0],
                             skew[:, 1, 0] - skew[:, 0, 1]], axis=-1) * 0.5
        gyro = omega_nb + np.einsum("nij,j->ni", rot_t, om)
        acc_body = np.einsum("nij,nj->ni", rot_t, f_ned)
        return Kinematics(
            t_s=t,
            pos_ned_m=pos,
            vel_ned_mps=vel,
            acc_ned_mps2=acc,
            rot_ned_from_body=rot,
            q_ned_from_body_wxyz=quat_from_rot(rot),
            acc_body_mps2=acc_body,
            gyro_body_radps=gyro,
            omega_nb_body_radps=omega_nb,
        )


def _normalize_d(u: FloatArray, u_d: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Unit vector of u and its time derivative, row-wise."""
    n = np.linalg.norm(u, axis=-1, keepdims=True)
    e = u / n
    e_d = (u_d - e * np.sum(e * u_d, axis=-1, keepdims=True)) / n
    return e, e_d


def _rotorcraft_attitude(
    f_ned: FloatArray, f_ned_d: FloatArray, psi: FloatArray, psi_d: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """C_b^n with body -z along the specific force and the nose toward heading psi; and dC/dt."""
    u, u_d = _normalize_d(f_ned, f_ned_d)
    z, z_d = -u, -u_d
    h = np.stack([np.cos(psi), np.sin(psi), np.zeros_like(psi)], axis=-1)
    h_d = psi_d[:, None] * np.stack([-np.sin(psi), np.cos(psi), np.zeros_like(psi)], axis=-1)
    hz = np.sum(h * z, axis=-1, keepdims=True)
    hz_d = np.sum(h_d * z, axis=-1, keepdims=True) + np.sum(h * z_d, axis=-1, keepdims=True)
    m = h - hz * z
    m_d = h_d - hz_d * z - hz * z_d
    x, x_d = _normalize_d(m, m_d)
    y = np.cross(z, x)
    y_d = np.cross(z_d, x) + np.cross(z, x_d)
    rot = np.stack([x, y, z], axis=-1)  # columns are the body axes in NED
    rot_d = np.stack([x_d, y_d, z_d], axis=-1)
    return rot, rot_d


def quat_from_rot(rot: FloatArray) -> FloatArray:
    """Scalar-first unit quaternions (w >= 0) of rotation matrices (N, 3, 3)."""
    from scipy.spatial.transform import Rotation

    xyzw = Rotation.from_matrix(rot).as_quat()
    q = np.concatenate([xyzw[:, 3:4], xyzw[:, :3]], axis=1)
    q[q[:, 0] < 0] *= -1.0
    return q


def rot_from_quat(q_wxyz: FloatArray) -> FloatArray:
    """Rotation matrices (N, 3, 3) of scalar-first quaternions (N, 4) (normalised first)."""
    q = np.asarray(q_wxyz, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    # Lau et al. eq. (14)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], axis=-1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], axis=-1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=-1),
        ],
        axis=-2,
    )


def make_continuous(q_wxyz: FloatArray) -> FloatArray:
    """Flip quaternion signs along a sequence so consecutive ones are in the same hemisphere."""
    q = np.array(q_wxyz, dtype=float)
    if q.shape[0] < 2:
        return q
    dots = np.sum(q[1:] * q[:-1], axis=1)
    flips = np.concatenate([[1.0], np.cumprod(np.where(dots < 0.0, -1.0, 1.0))])
    out: FloatArray = q * flips[:, None]
    return out


# ---- reference strapdown mechanisation ---------------------------------------------------------------


def integrate_strapdown(
    t_s: FloatArray,
    acc_body_mps2: FloatArray,
    gyro_body_radps: FloatArray,
    pos0_ned_m: FloatArray,
    vel0_ned_mps: FloatArray,
    q0_wxyz: FloatArray,
    lat_rad: float,
    g_mps2: float,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Free inertial navigation from instantaneous IMU samples (the simulator's own mechanisation).

    RK4 per sample interval on (q, v, p) in the rotating tangent frame:
    ``q' = 1/2 q (x) (omega_ib^b - C_n^b Omega_ie^n)``, ``v' = C_b^n f_b - 2 Omega_ie x v + g``, ``p' = v``;
    IMU values at the interval midpoint by cubic interpolation of four samples (uniform sampling).
    ``g_mps2`` is the gravity of the world simulated (``Trajectory.g_ned_mps2[2]``). Returns
    positions, velocities and quaternions at every sample time (the first equal to the inputs).
    Used by the truth-consistency test and by the free dead-reckoning reference of the benchmark.
    """
    t = np.asarray(t_s, dtype=float)
    imu = np.hstack([np.asarray(acc_body_mps2, dtype=float), np.asarray(gyro_body_radps, dtype=float)])
    n = t.size
    om = earth_rate_ned_radps(lat_rad)
    oxn, oyn, ozn = (float(x) for x in om)
    mid = np.empty((max(n - 1, 0), 6))
    if n >= 4:
        mid[1:-1] = (-imu[:-3] + 9.0 * imu[1:-2] + 9.0 * imu[2:-1] - imu[3:]) / 16.0
        mid[0] = (3.0 * imu[0] + 6.0 * imu[1] - imu[2]) / 8.0
        mid[-1] = (-imu[-3] + 6.0 * imu[-2] + 3.0 * imu[-1]) / 8.0
    elif n >= 2:
        mid[:] = 0.5 * (imu[:-1] + imu[1:])

    def deriv(q: list[float], v: list[float], u: FloatArray) -> tuple[list[float], list[float]]:
        w, x, y, z = q
        nrm = 1.0 / math.sqrt(w * w + x * x + y * y + z * z)
        w, x, y, z = w * nrm, x * nrm, y * nrm, z * nrm
        # Lau et al. eq. (14): C_b^n
        c00, c01, c02 = 1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)
        c10, c11, c12 = 2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)
        c20, c21, c22 = 2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)
        fx, fy, fz, gx, gy, gz = (float(a) for a in u)
        # omega_nb^b = omega_ib^b - C_n^b Omega_ie^n  (Lau et al. eq. (17) without biases)
        px = gx - (c00 * oxn + c10 * oyn + c20 * ozn)
        py = gy - (c01 * oxn + c11 * oyn + c21 * ozn)
        pz = gz - (c02 * oxn + c12 * oyn + c22 * ozn)
        qw, qx, qy, qz = q
        # Lau et al. eq. (15)-(16): q' = 1/2 q (x) [0, omega]
        qd = [
            0.5 * (-qx * px - qy * py - qz * pz),
            0.5 * (qw * px + qy * pz - qz * py),
            0.5 * (qw * py - qx * pz + qz * px),
            0.5 * (qw * pz + qx * py - qy * px),
        ]
        vx, vy, vz = v
        # Lau et al. eq. (12) plus the Coriolis term the simulated world contains
        vd = [
            c00 * fx + c01 * fy + c02 * fz - 2.0 * (oyn * vz - ozn * vy),
            c10 * fx + c11 * fy + c12 * fz - 2.0 * (ozn * vx - oxn * vz),
            c20 * fx + c21 * fy + c22 * fz - 2.0 * (oxn * vy - oyn * vx) + g_mps2,
        ]
        return qd, vd

    def add(a: list[float], b: list[float], h: float) -> list[float]:
        return [ai + h * bi for ai, bi in zip(a, b, strict=True)]

    pos = np.empty((n, 3))
    vel = np.empty((n, 3))
    qs = np.empty((n, 4))
    q0 = np.asarray(q0_wxyz, dtype=float)
    q = [float(a) for a in q0 / np.linalg.norm(q0)]
    v = [float(a) for a in vel0_ned_mps]
    p = [float(a) for a in pos0_ned_m]
    pos[0], vel[0], qs[0] = p, v, q
    for k in range(n - 1):
        h = float(t[k + 1] - t[k])
        q1, v1 = deriv(q, v, imu[k])
        va = add(v, v1, 0.5 * h)
        q2, v2 = deriv(add(q, q1, 0.5 * h), va, mid[k])
        vb = add(v, v2, 0.5 * h)
        q3, v3 = deriv(add(q, q2, 0.5 * h), vb, mid[k])
        vc = add(v, v3, h)
        q4, v4 = deriv(add(q, q3, h), vc, imu[k + 1])
        p = [p[i] + h / 6.0 * (v[i] + 2 * va[i] + 2 * vb[i] + vc[i]) for i in range(3)]
        v = [v[i] + h / 6.0 * (v1[i] + 2 * v2[i] + 2 * v3[i] + v4[i]) for i in range(3)]
        q = [q[i] + h / 6.0 * (q1[i] + 2 * q2[i] + 2 * q3[i] + q4[i]) for i in range(4)]
        nq = math.sqrt(sum(a * a for a in q))
        q = [a / nq for a in q]
        pos[k + 1], vel[k + 1], qs[k + 1] = p, v, q
    return pos, vel, qs
