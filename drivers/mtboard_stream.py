"""Streaming decoders of the MT-BOARD protocol: any chunk of bytes in, whole frames out.

Request and reply codes overlap (0x80-0x82 are IDENT/SET/READ one way and IDENT/ACK/DATA
the other; 0x86 is INFO both ways), so a decoder must know which side it listens to
(:class:`RequestDecoder`, :class:`ReplyDecoder`). A decoder takes any chunk of bytes,
resynchronises on code bytes, never raises, and reports what it dropped both as
:class:`Rejected` items (so a board can answer ERROR) and as counters
(:class:`DecoderStats`). A part of the codec, :mod:`drivers.mtboard`, whose frames it
yields.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Generic, TypeVar

from drivers.mtboard import (
    REPLY_DATA_LEN,
    REQUEST_DATA_LEN,
    ErrorCode,
    Reply,
    Request,
    checksum,
    parse_reply_body,
    parse_request_body,
)

__all__ = [
    "Rejected",
    "DecoderStats",
    "RequestDecoder",
    "ReplyDecoder",
]

F = TypeVar("F")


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
        super().__init__(REQUEST_DATA_LEN, parse_request_body)


class ReplyDecoder(_StreamDecoder[Reply]):
    """Decodes what a host hears: reply frames."""

    def __init__(self) -> None:
        super().__init__(REPLY_DATA_LEN, parse_reply_body)
