"""The service's configuration: a schema written as data, a TOML loader that validates it.

Every key is one :class:`Key` in :data:`SCHEMA` (section, name, type, default, unit, range,
description), so ``companion config --print-default``, ``--markdown`` (the table of
docs/configuration.md) and the MAVLink parameter protocol (keys with a ``param`` name) are all
generated from the same list. A config file is TOML with one table per section::

    [outage]
    dop_threshold = 4.0

Unknown sections or keys are errors; a wrong type or an out-of-range value is an error that names
the key, the value and what was expected (:class:`ConfigError`).
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

Value = bool | int | float | str


class ConfigError(ValueError):
    """A configuration value is missing, unknown, of the wrong type or out of range."""


@dataclass(frozen=True, slots=True)
class Key:
    """One configuration key: the schema of the service is a list of these."""

    section: str
    name: str
    type: type  # bool, int, float or str
    default: Value
    unit: str
    description: str
    min: float | None = None
    max: float | None = None
    choices: tuple[str, ...] = ()
    param: str = ""  # MAVLink parameter id (<= 16 chars) when tunable live from a GCS

    @property
    def path(self) -> str:
        return f"{self.section}.{self.name}"

    def expectation(self) -> str:
        """What a valid value looks like, in words (used in error messages and docs)."""
        if self.choices:
            return "one of " + ", ".join(repr(c) for c in self.choices)
        kind = {bool: "a boolean", int: "an integer", float: "a number", str: "a string"}[self.type]
        if self.min is not None and self.max is not None:
            return f"{kind} in [{_fmt(self.min)}, {_fmt(self.max)}]"
        if self.min is not None:
            return f"{kind} >= {_fmt(self.min)}"
        if self.max is not None:
            return f"{kind} <= {_fmt(self.max)}"
        return kind

    def validate(self, value: object) -> Value:
        """The value converted to this key's type, or :class:`ConfigError` naming key, value, expectation."""
        bad = ConfigError(f"{self.path} = {value!r}: expected {self.expectation()}")
        if self.type is bool:
            if not isinstance(value, bool):
                raise bad
            return value
        if self.type is int:
            if isinstance(value, bool) or not isinstance(value, int):
                if isinstance(value, float) and value.is_integer():
                    value = int(value)
                else:
                    raise bad
        elif self.type is float:
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise bad
            value = float(value)
            if not math.isfinite(value):
                raise bad
        elif self.type is str:
            if not isinstance(value, str):
                raise bad
            if self.choices and value not in self.choices:
                raise bad
            return value
        assert isinstance(value, int | float)
        if (self.min is not None and value < self.min) or (self.max is not None and value > self.max):
            raise bad
        return value

    def parse_text(self, text: str) -> Value:
        """A value given as text on the command line (``--set section.key=value``)."""
        if self.type is bool:
            low = text.strip().lower()
            if low in ("1", "true", "yes", "on"):
                return True
            if low in ("0", "false", "no", "off"):
                return False
            raise ConfigError(f"{self.path} = {text!r}: expected {self.expectation()}")
        if self.type in (int, float):
            try:
                num: float | int = int(text) if self.type is int else float(text)
            except ValueError:
                raise ConfigError(f"{self.path} = {text!r}: expected {self.expectation()}") from None
            return self.validate(num)
        return self.validate(text)


def _fmt(x: float) -> str:
    return str(int(x)) if float(x).is_integer() else repr(x)


_IMU_MESSAGES = ("auto", "HIGHRES_IMU", "SCALED_IMU", "SCALED_IMU2", "SCALED_IMU3", "RAW_IMU")
_ATT_MESSAGES = ("auto", "ATTITUDE_QUATERNION", "ATTITUDE")

