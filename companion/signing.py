"""MAVLink 2 message signing for one link: the key file, signing outgoing frames, checking incoming ones.

The algorithm is the MAVLink 2 one (the same as pymavlink's ``MAVLinkSigning``): a signed frame has
``incompat_flags`` bit 0 set and 13 bytes appended, ``link_id`` (1), ``timestamp`` (6, little-endian,
units of 10 us since 2015-01-01 00:00:00 UTC) and the first 6 bytes of
``sha256(secret_key + header + payload + crc + link_id + timestamp)``.

Incoming frames are checked here rather than by pymavlink's parser because pymavlink records a new
stream's timestamp *before* it compares the signature, so one forged frame with a far-future
timestamp would make every later genuine frame of that stream look like a replay. Here a timestamp
is remembered only once the signature is good. Replay protection follows the MAVLink spec: per
stream ``(link_id, sysid, compid)`` the timestamp must increase, and a new stream must not be more
than one minute behind the newest timestamp known (our clock or any good frame seen).

The key never leaves this module's objects: it is not in their ``repr``, not in any error message,
not in the configuration (only the file's path is).

Key file formats (``security.signing_key_format``):

- ``passphrase`` (default): the file holds a passphrase (one line; the trailing newline is
  ignored); the key is ``sha256(passphrase)``, exactly as MAVProxy's ``signing setup <passphrase>``
  and QGroundControl's signing key field derive it, so the same passphrase works on all three.
- ``raw``: the file holds exactly the 32 key bytes.

The file must be a regular file that neither group nor others can access (``chmod 600``).

Across a restart (``security.signing_state_folder``) the newest timestamps are kept in a small JSON
file per link (``signing-<link>.json``, mode 600, written atomically; no key material): without it a
frame captured in the minute before a restart would be accepted once more after it, and a companion
whose clock starts behind (no RTC) would sign with timestamps its peers take for replays.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import os
import stat
import struct
import time
from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path

from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.mavio import crc_extra as _crc_extra

SIGNING_EPOCH_UNIX_S = 1_420_070_400  # 2015-01-01T00:00:00Z
SIGNATURE_LEN = 13
IFLAG_SIGNED = 0x01
NEW_STREAM_WINDOW = 60 * 100_000  # a new stream may be at most 1 min (in 10 us units) behind
MAX_KEY_FILE_BYTES = 4096

# What an unsigned frame may be when signing is required: harmless link-level messages only. They are
# counted and handed to no one: not routed to the autopilot (an unsigned GCS HEARTBEAT forwarded would
# keep the autopilot's GCS failsafe from firing) and not acted on (the companion ignores them anyway).
UNSIGNED_HARMLESS = frozenset({"HEARTBEAT", "RADIO_STATUS", "RADIO"})
# What must be signed even when ``gcs_require_signing`` is off (only the outgoing side and bad
# signatures are then enforced): anything that changes the vehicle or the companion.
PROTECTED = frozenset({
    "PARAM_SET", "PARAM_EXT_SET", "COMMAND_LONG", "COMMAND_INT", "SET_MODE", "FILE_TRANSFER_PROTOCOL",
    "LOG_ERASE", "SETUP_SIGNING", "MISSION_ITEM", "MISSION_ITEM_INT", "MISSION_COUNT", "MISSION_CLEAR_ALL",
    "MISSION_SET_CURRENT", "SET_POSITION_TARGET_LOCAL_NED", "SET_POSITION_TARGET_GLOBAL_INT",
    "SET_ATTITUDE_TARGET", "RC_CHANNELS_OVERRIDE", "MANUAL_CONTROL", "SET_GPS_GLOBAL_ORIGIN",
    "SET_HOME_POSITION", "GPS_INJECT_DATA", "GPS_RTCM_DATA", "SERIAL_CONTROL",
})


class KeyFileError(ValueError):
    """The signing key file is missing, unreadable, too open, or not in the expected format."""


def key_from_file(path: str | Path, key_format: str = "passphrase") -> bytes:
    """The 32-byte secret key from ``path`` (see the module docstring); never echoes the content."""
    p = Path(path)
    try:
        st = os.stat(p)
    except FileNotFoundError:
        raise KeyFileError(f"signing key file {p}: not found") from None
    except OSError as exc:
        raise KeyFileError(f"signing key file {p}: cannot access: {exc.strerror}") from None
    if not stat.S_ISREG(st.st_mode):
        raise KeyFileError(f"signing key file {p}: not a regular file")
    mode = stat.S_IMODE(st.st_mode)
    if mode & 0o077:
        raise KeyFileError(
            f"signing key file {p}: permissions {mode:04o} let group or others access the key; "
            f"run `chmod 600 {p}`"
        )
    try:
        with open(p, "rb") as f:
            data = f.read(MAX_KEY_FILE_BYTES + 1)
    except OSError as exc:
        raise KeyFileError(f"signing key file {p}: cannot read: {exc.strerror}") from None
    if len(data) > MAX_KEY_FILE_BYTES:
        raise KeyFileError(f"signing key file {p}: larger than {MAX_KEY_FILE_BYTES} bytes")
    if key_format == "raw":
        if len(data) != 32:
            raise KeyFileError(f"signing key file {p}: expected exactly 32 bytes (raw format), got {len(data)}")
        key = data
    elif key_format == "passphrase":
        try:
            text = data.decode("utf-8")
        except UnicodeDecodeError:
            raise KeyFileError(f"signing key file {p}: the passphrase is not UTF-8 text") from None
        text = text.rstrip("\r\n")
        if not text or "\n" in text:
            raise KeyFileError(f"signing key file {p}: expected one non-empty line (the passphrase)")
        key = passphrase_to_key(text)
    else:
        raise KeyFileError(f"signing key format {key_format!r}: expected 'passphrase' or 'raw'")
    if key == bytes(32):
        raise KeyFileError(f"signing key file {p}: an all-zero key means 'signing off' in MAVLink")
    return key


def passphrase_to_key(passphrase: str) -> bytes:
    """MAVProxy's (and QGroundControl's) key derivation: sha256 of the passphrase text."""
    return hashlib.sha256(passphrase.encode("utf-8")).digest()


def signing_timestamp(unix_s: float) -> int:
    """MAVLink signing time: 10 us units since 2015-01-01 00:00:00 UTC (0 for an unset clock)."""
    return max(0, int((unix_s - SIGNING_EPOCH_UNIX_S) * 100_000))


class LinkSigning:
    """Signing state of one link: signs outgoing MAVLink 2 frames, checks incoming ones."""

    def __init__(self, key: bytes, *, link_id: int = 0, require: bool = True,
                 clock: Callable[[], float] = time.time, max_streams: int = 256) -> None:
        if len(key) != 32:
            raise ValueError("a MAVLink signing key is 32 bytes")
        self.__key = bytes(key)
        self.link_id = int(link_id) & 0xFF
        self.require = require
        self._clock = clock
        self._timestamp = 0  # the newest timestamp known: ours, or a good frame's
        self._streams: OrderedDict[tuple[int, int, int], int] = OrderedDict()
        self._max_streams = max_streams
        self.signed_out = 0
        self.unsignable_out = 0  # MAVLink 1 or unknown message id: sent as they are

    def __repr__(self) -> str:
        return f"LinkSigning(link_id={self.link_id}, require={self.require}, streams={len(self._streams)})"

    def _now(self) -> int:
        self._timestamp = max(self._timestamp, signing_timestamp(self._clock()))
        return self._timestamp

    # ------------------------------------------------------------------ outgoing
    def sign(self, frame: bytes) -> bytes | None:
        """``frame`` (one complete MAVLink 2 frame, signed or not) signed with our key and a fresh
        timestamp; None for what cannot be signed (MAVLink 1, unknown message id, malformed)."""
        if len(frame) < 12 or frame[0] != mav2.PROTOCOL_MARKER_V2:
            return None
        plen = frame[1]
        signed_in = bool(frame[2] & IFLAG_SIGNED)
        if len(frame) != 12 + plen + (SIGNATURE_LEN if signed_in else 0):
            return None
        crc_extra = _crc_extra(frame[7] | (frame[8] << 8) | (frame[9] << 16))
        if crc_extra is None:
            return None
        out = bytearray(frame[: 10 + plen])
        out[2] |= IFLAG_SIGNED  # the header is covered by the CRC: recomputed below
        crc = mav2.x25crc(out[1:])
        crc.accumulate(struct.pack("B", crc_extra))
        out += struct.pack("<H", crc.crc)
        self._timestamp = self._now() + 1
        out += struct.pack("<BQ", self.link_id, self._timestamp)[:7]
        out += hashlib.sha256(self.__key + out).digest()[:6]
        self.signed_out += 1
        return bytes(out)

    # ------------------------------------------------------------------ incoming
    def check(self, frame: bytes) -> str:
        """The verdict on one received frame: ``signed`` (good signature, fresh timestamp), ``unsigned``
        (no signature; MAVLink 1 frames are always this), ``bad_signature`` or ``replay``."""
        if len(frame) < 12 or frame[0] != mav2.PROTOCOL_MARKER_V2 or not frame[2] & IFLAG_SIGNED:
            return "unsigned"
        if len(frame) < 12 + SIGNATURE_LEN:
            return "bad_signature"
        want = hashlib.sha256(self.__key + frame[:-6]).digest()[:6]
        if not hmac.compare_digest(want, bytes(frame[-6:])):
            return "bad_signature"
        ts = int.from_bytes(frame[-12:-6], "little")
        stream = (frame[-13], frame[5], frame[6])
        last = self._streams.get(stream)
        if last is not None:
            if ts <= last:
                return "replay"
        elif ts + NEW_STREAM_WINDOW < self._now():
            return "replay"
        self._streams[stream] = ts
        self._streams.move_to_end(stream)
        while len(self._streams) > self._max_streams:
            self._streams.popitem(last=False)
        self._timestamp = max(self._timestamp, ts)
        return "signed"

    # ------------------------------------------------------------------ persistence
    def state(self) -> dict[str, object]:
        """What must survive a restart: the newest timestamp known and each stream's last one (no key)."""
        return {"version": 1, "timestamp": self._timestamp,
                "streams": [[lk, sy, co, ts] for (lk, sy, co), ts in self._streams.items()]}

    def restore(self, state: object) -> int:
        """Merge a :meth:`state` (the newer of each timestamp wins); returns the streams restored.

        ValueError, state untouched, for anything that is not such a state."""
        if not isinstance(state, dict) or state.get("version") != 1:
            raise ValueError("not a signing state (version 1)")
        ts = state.get("timestamp")
        streams = state.get("streams")
        if not isinstance(ts, int) or isinstance(ts, bool) or not 0 <= ts < 1 << 48 or not isinstance(streams, list):
            raise ValueError("signing state: bad timestamp or streams")
        parsed: list[tuple[tuple[int, int, int], int]] = []
        for item in streams:
            if (not isinstance(item, list) or len(item) != 4
                    or not all(isinstance(v, int) and not isinstance(v, bool) for v in item)
                    or not all(0 <= v < 256 for v in item[:3]) or not 0 <= item[3] < 1 << 48):
                raise ValueError(f"signing state: bad stream entry {item!r}"[:120])
            parsed.append(((item[0], item[1], item[2]), item[3]))
        self._timestamp = max(self._timestamp, ts)
        for stream, last in parsed[-self._max_streams:]:
            self._streams[stream] = max(last, self._streams.get(stream, 0))
            self._streams.move_to_end(stream)
        while len(self._streams) > self._max_streams:
            self._streams.popitem(last=False)
        return len(parsed)

    def admits_unsigned(self, kind: str) -> bool:
        """Whether an unsigned message of this type is accepted (and routed) on this link."""
        if self.require:
            return False
        return kind not in PROTECTED


def save_state(path: str | Path, state: dict[str, object]) -> None:
    """Write a signing state atomically (temporary file, fsync, rename), readable by the owner only."""
    p = Path(path)
    tmp = p.with_name(p.name + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.write(fd, json.dumps(state, separators=(",", ":")).encode())
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, p)


def load_state(path: str | Path) -> object | None:
    """The JSON in a signing state file; None when there is none. ValueError when unreadable or not JSON."""
    p = Path(path)
    try:
        data = p.read_bytes()[: 1 << 20]
    except FileNotFoundError:
        return None
    except OSError as exc:
        raise ValueError(f"cannot read: {exc.strerror}") from None
    try:
        out: object = json.loads(data)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"not JSON: {exc}"[:120]) from None
    return out


__all__ = [
    "PROTECTED", "UNSIGNED_HARMLESS", "KeyFileError", "LinkSigning", "key_from_file", "load_state",
    "passphrase_to_key", "save_state", "signing_timestamp",
]
