"""The MT-BOARD serial protocol, version 1.1 (``docs/protocol.md``): one codec for both ends.

The serial driver (host) and the board emulator use this module and nothing else to turn
frames into bytes and back, so that the two cannot drift apart. It holds:

- the codes, data lengths and limits of the protocol as constants (these and the frames
  are :mod:`drivers.mtboard_frames`);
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
  answer ERROR) and as counters (:mod:`drivers.mtboard_stream`);
- the calibration of the level sensors (counts <-> metres) and of the pump (duty <-> volts).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from drivers.mtboard_frames import (
    COUNT_MAX,
    DUTY_MAX,
    FLAG_PUMP_ENABLE,
    INFO_LOCKSTEP,
    MAGIC,
    PERIOD_MAX_US,
    PROTOCOL_MAJOR,
    PROTOCOL_MINOR,
    SEQ_MODULO,
    WATCHDOG_MAX_MS,
    AckReply,
    ChecksumError,
    CodecError,
    DataReply,
    ErrorCode,
    ErrorReply,
    FrameLengthError,
    IdentReply,
    IdentRequest,
    InfoReply,
    InfoRequest,
    ReadRequest,
    Reply,
    ReplyCode,
    Request,
    RequestCode,
    SetReadRequest,
    SetRequest,
    StopRequest,
    UnknownCodeError,
    ValueRangeError,
    WatchdogRequest,
    _check_range,
    checksum,
    parse_reply,
    parse_request,
    seq_distance,
)
from drivers.mtboard_frames import REPLY_DATA_LEN as REPLY_DATA_LEN
from drivers.mtboard_frames import REQUEST_DATA_LEN as REQUEST_DATA_LEN
from drivers.mtboard_stream import DecoderStats, Rejected, ReplyDecoder, RequestDecoder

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