SCHEMA: tuple[Key, ...] = (
    # --- links -------------------------------------------------------------------------------
    Key("link", "autopilot", str, "udpin:0.0.0.0:14550", "",
        "autopilot link: udpin:ADDR:PORT, udpout:ADDR:PORT, tcp:ADDR:PORT, tcpin:ADDR:PORT or DEVICE[:BAUD]"),
    Key("link", "gcs", str, "", "", "optional ground-station link (same forms); empty = none"),
    # The service's own high-rate inputs are cut to what a GCS display needs: the HUD's ATTITUDE at 4 Hz
    # (ArduPilot's SR_EXTRA1 default on a radio port), one IMU reading a second for a status page; the rest
    # (HEARTBEAT, SYS_STATUS, GPS_RAW_INT, GLOBAL_POSITION_INT, STATUSTEXT, PARAM_*, COMMAND_*, MISSION_*...)
    # passes at the autopilot's own rate. About 1 kB/s with a 100 Hz IMU stream (`sitl bench service`).
    Key("link", "gcs_forward_hz", str,
        "HIGHRES_IMU=1, SCALED_IMU=1, SCALED_IMU2=1, SCALED_IMU3=1, RAW_IMU=1, ATTITUDE_QUATERNION=1, ATTITUDE=4, "
        "SYSTEM_TIME=1", "",
        "what of the autopilot's traffic goes on to the GCS link: MESSAGE=HZ, comma-separated, the highest "
        "rate per sender (0 = not forwarded, * = every type not listed); types not listed pass at their own "
        "rate; empty = everything. Messages addressed to the companion itself are never forwarded"),
    Key("link", "reconnect_min_s", float, 0.5, "s", "first reconnect delay after a link drops", 0.05, 60),
    Key("link", "reconnect_max_s", float, 8.0, "s", "longest reconnect delay (exponential backoff)", 0.1, 600),
    Key("link", "queue_size", int, 2048, "messages", "bounded input queue; when full the oldest is dropped",
        16, 1_000_000),
    # --- identity ----------------------------------------------------------------------------
    Key("mavlink", "sysid", int, 0, "", "system id to send as; 0 = the autopilot's (learned from it)", 0, 254),
    Key("mavlink", "compid", int, 197, "", "the companion's component id (197 VISUAL_INERTIAL_ODOMETRY)",
        1, 254),
    Key("mavlink", "autopilot_compid", int, 1, "", "component id of the autopilot", 1, 254),
    Key("mavlink", "heartbeat_hz", float, 1.0, "Hz", "HEARTBEAT rate of the companion component", 0.2, 10),
    Key("mavlink", "diagnostics_hz", float, 1.0, "Hz", "NAMED_VALUE_FLOAT diagnostics rate (0 = off)", 0, 50),
    # --- inputs ------------------------------------------------------------------------------
    Key("inputs", "imu", str, "mavlink", "", "IMU source: mavlink, or mti:DEV[:BAUD] (direct Xsens)"),
    Key("inputs", "gps", str, "mavlink", "",
        "GNSS source: mavlink, or novatel:DEV[:BAUD] / nmea:DEV[:BAUD] (direct receiver)"),
    Key("inputs", "imu_message", str, "auto", "", "IMU message to use (auto = best one streaming)",
        choices=_IMU_MESSAGES),
    Key("inputs", "attitude_message", str, "auto", "", "attitude message to use (auto = best one streaming)",
        choices=_ATT_MESSAGES),
    Key("inputs", "gps_instance", int, 1, "", "1 = GPS_RAW_INT, 2 = GPS2_RAW", 1, 2),
    Key("inputs", "imu_rate_hz", float, 100.0, "Hz", "IMU rate requested (MAV_CMD_SET_MESSAGE_INTERVAL)",
        1, 1000),
    Key("inputs", "attitude_rate_hz", float, 25.0, "Hz", "attitude rate requested", 1, 400),
    Key("inputs", "gps_rate_hz", float, 10.0, "Hz", "GPS_RAW_INT rate requested (fixes are de-duplicated)",
        1, 50),
    Key("inputs", "gps_delay_s", float, 0.12, "s",
        "how much older than its time_usec a MAVLink GPS fix is (receiver lag; passed as the fix age): "
        "ArduPilot stamps GPS_RAW_INT with the time it received the fix, and itself takes a u-blox fix as "
        "0.12 s old (measured on its SITL: 0.08 s); with gps_delay_auto the value used until the estimate "
        "is confident; 0 = no correction", 0, 1, param="NAV_GPS_DELAY"),
    Key("inputs", "gps_delay_auto", bool, True, "",
        "estimate the MAVLink GPS lag online from the velocity changes of the fixes against the IMU's "
        "(estimator.latency; used once confident, within 0-0.3 s; logged as gnss_latency)"),
    Key("inputs", "baro", str, "auto", "",
        "the autopilot's barometer (SCALED_PRESSURE) as the vertical aid, with its own bias state, fused "
        "from the first valid reading (docs/estimator.md \"Barometer\"; not in the paper): auto = with "
        "filter.preset default, not with the paper's and the benchmark's; on; off",
        choices=("auto", "on", "off")),
    Key("inputs", "baro_source", str, "auto", "",
        "which barometer: autopilot (SCALED_PRESSURE), imu (a direct MTi's BaroPressure, on the IMU's own "
        "clock; an MTi-1/2/3 has none and is then configured without it), auto = imu when inputs.imu is a "
        "direct MTi, else autopilot. One barometer only: two have different offsets",
        choices=("auto", "autopilot", "imu")),
    Key("inputs", "baro_rate_hz", float, 10.0, "Hz", "barometer rate requested (SCALED_PRESSURE or the MTi's)", 1, 50),
    Key("inputs", "request_streams", bool, True, "", "ask the autopilot for the streams at start and when they stop"),
    Key("inputs", "imu_timeout_s", float, 0.5, "s", "IMU silence (host time) after which estimates stop",
        0.05, 10, param="NAV_IMU_TOUT"),
    Key("inputs", "stream_timeout_s", float, 2.0, "s", "silence after which a stream is requested again", 0.2, 60),
    Key("inputs", "max_imu_gap_s", float, 0.2, "s",
        "IMU gap (sensor time) not predicted over in one step: with GNSS trusted the filter restarts from "
        "the next fix, in an outage the gap is bridged in nominal steps", 0.02, 60),
    # --- frames ------------------------------------------------------------------------------
    Key("frames", "convention", str, "auto", "",
        "local-frame convention: auto (ardupilot for ArduPilot, wgs84 otherwise), ardupilot, wgs84",
        choices=("auto", "ardupilot", "wgs84")),
    Key("frames", "origin_wait_s", float, 3.0, "s",
        "after the first good fix, wait this long (sensor time) for GPS_GLOBAL_ORIGIN before setting one",
        0, 120),
    Key("frames", "set_origin", bool, True, "", "send SET_GPS_GLOBAL_ORIGIN from the first good fix if none"),
    Key("frames", "lever_arm_x_m", float, 0.0, "m", "GNSS antenna position in the body frame, forward",
        -10, 10, param="NAV_LEVER_X"),
    Key("frames", "lever_arm_y_m", float, 0.0, "m", "GNSS antenna position in the body frame, right",
        -10, 10, param="NAV_LEVER_Y"),
    Key("frames", "lever_arm_z_m", float, 0.0, "m", "GNSS antenna position in the body frame, down",
        -10, 10, param="NAV_LEVER_Z"),
    # --- filter ------------------------------------------------------------------------------
    Key("filter", "preset", str, "default", "", "estimator configuration: default, paper or benchmark",
        choices=("default", "paper", "benchmark")),
    Key("filter", "imu_class", str, "auto", "",
        "the IMU's class, for the default preset's noise model: mti (an MTi-class unit, the paper's), "
        "autopilot (a Pixhawk-class IMU whose gyro bias drifts: drift-rate states, faster bias random walk), "
        "auto (autopilot when inputs.imu = mavlink, else mti)", choices=("auto", "mti", "autopilot")),
    Key("filter", "gnss_pos_h_noise_m", float, 0.0, "m",
        "GNSS horizontal position noise (1 sigma) when the receiver reports no h_acc; 0 = preset",
        0, 100, param="NAV_GPS_HNSE"),
    Key("filter", "gnss_pos_v_noise_m", float, 0.0, "m",
        "GNSS vertical position noise (1 sigma) when the receiver reports no v_acc; 0 = preset",
        0, 100, param="NAV_GPS_VNSE"),
    Key("filter", "gnss_vel_noise_mps", float, 0.0, "m/s",
        "GNSS velocity noise (1 sigma) when the receiver reports no vel_acc; 0 = preset",
        0, 20, param="NAV_GPS_VELNSE"),
    Key("filter", "outage_pos_noise_m", float, 0.0, "m",
        "GNSS position noise of the outage set of eq. (25); 0 = preset", 0, 10000, param="NAV_OUT_PNSE"),
    Key("filter", "accel_noise_density", float, 0.0, "m/s^2/sqrt(Hz)",
        "accelerometer white noise density; 0 = preset", 0, 10, param="NAV_ACC_NSE"),
    Key("filter", "gyro_noise_density", float, 0.0, "rad/s/sqrt(Hz)",
        "gyro white noise density; 0 = preset", 0, 1, param="NAV_GYR_NSE"),
    Key("filter", "accel_bias_rw", float, 0.0, "m/s^3/sqrt(Hz)",
        "accelerometer bias random walk (Allan K; the same number in m/s^2/sqrt(s)); 0 = preset", 0, 1,
        param="NAV_ACC_BRW"),
    Key("filter", "gyro_bias_rw", float, 0.0, "rad/s^2/sqrt(Hz)",
        "gyro bias random walk (Allan K; the same number in rad/s/sqrt(s)); 0 = preset", 0, 0.1,
        param="NAV_GYR_BRW"),
    Key("filter", "attitude_rp_noise_rad", float, 0.0, "rad",
        "roll/pitch noise (1 sigma) of the autopilot's attitude as a measurement; 0 = preset", 0, 1,
        param="NAV_ATT_RPNSE"),
    Key("filter", "attitude_yaw_noise_rad", float, 0.0, "rad",
        "yaw noise (1 sigma) of the autopilot's attitude as a measurement; 0 = preset", 0, 3,
        param="NAV_ATT_YNSE"),
    Key("filter", "attitude_offset", str, "preset", "",
        "estimate the slow offset of the attitude input (3 Gauss-Markov states; docs/estimator.md): "
        "preset (on in default, off in paper/benchmark), on, off", choices=("preset", "on", "off")),
    Key("filter", "attitude_offset_rp_rad", float, 0.0, "rad",
        "1-sigma of the attitude input's slow roll/pitch offset; 0 = preset", 0, 0.5, param="NAV_ATT_OFSIG"),
    Key("filter", "attitude_offset_tau_s", float, 0.0, "s",
        "correlation time of the attitude input's offset; 0 = preset", 0, 1e6, param="NAV_ATT_OFTAU"),
    Key("filter", "gyro_drift", str, "preset", "",
        "estimate the drift rate of the gyro bias (3 states: a ramping bias is tracked and carried through an "
        "outage; docs/estimator.md): preset (on in default, off in paper/benchmark), on, off",
        choices=("preset", "on", "off")),
    Key("filter", "gyro_drift_rw", float, 0.0, "rad/s^2/sqrt(Hz)",
        "random walk of the gyro bias drift rate; 0 = preset", 0, 0.01, param="NAV_GYR_DRW"),
    Key("filter", "ukf_alpha", float, 0.0, "",
        "spread of the sigma points (scaled unscented transform: alpha sqrt(n) sigma; beta 2, kappa 0); "
        "0 = preset (0.6 for an autopilot's IMU, 1 otherwise; docs/estimator.md \"Sigma point spread\"). "
        "Below about 0.52 the centre point's covariance weight is negative", 0, 1, param="NAV_UKF_ALPHA"),
    Key("filter", "baro_noise_m", float, 0.0, "m",
        "barometer white noise, 1-sigma (short-term scatter of the pressure altitude: sensor noise, "
        "rotor downwash, gusts); 0 = preset (0.5 m)", 0, 20, param="NAV_BARO_NSE"),
    Key("filter", "baro_bias_rw", float, 0.0, "m/sqrt(s)",
        "random walk of the barometer bias (weather, temperature, the static-pressure error of the "
        "airframe, rotor downwash); 0 = preset (0.2 m/sqrt(s))", 0, 5, param="NAV_BARO_BRW"),
    Key("filter", "baro_update", str, "vertical", "",
        "what a barometer reading corrects: vertical (height, vertical velocity, the z accelerometer biases and "
        "the barometer bias; the other states keep their estimates, a Schmidt update: docs/estimator.md "
        "\"Barometer\"), height (the height, the vertical velocity and the barometer bias only) or full (every "
        "state through its correlations)", choices=("vertical", "height", "full")),
    Key("filter", "min_pos_sigma_m", float, 0.2, "m",
        "floor on the receiver's reported position accuracy (h_acc/v_acc) used as GNSS noise; an RTK "
        "1 cm is real, but the inertial model is not consistent to 1 cm, and the gate would fail on it",
        0.001, 100, param="NAV_MIN_PSIG"),
    Key("filter", "min_vel_sigma_mps", float, 0.1, "m/s",
        "floor on the receiver's reported speed accuracy (vel_acc) used as GNSS velocity noise", 0.001, 20,
        param="NAV_MIN_VSIG"),
    Key("filter", "fuse_attitude", bool, True, "", "fuse the autopilot's ATTITUDE(_QUATERNION) as y^q"),
    Key("filter", "autopilot_attitude", str, "initialise", "",
        "what the autopilot's ATTITUDE(_QUATERNION) is used for: initialise (the filter's start and resets "
        "only: the autopilot's attitude is its EKF's output, not an independent sensor, and while the "
        "autopilot fuses our estimate it is shaped by what we send: docs/estimator.md), independent (also "
        "fused as y^q while the autopilot does not navigate on our estimate), always (fused as y^q; the "
        "behaviour before the closed-loop flights). A direct MTi's attitude is always fused",
        choices=("initialise", "independent", "always")),
    Key("filter", "imu_noise_meter", bool, True, "",
        "raise the gyro and accelerometer noise densities to the white noise the IMU samples carry (measured "
        "from their second differences, estimator/imu_noise.py; never below the configured densities, never "
        "lowered in an outage)"),
    Key("filter", "imu_noise_max_factor", float, 20.0, "",
        "the largest factor imu_noise_meter may put on a configured noise density", 1, 100),
    Key("filter", "init_yaw_sigma_rad", float, 0.35, "rad",
        "1-sigma of the heading the filter starts from (an autopilot's compass heading on the ground can be "
        "10 deg off); 0 = preset (the attitude sigma)", 0, 3.2, param="NAV_INIT_YSIG"),
    Key("filter", "init_accel_bias_sigma_mps2", float, 0.0, "m/s^2",
        "1-sigma per axis of the accelerometer bias the filter starts from (a_b and a_w together, split "
        "equally; not the AS variant's scale); 0 = preset (0.2 for an autopilot's IMU, EKF3's and EKF2's "
        "prior on their one bias state; 0.28 otherwise, 0.2 on each of a_b and a_w). Before "
        "the vehicle has turned with GNSS, the tilt/bias split is unobservable and this prior decides it: "
        "smaller only for an IMU whose calibration is known to be that good (docs/estimator.md)",
        0, 2, param="NAV_INIT_ABSIG"),
    Key("filter", "adaptive_noise", bool, False, "",
        "fit the accelerometer noise to the sensor in flight: its white-noise variance scaled up from the "
        "configured density (the floor) until the GNSS velocity NIS is consistent, from trusted fixes only, "
        "frozen in an outage (estimator.adaptive; logged as acc_noise_adapted; docs/estimator.md)"),
    Key("filter", "adaptive_noise_max", float, 20.0, "",
        "largest factor adaptive_noise may put on the accelerometer noise density", 1, 100, param="NAV_ANSE_MAX"),
    Key("filter", "rate_hz", float, 100.0, "Hz",
        "filter step rate (sensor time): faster IMU input is integrated into delta-angle/delta-velocity "
        "increments with coning and sculling corrections, one filter step per period; input at or below this "
        "rate is filtered sample by sample (docs/estimator.md, IMU increments)", 10, 1000),
    Key("filter", "gps_velocity", str, "horizontal", "",
        "GPS_RAW_INT velocity: horizontal (vel/cog fused; the vertical component, which GPS_RAW_INT does not "
        "carry, is fused as unknown: no information) or none (position only)", choices=("horizontal", "none")),
    # --- outage detection --------------------------------------------------------------------
    # 16 and 0.9999999: measured on the real logs and the simulator (docs/accuracy.md); at DOP 5 the
    # service stopped fusing still-honest fixes seconds before a loss, and the tighter gate refused good
    # fixes after manoeuvres with Pixhawk-class IMUs
    Key("outage", "dop_threshold", float, 16.0, "", "norm(HDOP, VDOP) at or above which GNSS is out (eq. 25)",
        0.5, 100, param="NAV_DOP_THRESH"),
    Key("outage", "min_fix_type", int, 3, "", "lowest acceptable GPS_FIX_TYPE (3 = 3D)", 2, 6),
    Key("outage", "min_satellites", int, 4, "", "fewest satellites accepted (unknown count is accepted)",
        0, 40, param="NAV_MIN_SATS"),
    Key("outage", "max_h_acc_m", float, 10.0, "m", "largest reported horizontal accuracy accepted",
        0.1, 1000, param="NAV_MAX_HACC"),
    Key("outage", "max_v_acc_m", float, 20.0, "m", "largest reported vertical accuracy accepted",
        0.1, 1000, param="NAV_MAX_VACC"),
    Key("outage", "max_vel_acc_mps", float, 3.0, "m/s", "largest reported speed accuracy accepted",
        0.05, 100, param="NAV_MAX_VELACC"),
    Key("outage", "gps_timeout_s", float, 1.0, "s", "no new fix for this long (sensor time) = outage",
        0.1, 60, param="NAV_GPS_TOUT"),
    Key("outage", "gate_probability", float, 0.9999999, "",
        "chi-square gate on the GNSS innovations (probability of a consistent fix passing)", 0.5, 0.9999999),
    Key("outage", "init_grace_s", float, 3.0, "s",
        "after a fresh start of the filter, GNSS is fused without the gate for this long (convergence)",
        0, 60),
    Key("outage", "gate_failures", int, 5, "fixes", "consecutive gate failures that declare an outage",
        1, 1000, param="NAV_GATE_FAILS"),
    Key("outage", "recover_s", float, 5.0, "s", "consistent gated fixes needed before GNSS is trusted again",
        0, 600, param="NAV_RECOVER_S"),
    Key("outage", "jump_after_s", float, 30.0, "s",
        "good-quality fixes that keep failing the gate and lie outside the growth bound (safety."
        "return_n_sigma) this long are taken anyway with a position reset (a fallback: the bound decides "
        "first)",
        0.5, 600, param="NAV_JUMP_S"),
    # --- outputs -----------------------------------------------------------------------------
    Key("output", "rate_hz", float, 30.0, "Hz", "estimate rate (sensor time), up to the IMU rate", 1, 1000,
        param="NAV_OUT_RATE"),
    Key("output", "vision_position", bool, True, "", "send VISION_POSITION_ESTIMATE"),
    Key("output", "vision_speed", bool, True, "", "send VISION_SPEED_ESTIMATE"),
    Key("output", "max_latency_s", float, 0.25, "s",
        "an estimate that would leave more than this after the input that made it arrived (an overloaded "
        "computer working through a backlog) is not sent, counted and said; 0: no limit",
        0, 10),
    Key("output", "speed_max_sigma_mps", float, 0.0, "m/s",
        "send VISION_SPEED_ESTIMATE only while the horizontal velocity sigma we would send is at most this "
        "(ArduPilot ignores that message's covariance and fuses it at VISO_VEL_M_NSE); 0: always",
        0, 100),
    Key("output", "px4_beside_gnss", bool, False, "",
        "on a PX4, also send while GNSS is healthy (EKF2 then fuses our estimate only relative to GNSS, through "
        "a position-bias estimator that fed EKF2's own transients back: 0.39-1.55 m RMS against 0.14-0.24 m "
        "alone, docs/accuracy.md); false: estimates only during a GNSS outage"),
    Key("output", "odometry", bool, False, "",
        "send ODOMETRY (ArduPilot: LOCAL_FRD/BODY_FRD; PX4: LOCAL_NED/BODY_FRD)"),
    Key("output", "attitude_sigma_floor_rad", float, 0.01, "rad",
        "smallest attitude sigma written into the covariance (keeps it finite and positive)", 0, 3),
    Key("output", "jump_reset_m", float, 1.0, "m",
        "a position step between two estimates that their velocities do not explain by more than this "
        "increments reset_counter", 0.1, 10000),
    # --- safety net (GNSS outage integrity: companion/safety.py) ---------------------------
    Key("safety", "enabled", bool, True, "",
        "during a GNSS outage, send a covariance that grows at least as fast as the error can, and stop "
        "vouching for the estimate past the limits below (docs/operations.md, 'Safety net')"),
    Key("safety", "acc_residual_mps2", float, 0.04, "m/s^2",
        "residual horizontal acceleration error (1-sigma: accelerometer bias left plus g x tilt error) of the "
        "growth bound sigma_p0 + sigma_v0 t + 0.5 a t^2 the sent covariance is raised to", 0, 5,
        param="NAV_ACC_RES"),
    Key("safety", "max_outage_s", float, 120.0, "s", "stop vouching when an outage lasts longer than this",
        1, 3600, param="NAV_MAX_OUT_S"),
    Key("safety", "max_sigma_m", float, 30.0, "m",
        "stop vouching when the growth bound exceeds this (ArduPilot flies on whatever sigma we send, up to "
        "the 100 m it can be told: measured 36-65 m off the waypoint and 'healthy' after a 60 s loss at 100 m)",
        1, 10000, param="NAV_MAX_SIGMA"),
    Key("safety", "px4_outage", str, "stop", "",
        "on a PX4 autopilot during a GNSS outage: stop (stop vouching at the outage start, so that EKF2 fails "
        "safe as it does alone: every PX4 SIH flight vouched through a 30 s loss ended 20-380 m off with EKF2 "
        "'valid', docs/accuracy.md) or vouch (as on ArduPilot, with the sigma limit on the sent sigma too)",
        choices=("stop", "vouch")),
    Key("safety", "stop_action", str, "silence", "",
        "how to stop vouching: silence (send no estimate: measured to make EKF3 fail safe) or inflate (keep "
        "sending with the largest covariance: measured NOT to, docs/autopilot-setup.md)",
        choices=("silence", "inflate")),
    Key("safety", "return_n_sigma", float, 3.0, "",
        "at GNSS return, a fix the gate refuses is taken at once (position reset) when it is within this many "
        "growth-bound sigmas of the estimate", 1, 50),
    Key("safety", "return_switch", bool, False, "",
        "when the returned GNSS is taken because the growth bound allows it, switch the autopilot back to the "
        "GNSS source set at once instead of after recover_s + guard_s (the estimate it flies on is reset onto "
        "GNSS either way; measured on EKF3: no difference to its failsafe after a 56 m correction)"),
    Key("safety", "monitor", bool, True, "",
        "compare the filter with an independent dead reckoning of the same IMU samples during an outage"),
    Key("safety", "dr_attitude", str, "filter", "",
        "dead reckoning attitude: filter (rotate the specific force with the filter's attitude: checks its "
        "accelerometer-bias and velocity states, robust to gyro-bias errors) or gyro (integrate the gyros: "
        "also checks the attitude, but drifts with a wrongly learned gyro bias)", choices=("filter", "gyro")),
    Key("safety", "dr_pos_margin_m", float, 2.0, "m",
        "filter vs dead reckoning: horizontal position disagreement allowed at the outage start", 0.1, 10000),
    Key("safety", "dr_vel_margin_mps", float, 0.3, "m/s",
        "filter vs dead reckoning: horizontal velocity disagreement allowed at the outage start", 0.01, 1000),
    Key("safety", "dr_acc_disagreement_mps2", float, 0.1, "m/s^2",
        "filter vs dead reckoning: growth of the allowed disagreement (a t, 0.5 a t^2)", 0, 10),
    Key("safety", "dr_gyro_bias_sigma_radps", float, 2e-4, "rad/s",
        "filter vs dead reckoning: gyro-bias difference allowed (tilt drift g s t^2/2, g s t^3/6)", 0, 1),
    # --- TEST-ONLY fault injection (never set in flight; no MAVLink parameter) ----------------
    Key("faults", "estimator_acc_bias_mps2", float, 0.0, "m/s^2",
        "TEST HOOK: added to the filter's body-x accelerometer-bias state at each outage onset, to prove "
        "that the safety net makes the autopilot fail safe on a wrong estimator; 0 = off", -5, 5),
    # --- EKF source-set switching ------------------------------------------------------------
    Key("ekf_source", "switch", str, "auto", "",
        "send MAV_CMD_SET_EKF_SOURCE_SET on outage entry/exit: auto (when ArduPilot), on, off",
        choices=("auto", "on", "off")),
    Key("ekf_source", "outage_set", int, 2, "", "source set with external navigation (EK3_SRCn_*)", 1, 3),
    Key("ekf_source", "normal_set", int, 1, "", "source set with GPS", 1, 3),
    Key("ekf_source", "guard_s", float, 3.0, "s", "GNSS trusted this long again before switching back",
        0, 600, param="NAV_SRC_GUARD"),
    Key("ekf_source", "ack_timeout_s", float, 1.0, "s", "wait for COMMAND_ACK before retrying", 0.05, 30),
    Key("ekf_source", "retries", int, 5, "", "retries of an unacknowledged or refused command", 0, 100),
    # --- recorder ----------------------------------------------------------------------------
    Key("recorder", "enabled", bool, True, "", "write every MAVLink message in and out to a .tlog"),
    Key("recorder", "folder", str, "auto", "",
        "folder of the .tlog files (created if missing): auto = $STATE_DIRECTORY (systemd's StateDirectory, "
        "/var/lib/companion); outside systemd `companion run` needs a folder here or --record-dir (or "
        "--no-record), it never records into the current folder"),
    Key("recorder", "max_file_mb", float, 64.0, "MiB", "rotate the .tlog at this size", 0.01, 100_000),
    Key("recorder", "max_files", int, 50, "files", "oldest .tlog files beyond this count are deleted (0 = keep all)",
        0, 100_000),
    # --- logging -----------------------------------------------------------------------------
    Key("log", "level", str, "info", "", "log level", choices=("debug", "info", "warning", "error")),
    Key("log", "format", str, "auto", "", "auto (console on a terminal, JSON lines otherwise), console, json",
        choices=("auto", "console", "json")),
    # --- security (docs/security.md) -----------------------------------------------------------
    Key("security", "gcs_signing_key_file", str, "",
        "", "MAVLink 2 signing key file for the ground-station link (chmod 600); empty = no signing"),
    Key("security", "signing_key_format", str, "passphrase", "",
        "key file content: passphrase (key = sha256 of the one line, as MAVProxy `signing setup` and "
        "QGroundControl) or raw (exactly 32 bytes)", choices=("passphrase", "raw")),
    Key("security", "gcs_require_signing", bool, True, "",
        "with a key: accept only signed GCS traffic (unsigned HEARTBEAT/RADIO_STATUS are counted and "
        "dropped); false = unsigned accepted except commands, parameter and mission writes"),
    Key("security", "gcs_signing_link_id", int, 1, "", "link_id in the signatures the companion sends to the GCS",
        0, 255),
    Key("security", "autopilot_signing_key_file", str, "", "",
        "MAVLink 2 signing key file for the autopilot link (same rules and format); empty = no signing"),
    Key("security", "autopilot_require_signing", bool, True, "",
        "with an autopilot key: accept only signed traffic on the autopilot link (same rules as the GCS's)"),
    Key("security", "autopilot_signing_link_id", int, 2, "",
        "link_id in the signatures the companion sends to the autopilot", 0, 255),
    Key("security", "signing_state_folder", str, "auto", "",
        "where the signing timestamps survive a restart (signing-<link>.json): auto = $STATE_DIRECTORY "
        "(systemd's StateDirectory, /var/lib/companion), else not kept; empty = not kept; or a folder"),
    Key("security", "param_sysids", str, "255,vehicle", "",
        "system ids allowed to set parameters and command the companion: comma-separated ids 1..255, "
        "`vehicle` = the autopilot's own id; empty = nobody"),
)

