"""MAVLink FTP (FILE_TRANSFER_PROTOCOL) addressed to the companion: answered at once, nothing served.

The companion has no files to offer. A ground station asks for the parameter file by FTP first
(MAVProxy and QGroundControl: OpenFileRO ``@PARAM/param.pck``) and falls back to PARAM_REQUEST_LIST
only when it gets an answer or times out (MAVProxy: 10 s). So every request gets its reply at once
(MAVLink FTP spec, https://mavlink.io/en/services/ftp.html): a NAK with the error that says why,
``seq`` = the request's + 1, the same session, ``req_opcode`` = the request's opcode.

| request | reply |
|---|---|
| OpenFileRO, ListDirectory, CalcFileCRC32 (reads by path) | NAK FileNotFound |
| CreateFile, OpenFileWO, CreateDirectory, RemoveFile, RemoveDirectory, TruncateFile, Rename | NAK FileProtected |
| ReadFile, BurstReadFile, WriteFile (in a session) | NAK InvalidSession (none is ever open) |
| TerminateSession, ResetSessions | ACK (there is nothing to end) |
| anything else | NAK UnknownCommand |
| ACK / NAK (a reply, not a request) | nothing |

No path from a request is opened, resolved or logged beyond its first 64 characters.
"""

from __future__ import annotations

import struct

# opcodes
TERMINATE_SESSION, RESET_SESSIONS, LIST_DIRECTORY, OPEN_FILE_RO, READ_FILE = 1, 2, 3, 4, 5
CREATE_FILE, WRITE_FILE, REMOVE_FILE, CREATE_DIRECTORY, REMOVE_DIRECTORY = 6, 7, 8, 9, 10
OPEN_FILE_WO, TRUNCATE_FILE, RENAME, CALC_FILE_CRC32, BURST_READ_FILE = 11, 12, 13, 14, 15
ACK, NAK = 128, 129
# NAK error codes (the first data byte)
ERR_INVALID_SESSION, ERR_UNKNOWN_COMMAND, ERR_FILE_PROTECTED, ERR_FILE_NOT_FOUND = 4, 7, 9, 10

_HEADER = struct.Struct("<HBBBBBBI")  # seq, session, opcode, size, req_opcode, burst_complete, padding, offset
PAYLOAD_LEN = 251
_NAK_FOR = {
    **dict.fromkeys((OPEN_FILE_RO, LIST_DIRECTORY, CALC_FILE_CRC32), ERR_FILE_NOT_FOUND),
    **dict.fromkeys((CREATE_FILE, OPEN_FILE_WO, CREATE_DIRECTORY, REMOVE_FILE, REMOVE_DIRECTORY, TRUNCATE_FILE,
                     RENAME), ERR_FILE_PROTECTED),
    **dict.fromkeys((READ_FILE, BURST_READ_FILE, WRITE_FILE), ERR_INVALID_SESSION),
}


def reply(request: bytes | list[int]) -> tuple[bytes, int, int] | None:
    """The reply payload to one request payload, with (opcode, NAK error or 0); None when no reply is due."""
    raw = bytes(request)[:PAYLOAD_LEN].ljust(PAYLOAD_LEN, b"\x00")
    seq, session, opcode, _size, _req, _burst, _pad, offset = _HEADER.unpack_from(raw)
    if opcode in (ACK, NAK):
        return None
    if opcode in (TERMINATE_SESSION, RESET_SESSIONS):
        out_op, error, size = ACK, 0, 0
    else:
        out_op, error, size = NAK, _NAK_FOR.get(opcode, ERR_UNKNOWN_COMMAND), 1
    out = bytearray(PAYLOAD_LEN)
    _HEADER.pack_into(out, 0, (seq + 1) % 65536, session, out_op, size, opcode, 0, 0, offset)
    out[12] = error
    return bytes(out), out_op, error


def path_of(request: bytes | list[int]) -> str:
    """The request's path (data field), cut to 64 characters, for the log only."""
    raw = bytes(request)[:PAYLOAD_LEN]
    size = raw[4] if len(raw) > 4 else 0
    return raw[12:12 + size].split(b"\x00")[0][:64].decode("utf-8", "replace")


__all__ = ["ACK", "NAK", "path_of", "reply"]
