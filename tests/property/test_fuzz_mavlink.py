"""Property tests: the service's MAVLink input handling under hostile bytes and hostile field values.

The device parsers have theirs in test_parsers.py. Here:

- arbitrary bytes, cut into datagrams, through pymavlink's ``parse_buffer`` (robust parsing, as the
  service does) into ``Core.on_message`` of a running core (an autopilot heard, its origin known,
  the filter estimating) never raise, and every estimate the core emits stays finite;
- well-formed messages (checksums right) with arbitrary field values, NaN, inf, huge, negative,
  zero, in any of the input messages the core reads, never raise and never make an emitted estimate
  non-finite; the ``companion.mavio`` decoders either decode or raise DecodeError, nothing else;
- valid frames after garbage are all recovered by the service's receive path (``Service._make_rx``:
  a datagram's incomplete tail is dropped, so it cannot swallow the next datagram's first frame).
"""

from __future__ import annotations

import contextlib
import copy
import math
from typing import Any

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion import mavio
from companion.config import build_config
from companion.logs import QuietLog
from companion.service import Core, Service
from sitl.fuzz import MAV_KINDS, InputBytes, mav_decoders, mav_message

SETTINGS = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
ESTIMATES = ("VISION_POSITION_ESTIMATE", "VISION_SPEED_ESTIMATE", "ODOMETRY")
G = 9.80665


