"""Integrity during a GNSS outage: how wrong can the estimate be, and is the estimator still sane?

Two pieces, both pure numerics (no clock, no I/O), used by the service's safety net
(companion/safety.py):

- :class:`GrowthBound`: a conservative 1-sigma bound of the horizontal position error since the outage
  began, ``sigma(t) = sigma_p0 + sigma_v0 t + 0.5 a_res t^2`` with ``t`` the time since the onset,
  ``sigma_p0``/``sigma_v0`` the filter's own horizontal position/velocity sigmas at the onset and
  ``a_res`` a configured residual horizontal acceleration error (accelerometer bias left after
  calibration plus g times the tilt error). Linear sums rather than root-sum-squares: an upper bound,
  not an estimate. What is sent to the autopilot is the larger of this and the filter's own sigma.
  The bound says nothing about a wrong bias the filter learned *before* the onset beyond ``a_res``:
  that is what ``a_res`` must cover.
- :class:`DeadReckoner` and :class:`IntegrityMonitor`: a separate, simple strapdown dead reckoning
  started at the onset from the filter's state and sensor biases and fed the same IMU samples. During
  an outage the filter has nothing but the IMU and the attitude input, so its horizontal motion should
  stay close to the plain integration of the same samples; a disagreement beyond
  ``margin + 0.5 a_dis t^2 + g sigma_bg t^3 / 6`` (position) or ``margin_v + a_dis t + g sigma_bg t^2 / 2``
  (velocity), ``sigma_bg`` the allowed gyro-bias difference, means the filter's state moved in a way its
  inputs do not explain (a corrupted bias, an attitude loop, a numerical fault): it can no longer be
  vouched for. The monitor shares the filter's starting point, so it does not detect an error both
  start with; the growth bound is for that.

Frames and units follow ``estimator.types``: NED navigation frame, FRD body frame, SI units.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from estimator.types import FloatArray, ImuSample

STANDARD_GRAVITY_MPS2 = 9.80665


@dataclass(frozen=True, slots=True)
class GrowthBound:
    """Conservative 1-sigma horizontal position error bound since ``onset_us`` (see the module docstring)."""

    onset_us: int
    pos_sigma0_m: float  # horizontal 1-sigma at the onset (filter's own)
    vel_sigma0_mps: float  # horizontal 1-sigma of the velocity at the onset (filter's own)
    acc_residual_mps2: float  # a_res: residual horizontal acceleration error, 1-sigma

    def elapsed_s(self, t_us: int) -> float:
        return max(0.0, (t_us - self.onset_us) * 1e-6)

    def pos_sigma_m(self, t_us: int, filter_pos_sigma_m: float = 0.0) -> float:
        """The bound at ``t_us``, floored by the filter's own horizontal sigma."""
        t = self.elapsed_s(t_us)
        b = self.pos_sigma0_m + self.vel_sigma0_mps * t + 0.5 * self.acc_residual_mps2 * t * t
        return max(b, filter_pos_sigma_m if math.isfinite(filter_pos_sigma_m) else 0.0)

    def vel_sigma_mps(self, t_us: int, filter_vel_sigma_mps: float = 0.0) -> float:
        t = self.elapsed_s(t_us)
        b = self.vel_sigma0_mps + self.acc_residual_mps2 * t
        return max(b, filter_vel_sigma_mps if math.isfinite(filter_vel_sigma_mps) else 0.0)

    def consistent(self, offset_h_m: float, t_us: int, fix_sigma_m: float, n_sigma: float,
                   filter_pos_sigma_m: float = 0.0) -> bool:
        """Could the estimate be ``offset_h_m`` off horizontally? (a fix that far is then believable)"""
        s = math.hypot(self.pos_sigma_m(t_us, filter_pos_sigma_m), max(fix_sigma_m, 0.0))
        return math.isfinite(offset_h_m) and offset_h_m <= n_sigma * s


