"""Flight recorder: every MAVLink packet in and out, in a .tlog that pymavlink reads.

Format (MAVProxy/pymavlink telemetry log): for each packet, 8 bytes big-endian UNIX time in
microseconds (the receive or send time), then the raw packet as on the wire. Files are named
``companion-YYYYmmdd-HHMMSS-NNN.tlog`` in the configured folder (:func:`record_folder`: ``auto`` is
systemd's state folder, otherwise a folder given explicitly) and rotated at ``max_bytes``; the
oldest files beyond ``max_files`` are deleted. :meth:`Recorder.flush` is called at least once a second
by the service (and on close), so a crash loses at most about a second.
"""

from __future__ import annotations

import os
import struct
import time
from collections.abc import Mapping
from pathlib import Path
from typing import BinaryIO

_HDR = struct.Struct(">Q")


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
        if self.max_files > 0:
            existing = sorted(self.folder.glob("companion-*.tlog"), key=lambda q: q.stat().st_mtime)
            for old in existing[: max(0, len(existing) - self.max_files)]:
                if old != p:
                    old.unlink(missing_ok=True)

    def write(self, packet: bytes, unix_us: int | None = None) -> None:
        """Record one packet; a failing disk is counted (``errors``), never raised into the service."""
        if self._file is None:
            return
        t = time.time_ns() // 1000 if unix_us is None else unix_us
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
