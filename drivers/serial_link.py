"""The open link to an MT-BOARD: one port, its reply decoder, and the request/reply exchange.

:class:`Link` sends a request and waits for its reply within a timeout, retrying within a
budget: stale bytes are drained before each request; replies that do not belong to the
request (wrong type, a duty echo that differs, a repeated sequence number) are discarded;
garbage and bad checksums are counted; a sequence jump is logged as missed replies. A
link is replaced whole when the driver reconnects, so a new port starts with a fresh
decoder and sequence.

:class:`EventLog` is what the driver and its links report to: a log line, a counter and
an entry of :meth:`~drivers.serial_board.SerialBoardDriver.drain_events` per event, the
status bits' rising edges among them; one lock guards it (and the driver's current link).
"""

from __future__ import annotations

import collections
import contextlib
import logging
import select
import threading
import time
from typing import Any

import serial

from drivers import mtboard as mb
from drivers.base import DriverEvent, PlantTimeout, ProtocolError, Status
from drivers.mtboard_stream import Rejected, ReplyDecoder

__all__ = ["BoardRefused", "EventLog", "Link"]


class BoardRefused(ProtocolError):
    """The board answered ERROR to a request it will not accept however often it is sent."""


#: a DATA sequence at most this far behind the last accepted one is a late reply to an earlier
#: request (discarded); farther behind, the board restarted its count (accepted, as a jump)
LATE_REPLIES = 16

#: status bits whose rising edge is an event worth a log line
_EDGE_BITS = {
    Status.WATCHDOG_TRIPPED: ("watchdog_tripped", "the board's watchdog stopped the pump"),
    Status.OVERFLOW: (
        "overflow",
        "the board's overflow switch is on (a level at or above its switching level)",
    ),
    Status.SENSOR_FAULT: ("sensor_fault", "the board reports a level sensor fault"),
}


class EventLog:
    """The driver's events (the last 1000), its counters, and the last status bits seen."""

    def __init__(self, log: logging.Logger) -> None:
        self.log = log
        self.lock = threading.Lock()
        self._events: collections.deque[DriverEvent] = collections.deque(maxlen=1000)
        self._counters: collections.Counter[str] = collections.Counter()
        self._last_status = Status.NONE

    def event(self, kind: str, message: str) -> None:
        """Count ``kind`` and keep the event for :meth:`drain`: the loop books it in the log
        and the service prints it (once, and not from the loop's thread)."""
        self.log.debug("serial %s: %s", kind, message)
        with self.lock:
            self._counters[kind] += 1
            self._events.append(DriverEvent(time.monotonic(), kind, message))

    def count(self, kind: str) -> None:
        """Count ``kind`` (requests, replies, retries, ...) without an event."""
        with self.lock:
            self._counters[kind] += 1

    def drain(self) -> list[DriverEvent]:
        """The events since the last call (oldest first; at most the last 1000)."""
        with self.lock:
            out = list(self._events)
            self._events.clear()
        return out

    def counters(self) -> dict[str, int]:
        """How often each event kind happened, plus requests, replies and decoder drops."""
        with self.lock:
            return dict(self._counters)

    def note_status(self, status: Status, where: str) -> None:
        """Log the status bits that just came on (watchdog trip, overflow, sensor fault)."""
        rising = status & ~self._last_status
        self._last_status = status
        for bit, (kind, text) in _EDGE_BITS.items():
            if rising & bit:
                self.event(kind, f"{text} ({where})")


_CORRUPT = object()  # a reply arrived with a bad checksum: resend at once


