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
    """Per-axis density^2 of one series (samples, or block means) from its weighted second differences.

    Plain floats, not small numpy arrays: it runs on every IMU sample (about 10 us where the arrays cost 50)."""

    def __init__(self, config: ImuNoiseConfig, *, fine: bool) -> None:
        self.config = config
        self.fine = fine  # the sample scale (its spacings are held to max_spacing_s)
        self.var = [0.0] * 6  # gyro x y z, accelerometer x y z
        self.count = 0
        self.seen_s = 0.0
        self._prev: list[tuple[float, tuple[float, ...]]] = []

    def restart(self) -> None:
        self._prev.clear()

    def add(self, t_s: float, v: tuple[float, ...]) -> None:
        prev = self._prev
        prev.append((t_s, v))
        if len(prev) < 3:
            return
        (t0, x0), (t1, x1), (t2, x2) = prev
        del prev[0]
        h1, h2 = t1 - t0, t2 - t1
        c = self.config
        if not (h1 > 0.0 and h2 > 0.0) or max(h1, h2) > c.max_spacing_ratio * min(h1, h2):
            return
        if self.fine and max(h1, h2) > c.max_spacing_s:
            return
        h = 0.5 * (h1 + h2)
        k = h / (h1 * h1 + (h1 + h2) ** 2 + h2 * h2)
        # a plain mean until the memory is full, then the exponential one (a single triple is a chi-square
        # of one degree of freedom: it must not weigh as much as the seconds after it)
        w = max(1.0 / (self.count + 1), 1.0 - math.exp(-h / c.tau_s))
        var = self.var
        for i in range(6):
            d = h1 * x2[i] - (h1 + h2) * x1[i] + h2 * x0[i]
            var[i] += w * (d * d * k - var[i])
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
        self._last_t_s: float | None = None
        self._clear_block()

    def _clear_block(self) -> None:
        self._n = 0  # samples in the block being summed
        self._sum_t = 0.0
        self._sum_v = [0.0] * 6
        self._gap_lo, self._gap_hi = math.inf, 0.0  # sample spacings inside the block

    @property
    def triples(self) -> int:
        return self._fine.count

    def restart(self) -> None:
        """A hole in the stream: the next triple and block start after it (the averages are kept)."""
        self._fine.restart()
        self._coarse.restart()
        self._clear_block()
        self._last_t_s = None

    def observe(self, t_us: int, gyro_body_radps: FloatArray, acc_body_mps2: FloatArray) -> None:
        """One IMU sample (rate and specific force, body frame). Non-finite samples and time not moving
        forward break the run and count nothing."""
        g, a = gyro_body_radps, acc_body_mps2
        v = (float(g[0]), float(g[1]), float(g[2]), float(a[0]), float(a[1]), float(a[2]))
        t_s = t_us * 1e-6
        last = self._last_t_s
        if not math.isfinite(sum(v)) or (last is not None and t_s <= last):
            self.restart()
            return
        self._last_t_s = t_s
        self._fine.add(t_s, v)
        if self._n:
            gap = t_s - last  # type: ignore[operator]
            self._gap_lo, self._gap_hi = min(self._gap_lo, gap), max(self._gap_hi, gap)
        self._n += 1
        self._sum_t += t_s
        sv = self._sum_v
        for i in range(6):
            sv[i] += v[i]
        c = self.config
        if self._n == c.block:
            n = float(self._n)
            if self._gap_hi <= min(c.max_spacing_ratio * self._gap_lo, c.max_spacing_s):
                self._coarse.add(self._sum_t / n, tuple(x / n for x in sv))
            else:
                self._coarse.restart()
            self._clear_block()

    @property
    def ready(self) -> bool:
        return self._fine.seen_s >= self.config.min_s and self._coarse.seen_s >= self.config.min_s

    def _density(self, axes: range) -> float:
        if not self.ready:
            return math.nan
        # per axis the smaller of the two scales (module docstring, "Two scales"), then the largest axis
        return math.sqrt(max(min(self._fine.var[i], self._coarse.var[i]) for i in axes))

    @property
    def gyro_density_radps_rthz(self) -> float:
        """The largest axis's gyro white-noise density; NaN until ``min_s`` seconds of both scales."""
        return self._density(range(0, 3))

    @property
    def acc_density_mps2_rthz(self) -> float:
        """The largest axis's accelerometer white-noise density; NaN until ``min_s`` seconds of both scales."""
        return self._density(range(3, 6))
