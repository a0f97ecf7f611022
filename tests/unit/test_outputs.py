"""What goes out with each estimate (companion/outputs.py), sans-I/O: the jump rule, the speed hold, the
reset counter, through the real encoder and pymavlink's parser."""

from __future__ import annotations

from collections import Counter
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.config import build_config
from companion.mavio import Encoder
from companion.outputs import EstimateOutput
from estimator.types import NavState


def _state(t_s: float, pos_n_m: float, vel_n_mps: float, vel_sigma_mps: float = 0.1) -> NavState:
    z = np.zeros(3)
    return NavState(int(t_s * 1e6), np.array([pos_n_m, 0.0, -10.0]), np.array([vel_n_mps, 0.0, 0.0]),
                    np.array([1.0, 0.0, 0.0, 0.0]), z, z, z, z, np.eye(3) * 0.25,
                    np.eye(3) * vel_sigma_mps**2, np.eye(3) * 1e-4)  # fmt: skip


class _Log:
    def __init__(self) -> None:
        self.events: list[str] = []

    def info(self, event: str, **kw: Any) -> None:
        self.events.append(event)

    warning = info


def _make(**sets: object) -> tuple[EstimateOutput, list[Any], _Log, Counter[str]]:
    cfg = build_config(overrides=sets)
    sent: list[Any] = []
    log, counters = _Log(), Counter[str]()
    rx = mav2.MAVLink(None)
    enc = Encoder(1, 197)

    def emit(dest: str, msg: Any) -> None:
        sent.extend(rx.parse_buffer(msg.pack(enc.mav) if hasattr(msg, "pack") else bytes(msg)) or [])

    return EstimateOutput(cfg, enc, emit=emit, log=log, counters=counters, reset_counter_start=255), sent, log, counters


def test_jump_beyond_the_velocity_bumps_the_reset_counter_and_wraps() -> None:
    """GIVEN estimates moving as their velocity says WHEN one is 5 m off that THEN reset_counter goes up by
    one (255 -> 0, it wraps) and the position_jump is logged; motion the velocity explains is no jump."""
    out, sent, log, _ = _make()
    for k in range(5):
        out.send(_state(k * 0.1, 2.0 * k * 0.1, 2.0), _state(k * 0.1, 2.0 * k * 0.1, 2.0), autopilot="ardupilot",
                 quality=100)  # fmt: skip
    assert out.reset_counter == 255 and "position_jump" not in log.events
    out.send(_state(0.5, 1.0 + 5.0, 2.0), _state(0.5, 6.0, 2.0), autopilot="ardupilot", quality=100)
    vpe = [m for m in sent if m.get_type() == "VISION_POSITION_ESTIMATE"]
    assert [m.reset_counter for m in vpe] == [255] * 5 + [0]
    assert log.events.count("position_jump") == 1 and out.estimates_sent == 6


def test_discontinuity_and_withhold() -> None:
    """GIVEN a discontinuity THEN the counter goes up and the next estimate is not compared (no jump logged
    for it); a withheld estimate is kept as the last state but sends nothing."""
    out, sent, log, _ = _make()
    out.send(_state(0.0, 0.0, 0.0), _state(0.0, 0.0, 0.0), autopilot="ardupilot", quality=100)
    out.discontinuity()
    out.send(_state(0.1, 50.0, 0.0), _state(0.1, 50.0, 0.0), autopilot="ardupilot", quality=100)
    assert "position_jump" not in log.events and out.reset_counter % 256 == 0  # the encoder sends it mod 256
    n = len(sent)
    st = _state(0.2, 50.0, 0.0)
    out.withhold(st)
    assert len(sent) == n and out.last_state is st and out.estimates_sent == 2


def test_speed_held_above_its_sigma() -> None:
    """GIVEN output.speed_max_sigma_mps 0.5 WHEN the velocity sigma sent is 0.8 m/s THEN no
    VISION_SPEED_ESTIMATE (the position goes on), counted, logged once; back under it the speed resumes."""
    out, sent, log, counters = _make(**{"output.speed_max_sigma_mps": 0.5})
    for k, sig in enumerate((0.1, 0.8, 0.8, 0.1)):
        st = _state(k * 0.1, 0.0, 0.0, vel_sigma_mps=sig)
        out.send(st, st, autopilot="ardupilot", quality=100)
    kinds = [m.get_type() for m in sent]
    assert kinds.count("VISION_POSITION_ESTIMATE") == 4 and kinds.count("VISION_SPEED_ESTIMATE") == 2
    assert counters["vision_speed_held"] == 2
    assert log.events.count("vision_speed_held") == 1 and log.events.count("vision_speed_resumed") == 1
