"""Accelerometer noise that fits the sensor: covariance matching on the GNSS velocity innovations.

Not in the paper (issue 14). The filter's IMU noise densities are an MTi's on a helicopter; a Pixhawk-class
IMU on a vibrating airframe is noisier in flight, and the filter then claims more than it knows: on the real
logs its GNSS velocity NIS median was 9.6 (log171) and 526 (the swiss plane) where ~1.4 is consistent, the
gate refused good fixes after manoeuvres, and the filter ran open loop between "jump to GNSS" resets
(docs/accuracy.md). Setting ``acc_noise_density`` by hand to 0.1-0.3 made it consistent; an integrator will
not tune that per airframe.

Method (docs/estimator.md, "Adaptive accelerometer noise"): innovation-based covariance matching (Mehra 1972;
Mohamed and Schwarz 1999, "Adaptive Kalman filtering for INS/GPS", J. Geodesy 73) reduced to one scale
factor on the accelerometer's white-noise variance, in the manner of a stochastic approximation on its
logarithm::

    r_k    = min(NIS_k / dof_k, ratio_cap)              one fix's normalised innovation (horizontal velocity)
    rbar_k = f * rbar_(k-1) + (1 - f) * r_k             forgetting factor f per fix (~1 / (1 - f) fixes)
    s_k    = clip(s_(k-1) * rbar_k ** gain, 1, s_max)   after min_fixes fixes

A consistent filter has E[NIS] = dof, so ``rbar`` -> 1 at the fixed point. ``s`` never goes below 1: the
configured density is the floor, never undercut (an over-estimated GNSS noise, e.g. ArduPilot SITL's perfect
receiver reported with no speed accuracy, gives NIS << dof and leaves ``s`` at 1). One scale rather than a
full Q estimate: a full Q = K C K^T from a few dozen innovations is singular and unstable for 25 states; the
velocity innovation between 5-10 Hz fixes is dominated by the white specific-force noise, which is what the
scale acts on. The cap keeps one outlier (a glitch the outage detector has not yet flagged) from moving it
by more than ``ratio_cap ** gain`` per fix.

The caller feeds only fixes it trusts (the service: GNSS healthy, not in the start-up grace) and nothing in
an outage: then there is nothing to learn, and the scale is frozen where it was.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from estimator.types import FloatArray


@dataclass(frozen=True)
class NoiseAdapterConfig:
    # the loop in log-space is an integrator (gain g) behind a first-order lag (the mean, ~T = 1/(1-f) fixes):
    # critically damped at 4 g T = 1, so that the scale settles in ~2T fixes without overshooting
    forgetting: float = 0.9  # per fix: about 10 fixes (2 s at 5 Hz) of memory
    gain: float = 0.025  # exponent of the mean ratio applied per fix (log-space step)
    ratio_cap: float = 25.0  # largest NIS / dof one fix may contribute
    scale_max: float = 400.0  # largest variance scale (density x 20)
    min_fixes: int = 20  # fixes before the scale moves


class AccelNoiseAdapter:
    """The accelerometer white-noise variance scale, from the GNSS velocity innovations (module docstring)."""

    def __init__(self, config: NoiseAdapterConfig | None = None) -> None:
        self.config = config or NoiseAdapterConfig()
        c = self.config
        if not (0.0 < c.forgetting < 1.0 and c.gain > 0.0 and c.ratio_cap > 1.0 and c.scale_max >= 1.0):
            raise ValueError(f"NoiseAdapterConfig out of range: {c}")
        self.scale = 1.0
        self.mean_ratio = 1.0
        self.used = 0

    @property
    def density_factor(self) -> float:
        """The factor on the accelerometer noise density (the square root of the variance scale)."""
        return math.sqrt(self.scale)

    def observe(self, innovation: FloatArray, S: FloatArray) -> float:
        """One trusted fix's horizontal velocity innovation (2,) and its covariance (2, 2); returns the scale.
        Non-finite or non-positive-definite input is ignored (the scale is unchanged)."""
        nu = np.asarray(innovation, dtype=np.float64).reshape(-1)
        s_mat = np.asarray(S, dtype=np.float64)
        dof = nu.shape[0]
        if dof == 0 or s_mat.shape != (dof, dof) or not (np.isfinite(nu).all() and np.isfinite(s_mat).all()):
            return self.scale
        try:
            L = np.linalg.cholesky(0.5 * (s_mat + s_mat.T))
        except np.linalg.LinAlgError:
            return self.scale
        w = np.linalg.solve(L, nu)
        c = self.config
        r = min(float(w @ w) / dof, c.ratio_cap)
        self.mean_ratio = c.forgetting * self.mean_ratio + (1.0 - c.forgetting) * r
        self.used += 1
        if self.used >= c.min_fixes and self.mean_ratio > 0.0:
            self.scale = min(max(self.scale * self.mean_ratio**c.gain, 1.0), c.scale_max)
        return self.scale
