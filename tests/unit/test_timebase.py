"""Time bases: host monotonic <-> autopilot boot time (one-way and TIMESYNC), UNIX -> boot."""

from __future__ import annotations

import numpy as np
import pytest

from companion.timebase import TimeMapper, UnixMapper, is_unix_time_us


class TestTimeMapper:
    """The offset autopilot - host is recovered from delayed observations."""

    def test_one_way_min_delay(self) -> None:
        """Random positive transport delays: the estimate is the true offset minus the smallest delay."""
        rng = np.random.default_rng(11)
        offset = 123_456_789
        m = TimeMapper(window_s=5.0)
        assert not m.ready and m.to_autopilot_us(0) is None
        delays = rng.exponential(2000.0, 400).astype(int) + 300
        for k, d in enumerate(delays):
            ap = 1_000_000 + k * 10_000
            m.observe(ap - offset + int(d), ap)
        assert m.ready
        assert m.offset_us == offset - int(delays[-250:].min())  # the window keeps the last ~5 s
        host = 5_000_000
        assert m.to_host_us(m.to_autopilot_us(host) or 0) == host

    def test_timesync_symmetric(self) -> None:
        """TIMESYNC with symmetric delays gives the offset exactly."""
        m = TimeMapper()
        offset_ns = -7_000_000_000
        for k in range(10):
            ts1 = 10**9 + k * 10**8
            rtt = 4_000_000 + (k % 3) * 1_000_000
            tc1 = ts1 + rtt // 2 + offset_ns
            m.observe_timesync(ts1, tc1, ts1 + rtt)
        assert m.offset_us == pytest.approx(offset_ns // 1000, abs=1)

    def test_jump_resets(self) -> None:
        """An autopilot reboot (its clock jumps back by minutes) restarts the mapper."""
        m = TimeMapper(window_s=1.0, reset_jump_s=1.0)
        m.observe(1_000_000, 600_000_000)
        m.observe(1_010_000, 10_000)
        assert m.resets == 1 and m.offset_us == 10_000 - 1_010_000

    def test_window_forgets(self) -> None:
        """A bound older than the window does not stick (the offset can follow clock drift)."""
        m = TimeMapper(window_s=1.0)
        m.observe(0, 500)  # one very fast message
        for k in range(1, 300):
            m.observe(k * 10_000, k * 10_000 - 100)
        assert m.offset_us == -100


class TestUnix:
    """UNIX-epoch stamps are mapped to boot time with SYSTEM_TIME."""

    def test_mapping(self) -> None:
        """Boot-time stamps pass through; UNIX ones need SYSTEM_TIME first, then map exactly."""
        u = UnixMapper()
        assert is_unix_time_us(1_765_000_000_000_000) and not is_unix_time_us(3_600_000_000)
        assert u.to_boot_us(42) == 42
        assert u.to_boot_us(1_765_000_000_000_000) is None
        u.observe_system_time(0, 1000)  # no GPS time yet: ignored
        assert not u.ready
        u.observe_system_time(1_765_000_000_000_000, 20_000)
        assert u.to_boot_us(1_765_000_000_500_000) == 20_500_000
