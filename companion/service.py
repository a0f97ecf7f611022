"""The navigation service: MAVLink in, UKF, outage logic, estimates out.

Two layers:

- :class:`Core` is sans-I/O. It is fed parsed pymavlink messages (``on_message``), direct-sensor
  samples (``on_direct_sample``) and the host clock (``tick``), and emits message objects through
  ``emit(dest, msg)`` with ``dest`` one of ``"autopilot"``, ``"gcs"``, ``"all"`` or a link name.
  Estimation runs on sensor time only (the autopilot's ``t_us``), so a replay at any speed gives the
  same estimates; the host clock is used only for liveness (IMU stopped, stream re-requests,
  command retries, heartbeats).
- :class:`Service` wires it to asyncio: one TaskGroup, a :class:`companion.links.Link` per link,
  a bounded drop-oldest queue between the transports and the core, the flight recorder, routing
  between the ground station and the autopilot, signals and systemd notification.

Behaviour (issue 4; protocols.md sections 1, 2 and 6):

- Streams are requested with MAV_CMD_SET_MESSAGE_INTERVAL once the autopilot is heard, and again
  when one stops; GPS_GLOBAL_ORIGIN with MAV_CMD_REQUEST_MESSAGE until known. If the autopilot has
  none ``frames.origin_wait_s`` after the first good fix, SET_GPS_GLOBAL_ORIGIN from that fix. A later
  different origin from the autopilot re-bases the estimate (filter re-initialised, reset_counter).
- Frames: local NED about that origin; ``estimator.geodesy`` convention ``ardupilot`` when the
  autopilot is ArduPilot, ``wgs84`` otherwise (PX4's map projection is close to the exact tangent
  plane at short range).
- The filter is initialised from the first good fix and the latest attitude; it predicts on every
  IMU sample (input faster than ``filter.rate_hz``: on one delta-angle/delta-velocity increment per filter
  step, ``estimator.imu_deltas``; estimates are then emitted at the end of a step), fuses
  ATTITUDE(_QUATERNION) and each new GPS fix (de-duplicated on ``time_usec``)
  through a chi-square gate. GPS_RAW_INT has only horizontal velocity (vel, cog): with
  ``filter.gps_velocity = "horizontal"`` its vertical component is set to the filter's own predicted
  vertical velocity (a zero innovation: no information), with ``"none"`` only the position is fused.
  The GNSS lever arm is applied here (antenna -> IMU with the current attitude), so it is live-tunable.
- GNSS health is :class:`companion.outage.OutageDetector`. In OUTAGE the filter's outage set is forced
  and GNSS is *not* fused at all (a jammed receiver's solution is not information); in RECOVERING
  fixes are fused through the gate (the estimate converges onto the GNSS while the autopilot still
  flies on external navigation), and only after ``outage.recover_s`` of consistent fixes plus
  ``ekf_source.guard_s`` does MAV_CMD_SET_EKF_SOURCE_SET switch the autopilot back.
- Estimates (VISION_POSITION_ESTIMATE, VISION_SPEED_ESTIMATE, optionally ODOMETRY) are stamped with
  the IMU sample time, at ``output.rate_hz`` of sensor time (so at most the IMU rate), from the moment
  the filter runs, through outages; never when the IMU stream has stopped (host time) and never
  non-finite. reset_counter increments on every filter (re)start, reset and origin change, and when two
  successive estimates differ by more than their velocities explain by ``output.jump_reset_m``; each
  start of the service begins one above the previous start's value (kept next to the flight record).
- Gating: reported receiver accuracies are floored (``filter.min_pos_sigma_m``/``min_vel_sigma_mps``)
  before they become R, and for ``outage.init_grace_s`` after a fresh start fixes are fused ungated and
  not counted, so the filter's own convergence is not mistaken for bad GNSS.
- IMU gaps over ``inputs.max_imu_gap_s``: with GNSS trusted the filter restarts from the next fix;
  in an outage gaps up to 1 s are bridged in nominal steps (held sample), longer ones stop estimates.
"""

from __future__ import annotations

import asyncio
import dataclasses
import gc
import itertools
import math
import signal
import time
from collections import Counter, deque
from collections.abc import Callable
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.commands import SourceSetCommander
from companion.config import Config, Value
from companion.groundstation import GroundStationPart
from companion.mavio import (
    ATT_TYPES,
    GPS_TYPES,
    IMU_TYPES,
    MSG_ID,
    DecodeError,
    Encoder,
    decode_attitude,
    decode_baro,
    decode_gps,
    decode_imu,
    decode_origin,
    imu_time_us,
    rot_ned_from_body,
    state_is_finite,
)
from companion.notify import CoreMode
from companion.outage import Health, OutageConfig, OutageDetector, Transition, is_zero_fix, quality_failures
from companion.outputs import EstimateOutput
from companion.recorder import SERIAL_DEVICE
from companion.safety import DR_TURN_DEG, HeadingSpan, SafetyConfig, SafetyNet
from companion.stalls import GcPauses, LoopLag
from companion.streams import StreamRequests, baro_source
from companion.timebase import TimeMapper, UnixMapper
from companion.timesync import TimeSyncPart
from estimator.adaptive import AccelNoiseAdapter, NoiseAdapterConfig
from estimator.filter import FilterConfig, FilterFault, NavFilter
from estimator.geodesy import Origin, fix_from_geodetic
from estimator.imu_deltas import DeltaAccumulator
from estimator.imu_noise import ImuNoiseMeter
from estimator.integrity import MonitorLimits, horizontal_sigma
from estimator.latency import GnssLatencyEstimator
from estimator.quaternion import euler_zyx_from_quat
from estimator.types import (
    AttitudeSample,
    BaroSample,
    FixType,
    FloatArray,
    FusionReport,
    GnssFix,
    GnssGeodetic,
    ImuIncrement,
    ImuSample,
    Mode,
    NavState,
)

Emit = Callable[[str, Any], None]
TICK_S = 0.05  # the ticker's period (Core.tick: heartbeats, stream requests, diagnostics, watchdog)

# NAMED_VALUE_FLOAT "MODE" values (read by sitl.replay's live status)
MODE_VALUE = {Health.NORMAL: 0.0, Health.OUTAGE: 1.0, Health.WAITING: 2.0, Health.RECOVERING: 3.0}
# what Service._emit holds back when it would leave too late (output.max_latency_s)
ESTIMATE_IDS = frozenset({mav2.MAVLINK_MSG_ID_VISION_POSITION_ESTIMATE, mav2.MAVLINK_MSG_ID_VISION_SPEED_ESTIMATE,
                          mav2.MAVLINK_MSG_ID_ODOMETRY})

MAX_BRIDGE_US = 1_000_000  # longest IMU gap predicted across (in nominal steps) during an outage
RETURN_CONSISTENT_S = 0.5  # the returned receiver agrees with itself this long before a reset onto it

SEV = {"emergency": 0, "alert": 1, "critical": 2, "error": 3, "warning": 4, "notice": 5, "info": 6, "debug": 7}


def _chi2_ppf(p: float, dof: int) -> float:
    from scipy.stats import chi2

    return float(chi2.ppf(p, dof))


def filter_config_from(cfg: Config, base: FilterConfig | None = None) -> FilterConfig:
    """The estimator configuration: the preset, with the service's non-zero overrides."""
    preset = cfg["filter.preset"]
    imu_class = cfg["filter.imu_class"]
    if imu_class == "auto":
        imu_class = "autopilot" if cfg["inputs.imu"] == "mavlink" else "mti"
    fc = base or (FilterConfig.paper() if preset == "paper" else FilterConfig.benchmark() if preset == "benchmark"
                  else FilterConfig.autopilot_imu() if imu_class == "autopilot" else FilterConfig())
    # The filter's own eq. (25) switch uses the detector's threshold with no hysteresis, so that the filter
    # is in its normal set exactly when the detector finds the DOP acceptable (the detector's recover_s is
    # the hysteresis); a fix is then gated with its normal covariance while GNSS recovers. The lever arm
    # is applied by the service (live-tunable), so the filter's is zero.
    changes: dict[str, object] = {"dop_threshold": float(cfg["outage.dop_threshold"]), "dop_hysteresis": 0.0,
                                  "lever_arm_body_m": (0.0, 0.0, 0.0)}
    for key, field_name in (
        ("filter.gnss_pos_h_noise_m", "gnss_pos_h_sigma_m"),
        ("filter.gnss_pos_v_noise_m", "gnss_pos_v_sigma_m"),
        ("filter.gnss_vel_noise_mps", "gnss_vel_sigma_mps"),
        ("filter.outage_pos_noise_m", "gnss_outage_pos_sigma_m"),
        ("filter.accel_noise_density", "acc_noise_density"),
        ("filter.gyro_noise_density", "gyro_noise_density"),
        ("filter.accel_bias_rw", "acc_bias_rw"),
        ("filter.gyro_bias_rw", "gyro_bias_rw"),
        ("filter.attitude_rp_noise_rad", "att_sigma_rp_rad"),
        ("filter.attitude_yaw_noise_rad", "att_sigma_yaw_rad"),
        ("filter.attitude_offset_rp_rad", "ahrs_offset_sigma_rp_rad"),
        ("filter.attitude_offset_tau_s", "ahrs_offset_tau_s"),
        ("filter.min_pos_sigma_m", "gnss_min_pos_sigma_m"),
        ("filter.min_vel_sigma_mps", "gnss_min_vel_sigma_mps"),
        ("filter.init_yaw_sigma_rad", "init_yaw_sigma_rad"),
        ("filter.gyro_drift_rw", "gyro_drift_rw"),
        ("filter.baro_noise_m", "baro_sigma_m"),
        ("filter.baro_bias_rw", "baro_bias_rw"),
        ("filter.ukf_alpha", "ukf_alpha"),
    ):
        v = float(cfg[key])
        if v > 0.0:
            changes[field_name] = v
    offset = cfg["filter.attitude_offset"]
    if offset != "preset":
        changes["ahrs_offset"] = offset == "on"
    acc_sigma = float(cfg["filter.init_accel_bias_sigma_mps2"])
    if acc_sigma > 0.0:  # the combined a_b + a_w start sigma, split equally (the AS variant's a_w is a scale)
        additive_aw = fc.awnb and not fc.accel_scale
        each = acc_sigma / math.sqrt(2.0) if additive_aw else acc_sigma
        changes["init_acc_bias_sigma_mps2"] = each
        if additive_aw:
            changes["init_awnb_sigma"] = each
    changes["baro_update"] = cfg["filter.baro_update"]
    drift = cfg["filter.gyro_drift"]
    if drift != "preset":
        changes["gyro_drift"] = drift == "on"
    return fc.replace(**changes)


PX4_IMU_TYPES = ("SCALED_IMU", "RAW_IMU", "HIGHRES_IMU", "SCALED_IMU2", "SCALED_IMU3")  # see Core._imu_preference
DIRECT = "direct"  # the queue's name for a direct serial sensor's sample (drivers/sources.py)
NIS_LOG_LEN = 36_000  # NIS values kept per channel: the last hour of 10 Hz GNSS (floats only: ~1 MB a channel)
NIS_DIAG_WINDOW = 100  # the medians of the diagnostics and the stats line: the last 100 per channel (~10 s)


