"""The IMU samples' own white noise (estimator.imu_noise) and what the service does with it."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav2

from estimator.filter import FilterConfig, NavFilter
from estimator.imu_noise import ImuNoiseConfig, ImuNoiseMeter
from estimator.types import ImuSample
from tests.replay.test_service_core import Bench
from tests.replay.test_service_peer import T0_US, Flight, G, Peer


def _feed(m: ImuNoiseMeter, sig_g: float, sig_a: float, *, n: int = 5000, dt_s: float = 0.008,
          jitter: float = 0.25, seed: int = 1) -> None:
    """A vehicle rocking at 1.5 Hz (0.5 rad/s) and accelerating at 0.8 Hz (2 m/s^2), with white noise on
    every sample, at jittered spacings (PX4's SCALED_IMU: 8-12 ms)."""
    rng = np.random.default_rng(seed)
    t = 0.0
    for _ in range(n):
        t += dt_s * (1.0 + jitter * rng.uniform(-1.0, 1.0))
        gyro = 0.5 * np.sin(2 * math.pi * 1.5 * t + np.arange(3)) + rng.normal(0.0, sig_g, 3) * [1.0, 0.5, 0.25]
        acc = np.array([0.0, 0.0, -9.8]) + 2.0 * np.sin(2 * math.pi * 0.8 * t + np.arange(3)) \
            + rng.normal(0.0, sig_a, 3) * [0.25, 1.0, 0.5]  # fmt: skip
        m.observe(int(t * 1e6), gyro, acc)


@pytest.mark.parametrize("sig_g, sig_a", [(0.1, 0.5), (0.006, 0.06)])
def test_density_of_white_noise_on_moving_samples(sig_g: float, sig_a: float) -> None:
    """White sample noise of sigma s at spacing h is a density of s sqrt(h): measured within 10 % on the
    largest axis, through the motion and the jittered spacing (the motion drops out of the second difference)."""
    m = ImuNoiseMeter()
    _feed(m, sig_g, sig_a)
    assert m.gyro_density_radps_rthz == pytest.approx(sig_g * math.sqrt(0.008), rel=0.1)
    assert m.acc_density_mps2_rthz == pytest.approx(sig_a * math.sqrt(0.008), rel=0.1)


def test_motion_alone_is_not_noise() -> None:
    """Smooth motion without noise measures two orders of magnitude below the autopilot preset's densities."""
    m = ImuNoiseMeter()
    _feed(m, 0.0, 0.0)
    cfg = FilterConfig.autopilot_imu()
    assert m.gyro_density_radps_rthz < 0.05 * cfg.gyro_noise_density
    assert m.acc_density_mps2_rthz < 0.05 * cfg.acc_noise_density


def test_a_vibration_line_is_not_counted_as_white_noise() -> None:
    """A 37 Hz gyro line of 0.1 rad/s RMS sampled at 100 Hz integrates to a bounded wobble: it must not be
    taken for the 0.01 rad/s/sqrt(Hz) of white noise of the same RMS (the coarse scale averages it out),
    while the white noise is measured whole."""
    rng = np.random.default_rng(0)
    for kind in ("line", "white"):
        m = ImuNoiseMeter()
        for k in range(1, 20001):
            t = k * 0.01
            g = 0.1 * math.sqrt(2.0) * np.sin(2 * math.pi * 37.3 * t + np.arange(3)) if kind == "line" \
                else rng.normal(0.0, 0.1, 3)  # fmt: skip
            m.observe(int(round(t * 1e6)), g, np.array([0.0, 0.0, -9.8]))
        if kind == "line":
            assert m.gyro_density_radps_rthz < 0.1 * 0.01
        else:
            assert m.gyro_density_radps_rthz == pytest.approx(0.01, rel=0.1)


def test_a_slow_imu_is_not_measured() -> None:
    """At 25 Hz the vehicle's motion is not smooth between samples (log171's IMU: the meter read 10-20 times
    the preset): samples 40 ms apart give no figure, and the configured densities stay."""
    m = ImuNoiseMeter()
    _feed(m, 0.1, 0.5, dt_s=0.04, jitter=0.0)
    assert not m.ready and math.isnan(m.gyro_density_radps_rthz)


def test_no_figure_before_min_s_and_bad_samples_break_the_triple() -> None:
    m = ImuNoiseMeter(ImuNoiseConfig(min_s=2.0))
    _feed(m, 0.1, 0.5, n=100)  # 0.8 s
    assert not m.ready and math.isnan(m.gyro_density_radps_rthz) and math.isnan(m.acc_density_mps2_rthz)
    n = m.triples
    m.observe(10_000_000, np.array([math.nan, 0.0, 0.0]), np.zeros(3))  # non-finite: counts nothing
    m.observe(10_008_000, np.zeros(3), np.zeros(3))
    m.observe(10_004_000, np.zeros(3), np.zeros(3))  # time going back: counts nothing
    m.observe(10_012_000, np.zeros(3), np.zeros(3))
    assert m.triples == n
    m.restart()
    m.observe(20_000_000, np.zeros(3), np.zeros(3))
    m.observe(20_008_000, np.zeros(3), np.zeros(3))
    m.observe(20_100_000, np.zeros(3), np.zeros(3))  # spacings 8 and 92 ms: not a triple
    assert m.triples == n
    with pytest.raises(ValueError):
        ImuNoiseMeter(ImuNoiseConfig(tau_s=0.0))


def test_gyro_noise_scale_grows_the_attitude_covariance() -> None:
    """set_gyro_noise_scale(k) multiplies the attitude's white-noise growth by k; below 1 is refused."""
    growth = []
    cfg = FilterConfig.autopilot_imu()
    for k in (1.0, 4.0):
        f = NavFilter(cfg)
        f.initialize(0, np.zeros(3), np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]))
        f.set_gyro_noise_scale(k)
        p0 = float(np.trace(f.P[6:10, 6:10]))
        for i in range(1, 201):
            f.predict(ImuSample(i * 10_000, np.array([0.0, 0.0, -9.80665]), np.zeros(3)))
        growth.append(float(np.trace(f.P[6:10, 6:10])) - p0)
    # the quaternion block gains 0.25 q_g dt (I - q q^T) a step: 0.75 q_g T in its trace over T = 2 s; the
    # bias random walk and drift add the same to both runs
    assert growth[1] - growth[0] == pytest.approx(3.0 * 0.75 * cfg.gyro_noise_density**2 * 2.0, rel=0.2)
    with pytest.raises(ValueError):
        NavFilter(FilterConfig()).set_gyro_noise_scale(0.5)


