"""What goes to the autopilot with each estimate, once the core has decided to send one: the jump rule
(``reset_counter``), the VISION_SPEED_ESTIMATE hold, and the encoding (companion.mavio.Encoder). A part of the
service core (companion/service.py), sans-I/O like it. The core keeps the *when* (the output rate on sensor
time, the safety net's verdict, PX4's hold beside healthy GNSS); this part the *what*.

- ``reset_counter`` (VISION_POSITION_ESTIMATE / ODOMETRY) tells the autopilot that a step in our position is
  a reset, not a measurement: it increments at every ``discontinuity()`` (the filter restarted, was reset,
  vouching resumed after a silence) and when the position moved more than ``output.jump_reset_m`` beyond
  what the velocity explains between two estimates sent (a plane at 20 m/s moves 0.7 m between two 30 Hz
  estimates without any jump). It wraps at 256; a restarted service starts from a per-start value.
- VISION_SPEED_ESTIMATE is held back while the horizontal velocity sigma sent exceeds
  ``output.speed_max_sigma_mps``: ArduPilot fuses it at VISO_VEL_M_NSE whatever covariance it carries
  (the position, whose covariance it does read, goes on). Logged at each change, counted per estimate.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import numpy as np

from companion.config import Config
from companion.mavio import Encoder, Outputs
from estimator.integrity import horizontal_sigma
from estimator.types import FloatArray, NavState

__all__ = ["EstimateOutput"]


class EstimateOutput:
    """The estimates sent (module docstring). ``last_state``: the last estimate made, sent or withheld."""

    def __init__(self, cfg: Config, enc: Encoder, *, emit: Callable[[str, Any], None], log: Any, counters: Any,
                 reset_counter_start: int = 0) -> None:  # fmt: skip
        self._cfg = cfg
        self._enc = enc
        self._emit = emit
        self._log = log
        self._counters = counters
        self.reset_counter = int(reset_counter_start) % 256
        self.last_state: NavState | None = None
        self.estimates_sent = 0
        self._last_pos: FloatArray | None = None
        self._last_tv: tuple[int, FloatArray] = (0, np.zeros(3))
        self._speed_held = False

    def discontinuity(self) -> None:
        """The next estimate is a reset (the filter restarted or was reset, or vouching resumed)."""
        self.reset_counter += 1
        self._last_pos = None

    def withhold(self, st: NavState) -> None:
        """An estimate made but not sent (the autopilot is told nothing): the next one sent is not compared."""
        self.last_state = st
        self._last_pos = None

    def send(self, st: NavState, sent: NavState, *, autopilot: str, quality: int) -> None:
        """Send the estimate ``sent`` (``st`` as the filter has it, ``sent`` with the safety net's inflated
        covariance); ``autopilot`` "px4" or "ardupilot" chooses the frames (companion.mavio.Outputs)."""
        cfg = self._cfg
        if self._last_pos is not None:
            last_t, last_vel = self._last_tv
            dt_s = (st.t_us - last_t) * 1e-6
            unexplained = st.pos_ned_m - self._last_pos - 0.5 * (st.vel_ned_mps + last_vel) * dt_s
            jump_m = float(np.linalg.norm(unexplained))
            if jump_m > float(cfg["output.jump_reset_m"]):
                self.reset_counter += 1
                self._log.warning("position_jump", reset_counter=self.reset_counter, jump_m=round(jump_m, 2))
        self._last_pos = st.pos_ned_m.copy()
        self._last_tv = (st.t_us, st.vel_ned_mps.copy())
        self.last_state = st
        out = Outputs(
            vision_position=bool(cfg["output.vision_position"]),
            vision_speed=bool(cfg["output.vision_speed"]),
            odometry=bool(cfg["output.odometry"]),
            autopilot=autopilot,
            att_sigma_floor_rad=float(cfg["output.attitude_sigma_floor_rad"]),
        )
        speed_max = float(cfg["output.speed_max_sigma_mps"])
        if out.vision_speed and speed_max > 0.0:
            vel_sigma_mps = horizontal_sigma(sent.vel_cov_ned_m2ps2)
            held = vel_sigma_mps > speed_max
            if held != self._speed_held:
                self._speed_held = held
                self._log.info("vision_speed_held" if held else "vision_speed_resumed",
                               vel_sigma_mps=round(vel_sigma_mps, 2), limit_mps=speed_max)
            if held:
                self._counters["vision_speed_held"] += 1
                out = dataclasses.replace(out, vision_speed=False)
        for m in self._enc.estimate(sent, self.reset_counter, out, quality):
            self._emit("autopilot", m)
        self.estimates_sent += 1
