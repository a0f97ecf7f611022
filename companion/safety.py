"""The safety net: never keep the autopilot confident on an estimate the service cannot vouch for.

Pure logic (no I/O, no clock), driven by :class:`companion.service.Core` with sensor time. One
*episode* runs from the start of a GNSS outage until the estimate is anchored to GNSS again (a
returned fix passes the gate, or the position is reset onto one). During an episode:

- the covariance sent grows at least as fast as the error can: the horizontal position and velocity
  variances are raised to :class:`estimator.integrity.GrowthBound` (``safety.acc_residual_mps2``),
  never below the filter's own;
- the service stops vouching (``safety.stop_action``: no estimates, or the largest covariance) when the
  outage lasts longer than ``safety.max_outage_s``, when the bound exceeds ``safety.max_sigma_m``, or
  when the filter disagrees with an independent dead reckoning of the same IMU samples
  (:class:`estimator.integrity.IntegrityMonitor`, ``safety.dr_*``);
- at GNSS return, a fix the chi-square gate refuses is still believable if the estimate could be that
  far off (:meth:`SafetyNet.fix_believable`, ``safety.return_n_sigma`` times the bound): the service
  then resets onto it at once instead of waiting ``outage.jump_after_s``. A jump with no outage
  before it (spoofing) is far outside a bound that has only just started growing, and is refused.

Once it has stopped vouching it stays stopped for the rest of the episode; the next anchoring to GNSS
ends the episode and estimates resume.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from estimator.filter import FilterConfig
from estimator.geodesy import EARTH_RATE_RADPS, gravity_mps2
from estimator.integrity import (
    STANDARD_GRAVITY_MPS2,
    DeadReckoner,
    GrowthBound,
    IntegrityMonitor,
    MonitorLimits,
    Verdict,
    horizontal_sigma,
)
from estimator.types import FloatArray, ImuSample, NavState

# EKF3's AP_VisualOdom clamps the position error it is told to [VISO_POS_M_NSE, 100] m: a larger
# sigma cannot be conveyed, so the largest covariance the service sends is this one
AUTOPILOT_MAX_POS_SIGMA_M = 100.0
NOT_VOUCHED_VEL_SIGMA_MPS = 10.0  # per axis, with safety.stop_action = "inflate"


@dataclass(frozen=True, slots=True)
class SafetyConfig:
    enabled: bool = True
    acc_residual_mps2: float = 0.04
    max_outage_s: float = 120.0
    max_sigma_m: float = 30.0  # config.py says why
    stop_action: str = "silence"  # "silence" (no estimates) or "inflate" (largest covariance)
    return_n_sigma: float = 3.0
    monitor: bool = True
    dr_attitude: str = "filter"  # "filter": rotate with the filter's attitude; "gyro": integrate the gyros
    limits: MonitorLimits = field(default_factory=MonitorLimits)
    fault_acc_bias_mps2: float = 0.0  # TEST ONLY (faults.estimator_acc_bias_mps2)
    # the sigma limit also on the filter's own sigma, not the bound alone: for an autopilot that does not act on
    # the covariance it is told (PX4's EKF2 fuses each estimate as independent: 70-127 m sent, its own eph
    # 6-8 m, no failsafe, 110-380 m off on the SIH flights), so what we cannot vouch for must not be sent
    stop_on_sent_sigma: bool = False
    # stop vouching as soon as an outage starts (safety.px4_outage = "stop" on a PX4: EKF2 then fails safe as alone)
    stop_at_outage_start: bool = False


@dataclass(frozen=True, slots=True)
class Assessment:
    vouch: bool
    stopped_now: str  # non-empty on the call that stopped vouching: why
    pos_sigma_m: float  # the horizontal 1-sigma to send (bound or filter, whichever is larger)
    vel_sigma_mps: float


def _gravity(fcfg: FilterConfig) -> float:
    if math.isfinite(fcfg.gravity_mps2):
        return float(fcfg.gravity_mps2)
    if math.isfinite(fcfg.origin_lat_rad):
        return gravity_mps2(fcfg.origin_lat_rad)
    return STANDARD_GRAVITY_MPS2


class SafetyNet:
    def __init__(self, cfg: SafetyConfig) -> None:
        self.cfg = cfg
        self.bound: GrowthBound | None = None
        self.monitor: IntegrityMonitor | None = None
        self.vouching = True
        self.reason = ""
        self.last_verdict: Verdict | None = None
        self.episodes = 0
        self.stops = 0
        self.gnss_back = False  # a GNSS fix has been fused since the last onset of this episode (fix_fused)

    @property
    def active(self) -> bool:
        return self.bound is not None

    def start(self, st: NavState, fcfg: FilterConfig) -> None:
        """An outage began at ``st.t_us`` (the filter's latest state): the bound and the dead reckoning
        start from it. Does nothing when an episode is already running (RECOVERING -> OUTAGE again)."""
        if self.bound is not None or not self.cfg.enabled:
            return
        self.episodes += 1
        self.gnss_back = False
        self.bound = GrowthBound(st.t_us, horizontal_sigma(st.pos_cov_ned_m2), horizontal_sigma(st.vel_cov_ned_m2ps2),
                                 self.cfg.acc_residual_mps2)
        self.vouching = True
        self.reason = ""
        self.last_verdict = None
        self._start_monitor(st, fcfg)

    def outage_again(self, st: NavState, fcfg: FilterConfig) -> None:
        """GNSS was lost again within the episode (RECOVERING -> OUTAGE): the bound goes on from the first
        onset; if fixes had been fused since, the dead-reckoning comparison starts again from ``st``."""
        if self.bound is None or not self.gnss_back:
            return
        self.gnss_back = False
        self._start_monitor(st, fcfg)

    def _start_monitor(self, st: NavState, fcfg: FilterConfig) -> None:
        if not self.cfg.monitor:
            self.monitor = None
            return
        if fcfg.accel_scale:
            bias, scale = st.acc_bias_body_mps2, 1.0 + st.acc_awnb_body_mps2
        elif fcfg.awnb:
            bias, scale = st.acc_bias_body_mps2 + st.acc_awnb_body_mps2, np.ones(3)
        else:
            bias, scale = st.acc_bias_body_mps2, np.ones(3)
        w_ie = None
        if fcfg.earth_rate and math.isfinite(fcfg.origin_lat_rad):
            lat = fcfg.origin_lat_rad
            w_ie = np.array([EARTH_RATE_RADPS * math.cos(lat), 0.0, -EARTH_RATE_RADPS * math.sin(lat)])
        g = _gravity(fcfg)
        dr = DeadReckoner(st.t_us, st.pos_ned_m, st.vel_ned_mps, st.q_ned_from_body_wxyz, bias,
                          st.gyro_bias_body_radps, acc_scale_body=scale, gravity_mps2=g, earth_rate_ned_radps=w_ie,
                          max_dt_s=fcfg.max_dt_s)
        self.monitor = IntegrityMonitor(dr, dataclasses.replace(self.cfg.limits, gravity_mps2=g))

    def fix_fused(self) -> None:
        """A fix of the returned GNSS was fused in this episode. The dead-reckoning comparison ends: GNSS
        moves the estimate now, which the monitor would read as a fault. The episode itself goes on until
        GNSS is trusted again (``end``): a filter whose velocity drifted takes one fix into its position, its
        covariance collapses, and its own gate then refuses every fix after it as ever further off; while the
        episode lasts such a fix is judged against the bound (``fix_believable``) and the estimate is reset
        onto it (seen on log171 after a 15 s outage, docs/operations.md)."""
        self.monitor = None
        self.gnss_back = True

    def end(self) -> bool:
        """The estimate is anchored to GNSS again. True if the service had stopped vouching (resumes now)."""
        was_stopped = self.bound is not None and not self.vouching
        self.gnss_back = False
        self.bound = None
        self.monitor = None
        self.vouching = True
        self.reason = ""
        return was_stopped

    def on_imu(self, s: ImuSample, filter_q_ned_from_body_wxyz: FloatArray | None = None) -> None:
        """One IMU sample (after the filter predicted with it); the filter's attitude is used when
        ``dr_attitude = "filter"``."""
        if self.monitor is not None and self.vouching:
            self.monitor.on_imu(s, filter_q_ned_from_body_wxyz if self.cfg.dr_attitude == "filter" else None)

    def assess(self, st: NavState) -> Assessment:
        """Vouch for ``st``? And with which horizontal sigmas (the covariance the autopilot is told)."""
        p_f = horizontal_sigma(st.pos_cov_ned_m2)
        v_f = horizontal_sigma(st.vel_cov_ned_m2ps2)
        b = self.bound
        if b is None:
            return Assessment(True, "", p_f, v_f)
        ps, vs = b.pos_sigma_m(st.t_us, p_f), b.vel_sigma_mps(st.t_us, v_f)
        if not self.vouching or self.gnss_back:
            # GNSS is being fused again: the checks of a dead reckoning no longer apply (the bound's sigma
            # is still sent until the episode ends)
            return Assessment(self.vouching, "", ps, vs)
        why = ""
        t_s = b.elapsed_s(st.t_us)
        if self.cfg.stop_at_outage_start:
            why = "the autopilot (PX4) is not kept safe through an outage by our estimate (safety.px4_outage)"
        elif t_s > self.cfg.max_outage_s:
            why = f"outage {t_s:.0f} s longer than {self.cfg.max_outage_s:g} s"
        elif (bound_m := b.pos_sigma_m(st.t_us)) > self.cfg.max_sigma_m:
            # the bound itself, not floored by the filter's own sigma: for an autopilot IMU the filter's P is
            # knowingly pessimistic (its gyro bias random walk is raised to follow a drifting bias; 100 m after
            # 30 s on the SITL flights whose error was 1-10 m), and would stop a nominal outage for nothing
            why = f"error bound {bound_m:.0f} m above {self.cfg.max_sigma_m:g} m"
        elif self.cfg.stop_on_sent_sigma and ps > self.cfg.max_sigma_m:
            why = f"sigma {ps:.0f} m above {self.cfg.max_sigma_m:g} m (an autopilot that does not act on it)"
        elif self.monitor is not None:
            v = self.monitor.check(st.t_us, st.pos_ned_m, st.vel_ned_mps)
            self.last_verdict = v
            if not v.ok:
                why = v.why()
        if why:
            self.vouching = False
            self.reason = why
            self.stops += 1
            return Assessment(False, why, ps, vs)
        return Assessment(True, "", ps, vs)

    def fix_believable(self, st: NavState, fix_pos_ned_m: FloatArray, fix_sigma_h_m: float) -> tuple[bool, str]:
        """At GNSS return: could the estimate be as far off as this fix says? (then reset onto it)

        Not vouching any more: nothing to hold the fix against, so it is taken. No episode (the estimate was
        anchored to GNSS since, or never lost it): only the filter's own gate decides, so False here."""
        b = self.bound
        off = float(np.hypot(*(np.asarray(fix_pos_ned_m, dtype=float)[:2] - st.pos_ned_m[:2])))
        if b is None:
            return False, f"{off:.1f} m off an estimate anchored to GNSS"
        if not self.vouching:
            return True, f"{off:.1f} m off, estimate not vouched for"
        s = b.pos_sigma_m(st.t_us, horizontal_sigma(st.pos_cov_ned_m2))
        lim = self.cfg.return_n_sigma * math.hypot(s, max(fix_sigma_h_m, 0.0))
        if off <= lim:
            return True, f"{off:.1f} m off, within {lim:.1f} m the dead reckoning allows"
        return False, f"{off:.1f} m off, beyond {lim:.1f} m the dead reckoning allows"

    def inflated(self, st: NavState, a: Assessment) -> NavState:
        """``st`` with its horizontal position/velocity variances raised to the assessment's sigmas (the
        2x2 blocks scaled, so their shape is kept), capped by what the autopilot can be told."""
        if a.vouch:
            pos = _raise_h(st.pos_cov_ned_m2, min(a.pos_sigma_m, AUTOPILOT_MAX_POS_SIGMA_M))
            vel = _raise_h(st.vel_cov_ned_m2ps2, a.vel_sigma_mps)
        else:  # the largest the autopilot can be told, on each horizontal axis
            pos = _raise_h(st.pos_cov_ned_m2, math.sqrt(2.0) * AUTOPILOT_MAX_POS_SIGMA_M)
            vel = _raise_h(st.vel_cov_ned_m2ps2, max(a.vel_sigma_mps, math.sqrt(2.0) * NOT_VOUCHED_VEL_SIGMA_MPS))
        return dataclasses.replace(st, pos_cov_ned_m2=pos, vel_cov_ned_m2ps2=vel)


# the heading range flown with GNSS good that makes the tilt / accelerometer-bias split observable: below it
# the dead reckoning is uncalibrated (docs/operations.md, "Before you need the dead reckoning: fly a turn")
DR_TURN_DEG = 45.0


class HeadingSpan:
    """The range of headings the vehicle has flown through while GNSS was good, since the filter started.

    Until the vehicle turns, a tilt error and a horizontal accelerometer bias look the same to the filter;
    a turn during an outage then exposes the mix (5.5-6.6 m RMS over a 30 s loss on ArduPilot's firmware
    after one straight transit, 0.7-1.1 m after three 90 degree turns: docs/accuracy.md). Pure: fed headings."""

    __slots__ = ("_hi", "_last", "_lo", "_unwrapped")

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self._last: float | None = None
        self._unwrapped = 0.0
        self._lo = self._hi = 0.0

    def update(self, yaw_rad: float) -> None:
        if not math.isfinite(yaw_rad):
            return
        if self._last is None:
            self._unwrapped = self._lo = self._hi = 0.0
        else:
            step = (yaw_rad - self._last + math.pi) % (2.0 * math.pi) - math.pi
            self._unwrapped += step
            self._lo, self._hi = min(self._lo, self._unwrapped), max(self._hi, self._unwrapped)
        self._last = yaw_rad

    @property
    def span_deg(self) -> float:
        return math.degrees(self._hi - self._lo)

    @property
    def calibrated(self) -> bool:
        return self.span_deg >= DR_TURN_DEG


def _raise_h(cov: FloatArray, sigma: float) -> FloatArray:
    """The covariance with its horizontal block raised so that trace(block) = sigma^2 (never lowered)."""
    c: FloatArray = 0.5 * (np.asarray(cov, dtype=float) + np.asarray(cov, dtype=float).T)
    tr = float(c[0, 0] + c[1, 1])
    want = sigma * sigma
    if not math.isfinite(want) or want <= tr:
        return c
    out: FloatArray = c.copy()
    if tr > 1e-12:
        k = want / tr
        out[:2, :2] = c[:2, :2] * k
        out[:2, 2] *= math.sqrt(k)
        out[2, :2] *= math.sqrt(k)
    else:
        out[:2, :2] = np.eye(2) * (want / 2.0)
        out[:2, 2] = 0.0
        out[2, :2] = 0.0
    return out