KEYS: dict[str, Key] = {k.path: k for k in SCHEMA}
PARAM_KEYS: dict[str, Key] = {k.param: k for k in SCHEMA if k.param}
SECTIONS: tuple[str, ...] = tuple(dict.fromkeys(k.section for k in SCHEMA))

assert all(len(p) <= 16 for p in PARAM_KEYS), "MAVLink param ids are at most 16 characters"


class Config:
    """Validated configuration values, read as ``cfg["outage.dop_threshold"]`` or ``cfg.get(...)``.

    Values can be changed live (``set``), validated against the schema; listeners registered with
    ``on_change`` are called with the key path after each change.
    """

    def __init__(self, values: Mapping[str, Value] | None = None) -> None:
        self._values: dict[str, Value] = {k.path: k.default for k in SCHEMA}
        self._listeners: list[Callable[[str], None]] = []
        for path, value in (values or {}).items():
            self.set(path, value, notify=False)

    def __getitem__(self, path: str) -> Any:
        return self._values[path]

    def get(self, path: str) -> Any:
        return self._values[path]

    def set(self, path: str, value: object, *, notify: bool = True) -> Value:
        key = KEYS.get(path)
        if key is None:
            raise ConfigError(f"{path}: unknown key (see `companion config --print-default`)")
        self._values[path] = key.validate(value)
        if notify:
            for cb in list(self._listeners):
                cb(path)
        return self._values[path]

    def on_change(self, cb: Callable[[str], None]) -> None:
        self._listeners.append(cb)

    def as_dict(self) -> dict[str, Value]:
        return dict(self._values)