def horizontal_sigma(cov_ned: FloatArray) -> float:
    """sqrt(trace) of the horizontal 2x2 block: the radial 1-sigma of a horizontal error."""
    c = np.asarray(cov_ned, dtype=float)
    return math.sqrt(max(0.0, float(c[0, 0] + c[1, 1])))


def _quat_mul(a: FloatArray, b: FloatArray) -> FloatArray:
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
                     w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
                     w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def _rotate(q: FloatArray, v: FloatArray) -> FloatArray:
    """C(q) v: a body vector into NED, q wxyz unit."""
    w, u = q[0], q[1:4]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)  # type: ignore[no-any-return]


class DeadReckoner:
    """Plain strapdown integration: attitude from the bias-corrected gyro, velocity and position from the
    bias-corrected specific force rotated into NED plus gravity. Nothing is ever fused into it."""

    def __init__(self, t_us: int, pos_ned_m: FloatArray, vel_ned_mps: FloatArray, q_ned_from_body_wxyz: FloatArray,
                 acc_bias_body_mps2: FloatArray, gyro_bias_body_radps: FloatArray, *,
                 acc_scale_body: FloatArray | None = None, gravity_mps2: float = STANDARD_GRAVITY_MPS2,
                 earth_rate_ned_radps: FloatArray | None = None, max_dt_s: float = 0.5) -> None:
        self.t_us = int(t_us)
        self.pos_ned_m = np.array(pos_ned_m, dtype=float).reshape(3)
        self.vel_ned_mps = np.array(vel_ned_mps, dtype=float).reshape(3)
        q = np.array(q_ned_from_body_wxyz, dtype=float).reshape(4)
        self.q_ned_from_body_wxyz = q / math.sqrt(float(q @ q))
        self.acc_bias_body_mps2 = np.array(acc_bias_body_mps2, dtype=float).reshape(3)
        self.gyro_bias_body_radps = np.array(gyro_bias_body_radps, dtype=float).reshape(3)
        self.acc_scale_body = (np.ones(3) if acc_scale_body is None
                               else np.array(acc_scale_body, dtype=float).reshape(3))
        self.grav_ned_mps2 = np.array([0.0, 0.0, float(gravity_mps2)])
        self.earth_rate_ned_radps = (np.zeros(3) if earth_rate_ned_radps is None
                                     else np.array(earth_rate_ned_radps, dtype=float).reshape(3))
        self.max_dt_s = float(max_dt_s)
        self.steps = 0
        self.skipped = 0

    def step(self, imu: ImuSample, q_ned_from_body_wxyz: FloatArray | None = None) -> None:
        """Integrate one sample (held over the interval since the previous one). Non-finite samples, time
        not increasing, or gaps longer than ``max_dt_s`` are skipped (time moves on) and counted.

        ``q_ned_from_body_wxyz``: rotate the specific force with this attitude (the filter's, at the end of
        the step) instead of the gyro-integrated one: the velocity and position then check the filter's
        accelerometer-bias and velocity states only, not its attitude."""
        dt = (int(imu.t_us) - self.t_us) * 1e-6
        acc = np.asarray(imu.acc_body_mps2, dtype=float)
        gyro = np.asarray(imu.gyro_body_radps, dtype=float)
        if dt <= 0.0:
            self.skipped += 1
            return
        self.t_us = int(imu.t_us)
        if dt > self.max_dt_s or not (np.isfinite(acc).all() and np.isfinite(gyro).all()):
            self.skipped += 1
            return
        q0 = self.q_ned_from_body_wxyz
        w = gyro - self.gyro_bias_body_radps
        if self.earth_rate_ned_radps.any():
            w = w - _rotate(np.array([q0[0], -q0[1], -q0[2], -q0[3]]), self.earth_rate_ned_radps)
        theta = w * dt
        ang = math.sqrt(float(theta @ theta))
        half = 0.5 * ang
        k = 0.5 if ang < 1e-12 else math.sin(half) / ang
        dq = np.array([math.cos(half), k * theta[0], k * theta[1], k * theta[2]])
        q1 = _quat_mul(q0, dq)
        q1 /= math.sqrt(float(q1 @ q1))
        if q_ned_from_body_wxyz is not None:
            qe = np.asarray(q_ned_from_body_wxyz, dtype=float)
            q1 = qe / math.sqrt(float(qe @ qe))
            qm = q1
        else:
            qm = q0 + q1  # the half-way rotation (same as the filter's model)
            qm /= math.sqrt(float(qm @ qm))
        f_body = acc * self.acc_scale_body - self.acc_bias_body_mps2
        a_ned = _rotate(qm, f_body) + self.grav_ned_mps2
        v1 = self.vel_ned_mps + a_ned * dt
        self.pos_ned_m = self.pos_ned_m + 0.5 * (self.vel_ned_mps + v1) * dt
        self.vel_ned_mps = v1
        self.q_ned_from_body_wxyz = q1
        self.steps += 1


