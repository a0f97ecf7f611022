"""The direct-sensor sources the service uses: ``open_source(spec, on_sample=..., log=...)``.

Spec: ``KIND:DEVICE[:BAUD][,key=value...]`` with KIND ``mti``, ``novatel`` or ``nmea``, e.g.
``mti:/dev/ttyUSB0:115200``, ``novatel:/dev/ttyS1:115200,pos_period_s=0.05``,
``nmea:/dev/ttyACM0:9600``. Options may also be passed as keyword arguments of ``open_source``.

Each source's ``run()`` keeps the port open until cancelled (``serialio.run_with_reopen``: reopen
with backoff when the device disappears), configures the device on every (re)open, parses the
stream with the sans-I/O parser and calls ``on_sample`` with:

- ``mti``: ``DeviceImuIncrement`` (the unit's own DeltaQ / DeltaV over each output interval, body FRD;
  ``imu_output=increments``, the default) or ``DeviceImuSample`` (specific force and rate;
  ``imu_output=rates``, and a first-generation unit, which has no increments), and
  ``DeviceAttitudeSample`` (q_ned_from_body) - subclasses of ``ImuIncrement``/``ImuSample``/``AttitudeSample``;
- ``novatel`` / ``nmea``: ``DeviceGnssSample`` (a ``GnssGeodetic``; altitude above MSL).

``t_us`` is host monotonic time (``time.monotonic_ns()//1000``) of validity, from the device's own
clock mapped by ``timing.DeviceClockMapper`` (running minimum offset with drift) minus the frame's
transmission time; the device time and arrival time are kept in the sample's extra fields.
``counters`` merges the parser's, the transport's and the source's own counters.

Set-up, each step with a 1 s acknowledgement timeout (``ack_timeout_s``):

- MTi: GoToConfig (ack 0x31); SetOutputConfiguration (0xC0: PacketCounter, SampleTimeFine,
  Quaternion at ``att_hz``, DeltaQ and DeltaV at ``imu_hz`` (Acceleration and RateOfTurn with
  ``imu_output=rates``), StatusWord) -> ack 0xC1; a
  first-generation unit answers Error 0x42 and gets the legacy set-up instead: SetPeriod,
  SetOutputMode (calibrated + orientation), SetOutputSettings (sample counter, quaternion), then
  ReqConfiguration; finally GoToMeasurement (ack 0x11). Without an acknowledgement the source logs
  a warning and parses whatever the device already streams (a pre-configured unit still works).
  ``setup=0`` skips the set-up altogether.
- NovAtel: ``UNLOGALL``, ``LOG BESTPOSB ONTIME 0.05``, ``LOG BESTVELB ONTIME 0.05``,
  ``LOG PSRDOPB ONCHANGED`` (periods, trigger and binary/ASCII configurable), each waiting for
  ``<OK``.
- NMEA: nothing is sent (receivers are configured with their vendor tools).
"""

from __future__ import annotations

import asyncio
import math
import struct
import time
from collections.abc import Callable
from typing import Any, ClassVar

import numpy as np

from companion.drivers import novatel as nv
from companion.drivers import xbus
from companion.drivers.nmea import NmeaFixAssembler, NmeaParser, NmeaSolution
from companion.drivers.serialio import SerialLink, run_with_reopen
from companion.drivers.timing import (
    DeviceAttitudeSample,
    DeviceBaroSample,
    DeviceClockMapper,
    DeviceGnssSample,
    DeviceImuIncrement,
    DeviceImuSample,
    Unwrapper,
)
from companion.links import LinkError, parse_device
from estimator.baro import pressure_altitude_m
from estimator.imu_deltas import increment
from estimator.types import NAN, ImuIncrement

KINDS = ("mti", "novatel", "nmea")
DEFAULT_BAUD = {"mti": 115200, "novatel": 115200, "nmea": 9600}
GPS_WEEK_S = 604800.0


class SpecError(ValueError):
    """A source spec that cannot be used (unknown kind, bad baud rate, bad option)."""


