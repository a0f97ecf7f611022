"""Inputs and outputs of the estimator: the one boundary every sample crosses.

Conventions (used in every name of this package):
- navigation frame ``ned``: local North-East-Down, origin at the autopilot's EKF origin (paper Fig. 2);
- body frame ``body``: the IMU sensor frame, Forward-Right-Down (FRD);
- units in the name suffix: ``_m``, ``_mps``, ``_mps2``, ``_radps``, ``_rad``, ``_us`` (microseconds);
- quaternions are scalar-first ``wxyz`` and named by the rotation they perform:
  ``q_ned_from_body_wxyz`` rotates a body vector into NED (the paper's C_b^n, eq. 14).

Time is always passed in (``t_us``, the sensor's own time base, normally the autopilot's boot time);
nothing in ``estimator`` reads a clock.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

NAN = float("nan")


class FixType(enum.IntEnum):
    """GNSS fix quality in MAVLink GPS_FIX_TYPE numbering (what every driver maps to)."""

    NO_GPS = 0
    NO_FIX = 1
    FIX_2D = 2
    FIX_3D = 3
    DGPS = 4
    RTK_FLOAT = 5
    RTK_FIXED = 6
    STATIC = 7
    PPP = 8


class Mode(enum.Enum):
    """GNSS channel mode of the filter: the two covariance sets of Lau et al. eq. (25)."""

    NORMAL = "normal"
    OUTAGE = "outage"


@dataclass(frozen=True, slots=True)
class ImuSample:
    """One strapdown IMU sample: specific force and angular rate in the body FRD frame."""

    t_us: int
    acc_body_mps2: FloatArray  # shape (3,), specific force (reads about -9.8 on z when level at rest)
    gyro_body_radps: FloatArray  # shape (3,)


@dataclass(frozen=True, slots=True)
class ImuIncrement(ImuSample):
    """An IMU's own coning/sculling-compensated increments over the interval (t_us - dt_us, t_us].

    An Xsens MTi's DeltaQ / DeltaV (MTData2 0x8030 / 0x4010, integrated inside the unit at up to 2 kHz):
    ``dq_body_wxyz`` rotates the body frame at the interval's end into the one at its start (q(t-dt)^-1
    ⊗ q(t), the attitude change), ``dv_body_mps`` is the specific-force velocity change in the body frame
    at the interval's start (docs/estimator.md, "IMU increments": the convention chosen where the vendor
    does not say). ``acc_body_mps2`` / ``gyro_body_radps`` hold the equivalent constant sample over the
    interval (``estimator.imu_deltas.increment``), so everything that reads samples reads these too;
    ``estimator.imu_deltas.DeltaAccumulator`` composes the increments themselves, exactly.
    """

    dt_us: int = 0
    dq_body_wxyz: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    dv_body_mps: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True, slots=True)
class AttitudeSample:
    """The IMU's/AHRS's own attitude output, the y^q measurement of Fig. 9."""

    t_us: int
    q_ned_from_body_wxyz: FloatArray  # shape (4,), unit norm


@dataclass(frozen=True, slots=True)
class BaroSample:
    """One barometer reading as a pressure altitude (not in the paper: the vertical aid of an outage).

    ``alt_m`` is the ISA pressure altitude, up, m (``estimator.baro.pressure_altitude_m``); its offset from
    the NED origin's height is unknown and drifts (weather, temperature, rotor downwash), which the filter
    estimates as the barometer bias state (docs/estimator.md "Barometer").
    """

    t_us: int
    alt_m: float


@dataclass(frozen=True, slots=True)
class GnssFix:
    """One GNSS solution already expressed in the local NED frame of the origin.

    ``pos_ned_m`` is the antenna position; ``vel_ned_mps`` the antenna velocity (``None`` when the
    receiver gives none). Unknown scalar quality figures are NaN. ``age_s`` is how old the solution
    was when it was stamped with ``t_us`` (receiver latency), 0 when unknown.
    """

    t_us: int
    pos_ned_m: FloatArray | None
    vel_ned_mps: FloatArray | None
    fix_type: FixType = FixType.FIX_3D
    hdop: float = NAN
    vdop: float = NAN
    h_acc_m: float = NAN
    v_acc_m: float = NAN
    vel_acc_mps: float = NAN
    num_sats: int = -1
    age_s: float = 0.0

    @property
    def dop_norm(self) -> float:
        """norm(sigma_i^gps) of eq. (25): the Euclidean norm of (HDOP, VDOP); NaN parts are skipped."""
        parts = [d for d in (self.hdop, self.vdop) if np.isfinite(d)]
        return float(np.hypot(parts[0], parts[1])) if len(parts) == 2 else (parts[0] if parts else NAN)


@dataclass(frozen=True, slots=True)
class GnssGeodetic:
    """One GNSS report as a receiver/autopilot gives it (geodetic, before the local frame).

    What the MAVLink input, the NovAtel/NMEA drivers and the simulator all produce. Unknown scalar
    quality figures are NaN; ``vel_ned_mps`` is ``None`` when the receiver gives no velocity.
    ``alt_m`` is on the datum of the source (normally MSL). Convert with
    ``estimator.geodesy.fix_from_geodetic``.
    """

    t_us: int
    lat_deg: float
    lon_deg: float
    alt_m: float
    vel_ned_mps: FloatArray | None
    fix_type: FixType
    hdop: float = NAN
    vdop: float = NAN
    h_acc_m: float = NAN
    v_acc_m: float = NAN
    vel_acc_mps: float = NAN
    num_sats: int = -1
    age_s: float = 0.0


@dataclass(frozen=True, slots=True)
class FusionReport:
    """What one measurement did to the filter: read by gating and outage logic, and logged.

    ``source`` is one of ``"gnss_vel"``, ``"gnss_pos"``, ``"attitude"`` (one report per channel).
    ``innovation`` is y - y_hat; ``innovation_cov`` its covariance S (eq. 4.3 plus R); ``nis`` the
    normalised innovation squared nu^T S^-1 nu (chi-square with ``dim`` degrees of freedom).
    """

    source: str
    t_us: int
    innovation: FloatArray
    innovation_cov: FloatArray
    nis: float
    fused: bool
    reason: str = ""
    mode: Mode = Mode.NORMAL

    @property
    def dim(self) -> int:
        return int(self.innovation.shape[0])


@dataclass(frozen=True, slots=True)
class NavState:
    """A snapshot of the filter's estimate at ``t_us`` (the time of the IMU sample it belongs to)."""

    t_us: int
    pos_ned_m: FloatArray
    vel_ned_mps: FloatArray
    q_ned_from_body_wxyz: FloatArray
    acc_bias_body_mps2: FloatArray  # a_b, random-walk bias (eqs. 8-9)
    acc_awnb_body_mps2: FloatArray  # a_w, acceleration white noise bias (eqs. 10-11); a scale in AS
    gyro_bias_body_radps: FloatArray  # omega_b (eqs. 17-20)
    gyro_body_radps: FloatArray  # latest bias-corrected body rate
    pos_cov_ned_m2: FloatArray  # (3, 3)
    vel_cov_ned_m2ps2: FloatArray  # (3, 3)
    att_cov_rad2: FloatArray  # (3, 3) small-angle roll/pitch/yaw covariance
    mode: Mode = Mode.NORMAL
    reset_count: int = 0
    extra: dict[str, float] = field(default_factory=dict)
    # the attitude input's estimated offset o (y^q = q ⊗ exp(o)), body small angles; zeros without those states
    att_offset_body_rad: FloatArray = field(default_factory=lambda: np.zeros(3))
    # the gyro bias drift rate (FilterConfig.gyro_drift, not in the paper), body, rad/s^2; zeros without it
    gyro_drift_body_radps2: FloatArray = field(default_factory=lambda: np.zeros(3))
