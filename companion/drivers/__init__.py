"""Direct serial sensors: Xsens MTi (Xbus), NovAtel OEM4/OEMV (RT-2), NMEA 0183 receivers.

- ``xbus``, ``novatel``, ``nmea``: sans-I/O parsers, ``feed(bytes) -> list[record]``, frozen
  dataclasses out, counters for everything rejected; they never raise on bad input.
- ``timing``: device time -> host monotonic time (running minimum offset with drift) and the
  sample subclasses that carry the device's own time.
- ``serialio``: the asyncio serial transport (pyserial open in a thread, fd read with add_reader,
  writes with back-pressure, reopen with backoff).
- ``sources``: ``open_source("mti:/dev/ttyUSB0:115200", on_sample=..., log=...)`` for the service.
"""

from companion.drivers.sources import SensorSource, SpecError, open_source, parse_spec

__all__ = ["SensorSource", "SpecError", "open_source", "parse_spec"]
