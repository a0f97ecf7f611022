"""reset_counter marks jumps, not motion: fast flight without a jump leaves it alone."""

from __future__ import annotations

import math

from tests.replay.test_service_core import Bench
from tests.replay.test_service_peer import T0_US, Flight, Peer


class TestJumpDetection:
    """A position step counts as a jump only where the velocity does not explain it."""

    def test_fast_flight_is_not_a_jump(self) -> None:
        """At 40 m/s (1.3 m between two 30 Hz estimates) reset_counter stays put once running."""
        # GIVEN a vehicle in steady level flight at 40 m/s, above the 1 m jump threshold per estimate
        flight = Flight(vel_ned_mps=(32.0, 24.0, 0.0), yaw_rad=math.atan2(24.0, 32.0))
        bench = Bench(peer=Peer(flight=flight))
        # WHEN the service runs for 20 s
        bench.run(20.0)
        vpe = bench.vpe()
        # THEN estimates flow and reset_counter does not change after the start
        assert len(vpe) > 400
        counters = {m.reset_counter for m in vpe[30:]}
        assert len(counters) == 1

    def test_gnss_jump_after_outage_is_counted(self) -> None:
        """A 30 m GNSS offset taken after an outage increments reset_counter (the autopilot re-aligns)."""
        flight = Flight(outage_us=(T0_US + 10_000_000, T0_US + 20_000_000), gps_offset_after_m=(30.0, 0.0, 0.0))
        bench = Bench(peer=Peer(flight=flight))
        bench.run(45.0)
        vpe = bench.vpe()
        before = vpe[30].reset_counter
        assert vpe[-1].reset_counter > before
