"""NavFilter: the GNSS-outage-robust UKF of Lau, Liu & Lin, with the paper's contributions as switches.

``FilterConfig()`` is the product default (PPS + AWNB + DOP switching, additive-noise UKF, reported
GNSS accuracies used for R, no fusion while in outage, states for the slow offset of the IMU's attitude
output); ``FilterConfig.paper()`` the paper as
published (augmented UKF, fixed eq. (25) covariance sets, GNSS fused with the outage set during an
outage); ``FilterConfig.benchmark()`` van der Merwe's SPKF [12] (random-walk biases only, fixed
covariances, GNSS fused as reported). See docs/estimator.md for the equation map and the
interpretations taken.

Bad input never raises and never corrupts the state: it is rejected and counted
(``rejected_imu``, ``rejected_gnss``, ``rejected_attitude``, ``imu_gaps``; the last reason in
``last_rejection``). A failed covariance factorisation raises :class:`FilterFault` with the state
left as it was before the call.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import cast

import numpy as np

from estimator import model as M
from estimator.geodesy import EARTH_RATE_RADPS, WGS84_A_M, gravity_mps2
from estimator.quaternion import xi_matrix
from estimator.types import (
    AttitudeSample,
    BaroSample,
    FixType,
    FloatArray,
    FusionReport,
    GnssFix,
    ImuSample,
    Mode,
    NavState,
)
from estimator.ukf import (
    FilterFault,
    SigmaPoints,
    UpdateResult,
    cholesky_lower,
    predict_additive,
    predict_augmented,
    solve_lower,
    update_additive,
    update_augmented,
)

__all__ = ["FilterConfig", "FilterFault", "NavFilter"]

_DEG = math.pi / 180.0
STANDARD_GRAVITY_MPS2 = 9.80665


@dataclass(frozen=True, slots=True)
class FilterConfig:
    """All switches and noise figures of the filter (SI units; densities are root-PSD).

    Noise defaults are for an MTi-class MEMS IMU at 100 Hz on a vibrating airframe (densities
    inflated over the datasheet to cover vibration) and a GNSS receiver at 5-20 Hz.
    """

    # --- the paper's contributions (Table I switches) ---
    pps: bool = True  # Fig. 9 prioritised propagation of states
    awnb: bool = True  # a_w of eqs. (10)-(11) in the model
    accel_scale: bool = False  # AS variant: a_w is a per-axis scale on a~ (overrides the additive a_w)
    dop_switching: bool = True  # eq. (25) normal/outage covariance sets (also what force_outage acts on)
    augmented: bool = False  # noise in the sigma points, eqs. (23)-(24)
    # --- product improvements (off in the paper/benchmark presets) ---
    use_reported_accuracy: bool = True  # R from h_acc/v_acc/vel_acc when the receiver gives them
    outage_fuse: bool = False  # in OUTAGE mode: True fuses with the outage set (paper), False skips GNSS
    latency_compensation: bool = True  # account for the fix's age/timestamp in h (p - v * latency)
    # --- earth model ---
    origin_lat_rad: float = math.nan  # for gravity and earth rate; NaN: standard gravity, no earth rate
    earth_rate: bool = False  # eq. (17)-(18) C^T omega_e^n in the rate, and Coriolis of eq. (1)
    transport_rate: bool = False  # omega_en of eq. (1) from the estimated velocity
    gravity_mps2: float = math.nan  # NaN: from origin latitude, or standard gravity
    # --- IMU noise ---
    acc_noise_density: float = 0.02  # n_b, m/s^2/sqrt(Hz)
    gyro_noise_density: float = 0.002  # n_omega, rad/s/sqrt(Hz)
    acc_bias_rw: float = 1e-3  # w_ab of eq. (9), m/s^2/sqrt(s)
    awnb_rw: float = 1e-4  # a_w process noise, m/s^2/sqrt(s) (eq. (11) literal: 0); 1/sqrt(s) in AS
    gyro_bias_rw: float = 2e-5  # w_omega_b of eq. (20), rad/s/sqrt(s)
    quat_jitter: float = 1e-13  # variance per step added along q (the norm direction only)
    quat_norm_var: float = 1e-9  # initial variance along q (the norm direction: no rotation, keeps P PD)
    # --- initial 1-sigma ---
    init_pos_sigma_m: float = 3.0
    init_vel_sigma_mps: float = 0.5
    init_att_sigma_rad: float = 5.0 * _DEG
    # heading separately (not in the paper; NaN = init_att_sigma_rad): the start attitude of an autopilot on
    # the ground has a compass heading that can be 10 deg off (ArduPilot SITL: 9-13 deg until its in-flight
    # alignment). Starting with a heading sigma that small makes the first GNSS-observed heading correction
    # leak into the z gyro bias (the only other way the filter can explain it): docs/estimator.md.
    init_yaw_sigma_rad: float = math.nan
    init_acc_bias_sigma_mps2: float = 0.2
    init_awnb_sigma: float = 0.2  # m/s^2 (AWNB) or dimensionless (AS)
    init_gyro_bias_sigma_radps: float = 0.5 * _DEG
    # --- GNSS measurement noise (1-sigma), eq. (25) sets ---
    gnss_pos_h_sigma_m: float = 1.0
    gnss_pos_v_sigma_m: float = 2.0
    gnss_vel_sigma_mps: float = 0.2
    gnss_outage_pos_sigma_m: float = 50.0
    gnss_outage_vel_sigma_mps: float = 10.0
    gnss_min_pos_sigma_m: float = 0.02  # floor for reported accuracies
    gnss_min_vel_sigma_mps: float = 0.02
    dop_threshold: float = 5.0  # norm(HDOP, VDOP) at or above which eq. (25) selects the outage set
    dop_hysteresis: float = 1.0  # leave the outage set only below threshold - hysteresis
    max_gnss_latency_s: float = 1.0  # older (or further in the future) fixes are rejected ("stale")
    lever_arm_body_m: tuple[float, float, float] = (0.0, 0.0, 0.0)  # r_gps^imu of eqs. (21)-(22)
    # --- attitude (y^q) measurement noise, body-frame small angles ---
    # With ahrs_offset (the product) the slow part of the unit's error is in the offset states; 1 deg
    # is kept for the rest (a smaller value helped the simulation but not the real logs: docs/estimator.md)
    att_sigma_rp_rad: float = 1.0 * _DEG
    att_sigma_yaw_rad: float = 2.0 * _DEG
    # --- UKF scaling and time handling ---
    ukf_alpha: float = 1.0
    ukf_beta: float = 2.0
    ukf_kappa: float = 0.0
    max_dt_s: float = 0.5  # IMU gaps above this are not integrated (counted in imu_gaps)
    # a shorter gap (> 2.5 nominal steps) is integrated with the sample after it (zero-order hold);
    # optionally the unknown motion over the missing time adds covariance (|a| ~ gap_acc_sigma,
    # |w| ~ gap_rate_sigma). Off by default: the service bridges/restarts over IMU gaps itself.
    gap_acc_sigma_mps2: float = 0.0
    gap_rate_sigma_radps: float = 0.0
    # --- AHRS offset states (product, not in the paper) ---
    # The IMU's attitude output wanders slowly (temperature, its own levelling): modelled as a first-order
    # Gauss-Markov offset o (3 states, body frame), so that y^q = q ⊗ exp(o) + white noise of att_sigma_*.
    ahrs_offset: bool = True
    ahrs_offset_sigma_rp_rad: float = 0.5 * _DEG  # stationary 1-sigma of the roll/pitch offset
    ahrs_offset_sigma_yaw_rad: float = 1.0 * _DEG
    ahrs_offset_tau_s: float = 600.0  # correlation time (docs/estimator.md: measured choice)
    # --- gyro bias drift states (product, not in the paper) ---
    # omega_b' = d, d' = white noise of gyro_drift_rw: a bias that ramps (warm-up, ArduPilot SITL's
    # SIM_DRIFT_SPEED of 0.05 deg/s per minute) is tracked without lag and extrapolated through an outage,
    # instead of being chased by a large bias random walk that also soaks up heading corrections.
    gyro_drift: bool = False
    gyro_drift_rw: float = 2e-6  # rad/s^2/sqrt(s)
    init_gyro_drift_sigma_radps2: float = 3e-5
    # --- barometer bias state (product, not in the paper; docs/estimator.md "Barometer") ---
    # y_baro = -p_d + b + white noise of baro_sigma_m, b the pressure-altitude offset of the NED origin
    # (weather, temperature, the airframe's static-pressure error), a random walk of baro_bias_rw. The state
    # is the last one; the service switches it on at the first barometer reading (``baro``).
    baro: bool = False
    baro_sigma_m: float = 0.5
    baro_bias_rw: float = 0.2  # m/sqrt(s) (docs/estimator.md "Barometer": measured choice)
    # which states a barometer reading updates: "vertical" (the height, the vertical velocity, the z
    # accelerometer biases and the barometer bias; a Schmidt/consider update for the rest) or "full"
    baro_update: str = "vertical"

    @classmethod
    def paper(cls) -> FilterConfig:
        """Lau et al. as published: PPS + AWNB + eq. (25) sets, augmented UKF, a_w with zero dynamics."""
        return cls(
            pps=True,
            awnb=True,
            accel_scale=False,
            dop_switching=True,
            augmented=True,
            use_reported_accuracy=False,
            outage_fuse=True,
            latency_compensation=False,
            awnb_rw=0.0,
            gap_acc_sigma_mps2=0.0,
            gap_rate_sigma_radps=0.0,
            ahrs_offset=False,
        )

    @classmethod
    def benchmark(cls) -> FilterConfig:
        """van der Merwe SPKF [12]: random-walk biases only, fixed covariances, GNSS fused as reported."""
        return cls(
            pps=False,
            awnb=False,
            accel_scale=False,
            dop_switching=False,
            augmented=True,
            use_reported_accuracy=False,
            outage_fuse=True,
            latency_compensation=False,
            awnb_rw=0.0,
            init_awnb_sigma=1e-3,
            gap_acc_sigma_mps2=0.0,
            gap_rate_sigma_radps=0.0,
            ahrs_offset=False,
        )

    @classmethod
    def autopilot_imu(cls) -> FilterConfig:
        """The product default for an autopilot's own IMU (Pixhawk class, read over MAVLink; not in the paper).

        Its gyro bias moves far more than an MTi's (ArduPilot SITL ramps it at 0.05 deg/s per minute, as a
        warming sensor does): the drift-rate states, and a bias random walk fast enough to follow what
        they do not explain. Measured on ArduPilot's own firmware (docs/estimator.md, "The closed loop").

        Sigma points at 0.6 sqrt(n) sigma instead of sqrt(n) sigma (``ukf_alpha`` 0.6, the smallest spread
        near 0.52 that keeps every covariance weight >= 0): at sqrt(n) (about 5 sigma for 28 states) the
        points of a take-off with the start's 1.6 deg tilt and 0.2 m/s^2 bias sigmas sample far outside
        the linear region, and the take-off moved the estimate 0.3 deg along the unobservable
        tilt/accelerometer-bias direction even on the simulator's truth as GNSS (docs/estimator.md, "Sigma
        point spread"). Eq. (23) as printed places them at one sigma.

        The accelerometer bias starts at 0.2 m/s^2 per axis in all (a_b and a_w 0.2/sqrt(2) each), the prior
        EKF3 and EKF2 put on their one bias state; ``FilterConfig()``'s 0.2 on each of the two is 0.28 on
        their sum. Before the first turn that prior decides the tilt/bias split (docs/estimator.md, "The
        closed loop", point 6).
        """
        each = 0.2 / math.sqrt(2.0)
        return cls(gyro_drift=True, gyro_bias_rw=3e-4, ukf_alpha=0.6, init_acc_bias_sigma_mps2=each,
                   init_awnb_sigma=each)

    def replace(self, **changes: object) -> FilterConfig:
        """``dataclasses.replace`` spelled as a method."""
        return dataclasses.replace(self, **changes)  # type: ignore[arg-type]


def _noise_scale(scale: float, sensor: str) -> float:
    """A white-noise variance scale as a float: finite and at least 1 (the configured density is the floor)."""
    s = float(scale)
    if not (math.isfinite(s) and s >= 1.0):
        raise ValueError(f"{sensor} noise scale must be finite and >= 1, got {scale!r}")
    return s


def _vec3(a: object) -> FloatArray | None:
    """A finite float (3,) array or None."""
    try:
        v = np.asarray(a, dtype=np.float64).reshape(3)
    except (TypeError, ValueError):
        return None
    return v if np.isfinite(v).all() else None


def _euler_cov(q: FloatArray, p_qq: FloatArray) -> FloatArray:
    """Roll/pitch/yaw covariance from the quaternion block: E (4 Ξ^T P_qq Ξ) E^T (scalar-math fast path).

    Same result as ``euler_cov_from_rotvec_cov(q, rotvec_cov_from_quat_cov(q, p_qq))``.
    """
    w, a, b, c = (float(v) for v in q)
    xi = np.array([[-a, -b, -c], [w, -c, b], [c, w, -a], [-b, a, w]])
    n2 = w * w + a * a + b * b + c * c
    roll = math.atan2(2.0 * (w * a + b * c), n2 - 2.0 * (a * a + b * b))
    pitch = math.asin(max(-1.0, min(1.0, 2.0 * (w * b - c * a) / n2)))
    sr, cr = math.sin(roll), math.cos(roll)
    cp = math.cos(pitch)
    cp = cp if abs(cp) > 1e-6 else math.copysign(1e-6, cp)
    tp = math.sin(pitch) / cp
    e = np.array([[1.0, sr * tp, cr * tp], [0.0, cr, -sr], [0.0, sr / cp, cr / cp]])
    j = (2.0 / n2) * (e @ xi.T)  # d(euler)/dq on the tangent space
    out: FloatArray = j @ p_qq @ j.T
    return 0.5 * (out + out.T)


_EMPTY = np.zeros(0)
_EMPTY2 = np.zeros((0, 0))


def _init_att_cov(q: FloatArray, sigma_tilt_rad: float, sigma_yaw_rad: float) -> FloatArray:
    """Quaternion covariance of a small attitude error with sigma_tilt about the NED north/east axes and
    sigma_yaw about NED down: dq = 0.5 Ξ(q) dθ_body, dθ_body = C^T dθ_ned (Ξ Ξ^T = I - q q^T)."""
    if not math.isfinite(sigma_yaw_rad) or sigma_yaw_rad == sigma_tilt_rad:
        out: FloatArray = 0.25 * sigma_tilt_rad**2 * (np.eye(4) - np.outer(q, q))
        return out
    xi = xi_matrix(q)
    c = M.dcm_batch(q[None, :])[0]
    s_body = c.T @ np.diag([sigma_tilt_rad**2, sigma_tilt_rad**2, sigma_yaw_rad**2]) @ c
    out = 0.25 * xi @ s_body @ xi.T
    return out


_UNKNOWN_VEL_VAR = 1.0e4  # (100 m/s)^2: the variance of a velocity component the receiver does not give
_DV_HIST_LEN = 1024  # IMU steps of velocity history kept for the GNSS velocity latency (2.5 s at 400 Hz)


class _DvHistory:
    """(t_us, cumulative predicted velocity change) of the last ``n`` filter steps, in a ring of numpy arrays:
    one append per predict costs two stores, and the latency search reads the history as arrays without
    rebuilding them from a list of tuples (which cost 0.3 ms a fix with 1024 entries)."""

    __slots__ = ("_c", "_len", "_next", "_t")

    def __init__(self, n: int) -> None:
        self._t = np.zeros(n)
        self._c = np.zeros((n, 3))
        self._next = 0
        self._len = 0

    def __len__(self) -> int:
        return self._len

    def clear(self) -> None:
        self._next = self._len = 0

    def append(self, t_us: int, cum: FloatArray) -> None:
        i = self._next
        self._t[i] = t_us
        self._c[i] = cum
        n = self._t.size
        self._next = (i + 1) % n
        self._len = min(self._len + 1, n)

    def last(self) -> FloatArray:
        out: FloatArray = self._c[self._next - 1]
        return out

    def first_t(self) -> float:
        return float(self._t[(self._next - self._len) % self._t.size])

    def last_t(self) -> float:
        return float(self._t[self._next - 1])

    def arrays(self) -> tuple[FloatArray, FloatArray]:
        """(times (n,), cumulative changes (n, 3)), oldest first (views while the ring has not wrapped)."""
        n, k = self._t.size, self._len
        start = (self._next - k) % n
        if start + k <= n:
            return self._t[start:start + k], self._c[start:start + k]
        return (np.concatenate([self._t[start:], self._t[:self._next]]),
                np.concatenate([self._c[start:], self._c[:self._next]]))


# the barometer (update_baro): the down components of position and velocity (the height and the vertical
# velocity), the z components of a_b and a_w (what FilterConfig.baro_update "vertical" corrects besides the
# bias; "height" only the first two; "full" every state)
_PD, _VD, _AB_Z, _AW_Z = M.POS.start + 2, M.VEL.start + 2, M.ACC_B.start + 2, M.ACC_W.start + 2
_BARO_ROWS: dict[str, tuple[int, ...] | None] = {
    "vertical": (_PD, _VD, _AB_Z, _AW_Z), "height": (_PD, _VD), "full": None}
# the variance of a barometer bias state not yet started (m^2): uncorrelated, so it keeps P positive definite
# and touches nothing; the next reading sets it (update_baro)
_BARO_PLACEHOLDER_VAR_M2 = 1.0

class NavFilter:
    """The navigation UKF. One instance per vehicle; not thread-safe; no clock, no I/O."""

    def __init__(self, config: FilterConfig | None = None) -> None:
        self._n = M.N_STATE
        self._gd: slice | None = None
        self._ib = -1  # the barometer bias column (FilterConfig.baro), -1 without it
        self._baro_ready = False  # the bias has been started from a reading (update_baro)
        self.rejected_baro = 0
        self._q_dt = -1.0
        self._offset_phi = 1.0
        self._acc_noise_scale = 1.0  # on acc_noise_density**2 (estimator.adaptive; set_acc_noise_scale)
        self._gyro_noise_scale = 1.0  # on gyro_noise_density**2 (estimator.imu_noise; set_gyro_noise_scale)
        self.config = config if config is not None else FilterConfig()  # derived tables: the setter
        n = self._n
        self._x = np.zeros(n)
        self._x[6] = 1.0
        self._P = np.eye(n)
        self._t_us = 0
        self._initialized = False
        self._gyro_raw = np.zeros(3)
        # (t_us, cumulative predicted velocity change) of the last second: v(t) - v(t - latency) for a
        # late GNSS velocity, from the prediction alone (see _dv_over)
        self._dv_hist = _DvHistory(_DV_HIST_LEN)
        self._Q_base = np.zeros((n, n))
        self._Q_base_att = np.zeros((n, n))
        self._q_att = 0.0
        self._jit_minus_att = 0.0
        self._Qn = np.zeros((M.N_NOISE, M.N_NOISE))
        self._dop_mode = Mode.NORMAL
        self._forced_outage = False
        self.reset_count = 0
        self.rejected_imu = 0
        self.rejected_gnss = 0
        self.rejected_attitude = 0
        self.imu_gaps = 0
        self.imu_short_gaps = 0
        self._dt_nominal = 0.0
        self.faults = 0
        self.imu_steps = 0
        self.last_rejection = ""

    # ------------------------------------------------------------------ configuration / life cycle
    @property
    def config(self) -> FilterConfig:
        """The configuration; assigning a new one (validated) keeps the state and rebuilds the tables."""
        return self._cfg

    @config.setter
    def config(self, cfg: FilterConfig) -> None:
        self.validate_config(cfg)
        n = M.N_STATE + (3 if cfg.ahrs_offset else 0) + (3 if cfg.gyro_drift else 0) + (1 if cfg.baro else 0)
        nb = n - 1 if cfg.baro else n  # the optional blocks in order: AHRS_O, gyro drift, baro bias (last)
        gd = slice(nb - 3, nb) if cfg.gyro_drift else None
        old = cast("FilterConfig | None", getattr(self, "_cfg", None))
        if old is not None and hasattr(self, "_x") and (
            n != self._n or cfg.ahrs_offset != old.ahrs_offset or cfg.gyro_drift != old.gyro_drift
        ):
            self._resize(n, old, cfg)  # optional states switched on or off: keep the rest
        self._n = n
        self._gd = gd
        self._ib = n - 1 if cfg.baro else -1
        sp = SigmaPoints(n, cfg.ukf_alpha, cfg.ukf_beta, cfg.ukf_kappa)
        # augmented form: only noise terms with non-zero variance enter the sigma points (a zero
        # variance, e.g. the paper's literal a_w of eq. (11), would make the augmented P singular)
        nz = [cfg.acc_noise_density, cfg.gyro_noise_density, cfg.acc_bias_rw, cfg.awnb_rw, cfg.gyro_bias_rw]
        noise_idx = np.array([3 * i + k for i, v in enumerate(nz) if v > 0.0 for k in range(3)], dtype=np.intp)
        lat = cfg.origin_lat_rad
        if math.isfinite(cfg.gravity_mps2):
            g = cfg.gravity_mps2
        elif math.isfinite(lat):
            g = gravity_mps2(lat)
        else:
            g = STANDARD_GRAVITY_MPS2
        self._cfg = cfg
        self._sp = sp
        self._noise_idx = noise_idx
        self._sp_aug_pred = SigmaPoints(n + len(noise_idx), cfg.ukf_alpha, cfg.ukf_beta, cfg.ukf_kappa)
        self._sp_aug_upd: dict[int, SigmaPoints] = {}
        self._grav = np.array([0.0, 0.0, g])
        if math.isfinite(lat):
            self._w_ie_ned = np.array(
                [EARTH_RATE_RADPS * math.cos(lat), 0.0, -EARTH_RATE_RADPS * math.sin(lat)]
            )  # Lau et al. eq. (18)
        else:
            self._w_ie_ned = np.zeros(3)
        self._lever = np.asarray(cfg.lever_arm_body_m, dtype=np.float64).reshape(3)
        self._q_dt = -1.0  # noise tables rebuilt at the next predict

    @staticmethod
    def validate_config(cfg: FilterConfig) -> None:
        """ValueError naming the first invalid field (the service validates a new config with it)."""
        if not (math.isnan(cfg.init_yaw_sigma_rad) or cfg.init_yaw_sigma_rad > 0.0):
            raise ValueError(f"init_yaw_sigma_rad must be positive or NaN, got {cfg.init_yaw_sigma_rad!r}")
        positive = [
            "acc_noise_density", "gyro_noise_density", "init_pos_sigma_m", "init_vel_sigma_mps",
            "init_att_sigma_rad", "init_acc_bias_sigma_mps2", "init_awnb_sigma",
            "init_gyro_bias_sigma_radps", "gnss_pos_h_sigma_m", "gnss_pos_v_sigma_m", "gnss_vel_sigma_mps",
            "gnss_outage_pos_sigma_m", "gnss_outage_vel_sigma_mps", "gnss_min_pos_sigma_m",
            "gnss_min_vel_sigma_mps", "att_sigma_rp_rad", "att_sigma_yaw_rad", "max_dt_s",
            "max_gnss_latency_s", "quat_jitter", "quat_norm_var", "ahrs_offset_sigma_rp_rad",
            "ahrs_offset_sigma_yaw_rad", "ahrs_offset_tau_s", "baro_sigma_m",
        ]
        for name in positive:
            v = getattr(cfg, name)
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"FilterConfig.{name} must be finite and > 0, got {v!r}")
        for name in ("acc_bias_rw", "awnb_rw", "gyro_bias_rw", "dop_hysteresis", "gap_acc_sigma_mps2",
                     "gap_rate_sigma_radps", "baro_bias_rw"):
            v = getattr(cfg, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"FilterConfig.{name} must be finite and >= 0, got {v!r}")
        if not np.isfinite(np.asarray(cfg.lever_arm_body_m, dtype=float)).all():
            raise ValueError("FilterConfig.lever_arm_body_m must be finite")
        if cfg.baro_update not in _BARO_ROWS:
            raise ValueError(f"FilterConfig.baro_update must be one of {tuple(_BARO_ROWS)}, got {cfg.baro_update!r}")

    def _offset_var(self, cfg: FilterConfig) -> FloatArray:
        """Stationary variances of the AHRS offset states (roll, pitch, yaw axes of the body)."""
        return np.array([cfg.ahrs_offset_sigma_rp_rad**2] * 2 + [cfg.ahrs_offset_sigma_yaw_rad**2])

    def _resize(self, n: int, old: FilterConfig, cfg: FilterConfig) -> None:
        """Add (at their prior, uncorrelated) or drop the optional states, keeping the others."""

        def blocks(c: FilterConfig, size: int) -> dict[str, list[int]]:
            b = {"base": list(range(M.N_STATE))}
            if c.ahrs_offset:
                b["offset"] = list(range(M.AHRS_O.start, M.AHRS_O.stop))
            end = size - 1 if c.baro else size
            if c.gyro_drift:
                b["drift"] = list(range(end - 3, end))
            if c.baro:
                b["baro"] = [size - 1]
            return b

        ob, nb = blocks(old, self._n), blocks(cfg, n)
        x, P = np.zeros(n), np.zeros((n, n))
        keep_new = [i for k in nb if k in ob for i in nb[k]]
        keep_old = [i for k in nb if k in ob for i in ob[k]]
        x[keep_new] = self._x[keep_old]
        P[np.ix_(keep_new, keep_new)] = self._P[np.ix_(keep_old, keep_old)]
        if "offset" in nb and "offset" not in ob:
            P[M.AHRS_O, M.AHRS_O] = np.diag(self._offset_var(cfg))
        if "drift" in nb and "drift" not in ob:
            d = nb["drift"]
            P[d, d] = cfg.init_gyro_drift_sigma_radps2**2
        if "baro" in nb and "baro" not in ob:
            P[n - 1, n - 1] = _BARO_PLACEHOLDER_VAR_M2
        if "baro" not in ob or "baro" not in nb:
            self._baro_ready = False
        self._x, self._P = x, P  # the noise tables follow at the next predict (the setter clears _q_dt)

    @property
    def initialized(self) -> bool:
        return self._initialized

    @property
    def t_us(self) -> int:
        """Time of the estimate (the last integrated IMU sample, or the initialisation time)."""
        return self._t_us

    @property
    def mode(self) -> Mode:
        """NORMAL / OUTAGE: eq. (25) with hysteresis (when dop_switching), or forced by the service."""
        return Mode.OUTAGE if (self._forced_outage or self._dop_mode is Mode.OUTAGE) else Mode.NORMAL

    @property
    def x(self) -> FloatArray:
        """A copy of the state mean: 19 states, 22 with ``ahrs_offset`` (layout in ``estimator.model``)."""
        return self._x.copy()

    @property
    def P(self) -> FloatArray:
        """A copy of the state covariance (19x19, or 22x22 with ``ahrs_offset``)."""
        return self._P.copy()

    def set_covariance(self, P: FloatArray) -> None:
        """Replace P (recovery tools and tests); must be (n, n) (n = 19, or 22 with ahrs_offset) and finite;
        is symmetrised."""
        P = np.asarray(P, dtype=np.float64)
        n = self._n
        if P.shape != (n, n) or not np.isfinite(P).all():
            raise ValueError(f"P must be a finite ({n}, {n}) array")
        self._P = 0.5 * (P + P.T)

    def counters(self) -> dict[str, int]:
        """Rejection/gap/fault/reset counters (for the service's status output)."""
        return {
            "imu_steps": self.imu_steps,
            "rejected_imu": self.rejected_imu,
            "rejected_gnss": self.rejected_gnss,
            "rejected_attitude": self.rejected_attitude,
            "rejected_baro": self.rejected_baro,
            "imu_gaps": self.imu_gaps,
            "imu_short_gaps": self.imu_short_gaps,
            "faults": self.faults,
            "reset_count": self.reset_count,
        }

    def initialize(
        self,
        t_us: int,
        pos_ned_m: FloatArray,
        vel_ned_mps: FloatArray,
        q_ned_from_body_wxyz: FloatArray,
    ) -> None:
        """Start the filter at ``t_us`` from a position/velocity/attitude; biases zero, P from config.

        Raises ValueError on non-finite or malformed input (nothing is changed then).
        """
        self._start(t_us, pos_ned_m, vel_ned_mps, q_ned_from_body_wxyz, keep_biases=False)

    def reset(
        self,
        t_us: int,
        pos_ned_m: FloatArray,
        vel_ned_mps: FloatArray,
        q_ned_from_body_wxyz: FloatArray,
        *,
        keep_biases: bool = False,
    ) -> None:
        """Re-initialise (e.g. after a FilterFault); increments ``reset_count``.

        ``keep_biases`` keeps the current bias estimates (their covariance back to the initial one).
        """
        self._start(t_us, pos_ned_m, vel_ned_mps, q_ned_from_body_wxyz, keep_biases=keep_biases)
        self.reset_count += 1

    def _start(
        self, t_us: int, pos: FloatArray, vel: FloatArray, q: FloatArray, *, keep_biases: bool
    ) -> None:
        p3, v3 = _vec3(pos), _vec3(vel)
        try:
            q4 = np.asarray(q, dtype=np.float64).reshape(4)
        except (TypeError, ValueError) as exc:
            raise ValueError("q_ned_from_body_wxyz must have 4 components") from exc
        qn = float(np.sqrt(q4 @ q4))
        if p3 is None or v3 is None or not np.isfinite(q4).all() or not qn > 1e-6:
            raise ValueError("initialize: position, velocity and quaternion must be finite (q non-zero)")
        n = self._n
        x = np.zeros(n)
        if keep_biases and self._initialized:
            x[10:n] = self._x[10:n]
        x[M.POS], x[M.VEL] = p3, v3
        x[M.QUAT] = q4 / qn * (1.0 if q4[0] >= 0.0 else -1.0)
        cfg = self.config
        d = np.zeros(n)
        if cfg.ahrs_offset:
            d[M.AHRS_O] = self._offset_var(cfg)
        if self._gd is not None:
            d[self._gd] = cfg.init_gyro_drift_sigma_radps2**2
        if self._ib >= 0:  # started from the next reading unless kept (update_baro); until then uncorrelated
            if keep_biases and self._baro_ready:
                d[self._ib] = cfg.baro_sigma_m**2 + cfg.init_pos_sigma_m**2
            else:
                d[self._ib] = _BARO_PLACEHOLDER_VAR_M2
                self._baro_ready = False
        d[M.POS] = cfg.init_pos_sigma_m**2
        d[M.VEL] = cfg.init_vel_sigma_mps**2
        d[M.ACC_B] = cfg.init_acc_bias_sigma_mps2**2
        d[M.ACC_W] = cfg.init_awnb_sigma**2
        d[M.GYR_B] = cfg.init_gyro_bias_sigma_radps**2
        P = np.diag(d)
        qv = x[M.QUAT]
        # small-angle attitude covariance in quaternion form: dq = 0.5 Ξ(q) dθ, Ξ Ξ^T = I - q q^T
        P[M.QUAT, M.QUAT] = _init_att_cov(qv, cfg.init_att_sigma_rad, cfg.init_yaw_sigma_rad) + (
            cfg.quat_norm_var * np.outer(qv, qv)
        )
        self._x, self._P = x, P
        self._t_us = int(t_us)
        self._dv_hist.clear()
        self._initialized = True
        self._dop_mode = Mode.NORMAL

    # ------------------------------------------------------------------ time update
    @property
    def acc_noise_scale(self) -> float:
        """The factor on the accelerometer white-noise variance ``acc_noise_density**2`` (1 = as configured)."""
        return self._acc_noise_scale

    def set_acc_noise_scale(self, scale: float) -> None:
        """Scale the accelerometer white-noise variance (not in the paper: the adaptive noise of
        ``estimator.adaptive``, which the service feeds from the GNSS velocity innovations). At least 1: the
        configured density is the floor. Takes effect at the next predict; state and covariance untouched."""
        s = _noise_scale(scale, "acc")
        if s != self._acc_noise_scale:
            self._acc_noise_scale = s
            self._q_dt = -1.0  # noise tables rebuilt at the next predict

    @property
    def gyro_noise_scale(self) -> float:
        """The factor on the gyro white-noise variance ``gyro_noise_density**2`` (1 = as configured)."""
        return self._gyro_noise_scale

    def set_gyro_noise_scale(self, scale: float) -> None:
        """Scale the gyro white-noise variance (not in the paper: the measured sample noise of
        ``estimator.imu_noise``). At least 1: the configured density is the floor. Takes effect at the next
        predict; state and covariance untouched."""
        s = _noise_scale(scale, "gyro")
        if s != self._gyro_noise_scale:
            self._gyro_noise_scale = s
            self._q_dt = -1.0  # noise tables rebuilt at the next predict

    def _reject_imu(self, reason: str) -> None:
        self.rejected_imu += 1
        self.last_rejection = f"imu: {reason}"

    def _noise_tables(self, dt: float) -> None:
        """Q (additive form) and Qn (augmented form) parts that depend only on dt; cached."""
        cfg = self.config
        qa = self._acc_noise_scale * cfg.acc_noise_density**2
        qg = self._gyro_noise_scale * cfg.gyro_noise_density**2
        n = self._n
        Q = np.zeros((n, n))
        i3 = np.eye(3)
        if cfg.ahrs_offset:  # exact first-order Gauss-Markov discretisation of the AHRS offset
            phi = math.exp(-dt / cfg.ahrs_offset_tau_s)
            self._offset_phi = phi
            Q[M.AHRS_O, M.AHRS_O] = np.diag(self._offset_var(cfg) * (1.0 - phi * phi))
        else:
            self._offset_phi = 1.0
        # white acceleration noise integrated into v and p (isotropic, so C Qa C^T = Qa)
        Q[M.POS, M.POS] = qa * dt**3 / 3.0 * i3
        Q[M.POS, M.VEL] = Q[M.VEL, M.POS] = qa * dt**2 / 2.0 * i3
        Q[M.VEL, M.VEL] = qa * dt * i3
        Q[M.ACC_B, M.ACC_B] = cfg.acc_bias_rw**2 * dt * i3  # eq. (9)
        Q[M.ACC_W, M.ACC_W] = cfg.awnb_rw**2 * dt * i3  # eq. (11) (+ the configured adaptation noise)
        Q[M.GYR_B, M.GYR_B] = cfg.gyro_bias_rw**2 * dt * i3  # eq. (20)
        gd = self._gd
        if gd is not None:  # integrated random walk of the drift rate (exact discretisation)
            qd = cfg.gyro_drift_rw**2
            Q[gd, gd] = qd * dt * i3
            Q[M.GYR_B, gd] = Q[gd, M.GYR_B] = qd * dt**2 / 2.0 * i3
            Q[M.GYR_B, M.GYR_B] += qd * dt**3 / 3.0 * i3
        if self._ib >= 0:  # the barometer bias random walk
            Q[self._ib, self._ib] = cfg.baro_bias_rw**2 * dt
        self._Q_base = Q
        self._q_att = 0.25 * qg * dt
        self._jit_minus_att = cfg.quat_jitter - self._q_att
        self._Q_base_att = Q.copy()
        self._Q_base_att[M.QUAT, M.QUAT] = self._q_att * np.eye(4)
        qn = np.zeros(M.N_NOISE)
        qn[M.NOISE_ACC] = qa / dt  # per-sample white noise of the measured specific force
        qn[M.NOISE_GYR] = qg / dt
        qn[M.NOISE_ACC_B] = cfg.acc_bias_rw**2 * dt
        qn[M.NOISE_ACC_W] = cfg.awnb_rw**2 * dt
        qn[M.NOISE_GYR_B] = cfg.gyro_bias_rw**2 * dt
        self._Qn = np.diag(qn[self._noise_idx])
        self._q_dt = dt

    def _quat_q(self, q: FloatArray, att_var: float) -> FloatArray:
        """Quaternion block of Q: 0.25 σ_g² dt Ξ Ξ^T (= (I - q q^T)) plus the jitter along q."""
        qq = np.outer(q, q)
        out: FloatArray = att_var * (np.eye(4) - qq) + self.config.quat_jitter * qq
        return out

    def _additive_Q(self, q: FloatArray) -> FloatArray:
        """Q of the additive form for the cached dt: base (with 0.25 σ_g² dt I on q) + rank-1 term."""
        Q = self._Q_base_att.copy()
        Q[M.QUAT, M.QUAT] += (self._jit_minus_att * q)[:, None] * q[None, :]
        return Q

    def predict(self, imu: ImuSample) -> None:
        """Eqs. (12)-(20): propagate mean and covariance to ``imu.t_us`` with one IMU sample.

        Rejected and counted (state untouched): before initialisation, non-finite values, time not
        increasing. A gap above ``max_dt_s`` is not integrated: time jumps to the sample, P grows by
        the process noise of the gap (capped at 10 s), ``imu_gaps`` counts it.
        Raises :class:`FilterFault` when P is not positive definite (state untouched).
        """
        if not self._initialized:
            self._reject_imu("not initialised")
            return
        acc, gyro = imu.acc_body_mps2, imu.gyro_body_radps
        if not (
            type(acc) is np.ndarray and type(gyro) is np.ndarray and acc.shape == (3,) and gyro.shape == (3,)
        ):
            acc_s, gyro_s = _vec3(acc), _vec3(gyro)  # slow path: lists, other dtypes, bad shapes
            if acc_s is None or gyro_s is None:
                self._reject_imu("non-finite or malformed sample")
                return
            acc, gyro = acc_s, gyro_s
        elif not math.isfinite(float(acc @ acc) + float(gyro @ gyro)):
            self._reject_imu("non-finite or malformed sample")
            return
        dt = (int(imu.t_us) - self._t_us) * 1e-6
        if dt <= 0.0:
            self._reject_imu("time not increasing" if dt < 0.0 else "duplicate time")
            return
        cfg = self.config
        if dt > cfg.max_dt_s:
            self.imu_gaps += 1
            self.last_rejection = f"imu: gap of {dt:.3f} s not integrated"
            g = min(dt, 10.0)
            self._noise_tables(g)
            Q = self._Q_base.copy()
            Q[M.QUAT, M.QUAT] = self._quat_q(self._x[M.QUAT], self._q_att)
            self._P = self._P + Q
            self._t_us = int(imu.t_us)
            self._dv_hist.clear()  # the velocity change across the gap is unknown
            self._gyro_raw = gyro
            return
        if abs(dt - self._q_dt) > 1e-9:
            self._noise_tables(dt)
        x, P = self._x, self._P
        rate_corr: FloatArray | None = None
        acc_corr: FloatArray | None = None
        if cfg.earth_rate or cfg.transport_rate:
            rate_corr, acc_corr = self._earth_terms(x)
        awnb, scale, grav = cfg.awnb, cfg.accel_scale, self._grav
        gdc = self._gd
        try:
            if cfg.augmented:

                nidx, full = self._noise_idx, len(self._noise_idx) == M.N_NOISE
                phi = self._offset_phi

                def fa(X: FloatArray, Wa: FloatArray) -> FloatArray:
                    if full:
                        W = Wa
                    else:
                        W = np.zeros((X.shape[0], M.N_NOISE))
                        W[:, nidx] = Wa
                    return M.propagate(
                        X, acc, gyro, dt, grav, awnb=awnb, accel_scale=scale,
                        rate_corr_body_radps=rate_corr, acc_corr_ned_mps2=acc_corr, W=W, offset_phi=phi,
                        gyro_drift=gdc,
                    )

                q = x[M.QUAT]
                jit = np.zeros_like(P)  # the norm-direction jitter only (the noise is in the points)
                jit[M.QUAT, M.QUAT] = (cfg.quat_jitter * q)[:, None] * q[None, :]
                if cfg.ahrs_offset:  # the AHRS offset's Gauss-Markov noise, additive (it enters no other state)
                    jit[M.AHRS_O, M.AHRS_O] = self._Q_base[M.AHRS_O, M.AHRS_O]
                if self._gd is not None:  # the drift rate's noise, additive as well
                    jit[self._gd, self._gd] = self._Q_base[self._gd, self._gd]
                if self._ib >= 0:  # the barometer bias random walk, additive (it enters no other state)
                    jit[self._ib, self._ib] = self._Q_base[self._ib, self._ib]
                x_new, P_new = predict_augmented(x, P, fa, self._Qn, self._sp_aug_pred, M.state_mean, None, jit)
            else:

                phi = self._offset_phi

                def f(X: FloatArray) -> FloatArray:
                    return M.propagate(
                        X, acc, gyro, dt, grav, awnb=awnb, accel_scale=scale,
                        rate_corr_body_radps=rate_corr, acc_corr_ned_mps2=acc_corr, offset_phi=phi,
                        gyro_drift=gdc,
                    )

                x_new, P_new = predict_additive(x, P, f, self._additive_Q(x[M.QUAT]), self._sp, M.state_mean)
        except FilterFault:
            self.faults += 1
            raise
        nom = self._dt_nominal
        if nom > 0.0 and dt > 2.5 * nom:
            self.imu_short_gaps += 1
            if cfg.gap_acc_sigma_mps2 > 0.0 or cfg.gap_rate_sigma_radps > 0.0:
                P_new = P_new + self._gap_Q(x_new[M.QUAT], dt - nom)
        elif nom == 0.0 or dt < 1.8 * nom:
            self._dt_nominal = dt if nom == 0.0 else 0.95 * nom + 0.05 * dt
        h = self._dv_hist
        h.append(int(imu.t_us), (h.last() if len(h) else 0.0) + (x_new[M.VEL] - x[M.VEL]))
        self._x, self._P = x_new, P_new
        self._t_us = int(imu.t_us)
        self._gyro_raw = gyro
        self.imu_steps += 1

    def _gap_Q(self, q: FloatArray, miss_s: float) -> FloatArray:
        """Covariance of the unknown motion over ``miss_s`` of missing IMU data (not in the paper).

        An unknown but steady acceleration of size gap_acc_sigma and rate of size gap_rate_sigma over the
        gap: velocity sigma a*T, position sigma a*T^2/2 (fully correlated), attitude sigma w*T.
        """
        c = self.config
        va, vr = c.gap_acc_sigma_mps2**2, c.gap_rate_sigma_radps**2
        Q = np.zeros((self._n, self._n))
        i3 = np.eye(3)
        Q[M.POS, M.POS] = va * miss_s**4 / 4.0 * i3
        Q[M.POS, M.VEL] = Q[M.VEL, M.POS] = va * miss_s**3 / 2.0 * i3
        Q[M.VEL, M.VEL] = va * miss_s**2 * i3
        Q[M.QUAT, M.QUAT] = 0.25 * vr * miss_s**2 * (np.eye(4) - np.outer(q, q))
        return Q

    def _earth_terms(self, x: FloatArray) -> tuple[FloatArray, FloatArray]:
        """C^T (omega_ie + omega_en) in body (eq. (17)) and -(2 omega_ie + omega_en) × v (eq. (1)).

        Evaluated at the mean (their spread over the sigma points is below 1e-9 rad/s).
        """
        cfg = self.config
        w_ie = self._w_ie_ned if cfg.earth_rate else np.zeros(3)
        w_en = np.zeros(3)
        if cfg.transport_rate and math.isfinite(cfg.origin_lat_rad):
            lat = cfg.origin_lat_rad
            r = WGS84_A_M - float(x[2])
            vn, ve = float(x[3]), float(x[4])
            w_en = np.array([ve / r, -vn / r, -ve * math.tan(lat) / r])
        w_in = w_ie + w_en
        c = M.dcm_batch(x[None, M.QUAT])[0]
        rate_body: FloatArray = c.T @ w_in  # C^T omega^n of eq. (17)
        cor: FloatArray = -M.cross_batch(2.0 * w_ie + w_en, x[M.VEL])
        return rate_body, cor

    # ------------------------------------------------------------------ measurement updates
    def _sp_upd(self, m: int) -> SigmaPoints:
        sp = self._sp_aug_upd.get(m)
        if sp is None:
            c = self.config
            sp = SigmaPoints(self._n + m, c.ukf_alpha, c.ukf_beta, c.ukf_kappa)
            self._sp_aug_upd[m] = sp
        return sp

    def _update(
        self, hx: M.MeasBatchFn, z: FloatArray, R: FloatArray, where: str
    ) -> UpdateResult:
        if self.config.augmented:

            def ha(X: FloatArray, V: FloatArray) -> FloatArray:
                out: FloatArray = hx(X) + V
                return out

            return update_augmented(self._x, self._P, ha, z, R, self._sp_upd(z.shape[0]), where=where)
        return update_additive(self._x, self._P, hx, z, R, self._sp, where=where)

    def _commit(self, x: FloatArray, P: FloatArray) -> None:
        q = x[M.QUAT]
        x[M.QUAT] = q / math.sqrt(float(q @ q))
        self._x, self._P = x, P

    def _gnss_R(self, fix: GnssFix, outage_set: bool) -> tuple[FloatArray, FloatArray]:
        """Diagonal variances (pos (3,), vel (3,)) for the GNSS channels: eq. (25) sets or reported."""
        c = self.config
        if outage_set:
            return np.full(3, c.gnss_outage_pos_sigma_m**2), np.full(3, c.gnss_outage_vel_sigma_mps**2)
        sh, sv, svel = c.gnss_pos_h_sigma_m, c.gnss_pos_v_sigma_m, c.gnss_vel_sigma_mps
        if c.use_reported_accuracy:
            if math.isfinite(fix.h_acc_m) and fix.h_acc_m > 0.0:
                sh = max(fix.h_acc_m, c.gnss_min_pos_sigma_m)
                sv = max(fix.v_acc_m, c.gnss_min_pos_sigma_m) if math.isfinite(fix.v_acc_m) else 2.0 * sh
            elif math.isfinite(fix.v_acc_m) and fix.v_acc_m > 0.0:
                sv = max(fix.v_acc_m, c.gnss_min_pos_sigma_m)
            if math.isfinite(fix.vel_acc_mps) and fix.vel_acc_mps > 0.0:
                svel = max(fix.vel_acc_mps, c.gnss_min_vel_sigma_mps)
        if fix.fix_type == FixType.FIX_2D:
            sv = max(sv, c.gnss_outage_pos_sigma_m)  # no vertical information in a 2D fix
        return np.array([sh * sh, sh * sh, sv * sv]), np.full(3, svel * svel)

    def _next_dop_mode(self, fix: GnssFix) -> Mode:
        """Eq. (25) with hysteresis on norm(HDOP, VDOP); unknown DOP keeps the current mode."""
        c = self.config
        mode = self._dop_mode
        if not c.dop_switching:
            return Mode.NORMAL
        dn = fix.dop_norm
        if not math.isfinite(dn):
            return mode
        if mode is Mode.NORMAL and dn >= c.dop_threshold:
            return Mode.OUTAGE
        if mode is Mode.OUTAGE and dn < c.dop_threshold - c.dop_hysteresis:
            return Mode.NORMAL
        return mode

    def force_outage(self, on: bool) -> None:
        """The service's outage detector forces (or releases) the OUTAGE mode."""
        self._forced_outage = bool(on)

    def inject_acc_bias_fault(self, delta_body_mps2: FloatArray) -> None:
        """TEST HOOK (the service's ``faults.*`` keys): add ``delta_body_mps2`` to the accelerometer-bias
        state, making the estimate deliberately wrong. Never called in normal operation."""
        d = _vec3(delta_body_mps2)
        if d is None or not self._initialized:
            raise ValueError("inject_acc_bias_fault: a finite 3-vector, on an initialised filter")
        self._x[M.ACC_B] = self._x[M.ACC_B] + d

    def update_gnss(
        self, fix: GnssFix, *, gate_nis: float | None = None, dry_run: bool = False, joint_gate: bool = False
    ) -> list[FusionReport]:
        """Fuse one GNSS fix (position with eq. (21), velocity with eq. (22)); reports ``[vel, pos]``.

        Each channel's report has its innovation, S, NIS, whether it was fused and why not
        (``reason``: "absent", "no-fix", "stale", "outage", "gate", "dry-run", "not initialised",
        "non-finite"). A channel that is absent has empty arrays and NaN NIS. With ``pps`` and both
        channels fused, the mean update follows Fig. 9 (docs/estimator.md). ``dry_run`` computes the
        innovations with the state, covariance and mode untouched. ``joint_gate`` (not in the paper): when
        one channel fails the gate, the other is not fused either (reason "gate" for both).
        """
        chans: tuple[str, str] = ("gnss_vel", "gnss_pos")
        t = int(fix.t_us)
        reason: dict[str, str] = {}
        vel_in = fix.vel_ned_mps
        vz_unknown = False
        if vel_in is not None:
            try:
                va = np.asarray(vel_in, dtype=np.float64).reshape(3)
            except (TypeError, ValueError):
                va = np.full(3, math.nan)
            if np.isfinite(va[:2]).all() and not math.isfinite(float(va[2])):
                # a receiver (or GPS_RAW_INT) without vertical velocity: fused as unknown (R_zz huge), so
                # it carries no information; the value is the prediction's, only to keep the algebra finite
                vz_unknown = True
                vel_in = np.array([va[0], va[1], float(self._x[5])])
        vel = None if vel_in is None else _vec3(vel_in)
        pos = None if fix.pos_ned_m is None else _vec3(fix.pos_ned_m)
        bad = (vel_in is not None and vel is None) or (fix.pos_ned_m is not None and pos is None)
        if not self._initialized or bad:
            why = "not initialised" if not self._initialized else "non-finite"
            if bad:
                self.rejected_gnss += 1
                self.last_rejection = "gnss: non-finite or malformed fix"
            return [self._empty_report(ch, t, why) for ch in chans]
        next_mode = self._next_dop_mode(fix)
        mode = Mode.OUTAGE if (self._forced_outage or next_mode is Mode.OUTAGE) else Mode.NORMAL
        if not dry_run:
            self._dop_mode = next_mode
        c = self.config
        no_fix = fix.fix_type < FixType.FIX_2D
        latency = (self._t_us - t) * 1e-6 + (fix.age_s if math.isfinite(fix.age_s) else 0.0)
        stale = abs(latency) > c.max_gnss_latency_s
        data: dict[str, FloatArray] = {}
        for ch, val in (("gnss_vel", vel), ("gnss_pos", pos)):
            if val is None:
                reason[ch] = "no-fix" if (no_fix or ch == "gnss_pos") else "absent"
            elif no_fix:
                reason[ch] = "no-fix"
            elif stale:
                reason[ch] = "stale"
            else:
                data[ch] = val
        if stale and data == {} and not no_fix:
            self.rejected_gnss += 1
            self.last_rejection = f"gnss: stale fix ({latency:.3f} s)"
        outage_set = c.dop_switching and mode is Mode.OUTAGE
        r_pos, r_vel = self._gnss_R(fix, outage_set)
        if vz_unknown:
            r_vel = r_vel.copy()
            r_vel[2] = _UNKNOWN_VEL_VAR
        lat_s = latency if c.latency_compensation else 0.0
        gyro = self._gyro_raw
        lever = self._lever
        blocks = {"gnss_vel": r_vel, "gnss_pos": r_pos}
        dv_lat = self._dv_over(lat_s) if lat_s > 0.0 else None

        def run(sel: list[str]) -> UpdateResult:
            def hx(X: FloatArray) -> FloatArray:
                parts = [
                    M.h_gnss_vel(X, lever, gyro, dv_lat) if ch == "gnss_vel" else M.h_gnss_pos(X, lever, lat_s)
                    for ch in sel
                ]
                return parts[0] if len(parts) == 1 else np.concatenate(parts, axis=1)

            z = np.concatenate([data[ch] for ch in sel])
            R = np.diag(np.concatenate([blocks[ch] for ch in sel]))
            return self._update(hx, z, R, "update " + "+".join(sel))

        cand = [ch for ch in chans if ch in data]
        if not cand:
            return [self._empty_report(ch, t, reason[ch], mode) for ch in chans]
        try:
            res = run(cand)
        except FilterFault:
            self.faults += 1
            raise
        sub = self._channel_stats(res, cand)
        allow = not (outage_set and not c.outage_fuse)
        fused: list[str] = []
        for ch in cand:
            if dry_run:
                reason[ch] = "dry-run"
            elif not allow:
                reason[ch] = "outage"
            elif gate_nis is not None and not sub[ch][2] <= gate_nis:
                reason[ch] = "gate"
            else:
                fused.append(ch)
        if joint_gate and fused and len(fused) < len(cand) and any(reason.get(ch) == "gate" for ch in cand):
            for ch in fused:
                reason[ch] = "gate"
            fused = []
        if fused:
            try:
                final = res if fused == cand else run(fused)
                x_new = self._pps_mean(final, fused) if (c.pps and len(fused) == 2) else final.x.copy()
            except FilterFault:
                self.faults += 1
                raise
            self._commit(x_new, final.P)
        reports = []
        for ch in chans:
            if ch in sub:
                nu, S, nis = sub[ch]
                ok = ch in fused
                reports.append(FusionReport(ch, t, nu, S, nis, ok, "" if ok else reason[ch], mode))
            else:
                reports.append(self._empty_report(ch, t, reason[ch], mode))
        return reports

    def _dv_over(self, latency_s: float) -> FloatArray | None:
        """The predicted velocity change over the last ``latency_s``: v(t) - v(t - latency).

        Not in the paper. A GNSS velocity that is ``latency_s`` old is compared with ``v - dv``
        instead of ``v``: during an acceleration of 2 m/s^2 a 0.12 s old velocity is 0.24 m/s behind,
        which the update would otherwise read as a tilt or an accelerometer bias (the error that the
        closed-loop flights showed, docs/estimator.md "GNSS latency"). From the prediction increments
        only, so the updates' own corrections are not counted as motion. None when the history does
        not reach back that far (then uncompensated, as before).
        """
        h = self._dv_hist
        if len(h) < 2:
            return None
        t_back = h.last_t() - int(latency_s * 1e6)
        if t_back < h.first_t():
            return None
        # the newest entry at or before t_back, linearly interpolated to it
        ts, cs = h.arrays()
        lo = min(max(int(np.searchsorted(ts, t_back, side="right")) - 1, 0), len(ts) - 2)
        t0, t1 = float(ts[lo]), float(ts[lo + 1])
        c0, c1 = cs[lo], cs[lo + 1]
        w = 0.0 if t1 == t0 else min(max((t_back - t0) / (t1 - t0), 0.0), 1.0)
        out: FloatArray = cs[-1] - (c0 + w * (c1 - c0))
        return out

    def cum_dv_at(self, times_us: FloatArray) -> FloatArray | None:
        """The cumulative predicted velocity change (prediction increments only, NED, m/s) at each of
        ``times_us``, linearly interpolated in the history of filter steps, shape (n, 3); None when a time
        is outside the history (before its start or after the filter's time). Differences of it are what
        the strapdown alone says the velocity did between two past times (the GNSS latency estimate,
        ``estimator.latency``)."""
        h = self._dv_hist
        if len(h) < 2:
            return None
        t = np.asarray(times_us, dtype=np.float64).reshape(-1)
        if t.size == 0 or float(t.min()) < h.first_t() or float(t.max()) > h.last_t():
            return None
        ts, cs = h.arrays()
        out: FloatArray = np.column_stack([np.interp(t, ts, cs[:, k]) for k in range(3)])
        return out

    def _pps_mean(self, res: UpdateResult, sel: list[str]) -> FloatArray:
        """Fig. 9 steps 4.6.1-4.6.4 on the joint [vel, pos] update (interpretation: docs/estimator.md).

        4.6.1 v+ = v- + K_v nu; 4.6.2 y* = y with the velocity slot replaced by the just-updated
        velocity (expressed as an antenna-velocity measurement: y*_v = y_hat_v + (v+ - v-)); 4.6.3
        p+ = p- + K_p (y* - y_hat); 4.6.4 every other state with K (y - y_hat). P is the standard 4.7.
        """
        iv = sel.index("gnss_vel") * 3
        K, nu = res.K, res.innovation
        x = self._x.copy()
        dv = K[M.VEL] @ nu  # Fig. 9 step 4.6.1
        nu_star = nu.copy()
        nu_star[iv : iv + 3] = dv  # Fig. 9 step 4.6.2: y*_v - y_hat_v = v+ - v-
        x[M.VEL] += dv
        x[M.POS] += K[M.POS] @ nu_star  # Fig. 9 step 4.6.3
        x[6:] += K[6:] @ nu  # Fig. 9 step 4.6.4 (and the AHRS offset states, when present)
        return x

    @staticmethod
    def _channel_stats(res: UpdateResult, sel: list[str]) -> dict[str, tuple[FloatArray, FloatArray, float]]:
        out = {}
        for i, ch in enumerate(sel):
            s = slice(3 * i, 3 * i + 3)
            nu = res.innovation[s].copy()
            S = res.S[s, s].copy()
            if len(sel) == 1:
                nis = res.nis
            else:  # the channel's own NIS from its block of S (a principal block of a PD S is PD)
                w = solve_lower(cholesky_lower(S, "channel nis"), nu)
                nis = float(w @ w)
            out[ch] = (nu, S, nis)
        return out

    def _empty_report(self, ch: str, t: int, reason: str, mode: Mode | None = None) -> FusionReport:
        return FusionReport(ch, t, _EMPTY, _EMPTY2, math.nan, False, reason, self.mode if mode is None else mode)

    def update_attitude(self, att: AttitudeSample, *, gate_nis: float | None = None) -> FusionReport:
        """Fuse the IMU's own attitude output (the y^q of Fig. 9) as a 3-axis small-angle residual."""
        t = int(att.t_us)
        if not self._initialized:
            return FusionReport("attitude", t, _EMPTY, _EMPTY2, math.nan, False, "not initialised", self.mode)
        try:
            q = np.asarray(att.q_ned_from_body_wxyz, dtype=np.float64).reshape(4)
        except (TypeError, ValueError):
            q = np.full(4, math.nan)
        qn = float(np.sqrt(q @ q)) if np.isfinite(q).all() else math.nan
        if not (math.isfinite(qn) and abs(qn - 1.0) < 0.1):
            self.rejected_attitude += 1
            self.last_rejection = "attitude: non-finite or non-unit quaternion"
            return FusionReport("attitude", t, _EMPTY, _EMPTY2, math.nan, False, "non-finite", self.mode)
        q = q / qn
        c = self.config
        R = np.diag([c.att_sigma_rp_rad**2, c.att_sigma_rp_rad**2, c.att_sigma_yaw_rad**2])

        def hx(X: FloatArray) -> FloatArray:
            return M.h_attitude(X, q, c.ahrs_offset)

        try:
            res = self._update(hx, np.zeros(3), R, "update attitude")
        except FilterFault:
            self.faults += 1
            raise
        if gate_nis is not None and not res.nis <= gate_nis:
            return FusionReport("attitude", t, res.innovation, res.S, res.nis, False, "gate", self.mode)
        self._commit(res.x.copy(), res.P)
        return FusionReport("attitude", t, res.innovation, res.S, res.nis, True, "", self.mode)

    def update_baro(self, baro: BaroSample, *, gate_nis: float | None = None) -> FusionReport:
        """Fuse a barometer reading (not in the paper): y = -p_d + b, b the bias state (docs/estimator.md
        "Barometer"). Needs ``FilterConfig.baro``. The first reading after a start (or after the state was
        switched on) starts the bias instead, exactly: b = y + p_d with its covariance, so that reading carries
        no height information (reason "bias start"). Rejected and counted: NaN (reason "non-finite"); a
        filter without the state gives reason "absent"."""
        t = int(baro.t_us)
        if not self._initialized:
            return self._empty_report("baro", t, "not initialised")
        ib = self._ib
        if ib < 0:
            return self._empty_report("baro", t, "absent")
        z = float(baro.alt_m)
        if not math.isfinite(z):
            self.rejected_baro += 1
            self.last_rejection = "baro: non-finite altitude"
            return self._empty_report("baro", t, "non-finite")
        r = self.config.baro_sigma_m**2
        if not self._baro_ready:
            x, P = self._x.copy(), self._P.copy()
            x[ib] = z + x[_PD]  # b = y + p_d, linear: its covariance is exact
            row = P[_PD].copy()
            row[ib] = P[_PD, _PD] + r
            P[ib, :] = row
            P[:, ib] = row
            self._x, self._P = x, P
            self._baro_ready = True
            return self._empty_report("baro", t, "bias start")

        def hx(X: FloatArray) -> FloatArray:
            out: FloatArray = (X[:, ib] - X[:, _PD])[:, None]
            return out

        try:
            res = self._update(hx, np.array([z]), np.array([[r]]), "update baro")
        except FilterFault:
            self.faults += 1
            raise
        if gate_nis is not None and not res.nis <= gate_nis:
            return FusionReport("baro", t, res.innovation, res.S, res.nis, False, "gate", self.mode)
        rows = _BARO_ROWS[self.config.baro_update]
        x_new, P_new = (res.x.copy(), res.P) if rows is None else self._schmidt(res, [*rows, ib])
        self._commit(x_new, P_new)
        return FusionReport("baro", t, res.innovation, res.S, res.nis, True, "", self.mode)

    def _schmidt(self, res: UpdateResult, rows: list[int]) -> tuple[FloatArray, FloatArray]:
        """The update ``res`` applied to the states ``rows`` only (Schmidt's consider update; not in the
        paper): the others keep their estimate and their own covariance, and their cross-covariance with the
        updated ones follows exactly. With K the full gain, M the selection of ``rows`` and C = K S K^T:
        x+ = x + M K nu, P+ = P - M C - C M + M C M (Joseph form for the gain M K, which is not optimal, so
        P+ is the true covariance of that suboptimal update, never smaller than the optimal one)."""
        m = np.zeros(self._n)
        m[rows] = 1.0
        K = res.K
        x_new: FloatArray = self._x + (m[:, None] * K) @ res.innovation
        C = K @ res.S @ K.T
        mc = m[:, None] * C
        P_new: FloatArray = self._P - mc - mc.T + mc * m[None, :]
        return x_new, 0.5 * (P_new + P_new.T)

    @property
    def baro_bias_m(self) -> float:
        """The barometer bias estimate (pressure altitude of the NED origin, m); NaN before it has started."""
        return float(self._x[self._ib]) if (self._ib >= 0 and self._baro_ready) else math.nan

    # ------------------------------------------------------------------ output
    def state(self) -> NavState:
        """Snapshot at the last IMU time, with 3x3 covariances for MAVLink's covariance fields."""
        x, P = self._x, self._P
        q = x[M.QUAT].copy()
        sign = 1.0 if q[0] >= 0.0 else -1.0
        att_cov = _euler_cov(q, P[M.QUAT, M.QUAT])
        return NavState(
            t_us=self._t_us,
            pos_ned_m=x[M.POS].copy(),
            vel_ned_mps=x[M.VEL].copy(),
            q_ned_from_body_wxyz=sign * q,
            acc_bias_body_mps2=x[M.ACC_B].copy(),
            acc_awnb_body_mps2=x[M.ACC_W].copy(),
            gyro_bias_body_radps=x[M.GYR_B].copy(),
            gyro_body_radps=self._gyro_raw - x[M.GYR_B],
            pos_cov_ned_m2=P[M.POS, M.POS].copy(),
            vel_cov_ned_m2ps2=P[M.VEL, M.VEL].copy(),
            att_cov_rad2=att_cov,
            mode=self.mode,
            reset_count=self.reset_count,
            extra={k: float(v) for k, v in self.counters().items()},
            att_offset_body_rad=x[M.AHRS_O].copy() if self.config.ahrs_offset else np.zeros(3),
            gyro_drift_body_radps2=x[self._gd].copy() if self._gd is not None else np.zeros(3),
        )
