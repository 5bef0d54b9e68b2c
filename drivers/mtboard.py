"""The MT-BOARD serial protocol, version 1.1 (``docs/protocol.md``): one codec for both ends.

The serial driver (host) and the board emulator use this module and nothing else to turn
frames into bytes and back, so that the two cannot drift apart; it is longer than 500
lines for that reason (one codec: every frame's encoder next to its decoder). It holds:

- the codes, data lengths and limits of the protocol as constants;
- one frozen dataclass per frame (requests host -> board, replies board -> host) whose
  ``encode()`` gives the bytes on the wire and whose constructor rejects values that do not
  fit the protocol with :class:`ValueRangeError`;
- :func:`parse_request` / :func:`parse_reply` for one whole frame (typed errors for a
  wrong length, a bad checksum or an unknown code);
- a streaming decoder per direction (:class:`RequestDecoder`, :class:`ReplyDecoder`):
  request and reply codes overlap (0x80-0x82 are IDENT/SET/READ one way and
  IDENT/ACK/DATA the other; 0x86 is INFO both ways), so a decoder must know which side
  it listens to. It takes any chunk of bytes, resynchronises on code bytes, never
  raises, and reports what it dropped both as :class:`Rejected` items (so a board can
  answer ERROR) and as counters;
- the calibration of the level sensors (counts <-> metres) and of the pump (duty <-> volts).
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import ClassVar, Generic, TypeVar

import numpy as np
from numpy.typing import NDArray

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
    "Rejected",
    "DecoderStats",
    "RequestDecoder",
    "ReplyDecoder",
    "Calibration",
    "volts_to_duty",
    "duty_to_volts",
    "seq_distance",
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


def _check_range(name: str, value: int, lo: int, hi: int) -> None:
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
        _check_range("pump duty", self.duty, 0, DUTY_MAX)
        _check_range("flags", self.flags, 0, 0x7F)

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
        _check_range("watchdog timeout (ms)", self.timeout_ms, 0, WATCHDOG_MAX_MS)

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
        _check_range("protocol major", self.major, 0, 0x7F)
        _check_range("protocol minor", self.minor, 0, 0x7F)

    def encode(self) -> bytes:
        return _frame(self.code, [*self.name, self.major, self.minor])


@dataclass(frozen=True)
class AckReply:
    """Acknowledgement of SET, STOP or WATCHDOG, with the status byte."""

    status: int
    code: ClassVar[int] = ReplyCode.ACK

    def __post_init__(self) -> None:
        _check_range("status", self.status, 0, 0x7F)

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
        _check_range("sequence", self.seq, 0, SEQ_MODULO - 1)
        if len(self.counts) != 3:
            raise ValueRangeError(f"a DATA reply carries 3 level counts, got {len(self.counts)}")
        object.__setattr__(self, "counts", tuple(self.counts))
        for i, c in enumerate(self.counts, start=1):
            _check_range(f"level count L{i}", c, 0, COUNT_MAX)
        _check_range("pump duty echo", self.duty, 0, DUTY_MAX)
        _check_range("status", self.status, 0, 0x7F)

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
        _check_range("error code", self.error, 0, 0x7F)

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
        _check_range("INFO flags", self.flags, 0, 0x7F)
        _check_range("INFO period (µs)", self.period_us, 0, PERIOD_MAX_US)

    @property
    def lockstep(self) -> bool:
        """Whether the lock-step flag (bit 0) is set."""
        return bool(self.flags & INFO_LOCKSTEP)

    def encode(self) -> bytes:
        return _frame(self.code, [self.flags, *_u7(self.period_us, 3)])


Reply = IdentReply | AckReply | DataReply | ErrorReply | InfoReply


def _parse_request_body(code: int, d: bytes) -> Request:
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


def _parse_reply_body(code: int, d: bytes) -> Reply:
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
    return _parse(frame, REQUEST_DATA_LEN, _parse_request_body, "request")


def parse_reply(frame: bytes) -> Reply:
    """Decode one whole reply frame; raises a :class:`CodecError` subclass if it is not one."""
    return _parse(frame, REPLY_DATA_LEN, _parse_reply_body, "reply")


# --------------------------------------------------------------------------------------
# Streaming decoders


@dataclass(frozen=True)
class Rejected:
    """A frame the decoder dropped: why (the ERROR code a board answers with) and its bytes."""

    reason: ErrorCode
    raw: bytes


@dataclass
class DecoderStats:
    """What a decoder saw: whole frames, and everything it had to drop on the way."""

    frames: int = 0
    bad_checksum: int = 0
    unknown_codes: int = 0
    truncated: int = 0  # partial frames cut short by a new code byte
    garbage_bytes: int = 0  # data bytes outside any frame, and the bytes of dropped frames

    def dropped(self) -> int:
        """Frames and fragments dropped for any reason."""
        return self.bad_checksum + self.unknown_codes + self.truncated


class _StreamDecoder(Generic[F]):
    """Byte stream -> frames for one direction; resynchronises on every code byte."""

    def __init__(self, lengths: Mapping[int, int], body: Callable[[int, bytes], F]) -> None:
        self._lengths = lengths
        self._body = body
        self._buf = bytearray()
        self._need = 0
        self.stats = DecoderStats()

    @property
    def pending(self) -> int:
        """Bytes of a frame in progress (0 between frames)."""
        return len(self._buf)

    def bytes_wanted(self) -> int:
        """How many more bytes complete the frame in progress (0 between frames)."""
        return self._need - len(self._buf) if self._buf else 0

    def reset(self) -> None:
        """Forget a frame in progress (the counters stay)."""
        self.stats.garbage_bytes += len(self._buf)
        self._buf.clear()

    def feed(self, data: bytes | bytearray) -> list[F | Rejected]:
        """Consume ``data`` (any chunk); return the whole frames and rejections it completed.

        Never raises: garbage is skipped, a partial frame cut by a code byte is dropped and
        the new frame starts there, a frame with a wrong checksum and an unknown code are
        returned as :class:`Rejected` and counted.
        """
        out: list[F | Rejected] = []
        buf = self._buf
        if (
            not buf
            and len(data) >= 2
            and self._lengths.get(data[0], -1) + 2 == len(data)
            and max(data[1:]) < 0x80
        ):
            self._complete(bytes(data), out)  # the usual case: exactly one whole frame
            return out
        for b in data:
            if b & 0x80:
                if buf:
                    self.stats.truncated += 1
                    self.stats.garbage_bytes += len(buf)
                    buf.clear()
                need = self._lengths.get(b)
                if need is None:
                    self.stats.unknown_codes += 1
                    self.stats.garbage_bytes += 1
                    out.append(Rejected(ErrorCode.UNKNOWN_CODE, bytes([b])))
                    continue
                self._need = need + 2
                buf.append(b)
            elif buf:
                buf.append(b)
            else:
                self.stats.garbage_bytes += 1
                continue
            if len(buf) == self._need:
                frame = bytes(buf)
                buf.clear()
                self._complete(frame, out)
        return out

    def _complete(self, frame: bytes, out: list[F | Rejected]) -> None:
        if checksum(frame[:-1]) != frame[-1]:
            self.stats.bad_checksum += 1
            self.stats.garbage_bytes += len(frame)
            out.append(Rejected(ErrorCode.BAD_CHECKSUM, frame))
        else:
            self.stats.frames += 1
            out.append(self._body(frame[0], frame[1:-1]))


class RequestDecoder(_StreamDecoder[Request]):
    """Decodes what a board hears: request frames."""

    def __init__(self) -> None:
        super().__init__(REQUEST_DATA_LEN, _parse_request_body)


class ReplyDecoder(_StreamDecoder[Reply]):
    """Decodes what a host hears: reply frames."""

    def __init__(self) -> None:
        super().__init__(REPLY_DATA_LEN, _parse_reply_body)


def seq_distance(prev: int, new: int) -> int:
    """Steps from sequence ``prev`` to ``new`` modulo 16384 (1 for the next reply, 0 for a
    repeat).
    """
    return (new - prev) % SEQ_MODULO


# --------------------------------------------------------------------------------------
# Calibration


def _round_half_up(x: float) -> int:
    return int(math.floor(x + 0.5))


@dataclass(frozen=True)
class Calibration:
    """Level sensor calibration ``H_i = gain_i * (count_i - bias_i)`` (m), per channel.

    Defaults are the reference board's (docs/protocol.md). A count of 0 means a dead
    sensor; it maps to NaN, never to a level.
    """

    gains: tuple[float, float, float] = (1.00e-6, 1.10e-6, 0.95e-6)
    biases: tuple[float, float, float] = (100000.0, 120000.0, 90000.0)
    _g: NDArray[np.float64] = field(init=False, repr=False, compare=False)
    _b: NDArray[np.float64] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if len(self.gains) != 3 or len(self.biases) != 3:
            raise ValueError(
                f"calibration needs 3 gains and 3 biases, got {len(self.gains)} and "
                f"{len(self.biases)}"
            )
        for i, g in enumerate(self.gains, start=1):
            if not (math.isfinite(g) and g > 0):
                raise ValueError(
                    f"gain of channel {i} must be a positive number of metres per count, got {g!r}"
                )
        for i, b in enumerate(self.biases, start=1):
            if not (math.isfinite(b) and 0 <= b <= COUNT_MAX):
                raise ValueError(
                    f"bias of channel {i} must lie in 0..{COUNT_MAX} counts, got {b!r}"
                )
        object.__setattr__(self, "_g", np.asarray(self.gains, dtype=float))
        object.__setattr__(self, "_b", np.asarray(self.biases, dtype=float))

    def to_metres(self, counts: Sequence[int]) -> NDArray[np.float64]:
        """Levels (m) from counts; a count of 0 (dead sensor) gives NaN."""
        c = np.asarray(counts, dtype=float)
        h = self._g * (c - self._b)
        return np.where(c == 0, np.nan, h)

    def to_counts(self, h: Sequence[float] | NDArray[np.float64]) -> tuple[int, int, int]:
        """Counts for levels ``h`` (m), rounded, kept within 1..COUNT_MAX (0 is reserved for a dead
        sensor).
        """
        out = []
        for i in range(3):
            x = float(h[i])
            if math.isnan(x):
                raise ValueRangeError(f"level of channel {i + 1} is NaN: it has no count")
            c = _round_half_up(x / self.gains[i] + self.biases[i])
            out.append(min(max(c, 1), COUNT_MAX))
        return out[0], out[1], out[2]

    def quantise(self, h: Sequence[float] | NDArray[np.float64]) -> NDArray[np.float64]:
        """The levels as the board reports them: through counts and back."""
        return self.to_metres(self.to_counts(h))


def volts_to_duty(u: float) -> int:
    """Pump duty for ``u`` volts: ``round(u * 16383)``; ``u`` must lie in 0..1 V."""
    if not (math.isfinite(u) and 0.0 <= u <= 1.0):
        raise ValueRangeError(f"pump voltage {u!r} V has no duty: allowed 0..1 V")
    return _round_half_up(u * DUTY_MAX)


def duty_to_volts(duty: int) -> float:
    """Control voltage (V) that duty ``duty`` (0..16383) stands for."""
    _check_range("pump duty", duty, 0, DUTY_MAX)
    return duty / DUTY_MAX