class Rig:
    """A running core and what it emits (deep-copied per example)."""

    def __init__(self) -> None:
        self.out: list[Any] = []
        self.core = Core(build_config(), QuietLog(), self.emit)
        self.ap = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
        self.rx = mav2.MAVLink(None, srcSystem=0, srcComponent=0)
        self.rx.robust_parsing = True
        self.t_us = 1_000_000

    def emit(self, dest: str, msg: Any) -> None:
        self.out.append(msg)

    def feed_bytes(self, data: bytes) -> None:
        for m in self.rx.parse_buffer(data) or []:
            self.core.on_message(m, self.t_us, "autopilot")

    def send(self, msg: Any) -> None:
        self.feed_bytes(msg.pack(self.ap))

    def fly(self, seconds: float) -> None:
        """Level hover at the origin: 100 Hz IMU, 25 Hz attitude, 10 Hz GPS, 1 Hz heartbeat, ticks."""
        for _ in range(int(seconds * 100)):
            self.t_us += 10_000
            t = self.t_us
            if t % 1_000_000 == 0:
                self.send(self.ap.heartbeat_encode(mav2.MAV_TYPE_HELICOPTER, mav2.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0,
                                                   mav2.MAV_STATE_ACTIVE))  # fmt: skip
            self.send(self.ap.highres_imu_encode(t, 0.0, 0.0, -G, 0.0, 0.0, 0.0, 0, 0, 0, 0, 0, 0, 0, 0x3F))
            if t % 40_000 == 0:
                self.send(self.ap.attitude_quaternion_encode(t // 1000, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
            if t % 100_000 == 0:
                self.send(self.ap.gps_raw_int_encode(t, 3, 224196000, 1142068000, 20000, 80, 120, 0, 0, 14, 0, 20,
                                                     40, 50))  # fmt: skip
            if t % 50_000 == 0:
                self.core.tick(t)

    def estimates(self) -> list[Any]:
        return [m for m in self.out if m.get_type() in ESTIMATES]


def _finite(m: Any) -> bool:
    vals = [m.x, m.y, m.z]
    if m.get_type() == "VISION_POSITION_ESTIMATE":
        vals += [m.roll, m.pitch, m.yaw]
    return all(math.isfinite(float(v)) for v in vals)


_WARM: list[Rig] = []


def warm_rig() -> Rig:
    """A copy of a core that has been estimating for 3 s (built once)."""
    if not _WARM:
        rig = Rig()
        rig.send(rig.ap.heartbeat_encode(mav2.MAV_TYPE_HELICOPTER, mav2.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0,
                                         mav2.MAV_STATE_ACTIVE))  # fmt: skip
        rig.send(rig.ap.gps_global_origin_encode(224196000, 1142068000, 20000, 0))
        rig.fly(3.0)
        assert rig.core.filter is not None and rig.core.filter.initialized
        assert len(rig.estimates()) > 30
        _WARM.append(rig)
    w = _WARM[0]
    # pymavlink's MAVLink objects hold struct.Struct (not copyable): share them, reset the parser
    shared = (w.ap, w.rx, w.core.enc.mav, w.core.log)
    rig = copy.deepcopy(w, memo={id(x): x for x in shared})
    rig.out.clear()
    rig.rx.buf = bytearray()
    rig.rx.buf_index = 0
    rig.rx.expected_length = mav2.HEADER_LEN_V1 + 2
    return rig


class TestWarmRig:
    def test_rig_estimates(self) -> None:
        """The rig itself: a copied core keeps estimating, finite, on the origin."""
        rig = warm_rig()
        rig.fly(1.0)
        est = [m for m in rig.estimates() if m.get_type() == "VISION_POSITION_ESTIMATE"]
        assert len(est) >= 25 and all(_finite(m) for m in est)
        assert abs(est[-1].x) < 1.0 and abs(est[-1].y) < 1.0


class TestHostileBytes:
    @SETTINGS
    @given(st.lists(st.binary(max_size=300), max_size=12))
    def test_arbitrary_datagrams(self, datagrams: list[bytes]) -> None:
        """Arbitrary datagrams into a running core never raise; estimates stay finite; it keeps estimating."""
        rig = warm_rig()
        for d in datagrams:
            rig.feed_bytes(d)
            rig.rx.buf = bytearray()  # a datagram's tail never spans into the next (as Service does)
            rig.rx.buf_index = 0
            rig.rx.expected_length = mav2.HEADER_LEN_V1 + 2
            rig.fly(0.05)
        rig.fly(0.5)
        est = rig.estimates()
        assert all(_finite(m) for m in est)
        assert est, "the core stopped estimating"

    @SETTINGS
    @given(st.lists(st.tuples(st.sampled_from(MAV_KINDS), st.binary(min_size=8, max_size=160)), min_size=1,
                    max_size=10))  # fmt: skip
    def test_hostile_field_values(self, msgs: list[tuple[str, bytes]]) -> None:
        """Well-formed messages with NaN/inf/huge/negative/zero fields: no exception, no non-finite estimate."""
        rig = warm_rig()
        gen = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
        decoders = mav_decoders()
        for kind, raw in msgs:
            try:
                m = mav_message(gen, kind, InputBytes(raw))
                buf = m.pack(gen)
            except (ValueError, TypeError, OverflowError):  # pymavlink cannot encode it: nothing on the wire
                continue
            for parsed in rig.rx.parse_buffer(buf) or []:
                dec = decoders.get(parsed.get_type())
                if dec is not None:
                    with contextlib.suppress(mavio.DecodeError):
                        dec(parsed)
                rig.core.on_message(parsed, rig.t_us, "autopilot")
            rig.fly(0.05)
        rig.fly(0.3)
        assert all(_finite(m) for m in rig.estimates())


class TestRecovery:
    garbage = st.binary(max_size=80).map(lambda b: bytes(x for x in b if x not in (0xFD, 0xFE)))

    @SETTINGS
    @given(st.lists(st.tuples(garbage, st.integers(0, 10**9), st.booleans()), min_size=1, max_size=10))
    def test_valid_frames_after_garbage_are_recovered(self, parts: list[tuple[bytes, int, bool]]) -> None:
        """Through the service's receive path: each datagram is garbage + a valid frame, some with a
        truncated frame at the end; every valid frame reaches the core's queue, in order."""
        svc = Service(build_config(overrides={"link.autopilot": "udpin:127.0.0.1:0", "recorder.enabled": False}),
                      QuietLog())
        rx = svc._make_rx("autopilot")
        ap = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
        want = []
        for garbage, t_us, truncated_tail in parts:
            frame = ap.highres_imu_encode(t_us, 0, 0, -G, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0x3F).pack(ap)
            want.append(t_us)
            tail = frame[: len(frame) // 2] if truncated_tail else b""
            rx(garbage + frame + tail, 0)
        got = [m.time_usec for _name, m, _host in svc.queue.snapshot() if m.get_type() == "HIGHRES_IMU"]
        assert got == want
