"""IMU front end: delta-angle / delta-velocity accumulation at the input rate, one filter step per period.

The autopilot's HIGHRES_IMU / SCALED_IMU and the MTi's calibrated output are *instantaneous* rate and
specific-force samples. Holding each one constant over its interval (what ``NavFilter.predict`` does
with one sample) loses the motion between samples: coning (attitude drift from the non-commutativity
of rotations about oscillating axes) and sculling (a rectified velocity drift from an angular and a
linear oscillation in phase), and it makes one full UKF predict per input sample. This module
integrates the samples at the input rate and hands the filter one increment per filter step.

Per input interval l (samples k-1 -> k, length dt_l), trapezoid (second order for instantaneous
samples; ArduPilot ``AP_InertialSensor_Backend`` integrates its gyro samples the same way)::

    Δα_l = ½ (ω_{k-1} + ω_k) dt_l           Δυ_l = ½ (a_{k-1} + a_k) dt_l

and over the filter step m (l = 1..n, running sums α_l = Σ Δα, υ_l = Σ Δυ since the step started),
Savage, "Strapdown Inertial Navigation Integration Algorithm Design", J. Guidance, Control and
Dynamics 21(1) (1998): Part 1 (attitude), coning with the previous sub-interval's increment::

    β_l = β_{l-1} + ½ (α_{l-1} + Δα_{l-1}/6) × Δα_l          φ_m = α_n + β_n

(the same recursion as ArduPilot's ``delta_coning`` and PX4's ``IntegratorConing``), and Part 2
(velocity), rotation compensation and sculling::

    ΔvScul_l = ΔvScul_{l-1} + ½ [(α_{l-1} + Δα_{l-1}/6) × Δυ_l + (υ_{l-1} + Δυ_{l-1}/6) × Δα_l]
    Δv_m = υ_n + ½ α_n × υ_n + ΔvScul_n      (specific-force velocity change, body frame at the step start)

φ_m is the rotation vector from the body frame at the step's start to the one at its end; Δv_m is
expressed in the start frame. ``Δα_{l-1}`` of the first sub-interval of a step is the last one of the
previous step (Savage's two-sample form across the boundary); 0 after a restart.

The filter's process model (``estimator.model.propagate``, eqs. (12)-(16)) integrates a rate and a
specific force held constant over its step, rotating the specific force with the exact half-way
attitude ``q_mid = q ⊗ exp(θ/2)``. An increment is therefore handed over as the *equivalent constant*
sample at the step's end time::

    ω_eq = φ_m / T                   a_eq = exp(-φ_m/2) Δv_m / T   (Δv_m expressed in the mid-step frame)

with which the model reproduces ``q+ = q ⊗ exp(φ_m - ω_b T)`` and ``v+ = v + C(q_mid) (Δv_mid - (a_b +
a_w) T) + g T`` exactly: the biases (a_b, a_w, ω_b) enter the increment multiplied by the step, in the
mid-step frame (correct to second order in φ), and the noise densities integrate over T (Q scales
with the step, as it does per sample). See docs/estimator.md, "IMU increments".

Equivalence: when the input interval is not shorter than the filter period (input rate <= filter rate,
the 100 Hz autopilot streams), every sample is handed over unchanged: the filter then runs exactly
today's per-sample path (rate and specific force held over the interval ending at the sample).

Increments a sensor integrated itself (``ImuIncrement``: an MTi's DeltaQ / DeltaV, coning and sculling
compensated inside the unit at up to 2 kHz) are not re-integrated: each already *is* the motion of its
interval, so the step composes them exactly, in floats::

    q_l = q_{l-1} ⊗ dq_l      Δv_l = Δv_{l-1} + C(q_{l-1}) dv_l      (q_0 = 1, Δv_0 = 0)
    φ_m = rotvec(q_n)         Δv_m = Δv_n

(``dv_l`` in the body frame at the start of interval l, ``C(q_{l-1})`` carrying it into the frame at the
step's start), and hands the step over as the same equivalent constant sample. A lone increment goes
through as its own equivalent sample (``increment``), which the per-sample path integrates back into
exactly ``dq`` and ``dv``. A rate sample arriving in a step of increments (or the reverse) is composed
the same way, its interval integrated by the trapezoid.
"""

