"""companion.logsource on hostile files: arbitrary or corrupted bytes give data or a LogError, never a crash."""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from companion.logsource import LogData, LogError, flightlog_dir, read_log

DATA = flightlog_dir()
TLOG = DATA / "tlog" / "inertialnav-quad-f450-2015-gpsglitch.tlog"
BIN = DATA / "ardupilot-copter-quad-ac33dev-2015-log171.bin"


def _read_bytes(data: bytes, suffix: str) -> LogData | None:
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / f"x{suffix}"
        p.write_bytes(data)
        try:
            log = read_log(p)
        except LogError:
            return None
    assert np.all(np.isfinite(log.imu_acc_body_mps2)) and np.all(np.isfinite(log.imu_gyro_body_radps))
    assert np.all(np.isfinite(log.att_q_ned_from_body_wxyz))
    assert np.all(np.isfinite(log.baro_alt_m)) and np.all(np.diff(log.baro_t_us) > 0)
    return log


class TestHostileBytes:
    """Arbitrary bytes and corrupted real logs."""

    @settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
    @given(data=st.binary(max_size=4000), suffix=st.sampled_from([".tlog", ".bin", ".csv", ".ulg", ".zip"]))
    def test_arbitrary_bytes(self, data: bytes, suffix: str) -> None:
        """Random bytes under any suffix: a LogError or (finite) data, no other exception."""
        _read_bytes(data, suffix)

    @settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
    @given(
        flips=st.lists(st.tuples(st.integers(0, 39_999), st.integers(0, 255)), min_size=1, max_size=30),
        suffix=st.sampled_from([".tlog", ".bin"]),
    )
    def test_corrupted_real_log(self, flips: list[tuple[int, int]], suffix: str) -> None:
        """The first 40 kB of a real log with bytes overwritten: data or a LogError, never a crash."""
        src = TLOG if suffix == ".tlog" else BIN
        if not src.exists():
            return
        data = bytearray(src.read_bytes()[:40_000])
        for pos, value in flips:
            data[pos] = value
        _read_bytes(bytes(data), suffix)
