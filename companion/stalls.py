"""Where a live service's time goes when it is not processing: two cheap monitors whose figures go into the
``service_stop`` log line (docs/operations.md), for an engineer reading a flight's log.

- ``LoopLag``: how late the 20 Hz ticker woke after its sleep, i.e. how long the event loop was busy with
  something else (a burst of input, a blocking write, a collection). ``loop_lag_max_ms``,
  ``loop_lag_p99_ms``, ``loop_stalls_10ms`` (wake-ups later than 10 ms).
- ``GcPauses``: the garbage collector's own pauses (``gc.callbacks``), by generation: ``gc_pauses`` (count),
  ``gc_pause_max_ms``, ``gc_gen2_pauses``.

Neither changes what the service does; both cost well under a microsecond per event.
"""

from __future__ import annotations

import gc
import time
from collections import deque
from typing import Any

__all__ = ["GcPauses", "LoopLag"]

STALL_S = 0.010


class LoopLag:
    def __init__(self, keep: int = 100_000) -> None:
        self._lags_s: deque[float] = deque(maxlen=keep)
        self.stalls = 0
        self.max_s = 0.0

    def add(self, lag_s: float) -> None:
        lag_s = max(0.0, lag_s)
        self._lags_s.append(lag_s)
        self.max_s = max(self.max_s, lag_s)
        if lag_s > STALL_S:
            self.stalls += 1

    def figures(self) -> dict[str, float]:
        if not self._lags_s:
            return {}
        lags = sorted(self._lags_s)
        return {"loop_lag_p99_ms": round(1e3 * lags[min(len(lags) - 1, int(0.99 * len(lags)))], 2),
                "loop_lag_max_ms": round(1e3 * self.max_s, 2), "loop_stalls_10ms": self.stalls}


class GcPauses:
    def __init__(self) -> None:
        self.count = 0
        self.gen2 = 0
        self.max_s = 0.0
        self._t0 = 0.0

    def start(self) -> None:
        if self._callback not in gc.callbacks:
            gc.callbacks.append(self._callback)

    def _callback(self, phase: str, info: dict[str, Any]) -> None:
        if phase == "start":
            self._t0 = time.perf_counter()
            return
        dt = time.perf_counter() - self._t0
        self.count += 1
        self.max_s = max(self.max_s, dt)
        if info.get("generation") == 2:
            self.gen2 += 1

    def stop(self) -> None:
        if self._callback in gc.callbacks:
            gc.callbacks.remove(self._callback)

    def figures(self) -> dict[str, float]:
        return {"gc_pauses": self.count, "gc_gen2_pauses": self.gen2, "gc_pause_max_ms": round(1e3 * self.max_s, 2)}
