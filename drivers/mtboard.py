"""The MT-BOARD serial protocol, version 1.1 (``docs/protocol.md``): one codec for both ends.

The serial driver (host) and the board emulator use this codec to turn frames into bytes and
back, so that the two cannot drift apart. The codes, data lengths and limits of the protocol
are constants; every frame is a frozen dataclass (requests host -> board, replies board ->
host) whose ``encode()`` gives the bytes on the wire and whose constructor rejects values that
do not fit the protocol with :class:`ValueRangeError`, so that each frame's encoder sits next
to its decoder; :func:`parse_request` / :func:`parse_reply` decode one whole frame (typed
errors for a wrong length, a bad checksum or an unknown code).

Its parts: the streaming decoders, any chunk of bytes in and whole frames out, are
:mod:`drivers.mtboard_stream`; the calibration (counts <-> metres, duty <-> volts) is
:mod:`drivers.mtboard_calibration`.
"""

from __future__ import annotations

import enum
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import ClassVar, TypeVar

import numpy as np

from drivers.base import ProtocolError

__all__ = [
    "PROTOCOL_MAJOR",
    "PROTOCOL_MINOR",
    "MAGIC",
    "DUTY_MAX",
    "COUNT_MAX",
    "SEQ_MODULO",
    "WATCHDOG_MAX_MS",
    "FLAG_PUMP_ENABLE",
    "INFO_LOCKSTEP",
    "PERIOD_MAX_US",
    "RequestCode",
    "ReplyCode",
    "ErrorCode",
    "CodecError",
    "FrameLengthError",
    "ChecksumError",
    "UnknownCodeError",
    "ValueRangeError",
    "checksum",
    "check_range",
    "IdentRequest",
    "SetRequest",
    "ReadRequest",
    "SetReadRequest",
    "StopRequest",
    "WatchdogRequest",
    "InfoRequest",
    "IdentReply",
    "AckReply",
    "DataReply",
    "ErrorReply",
    "InfoReply",
    "Request",
    "Reply",
    "parse_request",
    "parse_reply",
    "parse_request_body",
    "parse_reply_body",
    "seq_distance",
    "REQUEST_DATA_LEN",
    "REPLY_DATA_LEN",
]

PROTOCOL_MAJOR = 1
#: the minor version this codec speaks: 1.1 adds INFO; a 1.0 board answers INFO with ERROR 2
PROTOCOL_MINOR = 1
#: the five ASCII bytes an MT-BOARD names itself with in its IDENT reply
MAGIC = b"MTANK"
#: the largest 14-bit number: pump duty for 1.0 V
DUTY_MAX = (1 << 14) - 1
#: the largest 21-bit number: a level count
COUNT_MAX = (1 << 21) - 1
#: DATA sequence numbers count modulo this
SEQ_MODULO = 1 << 14
#: the largest watchdog timeout a WATCHDOG request can carry (ms)
WATCHDOG_MAX_MS = (1 << 14) - 1
#: bit 0 of the SET / SET_READ flags byte
FLAG_PUMP_ENABLE = 0x01
#: bit 0 of the INFO reply's flags: the board is a lock-step simulator
INFO_LOCKSTEP = 0x01
#: the largest period (µs) an INFO reply can carry: a 21-bit number
PERIOD_MAX_US = (1 << 21) - 1


class RequestCode(enum.IntEnum):
    """Code bytes of requests (host to board)."""

    IDENT = 0x80
    SET = 0x81
    READ = 0x82
    SET_READ = 0x83
    STOP = 0x84
    WATCHDOG = 0x85
    INFO = 0x86


class ReplyCode(enum.IntEnum):
    """Code bytes of replies (board to host)."""

    IDENT = 0x80
    ACK = 0x81
    DATA = 0x82
    INFO = 0x86
    ERROR = 0xFF


class ErrorCode(enum.IntEnum):
    """Error codes of the ERROR reply (and why a decoder rejected a frame)."""

    BAD_CHECKSUM = 1
    UNKNOWN_CODE = 2
    OUT_OF_RANGE = 3


