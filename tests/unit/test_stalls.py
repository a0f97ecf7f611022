"""The service's stall monitors (companion/stalls.py): what they report is what happened."""

from __future__ import annotations

import gc

from companion.stalls import GcPauses, LoopLag


def test_loop_lag_figures() -> None:
    """GIVEN 99 on-time wake-ups and one 40 ms late WHEN reported THEN one stall, max 40 ms, negative lag
    (a timer firing early) counted as 0."""
    lag = LoopLag()
    for _ in range(98):
        lag.add(0.0005)
    lag.add(-0.001)
    lag.add(0.040)
    f = lag.figures()
    assert f["loop_stalls_10ms"] == 1 and f["loop_lag_max_ms"] == 40.0
    assert f["loop_lag_p99_ms"] == 40.0  # the 99th of 100 sorted lags is the late one
    assert LoopLag().figures() == {}


def test_gc_pauses_counted_while_started() -> None:
    """GIVEN the monitor started WHEN two full collections run THEN two gen-2 pauses are counted; after stop
    nothing more is, and its callback is gone."""
    g = GcPauses()
    g.start()
    g.start()  # idempotent: one callback
    try:
        gc.collect()
        gc.collect()
    finally:
        g.stop()
    f = g.figures()
    assert f["gc_gen2_pauses"] == 2 and f["gc_pauses"] >= 2 and f["gc_pause_max_ms"] >= 0.0
    gc.collect()
    assert g.figures()["gc_gen2_pauses"] == 2 and g._callback not in gc.callbacks