def load_toml(path: str | Path) -> dict[str, Value]:
    """Flat ``{"section.key": value}`` from a TOML file, validated; :class:`ConfigError` on any problem."""
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"config file {p}: not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"config file {p}: cannot read: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config file {p}: invalid TOML: {exc}") from None
    return flatten(data, where=str(p))


def flatten(data: Mapping[str, object], *, where: str = "config") -> dict[str, Value]:
    out: dict[str, Value] = {}
    for section, table in data.items():
        if section not in SECTIONS:
            raise ConfigError(f"{where}: [{section}]: unknown section (known: {', '.join(SECTIONS)})")
        if not isinstance(table, Mapping):
            raise ConfigError(f"{where}: {section} = {table!r}: expected a table [{section}]")
        for name, value in table.items():
            path = f"{section}.{name}"
            key = KEYS.get(path)
            if key is None:
                known = ", ".join(k.name for k in SCHEMA if k.section == section)
                raise ConfigError(f"{where}: {path}: unknown key (known in [{section}]: {known})")
            out[path] = key.validate(value)
    return out


def build_config(
    file: str | Path | None = None,
    overrides: Mapping[str, object] | None = None,
    sets: Iterable[str] = (),
) -> Config:
    """Defaults, then the file, then ``--set section.key=value`` texts, then explicit overrides."""
    values: dict[str, Value] = {}
    if file:
        values.update(load_toml(file))
    for text in sets:
        path, sep, raw = text.partition("=")
        path = path.strip()
        if not sep:
            raise ConfigError(f"--set {text!r}: expected section.key=value")
        key = KEYS.get(path)
        if key is None:
            raise ConfigError(f"--set {path}: unknown key (see `companion config --print-default`)")
        values[path] = key.parse_text(raw)
    for path, value in (overrides or {}).items():
        if value is None:
            continue
        key = KEYS.get(path)
        if key is None:
            raise ConfigError(f"{path}: unknown key")
        values[path] = key.validate(value)
    cfg = Config(values)
    _cross_check(cfg)
    return cfg