#: data bytes per request code (without code and checksum)
REQUEST_DATA_LEN: Mapping[int, int] = {
    RequestCode.IDENT: 0,
    RequestCode.SET: 3,
    RequestCode.READ: 0,
    RequestCode.SET_READ: 3,
    RequestCode.STOP: 0,
    RequestCode.WATCHDOG: 2,
    RequestCode.INFO: 0,
}
#: data bytes per reply code (without code and checksum): frames of 9, 3, 16, 6 and 3 bytes
REPLY_DATA_LEN: Mapping[int, int] = {
    ReplyCode.IDENT: 7,
    ReplyCode.ACK: 1,
    ReplyCode.DATA: 14,
    ReplyCode.INFO: 4,
    ReplyCode.ERROR: 1,
}


class CodecError(ProtocolError):
    """A frame or value that the MT-BOARD protocol does not allow."""


class FrameLengthError(CodecError):
    """A frame whose length is not the one fixed for its code."""


class ChecksumError(CodecError):
    """A frame whose checksum byte does not match its contents."""


class UnknownCodeError(CodecError):
    """A code byte that names no frame of this direction."""


class ValueRangeError(CodecError, ValueError):
    """A value that does not fit its field (a duty above 14 bits, a count of 22 bits, ...)."""


def checksum(frame_without_checksum: Iterable[int]) -> int:
    """The checksum byte: the sum of the code and all data bytes, masked to 7 bits."""
    return sum(frame_without_checksum) & 0x7F


def check_range(name: str, value: int, lo: int, hi: int) -> None:
    """Raise :class:`ValueRangeError` naming ``name`` unless ``value`` is a whole number in
    ``lo..hi``: the check of every field the protocol carries.
    """
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ValueRangeError(f"{name} must be a whole number in {lo}..{hi}, got {value!r}")
    if not lo <= value <= hi:
        raise ValueRangeError(f"{name} = {value} is out of range: allowed {lo}..{hi}")


def _u7(n: int, nbytes: int) -> list[int]:
    """``n`` as ``nbytes`` big-endian 7-bit data bytes."""
    return [(n >> (7 * (nbytes - 1 - i))) & 0x7F for i in range(nbytes)]


def _from_u7(data: Sequence[int]) -> int:
    n = 0
    for b in data:
        n = (n << 7) | b
    return n


def _frame(code: int, data: Sequence[int]) -> bytes:
    body = [code, *data]
    return bytes([*body, checksum(body)])


# --------------------------------------------------------------------------------------
# Requests (host to board)


@dataclass(frozen=True)
class IdentRequest:
    """Ask the board who it is (reply: :class:`IdentReply`)."""

    code: ClassVar[int] = RequestCode.IDENT

    def encode(self) -> bytes:
        return _frame(self.code, [])


@dataclass(frozen=True)
class _DutyRequest:
    duty: int
    flags: int = FLAG_PUMP_ENABLE

    def __post_init__(self) -> None:
        check_range("pump duty", self.duty, 0, DUTY_MAX)
        check_range("flags", self.flags, 0, 0x7F)

    @property
    def enable(self) -> bool:
        """Whether the pump-enable flag (bit 0) is set."""
        return bool(self.flags & FLAG_PUMP_ENABLE)

    def encode(self) -> bytes:
        return _frame(self.code, [*_u7(self.duty, 2), self.flags])  # type: ignore[attr-defined]  # code is a ClassVar of each concrete frame class


@dataclass(frozen=True)
class SetRequest(_DutyRequest):
    """Set pump duty and flags (reply: :class:`AckReply`)."""

    code: ClassVar[int] = RequestCode.SET


@dataclass(frozen=True)
class SetReadRequest(_DutyRequest):
    """Set pump duty and flags, then sample (reply: :class:`DataReply`)."""

    code: ClassVar[int] = RequestCode.SET_READ


@dataclass(frozen=True)
class ReadRequest:
    """Sample the levels (reply: :class:`DataReply`)."""

    code: ClassVar[int] = RequestCode.READ

    def encode(self) -> bytes:
        return _frame(self.code, [])


@dataclass(frozen=True)
class StopRequest:
    """Pump off at once, duty 0, enable cleared (reply: :class:`AckReply`)."""

    code: ClassVar[int] = RequestCode.STOP

    def encode(self) -> bytes:
        return _frame(self.code, [])


