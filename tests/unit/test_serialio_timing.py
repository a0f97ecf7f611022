"""Device time -> host time mapping: jitter rejected, drift followed, resets detected."""

from __future__ import annotations

import numpy as np

from companion.drivers.timing import DeviceClockMapper, Unwrapper


def _simulate(mapper: DeviceClockMapper, device_s: np.ndarray, arrival_us: np.ndarray) -> np.ndarray:
    return np.array([mapper.map(float(d), int(a)) for d, a in zip(device_s, arrival_us, strict=True)])


class TestMapper:
    """Running minimum offset with drift."""

    def test_jitter_is_rejected(self) -> None:
        """Arrival jitter of ~2 ms (exponential) leaves the mapped times within 0.3 ms of the earliest arrival line."""
        # GIVEN a 100 Hz device whose frames arrive 3 ms + Exp(2 ms) after sampling, host = device + 1000 s
        rng = np.random.default_rng(1)
        dev = np.arange(2000) * 0.01
        true_us = (dev + 1000.0) * 1e6
        arrival = (true_us + 3000 + rng.exponential(2000, dev.size)).astype(np.int64)
        # WHEN mapped
        t = _simulate(DeviceClockMapper(), dev, arrival)
        # THEN after a short warm-up the mapped time sits on the 3 ms minimum latency, without the jitter
        err = t[200:] - (true_us[200:] + 3000)
        assert np.abs(err).max() < 300
        assert np.std(arrival[200:] - true_us[200:]) > 1500 and np.std(err) < 100
        assert np.all(t <= arrival)

    def test_slow_device_clock_is_followed(self) -> None:
        """A device clock 100 ppm slow (offset grows) is followed by the creep within 0.5 ms."""
        rng = np.random.default_rng(2)
        host_s = np.arange(20000) * 0.005  # 100 s at 200 Hz
        dev = host_s * (1 - 100e-6)
        arrival = (host_s * 1e6 + 1000 + rng.exponential(1500, host_s.size)).astype(np.int64)
        t = _simulate(DeviceClockMapper(), dev, arrival)
        err = t - (host_s * 1e6 + 1000)
        assert np.abs(err[1000:]).max() < 500

    def test_fast_device_clock_is_followed(self) -> None:
        """A device clock 150 ppm fast (offset shrinks) is followed at once by the minimum."""
        rng = np.random.default_rng(3)
        host_s = np.arange(10000) * 0.01
        dev = host_s * (1 + 150e-6)
        arrival = (host_s * 1e6 + 2000 + rng.exponential(1000, host_s.size)).astype(np.int64)
        t = _simulate(DeviceClockMapper(), dev, arrival)
        assert np.abs((t - (host_s * 1e6 + 2000))[500:]).max() < 500

    def test_device_reset_resyncs(self) -> None:
        """Device time going back (a reset) restarts the mapping from the arrival."""
        m = DeviceClockMapper()
        for k in range(100):
            m.map(50.0 + k * 0.01, 1_000_000 + k * 10_000)
        t = m.map(0.0, 2_000_000)
        assert t == 2_000_000 and m.resyncs == 1
        assert abs(m.map(0.01, 2_010_500) - 2_010_000) <= 2  # + the 200 ppm creep over 10 ms

    def test_arrival_stall_resyncs(self) -> None:
        """A frame arriving far later than its device time predicts (a clock step) re-anchors the offset."""
        m = DeviceClockMapper(resync_s=0.5)
        for k in range(10):
            m.map(k * 0.01, k * 10_000)
        assert m.map(0.10 + 0.0, 2_000_000) == 2_000_000 and m.resyncs == 1

    def test_latency_and_no_device_time(self) -> None:
        """Declared latency is subtracted; without a device time the arrival minus latency is used."""
        m = DeviceClockMapper()
        assert m.map(None, 1_000_000, 0.004) == 996_000
        assert m.map(10.0, 5_000_000, 0.002) == 4_998_000


class TestUnwrapper:
    """Counters that wrap become monotonic."""

    def test_uint16(self) -> None:
        """65534, 65535, 0, 1 -> 65534 .. 65537, twice round."""
        u = Unwrapper(1 << 16)
        seq = [65534, 65535, 0, 1, 30000, 65535, 2]
        assert [u(x) for x in seq] == [65534, 65535, 65536, 65537, 95536, 131071, 131074]
        u.reset()
        assert u(5) == 5
