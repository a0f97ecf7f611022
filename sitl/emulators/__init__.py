"""Serial device emulators on pseudo-terminals: Xsens MTi, NovAtel OEMV (RT-2), NMEA receivers.

They turn simulated samples (``ImuSample``, ``AttitudeSample``, ``GnssGeodetic``) into the byte
streams the devices produce and answer the configuration commands as the devices do; the drivers
open them through pyserial exactly as they would open ``/dev/ttyUSB0``.
"""

from sitl.emulators.mti import MtiEmulator
from sitl.emulators.nmea import NmeaEmulator
from sitl.emulators.novatel import NovatelEmulator
from sitl.emulators.pty import PtyEmulator

__all__ = ["MtiEmulator", "NmeaEmulator", "NovatelEmulator", "PtyEmulator"]
