"""Codec of the gonio rig protocol, version 1 (``docs/protocol.md`` is the specification).

Pure functions and small value types, shared by the host driver and the
simulator so that both sides agree byte for byte.  A request is
``>ID CMD ARGS*CK\\n``; a reply is ``<ID OK|RJ STATE FLAGS DATA*CK\\n``.  ``CK``
is the longitudinal redundancy check of the bytes between the start
character and ``*``: two uppercase hex digits that make the byte sum 0 mod 256.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from ..errors import GonioError

PROTOCOL_VERSION = 1
REQUEST_START = ">"
REPLY_START = "<"
CHECKSUM_MARK = "*"
TERMINATOR = "\n"
MAX_ID = 99
#: The ID a device uses when it cannot read one from a damaged request.
UNKNOWN_ID = "--"
MAX_LINE = 256


class ProtocolError(GonioError, ValueError):
    """A line that is not a valid frame; ``reason`` is the reject code a device answers with."""

    def __init__(self, message, reason="BADFRAME", message_id=None):
        super().__init__(message)
        self.reason = reason
        self.message_id = message_id


class Flag(enum.IntFlag):
    """Status flags, sent as four hex digits in every reply."""

    NONE = 0
    NOT_HOMED = 0x0001
    LIMIT = 0x0002
    STALL = 0x0004
    LAMP_FAULT = 0x0008
    SATURATED = 0x0010
    BLOCKED = 0x0020
    LAMP_OFF = 0x0040

    @classmethod
    def faults(cls):
        """Flags that latch and refuse motion until ``RESET`` or ``HOME``."""
        return cls.LIMIT | cls.STALL | cls.LAMP_FAULT

    def names(self):
        return [f.name for f in Flag if f and f in self]


class Reason(enum.StrEnum):
    """Why a request was rejected (the word after ``RJ``)."""

    BADCK = "BADCK"          # checksum does not match
    BADFRAME = "BADFRAME"    # start, ID or checksum field malformed
    UNKNOWN = "UNKNOWN"      # no such command
    BADARG = "BADARG"        # wrong number or form of arguments
    RANGE = "RANGE"          # a value outside its accepted range
    NOTHOMED = "NOTHOMED"    # motion before HOME completed
    BUSY = "BUSY"            # the axes are moving
    BLOCKED = "BLOCKED"      # the pose collides or shadows the light
    FAULT = "FAULT"          # a latched fault; RESET or HOME first


COMMANDS = ("ID", "HOME", "MOVE", "STATUS", "POS", "MEAS", "REF", "SET", "GET", "STOP", "RESET")


def checksum(body: str) -> str:
    """LRC of ``body``: two hex digits ``CK`` with ``(sum(body) + CK) % 256 == 0``."""
    return f"{(-sum(body.encode('ascii'))) % 256:02X}"


def _frame(start: str, body: str) -> bytes:
    return f"{start}{body}{CHECKSUM_MARK}{checksum(body)}{TERMINATOR}".encode("ascii")


def _check_id(message_id: int) -> int:
    if not 0 <= int(message_id) <= MAX_ID:
        raise ValueError(f"message id {message_id} outside 0..{MAX_ID}")
    return int(message_id)


def format_number(value: float) -> str:
    """Decimal text of a number with 12 significant digits (round trips to 1e-12)."""
    text = f"{float(value):.12g}"
    return "0" if text == "-0" else text


@dataclass(frozen=True)
class Request:
    message_id: int
    command: str
    args: tuple[str, ...] = ()

    def encode(self) -> bytes:
        body = " ".join((f"{_check_id(self.message_id):02d}", self.command, *self.args))
        return _frame(REQUEST_START, body)


@dataclass(frozen=True)
class Reply:
    message_id: int | None  # None: the device could not read the request's ID
    ok: bool
    busy: bool
    flags: Flag
    data: tuple[str, ...] = ()

    @property
    def reason(self) -> str | None:
        """The reject code of an ``RJ`` reply."""
        return None if self.ok or not self.data else self.data[0]

    def encode(self) -> bytes:
        mid = UNKNOWN_ID if self.message_id is None else f"{_check_id(self.message_id):02d}"
        body = " ".join((mid, "OK" if self.ok else "RJ", "BUSY" if self.busy else "IDLE",
                         f"{int(self.flags):04X}", *self.data))
        return _frame(REPLY_START, body)


def _unframe(line: bytes | str, start: str):
    """``(message_id, fields)`` of the last frame in ``line``, checksum checked.

    Garbage before the frame's start character is discarded.  The ID is
    ``None`` when the field is not two digits (a device answers such a
    request with :data:`UNKNOWN_ID`).
    """
    if isinstance(line, bytes):
        line = line.decode("ascii", errors="replace")
    line = line.rstrip("\r\n")
    at = line.rfind(start)
    if at < 0:
        raise ProtocolError(f"no {start!r} start character in {line!r}")
    frame = line[at + 1:]
    body, mark, ck = frame.rpartition(CHECKSUM_MARK)
    fields = body.split(" ")
    mid = int(fields[0]) if len(fields[0]) == 2 and fields[0].isascii() and fields[0].isdigit() else None
    if not frame.isascii():
        # A damaged byte outside ASCII: the frame cannot be intact.
        raise ProtocolError(f"non-ASCII byte in {frame!r}", "BADCK", mid)
    if not mark or len(ck) != 2 or any(c not in "0123456789ABCDEF" for c in ck):
        raise ProtocolError(f"no checksum field in {frame!r}", "BADFRAME", mid)
    if checksum(body) != ck:
        raise ProtocolError(f"checksum {ck} does not match {checksum(body)} for {body!r}", "BADCK", mid)
    return mid, fields


def decode_request(line: bytes | str) -> Request:
    """Parse a request line; :class:`ProtocolError` carries the reject reason."""
    mid, fields = _unframe(line, REQUEST_START)
    if mid is None:
        raise ProtocolError(f"message id {fields[0]!r} is not two digits 00-99", "BADFRAME")
    if len(fields) < 2 or not fields[1]:
        raise ProtocolError("empty command", "BADFRAME", mid)
    return Request(mid, fields[1], tuple(fields[2:]))


def decode_reply(line: bytes | str) -> Reply:
    """Parse a reply line; :class:`ProtocolError` if it is damaged or malformed."""
    mid, fields = _unframe(line, REPLY_START)
    if mid is None and fields[0] != UNKNOWN_ID:
        raise ProtocolError(f"message id {fields[0]!r} is neither 00-99 nor {UNKNOWN_ID}", "BADFRAME")
    fields = fields[1:]
    if len(fields) < 3 or fields[0] not in ("OK", "RJ") or fields[1] not in ("IDLE", "BUSY"):
        raise ProtocolError(f"reply fields {fields!r} are not OK|RJ IDLE|BUSY FLAGS", "BADFRAME", mid)
    if len(fields[2]) != 4 or any(c not in "0123456789ABCDEF" for c in fields[2]):
        raise ProtocolError(f"flags {fields[2]!r} are not four hex digits", "BADFRAME", mid)
    return Reply(mid, fields[0] == "OK", fields[1] == "BUSY", Flag(int(fields[2], 16)), tuple(fields[3:]))
