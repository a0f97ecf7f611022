"""The white-noise densities of the IMU's own samples, measured from their second differences.

Not in the paper (issue 14, "noise that fits the sensors"). The filter's IMU noise densities are a preset's
(an MTi's, or a Pixhawk's: ``estimator.filter.FilterConfig``); what the samples it is given actually carry
in flight can be far more. PX4's SIH quadrotor, read over MAVLink: its SCALED_IMU gyro deviates from the
simulator's true body rate by 0.1 rad/s RMS in flight (0.006 rad/s on the ground before arming), so the
samples, 8 ms apart, integrate to 0.5 deg/sqrt(s) of attitude random walk: 4.5 times the autopilot preset's
0.002 rad/s/sqrt(Hz) (docs/accuracy.md). A helicopter's rotor and engine vibration, aliased into 100 Hz
samples, is the same kind of error. A filter that does not know claims more than it knows, above all in a
GNSS outage, which is when its covariance is what the autopilot flies on.

Method: for three successive samples x0, x1, x2 at spacings h1, h2, the weighted second difference

    d = h1 x2 - (h1 + h2) x1 + h2 x0

is zero for any signal linear in time, so smooth motion (the vehicle's true rate and specific force, which
change over tens of milliseconds) drops out to second order, while independent sample noise of variance
s^2 gives E[d^2] = s^2 (h1^2 + (h1 + h2)^2 + h2^2). Each triple so estimates s^2, hence the density
s sqrt(h) (h the mean spacing), which is what the filter's ``*_noise_density`` is: a white noise integrated
over each step. Per axis, averaged with an exponential memory of ``tau_s`` seconds of samples; the figure
given is the largest axis (the filter's noise is isotropic). Residual motion can only add to d, so the
figure errs high, never low; the caller uses it only to raise the configured densities, never to lower
them (they are the floor).

Two scales. Vibration is not white: a rotor's or an engine's, aliased into the samples, is a few narrow
lines, and a sinusoid integrates to a bounded wobble, not a random walk. Sample to sample it looks like white
noise of its full amplitude, so one scale alone would over-count it. The same second difference is therefore also
taken on the means of ``block`` samples. For white noise the density is the same on both scales (a block
mean has 1/block of the variance, and the block is block times as long). A line above the block rate
averages out of the block means. The vehicle's motion weighs more on the coarse scale. Per axis the smaller
of the two is taken, so white noise is counted whole, and vibration and motion are each kept out by one of
the two scales.

Sample rate. The second difference leaves the vehicle's motion out only while that motion is smooth over
two sample spacings: at 100 Hz a 5 Hz wobble of 0.2 rad/s leaves 0.0008 rad/s/sqrt(Hz), under the presets;
at 25 Hz it leaves 0.026, ten times the autopilot preset. On log171's 25 Hz IMU the meter read 0.02-0.07
(factors 11-20) and made the filter under-confident (GNSS velocity NIS 0.53 where 1.4 is consistent). So
samples more than ``max_spacing_s`` (12.5 ms: 80 Hz) apart are not measured, and a slower IMU keeps the
configured densities.

Sample-to-sample noise is not all of it: slow errors (bias instability) are the random walks' job. It is a
floor-raising measurement, not an Allan analysis (``sitl allan`` is that, for a static record).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from estimator.types import FloatArray


@dataclass(frozen=True)
class ImuNoiseConfig:
    tau_s: float = 20.0  # exponential memory of the per-axis variance (sensor seconds of samples)
    min_s: float = 5.0  # sensor seconds of triples before a figure is given
    max_spacing_ratio: float = 2.0  # a triple counts only when its two spacings agree within this ratio
    # samples further apart than this are not measured at all (module docstring, "Sample rate")
    max_spacing_s: float = 0.0125
    block: int = 8  # samples per block of the second scale (module docstring, "Two scales")


class _SecondDifference:
    """Per-axis density^2 of one series (samples, or block means) from its weighted second differences."""

    def __init__(self, config: ImuNoiseConfig, *, fine: bool) -> None:
        self.config = config
        self.fine = fine  # the sample scale (its spacings are held to max_spacing_s)
        self.var = np.zeros(6)  # gyro x y z, accelerometer x y z
        self.count = 0
        self.seen_s = 0.0
        self._prev: list[tuple[float, FloatArray]] = []

    def restart(self) -> None:
        self._prev.clear()

    def add(self, t_s: float, v: FloatArray) -> None:
        self._prev.append((t_s, v))
        if len(self._prev) < 3:
            return
        (t0, x0), (t1, x1), (t2, x2) = self._prev[-3:]
        del self._prev[0]
        h1, h2 = t1 - t0, t2 - t1
        if not (h1 > 0.0 and h2 > 0.0) or max(h1, h2) > self.config.max_spacing_ratio * min(h1, h2):
            return
        if self.fine and max(h1, h2) > self.config.max_spacing_s:
            return
        h = 0.5 * (h1 + h2)
        e = (h1 * x2 - (h1 + h2) * x1 + h2 * x0) ** 2 / (h1 * h1 + (h1 + h2) ** 2 + h2 * h2) * h
        # a plain mean until the memory is full, then the exponential one (a single triple is a chi-square
        # of one degree of freedom: it must not weigh as much as the seconds after it)
        w = max(1.0 / (self.count + 1), 1.0 - math.exp(-h / self.config.tau_s))
        self.var = self.var + w * (e - self.var)
        self.count += 1
        self.seen_s += h


class ImuNoiseMeter:
    """Gyro and accelerometer white-noise densities of the samples themselves (module docstring)."""

    def __init__(self, config: ImuNoiseConfig | None = None) -> None:
        self.config = config or ImuNoiseConfig()
        c = self.config
        if not (c.tau_s > 0.0 and c.min_s >= 0.0 and c.max_spacing_ratio >= 1.0 and c.block >= 2
                and c.max_spacing_s > 0.0):
            raise ValueError(f"ImuNoiseConfig out of range: {c}")
        self._fine = _SecondDifference(c, fine=True)
        self._coarse = _SecondDifference(c, fine=False)
        self._block: list[tuple[float, FloatArray]] = []
        self._last_t_us: int | None = None

    @property
    def triples(self) -> int:
        return self._fine.count

    def restart(self) -> None:
        """A hole in the stream: the next triple and block start after it (the averages are kept)."""
        self._fine.restart()
        self._coarse.restart()
        self._block.clear()
        self._last_t_us = None

    def observe(self, t_us: int, gyro_body_radps: FloatArray, acc_body_mps2: FloatArray) -> None:
        """One IMU sample (rate and specific force, body frame). Non-finite samples and time not moving
        forward break the run and count nothing."""
        v = np.concatenate([np.asarray(gyro_body_radps, dtype=np.float64).reshape(3),
                            np.asarray(acc_body_mps2, dtype=np.float64).reshape(3)])
        if not np.isfinite(v).all() or (self._last_t_us is not None and t_us <= self._last_t_us):
            self.restart()
            return
        self._last_t_us = int(t_us)
        t_s = t_us * 1e-6
        self._fine.add(t_s, v)
        self._block.append((t_s, v))
        if len(self._block) == self.config.block:
            ts = np.array([b[0] for b in self._block])
            gaps = np.diff(ts)
            if gaps.min() > 0.0 and gaps.max() <= min(self.config.max_spacing_ratio * gaps.min(),
                                                      self.config.max_spacing_s):
                self._coarse.add(float(ts.mean()), np.mean([b[1] for b in self._block], axis=0))
            else:
                self._coarse.restart()
            self._block.clear()

    @property
    def ready(self) -> bool:
        return self._fine.seen_s >= self.config.min_s and self._coarse.seen_s >= self.config.min_s

    def _density(self, axes: slice) -> float:
        if not self.ready:
            return math.nan
        # per axis the smaller of the two scales (module docstring, "Two scales"), then the largest axis
        return math.sqrt(float(np.minimum(self._fine.var[axes], self._coarse.var[axes]).max()))

    @property
    def gyro_density_radps_rthz(self) -> float:
        """The largest axis's gyro white-noise density; NaN until ``min_s`` seconds of both scales."""
        return self._density(slice(0, 3))

    @property
    def acc_density_mps2_rthz(self) -> float:
        """The largest axis's accelerometer white-noise density; NaN until ``min_s`` seconds of both scales."""
        return self._density(slice(3, 6))