class Core:
    """Sans-I/O service core (see the module docstring)."""

    def __init__(self, cfg: Config, log: Any, emit: Emit, notifier: Any = None, reset_counter_start: int = 0,
                 filter_base: FilterConfig | None = None) -> None:
        """``filter_base``: a FilterConfig to start from instead of the preset's (the benchmarks' Table I
        variants through the service path); the config's non-zero filter keys still apply on top."""
        self.cfg = cfg
        self._filter_base = filter_base
        self.log = log
        self._emit = emit
        self.notifier = notifier
        self.counters: Counter[str] = Counter()
        self.enc = Encoder(int(cfg["mavlink.sysid"]) or 1, int(cfg["mavlink.compid"]))
        # what a ground station may ask of the companion itself: parameters, commands, FTP (the sysid policy)
        self.gcs = GroundStationPart(cfg, self.enc, emit=self.emit, text=self.text, reject=self.reject, log=log,
                                     counters=self.counters, param_check=self._param_safe,
                                     host_us=lambda: self.host_us, autopilot_sysid=lambda: self.ap_sysid)
        # autopilot identity
        self.ap_sysid: int | None = int(cfg["mavlink.sysid"]) or None
        self.ap_compid = int(cfg["mavlink.autopilot_compid"])
        self.ap_kind: str | None = None  # "ardupilot" / "px4" / "other"
        self.ap_heard_host_us: int | None = None
        # time
        self.unix = UnixMapper()
        # the MAVLink GPS lag, estimated from the fixes' velocity changes against the IMU's (estimator.latency)
        self.gps_latency = GnssLatencyEstimator(min(0.3, float(cfg["inputs.gps_delay_s"])))
        self._gps_latency_logged = math.nan
        # the accelerometer noise fitted to the GNSS velocity innovations (estimator.adaptive; filter.adaptive_noise)
        self.acc_noise = AccelNoiseAdapter(NoiseAdapterConfig(scale_max=float(cfg["filter.adaptive_noise_max"]) ** 2))
        self._acc_noise_logged = 1.0
        # the IMU samples' own white noise (estimator.imu_noise): raises the filter's densities, never lowers them
        self.imu_noise = ImuNoiseMeter()
        self._imu_noise_next_us = 0
        self._imu_noise_factors = (1.0, 1.0)  # (gyro, accelerometer) density factors applied
        self._imu_noise_logged = (1.0, 1.0)
        # the headings flown with GNSS good since the filter started: is the dead reckoning calibrated?
        self.heading_span = HeadingSpan()
        self.mapper = TimeMapper()
        self.timesync = TimeSyncPart(self.enc, self.mapper, emit=self.emit, counters=self.counters)
        # inputs
        self.direct_imu = cfg["inputs.imu"] != "mavlink"
        self.direct_gps = cfg["inputs.gps"] != "mavlink"
        self._direct_imu_kind = ""  # "rates" or "increments" once a direct IMU sample came (logged at a change)
        self.imu_kind: str | None = None if cfg["inputs.imu_message"] == "auto" else cfg["inputs.imu_message"]
        self.att_kind: str | None = (None if cfg["inputs.attitude_message"] == "auto"
                                     else cfg["inputs.attitude_message"])
        self.last_imu_us: int | None = None
        self.last_imu_host_us: int | None = None
        self.imu_alive = False
        self.imu_count = 0
        self.last_att: AttitudeSample | None = None
        self.last_baro: BaroSample | None = None
        self.baro_source = baro_source(cfg)  # "autopilot", "imu" (a direct MTi's) or "" (none)
        # the barometer bias state is switched on at the first valid reading (inputs.baro = "auto") and kept
        # for every filter after it (docs/estimator.md "Barometer")
        self.baro_on = False
        self.last_gps_time: dict[int, int] = {}
        self._last_gps_content: dict[int, tuple[int, ...]] = {}
        self.last_geodetic: GnssGeodetic | None = None
        self.first_good_geo: GnssGeodetic | None = None
        self.last_good_fix: GnssFix | None = None
        self.last_fix_host_us: int | None = None
        # frame
        self.origin: Origin | None = None
        self.origin_source = ""
        self.convention: str = "wgs84"
        self._origin_req_host_us: int | None = None
        # estimator
        self.fcfg = filter_config_from(cfg, filter_base)
        self.filter: NavFilter | None = None
        # IMU front end: input faster than filter.rate_hz becomes one coning/sculling-corrected increment per
        # filter step; slower input goes through sample by sample (the filter's time is always its step start)
        self.imu_acc = self._new_accumulator()
        # a restarted service must not repeat the killed one's counter, or the autopilot cannot see the
        # discontinuity: the service passes a per-start value (companion.service.next_reset_counter)
        self.out = EstimateOutput(cfg, self.enc, emit=self.emit, log=log, counters=self.counters,
                                  reset_counter_start=reset_counter_start)
        self.last_nis: float = math.nan
        # consistency (issue 14): every NIS computed in the filter's normal set, per channel, newest last;
        # chi-square with the channel's dim degrees of freedom when the noise fits the sensors
        self.nis_log: dict[str, deque[float]] = {
            ch: deque(maxlen=NIS_LOG_LEN) for ch in ("gnss_vel", "gnss_pos", "attitude", "baro")}
        self._gate_cache: dict[int, float] = {}
        for dof in (1, 2, 3):  # scipy's import and first call take a while: not on the estimation path
            self.gate(dof)
        self._next_emit_us: int | None = None
        self._grace_until_us: int | None = None
        self._held_beside_gnss = False  # a PX4's estimates held while GNSS is healthy (output.px4_beside_gnss)
        # health and source sets
        self.detector = OutageDetector(self._outage_config())
        self.safety = SafetyNet(self._safety_config())
        self._next_integrity_log_us = 0
        self._refused_text_us: int | None = None  # sensor time of the last "GNSS refused" STATUSTEXT
        # the receiver's own consistency at GNSS return: since when successive good-quality fixes agree with
        # each other (the position moved as the previous fix's velocity says); a jammer's do not
        self._consistent_since_us: int | None = None
        self._prev_good_fix: GnssFix | None = None
        self.source_set = SourceSetCommander(
            encode=self._source_set_command, send=lambda m: self.emit("autopilot", m), text=self.text,
            log=self.log, counters=self.counters, retries=lambda: int(self.cfg["ekf_source.retries"]),
            ack_timeout_us=lambda: int(self.cfg["ekf_source.ack_timeout_s"] * 1e6))
        self._switch_back_due_us: int | None = None
        # liveness (host time)
        self.streams = StreamRequests(cfg, self.enc, emit=self.emit, log=log, counters=self.counters)
        self.seen_host_us = self.streams.seen_host_us  # when each message kind was last received (host µs)
        self._next_hb_us = 0
        self._next_diag_us = 0
        self._next_stats_us = 0
        self._last_watchdog_us = 0
        # set by Service: input queued but not consumed (then the ticker must not feed the watchdog)
        self.input_stalled: Callable[[int], bool] = lambda host_us: False
        self._imu_back_run = 0
        self._imu_dt_us = 0.0  # smoothed IMU interval (sensor time), for counting lost samples
        self.host_us = 0  # the latest host time the core was given (it never reads a clock itself)
        cfg.on_change(self._config_changed)
        if float(cfg["faults.estimator_acc_bias_mps2"]) != 0.0:
            log.warning("test_fault_armed", key="faults.estimator_acc_bias_mps2",
                        value=float(cfg["faults.estimator_acc_bias_mps2"]))

    # ==================================================================== helpers
    def emit(self, dest: str, msg: Any) -> None:
        if self.ap_sysid is None:  # never send before the vehicle's sysid is known (never as 255)
            self.counters["tx_before_sysid"] += 1
            return
        self._emit(dest, msg)

    def text(self, severity: str, text: str) -> None:
        """STATUSTEXT to the autopilot and the ground station, and a log line."""
        self.log.info("statustext", severity=severity, text=text)
        for m in self.enc.statustext(SEV[severity], text):
            self.emit("all", m)

    def reject(self, reason: str, **kw: Any) -> None:
        """Count a rejected input; log the 1st, 10th, 100th, ... occurrence of each reason."""
        self.counters[reason] += 1
        n = self.counters[reason]
        if n == 1 or math.log10(n).is_integer():
            self.log.warning("input_rejected", reason=reason, count=n, **kw)

    def _outage_config(self) -> OutageConfig:
        c = self.cfg
        return OutageConfig(
            dop_threshold=c["outage.dop_threshold"], min_fix_type=c["outage.min_fix_type"],
            min_satellites=c["outage.min_satellites"], max_h_acc_m=c["outage.max_h_acc_m"],
            max_v_acc_m=c["outage.max_v_acc_m"], max_vel_acc_mps=c["outage.max_vel_acc_mps"],
            gps_timeout_s=c["outage.gps_timeout_s"], gate_failures=c["outage.gate_failures"],
            recover_s=c["outage.recover_s"], jump_after_s=c["outage.jump_after_s"],
        )

    def _safety_config(self) -> SafetyConfig:
        c = self.cfg
        return SafetyConfig(
            enabled=bool(c["safety.enabled"]), acc_residual_mps2=float(c["safety.acc_residual_mps2"]),
            max_outage_s=float(c["safety.max_outage_s"]), max_sigma_m=float(c["safety.max_sigma_m"]),
            stop_action=str(c["safety.stop_action"]), return_n_sigma=float(c["safety.return_n_sigma"]),
            monitor=bool(c["safety.monitor"]), dr_attitude=str(c["safety.dr_attitude"]),
            limits=MonitorLimits(pos_margin_m=float(c["safety.dr_pos_margin_m"]),
                                 vel_margin_mps=float(c["safety.dr_vel_margin_mps"]),
                                 acc_disagreement_mps2=float(c["safety.dr_acc_disagreement_mps2"]),
                                 gyro_bias_sigma_radps=float(c["safety.dr_gyro_bias_sigma_radps"])),
            fault_acc_bias_mps2=float(c["faults.estimator_acc_bias_mps2"]),
            stop_on_sent_sigma=self.ap_kind == "px4",  # EKF2 does not act on the covariance it is told
            stop_at_outage_start=self.ap_kind == "px4" and c["safety.px4_outage"] == "stop",
        )

    def _filter_config_for(self, cfg: Config) -> FilterConfig:
        """The filter configuration ``cfg`` gives, from the preset again (a key set back to 0 = preset
        returns to the preset's value), with the origin this core has learned."""
        return filter_config_from(cfg, self._filter_base).replace(origin_lat_rad=self.fcfg.origin_lat_rad,
                                                                  baro=self.baro_on)

    def _new_accumulator(self) -> DeltaAccumulator:
        return DeltaAccumulator(max(1, round(1e6 / float(self.cfg["filter.rate_hz"]))))

    def _config_changed(self, path: str) -> None:
        if path == "filter.rate_hz":
            # the open step is dropped: the next sample is held over it (at most one step, as per sample)
            self.imu_acc = self._new_accumulator()
        self.detector.cfg = self._outage_config()
        self.safety.cfg = self._safety_config()
        if path == "outage.gate_probability":
            self._gate_cache.clear()
        if path.startswith("filter.") or path == "outage.dop_threshold":
            new = self._filter_config_for(self.cfg)
            self.fcfg = new
            if self.filter is not None:
                # assigning NavFilter.config validates it and keeps the state (noise tables rebuilt)
                try:
                    self.filter.config = dataclasses.replace(new, origin_lat_rad=self.filter.config.origin_lat_rad)
                except ValueError as exc:
                    self.log.error("filter_config_refused", key=path, error=str(exc))
        self.log.info("config_changed", key=path, value=self.cfg[path])

    def gate(self, dof: int) -> float:
        g = self._gate_cache.get(dof)
        if g is None:
            g = self._gate_cache[dof] = _chi2_ppf(float(self.cfg["outage.gate_probability"]), dof)
        return g

    @property
    def ekf_switching(self) -> bool:
        mode = self.cfg["ekf_source.switch"]
        return mode == "on" or (mode == "auto" and self.ap_kind == "ardupilot")

    @property
    def health(self) -> Health:
        return self.detector.state

    @property
    def mav_state(self) -> int:
        """HEARTBEAT system_status: ACTIVE while estimates flow, STANDBY before, CRITICAL if the IMU stopped."""
        if self.filter is not None and self.filter.initialized and self.imu_alive:
            if not self.safety.vouching:
                return int(mav2.MAV_STATE_CRITICAL)  # estimating, but not vouching for it (safety net)
            return int(mav2.MAV_STATE_ACTIVE)
        if self.imu_count > 0 and not self.imu_alive:
            return int(mav2.MAV_STATE_CRITICAL)
        return int(mav2.MAV_STATE_STANDBY)

    # ==================================================================== inputs
    def on_message(self, msg: Any, host_us: int, link: str = "autopilot") -> None:
        """One parsed message from a link (the autopilot's, or the GCS's for what is addressed to us)."""
        kind = msg.get_type()
        self.host_us = max(self.host_us, host_us)
        if kind == "BAD_DATA":
            self.reject("bad_data", link=link)
            return
        if link != "autopilot":
            self._on_service_message(msg, host_us, link)
            return
        src_sys, src_comp = msg.get_srcSystem(), msg.get_srcComponent()
        if kind == "HEARTBEAT":
            self._on_heartbeat(msg, host_us)
            return
        if self.ap_sysid is None and src_comp == self.ap_compid and kind in MSG_ID:
            self._learn_autopilot(src_sys, src_comp, host_us, kind="other")
        if self.ap_sysid is not None and src_sys != self.ap_sysid:
            if kind in MSG_ID:
                self.reject("other_system", sysid=src_sys)
            elif kind in ("PARAM_SET", "COMMAND_LONG"):
                self._on_service_message(msg, host_us, link)  # refused there (companion.access), and said so
            return
        self.seen_host_us[kind] = host_us
        try:
            if kind in IMU_TYPES:
                if not self.direct_imu:
                    self._on_mav_imu(msg, host_us)
            elif kind in ATT_TYPES:
                if not self.direct_imu:
                    self._on_mav_attitude(msg)
            elif kind in GPS_TYPES:
                if not self.direct_gps:
                    self._on_mav_gps(msg, host_us)
            elif kind == "SCALED_PRESSURE":
                if self.baro_source == "autopilot":
                    self._on_baro(decode_baro(msg))
            elif kind == "GPS_GLOBAL_ORIGIN":
                self._on_origin(decode_origin(msg))
            elif kind == "SYSTEM_TIME":
                self.unix.observe_system_time(int(msg.time_unix_usec), int(msg.time_boot_ms))
                self.mapper.observe(host_us, int(msg.time_boot_ms) * 1000)
            elif kind == "TIMESYNC":
                self.timesync.on_message(msg, host_us, link)
            elif kind == "COMMAND_ACK":
                self._on_command_ack(msg)
            else:
                self._on_service_message(msg, host_us, link)
        except DecodeError as exc:
            self.reject(f"{kind}_rejected", detail=str(exc))

    def _on_heartbeat(self, msg: Any, host_us: int) -> None:
        if msg.autopilot == mav2.MAV_AUTOPILOT_INVALID or msg.type == mav2.MAV_TYPE_GCS:
            return  # another companion or a GCS seen through the autopilot's router
        if self.ap_sysid is not None and msg.get_srcSystem() != self.ap_sysid:
            return
        kind = {mav2.MAV_AUTOPILOT_ARDUPILOTMEGA: "ardupilot", mav2.MAV_AUTOPILOT_PX4: "px4"}.get(
            msg.autopilot, "other"
        )
        if self.ap_kind != kind or self.ap_heard_host_us is None:
            self._learn_autopilot(msg.get_srcSystem(), msg.get_srcComponent(), host_us, kind)
        self.ap_heard_host_us = host_us

    def _learn_autopilot(self, sysid: int, compid: int, host_us: int, kind: str) -> None:
        first = self.ap_heard_host_us is None
        if self.ap_sysid is None:
            self.ap_sysid = sysid
        self.enc.sysid = self.ap_sysid
        self.ap_compid = compid
        if (kind != "other" or self.ap_kind is None) and kind != self.ap_kind:
            self.ap_kind = kind
            self.safety.cfg = self._safety_config()  # the PX4 stop rule follows the autopilot (safety.py)
            if kind == "px4" and not bool(self.cfg["output.px4_beside_gnss"]):
                # said once: an integrator who set EKF2_EV_CTRL would otherwise wonder why EKF2 never fuses us
                stop = self.cfg["safety.px4_outage"] == "stop"
                self.text("notice", "Nav: PX4: no estimates (safety.px4_outage=stop)" if stop
                          else "Nav: PX4: estimates only in a GNSS outage")
        self.ap_heard_host_us = host_us
        self.log.info("autopilot", sysid=self.ap_sysid, compid=compid, kind=self.ap_kind)
        if first:
            self.emit("all", self.enc.heartbeat())
            self._request_streams(host_us, force=True)
            self._request_origin(host_us)

    def on_direct_sample(self, sample: object, host_us: int | None = None) -> None:
        """A sample from a direct serial driver, stamped on the host monotonic clock (t_us)."""
        t_host = int(getattr(sample, "t_us", -1))
        if host_us is not None:
            self.host_us = max(self.host_us, host_us)
        t_ap = self.mapper.to_autopilot_us(t_host)
        if t_ap is None:
            self.reject("direct_sample_before_time_sync")
            return
        if isinstance(sample, ImuSample):
            kind = "increments" if isinstance(sample, ImuIncrement) else "rates"
            if kind != self._direct_imu_kind:  # what the direct IMU sends: said once, and at every change
                self._direct_imu_kind = kind
                self.log.info("imu_source", message=f"direct {kind}")
            self.seen_host_us["DIRECT_IMU"] = t_host if host_us is None else host_us
            self._on_imu(dataclasses.replace(sample, t_us=t_ap), t_host if host_us is None else host_us)
        elif isinstance(sample, AttitudeSample):
            self._on_attitude(dataclasses.replace(sample, t_us=t_ap))
        elif isinstance(sample, GnssGeodetic):
            self._on_gnss(dataclasses.replace(sample, t_us=t_ap), t_host if host_us is None else host_us)
        elif isinstance(sample, BaroSample):
            if self.baro_source == "imu":
                self._on_baro(dataclasses.replace(sample, t_us=t_ap))
            else:
                self.counters["baro_direct_unused"] += 1  # inputs.baro_source names the autopilot's (or none)
        else:
            self.reject("direct_sample_unknown_type", type=type(sample).__name__)

    # -------------------------------------------------------------------- IMU
    def _on_mav_imu(self, msg: Any, host_us: int) -> None:
        kind = msg.get_type()
        if kind in ("HIGHRES_IMU", "RAW_IMU") and int(getattr(msg, "id", 0)) != 0:
            self.counters["imu_other_instance"] += 1  # IMU2/IMU3 of a multi-IMU autopilot: not ours
            return
        pref = self._imu_preference()
        if self.imu_kind is None or (
            self.cfg["inputs.imu_message"] == "auto" and pref.index(kind) < pref.index(self.imu_kind)
            and self.imu_count < 50
        ):
            if self.imu_kind != kind:
                self.log.info("imu_source", message=kind)
            self.imu_kind = kind
        if kind != self.imu_kind:
            self.counters["imu_other_message"] += 1
            return
        t_raw = imu_time_us(msg)
        t_us = self.unix.to_boot_us(t_raw)
        if t_us is None:
            self.reject("imu_unix_time_unmapped")
            return
        sample = decode_imu(msg, t_us)
        self.mapper.observe(host_us, t_us)
        self._on_imu(sample, host_us)

    def _on_imu(self, s: ImuSample, host_us: int) -> None:
        last = self.last_imu_us
        if last is not None and s.t_us <= last:
            self._imu_back_run += 1
            if s.t_us < last - 5_000_000 or self._imu_back_run >= 50:  # far back, or back for 0.5 s at 100 Hz
                self._autopilot_restarted(f"IMU time went back {(last - s.t_us) / 1e6:.1f} s")
            else:
                self.reject("imu_duplicate" if s.t_us == last else "imu_time_backwards")
                return
        self._imu_back_run = 0
        gap_us = 0 if self.last_imu_us is None else s.t_us - self.last_imu_us
        lost = False
        if gap_us > 0:
            if self._imu_dt_us > 0 and gap_us > 1.8 * self._imu_dt_us:
                self.counters["imu_gap"] += 1  # samples lost on the way (or the autopilot skipped some)
                lost = True
            else:
                self._imu_dt_us = gap_us if self._imu_dt_us <= 0 else 0.95 * self._imu_dt_us + 0.05 * gap_us
        self.last_imu_us = s.t_us
        self.last_imu_host_us = host_us
        self.imu_count += 1
        if lost:
            self.imu_noise.restart()
        self.imu_noise.observe(s.t_us, s.gyro_body_radps, s.acc_body_mps2)
        self._watchdog(host_us)
        if not self.imu_alive:
            self.imu_alive = True
            if self.imu_count > 1:
                self.text("notice", "Nav: IMU stream back, estimates resume")
        f = self.filter
        big_gap = f is not None and f.initialized and gap_us > int(self.cfg["inputs.max_imu_gap_s"] * 1e6)
        if big_gap:
            self.detector.touch(s.t_us)  # a hole in the sensor clock is not a GNSS silence
        for tr in self.detector.on_time(s.t_us):
            self._transition(tr)
        self._origin_fallback(s.t_us)
        if f is None or not f.initialized:
            self._try_initialize()
            if self.filter is not None and self.filter.initialized:
                self.imu_acc.start(s)  # the filter starts at this sample: so does its first step
            return
        acc = self.imu_acc
        step: ImuSample | None = s
        try:
            if lost or big_gap:
                # a hole in the stream: the open step ends at the last sample before it (its measured motion
                # kept), and the sample after it enters the filter alone, as per sample (held over the hole;
                # the filter's own gap rules apply), the next step starting there
                partial = acc.flush()
                if partial is not None:
                    f.predict(partial)
                acc.start(s)
                if big_gap:
                    if self.health is Health.NORMAL or gap_us > MAX_BRIDGE_US:
                        # GNSS is trusted (or the gap is too long to bridge): start again from the next fix
                        # (one taken after the gap) rather than predict blind across it
                        self.counters["imu_gap_restart"] += 1
                        self._drop_filter(f"IMU gap of {gap_us / 1e6:.2f} s")
                        self.last_good_fix = None
                        return
                    # an outage, no GNSS to start from: bridge a short gap (held sample, nominal steps)
                    self._bridge_gap(f, s, gap_us)
            else:
                step = acc.push(s)  # the sample itself when it goes through, or a finished increment, or None
            if step is not None:
                f.predict(step)
        except FilterFault as exc:
            acc.restart()  # the filter stayed where it was: the next sample is held back to there
            self._filter_fault(exc)
            return
        if s.t_us >= self._imu_noise_next_us:
            self._imu_noise_next_us = s.t_us + 1_000_000
            self._apply_imu_noise(f)
        if self.safety.active:
            q = f.x[6:10] if self.cfg["safety.dr_attitude"] == "filter" else None  # the state's q, wxyz
            self.safety.on_imu(s, q)
        if self._switch_back_due_us is not None and s.t_us >= self._switch_back_due_us:
            self._switch_back_due_us = None
            if self.health is Health.NORMAL and self.ekf_switching:
                self._ekf_source(int(self.cfg["ekf_source.normal_set"]), "GNSS trusted again")
        if step is not None:
            self._maybe_emit(s.t_us, host_us)  # a step ends at this sample: estimates keep its time stamp

    def _bridge_gap(self, f: NavFilter, s: ImuSample, gap_us: int) -> None:
        """Predict across an IMU gap in nominal steps with the sample after it held (zero-order hold)."""
        dt_us = int(self._imu_dt_us) if self._imu_dt_us > 0 else 10_000
        n = min(gap_us // max(dt_us, 1), 2000)
        t0 = s.t_us - gap_us
        for k in range(1, int(n)):
            f.predict(ImuSample(t0 + k * dt_us, s.acc_body_mps2, s.gyro_body_radps))
        self.counters["imu_gap_bridged"] += 1
        self.log.warning("imu_gap_bridged", gap_s=round(gap_us / 1e6, 3), steps=int(n))

    # -------------------------------------------------------------------- attitude
    def _on_mav_attitude(self, msg: Any) -> None:
        kind = msg.get_type()
        if self.att_kind is None or (
            self.cfg["inputs.attitude_message"] == "auto" and ATT_TYPES.index(kind) < ATT_TYPES.index(self.att_kind)
        ):
            self.att_kind = kind
        if kind != self.att_kind:
            return
        self._on_attitude(decode_attitude(msg), from_autopilot=True)

    def attitude_shaped_by_us(self) -> bool:
        """Whether the autopilot's attitude output depends on what we send: ArduPilot from our request of
        the outage source set until the normal set is acknowledged again. EKF3 then fuses our position
        and velocity, which pull its tilt toward what our estimate implies; fusing that tilt back as an
        independent measurement closes a loop that let a drift feed itself (docs/estimator.md, "The
        attitude input in the closed loop"). PX4 is not handled here yet (EKF2 fuses our estimate
        beside GNSS all the time)."""
        ss = self.source_set
        if self.ap_kind != "ardupilot" or ss.wanted is None:
            return False
        normal = int(self.cfg["ekf_source.normal_set"])
        return ss.wanted != normal or ss.acked != normal

    def _on_attitude(self, att: AttitudeSample, from_autopilot: bool = False) -> None:
        if self.last_att is not None and att.t_us <= self.last_att.t_us:
            self.reject("attitude_duplicate" if att.t_us == self.last_att.t_us else "attitude_time_backwards")
            return
        self.last_att = att
        f = self.filter
        if f is None or not f.initialized or not self.cfg["filter.fuse_attitude"]:
            return
        if from_autopilot:
            use = self.cfg["filter.autopilot_attitude"]
            if use == "initialise" or (use == "independent" and self.attitude_shaped_by_us()):
                self.counters["attitude_init_only" if use == "initialise" else "attitude_not_independent"] += 1
                return
        self._fuse(lambda: f.update_attitude(att, gate_nis=self.gate(3)), "attitude")

    def _fuse(self, update: Callable[[], FusionReport], channel: str) -> FusionReport | None:
        """Run one of the filter's single-channel updates: a FilterFault restarts the filter (None), the NIS is
        logged, a gate refusal is counted as ``<channel>_gated``."""
        try:
            rep = update()
        except FilterFault as exc:
            self._filter_fault(exc)
            return None
        self._log_nis(rep)
        if not rep.fused and rep.reason == "gate":
            self.counters[f"{channel}_gated"] += 1
        return rep

    # -------------------------------------------------------------------- barometer
    def _on_baro(self, b: BaroSample) -> None:
        """A barometer reading (not in the paper; docs/estimator.md "Barometer"): fused in every GNSS state,
        an outage included (it is the vertical aid there). Refused and counted: time not increasing, more than
        1 s away from the IMU's time (another time base), a reading the NIS gate refuses."""
        last = self.last_baro
        if last is not None and b.t_us <= last.t_us:
            self.reject("baro_duplicate" if b.t_us == last.t_us else "baro_time_backwards")
            return
        self.last_baro = b
        if self.last_imu_us is not None and abs(b.t_us - self.last_imu_us) > 1_000_000:
            self.reject("baro_stale", dt_s=round((b.t_us - self.last_imu_us) * 1e-6, 3))
            return
        if not self.baro_on:
            self.baro_on = True
            self.fcfg = self.fcfg.replace(baro=True)
            self.log.info("baro_on", alt_m=round(b.alt_m, 2))
        f = self.filter
        if f is None or not f.initialized:
            return
        if not f.config.baro:
            f.config = f.config.replace(baro=True)  # the state is added; the next reading starts it
        rep = self._fuse(lambda: f.update_baro(b, gate_nis=self.gate(1)), "baro")
        if rep is not None and rep.fused:
            self.counters["baro_fused"] += 1

    # -------------------------------------------------------------------- GNSS
    def _on_mav_gps(self, msg: Any, host_us: int) -> None:
        inst = GPS_TYPES[msg.get_type()]
        if inst != int(self.cfg["inputs.gps_instance"]):
            return
        t_raw = int(msg.time_usec)
        last = self.last_gps_time.get(inst)
        content = (int(msg.fix_type), int(msg.lat), int(msg.lon), int(msg.alt), int(msg.eph), int(msg.epv))
        if last is not None and t_raw <= last:
            if t_raw == last:
                if content == self._last_gps_content.get(inst):
                    self.counters["gps_repeat"] += 1  # the autopilot repeats each fix at the stream rate
                    return
                # same stamp, different content (a receiver dropping its fix without a new time): the
                # quality change must reach the outage detector; it is not fused twice (same time)
                self._last_gps_content[inst] = content
                self.counters["gps_same_time_changed"] += 1
                g = decode_gps(msg, self.unix.to_boot_us(t_raw) or t_raw)
                if self.origin is not None:
                    fix, fails, _zero = self._judge_fix(g)
                    if fails:
                        self._forget_consistency()
                        for tr in self.detector.on_fix(fix, fails).transitions:
                            self._transition(tr)
                return
            if t_raw > last - 5_000_000:
                self.reject("gps_time_backwards")
                return
        self.last_gps_time[inst] = t_raw
        self._last_gps_content[inst] = content
        t_us = self.unix.to_boot_us(t_raw)
        if t_us is None:
            self.reject("gps_unix_time_unmapped")
            return
        g = decode_gps(msg, t_us)
        delay_s = self.gps_delay_s()
        self._on_gnss(dataclasses.replace(g, age_s=delay_s) if delay_s > 0 else g, host_us, mavlink=True)

    def gps_delay_s(self) -> float:
        """The lag given to a MAVLink fix: the online estimate once confident (``inputs.gps_delay_auto``),
        else ``inputs.gps_delay_s``."""
        if bool(self.cfg["inputs.gps_delay_auto"]) and self.gps_latency.confident:
            return self.gps_latency.minimum()[0]
        return float(self.cfg["inputs.gps_delay_s"])

    def _observe_latency(self, fix: GnssFix) -> None:
        """A good fix the filter fuses normally: one more velocity change for the lag estimate."""
        f = self.filter
        if f is None or not f.initialized or fix.vel_ned_mps is None or not bool(self.cfg["inputs.gps_delay_auto"]):
            return
        est = self.gps_latency
        was = est.confident
        est.observe(int(fix.t_us), fix.vel_ned_mps, f.cum_dv_at)
        if not est.confident:
            return
        lag_s, contrast = est.minimum()
        if not was or not abs(lag_s - self._gps_latency_logged) < 0.01:
            self._gps_latency_logged = lag_s
            self.log.info("gnss_latency", lag_s=round(float(lag_s), 3),
                          configured_s=float(self.cfg["inputs.gps_delay_s"]), contrast=round(float(contrast), 2),
                          fix_pairs=est.used, t_s=round(fix.t_us * 1e-6, 1))

    def _observe_noise(self, reports: list[FusionReport]) -> None:
        """A trusted fix's horizontal velocity innovation, fused or gated (a refused good fix is the evidence
        that the filter claims too much): one more sample for the accelerometer noise scale."""
        f = self.filter
        if f is None or not bool(self.cfg["filter.adaptive_noise"]):
            return
        r = reports[0]
        if r.source != "gnss_vel" or r.dim < 2 or r.mode is not Mode.NORMAL:
            return
        self.acc_noise.observe(r.innovation[:2], r.innovation_cov[:2, :2])
        self._set_noise_scales(f)
        factor = self.acc_noise.density_factor
        if abs(math.log(factor / self._acc_noise_logged)) > math.log(1.25):
            self._acc_noise_logged = factor
            self.log.info("acc_noise_adapted", density_factor=round(factor, 2),
                          density_mps2_rthz=round(factor * self.fcfg.acc_noise_density, 4),
                          mean_nis_ratio=round(self.acc_noise.mean_ratio, 2), fixes=self.acc_noise.used,
                          t_s=round(r.t_us * 1e-6, 1))

    def _set_noise_scales(self, f: NavFilter) -> None:
        """The filter's white-noise variance scales from what the service has learned of the sensor: the gyro's
        from the IMU noise meter, the accelerometer's the larger of the meter's and ``adaptive_noise``'s."""
        fg, fa = self._imu_noise_factors
        adaptive = self.acc_noise.scale if bool(self.cfg["filter.adaptive_noise"]) else 1.0
        f.set_gyro_noise_scale(fg * fg)
        f.set_acc_noise_scale(max(fa * fa, adaptive))

    def _apply_imu_noise(self, f: NavFilter) -> None:
        """Once a second: the filter's gyro and accelerometer white-noise densities raised to what the IMU's
        samples carry (``filter.imu_noise_meter``; estimator.imu_noise), never below the configured ones and at
        most ``filter.imu_noise_max_factor`` times them. In an outage they may rise, never fall: nothing there
        may make the covariance claim more."""
        m = self.imu_noise
        if not bool(self.cfg["filter.imu_noise_meter"]) or not m.ready:
            return
        cap = float(self.cfg["filter.imu_noise_max_factor"])

        def factor(measured: float, configured: float) -> float:
            if not (configured > 0.0 and math.isfinite(measured)):
                return 1.0
            return min(max(measured / configured, 1.0), cap)

        fg = factor(m.gyro_density_radps_rthz, self.fcfg.gyro_noise_density)
        fa = factor(m.acc_density_mps2_rthz, self.fcfg.acc_noise_density)
        if self.health is Health.OUTAGE:
            fg, fa = max(fg, self._imu_noise_factors[0]), max(fa, self._imu_noise_factors[1])
        self._imu_noise_factors = (fg, fa)
        self._set_noise_scales(f)
        lg, la = self._imu_noise_logged
        if max(abs(math.log(fg / lg)), abs(math.log(fa / la))) > math.log(1.25):
            self._imu_noise_logged = (fg, fa)
            self.log.info("imu_noise_measured", gyro_density_radps_rthz=round(m.gyro_density_radps_rthz, 6),
                          acc_density_mps2_rthz=round(m.acc_density_mps2_rthz, 5),
                          gyro_factor=round(fg, 2), acc_factor=round(fa, 2), t_s=round(f.t_us * 1e-6, 1))

    def _judge_fix(self, g: GnssGeodetic) -> tuple[GnssFix, list[str], bool]:
        """A fix in the local frame (the origin is known), the quality checks it fails (a fix of zeros among
        them) and whether it is one: the one fix-quality path of MAVLink and direct GNSS alike."""
        assert self.origin is not None
        zero = _zero_fix(g)
        fix = fix_from_geodetic(self.origin, g, self.convention)  # type: ignore[arg-type]
        return fix, quality_failures(fix, self.detector.cfg) + (["fix of zeros"] if zero else []), zero

    def _on_gnss(self, g: GnssGeodetic, host_us: int, *, mavlink: bool = False) -> None:
        self.last_geodetic = g
        self.last_fix_host_us = host_us
        if self.origin is None:
            probe = GnssFix(g.t_us, np.zeros(3), None, g.fix_type, g.hdop, g.vdop, g.h_acc_m, g.v_acc_m,
                            g.vel_acc_mps, g.num_sats)
            if not quality_failures(probe, self.detector.cfg) and not _zero_fix(g) and self.first_good_geo is None:
                self.first_good_geo = g
                self.log.info("first_good_fix", lat=g.lat_deg, lon=g.lon_deg, alt_m=g.alt_m)
            return
        fix, failures, zero = self._judge_fix(g)
        d = self.detector.on_fix(fix, failures)
        for tr in d.transitions:
            self._transition(tr)
        if failures:
            self._forget_consistency()
            self.gps_latency.reset_pair()
            if not zero:
                self._fuse_through_outage(fix)
            return
        self._track_consistency(fix)
        self.last_good_fix = fix
        f = self.filter
        if f is None or not f.initialized:
            self._try_initialize()
            return
        if not d.fuse:
            self.gps_latency.reset_pair()
            self._fuse_through_outage(fix)
            return
        if mavlink and self.health is Health.NORMAL:
            self._observe_latency(fix)
        held_s = 0.0 if self._consistent_since_us is None else (fix.t_us - self._consistent_since_us) * 1e-6
        if self.health is Health.RECOVERING and held_s < RETURN_CONSISTENT_S:
            # while GNSS recovers, nothing of a receiver that does not yet agree with itself (its positions
            # moving as its velocities say) is fused, position or velocity: a jammer's instants of good
            # quality figures carry positions up to 200 m off and false velocities (ArduPilot's SITL jammer
            # with SIM_GPS1_VERR), and late in an outage the filter's grown P lets such a fix through the gate
            self.counters["gnss_not_self_consistent"] += 1
            return
        if self.safety.active and not self.safety.vouching and self.health is Health.RECOVERING:
            # the estimate was given up (the safety net stopped vouching): nothing is fused into it, since
            # a fix taken into a state whose velocity drifted collapses its covariance and its gate then
            # refuses every later fix (log171, docs/operations.md). Once the receiver has agreed with itself
            # for recover_s, the estimator restarts on GNSS (position and velocity from the fix; biases kept,
            # with their initial covariance)
            if held_s >= float(self.cfg["outage.recover_s"]):
                self._reset_filter(fix, "GNSS back after the estimate was given up")
                self._safety_end("estimator restarted on GNSS")
            else:
                self.counters["gnss_held_for_restart"] += 1
            return
        ffix = self._fix_for_filter(fix, f)
        grace = self._grace_until_us is not None and fix.t_us < self._grace_until_us
        try:
            # just after a fresh start the filter converges (attitude, biases): fuse without the gate and
            # do not hold its own transient against the GNSS
            # while GNSS recovers, a fix is fused whole or not at all until the receiver has agreed with itself
            # for recover_s: before that, one whose position the gate refuses is not trusted for its velocity
            # either (a jammer that holds a wandered position with good quality figures looks self-consistent
            # for a moment, and its velocity is as false: SIM_GPS1_VERR); after it (a spoofer's steady offset)
            # its velocity keeps the dead reckoning anchored while its position is held against the estimate
            joint = self.health is Health.RECOVERING and held_s < float(self.cfg["outage.recover_s"])
            reports = f.update_gnss(ffix, gate_nis=None if grace else self.gate(3), joint_gate=joint)
        except FilterFault as exc:
            self._filter_fault(exc)
            return
        if grace:
            self._gate_outcome(reports)  # diagnostics (NIS) only
            return
        if all(r.reason == "stale" for r in reports) and fix.t_us > f.t_us:
            return  # the fix is ahead of the filter (the IMU is late or stopped): not the GNSS's fault
        if self.health is Health.NORMAL:
            self._observe_noise(reports)
        passed, detail = self._gate_outcome(reports)
        believable, why = False, ""
        if (not passed and self.health is Health.RECOVERING and ffix.pos_ned_m is not None
                and self._position_refused(reports)):
            # the safety net's statistics: could the dead-reckoned estimate be as far off as this fix says?
            believable, why = self.safety.fix_believable(f.state(), ffix.pos_ned_m, self._fix_sigma_h_m(fix))
            # and the receiver must agree with itself first: a jammer's random instants of good quality
            # figures carry positions that jump by up to 200 m from one fix to the next
            need_s = (RETURN_CONSISTENT_S if self.safety.vouching else float(self.cfg["outage.recover_s"]))
            if believable and held_s < need_s:
                believable, why = False, (f"{why}, but the receiver has agreed with itself for only {held_s:.1f} s "
                                          f"of the {need_s:g} s needed")
            self.log.info("gnss_return_check", believable=believable, why=why, gate=detail)
            if not believable and (self._refused_text_us is None or fix.t_us - self._refused_text_us >= 10_000_000):
                self._refused_text_us = fix.t_us  # said once, then every 10 s while it lasts
                self.text("warning", f"Nav: GNSS refused: {why} (spoofing or glitch?)")
        d2 = self.detector.gate_result(fix.t_us, passed, detail, believable, why)
        for tr in d2.transitions:
            self._transition(tr)
        if d2.jump:
            self._reset_filter(fix, "jump to GNSS")
            self._safety_end("position reset onto GNSS")
            if believable and self.ekf_switching and self.cfg["safety.return_switch"]:
                # the returned GNSS is consistent with what the outage allows: the autopilot takes it now
                # rather than after recover_s + guard_s on a solution it contradicts
                self._ekf_source(int(self.cfg["ekf_source.normal_set"]), "GNSS back, consistent with the bound")
        elif passed and self.safety.active and self.health is not Health.OUTAGE:
            self.safety.fix_fused()  # the episode ends when GNSS is trusted again (_transition)

    def _position_refused(self, reports: list[FusionReport]) -> bool:
        """Did the gate refuse the fix's position (not only its velocity)? Only a position the estimate
        disagrees with calls for a reset onto it."""
        for r in reports:
            if r.source == "gnss_pos" and r.dim > 0:
                return r.mode is Mode.OUTAGE or not (math.isfinite(r.nis) and r.nis <= self.gate(r.dim))
        return False

    def _forget_consistency(self) -> None:
        """A fix that fails the quality checks ends the receiver's self-consistency."""
        self._consistent_since_us = None
        self._prev_good_fix = None

    def _track_consistency(self, fix: GnssFix) -> None:
        """Successive good-quality fixes agree when the position moved as the previous fix's velocity says,
        within 3 sigma of their accuracies plus 1 m (hold-over: the fix time may be late by a step)."""
        prev = self._prev_good_fix
        self._prev_good_fix = fix
        if fix.pos_ned_m is None:
            self._consistent_since_us = None
            return
        ok = False
        if prev is not None and prev.pos_ned_m is not None:
            dt = (fix.t_us - prev.t_us) * 1e-6
            vel = np.zeros(3) if prev.vel_ned_mps is None else np.nan_to_num(np.asarray(prev.vel_ned_mps, float))
            if 0.0 < dt <= 1.0:
                miss = float(np.hypot(*(fix.pos_ned_m[:2] - prev.pos_ned_m[:2] - vel[:2] * dt)))
                ok = miss <= 3.0 * (self._fix_sigma_h_m(fix) + self._fix_sigma_h_m(prev)) + 1.0
        if not ok:
            self._consistent_since_us = fix.t_us
        elif self._consistent_since_us is None:
            self._consistent_since_us = prev.t_us if prev is not None else fix.t_us

    def _fix_sigma_h_m(self, fix: GnssFix) -> float:
        """The fix's horizontal 1-sigma: the receiver's own figure, floored as R is (filter.min_pos_sigma_m)."""
        s = fix.h_acc_m if math.isfinite(fix.h_acc_m) and fix.h_acc_m > 0 else self.fcfg.gnss_pos_h_sigma_m
        return max(float(s), float(self.cfg["filter.min_pos_sigma_m"]))

    def _fuse_through_outage(self, fix: GnssFix) -> None:
        """The paper's way through an outage (Fig. 12), for a filter configured with ``outage_fuse`` (the
        paper and benchmark presets): what the receiver still reports is fused, with the covariance set
        eq. (25) selects from its DOP (or the detector's forced outage), and PPS (Fig. 9) acts on it, as the
        paper's filter did; no gate (the paper has none). The product default (``outage_fuse`` off) fuses
        nothing in an outage: a frozen or jammed position pulls the solution even with a 50 m sigma
        (docs/estimator.md "What happens in the outage set"). A fix of zeros is never fused; one without
        a position or below a 2-D fix is refused by the filter itself ("no-fix")."""
        f = self.filter
        if f is None or not f.initialized or not f.config.outage_fuse or fix.pos_ned_m is None:
            return
        try:
            reports = f.update_gnss(self._fix_for_filter(fix, f))
        except FilterFault as exc:
            self._filter_fault(exc)
            return
        if any(r.fused for r in reports):
            self.counters["gnss_fused_in_outage"] += 1

    def _lever_arm_body_m(self) -> FloatArray:
        """The GNSS antenna's position in the body frame (frames.lever_arm_*_m), FRD, m."""
        return np.array([self.cfg["frames.lever_arm_x_m"], self.cfg["frames.lever_arm_y_m"],
                         self.cfg["frames.lever_arm_z_m"]], dtype=float)

    def _fix_for_filter(self, fix: GnssFix, f: NavFilter) -> GnssFix:
        """Antenna -> IMU reference point (lever arm), velocity as configured (see module docstring)."""
        st = f.state()
        lever = self._lever_arm_body_m()
        rot = rot_ned_from_body(st.q_ned_from_body_wxyz)
        pos = fix.pos_ned_m
        vel = fix.vel_ned_mps
        if np.any(lever != 0.0):
            if pos is not None:
                pos = pos - rot @ lever
            if vel is not None:
                vel = vel - rot @ np.cross(st.gyro_body_radps, lever)
        if vel is not None and self.cfg["filter.gps_velocity"] == "none":
            vel = None
        # a NaN vertical velocity stays NaN: the filter fuses it as unknown (no information)
        return dataclasses.replace(fix, pos_ned_m=pos, vel_ned_mps=vel)

    def _log_nis(self, r: FusionReport) -> None:
        if r.dim > 0 and r.mode is Mode.NORMAL and math.isfinite(r.nis) and r.source in self.nis_log:
            self.nis_log[r.source].append(r.nis)

    def nis_medians(self, last: int | None = None) -> dict[str, float]:
        """Median NIS per channel over the log (or its newest ``last``), NaN if none. Consistent: about the
        chi-square median of the channel's degrees of freedom (3 dof: 2.37; the velocity with the vertical
        slot unknown, as from GPS_RAW_INT, ~2 dof: 1.39; attitude 3)."""
        out: dict[str, float] = {}
        for ch, log in self.nis_log.items():
            vals = list(log) if last is None else list(itertools.islice(reversed(log), last))
            out[ch] = float(np.median(vals)) if vals else math.nan
        return out

    def _gate_outcome(self, reports: list[FusionReport]) -> tuple[bool, str]:
        if all(r.dim == 0 for r in reports):  # nothing was compared (stale, absent): no evidence either way
            return False, "no innovation (" + ", ".join(sorted({r.reason for r in reports})) + ")"
        ok = True
        worst = ""
        for r in reports:
            if r.dim == 0:
                continue
            if r.source == "gnss_pos":
                self.last_nis = r.nis
            self._log_nis(r)
            if r.mode is Mode.OUTAGE:  # gated against the inflated outage set: no evidence of consistency
                ok = False
                worst = f"{r.source} computed in the filter's outage set"
            elif not (math.isfinite(r.nis) and r.nis <= self.gate(r.dim)):
                ok = False
                worst = f"{r.source} NIS {r.nis:.1f} > {self.gate(r.dim):.1f}"
        return ok, worst

    # -------------------------------------------------------------------- origin
    def _on_origin(self, origin: Origin) -> None:
        if self.origin is not None:
            d = abs(origin.lat_rad - self.origin.lat_rad) + abs(origin.lon_rad - self.origin.lon_rad)
            if d < 1e-9 and abs(origin.alt_m - self.origin.alt_m) < 0.01:
                if self.origin_source == "set":
                    self.origin_source = "autopilot"
                    self.log.info("origin_confirmed")
                return
            self.log.warning("origin_changed", lat=math.degrees(origin.lat_rad), lon=math.degrees(origin.lon_rad))
            self.text("warning", "Nav: EKF origin changed, re-basing")
            self.origin = None
            self.last_good_fix = None  # expressed in the old frame
            self._drop_filter("EKF origin changed")
        self._use_origin(origin, "autopilot")

    def _use_origin(self, origin: Origin, source: str) -> None:
        conv = self.cfg["frames.convention"]
        self.convention = conv if conv != "auto" else ("ardupilot" if self.ap_kind == "ardupilot" else "wgs84")
        self.origin = origin
        self.origin_source = source
        self.fcfg = self.fcfg.replace(origin_lat_rad=origin.lat_rad)
        self.log.info("origin", source=source, lat=math.degrees(origin.lat_rad), lon=math.degrees(origin.lon_rad),
                      alt_m=origin.alt_m, convention=self.convention)

    def _origin_fallback(self, t_us: int) -> None:
        g = self.first_good_geo
        if self.origin is not None or g is None or not self.cfg["frames.set_origin"]:
            return
        if t_us - g.t_us < int(self.cfg["frames.origin_wait_s"] * 1e6):
            return
        origin = Origin.from_deg(g.lat_deg, g.lon_deg, g.alt_m)
        self._use_origin(origin, "set")
        if self.ap_sysid is not None:
            self.emit("autopilot", self.enc.set_gps_global_origin(self.ap_sysid, origin, t_us))
        self.text("notice", "Nav: no EKF origin, set it from the first fix")

    def _request_origin(self, host_us: int) -> None:
        if self.origin is not None or self.ap_sysid is None:
            return
        self._origin_req_host_us = host_us
        self.emit("autopilot", self.enc.request_message(self.ap_sysid, self.ap_compid, MSG_ID["GPS_GLOBAL_ORIGIN"]))

    # -------------------------------------------------------------------- filter life cycle
    def _try_initialize(self) -> None:
        fix, att, t = self.last_good_fix, self.last_att, self.last_imu_us
        if fix is None or att is None or t is None or self.origin is None or fix.pos_ned_m is None:
            return
        if self.health is not Health.NORMAL and self.health is not Health.RECOVERING:
            return
        if abs(att.t_us - t) > 1_000_000 or abs(fix.t_us - t) > 1_000_000:
            return  # attitude or fix too old to start from
        f = NavFilter(self.fcfg)
        self._set_noise_scales(f)  # properties of the sensor: kept over restarts
        rot = rot_ned_from_body(att.q_ned_from_body_wxyz)
        lever = self._lever_arm_body_m()
        vel = np.zeros(3) if fix.vel_ned_mps is None else np.nan_to_num(fix.vel_ned_mps, nan=0.0)
        # the fix is older than the IMU sample we start at (its age plus the gap to this sample)
        age_s = (t - fix.t_us) * 1e-6 + (fix.age_s if math.isfinite(fix.age_s) else 0.0)
        pos = fix.pos_ned_m - rot @ lever + vel * age_s
        try:
            f.initialize(t, pos, vel, att.q_ned_from_body_wxyz)
        except ValueError as exc:
            self.reject("filter_initialize_failed", detail=str(exc))
            return
        had_filter = self.last_state is not None
        self.filter = f
        self.heading_span.reset()  # a new filter has learned nothing yet (a _reset_filter keeps the biases)
        self._next_emit_us = t
        self._grace_until_us = t + int(self.cfg["outage.init_grace_s"] * 1e6)
        if had_filter:
            self.out.discontinuity()
        self.log.info("filter_initialized", t_us=t, pos_ned_m=[round(float(v), 2) for v in pos],
                      reset_counter=self.reset_counter)
        self._safety_end("estimator started from GNSS")
        self.text("info", "Nav: estimator initialised" if not had_filter else "Nav: estimator re-initialised")
        if self.notifier is not None:
            self.notifier.status("estimating")

    def _drop_filter(self, why: str) -> None:
        if self.filter is not None:
            self.log.warning("filter_dropped", reason=why)
        self.filter = None
        self.imu_acc.restart()
        self._next_emit_us = None

    def _reset_filter(self, fix: GnssFix | None, why: str) -> None:
        """Re-initialise the running filter (keeping its biases) and increment reset_counter."""
        f = self.filter
        if f is None:
            return
        st = f.state()
        if fix is not None and fix.pos_ned_m is not None:
            ffix = self._fix_for_filter(fix, f)
            assert ffix.pos_ned_m is not None
            pos = ffix.pos_ned_m
            # a component the receiver does not give (GPS_RAW_INT's vertical velocity, NaN) keeps the filter's
            vel = st.vel_ned_mps if ffix.vel_ned_mps is None else np.where(
                np.isfinite(ffix.vel_ned_mps), ffix.vel_ned_mps, st.vel_ned_mps)
        else:
            pos, vel = st.pos_ned_m, st.vel_ned_mps
        q = st.q_ned_from_body_wxyz if self.last_att is None else self.last_att.q_ned_from_body_wxyz
        try:
            f.reset(f.t_us, pos, vel, q, keep_biases=True)
        except ValueError as exc:
            self._drop_filter(f"reset failed: {exc}")
            return
        if self.health is Health.OUTAGE:
            f.force_outage(True)
        self.out.discontinuity()
        self.log.warning("filter_reset", reason=why, reset_counter=self.reset_counter)
        self.text("warning", f"Nav: estimate reset ({why})")

    def _filter_fault(self, exc: Exception) -> None:
        """FilterFault: reset from the latest good fix (NORMAL) or the last finite state (outage)."""
        self.counters["filter_fault"] += 1
        self.log.error("filter_fault", error=str(exc))
        fix = self.last_good_fix if self.health is Health.NORMAL else None
        self._reset_filter(fix, "filter fault")

    def _autopilot_restarted(self, why: str) -> None:
        self.log.warning("autopilot_restarted", reason=why)
        self.text("warning", f"Nav: autopilot restarted ({why}), starting over")
        self._drop_filter(why)
        self.last_imu_us = None
        self.last_att = None
        self.last_baro = None
        self.last_gps_time.clear()
        self.last_good_fix = None
        self.first_good_geo = None
        self.origin = None
        self.detector.restart()
        self.mapper.reset()
        self.source_set.forget()
        self.streams.forget()

    # -------------------------------------------------------------------- health transitions
    def _transition(self, tr: Transition) -> None:
        self.log.info("gnss_health", old=tr.old.value, new=tr.new.value, reason=tr.reason, t_us=tr.t_us)
        if self.notifier is not None:
            self.notifier.status(f"GNSS {tr.new.value}: {tr.reason}")
        f = self.filter
        if tr.old is tr.new:
            self.text("notice", f"Nav: {tr.reason}")
            return
        if tr.new is Health.OUTAGE:
            new_episode = not self.safety.active  # a jammer flips OUTAGE <-> RECOVERING several times a second
            if f is not None:
                f.force_outage(True)
                if self.safety.active and f.initialized:
                    self.safety.outage_again(f.state(), f.config)
                self._safety_start(f)
            self._switch_back_due_us = None
            self.text("warning", f"Nav: GNSS outage: {tr.reason}")
            if f is not None and new_episode and not self.heading_span.calibrated:
                # said, not acted on: the sigma sent is honest either way (the growth bound)
                self.text("warning", "Nav: no turn on GNSS yet: DR uncalibrated")
                self.log.warning("dr_uncalibrated", heading_span_deg=round(self.heading_span.span_deg, 1),
                                 needed_deg=DR_TURN_DEG, t_us=tr.t_us)
            if self.ekf_switching:
                self._ekf_source(int(self.cfg["ekf_source.outage_set"]), "GNSS outage")
        elif tr.new is Health.RECOVERING:
            self._refused_text_us = None
            if f is not None:
                f.force_outage(False)  # fuse the returned GNSS through the gate (converge before switching)
            self.text("notice", f"Nav: GNSS back, checking ({tr.reason})")
        elif tr.new is Health.NORMAL:
            if f is not None:
                f.force_outage(False)
            if tr.old is Health.WAITING:
                self.text("info", "Nav: GNSS ok (first good fix)")
            else:
                self.text("notice", f"Nav: GNSS trusted again ({tr.reason})")
                self._safety_end("GNSS trusted again")
                self._switch_back_due_us = tr.t_us + int(self.cfg["ekf_source.guard_s"] * 1e6)

    # -------------------------------------------------------------------- safety net
    def _safety_start(self, f: NavFilter) -> None:
        """An outage began: the growth bound and the dead reckoning start from the filter's state (an
        episode already running, RECOVERING -> OUTAGE again, goes on)."""
        if not f.initialized or self.safety.active:
            return
        self.safety.start(f.state(), f.config)
        if not self.safety.active:
            return
        self._next_integrity_log_us = 0
        bias = float(self.cfg["faults.estimator_acc_bias_mps2"])
        if bias != 0.0:  # TEST HOOK: corrupt the estimator after the dead reckoning took its snapshot
            f.inject_acc_bias_fault(np.array([bias, 0.0, 0.0]))
            self.log.warning("test_fault_injected", acc_bias_body_x_mps2=bias)
            self.text("warning", f"Nav: TEST FAULT: estimator acc bias {bias:+g} m/s^2 injected")

    def _safety_end(self, why: str) -> None:
        if not self.safety.active:
            return
        resumed = self.safety.end()
        self.log.info("safety_episode_end", reason=why, resumed=resumed)
        if resumed:
            # the autopilot last heard an estimate before the silence, somewhere else: the first one after it
            # is a reset, not a measurement error (reset_counter), however the filter came back to GNSS
            self.out.discontinuity()
            self.text("notice", f"Nav: vouching again ({why})")

    def _stopped_vouching(self, why: str) -> None:
        silent = self.cfg["safety.stop_action"] == "silence"
        self.counters["not_vouching"] += 1
        self.log.error("not_vouching", reason=why, action=self.cfg["safety.stop_action"])
        if silent:
            self.text("critical", f"Nav: not vouching for the estimate ({why}): estimates stopped")
        else:
            self.text("critical", f"Nav: not vouching for the estimate ({why}): covariance at maximum")

    def _integrity_log(self, st: NavState, sent_sigma_m: float) -> None:
        """Once a second of sensor time during an outage: how close the safety net is to its limits."""
        if not self.safety.active or st.t_us < self._next_integrity_log_us:
            return
        self._next_integrity_log_us = st.t_us + 1_000_000
        b, v = self.safety.bound, self.safety.last_verdict
        assert b is not None
        extra: dict[str, object] = {}
        if v is not None:
            extra = {"dr_pos_diff_m": round(v.pos_diff_m, 2), "dr_pos_limit_m": round(v.pos_limit_m, 2),
                     "dr_vel_diff_mps": round(v.vel_diff_mps, 3), "dr_vel_limit_mps": round(v.vel_limit_mps, 3)}
        self.log.info("integrity", t_s=round(b.elapsed_s(st.t_us), 1), sent_sigma_m=round(sent_sigma_m, 2),
                      filter_sigma_m=round(horizontal_sigma(st.pos_cov_ned_m2), 2),
                      vouching=self.safety.vouching, **extra)

    # -------------------------------------------------------------------- EKF source set
    def _ekf_source(self, wanted: int, why: str) -> None:
        if self.ap_sysid is None:
            return
        self.source_set.request(wanted, why, self.host_us)

    def _source_set_command(self, attempt: int, source_set: float) -> Any:
        if self.ap_sysid is None:
            return None
        return self.enc.command_long(self.ap_sysid, self.ap_compid, mav2.MAV_CMD_SET_EKF_SOURCE_SET,
                                     attempt, source_set)

    def _on_command_ack(self, msg: Any) -> None:
        ts, tc = int(getattr(msg, "target_system", 0)), int(getattr(msg, "target_component", 0))
        if (ts, tc) != (0, 0) and (ts != self.enc.sysid or tc != self.enc.compid):
            return  # someone else's command
        if msg.command in (mav2.MAV_CMD_SET_MESSAGE_INTERVAL, mav2.MAV_CMD_REQUEST_MESSAGE):
            if msg.result != mav2.MAV_RESULT_ACCEPTED:
                self.reject("command_refused", command=int(msg.command), result=int(msg.result))
            return
        if msg.command == mav2.MAV_CMD_SET_EKF_SOURCE_SET:
            self.source_set.on_ack(msg)

    # -------------------------------------------------------------------- outputs
    def _watchdog(self, host_us: int) -> None:
        """WATCHDOG=1 from the estimation path (each IMU sample taken) or, while no IMU flows and no input
        waits unconsumed, from the ticker: the rule is in companion/notify.py's docstring."""
        if self.notifier is not None and host_us - self._last_watchdog_us >= self.notifier.watchdog_period_us:
            self._last_watchdog_us = host_us
            self.notifier.watchdog()

    def _maybe_emit(self, t_us: int, host_us: int) -> None:
        if self._next_emit_us is None or t_us < self._next_emit_us or not self.imu_alive:
            return
        period_us = int(1e6 / float(self.cfg["output.rate_hz"]))
        self._next_emit_us += period_us
        if self._next_emit_us <= t_us:
            self._next_emit_us = t_us + period_us
        f = self.filter
        assert f is not None
        st = f.state()
        if not state_is_finite(st):
            self.reject("nonfinite_estimate")
            self._filter_fault(FilterFault("state", "non-finite state"))
            return
        judged = self.safety.assess(st)
        if judged.stopped_now:
            self._stopped_vouching(judged.stopped_now)
        self._integrity_log(st, judged.pos_sigma_m)
        if not judged.vouch and self.cfg["safety.stop_action"] == "silence":
            self.out.withhold(st)  # diagnostics go on; the autopilot is told nothing
            return
        if self.health is Health.NORMAL:
            self.heading_span.update(float(euler_zyx_from_quat(st.q_ned_from_body_wxyz)[2]))
        if self._px4_held_beside_gnss():
            self.out.withhold(st)
            return
        quality = 100 if self.health is Health.NORMAL else (50 if judged.vouch else 1)
        sent = self.safety.inflated(st, judged) if self.safety.active else st
        self.out.send(st, sent, autopilot="px4" if self.ap_kind == "px4" else "ardupilot", quality=quality)

    @property
    def reset_counter(self) -> int:
        return self.out.reset_counter

    @property
    def last_state(self) -> NavState | None:
        """The last estimate made (sent or withheld)."""
        return self.out.last_state

    @property
    def estimates_sent(self) -> int:
        return self.out.estimates_sent

    def mode(self) -> CoreMode:
        """The facts of the systemd mode line (companion.notify.mode_text)."""
        det = self.detector
        t_us = self.last_imu_us or 0
        f = self.filter
        return CoreMode(
            autopilot_heard=self.ap_heard_host_us is not None, imu_samples=self.imu_count,
            imu_alive=self.imu_alive, estimator_running=f is not None and f.initialized,
            origin_known=self.origin is not None, good_fix_seen=self.first_good_geo is not None,
            health=det.state.value,
            health_held_s=0 if det.since_us is None else max(0, int((t_us - det.since_us) / 1e6)),
        )  # fmt: skip

    def _px4_held_beside_gnss(self) -> bool:
        """On a PX4, send nothing outside a GNSS outage (``output.px4_beside_gnss`` false; from the
        GNSS's return on, too: EKF2 takes it back on its own checks). EKF2 fuses external
        vision beside GNSS only relative to it: a position-bias estimator learns the difference between our
        estimate and EKF2's own position and EKF2 fuses ours less that bias (PX4's ev_pos_control.cpp), so
        EKF2's own transients come back to it. Flown: EKF2 0.39-1.55 m RMS fusing us beside GNSS against
        0.14-0.24 m alone (docs/accuracy.md). Once GNSS is lost, EKF2 starts fusing ours directly, reset
        onto it (flown: px4-loss30, docs/accuracy.md)."""
        held = (self.ap_kind == "px4" and self.health is not Health.OUTAGE
                and not bool(self.cfg["output.px4_beside_gnss"]))
        if held != self._held_beside_gnss:
            self._held_beside_gnss = held
            self.log.info("px4_estimates_held" if held else "px4_estimates_resumed",
                          reason="no GNSS outage: EKF2 fuses external vision only relative to GNSS" if held
                          else f"health {self.health.name}")
        if held:
            self.counters["px4_held_beside_gnss"] += 1
        return held

    # -------------------------------------------------------------------- periodic (host time)
    def tick(self, host_us: int) -> None:
        self.host_us = max(self.host_us, host_us)
        if host_us >= self._next_hb_us and self.ap_sysid is not None:
            self._next_hb_us = host_us + int(1e6 / float(self.cfg["mavlink.heartbeat_hz"]))
            self.emit("all", self.enc.heartbeat(self.mav_state))
        if self.imu_alive and self.last_imu_host_us is not None and (
            host_us - self.last_imu_host_us > int(self.cfg["inputs.imu_timeout_s"] * 1e6)
        ):
            self.imu_alive = False
            self.counters["imu_stream_stopped"] += 1
            self.text("warning", "Nav: IMU stream stopped, estimates stopped")
            self._request_streams(host_us, force=True)
        if not self.imu_alive and not self.input_stalled(host_us):
            self._watchdog(host_us)
        self.source_set.retry(host_us)
        if self.ap_sysid is not None:
            self._request_streams(host_us)
            if self.origin is None and (self._origin_req_host_us is None or host_us - self._origin_req_host_us > 2e6):
                self._request_origin(host_us)
        hz = float(self.cfg["mavlink.diagnostics_hz"])
        if hz > 0 and host_us >= self._next_diag_us:
            self._next_diag_us = host_us + int(1e6 / hz)
            self._diagnostics()
        if (self.direct_imu or self.direct_gps) and self.ap_sysid is not None:
            self.timesync.maybe_request(host_us)  # the host clock mapped onto the autopilot's (direct sensors)
        if host_us >= self._next_stats_us:
            if self._next_stats_us:
                est: dict[str, object] = {}
                st = self.last_state
                if st is not None:  # what the filter believes of its sensors (post-flight reading)
                    ab = st.acc_bias_body_mps2 + (0.0 if self.fcfg.accel_scale else st.acc_awnb_body_mps2)
                    est = {"acc_bias_mps2": [round(float(v), 4) for v in ab],
                           "gyro_bias_dps": [round(math.degrees(float(v)), 4) for v in st.gyro_bias_body_radps],
                           "att_offset_deg": [round(math.degrees(float(v)), 3) for v in st.att_offset_body_rad]}
                nis = {f"nis_median_{ch}": round(v, 2) for ch, v in self.nis_medians(last=NIS_DIAG_WINDOW).items()
                       if math.isfinite(v)}
                if bool(self.cfg["filter.adaptive_noise"]):
                    est["acc_noise_factor"] = round(self.acc_noise.density_factor, 2)
                est["heading_span_deg"] = round(self.heading_span.span_deg, 1)
                if bool(self.cfg["filter.imu_noise_meter"]):
                    est["imu_noise_factors"] = [round(v, 2) for v in self._imu_noise_factors]
                f = self.filter
                if f is not None and math.isfinite(f.baro_bias_m):
                    est["baro_bias_m"] = round(f.baro_bias_m, 2)
                self.log.info("stats", estimates=self.estimates_sent, health=self.health.value,
                              reset_counter=self.reset_counter, **est, **nis, **dict(self.counters))
            self._next_stats_us = host_us + 10_000_000

    def _diagnostics(self) -> None:
        st = self.last_state
        t_ms = (st.t_us if st is not None else (self.last_imu_us or 0)) // 1000
        sigma = math.sqrt(max(0.0, float(np.trace(st.pos_cov_ned_m2)))) if st is not None else math.nan
        med = self.nis_medians(last=NIS_DIAG_WINDOW)
        for name, value in (("MODE", MODE_VALUE[self.health]), ("POS_SIGMA", sigma), ("NIS", self.last_nis),
                            ("NIS_VEL", med["gnss_vel"]), ("NIS_POS", med["gnss_pos"]),
                            ("NIS_BARO", med["baro"]), ("RESETS", float(self.reset_counter))):
            self.emit("all", self.enc.named_value_float(t_ms, name, value))

    def _imu_preference(self) -> tuple[str, ...]:
        """IMU messages in order of preference (``inputs.imu_message = "auto"``). PX4's HIGHRES_IMU is its IMU
        minus EKF2's own bias estimates, which our estimate shapes: integrating it closes a loop through EKF2
        (matched to a thousandth on every PX4 SIH flight; the worst flights used it), so on PX4 the raw
        SCALED_IMU comes first. ArduPilot's HIGHRES_IMU is its calibrated IMU, not corrected by EKF3."""
        if self.ap_kind == "px4":
            return PX4_IMU_TYPES
        return IMU_TYPES

    def _request_streams(self, host_us: int, force: bool = False) -> None:
        if not self.cfg["inputs.request_streams"] or self.ap_sysid is None:
            return
        pref = self._imu_preference()
        # "auto": any IMU message flowing will do, except on PX4, whose default HIGHRES_IMU stream must not
        # stand in for the raw SCALED_IMU (Core._imu_preference)
        family: tuple[str, ...] = (pref[0],) if self.ap_kind == "px4" else IMU_TYPES
        wanted = self.streams.wanted(imu_preference=pref, imu_family=family, direct_imu=self.direct_imu,
                                     direct_gps=self.direct_gps)
        self.streams.request(host_us, (self.ap_sysid, self.ap_compid), wanted, force=force)

    # -------------------------------------------------------------------- TIMESYNC, params, commands to us
    def expect_timesync_answer(self, ts1: int) -> None:
        """Take a TIMESYNC answer echoing ``ts1`` as answering a request of ours (a re-run of a flight record,
        where the live core's requests are not recorded: sitl.offline.rerun_record)."""
        self.timesync.expect_answer(ts1)

    def _param_safe(self, path: str, value: Value) -> str:
        """"" if the filter would accept the configuration with ``path = value``, else why not."""
        if path.startswith("faults."):
            return "refused: test-only fault injection cannot be set over MAVLink"
        if not (path.startswith("filter.") or path == "outage.dop_threshold"):
            return ""
        trial = Config(self.cfg.as_dict())
        trial.set(path, value, notify=False)
        try:
            NavFilter.validate_config(self._filter_config_for(trial))
        except ValueError as exc:
            return f"refused, the filter would be unsafe: {exc}"
        return ""

    def _on_service_message(self, msg: Any, host_us: int, link: str) -> None:
        if msg.get_type() == "TIMESYNC":
            self.timesync.on_message(msg, host_us, link)
            return
        self.gcs.on_message(msg, link)


def _zero_fix(g: GnssGeodetic) -> bool:
    """A position fix whose coordinates are all zero (a receiver that reports zeros: docs/operations.md)."""
    return g.fix_type >= FixType.FIX_2D and is_zero_fix(g.lat_deg, g.lon_deg, g.alt_m)


# ======================================================================== asyncio service
class DropOldestQueue:
    """A bounded queue: when full the oldest item is dropped and counted."""

    def __init__(self, maxsize: int) -> None:
        self._q: deque[Any] = deque()
        self.maxsize = maxsize
        self.dropped = 0
        self._event = asyncio.Event()

    def put(self, item: Any) -> None:
        if len(self._q) >= self.maxsize:
            self._q.popleft()
            self.dropped += 1
        self._q.append(item)
        self._event.set()

    async def get_batch(self) -> list[Any]:
        while not self._q:
            self._event.clear()
            await self._event.wait()
        items = list(self._q)
        self._q.clear()
        return items

    def oldest(self) -> Any | None:
        """The item that has waited longest (None when empty); it stays queued."""
        return self._q[0] if self._q else None

    def snapshot(self) -> list[Any]:
        """The queued items, oldest first; they stay queued."""
        return list(self._q)

    def __len__(self) -> int:
        return len(self._q)


class _Stop(Exception):
    pass


class Service:
    """The asyncio service: links, routing, recorder, core, signals (see the module docstring)."""

    def __init__(self, cfg: Config, log: Any, *, notifier: Any = None, recorder: Any = None,
                 reset_counter_start: int | None = None) -> None:
        from companion.links import Link

        self.cfg = cfg
        self.log = log
        self.notifier = notifier
        self.recorder = recorder
        self.stop_event = asyncio.Event()
        self.queue = DropOldestQueue(int(cfg["link.queue_size"]))
        start = next_reset_counter(cfg) if reset_counter_start is None else reset_counter_start
        self.core = Core(cfg, log, self._emit, notifier, reset_counter_start=start)
        self.core.input_stalled = self._input_stalled
        self.links: dict[str, Link] = {}
        self._parsers: dict[str, Any] = {}
        for name in ("autopilot", "gcs"):
            url = str(cfg[f"link.{name}"]).strip()
            if not url:
                continue
            self.links[name] = Link(
                url, self._make_rx(name), name=name, log=log,
                reconnect_min_s=float(cfg["link.reconnect_min_s"]), reconnect_max_s=float(cfg["link.reconnect_max_s"]),
            )
            p = mav2.MAVLink(None, srcSystem=0, srcComponent=0)
            p.robust_parsing = True
            self._parsers[name] = p
        from companion.gcsfilter import GcsForward, parse_forward_hz

        # what of the autopilot's traffic the GCS link is sent (issue 17, companion/gcsfilter.py)
        self.gcs_forward = GcsForward(parse_forward_hz(str(cfg["link.gcs_forward_hz"])), self.core.counters)
        self.signing: dict[str, Any] = {}  # link name -> companion.signing.LinkSigning (docs/security.md)
        self._signing_saved: dict[str, Any] = {}  # the state last written per link
        self._setup_security()
        self.sources: list[Any] = []
        self._rx_host_us = 0
        self._stale = False  # estimates held back as too late (output.max_latency_s)
        self.latency_us: deque[int] = deque(maxlen=100_000)
        self.loop_lag = LoopLag()  # how late the ticker wakes: the event loop busy elsewhere (companion/stalls.py)
        self.gc_pauses = GcPauses()
        self.rx_messages = 0
        self.parse_errors = 0

    # -- rx path ---------------------------------------------------------------------------
    def _make_rx(self, name: str) -> Callable[[bytes, int], None]:
        from companion.links import parse_url

        datagram = parse_url(str(self.cfg[f"link.{name}"])).kind in ("udpin", "udpout")

        def rx(data: bytes, host_us: int) -> None:
            parser = self._parsers[name]
            try:
                msgs = parser.parse_buffer(data) or []
            except Exception as exc:
                self.parse_errors += 1
                self.core.reject("parse_error", link=name, detail=str(exc)[:80])
                msgs = []
            if datagram and parser.buf_len() > 0:
                # a MAVLink packet never spans datagrams: an incomplete tail is garbage, and keeping it
                # would swallow the start of the next (good) datagram
                self.core.reject("truncated_datagram", link=name)
                parser.buf = bytearray()
                parser.buf_index = 0
                parser.expected_length = mav2.HEADER_LEN_V1 + 2
            rec = self.recorder
            enc = self.core.enc
            for m in msgs:
                if m.get_type() == "BAD_DATA":
                    self.core.reject("bad_data", link=name)
                    continue
                if m.get_srcComponent() == enc.compid and m.get_srcSystem() == enc.sysid:
                    self.core.counters["own_echo"] += 1  # a router looping our own traffic back
                    continue
                if name in self.signing and not self._admit(name, m):
                    continue  # refused by signing: not recorded, not routed, not acted on
                self.rx_messages += 1
                if rec is not None:
                    rec.write(m.get_msgbuf(), host_us=host_us)
                self._route(name, m, host_us)
                self.queue.put((name, m, host_us))

        return rx

    def _route(self, origin: str, m: Any, host_us: int) -> None:
        """Forward raw between GCS and autopilot (never back to its origin); not what is only for us; to the
        GCS only what ``link.gcs_forward_hz`` lets through (companion.gcsfilter)."""
        other = "gcs" if origin == "autopilot" else "autopilot"
        target = self.links.get(other)
        if target is None:
            return
        if origin == "gcs":
            mine, bcast = self.core.gcs.addressed_to_us(m)
            if mine and not bcast:
                return
            self._send(target, m.get_msgbuf())
            return
        enc = self.core.enc
        buf = self.gcs_forward.frame(m, host_us, (enc.sysid, enc.compid))
        if buf is not None:
            self._send(target, buf)

    def _emit(self, dest: str, msg: Any) -> None:
        mid = msg.get_msgId()
        if self._rx_host_us and mid in ESTIMATE_IDS:
            # input-to-output latency inside the process: from the datagram's arrival to this send
            lat_us = time.monotonic_ns() // 1000 - self._rx_host_us
            limit_us = int(float(self.cfg["output.max_latency_s"]) * 1e6)
            if limit_us > 0 and lat_us > limit_us:
                # measured on ArduPilot SITL with the machine overloaded: estimates 0.6 s late (p99) and EKF3
                # failed safe 15.7 m off; a stale estimate is not sent, the autopilot's own checks then act
                self.core.counters["stale_estimate"] += 1
                if not self._stale:
                    self._stale = True
                    self.log.warning("stale_estimates", latency_ms=round(lat_us / 1000, 1),
                                     limit_ms=round(limit_us / 1000, 1))
                    late_s = lat_us / 1e6
                    self.core.text("warning", f"Nav: estimates {late_s:.2f} s late (computer overloaded), not sent")
                return
            if self._stale:
                self._stale = False
                self.log.info("stale_estimates_end", latency_ms=round(lat_us / 1000, 1))
            if mid == mav2.MAVLINK_MSG_ID_VISION_POSITION_ESTIMATE:
                self.latency_us.append(lat_us)
        names = list(self.links) if dest == "all" else [dest]
        for i, name in enumerate(names):
            buf = self.core.enc.pack(msg, name)  # each link its own sequence (mavio.Encoder.pack)
            if i == 0 and self.recorder is not None:
                self.recorder.write(buf)
            link = self.links.get(name)
            if link is not None:
                self._send(link, buf)

    def _send(self, link: Any, buf: bytes) -> None:
        """Send on one link, signed when the link signs (a frame that cannot be signed goes as it is)."""
        sec = self.signing.get(link.name)
        if sec is not None:
            signed = sec.sign(buf)
            if signed is None:
                sec.unsignable_out += 1
            else:
                buf = signed
        link.send(buf)

    # -- security (docs/security.md) -------------------------------------------------------------
    def _setup_security(self) -> None:
        from companion.config import ConfigError
        from companion.signing import KeyFileError, LinkSigning, key_from_file

        for name, link in self.links.items():
            if link.spec.kind in ("udpin", "tcpin") and link.spec.host in ("0.0.0.0", "::", ""):
                self.log.warning("link_listens_on_all_interfaces", link=name, url=link.url,
                                 hint="bind to one address, e.g. udpin:127.0.0.1:PORT (docs/security.md)")
        for name in ("gcs", "autopilot"):
            path = str(self.cfg[f"security.{name}_signing_key_file"])
            if not path or name not in self.links:
                continue
            try:
                key = key_from_file(path, str(self.cfg["security.signing_key_format"]))
            except KeyFileError as exc:
                raise ConfigError(f"security.{name}_signing_key_file: {exc}") from None
            require = bool(self.cfg[f"security.{name}_require_signing"])
            link_id = int(self.cfg[f"security.{name}_signing_link_id"])
            self.signing[name] = LinkSigning(key, link_id=link_id, require=require)
            del key
            self._restore_signing(name)
            # with signing required a UDP reply address is taken only from a correctly signed datagram, so
            # an unsigned sender cannot divert the traffic to itself
            self.links[name].hold_peer = require
            self.log.info(f"{name}_signing", require=require, link_id=link_id)

    def _signing_state_path(self, name: str) -> Any:
        """``signing-<link>.json`` in ``security.signing_state_folder`` (auto: $STATE_DIRECTORY), or None."""
        import os
        from pathlib import Path

        folder = str(self.cfg["security.signing_state_folder"])
        if folder == "auto":
            folder = os.environ.get("STATE_DIRECTORY", "").split(":")[0]
        return Path(folder) / f"signing-{name}.json" if folder else None

    def _restore_signing(self, name: str) -> None:
        from companion.signing import load_state

        path = self._signing_state_path(name)
        if path is None:
            self.log.warning("signing_state_not_kept", link=name,
                             hint="set security.signing_state_folder: a frame captured in the minute before a "
                                  "restart would be accepted once after it (docs/security.md)")
            return
        try:
            state = load_state(path)
            n = 0 if state is None else self.signing[name].restore(state)
        except ValueError as exc:  # a damaged file costs the replay memory, not the service
            self.core.counters["signing_state_bad"] += 1
            self.log.error("signing_state_bad", link=name, path=str(path), error=str(exc))
            return
        self._signing_saved[name] = self.signing[name].state()
        self.log.info("signing_state_restored", link=name, path=str(path), streams=n, found=state is not None)

    def _save_signing(self) -> None:
        """Write each link's signing state when it changed (every SIGNING_SAVE_INTERVAL_S, and at shutdown)."""
        from companion.signing import save_state

        for name, sec in self.signing.items():
            path = self._signing_state_path(name)
            state = sec.state()
            if path is None or state == self._signing_saved.get(name):
                continue
            try:
                path.parent.mkdir(parents=True, exist_ok=True)
                save_state(path, state)
                self._signing_saved[name] = state
            except OSError as exc:
                self.core.counters["signing_state_write_failed"] += 1
                self.log.error("signing_state_write_failed", link=name, path=str(path), error=str(exc))

    def _admit(self, name: str, m: Any) -> bool:
        """Whether a message received on a signing link is accepted; refusals are counted."""
        from companion.signing import UNSIGNED_HARMLESS

        sec = self.signing[name]
        verdict = sec.check(bytes(m.get_msgbuf()))
        kind = m.get_type()
        core = self.core
        if verdict == "signed":
            link = self.links[name]
            if link.hold_peer and link.rx_addr is not None:
                link.peer = link.rx_addr
            return True
        if verdict == "unsigned" and sec.admits_unsigned(kind):
            core.counters[f"{name}_unsigned_accepted"] += 1
            return True
        if verdict == "unsigned" and kind in UNSIGNED_HARMLESS:
            core.counters[f"{name}_unsigned_ignored"] += 1
            return False
        reason = f"{name}_{verdict}_rejected"
        core.reject(reason, link=name, message=kind, sysid=m.get_srcSystem())
        n = core.counters[reason]
        if n == 1 or math.log10(n).is_integer():
            what = {"unsigned": "unsigned", "bad_signature": "wrongly signed", "replay": "replayed"}[verdict]
            core.text("warning", f"Nav: {what} {kind} from sysid {m.get_srcSystem()} rejected")
        return False

    # -- tasks -----------------------------------------------------------------------------
    async def _process(self) -> None:
        core = self.core
        while True:
            batch = await self.queue.get_batch()
            for name, m, host_us in batch:
                if name == DIRECT:  # a direct serial sensor's sample: the same queue, order and stall check
                    # latency (and output.max_latency_s) counts from when the driver stamped its arrival
                    stamped = getattr(m, "t_us", None)
                    self._rx_host_us = int(stamped) if isinstance(stamped, int) and 0 < stamped <= host_us \
                        else host_us  # fmt: skip
                    try:
                        core.on_direct_sample(m, host_us)
                    except Exception as exc:
                        core.counters["handler_error"] += 1
                        self.log.exception("direct_sample_error", error=str(exc))
                    continue
                self._rx_host_us = host_us
                try:
                    core.on_message(m, host_us, name)
                except Exception as exc:
                    core.counters["handler_error"] += 1
                    self.log.exception("handler_error", message=m.get_type(), error=str(exc))

    def _input_stalled(self, host_us: int) -> bool:
        """The oldest queued input has waited over notify.STALL_US: the estimation path is not consuming."""
        from companion.notify import STALL_US

        oldest = self.queue.oldest()
        return oldest is not None and host_us - int(oldest[2]) > STALL_US

    async def _ticker(self) -> None:
        started_s = time.monotonic()
        next_save_s = started_s + SIGNING_SAVE_INTERVAL_S
        while True:
            self.core.tick(time.monotonic_ns() // 1000)
            if self.notifier is not None:  # READY=1 once the links are open, then STATUS= on mode changes
                self.notifier.on_service_tick(self, started_s, time.monotonic())
            if self.signing and time.monotonic() >= next_save_s:
                next_save_s += SIGNING_SAVE_INTERVAL_S
                self._save_signing()
            asleep_s = time.monotonic()
            await asyncio.sleep(TICK_S)
            self.loop_lag.add(time.monotonic() - asleep_s - TICK_S)

    async def _flusher(self) -> None:
        while True:
            await asyncio.sleep(0.5)
            if self.recorder is not None:
                self.recorder.flush()

    async def _waiter(self) -> None:
        await self.stop_event.wait()
        raise _Stop

    async def _source(self, src: Any) -> None:
        await src.run()

    def _open_sources(self) -> None:
        specs = [s for s in (self.cfg["inputs.imu"], self.cfg["inputs.gps"]) if s != "mavlink"]
        if not specs:
            return
        import importlib

        try:
            mod = importlib.import_module("companion.drivers.sources")
        except ImportError as exc:
            raise RuntimeError(
                f"direct sensor sources ({', '.join(specs)}) need companion.drivers.sources, "
                f"which is not available: {exc}"
            ) from exc

        def on_sample(sample: object) -> None:
            # queued like a MAVLink message: one order of processing, the recorder and the stall check see it;
            # host time is the arrival of the bytes that made it (what a replay of the record reproduces)
            arrival = getattr(sample, "arrival_us", -1)
            self.queue.put((DIRECT, sample, arrival if isinstance(arrival, int) and arrival > 0
                            else time.monotonic_ns() // 1000))

        for spec in dict.fromkeys(specs):
            # the MTi is set up for the configured IMU/attitude rates; inputs.gps_rate_hz is the MAVLink
            # GPS_RAW_INT request, so a NovAtel keeps its own 20 Hz default (override in the spec: ,pos_period_s=)
            src = mod.open_source(
                spec, on_sample=on_sample, log=self.log,
                imu_rate_hz=float(self.cfg["inputs.imu_rate_hz"]),
                attitude_rate_hz=float(self.cfg["inputs.attitude_rate_hz"]),
                baro_rate_hz=float(self.cfg["inputs.baro_rate_hz"]) if self.core.baro_source == "imu" else 0.0,
            )
            src.on_raw = self._raw_tap(SERIAL_DEVICE[src.kind], int(src.baud))
            self.sources.append(src)

    def _raw_tap(self, device: int, baud: int) -> Callable[[bytes, int], None]:
        """What a direct sensor sent, into the flight record as SERIAL_CONTROL (companion/recorder.py)."""
        def tap(chunk: bytes, arrival_us: int) -> None:
            rec = self.recorder
            if rec is None:
                return
            enc = self.core.enc
            for i in range(0, max(len(chunk), 1), 70):  # b"": the port (re)opened, one empty message
                part = chunk[i:i + 70]
                msg = enc.mav.serial_control_encode(device, mav2.SERIAL_CONTROL_FLAG_REPLY, 0, baud, len(part),
                                                    list(part.ljust(70, b"\0")))
                rec.write(enc.pack(msg, "record"), host_us=arrival_us)
        return tap

    async def run(self) -> int:
        """Run until SIGINT/SIGTERM or :meth:`stop`; returns the exit code (0)."""
        loop = asyncio.get_running_loop()
        self._open_sources()
        # everything allocated so far lives as long as the process: keep it out of the collector's
        # full passes, which otherwise stall the estimation path for milliseconds
        gc.collect()
        gc.freeze()
        installed = []
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                loop.add_signal_handler(sig, self.stop)
                installed.append(sig)
            except (NotImplementedError, RuntimeError, ValueError):
                pass
        self.log.info("service_start", autopilot=self.cfg["link.autopilot"], gcs=self.cfg["link.gcs"] or None,
                      imu=self.cfg["inputs.imu"], gps=self.cfg["inputs.gps"])
        from companion.config import KEYS

        # what this flight ran with, where it differs from the defaults (paths only: no key material is in Config)
        self.log.info("config_not_default", **{path: value for path, value in self.cfg.as_dict().items()
                                               if path in KEYS and value != KEYS[path].default})
        self.gc_pauses.start()
        try:
            async with asyncio.TaskGroup() as tg:
                for link in self.links.values():
                    tg.create_task(link.run(), name=f"link-{link.name}")
                tg.create_task(self._process(), name="process")
                tg.create_task(self._ticker(), name="ticker")
                tg.create_task(self._flusher(), name="recorder-flush")
                for src in self.sources:
                    tg.create_task(self._source(src), name="source")
                tg.create_task(self._waiter(), name="stop")
        except* _Stop:
            pass
        finally:
            for sig in installed:
                loop.remove_signal_handler(sig)
            if self.notifier is not None:
                self.notifier.stopping()
            if self.signing:
                self._save_signing()
            if self.recorder is not None:
                self.recorder.close()
            lat = sorted(self.latency_us)
            pct = {} if not lat else {"latency_p50_us": lat[len(lat) // 2],
                                      "latency_p99_us": lat[min(len(lat) - 1, int(0.99 * len(lat)))],
                                      "latency_max_us": lat[-1]}
            self.gc_pauses.stop()
            self.log.info("service_stop", estimates=self.core.estimates_sent, rx_messages=self.rx_messages,
                          dropped=self.queue.dropped, **pct, **self.loop_lag.figures(), **self.gc_pauses.figures(),
                          **dict(self.core.counters))
        return 0

    def stop(self) -> None:
        self.stop_event.set()


# How often the signing state is written (with an fsync): often enough that an unclean stop loses little of
# the replay memory, rarely enough for a flash disk (8 640 writes a day)
SIGNING_SAVE_INTERVAL_S = 10.0


def next_reset_counter(cfg: Config) -> int:
    """The reset_counter this start begins with: one more than the last start's (kept next to the flight
    record), or random when there is no writable record folder. Never the same as the previous run's."""
    import os
    from pathlib import Path

    if cfg["recorder.enabled"]:
        path = Path(cfg["recorder.folder"]) / ".reset_counter"
        try:
            last = int(path.read_text().strip() or "0") if path.exists() else int.from_bytes(os.urandom(1), "big")
            value = (last + 1) % 256
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(f"{value}\n")
            return value
        except (OSError, ValueError):
            pass
    return int.from_bytes(os.urandom(1), "big")


def local_port(service: Service, name: str = "autopilot") -> int | None:
    link = service.links.get(name)
    return None if link is None else link.local_port


async def wait_until(pred: Callable[[], bool], timeout_s: float) -> bool:
    """Poll ``pred`` on the event loop (tests and tools)."""
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            return False
        await asyncio.sleep(0.005)
    return True


__all__ = ["Core", "DropOldestQueue", "Service", "filter_config_from", "wait_until"]

