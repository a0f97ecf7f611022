"""Online estimate of a GNSS receiver's latency: how much older than its time stamp a fix's velocity is.

Not in the paper (its GPS card and IMU share one time base). Over MAVLink the fix carries the time the
autopilot *received* it (ArduPilot's GPS_RAW_INT: ``last_fix_time_ms``), and the receiver's own lag lies
behind that; a wrong lag turns every acceleration into a velocity innovation that the filter reads as tilt
or accelerometer bias, which decides how far a dead reckoning drifts (docs/estimator.md "GNSS latency").
Measured on ArduPilot's SITL the lag was 0.08 s, not the 0.12 s assumed before (its log's GPS record,
written later than the message's stamp, lags 0.12 s; GPS_RAW_INT 0.08 s).

Method (a delay search on velocity *changes*, so the filter's own velocity error cancels): between two
fixes j and k the receiver's velocity changed by Δv; the filter's prediction increments (strapdown only, no
measurement corrections) give the velocity change between any two past times. For each candidate lag τ on
a grid the residual is e(τ) = Δv - [C(t_k - τ) - C(t_j - τ)] (horizontal), C the cumulative predicted
velocity change; J(τ) = Σ λ^age |e(τ)|² with a forgetting factor λ per fix. A wrong lag leaves
(τ0 - τ)(a_k - a_j) in the residual: the information is in how the acceleration *changes* between the two
fixes, so each new fix is paired with earlier ones 0.2, 0.6 and 1.5 s back (a manoeuvre's start or end
then falls between them). The minimum of J is the lag. It is used (``confident``) once it is significant:
the cost ``contrast_s`` (30 ms) either side rises above the minimum by at least ``z``² x 4 σ² (a z-sigma
rise against the noise of the residuals, σ² estimated from the minimum itself; it is
2 Σ n·(Δτ Δa) + Σ (Δτ Δa)²), by at least ``min_rise`` absolutely (a noise-free hover must not make an
estimate of nothing), inside the searched range, after ``min_pairs`` pairs. With λ = 0.995 and 5 fixes a
second the memory is about 40 s.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from estimator.types import FloatArray

# the filter's cumulative predicted velocity change at each of the given times (µs), shape (n, 3), or None
# when its history does not reach back that far
CumDvAt = Callable[[FloatArray], "FloatArray | None"]


class GnssLatencyEstimator:
    """Feed every new good fix with velocity (``observe``); read ``value_s`` (the estimate once confident,
    else ``start_s``). Pure and deterministic; the caller decides what a good fix is."""

    def __init__(self, start_s: float, *, min_s: float = -0.05, max_s: float = 0.3, step_s: float = 0.005,
                 forget: float = 0.995, contrast_s: float = 0.03, z: float = 3.0, min_rise: float = 0.02,
                 min_pairs: int = 50, baselines_s: tuple[float, ...] = (0.2, 0.6, 1.5)) -> None:
        # the grid reaches below 0 so that a receiver without lag has its minimum inside it (the estimate is
        # then clamped to 0): a minimum at the grid's edge is never taken as an estimate
        if not (math.isfinite(start_s) and 0.0 <= start_s <= max_s):
            raise ValueError(f"start_s must be in [0, {max_s}]")
        self.start_s = float(start_s)
        self.max_s = float(max_s)
        self.grid_s: FloatArray = np.arange(min_s, max_s + 0.5 * step_s, step_s)
        self.step_s = float(step_s)
        self.forget = float(forget)
        self.contrast_steps = max(1, int(round(contrast_s / step_s)))
        self.z = float(z)
        self.min_rise = float(min_rise)
        self.min_pairs = int(min_pairs)
        self.baselines_s = tuple(sorted(baselines_s))
        self._cost: FloatArray = np.zeros(len(self.grid_s))
        self._n_eff = 0.0  # forgetting-weighted count of residual components in the cost
        self._fixes: list[tuple[int, FloatArray]] = []  # recent fixes (stamp, horizontal velocity), oldest first
        # a fix is evaluated one fix later: a negative candidate lag needs the history after its stamp
        self._pending: tuple[int, FloatArray] | None = None
        self.used = 0  # fix pairs that entered the cost
        self.skipped = 0  # fixes whose history the filter no longer had

    def reset_pair(self) -> None:
        """Forget the recent fixes (after a gap, an outage or a filter restart): the next ones start afresh."""
        self._fixes.clear()
        self._pending = None

    def observe(self, t_us: int, vel_ned_mps: FloatArray, cum_dv_at: CumDvAt) -> None:
        """One fix: its stamp (filter time base, before any lag correction) and its NED velocity.

        ``cum_dv_at(times_us)``: the filter's cumulative predicted velocity change at those times
        (prediction increments only), or None when its history does not reach.
        """
        v = np.asarray(vel_ned_mps, dtype=np.float64).reshape(-1)[:2]
        if not np.isfinite(v).all():
            return
        pending, self._pending = self._pending, (int(t_us), v.copy())
        if pending is not None and pending[0] < int(t_us):
            self._evaluate(pending[0], pending[1], cum_dv_at)

    def _evaluate(self, t: int, v: FloatArray, cum_dv_at: CumDvAt) -> None:
        fixes = [f for f in self._fixes if 0 < t - f[0] <= int((self.baselines_s[-1] + 0.5) * 1e6)]
        partners: list[tuple[int, FloatArray]] = []
        for b in self.baselines_s:
            if not fixes:
                break
            best = min(fixes, key=lambda f: abs((t - f[0]) * 1e-6 - b))
            if abs((t - best[0]) * 1e-6 - b) <= 0.5 * b and best not in partners:
                partners.append(best)
        fixes.append((t, v.copy()))
        self._fixes = fixes
        if not partners:
            return
        lag_us = np.round(self.grid_s * 1e6)
        times = np.concatenate([float(t) - lag_us] + [float(p[0]) - lag_us for p in partners])
        c = cum_dv_at(times)
        if c is None:
            self.skipped += 1
            return
        c = np.asarray(c, dtype=np.float64)[:, :2].reshape(len(partners) + 1, len(lag_us), 2)
        res = np.zeros(len(lag_us))
        for i, (_, vp) in enumerate(partners):
            e = (v - vp)[None, :] - (c[0] - c[i + 1])
            res += np.einsum("ij,ij->i", e, e)
        lam = self.forget
        self._cost = lam * self._cost + res
        self._n_eff = lam * self._n_eff + 2.0 * len(partners)
        self.used += len(partners)

    def _argmin_and_side(self) -> tuple[int, float | None]:
        """The grid index of the cost minimum, and the lower of the costs ``contrast_s`` either side of it
        (one side only at the edges of the grid; None if neither is on it)."""
        c = self._cost
        i = int(np.argmin(c))
        k = self.contrast_steps
        sides = [float(c[j]) for j in (i - k, i + k) if 0 <= j < len(c)]
        return i, (min(sides) if sides else None)

    def minimum(self) -> tuple[float, float]:
        """(lag at the cost minimum, parabolically refined and clamped to [0, max_s]; contrast:
        J(min ± contrast_s) / J(min) - 1, the smaller side, one side only at the edges of the grid)."""
        c = self._cost
        i, side = self._argmin_and_side()
        tau = float(self.grid_s[i])
        if 0 < i < len(c) - 1:
            lo, mid, hi = c[i - 1], c[i], c[i + 1]
            den = lo - 2.0 * mid + hi
            shift = 0.5 * (lo - hi) / den if den > 0.0 else 0.0
            tau += max(-0.5, min(0.5, shift)) * self.step_s
        mid = c[i]
        contrast = (side / mid - 1.0 if mid > 0.0 else math.inf) if side is not None else 0.0
        return min(max(tau, 0.0), self.max_s), float(contrast)

    @property
    def confident(self) -> bool:
        if self.used < self.min_pairs or self._n_eff <= 0.0:
            return False
        c = self._cost
        i, side = self._argmin_and_side()
        if i == 0 or i == len(c) - 1 or side is None:
            return False  # at the edge of the grid: the lag is outside what is searched
        rise = side - c[i]
        sigma2 = c[i] / self._n_eff  # per residual component
        return bool(rise >= self.min_rise and rise >= 4.0 * self.z * self.z * sigma2)

    @property
    def value_s(self) -> float:
        """The lag to use: the estimate once confident, else the configured start value."""
        return self.minimum()[0] if self.confident else self.start_s