@dataclass(frozen=True)
class WatchdogRequest:
    """Set the watchdog timeout in ms, 0 = off (reply: :class:`AckReply`)."""

    timeout_ms: int
    code: ClassVar[int] = RequestCode.WATCHDOG

    def __post_init__(self) -> None:
        check_range("watchdog timeout (ms)", self.timeout_ms, 0, WATCHDOG_MAX_MS)

    def encode(self) -> bytes:
        return _frame(self.code, _u7(self.timeout_ms, 2))


@dataclass(frozen=True)
class InfoRequest:
    """Ask how the board's plant advances (protocol 1.1; reply: :class:`InfoReply`, or ERROR 2 from
    a 1.0 board).
    """

    code: ClassVar[int] = RequestCode.INFO

    def encode(self) -> bytes:
        return _frame(self.code, [])


Request = (
    IdentRequest
    | SetRequest
    | ReadRequest
    | SetReadRequest
    | StopRequest
    | WatchdogRequest
    | InfoRequest
)

# --------------------------------------------------------------------------------------
# Replies (board to host)


@dataclass(frozen=True)
class IdentReply:
    """The board's name (``MTANK`` for an MT-BOARD) and protocol version."""

    name: bytes = MAGIC
    major: int = PROTOCOL_MAJOR
    minor: int = PROTOCOL_MINOR
    code: ClassVar[int] = ReplyCode.IDENT

    def __post_init__(self) -> None:
        if len(self.name) != 5 or any(b > 0x7F for b in self.name):
            raise ValueRangeError(f"board name must be 5 ASCII bytes, got {self.name!r}")
        check_range("protocol major", self.major, 0, 0x7F)
        check_range("protocol minor", self.minor, 0, 0x7F)

    def encode(self) -> bytes:
        return _frame(self.code, [*self.name, self.major, self.minor])


@dataclass(frozen=True)
class AckReply:
    """Acknowledgement of SET, STOP or WATCHDOG, with the status byte."""

    status: int
    code: ClassVar[int] = ReplyCode.ACK

    def __post_init__(self) -> None:
        check_range("status", self.status, 0, 0x7F)

    def encode(self) -> bytes:
        return _frame(self.code, [self.status])


@dataclass(frozen=True)
class DataReply:
    """One sample: sequence number, three level counts, the pump duty echo and status."""

    seq: int
    counts: tuple[int, int, int]
    duty: int
    status: int
    code: ClassVar[int] = ReplyCode.DATA

    def __post_init__(self) -> None:
        check_range("sequence", self.seq, 0, SEQ_MODULO - 1)
        if len(self.counts) != 3:
            raise ValueRangeError(f"a DATA reply carries 3 level counts, got {len(self.counts)}")
        object.__setattr__(self, "counts", tuple(self.counts))
        for i, c in enumerate(self.counts, start=1):
            check_range(f"level count L{i}", c, 0, COUNT_MAX)
        check_range("pump duty echo", self.duty, 0, DUTY_MAX)
        check_range("status", self.status, 0, 0x7F)

    def encode(self) -> bytes:
        data = _u7(self.seq, 2)
        for c in self.counts:
            data += _u7(c, 3)
        data += _u7(self.duty, 2)
        data.append(self.status)
        return _frame(self.code, data)


@dataclass(frozen=True)
class ErrorReply:
    """The board refused a request: ``error`` is an :class:`ErrorCode` value (or another byte)."""

    error: int
    code: ClassVar[int] = ReplyCode.ERROR

    def __post_init__(self) -> None:
        check_range("error code", self.error, 0, 0x7F)

    def describe(self) -> str:
        """The error code by name where the protocol defines it."""
        try:
            return f"{ErrorCode(self.error).name.lower().replace('_', ' ')} (ERROR {self.error})"
        except ValueError:
            return f"undefined error code {self.error}"

    def encode(self) -> bytes:
        return _frame(self.code, [self.error])