def parse_spec(spec: str) -> tuple[str, str, int, dict[str, str]]:
    """``KIND:DEVICE[:BAUD][,key=value...]`` -> (kind, device, baud, options)."""
    head, *opts = spec.split(",")
    kind, sep, rest = head.partition(":")
    kind = kind.strip().lower()
    if kind not in KINDS:
        raise SpecError(f"unknown direct sensor kind {kind!r} in {spec!r}; expected one of {', '.join(KINDS)}")
    if not sep or not rest:
        raise SpecError(f"missing device in {spec!r}; expected {kind}:DEVICE[:BAUD]")
    try:
        device, baud = parse_device(rest, url=spec, default_baud=DEFAULT_BAUD[kind],
                                    forms=f"{kind}:DEVICE[:BAUD][,key=value...]")
    except LinkError as exc:
        raise SpecError(str(exc)) from None
    options: dict[str, str] = {}
    for o in opts:
        k, eq, v = o.partition("=")
        if not eq or not k.strip():
            raise SpecError(f"bad option {o!r} in {spec!r}; expected key=value")
        options[k.strip()] = v.strip()
    return kind, device, baud, options


COMMON_RATES = ("imu_rate_hz", "attitude_rate_hz", "gps_rate_hz", "baro_rate_hz")


def check_spec(spec: str) -> None:
    """:class:`SpecError` unless ``spec`` builds a source: kind, device, baud and every option (the
    configuration check; nothing is opened)."""
    open_source(spec, on_sample=lambda _sample: None, log=_NO_LOG)


class _NoLog:
    def __getattr__(self, _name: str) -> Any:
        return lambda *a, **k: None


_NO_LOG = _NoLog()


def open_source(spec: str, *, on_sample: Callable[[object], None], log: Any = None, **options: Any) -> SensorSource:
    """Build the source for ``spec`` (see the module docstring); nothing is opened until ``run()``.

    Keyword options are the source's own (``imu_hz``, ``pos_period_s``, ...; the spec's ``,key=value``
    options win over them) plus four common ones every kind accepts and maps to its own, so a
    caller can pass its configured rates to any source: ``imu_rate_hz``, ``attitude_rate_hz`` and
    ``baro_rate_hz`` (MTi output configuration; 0 = no BaroPressure), ``gps_rate_hz`` (NovAtel
    BESTPOS/BESTVEL period); NMEA ignores them.
    """
    kind, device, baud, spec_opts = parse_spec(spec)
    if log is None:
        import structlog

        log = structlog.get_logger("companion.drivers")
    rates = {k: float(options.pop(k)) for k in COMMON_RATES if options.get(k) is not None}
    for k in COMMON_RATES:
        options.pop(k, None)
    mapped: dict[str, Any] = {}
    if kind == "mti":
        if "imu_rate_hz" in rates:
            mapped["imu_hz"] = rates["imu_rate_hz"]
        if "attitude_rate_hz" in rates:
            mapped["att_hz"] = rates["attitude_rate_hz"]
        if "baro_rate_hz" in rates:
            mapped["baro_hz"] = rates["baro_rate_hz"]
    elif kind == "novatel" and rates.get("gps_rate_hz", 0.0) > 0.0:
        mapped["pos_period_s"] = mapped["vel_period_s"] = 1.0 / rates["gps_rate_hz"]
    opts: dict[str, Any] = {**mapped, **options, **spec_opts}
    cls = {"mti": MtiSource, "novatel": NovatelSource, "nmea": NmeaSource}[kind]
    return cls(device, baud, on_sample=on_sample, log=log, options=opts)