from __future__ import annotations

import math

import numpy as np

from estimator.types import FloatArray, ImuIncrement, ImuSample

__all__ = ["DQ_NORM_TOLERANCE", "PASS_THROUGH_RATIO", "DeltaAccumulator", "increment"]

# the input counts as "not faster than the filter" (samples handed over one by one) when its smoothed
# interval is at least this fraction of the filter period (100 Hz input with jitter, filter at 100 Hz)
PASS_THROUGH_RATIO = 0.9
# an increment's dq must be a unit quaternion to this tolerance (float32 on the wire: ~1e-7); anything
# further off is not a rotation the sensor measured
DQ_NORM_TOLERANCE = 1e-3


class DeltaAccumulator:
    """Accumulates IMU samples into coning/sculling-corrected increments, one per filter period.

    Pure numerics: samples in (sensor time ``t_us``), equivalent samples out; no clock. Usage::

        acc = DeltaAccumulator(step_us=10_000)      # filter at 100 Hz
        acc.start(sample)                           # the filter is at sample.t_us
        out = acc.push(sample)                      # None, or the equivalent sample of a finished step
        out = acc.flush()                           # the partial step up to the last sample (or None)

    Non-finite samples and samples not after the previous one are rejected (counted in ``rejected``,
    the reason in ``last_rejection``) and change nothing.
    """

    __slots__ = (
        "_al",
        "_be",
        "_dal",
        "_dt_in_us",
        "_dup",
        "_n",
        "_next_us",
        "_prev2_a",
        "_prev2_w",
        "_prev_a",
        "_prev_dt_us",
        "_prev_t",
        "_prev_w",
        "_sc",
        "_t0",
        "_up",
        "_xq",
        "_xv",
        "last_rejection",
        "rejected",
        "step_us",
        "steps",
    )

    def __init__(self, step_us: int) -> None:
        if step_us <= 0:
            raise ValueError(f"step_us must be positive, got {step_us!r}")
        self.step_us = int(step_us)
        self.rejected = 0
        self.last_rejection = ""
        self.steps = 0  # equivalent samples handed over (pass-through or accumulated)
        self._dt_in_us = 0.0  # smoothed input interval (0: not known yet)
        self._prev_t: int | None = None
        self._prev_w = (0.0, 0.0, 0.0)
        self._prev_a = (0.0, 0.0, 0.0)
        self._prev_dt_us = 0  # interval between the last two samples (0: only one known)
        self._prev2_w = (0.0, 0.0, 0.0)
        self._prev2_a = (0.0, 0.0, 0.0)
        self._clear(None)

    def _clear(self, t0: int | None, next_us: int | None = None) -> None:
        self._t0 = t0  # start of the step being accumulated (the filter's time), None: no step open
        # end of the step on the grid of the filter period (anchored at a start, kept from step to step)
        self._next_us = next_us if next_us is not None else (t0 + self.step_us if t0 is not None else 0)
        self._n = 0
        self._al = [0.0, 0.0, 0.0]  # α: Σ Δα over the step
        self._be = [0.0, 0.0, 0.0]  # β: coning
        self._up = [0.0, 0.0, 0.0]  # υ: Σ Δυ over the step
        self._sc = [0.0, 0.0, 0.0]  # ΔvScul: sculling
        self._dal = (0.0, 0.0, 0.0)  # Δα of the previous sub-interval
        self._dup = (0.0, 0.0, 0.0)  # Δυ of the previous sub-interval
        # exact composition of the step (increments): q (step start -> last sample) and Δv (step-start
        # frame); None while the step holds rate samples only (Savage's recursions above)
        self._xq: list[float] | None = None
        self._xv = [0.0, 0.0, 0.0]

    @property
    def pending(self) -> int:
        """Input intervals accumulated in the open step (not yet handed to the filter)."""
        return self._n

    @property
    def input_interval_us(self) -> float:
        """Smoothed input sample interval (0 before two samples)."""
        return self._dt_in_us

    @property
    def passes_through(self) -> bool:
        """True when samples go to the filter one by one (input not faster than the filter)."""
        return self._dt_in_us <= 0.0 or self._dt_in_us >= PASS_THROUGH_RATIO * self.step_us

    def start(self, s: ImuSample) -> None:
        """Begin a step at ``s`` (the filter is at ``s.t_us``); any partial step is discarded."""
        w, a = _floats(s)
        if w is None or a is None:
            self._reject("non-finite sample")
            return
        self._prev_t, self._prev_w, self._prev_a, self._prev_dt_us = int(s.t_us), w, a, 0
        self._clear(int(s.t_us))

    def restart(self) -> None:
        """Forget everything but the measured input rate (after a gap, a filter reset or a restart)."""
        self._prev_t = None
        self._prev_dt_us = 0
        self._clear(None)

    def push(self, s: ImuSample) -> ImuSample | None:
        """Add one sample (or ``ImuIncrement``); the equivalent sample of the step it completes, or None."""
        w, a = _floats(s)
        if w is None or a is None:
            self._reject("non-finite sample")
            return None
        inc: _Parts | None = None
        if isinstance(s, ImuIncrement):
            inc = _parts(s.dt_us, s.dq_body_wxyz, s.dv_body_mps)
            if inc is None:
                self._reject("invalid increment")
                return None
        t = int(s.t_us)
        prev_t = self._prev_t
        if prev_t is not None:
            dt_us = t - prev_t
            if dt_us <= 0:
                self._reject("time not increasing" if dt_us < 0 else "duplicate time")
                return None
            d = self._dt_in_us
            if d <= 0.0:
                self._dt_in_us = float(dt_us)
            elif dt_us < 1.8 * d:  # a lost sample does not change the measured rate
                self._dt_in_us = 0.95 * d + 0.05 * dt_us
        if prev_t is None or self._t0 is None or (self.passes_through and self._n == 0):
            # no left end to integrate from, or samples go through one by one: today's per-sample path
            self._advance(t, w, a)
            self._clear(t)
            self.steps += 1
            return s
        if inc is not None:
            self._to_exact()
            self._compose(inc[0], inc[1])
            self._dal, self._dup = inc[2], inc[1]  # Δα = rotvec(dq), Δυ = dv
            self._n += 1
        elif self._xq is not None:
            self._integrate(t - prev_t, w, a, exact=True)
        else:
            self._integrate(t - prev_t, w, a)
        self._advance(t, w, a)
        # close the step at the sample nearest to its boundary on the fixed grid of the filter period
        if self.passes_through or t >= self._next_us - 0.5 * self._dt_in_us:
            return self._close(t)
        return None

    def flush(self) -> ImuSample | None:
        """The open step as an equivalent sample up to the last sample pushed (None when empty)."""
        if self._n == 0 or self._prev_t is None:
            return None
        return self._close(self._prev_t)

    # ------------------------------------------------------------------ internals
    def _reject(self, reason: str) -> None:
        self.rejected += 1
        self.last_rejection = f"imu: {reason}"

    def _advance(self, t: int, w: tuple[float, float, float], a: tuple[float, float, float]) -> None:
        """The new sample becomes the left end of the next interval (the old one its parabola's third point)."""
        prev_t = self._prev_t
        self._prev_dt_us = 0 if prev_t is None else t - prev_t
        self._prev2_w, self._prev2_a = self._prev_w, self._prev_a
        self._prev_t, self._prev_w, self._prev_a = t, w, a

    def _to_exact(self) -> None:
        """Carry the step's Savage sums into the exact composition (a no-op once there)."""
        if self._xq is not None:
            return
        al, up, be, sc = self._al, self._up, self._be, self._sc
        if self._n == 0:
            self._xq, self._xv = [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0]
            return
        self._xq = list(_quat_from_rotvec(al[0] + be[0], al[1] + be[1], al[2] + be[2]))
        self._xv = [up[0] + 0.5 * (al[1] * up[2] - al[2] * up[1]) + sc[0],
                    up[1] + 0.5 * (al[2] * up[0] - al[0] * up[2]) + sc[1],
                    up[2] + 0.5 * (al[0] * up[1] - al[1] * up[0]) + sc[2]]  # fmt: skip

    def _compose(self, dq: tuple[float, float, float, float], dv: tuple[float, float, float]) -> None:
        """Δv += C(q) dv, q = q ⊗ dq (the step's exact composition, module docstring)."""
        q = self._xq
        assert q is not None
        w, x, y, z = q
        vx, vy, vz = dv
        # C(q) v = v + 2 w (u × v) + 2 u × (u × v), u = (x, y, z)
        cx, cy, cz = y * vz - z * vy, z * vx - x * vz, x * vy - y * vx
        xv = self._xv
        xv[0] += vx + 2.0 * (w * cx + y * cz - z * cy)
        xv[1] += vy + 2.0 * (w * cy + z * cx - x * cz)
        xv[2] += vz + 2.0 * (w * cz + x * cy - y * cx)
        bw, bx, by, bz = dq
        self._xq = [w * bw - x * bx - y * by - z * bz, w * bx + x * bw + y * bz - z * by,
                    w * by - x * bz + y * bw + z * bx, w * bz + x * by - y * bx + z * bw]  # fmt: skip

    def _integrate(self, dt_us: int, w: tuple[float, float, float], a: tuple[float, float, float],
                   exact: bool = False) -> None:  # fmt: skip
        h = 1e-6 * dt_us
        pw, pa = self._prev_w, self._prev_a
        # trapezoid over the input interval ...
        dax, day, daz = (pw[0] + w[0]) * 0.5 * h, (pw[1] + w[1]) * 0.5 * h, (pw[2] + w[2]) * 0.5 * h
        dux, duy, duz = (pa[0] + a[0]) * 0.5 * h, (pa[1] + a[1]) * 0.5 * h, (pa[2] + a[2]) * 0.5 * h
        h1_us = self._prev_dt_us
        if 0 < h1_us < 1.8 * dt_us and 0 < dt_us < 1.8 * h1_us:
            # ... minus the curvature of the parabola through the last three samples: the integral of that
            # parabola over the interval is trapezoid - h^3 c / 6 (uniform steps: h/12 (5 f_k + 8 f_k-1 - f_k-2)),
            # third order where the trapezoid is second: its (Ωh)^2/12 amplitude loss would leave
            # 1e-3 of a 5 Hz cone's drift uncompensated at 400 Hz (tests/unit/test_imu_deltas.py)
            h1 = 1e-6 * h1_us
            k = h * h / (6.0 * h1 * (h + h1))
            qw, qa = self._prev2_w, self._prev2_a
            dax -= k * (h1 * (w[0] - pw[0]) + h * (qw[0] - pw[0]))
            day -= k * (h1 * (w[1] - pw[1]) + h * (qw[1] - pw[1]))
            daz -= k * (h1 * (w[2] - pw[2]) + h * (qw[2] - pw[2]))
            dux -= k * (h1 * (a[0] - pa[0]) + h * (qa[0] - pa[0]))
            duy -= k * (h1 * (a[1] - pa[1]) + h * (qa[1] - pa[1]))
            duz -= k * (h1 * (a[2] - pa[2]) + h * (qa[2] - pa[2]))
        if exact:  # a rate sample in a step of increments: its interval composed as one increment
            self._compose(_quat_from_rotvec(dax, day, daz), (dux, duy, duz))
            self._dal, self._dup = (dax, day, daz), (dux, duy, duz)
            self._n += 1
            return
        al, up, be, sc = self._al, self._up, self._be, self._sc
        qa, qu = self._dal, self._dup
        # c = α_{l-1} + Δα_{l-1}/6 and e = υ_{l-1} + Δυ_{l-1}/6
        cx, cy, cz = al[0] + qa[0] / 6.0, al[1] + qa[1] / 6.0, al[2] + qa[2] / 6.0
        ex, ey, ez = up[0] + qu[0] / 6.0, up[1] + qu[1] / 6.0, up[2] + qu[2] / 6.0
        # Savage (1998) Part 1: β_l = β_{l-1} + ½ c × Δα_l (coning)
        be[0] += 0.5 * (cy * daz - cz * day)
        be[1] += 0.5 * (cz * dax - cx * daz)
        be[2] += 0.5 * (cx * day - cy * dax)
        # Savage (1998) Part 2: ΔvScul_l = ΔvScul_{l-1} + ½ (c × Δυ_l + e × Δα_l) (sculling)
        sc[0] += 0.5 * ((cy * duz - cz * duy) + (ey * daz - ez * day))
        sc[1] += 0.5 * ((cz * dux - cx * duz) + (ez * dax - ex * daz))
        sc[2] += 0.5 * ((cx * duy - cy * dux) + (ex * day - ey * dax))
        al[0] += dax
        al[1] += day
        al[2] += daz
        up[0] += dux
        up[1] += duy
        up[2] += duz
        self._dal, self._dup = (dax, day, daz), (dux, duy, duz)
        self._n += 1

    def _close(self, t: int) -> ImuSample:
        t0 = self._t0
        assert t0 is not None
        T_s = (t - t0) * 1e-6
        al, up, be, sc = self._al, self._up, self._be, self._sc
        if self._xq is not None:  # increments: the exact composition
            phi = np.array(_rotvec_from_quat(*self._xq))
            dv = np.array(self._xv)
        else:
            phi = np.array([al[0] + be[0], al[1] + be[1], al[2] + be[2]])  # φ_m = α + β (Savage Part 1)
            # Δv_m = υ + ½ α × υ + ΔvScul (Savage Part 2), body frame at the step start
            dv = np.array([
                up[0] + 0.5 * (al[1] * up[2] - al[2] * up[1]) + sc[0],
                up[1] + 0.5 * (al[2] * up[0] - al[0] * up[2]) + sc[1],
                up[2] + 0.5 * (al[0] * up[1] - al[1] * up[0]) + sc[2],
            ])
        dv_mid = _rotate(dv, -0.5 * phi)  # into the mid-step frame the model rotates with C(q_mid)
        # keep Δα_{l-1}, Δυ_{l-1} across the boundary (Savage's two-sample form), restart the sums
        dal, dup = self._dal, self._dup
        nxt = self._next_us + self.step_us  # the grid is kept: a fixed mean filter rate
        if nxt - 0.5 * self._dt_in_us <= t:  # a partial flush or a long step: re-anchor at this sample
            nxt = t + self.step_us
        self._clear(t, nxt)
        self._dal, self._dup = dal, dup
        self.steps += 1
        return ImuSample(t, dv_mid / T_s, phi / T_s)