# -------------------------------------------------------------------- through the service's core


@dataclass
class NoisyPeer(Peer):
    """The scripted autopilot with white noise on its HIGHRES_IMU, quiet from ``quiet_after_us`` on."""

    sig_g: float = 0.05
    sig_a: float = 0.3
    quiet_after_us: int = 1 << 62

    def __post_init__(self) -> None:
        super().__post_init__()
        self._rng = np.random.default_rng(7)

    def imu_msg(self, t_us: int) -> Any:
        k = 0.0 if t_us >= self.quiet_after_us else 1.0
        g = self._rng.normal(0.0, self.sig_g * k, 3)
        a = self._rng.normal(0.0, self.sig_a * k, 3)
        return self.mav.highres_imu_encode(t_us, a[0], a[1], -G + a[2], g[0], g[1], g[2], 0, 0, 0, 0, 0, 0, 0, 0x3F)


@pytest.mark.parametrize("meter", [True, False])
def test_core_raises_the_filter_noise_to_what_the_imu_carries(meter: bool) -> None:
    """At 100 Hz, 0.05 rad/s and 0.3 m/s^2 of sample noise are densities of 0.005 and 0.03: 2.5 and 1.5 times
    the autopilot preset's; the core puts those factors on the filter (squared, on the variances). Switched
    off, it leaves the preset alone."""
    b = Bench(sets=[f"filter.imu_noise_meter={str(meter).lower()}"], peer=NoisyPeer())
    b.run(12.0)
    f = b.core.filter
    assert f is not None and f.initialized
    cfg = b.core.fcfg
    if meter:
        assert math.sqrt(f.gyro_noise_scale) == pytest.approx(0.05 * 0.1 / cfg.gyro_noise_density, rel=0.15)
        assert math.sqrt(f.acc_noise_scale) == pytest.approx(0.3 * 0.1 / cfg.acc_noise_density, rel=0.15)
    else:
        assert f.gyro_noise_scale == 1.0 and f.acc_noise_scale == 1.0


def test_core_never_lowers_the_noise_in_an_outage() -> None:
    """The IMU goes quiet 2 s into a GNSS outage: the factors do not fall until GNSS is back."""
    outage = (T0_US + 8_000_000, T0_US + 60_000_000)
    b = Bench(peer=NoisyPeer(flight=Flight(outage_us=outage), quiet_after_us=T0_US + 10_000_000))
    b.run(9.0)
    f = b.core.filter
    assert f is not None and b.core.health.value == "outage"
    before, seen = f.gyro_noise_scale, b.core.imu_noise.gyro_density_radps_rthz
    assert before > 4.0
    b.run(30.0)  # 29 s of a quiet IMU in the outage: more than the meter's memory
    assert b.core.health.value == "outage"
    assert f.gyro_noise_scale >= before  # may rise (the meter still settling), never fall
    assert b.core.imu_noise.gyro_density_radps_rthz < 0.5 * seen  # the meter did see it go quiet


def test_quiet_imu_keeps_the_preset() -> None:
    """ArduPilot's SITL IMU (9e-5 rad/s per sample) and the scripted one (none): the preset is the floor."""
    b = Bench(peer=Peer(autopilot=mav2.MAV_AUTOPILOT_ARDUPILOTMEGA))
    b.run(8.0)
    f = b.core.filter
    assert f is not None and f.gyro_noise_scale == 1.0 and f.acc_noise_scale == 1.0
