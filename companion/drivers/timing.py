"""Device time -> host monotonic time: one consistent time base for direct serial sensors.

Every sample a serial device sends carries (a) the host's arrival time, ``time.monotonic_ns()//1000``
read when the bytes came out of the port, and, where the device gives one, (b) the device's own
sample time: Xsens MTi SampleTimeFine (10 kHz ticks) or packet counter x period, NovAtel GPS week and
milliseconds, NMEA UTC time of day. Arrival times jitter (USB-serial latency, scheduler, the event
loop being busy); device times do not. The estimator needs neither jitter nor two clocks, so each
device clock is mapped onto host monotonic time with a **running minimum offset with drift**:

    offset_k = min(arrival_k - device_k,  offset_{k-1} + rho * (device_k - device_{k-1}))
    t_host_k = device_k + offset_k - latency

- Arrival can only be *late* (transmission, buffering), never early, so the smallest
  ``arrival - device`` seen is the best estimate of the clock offset plus the constant part of the
  latency; the minimum rejects all jitter.
- Clocks drift (crystals differ by tens of ppm). If the device clock runs fast, ``arrival - device``
  decreases and the minimum follows at once. If it runs slow, the offset must be allowed to grow: it
  creeps up at ``rho`` (default 200 ppm, larger than any crystal's error) until a new
  low-latency arrival pins it again. The error added by the creep is at most ``rho`` times the time
  between two low-latency arrivals (200 ppm x 1 s = 0.2 ms).
- ``latency`` is the known part that the minimum cannot see because it is present in every arrival:
  the frame's transmission time on the wire (bytes x 10 / baud) plus any device-declared latency
  (NovAtel BESTVEL's latency field). It is subtracted, so ``t_host`` is the time of validity.
- A device reset, a counter jump or a clock step is detected when the mapped time disagrees with the
  arrival by more than ``resync_s`` (default 0.5 s) in either direction, or device time goes
  backwards: the mapper restarts from the current arrival (counted in ``resyncs``).
- The mapped time is never later than the arrival (a sample cannot be used before it arrived), and
  strictly increases while the device time does (a burst of frames in one read at start-up, before
  the minimum has settled, would otherwise map several samples onto the same arrival time).

Without any device time (a device that sends none) the arrival time minus latency is used as is.
Device counters are unwrapped here (``Unwrapper``) so ``device_s`` is monotonic.
"""

from __future__ import annotations

from dataclasses import dataclass

from estimator.types import AttitudeSample, BaroSample, GnssGeodetic, ImuIncrement, ImuSample

DEFAULT_DRIFT_PPM = 200.0
DEFAULT_RESYNC_S = 0.5


class Unwrapper:
    """Unwraps a counter that wraps at ``modulus`` into a monotonic integer."""

    __slots__ = ("_last", "_turns", "modulus")

    def __init__(self, modulus: int) -> None:
        self.modulus = modulus
        self._last: int | None = None
        self._turns = 0

    def __call__(self, raw: int) -> int:
        if self._last is not None and raw < self._last and self._last - raw > self.modulus // 2:
            self._turns += 1
        self._last = raw
        return raw + self._turns * self.modulus

    def reset(self) -> None:
        self._last = None
        self._turns = 0


class DeviceClockMapper:
    """Maps a device clock (seconds) onto host monotonic microseconds (see the module docstring)."""

    __slots__ = ("_last_device_s", "_last_t_us", "_offset_s", "drift", "resync_s", "resyncs", "samples")

    def __init__(self, *, drift_ppm: float = DEFAULT_DRIFT_PPM, resync_s: float = DEFAULT_RESYNC_S) -> None:
        self.drift = drift_ppm * 1e-6
        self.resync_s = resync_s
        self._offset_s: float | None = None
        self._last_device_s = 0.0
        self._last_t_us: int | None = None
        self.resyncs = 0
        self.samples = 0

    @property
    def offset_s(self) -> float | None:
        """Current estimate of host minus device time (s), None before the first sample."""
        return self._offset_s

    def map(self, device_s: float | None, arrival_us: int, latency_s: float = 0.0) -> int:
        """Host time (us) of validity of a sample with device time ``device_s`` that arrived at ``arrival_us``."""
        arrival_s = arrival_us * 1e-6
        self.samples += 1
        if device_s is None:
            return arrival_us - round(latency_s * 1e6)
        raw = arrival_s - device_s
        off = self._offset_s
        last_t = self._last_t_us
        if off is None or device_s < self._last_device_s:
            off = raw
            if self._offset_s is not None:
                self.resyncs += 1
            last_t = None
        else:
            off = min(raw, off + self.drift * (device_s - self._last_device_s))
            if raw - off > self.resync_s:  # the device clock jumped back relative to the host
                off = raw
                self.resyncs += 1
                last_t = None
        self._offset_s = off
        self._last_device_s = device_s
        t_us = min(round((device_s + off - latency_s) * 1e6), arrival_us)
        if last_t is not None and t_us <= last_t:
            t_us = last_t + 1  # strictly increasing while the minimum settles (bursts at start-up)
        self._last_t_us = t_us
        return t_us

    def reset(self) -> None:
        """Forget the offset (e.g. after the port was reopened: the device may have restarted)."""
        self._offset_s = None
        self._last_device_s = 0.0
        self._last_t_us = None


# --- samples with their device time -----------------------------------------------------------------
# Subclasses of the shared types: the service and the estimator use them as ImuSample etc.
# (isinstance holds); the extra fields keep the device's own time and the raw arrival time so the
# mapping can be audited or re-estimated offline.


@dataclass(frozen=True, slots=True)
class DeviceImuSample(ImuSample):
    """An ImuSample from a direct serial IMU; ``t_us`` is host monotonic (mapped device time)."""

    device_time_us: int = -1  # device sample time (MTi SampleTimeFine x 100), -1 when none
    arrival_us: int = -1  # host monotonic arrival of the frame
    packet_counter: int = -1


@dataclass(frozen=True, slots=True)
class DeviceImuIncrement(ImuIncrement):
    """An ImuIncrement (the unit's DeltaQ / DeltaV) from a direct serial IMU; ``t_us`` is host monotonic."""

    device_time_us: int = -1
    arrival_us: int = -1
    packet_counter: int = -1


@dataclass(frozen=True, slots=True)
class DeviceAttitudeSample(AttitudeSample):
    """An AttitudeSample from a direct serial AHRS; ``t_us`` is host monotonic."""

    device_time_us: int = -1
    arrival_us: int = -1
    packet_counter: int = -1


@dataclass(frozen=True, slots=True)
class DeviceBaroSample(BaroSample):
    """A BaroSample from a direct serial sensor's barometer (the MTi's BaroPressure); ``t_us`` is host
    monotonic. ``press_pa`` is the pressure it sent, ``alt_m`` its ISA pressure altitude."""

    press_pa: float = float("nan")
    device_time_us: int = -1
    arrival_us: int = -1
    packet_counter: int = -1


@dataclass(frozen=True, slots=True)
class DeviceGnssSample(GnssGeodetic):
    """A GnssGeodetic from a direct serial receiver; ``t_us`` is host monotonic.

    ``gps_week``/``gps_tow_ms`` are the receiver's time of the solution (-1 when unknown, e.g. NMEA,
    which only gives ``utc_tod_ms``, the UTC time of day).
    """

    gps_week: int = -1
    gps_tow_ms: int = -1
    utc_tod_ms: int = -1
    arrival_us: int = -1