def _floats(s: ImuSample) -> tuple[tuple[float, float, float] | None, tuple[float, float, float] | None]:
    try:
        w = (float(s.gyro_body_radps[0]), float(s.gyro_body_radps[1]), float(s.gyro_body_radps[2]))
        a = (float(s.acc_body_mps2[0]), float(s.acc_body_mps2[1]), float(s.acc_body_mps2[2]))
    except (TypeError, ValueError, IndexError):
        return None, None
    if not math.isfinite(w[0] + w[1] + w[2] + a[0] + a[1] + a[2]):
        return None, None
    return w, a


def _rotate(v: FloatArray, theta: FloatArray) -> FloatArray:
    """exp(θ×) v: Rodrigues' formula (v rotated by the rotation vector θ), in floats (it runs once per filter
    step: numpy's cross product of two 3-vectors costs more than the whole formula written out)."""
    vx, vy, vz = float(v[0]), float(v[1]), float(v[2])
    tx, ty, tz = float(theta[0]), float(theta[1]), float(theta[2])
    ang = math.sqrt(tx * tx + ty * ty + tz * tz)
    if ang < 1e-12:
        return np.array([vx + ty * vz - tz * vy, vy + tz * vx - tx * vz, vz + tx * vy - ty * vx])
    kx, ky, kz = tx / ang, ty / ang, tz / ang
    c, s = math.cos(ang), math.sin(ang)
    kv = (kx * vx + ky * vy + kz * vz) * (1.0 - c)
    return np.array([vx * c + (ky * vz - kz * vy) * s + kx * kv, vy * c + (kz * vx - kx * vz) * s + ky * kv,
                     vz * c + (kx * vy - ky * vx) * s + kz * kv])  # fmt: skip


