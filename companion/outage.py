"""GNSS health: is the receiver's solution usable? A pure state machine fed with sensor times.

States (:class:`Health`):

- ``WAITING``: before the first good fix. At boot the fix type is 0 for several seconds
  (protocols.md section 6.1); the outage logic must not run then, or the source set flips at boot.
- ``NORMAL``: GNSS trusted; fixes are fused through the chi-square gate.
- ``OUTAGE``: GNSS not trusted; entered when any of:
  the DOP norm is at or above the threshold (Lau et al. eq. (25)), the fix type is below 3D,
  too few satellites, a reported accuracy above its threshold, a fix of zeros, no new fix for
  longer than the timeout (sensor time), or ``gate_failures`` consecutive innovation-gate failures.
- ``RECOVERING``: quality figures are good again; fixes are tested against the inertial solution.
  Only after ``recover_s`` of consecutive gated fixes does the state return to ``NORMAL``
  (hysteresis). Fixes are fused through the gate meanwhile, so the estimate converges onto the
  returned GNSS before the autopilot is switched back to it. A fix that fails the gate but is
  *believable* (the caller's statistics say the dead-reckoned estimate could be that far off: the
  safety net's growth bound, companion/safety.py) is the GNSS being right and the inertial solution
  having drifted: the machine asks for a *jump* at once (:attr:`Decision.jump`: re-initialise the
  position on the fix and increment reset_counter) and stays in ``RECOVERING`` so the new solution
  must still prove itself. Fixes that are neither gated nor believable are refused (a spoofing jump
  right after the outage began); only if they keep coming for ``jump_after_s`` are they taken anyway
  (the fallback, e.g. with the safety net off).

The machine never reads a clock; ``t_us`` comes from the fixes and the IMU samples.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

from estimator.types import FixType, GnssFix


class Health(enum.Enum):
    WAITING = "waiting"
    NORMAL = "normal"
    OUTAGE = "outage"
    RECOVERING = "recovering"


@dataclass(frozen=True, slots=True)
class OutageConfig:
    dop_threshold: float = 5.0
    min_fix_type: int = 3
    min_satellites: int = 4
    max_h_acc_m: float = 10.0
    max_v_acc_m: float = 20.0
    max_vel_acc_mps: float = 3.0
    gps_timeout_s: float = 1.0
    gate_failures: int = 5
    recover_s: float = 5.0
    jump_after_s: float = 30.0


def quality_failures(fix: GnssFix, cfg: OutageConfig) -> list[str]:
    """Why a fix cannot be trusted from its own quality figures (empty list = acceptable)."""
    out: list[str] = []
    if int(fix.fix_type) < cfg.min_fix_type:
        out.append(f"fix type {FixType(int(fix.fix_type)).name} below {FixType(cfg.min_fix_type).name}")
    if fix.pos_ned_m is None or not all(math.isfinite(float(x)) for x in fix.pos_ned_m):
        out.append("no position")
    dop = fix.dop_norm
    if math.isfinite(dop) and dop >= cfg.dop_threshold:  # Lau et al. eq. (25): norm(sigma_gps) >= threshold
        out.append(f"DOP norm {dop:.2f} >= {cfg.dop_threshold:g}")
    if 0 <= fix.num_sats < cfg.min_satellites:
        out.append(f"{fix.num_sats} satellites < {cfg.min_satellites}")
    if math.isfinite(fix.h_acc_m) and fix.h_acc_m > cfg.max_h_acc_m:
        out.append(f"h_acc {fix.h_acc_m:.1f} m > {cfg.max_h_acc_m:g} m")
    if math.isfinite(fix.v_acc_m) and fix.v_acc_m > cfg.max_v_acc_m:
        out.append(f"v_acc {fix.v_acc_m:.1f} m > {cfg.max_v_acc_m:g} m")
    if math.isfinite(fix.vel_acc_mps) and fix.vel_acc_mps > cfg.max_vel_acc_mps:
        out.append(f"vel_acc {fix.vel_acc_mps:.2f} m/s > {cfg.max_vel_acc_mps:g} m/s")
    return out


def is_zero_fix(lat_deg: float, lon_deg: float, alt_m: float) -> bool:
    """A receiver with no solution sometimes reports latitude = longitude = 0 (and altitude 0)."""
    return abs(lat_deg) < 1e-7 and abs(lon_deg) < 1e-7


@dataclass(frozen=True, slots=True)
class Transition:
    t_us: int
    old: Health
    new: Health
    reason: str


@dataclass(slots=True)
class Decision:
    """What the service must do with one fix."""

    fuse: bool  # fuse it through the gate, then report the outcome with :meth:`OutageDetector.gate_result`
    jump: bool = False  # re-initialise the position on this fix, increment reset_counter
    transitions: list[Transition] = field(default_factory=list)


class OutageDetector:
    """The GNSS health state machine (see the module docstring); one instance per GNSS source."""

    def __init__(self, cfg: OutageConfig | None = None) -> None:
        self.cfg = cfg or OutageConfig()
        self.state = Health.WAITING
        self.last_fix_us: int | None = None
        self.since_us: int | None = None  # when the current state was entered
        self._gate_fail_streak = 0
        self._good_since_us: int | None = None  # RECOVERING: start of the current run of gated fixes
        self._bad_gate_since_us: int | None = None  # RECOVERING: start of the current run of gate failures
        self.history: list[Transition] = []

    # -- inputs ----------------------------------------------------------------------------
    def on_fix(self, fix: GnssFix, failures: list[str] | None = None) -> Decision:
        """A new (de-duplicated) fix. ``failures`` defaults to :func:`quality_failures`."""
        t = fix.t_us
        fails = quality_failures(fix, self.cfg) if failures is None else failures
        self.last_fix_us = t if self.last_fix_us is None else max(self.last_fix_us, t)
        d = Decision(fuse=False)
        if self.state is Health.WAITING:
            if not fails:
                self._go(t, Health.NORMAL, "first good fix", d)
                d.fuse = True
            return d
        if fails:
            if self.state is not Health.OUTAGE:
                self._go(t, Health.OUTAGE, "; ".join(fails), d)
            return d
        if self.state is Health.OUTAGE:
            self._go(t, Health.RECOVERING, "fix quality good again", d)
            self._good_since_us = None
            self._bad_gate_since_us = None
        # NORMAL, and RECOVERING: fused through the gate, so the estimate converges onto the returned
        # GNSS while the autopilot still flies on external navigation; a fix the gate refuses is not taken
        d.fuse = True
        return d

    def gate_result(self, t_us: int, passed: bool, detail: str = "", believable: bool = False,
                    believable_why: str = "") -> Decision:
        """The chi-square gate outcome of the fix at ``t_us`` (after fusing it through the gate).

        ``believable``: a fix the gate refused is consistent with how far the estimate may have drifted
        (only acted on in RECOVERING: a reset onto it at once)."""
        d = Decision(fuse=False)
        if self.state is Health.NORMAL:
            if passed:
                self._gate_fail_streak = 0
            else:
                self._gate_fail_streak += 1
                if self._gate_fail_streak >= self.cfg.gate_failures:
                    why = f"{self._gate_fail_streak} consecutive fixes failed the innovation gate"
                    self._go(t_us, Health.OUTAGE, why + (f" ({detail})" if detail else ""), d)
        elif self.state is Health.RECOVERING:
            if passed:
                self._bad_gate_since_us = None
                if self._good_since_us is None:
                    self._good_since_us = t_us
                if t_us - self._good_since_us >= int(self.cfg.recover_s * 1e6):
                    self._go(t_us, Health.NORMAL, f"GNSS consistent for {self.cfg.recover_s:g} s", d)
            else:
                self._good_since_us = None
                if believable:
                    d.jump = True
                    self._bad_gate_since_us = None
                    self._good_since_us = t_us
                    self._note(t_us, f"GNSS {believable_why}: position reset to it", d)
                    return d
                if self._bad_gate_since_us is None:
                    self._bad_gate_since_us = t_us
                if t_us - self._bad_gate_since_us >= int(self.cfg.jump_after_s * 1e6):
                    d.jump = True
                    self._bad_gate_since_us = None
                    self._good_since_us = t_us
                    self._note(t_us, f"GNSS disagreed for {self.cfg.jump_after_s:g} s: position reset to it", d)
        return d

    def on_time(self, t_us: int) -> list[Transition]:
        """Sensor time advanced (called on IMU samples): the no-GPS timeout."""
        if self.state in (Health.WAITING, Health.OUTAGE) or self.last_fix_us is None:
            return []
        silent_us = t_us - self.last_fix_us
        if silent_us > int(self.cfg.gps_timeout_s * 1e6):
            d = Decision(fuse=False)
            self._go(t_us, Health.OUTAGE, f"no GPS fix for {silent_us / 1e6:.1f} s", d)
            return d.transitions
        return []

    def touch(self, t_us: int) -> None:
        """The sensor clock jumped (an IMU gap, a time-base step): restart the no-GPS timeout from ``t_us``."""
        if self.last_fix_us is not None:
            self.last_fix_us = max(self.last_fix_us, t_us)

    def restart(self) -> None:
        """Forget everything (autopilot reboot): back to WAITING."""
        self.__init__(self.cfg)  # type: ignore[misc]

    # -- internals -------------------------------------------------------------------------
    @property
    def trusted(self) -> bool:
        return self.state is Health.NORMAL

    def _go(self, t_us: int, new: Health, reason: str, d: Decision) -> None:
        tr = Transition(t_us, self.state, new, reason)
        self.state = new
        self.since_us = t_us
        self._gate_fail_streak = 0
        if new is not Health.RECOVERING:
            self._good_since_us = None
            self._bad_gate_since_us = None
        self.history.append(tr)
        d.transitions.append(tr)

    def _note(self, t_us: int, reason: str, d: Decision) -> None:
        tr = Transition(t_us, self.state, self.state, reason)
        self.history.append(tr)
        d.transitions.append(tr)
