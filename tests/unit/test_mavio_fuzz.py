"""Arbitrary bytes on a link never raise out of the service's receive path or its core (Hypothesis)."""

from __future__ import annotations

from typing import Any

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.config import build_config
from companion.service import Service


class _Log:
    def __getattr__(self, _name: str) -> Any:
        return lambda *a, **k: None


def _service() -> Service:
    cfg = build_config(None, {"link.autopilot": "udpin:127.0.0.1:0", "link.gcs": "udpin:127.0.0.1:0",
                              "recorder.enabled": False})
    return Service(cfg, _Log())


TX = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
GOOD = [
    TX.heartbeat_encode(2, 3, 0, 0, 4).pack(TX),
    TX.highres_imu_encode(1_000_000, 0, 0, -9.8, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0).pack(TX),
    TX.gps_raw_int_encode(1_000_000, 6, 473977420, 85455940, 488000, 121, 200, 0, 0, 10).pack(TX),
    TX.attitude_quaternion_encode(1000, 1, 0, 0, 0, 0, 0, 0).pack(TX),
]


class TestReceivePathNeverRaises:
    """Garbage, truncated and spliced packets are counted, never raised."""

    @settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
    @given(chunks=st.lists(st.one_of(st.binary(max_size=300), st.sampled_from(GOOD),
                                     st.tuples(st.sampled_from(GOOD), st.integers(0, 80)).map(lambda t: t[0][: t[1]])),
                           max_size=12),
           link=st.sampled_from(["autopilot", "gcs"]))
    def test_arbitrary_datagrams(self, chunks: list[bytes], link: str) -> None:
        """Every datagram goes through parse -> route -> queue -> core without an exception escaping."""
        svc = _service()
        rx = svc._make_rx(link)
        for k, data in enumerate(chunks):
            rx(data, 1_000_000 + k * 10_000)
        for name, m, host_us in svc.queue.snapshot():
            svc.core.on_message(m, host_us, name)
        assert svc.core.counters.get("handler_error", 0) == 0