_Vec = tuple[float, float, float]
_Parts = tuple[tuple[float, float, float, float], _Vec, _Vec]  # unit dq (w >= 0), dv, rotvec(dq)


def increment(t_us: int, dt_us: int, dq_body_wxyz: object, dv_body_mps: object) -> ImuIncrement | None:
    """An ``ImuIncrement`` from a sensor's dq / dv over (t_us - dt_us, t_us]; None when they are not a
    measurement (non-finite, |dq| not 1 within ``DQ_NORM_TOLERANCE``, dt not positive).

    Its ``gyro_body_radps`` / ``acc_body_mps2`` are the equivalent constant sample over the interval,
    ω = rotvec(dq) / dt and a = exp(-φ/2) dv / dt (dv carried into the interval's mid frame, which the
    process model rotates with), so the per-sample path integrates it back into exactly dq and dv.
    """
    parts = _parts(dt_us, dq_body_wxyz, dv_body_mps)
    if parts is None:
        return None
    dq, dv, phi = parts
    T_s = dt_us * 1e-6
    dv_mid = _rotate(np.array(dv), -0.5 * np.array(phi))
    return ImuIncrement(int(t_us), dv_mid / T_s, np.array(phi) / T_s, int(dt_us), dq, dv)


def _parts(dt_us: object, dq_in: object, dv_in: object) -> _Parts | None:
    """(unit dq with w >= 0, dv, rotvec(dq)) as floats, or None."""
    try:
        w, x, y, z = (float(v) for v in dq_in)  # type: ignore[attr-defined]
        vx, vy, vz = (float(v) for v in dv_in)  # type: ignore[attr-defined]
        dt = int(dt_us)  # type: ignore[call-overload]
    except (TypeError, ValueError):
        return None
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if not (math.isfinite(n + vx + vy + vz) and abs(n - 1.0) <= DQ_NORM_TOLERANCE and dt > 0):
        return None
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    dq = (w / n, x / n, y / n, z / n)
    return dq, (vx, vy, vz), _rotvec_from_quat(*dq)


def _quat_from_rotvec(x: float, y: float, z: float) -> tuple[float, float, float, float]:
    """``estimator.quaternion.quat_exp`` of one vector in floats (per input sample: numpy's call overhead on a
    3-vector costs more than the formula)."""
    ang = math.sqrt(x * x + y * y + z * z)
    if ang < 1e-9:
        return (1.0 - ang * ang / 8.0, 0.5 * x, 0.5 * y, 0.5 * z)
    k = math.sin(0.5 * ang) / ang
    return (math.cos(0.5 * ang), k * x, k * y, k * z)


def _rotvec_from_quat(w: float, x: float, y: float, z: float) -> tuple[float, float, float]:
    """``estimator.quaternion.quat_log`` of one unit quaternion in floats (sign-canonical), as above."""
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    s = math.sqrt(x * x + y * y + z * z)
    k = 2.0 / max(w, 1e-300) if s < 1e-9 else 2.0 * math.atan2(s, w) / s
    return (k * x, k * y, k * z)
