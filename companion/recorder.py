"""Flight recorder: every MAVLink packet in and out, in a .tlog that pymavlink reads.

Format (MAVProxy/pymavlink telemetry log): for each packet, 8 bytes big-endian UNIX time in
microseconds (the receive or send time), then the raw packet as on the wire. Files are named
``companion-YYYYmmdd-HHMMSS-NNN.tlog`` in the configured folder (:func:`record_folder`: ``auto`` is
systemd's state folder, otherwise a folder given explicitly) and rotated at ``max_bytes``; the
oldest files beyond ``max_files`` are deleted. :meth:`Recorder.flush` is called at least once a second
by the service (and on close), so a crash loses at most about a second.

The time stamps are the service's own host clock (``time.monotonic``, the clock every ``host_us`` of the
service is on) plus one constant offset to UNIX time taken when the recorder starts: steady (never steps
with NTP) and, through the offset, exactly the host times the service worked with. The offset is written
beside each file in ``companion-...-NNN.clock.json`` (``{"unix_minus_host_us": K}``), so a re-run of the
record (``sitl.offline.rerun_record``) gives the core the same host times it had in flight.
The bytes of a direct serial sensor (MTi, NovAtel, NMEA) are recorded as SERIAL_CONTROL messages from the
companion (``device`` = :data:`SERIAL_DEVICE` of the sensor kind, flag REPLY, up to 70 bytes each), stamped
with their arrival time, so such a flight can be replayed through the same parsers.
"""

from __future__ import annotations

import json
import os
import struct
import time
from collections.abc import Mapping
from pathlib import Path
from typing import BinaryIO

_HDR = struct.Struct(">Q")
# SERIAL_CONTROL.device of a direct sensor's recorded bytes (SERIAL_CONTROL_DEV_SERIAL0 + n)
SERIAL_DEVICE = {"mti": 100, "novatel": 101, "nmea": 102}


def clock_sidecar(tlog: Path) -> Path:
    """The file that carries a record's UNIX-minus-host-clock offset (``unix_minus_host_us``)."""
    return tlog.with_suffix(".clock.json")


class RecordFolderError(ValueError):
    """``recorder.folder`` names no folder this run can use."""


def record_folder(setting: str, env: Mapping[str, str] = os.environ) -> Path:
    """The flight-record folder of ``recorder.folder``: ``auto`` = ``$STATE_DIRECTORY`` (its first entry;
    systemd's ``StateDirectory=companion`` sets it to /var/lib/companion), else the folder given. ``auto``
    outside systemd and an empty setting are errors: a record never lands silently in the current folder
    (a developer's source checkout)."""
    text = setting.strip()
    if text == "auto":
        state = env.get("STATE_DIRECTORY", "").split(":")[0].strip()
        if state:
            return Path(state)
        raise RecordFolderError(
            "recorder.folder = 'auto' is $STATE_DIRECTORY, which systemd sets for the service "
            "(StateDirectory=companion: /var/lib/companion) and nothing else does; outside systemd give the "
            "folder (--record-dir DIR or [recorder] folder) or do not record (--no-record)"
        )
    if not text:
        raise RecordFolderError("recorder.folder = '': expected 'auto' or a folder (or --no-record)")
    return Path(text).expanduser()


class Recorder:
    def __init__(self, folder: str | Path, max_bytes: int = 64 << 20, max_files: int = 0) -> None:
        self.folder = Path(folder)
        self.max_bytes = max(1024, int(max_bytes))
        self.max_files = max_files
        self.folder.mkdir(parents=True, exist_ok=True)
        self._file: BinaryIO | None = None
        self._size = 0
        self._serial = 0
        self.packets = 0
        self.bytes = 0
        self.errors = 0
        self.files: list[Path] = []
        self._stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime())
        # UNIX time minus the host monotonic clock, once: every stamp is host time + this (steady)
        self.unix_minus_host_us = time.time_ns() // 1000 - time.monotonic_ns() // 1000
        self._open()

    @property
    def path(self) -> Path | None:
        return self.files[-1] if self.files else None

    def _open(self) -> None:
        while True:
            p = self.folder / f"companion-{self._stamp}-{self._serial:03d}.tlog"
            self._serial += 1
            if not p.exists():
                break
        self._file = open(p, "wb")  # noqa: SIM115 - kept open across calls, closed in close()
        self._size = 0
        self.files.append(p)
        try:
            clock_sidecar(p).write_text(json.dumps({"unix_minus_host_us": self.unix_minus_host_us,
                                                    "host_clock": "CLOCK_MONOTONIC"}) + "\n")
        except OSError:
            self.errors += 1
        if self.max_files > 0:
            existing = sorted(self.folder.glob("companion-*.tlog"), key=lambda q: q.stat().st_mtime)
            for old in existing[: max(0, len(existing) - self.max_files)]:
                if old != p:
                    old.unlink(missing_ok=True)
                    clock_sidecar(old).unlink(missing_ok=True)

    def write(self, packet: bytes, unix_us: int | None = None, host_us: int | None = None) -> None:
        """Record one packet, stamped ``unix_us``, or host time ``host_us`` (the service's monotonic µs, e.g.
        a packet's arrival) on the record's clock, or now; a failing disk is counted (``errors``), never
        raised into the service."""
        if self._file is None:
            return
        if unix_us is not None:
            t = unix_us
        else:
            t = (time.monotonic_ns() // 1000 if host_us is None else host_us) + self.unix_minus_host_us
        try:
            self._file.write(_HDR.pack(t) + packet)
            n = _HDR.size + len(packet)
            self._size += n
            self.bytes += n
            self.packets += 1
            if self._size >= self.max_bytes:
                self._file.close()
                self._open()
        except (OSError, ValueError):  # disk full, or the file could not be reopened at rotation
            self.errors += 1

    def flush(self) -> None:
        if self._file is not None:
            try:
                self._file.flush()
            except (OSError, ValueError):
                self.errors += 1

    def close(self) -> None:
        if self._file is not None:
            try:
                self._file.flush()
                self._file.close()
            except OSError:
                self.errors += 1
            self._file = None