@dataclass(frozen=True)
class InfoReply:
    """How the board's plant advances (protocol 1.1): ``flags`` (bit 0 lock-step) and ``period_us``.

    A lock-step board's plant advances by exactly ``period_us`` µs at each SET_READ and
    does not move in between; a real board runs on the wall clock, clears bit 0 and reports
    period 0. Bits 1-6 are reserved: they are carried, and :attr:`lockstep` reads bit 0 only.
    """

    flags: int
    period_us: int
    code: ClassVar[int] = ReplyCode.INFO

    def __post_init__(self) -> None:
        check_range("INFO flags", self.flags, 0, 0x7F)
        check_range("INFO period (µs)", self.period_us, 0, PERIOD_MAX_US)

    @property
    def lockstep(self) -> bool:
        """Whether the lock-step flag (bit 0) is set."""
        return bool(self.flags & INFO_LOCKSTEP)

    def encode(self) -> bytes:
        return _frame(self.code, [self.flags, *_u7(self.period_us, 3)])


Reply = IdentReply | AckReply | DataReply | ErrorReply | InfoReply


def parse_request_body(code: int, d: bytes) -> Request:
    """The request of code ``code`` with data bytes ``d``, length and checksum already checked
    (by :func:`parse_request` or a streaming decoder).
    """
    if code == RequestCode.IDENT:
        return IdentRequest()
    if code == RequestCode.SET:
        return SetRequest(_from_u7(d[0:2]), d[2])
    if code == RequestCode.READ:
        return ReadRequest()
    if code == RequestCode.SET_READ:
        return SetReadRequest(_from_u7(d[0:2]), d[2])
    if code == RequestCode.STOP:
        return StopRequest()
    if code == RequestCode.INFO:
        return InfoRequest()
    return WatchdogRequest(_from_u7(d[0:2]))


def parse_reply_body(code: int, d: bytes) -> Reply:
    """The reply of code ``code`` with data bytes ``d``, length and checksum already checked
    (by :func:`parse_reply` or a streaming decoder).
    """
    if code == ReplyCode.IDENT:
        return IdentReply(bytes(d[0:5]), d[5], d[6])
    if code == ReplyCode.ACK:
        return AckReply(d[0])
    if code == ReplyCode.DATA:
        counts = (_from_u7(d[2:5]), _from_u7(d[5:8]), _from_u7(d[8:11]))
        return DataReply(_from_u7(d[0:2]), counts, _from_u7(d[11:13]), d[13])
    if code == ReplyCode.INFO:
        return InfoReply(d[0], _from_u7(d[1:4]))
    return ErrorReply(d[0])


F = TypeVar("F")


def _parse(
    frame: bytes, lengths: Mapping[int, int], body: Callable[[int, bytes], F], what: str
) -> F:
    if not frame:
        raise FrameLengthError(f"empty {what} frame")
    code = frame[0]
    if code not in lengths:
        raise UnknownCodeError(f"0x{code:02X} is not a {what} code")
    want = lengths[code] + 2
    if len(frame) != want:
        raise FrameLengthError(
            f"{what} 0x{code:02X} is {want} bytes with code and checksum, got {len(frame)}"
        )
    if any(b & 0x80 for b in frame[1:]):
        raise CodecError(f"{what} 0x{code:02X} has a code byte (bit 7 set) among its data bytes")
    if checksum(frame[:-1]) != frame[-1]:
        raise ChecksumError(
            f"{what} 0x{code:02X}: checksum 0x{frame[-1]:02X}, expected "
            f"0x{checksum(frame[:-1]):02X}"
        )
    return body(code, frame[1:-1])


def parse_request(frame: bytes) -> Request:
    """Decode one whole request frame; raises a :class:`CodecError` subclass if it is not one."""
    return _parse(frame, REQUEST_DATA_LEN, parse_request_body, "request")


def parse_reply(frame: bytes) -> Reply:
    """Decode one whole reply frame; raises a :class:`CodecError` subclass if it is not one."""
    return _parse(frame, REPLY_DATA_LEN, parse_reply_body, "reply")


def seq_distance(prev: int, new: int) -> int:
    """Steps from sequence ``prev`` to ``new`` modulo 16384 (1 for the next reply, 0 for a
    repeat).
    """
    return (new - prev) % SEQ_MODULO