def _cross_check(cfg: Config) -> None:
    if cfg["link.reconnect_max_s"] < cfg["link.reconnect_min_s"]:
        raise ConfigError(
            f"link.reconnect_max_s = {cfg['link.reconnect_max_s']!r}: expected >= link.reconnect_min_s "
            f"({cfg['link.reconnect_min_s']!r})"
        )
    if cfg["ekf_source.outage_set"] == cfg["ekf_source.normal_set"]:
        raise ConfigError(
            f"ekf_source.outage_set = {cfg['ekf_source.outage_set']!r}: expected a set other than "
            f"ekf_source.normal_set ({cfg['ekf_source.normal_set']!r})"
        )
    if not str(cfg["link.autopilot"]).strip():
        raise ConfigError("link.autopilot = '': expected a link URL")
    from companion.gcsfilter import parse_forward_hz

    try:
        parse_forward_hz(str(cfg["link.gcs_forward_hz"]))
    except ValueError as exc:
        raise ConfigError(f"link.gcs_forward_hz = {cfg['link.gcs_forward_hz']!r}: {exc}") from None
    from companion.links import LinkError, parse_url

    for key in ("link.autopilot", "link.gcs"):
        if cfg[key]:
            try:
                parse_url(cfg[key])
            except LinkError as exc:
                raise ConfigError(f"{key}: {exc}") from None  # the LinkError names the value
    parse_sysids(str(cfg["security.param_sysids"]))
    for key in ("security.gcs_signing_key_file", "security.autopilot_signing_key_file"):
        if cfg[key]:
            from companion.signing import KeyFileError, key_from_file

            try:
                key_from_file(cfg[key], cfg["security.signing_key_format"])
            except KeyFileError as exc:
                raise ConfigError(f"{key}: {exc}") from None
    for key, kinds in (("inputs.imu", ("mti",)), ("inputs.gps", ("novatel", "nmea"))):
        v = str(cfg[key])
        if v == "mavlink":
            continue
        forms = "mavlink or " + ", ".join(k + ":DEV[:BAUD][,key=value...]" for k in kinds)
        if v.partition(":")[0].strip().lower() not in kinds:
            raise ConfigError(f"{key} = {v!r}: expected {forms}")
        from companion.drivers.sources import SpecError, check_spec

        try:
            check_spec(v)
        except SpecError as exc:
            raise ConfigError(f"{key}: {exc} (accepted: {forms})") from None