class Link:
    """One open port and its reply decoder (replaced whole on reconnect).

    ``where`` names the board in messages (the configured port); events go to ``events``.
    """

    def __init__(self, port: serial.SerialBase, where: str, events: EventLog) -> None:
        self.port = port
        self.where = where
        self.events = events
        self.decoder = ReplyDecoder()
        self.last_seq: int | None = None
        try:  # ports with a file descriptor are waited on with select and read without a timeout
            self.fileno: int | None = port.fileno()
        except Exception:
            self.fileno = None
        port.timeout = 0

    def read(self, want: int, wait: float) -> bytes:
        """Up to ``want`` bytes, waiting at most ``wait`` s for the first; b"" if none came."""
        if self.fileno is None:
            self.port.timeout = wait
            data = self.port.read(want)
            self.port.timeout = 0
            return data
        ready, _, _ = select.select([self.fileno], [], [], wait)
        return self.port.read(want) if ready else b""

    def close(self) -> None:
        with contextlib.suppress(Exception):  # a port that is gone is closed enough
            self.port.close()

    def drain(self) -> None:
        """Drop what arrived since the last reply: by the protocol it answers nothing to come."""
        stale = self.port.read(4096)
        if stale:
            items = self.decoder.feed(stale)
            frames = sum(1 for x in items if not isinstance(x, Rejected))
            self.events.event(
                "stale_bytes",
                f"discarded {len(stale)} byte(s) ({frames} frame(s)) before a request",
            )
        self.decoder.reset()

    def transact(
        self,
        req: mb.Request,
        expect: type,
        timeout: float,
        retries: int,
        budget: float,
        accept_error: mb.ErrorCode | None = None,
    ) -> mb.Reply:
        """Send ``req`` and return its reply of type ``expect``, retrying within ``budget`` seconds.

        An ERROR reply with code ``accept_error`` is an answer (returned, not retried: a 1.0
        board's ERROR 2 to INFO). Raises :class:`PlantTimeout` when no valid reply came,
        :class:`BoardRefused` for an ERROR that a retry cannot fix, and lets serial errors
        through for the caller.
        """
        start = time.monotonic()
        end = start + budget
        raw = req.encode()
        name = mb.RequestCode(req.code).name
        attempt = 0
        last_problem = "no reply"
        while True:
            attempt += 1
            self.drain()
            self.port.write(raw)
            self.events.count("requests")
            now = time.monotonic()
            got = self._await(req, expect, now + min(timeout, max(end - now, 0.0)))
            if got is None:
                last_problem = "no reply"
                self.events.event(
                    "timeout",
                    f"no reply to {name} within {1000 * timeout:.1f} ms (attempt {attempt})",
                )
            else:
                answer, last_problem = self._judge(got, req, name, accept_error)
                if answer is not None:
                    return answer
            now = time.monotonic()
            if attempt > retries or now >= end:
                raise PlantTimeout(
                    f"the board at {self.where!r} gave no valid reply to {name} after "
                    f"{attempt} attempt(s) in {1000 * (now - start):.1f} ms (last: {last_problem})"
                )
            self.events.count("retries")

    def _judge(
        self, got: Any, req: mb.Request, name: str, accept_error: mb.ErrorCode | None
    ) -> tuple[mb.Reply | None, str]:
        """What one reply means: the answer to return (None: try again) and what was wrong.

        Raises :class:`BoardRefused` for an ERROR that a retry cannot fix.
        """
        if isinstance(got, mb.ErrorReply) and got.error == accept_error:
            return got, ""
        if isinstance(got, mb.ErrorReply):
            self.events.event("error_reply", f"the board answered {name} with {got.describe()}")
            if got.error == mb.ErrorCode.OUT_OF_RANGE:
                raise BoardRefused(f"the board refused {name} {req}: {got.describe()}")
            return None, got.describe()
        if got is _CORRUPT:
            return None, "a corrupted reply"
        self.events.count("replies")
        if isinstance(got, (mb.AckReply, mb.DataReply)):
            self.events.note_status(
                Status(got.status & 0x0F), f"{mb.ReplyCode(got.code).name} to {name}"
            )
        reply: mb.Reply = got
        return reply, ""

    def _drops(self) -> tuple[int, int, int, int]:
        """The decoder's counts of garbage bytes, bad checksums, cut-off frames, unknown codes."""
        st = self.decoder.stats
        return st.garbage_bytes, st.bad_checksum, st.truncated, st.unknown_codes

    def _await(self, req: mb.Request, expect: type, deadline: float) -> Any:
        """Read until a reply to ``req`` arrives; None at the deadline."""
        dec = self.decoder
        code: int = expect.code  # type: ignore[attr-defined]  # every reply class has its code
        before = self._drops()
        try:
            while True:
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                chunk = self.read(dec.bytes_wanted() or (mb.REPLY_DATA_LEN[code] + 2), left)
                for item in dec.feed(chunk):
                    if isinstance(item, Rejected):
                        if item.reason is mb.ErrorCode.BAD_CHECKSUM:
                            return _CORRUPT
                        continue
                    if isinstance(item, mb.ErrorReply):
                        return item
                    if self._belongs(req, expect, item):
                        return item
        finally:
            self._report_drops(before)

    def _belongs(self, req: mb.Request, expect: type, item: Any) -> bool:
        """Whether a decoded reply answers ``req``; the reason is an event when it does not."""
        if not isinstance(item, expect):
            self.events.event(
                "stale_reply",
                f"discarded a {type(item).__name__} while waiting for {expect.__name__}",
            )
            return False
        return not isinstance(item, mb.DataReply) or self._accept_data(req, item)

    def _report_drops(self, before: tuple[int, int, int, int]) -> None:
        """An event for the frames the decoder dropped since ``before``."""
        g, c, t, u = (a - b for a, b in zip(self._drops(), before))
        if c:
            self.events.event("bad_checksum", f"dropped {c} reply frame(s) with a bad checksum")
        elif g:
            self.events.event(
                "garbage",
                f"skipped {g} byte(s) of garbage ({t} cut-off frame(s), {u} unknown code(s))",
            )

    def _accept_data(self, req: mb.Request, data: mb.DataReply) -> bool:
        """Whether a DATA reply answers ``req``: a SET_READ must be echoed; a repeated sequence,
        or one a little behind the last accepted (a late reply to an earlier request), is stale.
        A sequence far behind is a board that restarted its count: accepted, as a jump."""
        if isinstance(req, mb.SetReadRequest) and data.duty != req.duty:
            self.events.event(
                "stale_reply",
                f"discarded DATA seq {data.seq} echoing duty {data.duty}, sent {req.duty}",
            )
            return False
        if self.last_seq is not None:
            step = mb.seq_distance(self.last_seq, data.seq)
            if step == 0:
                self.events.event(
                    "duplicate_reply", f"discarded DATA with the repeated sequence {data.seq}"
                )
                return False
            behind = mb.SEQ_MODULO - step
            if behind <= LATE_REPLIES:
                self.events.event(
                    "stale_reply",
                    f"discarded DATA seq {data.seq}, {behind} behind seq {self.last_seq} "
                    "already received (a late reply)",
                )
                return False
            if step != 1:
                self.events.event(
                    "seq_jump",
                    f"sequence jumped {self.last_seq} -> {data.seq}: {step - 1} reply(ies) missed",
                )
        self.last_seq = data.seq
        return True