class SensorSource:
    """Base: owns the port (reopen with backoff), the parser and the time mapping."""

    kind = "?"
    OPTION_TYPES: ClassVar[dict[str, type]] = {}

    def __init__(self, device: str, baud: int, *, on_sample: Callable[[object], None], log: Any,
                 options: dict[str, Any]) -> None:  # fmt: skip
        self.device = device
        self.baud = baud
        self.on_sample = on_sample
        self.log = log.bind(source=self.kind, device=device) if hasattr(log, "bind") else log
        self.options = self._typed(options)
        self.source_counters: dict[str, int] = {"samples": 0, "callback_errors": 0}
        self.link_counters: dict[str, int] = {}
        self.configured = False
        self._link: SerialLink | None = None
        self._bytes = 0
        self._frames = 0
        # the flight recorder's tap: every chunk as it arrived (bytes, host µs), b"" when the port (re)opens
        self.on_raw: Callable[[bytes, int], None] | None = None

    def _typed(self, options: dict[str, Any]) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for k, v in options.items():
            t = self.OPTION_TYPES.get(k)
            if t is None:
                raise SpecError(f"unknown option {k!r} for {self.kind}; known: {', '.join(self.OPTION_TYPES)}")
            try:
                out[k] = (v if isinstance(v, bool) else str(v).lower() in ("1", "true", "yes", "on")) \
                    if t is bool else t(v)  # fmt: skip
            except (TypeError, ValueError) as exc:
                raise SpecError(f"bad value {v!r} for option {k!r} of {self.kind}") from exc
        return out

    def opt(self, key: str, default: Any) -> Any:
        return self.options.get(key, default)

    @property
    def counters(self) -> dict[str, int]:
        return {**self.parser_counters(), **self.link_counters, **self.source_counters}

    def parser_counters(self) -> dict[str, int]:
        return {}

    def tx_latency_s(self) -> float:
        """Transmission time of an average frame (10 bits per byte at the baud rate)."""
        if not self._frames:
            return 0.0
        return 10.0 * (self._bytes / self._frames) / self.baud

    def emit(self, sample: object) -> None:
        self.source_counters["samples"] += 1
        try:
            self.on_sample(sample)
        except Exception as exc:  # the service's bug must not kill the port
            self.source_counters["callback_errors"] += 1
            if self.source_counters["callback_errors"] <= 5:
                self.log.warning("on_sample_failed", error=repr(exc))

    async def run(self) -> None:
        """Open, configure, stream samples; reopen with backoff when the device goes. Until cancelled."""
        await run_with_reopen(
            self.device, self.baud, on_data=self.feed, session=self._session, log=self.log,
            counters=self.link_counters, backoff_min_s=float(self.opt("backoff_min_s", 0.1)),
            backoff_max_s=float(self.opt("backoff_max_s", 2.0)), silence_s=float(self.opt("silence_s", 5.0)),
            on_open=self.opened,
        )  # fmt: skip

    def feed(self, chunk: bytes, arrival_us: int) -> None:
        """Bytes from the port, as they arrived (host µs): to the recorder's tap, then the parser. A replay
        of a record calls this with the recorded chunks and gets the same samples."""
        self._tap(chunk, arrival_us)
        self._on_data(chunk, arrival_us)

    def opened(self, arrival_us: int | None = None) -> None:
        """The port was (re)opened: the parser's and the clock mapping's state start again (recorded too)."""
        self._tap(b"", time.monotonic_ns() // 1000 if arrival_us is None else arrival_us)
        self._on_open()

    def _tap(self, chunk: bytes, arrival_us: int) -> None:
        if self.on_raw is None:
            return
        try:
            self.on_raw(chunk, arrival_us)
        except Exception as exc:  # the recorder's trouble must not kill the port
            self.source_counters["callback_errors"] += 1
            if self.source_counters["callback_errors"] <= 5:
                self.log.warning("on_raw_failed", error=repr(exc))

    def _on_open(self) -> None:
        self.configured = False

    async def _session(self, link: SerialLink) -> None:
        self._link = link
        await self.setup(link)

    async def setup(self, link: SerialLink) -> None:
        return None

    def _on_data(self, chunk: bytes, arrival_us: int) -> None:
        raise NotImplementedError


class _AckWaiter:
    """Futures for expected replies, resolved from the parse path."""

    def __init__(self) -> None:
        self._waiting: list[tuple[Callable[[object], bool], asyncio.Future[object]]] = []

    def offer(self, msg: object) -> None:
        for pred, fut in list(self._waiting):
            if not fut.done() and pred(msg):
                fut.set_result(msg)

    async def expect(self, pred: Callable[[object], bool], send: Callable[[], Any], timeout_s: float) -> object | None:
        fut: asyncio.Future[object] = asyncio.get_running_loop().create_future()
        entry = (pred, fut)
        self._waiting.append(entry)
        try:
            await send()
            return await asyncio.wait_for(fut, timeout_s)
        except TimeoutError:
            return None
        finally:
            self._waiting.remove(entry)


# ------------------------------------------------------------------------------------------------
# Xsens MTi
# ------------------------------------------------------------------------------------------------


class MtiSource(SensorSource):
    """Xsens MTi over Xbus: MTData2 (MTi-1/10/100/600 series) or legacy MTData (first generation)."""

    kind = "mti"
    OPTION_TYPES: ClassVar[dict[str, type]] = {
        "imu_hz": float, "att_hz": float, "setup": bool, "ack_timeout_s": float, "format": str,
        "backoff_min_s": float, "backoff_max_s": float, "silence_s": float, "imu_output": str, "baro_hz": float,
    }  # fmt: skip
    IMU_OUTPUTS = ("increments", "rates")

    def __init__(self, *a: Any, **kw: Any) -> None:
        super().__init__(*a, **kw)
        self.parser = xbus.XbusParser()
        self.acks = _AckWaiter()
        self.mapper = DeviceClockMapper()
        self._stf = Unwrapper(1 << 32)
        self._pc = Unwrapper(1 << 16)
        self.source_counters.update({"imu_samples": 0, "imu_increments": 0, "increments_invalid": 0,
                                     "attitude_samples": 0, "attitude_invalid": 0, "clipped": 0,
                                     "xbus_errors": 0, "setup_timeouts": 0, "baro_samples": 0,
                                     "baro_invalid": 0})  # fmt: skip
        # True once the unit refused a configuration naming BaroPressure (it has no barometer): not asked again.
        # BaroPressure is asked for at the option baro_hz (0: not asked), and read whenever it comes
        self.baro_refused = False
        self.generation = "unknown"  # "mk4" (MTData2) or "legacy", learnt from the set-up or the data
        out = str(self.opt("imu_output", "increments")).lower()
        if out not in self.IMU_OUTPUTS:
            raise SpecError(f"bad value {out!r} for option 'imu_output' of mti; one of {', '.join(self.IMU_OUTPUTS)}")
        self.imu_output = out
        # the output interval an increment covers: device time between two consecutive packet counters
        # (a lost packet's interval is not in the next one), the configured rate until measured
        self._inc_last: tuple[int, int] | None = None  # (packet counter, device µs) of the last increment
        self._inc_period_us = 0

    @property
    def imu_hz(self) -> float:
        return float(self.opt("imu_hz", 100.0))

    def parser_counters(self) -> dict[str, int]:
        return dict(self.parser.counters)

    def _on_open(self) -> None:
        super()._on_open()
        self.mapper.reset()
        self._stf.reset()
        self._pc.reset()
        self._inc_last = None

    def _on_data(self, chunk: bytes, arrival_us: int) -> None:
        msgs = self.parser.feed(chunk)
        self._bytes += len(chunk)
        self._frames += len(msgs)
        for m in msgs:
            if isinstance(m, xbus.XbusFrame):
                if m.mid == xbus.MID_ERROR:
                    self.source_counters["xbus_errors"] += 1
                self.acks.offer(m)
            else:
                self._data(m, arrival_us)

    def _data(self, m: xbus.MtData2 | xbus.MtData, arrival_us: int) -> None:
        if isinstance(m, xbus.MtData2):
            self.generation = "mk4"
            if m.sample_time_fine is not None:
                dev_s: float | None = self._stf(m.sample_time_fine) * 1e-4
            elif m.packet_counter is not None:
                dev_s = self._pc(m.packet_counter) / self.imu_hz
            else:
                dev_s = None
            sw = m.status_word
        else:
            self.generation = "legacy"
            dev_s = self._pc(m.sample_counter) / self.imu_hz if m.sample_counter is not None else None
            sw = None
        t_us = self.mapper.map(dev_s, arrival_us, 10.0 * m.nbytes / self.baud)  # minus the frame's transmission
        dev_us = round(dev_s * 1e6) if dev_s is not None else -1
        pc = m.packet_counter if isinstance(m, xbus.MtData2) else m.sample_counter
        pc = -1 if pc is None else pc
        if sw is not None and sw & xbus.STATUS_CLIP_MASK:
            self.source_counters["clipped"] += 1
        counters = self.source_counters
        acc_dev, gyro_dev = m.acc_mps2, m.gyro_radps
        dq_dev = m.delta_q_wxyz if isinstance(m, xbus.MtData2) else None
        dv_dev = m.delta_v_mps if isinstance(m, xbus.MtData2) else None
        if dq_dev is not None and dv_dev is not None:
            # the unit's own increments: the motion of the whole interval (preferred over the rate samples
            # of the same packet, which would count the interval twice)
            inc = self._increment(t_us, dev_us, pc, dq_dev, dv_dev, m.coord)
            if inc is None:
                counters["increments_invalid"] += 1
            else:
                counters["imu_increments"] += 1
                self.emit(DeviceImuIncrement(inc.t_us, inc.acc_body_mps2, inc.gyro_body_radps, inc.dt_us,
                                             inc.dq_body_wxyz, inc.dv_body_mps, device_time_us=dev_us,
                                             arrival_us=arrival_us, packet_counter=pc))  # fmt: skip
        # NaN/inf propagate through the sum
        elif acc_dev is not None and gyro_dev is not None and math.isfinite(sum(acc_dev) + sum(gyro_dev)):
                counters["imu_samples"] += 1
                self.emit(DeviceImuSample(t_us, np.array(xbus.to_frd(acc_dev, m.coord)),
                                          np.array(xbus.to_frd(gyro_dev, m.coord)), device_time_us=dev_us,
                                          arrival_us=arrival_us, packet_counter=pc))  # fmt: skip
        if isinstance(m, xbus.MtData2) and m.baro_pa is not None:
            self._baro(t_us, dev_us, pc, m.baro_pa, arrival_us)
        q_dev: xbus.Quat | None = m.quaternion_wxyz
        if q_dev is None and m.euler_deg is not None:
            q_dev = xbus.euler_deg_to_q(*m.euler_deg)
        if q_dev is None and isinstance(m, xbus.MtData) and m.matrix is not None:
            q_dev = xbus.matrix_to_q(m.matrix)
        if q_dev is not None:
            if sw is not None and not sw & xbus.STATUS_ORIENTATION_VALID:
                self.source_counters["attitude_invalid"] += 1
                return
            q = xbus.q_ned_from_frd(q_dev, m.coord)
            if math.isfinite(q[0]):  # _canon returns all-NaN for a degenerate quaternion
                counters["attitude_samples"] += 1
                self.emit(DeviceAttitudeSample(t_us, np.array(q), device_time_us=dev_us, arrival_us=arrival_us,
                                               packet_counter=pc))  # fmt: skip

    def _baro(self, t_us: int, dev_us: int, pc: int, press_pa: int, arrival_us: int) -> None:
        """BaroPressure (Pa) -> a DeviceBaroSample on the IMU's clock; a pressure no barometer reads (0 from a
        unit without one, outside 10-120 kPa) is counted and dropped."""
        alt_m = pressure_altitude_m(float(press_pa))
        if not math.isfinite(alt_m):
            self.source_counters["baro_invalid"] += 1
            return
        self.source_counters["baro_samples"] += 1
        self.emit(DeviceBaroSample(t_us, alt_m, float(press_pa), device_time_us=dev_us, arrival_us=arrival_us,
                                   packet_counter=pc))  # fmt: skip

    def _increment(self, t_us: int, dev_us: int, pc: int, dq_dev: xbus.Quat, dv_dev: xbus.Vec3,
                   coord: str) -> ImuIncrement | None:  # fmt: skip
        """The increment in body FRD over its output interval, or None when it is not a measurement."""
        period = self._inc_period_us or round(1e6 / max(self.imu_hz, 1e-3))
        last = self._inc_last
        if last is not None and dev_us >= 0 and last[1] >= 0 and pc >= 0 and (pc - last[0]) % 65536 == 1:
            d = dev_us - last[1]
            if 0 < d < 1_000_000:
                self._inc_period_us = period = d
        self._inc_last = (pc, dev_us)
        w, x, y, z = dq_dev
        rx, ry, rz = xbus.to_frd((x, y, z), coord)  # a rotation's axis turns with the frame, as a vector does
        return increment(t_us, period, (w, rx, ry, rz), xbus.to_frd(dv_dev, coord))

    async def _send_expect(self, link: SerialLink, frame: bytes, ack_mids: tuple[int, ...]) -> xbus.XbusFrame | None:
        def pred(m: object) -> bool:
            return isinstance(m, xbus.XbusFrame) and m.mid in ack_mids

        res = await self.acks.expect(pred, lambda: link.write(frame), float(self.opt("ack_timeout_s", 1.0)))
        return res if isinstance(res, xbus.XbusFrame) else None

    async def setup(self, link: SerialLink) -> None:
        if not self.opt("setup", True):
            return
        log = self.log
        ack = await self._send_expect(link, xbus.build_frame(xbus.MID_GOTO_CONFIG), (xbus.MID_GOTO_CONFIG_ACK,))
        if ack is None:
            self.source_counters["setup_timeouts"] += 1
            log.warning("mti_no_ack", step="GoToConfig", action="parsing whatever the device streams")
            return
        imu_hz = self.imu_hz
        att_hz = float(self.opt("att_hz", imu_hz))
        fmt = str(self.opt("format", "auto")).lower()
        legacy = fmt == "legacy"
        baro_hz = float(self.opt("baro_hz", 0.0))
        if not legacy:
            every = xbus.FREQ_EVERY_PACKET
            inertial = (xbus.XDI_DELTA_Q, xbus.XDI_DELTA_V) if self.imu_output == "increments" else \
                (xbus.XDI_ACCELERATION, xbus.XDI_RATE_OF_TURN)  # fmt: skip
            items = [(xbus.XDI_PACKET_COUNTER, every), (xbus.XDI_SAMPLE_TIME_FINE, every),
                     (xbus.XDI_QUATERNION, round(att_hz)), (inertial[0], round(imu_hz)),
                     (inertial[1], round(imu_hz)), (xbus.XDI_STATUS_WORD, every)]  # fmt: skip
            baro = baro_hz > 0.0 and not self.baro_refused
            if baro:
                items.append((xbus.XDI_BARO_PRESSURE, max(1, round(baro_hz))))
            rep = await self._send_expect(link, xbus.build_output_configuration(items),
                                          (xbus.MID_SET_OUTPUT_CONFIGURATION + 1, xbus.MID_ERROR))  # fmt: skip
            if baro and rep is not None and rep.mid == xbus.MID_ERROR:
                # an MTi-1/2/3 has no barometer and refuses the whole configuration: once more without it,
                # before taking the error for a first-generation unit
                self.baro_refused = True
                log.warning("mti_no_barometer", action="configured without BaroPressure; no barometer from "
                            "this unit", code=rep.error_code)
                items.pop()
                rep = await self._send_expect(link, xbus.build_output_configuration(items),
                                              (xbus.MID_SET_OUTPUT_CONFIGURATION + 1, xbus.MID_ERROR))  # fmt: skip
            if rep is None:
                self.source_counters["setup_timeouts"] += 1
                log.warning("mti_no_ack", step="SetOutputConfiguration")
            elif rep.mid == xbus.MID_ERROR:
                if fmt == "mk4":
                    log.warning("mti_error", step="SetOutputConfiguration", code=rep.error_code)
                else:
                    legacy = True  # a first-generation unit: no MTData2
            else:
                self.generation = "mk4"
        if legacy:
            await self._setup_legacy(link, imu_hz)
        ack = await self._send_expect(link, xbus.build_frame(xbus.MID_GOTO_MEASUREMENT),
                                      (xbus.MID_GOTO_MEASUREMENT_ACK,))  # fmt: skip
        if ack is None:
            self.source_counters["setup_timeouts"] += 1
            log.warning("mti_no_ack", step="GoToMeasurement")
            return
        self.configured = True
        log.info("mti_configured", generation=self.generation, imu_hz=imu_hz, att_hz=att_hz,
                 imu_output="rates" if self.generation == "legacy" else self.imu_output,
                 baro_hz=baro_hz if self.generation == "mk4" and not self.baro_refused else 0.0)

    async def _setup_legacy(self, link: SerialLink, imu_hz: float) -> None:
        mode, settings = xbus.LEGACY_DEFAULT_MODE, xbus.LEGACY_DEFAULT_SETTINGS
        period = max(1, min(0xFFFF, round(xbus.LEGACY_PERIOD_CLOCK_HZ / imu_hz)))
        steps = [(xbus.MID_SET_PERIOD, struct.pack(">H", period)), (xbus.MID_SET_OUTPUT_MODE, struct.pack(">H", mode)),
                 (xbus.MID_SET_OUTPUT_SETTINGS, struct.pack(">I", settings))]  # fmt: skip
        for mid, payload in steps:
            rep = await self._send_expect(link, xbus.build_frame(mid, payload), (mid + 1, xbus.MID_ERROR))
            if rep is None or rep.mid == xbus.MID_ERROR:
                self.source_counters["setup_timeouts" if rep is None else "xbus_errors"] += 0 if rep else 1
                self.log.warning("mti_legacy_setup", step=f"0x{mid:02X}",
                                 error=None if rep is None else rep.error_code)  # fmt: skip
        self.parser.legacy_mode, self.parser.legacy_settings = mode, settings
        rep = await self._send_expect(link, xbus.build_frame(xbus.MID_REQ_CONFIGURATION), (xbus.MID_CONFIGURATION,))
        if rep is not None:
            cfg = xbus.parse_configuration(rep.payload)
            if cfg is not None and cfg.period:
                self.options["imu_hz"] = cfg.rate_hz
        self.generation = "legacy"


# ------------------------------------------------------------------------------------------------
# NovAtel
# ------------------------------------------------------------------------------------------------


def _gnss_from_novatel(sol: nv.NovatelSolution, t_us: int, arrival_us: int) -> DeviceGnssSample:
    p, v = sol.pos, sol.vel
    h_acc = math.sqrt(0.5 * (p.lat_sd_m**2 + p.lon_sd_m**2))
    vel = None
    age_s = 0.0
    fix = p.fix_type
    if v is not None and v.sol_status == 0 and v.vel_type != 0:
        vel = np.array(v.vel_ned_mps)
        age_s = max(0.0, v.latency_s)
    return DeviceGnssSample(
        t_us, p.lat_deg, p.lon_deg, p.hgt_msl_m, vel, fix, hdop=sol.hdop, vdop=sol.vdop, h_acc_m=h_acc,
        v_acc_m=p.hgt_sd_m, vel_acc_mps=NAN, num_sats=p.num_soln_svs, age_s=age_s,
        gps_week=p.header.gps_week, gps_tow_ms=p.header.gps_ms, arrival_us=arrival_us,
    )  # fmt: skip


def _is_response(m: object) -> bool:
    return isinstance(m, nv.Response)


def _sender(link: SerialLink, data: bytes) -> Callable[[], Any]:
    return lambda: link.write(data)


class NovatelSource(SensorSource):
    """NovAtel OEM4/OEMV (RT-2) card: BESTPOS + BESTVEL (+ PSRDOP) -> ``DeviceGnssSample``."""

    kind = "novatel"
    OPTION_TYPES: ClassVar[dict[str, type]] = {
        "pos_period_s": float, "vel_period_s": float, "dop": str, "binary": bool, "setup": bool,
        "ack_timeout_s": float, "port": str, "backoff_min_s": float, "backoff_max_s": float, "silence_s": float,
    }  # fmt: skip

    def __init__(self, *a: Any, **kw: Any) -> None:
        super().__init__(*a, **kw)
        self.parser = nv.NovatelParser()
        self.assembler = nv.NovatelFixAssembler()
        self.acks = _AckWaiter()
        self.mapper = DeviceClockMapper()
        self.source_counters.update({"fixes": 0, "setup_timeouts": 0, "command_errors": 0})

    def parser_counters(self) -> dict[str, int]:
        return {**self.parser.counters, **self.assembler.counters}

    def _on_open(self) -> None:
        super()._on_open()
        self.mapper.reset()

    def _on_data(self, chunk: bytes, arrival_us: int) -> None:
        recs = self.parser.feed(chunk)
        self._bytes += len(chunk)
        self._frames += len(recs)
        for r in recs:
            if isinstance(r, nv.Response):
                if not r.ok:
                    self.source_counters["command_errors"] += 1
                self.acks.offer(r)
                continue
            for sol in self.assembler.push(r):
                # the epoch is complete at the end of its BESTVEL: both logs' transmission time
                nbytes = sol.pos.nbytes + (sol.vel.nbytes if sol.vel is not None else 0)
                t_us = self.mapper.map(sol.pos.header.gps_time_s, arrival_us, 10.0 * nbytes / self.baud)
                self.source_counters["fixes"] += 1
                self.emit(_gnss_from_novatel(sol, t_us, arrival_us))

    async def setup(self, link: SerialLink) -> None:
        if not self.opt("setup", True):
            return
        cmds = nv.commands(pos_period_s=float(self.opt("pos_period_s", 0.05)),
                           vel_period_s=float(self.opt("vel_period_s", 0.05)), dop=str(self.opt("dop", "onchanged")),
                           binary=bool(self.opt("binary", True)), port=str(self.opt("port", "")))  # fmt: skip
        timeout = float(self.opt("ack_timeout_s", 1.0))
        ok = True
        for cmd in cmds:
            rep = await self.acks.expect(_is_response, _sender(link, cmd), timeout)
            if rep is None:
                self.source_counters["setup_timeouts"] += 1
                self.log.warning("novatel_no_ack", command=cmd.decode().strip(),
                                 action="parsing whatever the receiver streams")  # fmt: skip
                return
            if isinstance(rep, nv.Response) and not rep.ok:
                ok = False
                self.log.warning("novatel_command_rejected", command=cmd.decode().strip(), reply=rep.text)
        self.configured = ok
        self.log.info("novatel_configured", ok=ok)


# ------------------------------------------------------------------------------------------------
# NMEA
# ------------------------------------------------------------------------------------------------


class NmeaSource(SensorSource):
    """An NMEA 0183 receiver (GGA/GSA/GST/RMC/VTG) -> ``DeviceGnssSample``."""

    kind = "nmea"
    OPTION_TYPES: ClassVar[dict[str, type]] = {
        "require_checksum": bool, "backoff_min_s": float, "backoff_max_s": float, "silence_s": float,
    }  # fmt: skip
    DAY_MS = 86_400_000

    def __init__(self, *a: Any, **kw: Any) -> None:
        super().__init__(*a, **kw)
        self.parser = NmeaParser(require_checksum=bool(self.opt("require_checksum", True)))
        self.assembler = NmeaFixAssembler()
        self.mapper = DeviceClockMapper()
        self._tod = Unwrapper(self.DAY_MS)
        self.source_counters.update({"fixes": 0})

    def parser_counters(self) -> dict[str, int]:
        return {**self.parser.counters, **self.assembler.counters}

    def _on_open(self) -> None:
        super()._on_open()
        self.mapper.reset()
        self._tod.reset()

    async def setup(self, link: SerialLink) -> None:
        self.configured = True  # nothing to send: NMEA receivers are set up with their vendors' tools

    def _on_data(self, chunk: bytes, arrival_us: int) -> None:
        sentences = self.parser.feed(chunk)
        self._bytes += len(chunk)
        self._frames += len(sentences)
        for s in sentences:
            for sol in self.assembler.push(s):
                self.source_counters["fixes"] += 1
                self.emit(self._sample(sol, arrival_us))

    def _sample(self, sol: NmeaSolution, arrival_us: int) -> DeviceGnssSample:
        dev_s = self._tod(sol.tod_ms) * 1e-3 if sol.tod_ms is not None else None
        # the epoch is complete only after its last sentence: count ~3 sentences of transmission
        t_us = self.mapper.map(dev_s, arrival_us, 3.0 * self.tx_latency_s())
        vel = np.array(sol.vel_ned_mps) if sol.vel_ned_mps is not None else None
        return DeviceGnssSample(
            t_us, sol.lat_deg, sol.lon_deg, sol.alt_msl_m, vel, sol.fix_type, hdop=sol.hdop, vdop=sol.vdop,
            h_acc_m=sol.h_acc_m, v_acc_m=sol.v_acc_m, num_sats=sol.num_sats,
            utc_tod_ms=-1 if sol.tod_ms is None else sol.tod_ms, arrival_us=arrival_us,
        )  # fmt: skip