def parse_sysids(text: str) -> tuple[frozenset[int], bool]:
    """``security.param_sysids`` -> (the ids, whether the vehicle's own id is included)."""
    ids: set[int] = set()
    vehicle = False
    for part in text.split(","):
        item = part.strip().lower()
        if not item:
            continue
        if item == "vehicle":
            vehicle = True
        elif item.isdigit() and 1 <= int(item) <= 255:
            ids.add(int(item))
        else:
            raise ConfigError(
                f"security.param_sysids = {text!r}: {part.strip()!r} is not a system id 1..255 or 'vehicle'"
            )
    return frozenset(ids), vehicle


def _toml_value(v: Value) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    return repr(v)


def default_toml() -> str:
    """A complete config file with every key at its default, unit and meaning in a comment."""
    lines = ["# companion configuration: every key with its default (companion config --print-default)"]
    for section in SECTIONS:
        lines.append("")
        lines.append(f"[{section}]")
        for k in SCHEMA:
            if k.section != section:
                continue
            unit = f" [{k.unit}]" if k.unit else ""
            extra = f"; {k.expectation()}"
            if k.param:
                extra += f"; MAVLink param {k.param}"
            lines.append(f"# {k.description}{unit}{extra}")
            lines.append(f"{k.name} = {_toml_value(k.default)}")
    return "\n".join(lines) + "\n"


def markdown_table() -> str:
    """The configuration reference table for docs/configuration.md, generated from :data:`SCHEMA`."""
    rows = [
        "| key | default | unit | valid values | MAVLink param | meaning |",
        "|---|---|---|---|---|---|",
    ]
    for k in SCHEMA:
        default = _toml_value(k.default)
        desc = k.description.replace("|", "\\|")
        rows.append(
            f"| `{k.path}` | `{default}` | {k.unit} | {k.expectation()} | {('`' + k.param + '`') if k.param else ''} "
            f"| {desc} |"
        )
    return "\n".join(rows) + "\n"