@dataclass(frozen=True, slots=True)
class MonitorLimits:
    """How far the filter may legitimately drift from the plain dead reckoning (see the module docstring)."""

    pos_margin_m: float = 2.0
    vel_margin_mps: float = 0.3
    acc_disagreement_mps2: float = 0.1  # a_dis
    gyro_bias_sigma_radps: float = 2e-4  # sigma_bg
    gravity_mps2: float = STANDARD_GRAVITY_MPS2

    def pos_limit_m(self, t_s: float) -> float:
        return (self.pos_margin_m + 0.5 * self.acc_disagreement_mps2 * t_s ** 2
                + self.gravity_mps2 * self.gyro_bias_sigma_radps * t_s ** 3 / 6.0)

    def vel_limit_mps(self, t_s: float) -> float:
        return (self.vel_margin_mps + self.acc_disagreement_mps2 * t_s
                + self.gravity_mps2 * self.gyro_bias_sigma_radps * t_s ** 2 / 2.0)


@dataclass(frozen=True, slots=True)
class Verdict:
    ok: bool
    t_s: float  # since the onset
    pos_diff_m: float  # horizontal |filter - dead reckoning|
    vel_diff_mps: float
    pos_limit_m: float
    vel_limit_mps: float

    def why(self) -> str:
        if self.pos_diff_m > self.pos_limit_m:
            return f"estimator {self.pos_diff_m:.1f} m from dead reckoning (limit {self.pos_limit_m:.1f} m)"
        return f"estimator {self.vel_diff_mps:.2f} m/s from dead reckoning (limit {self.vel_limit_mps:.2f} m/s)"


class IntegrityMonitor:
    """The dead reckoning of one outage and the comparison of the filter's output with it."""

    def __init__(self, dr: DeadReckoner, limits: MonitorLimits) -> None:
        self.dr = dr
        self.limits = limits
        self.onset_us = dr.t_us
        self.worst_ratio = 0.0  # largest diff/limit seen (diagnostics: how close to tripping)

    def on_imu(self, imu: ImuSample, q_ned_from_body_wxyz: FloatArray | None = None) -> None:
        self.dr.step(imu, q_ned_from_body_wxyz)

    def check(self, t_us: int, pos_ned_m: FloatArray, vel_ned_mps: FloatArray) -> Verdict:
        """Compare the filter's horizontal position/velocity at ``t_us`` (the dead reckoning's own time)."""
        t_s = max(0.0, (t_us - self.onset_us) * 1e-6)
        dp = np.asarray(pos_ned_m, dtype=float)[:2] - self.dr.pos_ned_m[:2]
        dv = np.asarray(vel_ned_mps, dtype=float)[:2] - self.dr.vel_ned_mps[:2]
        pd, vd = math.hypot(dp[0], dp[1]), math.hypot(dv[0], dv[1])
        pl, vl = self.limits.pos_limit_m(t_s), self.limits.vel_limit_mps(t_s)
        ok = math.isfinite(pd) and math.isfinite(vd) and pd <= pl and vd <= vl
        ratio = max(pd / pl, vd / vl) if ok else math.inf
        self.worst_ratio = max(self.worst_ratio, ratio)
        return Verdict(ok, t_s, pd, vd, pl, vl)
