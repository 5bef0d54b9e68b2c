"""The serial board driver: an MT-BOARD (``docs/protocol.md``) behind the driver lifecycle.

Configuration: ``[driver.serial]``, :class:`SerialSettings` (``deploy/tankd.toml`` lists every
key with its default).

Opening: flush, IDENT (another protocol major is refused), INFO (protocol 1.1: whether the
board simulates its plant in lock-step, and with which period; a 1.0 board answers ERROR 2
and is a real-time board), WATCHDOG, STOP. On virtual time (``loop.fast``) the driver
refuses, right after INFO and before anything that could enable the pump, any board but a
lock-step one whose period equals the loop's (:class:`VirtualTimeRefused`, exit code 2).

Cycle (see :mod:`drivers.base`): ``write(u)`` sends SET_READ(duty, enable) and keeps the
DATA reply for the next ``read()``; the first ``stop()`` after running sends STOP (pump off
at once), later stopped cycles send SET_READ(0, enable cleared), which keeps the link, the
board's watchdog and a lock-step emulator's clock going; ``read()`` returns the kept
reply, or does a READ when there is none (the first cycle, after a STOP or a fault).

Robustness: every request waits at most ``reply_timeout_ms`` and is retried while the
cycle budget allows; all requests of one cycle (``read`` then ``write``/``stop``) share that
one budget, which ``read`` starts. A stop whose cycle has no time left is sent without
waiting for its reply (the pump-off request must get its chance); a ``write`` is then not
sent at all (a command the driver cannot confirm would make the log lie); stale bytes are
drained before each request; replies that do not
belong to the request (wrong type, a duty echo that differs, a repeated sequence number)
are discarded; garbage and bad checksums are counted; a sequence jump is logged as missed
replies. When the port disappears the driver raises :class:`~drivers.base.LinkLost` and
reconnects in a background thread with exponential backoff; until then ``read``/``write``/
``stop`` raise ``LinkLost`` at once, so the loop keeps its cadence with the pump in its
safe state (the board's own watchdog stops the pump meanwhile). Every event is logged and
kept in :meth:`SerialBoardDriver.drain_events` and :meth:`SerialBoardDriver.counters`.

The module is over 500 lines because the driver is one state machine (the open link, the
cycle's budget, the kept reply, the reconnect thread) whose parts read and write the same
state under one lock; the link with its decoder (``_Link``) is the seam to split along.
"""

from __future__ import annotations

import collections
import contextlib
import logging
import math
import select
import socket
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, NoReturn

import serial

from daemon.config import ConfigError, Section, check, load_section, setting
from daemon.model import PlantParams
from drivers import mtboard as mb
from drivers.base import (
    Driver,
    DriverEvent,
    LinkLost,
    PlantTimeout,
    ProtocolError,
    Reading,
    SensorFault,
    Status,
)

__all__ = [
    "SerialSettings",
    "SerialBoardDriver",
    "DriverEvent",
    "IncompatibleBoard",
    "BoardRefused",
    "VirtualTimeRefused",
    "make",
]

log = logging.getLogger(__name__)


class IncompatibleBoard(ProtocolError):
    """The device is not an MT-BOARD, or speaks another protocol major version."""


class BoardRefused(ProtocolError):
    """The board answered ERROR to a request it will not accept however often it is sent."""


class VirtualTimeRefused(ConfigError):
    """Virtual time (``loop.fast``) over a board whose plant does not advance in lock-step with
    the loop."""


@dataclass(frozen=True)
class SerialSettings(Section):
    """``[driver.serial]``: the board's port, timing, retries, watchdog and calibration (one
    declaration per key below)."""

    SECTION = "driver.serial"

    port: str = setting(
        "",
        flag="--port",
        doc="a device path (/dev/ttyACM0) or a pyserial URL (socket://host:port)",
    )
    baud: int = setting(
        115200,
        lo=0,
        lo_open=True,
        allowed="a positive baud rate such as 115200",
        doc="ignored by pseudo-terminals, USB CDC ports and sockets",
    )
    reply_timeout_ms: float = setting(
        5.0,
        lo=0,
        lo_open=True,
        hi=10000,
        unit="ms",
        allowed="a time in (0, 10000] ms",
        doc="wait for one reply (the board answers within 2 ms)",
    )
    retries: int = setting(
        1,
        lo=0,
        hi=10,
        allowed="a whole number in 0..10",
        doc="further attempts per request, as far as the cycle budget allows",
    )
    cycle_budget_ms: float = setting(
        0.0,
        lo=0,
        hi=60000,
        unit="ms",
        allowed="0 (80 % of the loop period) or a time in ms",
        doc="time all requests of one cycle may take together; 0 = 80 % of the loop period",
    )
    open_timeout_ms: float = setting(
        200.0,
        lo=0,
        lo_open=True,
        hi=60000,
        unit="ms",
        allowed="a time in (0, 60000] ms",
        doc="wait for each reply while opening (IDENT, INFO, WATCHDOG, STOP)",
    )
    open_retries: int = setting(
        3,
        lo=0,
        hi=100,
        allowed="a whole number in 0..100",
        doc="further attempts per request while opening",
    )
    watchdog_ms: int = setting(
        500,
        lo=0,
        hi=mb.WATCHDOG_MAX_MS,
        unit="ms",
        allowed=f"0 (off) or 1..{mb.WATCHDOG_MAX_MS} ms",
        doc="board watchdog (ms, 0 = off); must exceed two loop periods",
    )
    gains: tuple[float, float, float] = setting(
        mb.Calibration.gains, unit="m", doc="level calibration H = gain * (count - bias) (m)"
    )
    biases: tuple[float, float, float] = setting(
        mb.Calibration.biases, doc="the calibration's bias of each channel (counts)"
    )
    reconnect_min_ms: float = setting(
        100.0,
        lo=0,
        lo_open=True,
        unit="ms",
        allowed="a positive time up to reconnect_max_ms",
        doc="background reconnect back-off after a lost link: the first wait, doubled up to "
        "reconnect_max_ms",
    )
    reconnect_max_ms: float = setting(
        2000.0, unit="ms", doc="the longest wait between two reconnect attempts"
    )

    def validate(self) -> None:
        """The back-off's order and a calibration the codec accepts."""
        check(
            self.reconnect_min_ms <= self.reconnect_max_ms,
            "driver.serial.reconnect_min_ms",
            self.reconnect_min_ms,
            "a positive time up to reconnect_max_ms",
        )
        try:
            mb.Calibration(self.gains, self.biases)
        except ValueError as exc:
            raise ConfigError(
                f"driver.serial.gains/biases = {list(self.gains)}/{list(self.biases)}: {exc}"
            ) from None


#: status bits whose rising edge is an event worth a log line
_EDGE_BITS = {
    Status.WATCHDOG_TRIPPED: ("watchdog_tripped", "the board's watchdog stopped the pump"),
    Status.OVERFLOW: (
        "overflow",
        "the board's overflow switch is on (a level at or above its switching level)",
    ),
    Status.SENSOR_FAULT: ("sensor_fault", "the board reports a level sensor fault"),
}


class _Link:
    """One open port and its reply decoder (replaced whole on reconnect)."""

    def __init__(self, port: serial.SerialBase) -> None:
        self.port = port
        self.decoder = mb.ReplyDecoder()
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


_CORRUPT = object()  # a reply arrived with a bad checksum: resend at once


class SerialBoardDriver(Driver):
    """The MT-BOARD over pyserial (see the module docstring)."""

    name = "serial"

    def __init__(self, settings: SerialSettings, params: PlantParams) -> None:
        self.settings = settings
        self.params = params
        self.cal = mb.Calibration(settings.gains, settings.biases)
        self.ident: mb.IdentReply | None = None
        #: the board's INFO reply; None for a 1.0 board (ERROR 2 to INFO): a real-time board
        self.info: mb.InfoReply | None = None
        self._cycle_end: float | None = None
        self._link: _Link | None = None
        self._kept: mb.DataReply | None = None
        self._stop_sent = True
        self._last_status = Status.NONE
        self._lock = threading.Lock()
        self._closing = threading.Event()
        self._reconnector: threading.Thread | None = None
        self._fatal: ProtocolError | None = None
        self._events: collections.deque[DriverEvent] = collections.deque(maxlen=1000)
        self._counters: collections.Counter[str] = collections.Counter()

    # ---------------------------------------------------------------- events

    def _event(self, kind: str, message: str, level: int = logging.WARNING) -> None:
        log.log(level, "serial %s: %s", kind, message)
        with self._lock:
            self._counters[kind] += 1
            self._events.append(DriverEvent(time.monotonic(), kind, message))

    def drain_events(self) -> list[DriverEvent]:
        """The events since the last call (oldest first; at most the last 1000)."""
        with self._lock:
            out = list(self._events)
            self._events.clear()
        return out

    def counters(self) -> dict[str, int]:
        """How often each event kind happened, plus requests, replies and decoder drops."""
        with self._lock:
            return dict(self._counters)

    # ---------------------------------------------------------------- connection

    @property
    def budget_s(self) -> float:
        """Time all requests of one cycle (with retries) may take together."""
        if self.settings.cycle_budget_ms > 0:
            return self.settings.cycle_budget_ms / 1000.0
        return 0.8 * self.period

    def _connect(self) -> _Link:
        """Open the port, flush, IDENT, WATCHDOG and STOP: a board ready with its pump off."""
        port, write_timeout = self._open_port()
        link = _Link(port)
        try:
            port.reset_input_buffer()
            port.reset_output_buffer()
            # opening has no cycle to keep: pyserial reports a write that a loaded host delayed
            # past write_timeout as failed, so the open sequence writes with the open timeout
            port.write_timeout = max(write_timeout, self.settings.open_timeout_ms / 1000.0)
            ident, info = self._handshake(link)
            port.write_timeout = write_timeout
        except (serial.SerialException, OSError) as exc:
            link.close()
            raise LinkLost(
                f"serial port {self.settings.port!r} failed while opening the board: {exc}"
            ) from exc
        except BaseException:
            link.close()
            raise
        self.ident, self.info = ident, info
        return link

    def _open_port(self) -> tuple[serial.SerialBase, float]:
        """The open port (exclusive when local, no Nagle delay over TCP) and its write timeout."""
        s = self.settings
        # a board that stops reading fills the output buffer: a write must then fail within a cycle
        write_timeout = max(self.budget_s, s.reply_timeout_ms / 1000.0)
        try:
            port = serial.serial_for_url(
                s.port, baudrate=s.baud, timeout=0, write_timeout=write_timeout, do_not_open=True
            )
            if "://" not in s.port:
                port.exclusive = True  # two daemons must not drive one board
            port.open()
        except (serial.SerialException, OSError, ValueError) as exc:
            raise LinkLost(
                f"cannot open serial port {s.port!r}: {exc}; check driver.serial.port (or --port)"
            ) from exc
        sock = getattr(port, "_socket", None)  # pyserial's socket:// port keeps its socket here
        if isinstance(sock, socket.socket) and sock.family in (socket.AF_INET, socket.AF_INET6):
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        return port, write_timeout

    def _handshake(self, link: _Link) -> tuple[mb.IdentReply, mb.InfoReply | None]:
        """IDENT, INFO (none from a 1.0 board), WATCHDOG and STOP, each with the open timeout."""
        s = self.settings
        timeout = s.open_timeout_ms / 1000.0
        budget = timeout * (s.open_retries + 1)

        def ask(request: Any, want: type, **kw: Any) -> Any:
            return self._transact(link, request, want, timeout, s.open_retries, budget, **kw)

        ident = ask(mb.IdentRequest(), mb.IdentReply)
        assert isinstance(ident, mb.IdentReply)
        self._check_ident(ident)
        reply = ask(mb.InfoRequest(), mb.InfoReply, accept_error=mb.ErrorCode.UNKNOWN_CODE)
        info = reply if isinstance(reply, mb.InfoReply) else None
        self._check_virtual_time(info)
        ask(mb.WatchdogRequest(s.watchdog_ms), mb.AckReply)
        ack = ask(mb.StopRequest(), mb.AckReply)
        assert isinstance(ack, mb.AckReply)
        if ack.status & Status.PUMP_ENABLED:
            raise ProtocolError(
                f"the board at {s.port!r} still reports the pump enabled after STOP: "
                "refusing to run it"
            )
        return ident, info

    def _check_ident(self, ident: mb.IdentReply) -> None:
        if ident.name != mb.MAGIC:
            raise IncompatibleBoard(
                f"the device at {self.settings.port!r} is not an MT-BOARD (it names itself "
                f"{ident.name!r}, expected {mb.MAGIC!r}); check driver.serial.port"
            )
        if ident.major != mb.PROTOCOL_MAJOR:
            raise IncompatibleBoard(
                f"the board at {self.settings.port!r} speaks MT-BOARD protocol "
                f"{ident.major}.{ident.minor}, this driver speaks {mb.PROTOCOL_MAJOR}.x: use a "
                f"board (firmware) of protocol {mb.PROTOCOL_MAJOR}"
            )

    def _check_virtual_time(self, info: mb.InfoReply | None) -> None:
        """On virtual time, refuse any board but a lock-step one whose period is the loop's."""
        if not self.virtual_time:
            return
        want_us = round(self.period * 1e6)
        if info is None:
            why = "it is a real-time board (protocol 1.0: it answers INFO with ERROR 2)"
        elif not info.lockstep:
            why = "it reports a plant that runs on the wall clock (INFO: lock-step flag clear)"
        elif info.period_us != want_us:
            why = (
                f"its lock-step period is {info.period_us} µs, "
                f"the loop's (loop.period) {want_us} µs"
            )
        else:
            return
        raise VirtualTimeRefused(
            f"loop.fast = true (--fast) is refused for the board at {self.settings.port!r}: {why}. "
            "Virtual time needs a lock-step board whose period equals loop.period (tankd emulate "
            "--lockstep with emulator.period = loop.period); on a real-time board run without "
            "--fast"
        )

    def open(self) -> None:
        """Connect: flush, IDENT (refusing another protocol major), INFO (refusing a board that
        cannot follow virtual time), enable the watchdog, STOP."""
        s = self.settings
        if s.watchdog_ms and s.watchdog_ms / 1000.0 <= 2 * self.period:
            raise ConfigError(
                f"driver.serial.watchdog_ms = {s.watchdog_ms} is not allowed: it must exceed two "
                f"loop periods ({2000 * self.period:g} ms), or the board stops the pump between "
                "cycles"
            )
        self._closing.clear()
        self._fatal = None
        self._link = self._connect()
        self._kept = None
        self._stop_sent = True
        assert self.ident is not None
        clock = (
            "real time"
            if self.info is None or not self.info.lockstep
            else f"lock-step {self.info.period_us} µs"
        )
        log.log(
            logging.INFO if s.watchdog_ms else logging.WARNING,
            "serial: %s: MT-BOARD protocol %d.%d, %s, %s",
            s.port,
            self.ident.major,
            self.ident.minor,
            clock,
            f"watchdog {s.watchdog_ms} ms" if s.watchdog_ms else "watchdog OFF",
        )

    def close(self) -> None:
        """STOP the pump (best effort) and release the port; stops a background reconnect.

        Safe to call twice.
        """
        self._closing.set()
        worker = self._reconnector
        if worker is not None:
            worker.join(timeout=5.0)
            self._reconnector = None
        with self._lock:
            link, self._link = self._link, None
        if link is None:
            return
        try:
            timeout = self.settings.open_timeout_ms / 1000.0
            self._transact(link, mb.StopRequest(), mb.AckReply, timeout, 1, 2 * timeout)
        except Exception as exc:
            log.warning(
                "serial: STOP on close failed (%s); the board's watchdog will stop the pump", exc
            )
        link.close()

    def _lose(self, link: _Link, exc: BaseException) -> LinkLost:
        """The port failed: drop it, start reconnecting in the background; the error to raise."""
        with self._lock:
            if self._link is link:
                self._link = None
        link.close()
        self._kept = None
        self._event(
            "link_lost",
            f"serial port {self.settings.port!r} lost ({exc}); reconnecting in the background",
            logging.ERROR,
        )
        self._start_reconnect()
        return LinkLost(f"serial port {self.settings.port!r} lost: {exc}")

    def _start_reconnect(self) -> None:
        if self._closing.is_set() or (
            self._reconnector is not None and self._reconnector.is_alive()
        ):
            return
        self._reconnector = threading.Thread(
            target=self._reconnect_worker, name="serial-reconnect", daemon=True
        )
        self._reconnector.start()

    def _reconnect_worker(self) -> None:
        s = self.settings
        delay = s.reconnect_min_ms / 1000.0
        attempt = 0
        while not self._closing.wait(delay):
            attempt += 1
            try:
                link = self._connect()
            except (IncompatibleBoard, VirtualTimeRefused) as exc:
                self._fatal = (
                    exc if isinstance(exc, IncompatibleBoard) else IncompatibleBoard(str(exc))
                )
                self._event("incompatible_board", str(exc), logging.ERROR)
                return
            except Exception as exc:
                log.info(
                    "serial: reconnect attempt %d failed: %s (next in %.2f s)", attempt, exc, delay
                )
                delay = min(2 * delay, s.reconnect_max_ms / 1000.0)
                continue
            if self._closing.is_set():
                link.close()
                return
            self._kept = None
            self._stop_sent = True
            with self._lock:
                self._link = link
            self._event(
                "reconnected",
                f"{s.port} is back after {attempt} attempt(s); the pump is stopped",
                logging.INFO,
            )
            return

    def _current(self) -> _Link:
        link = self._link
        if link is not None:
            return link
        if self._fatal is not None:
            raise self._fatal
        if self._reconnector is not None and self._reconnector.is_alive():
            raise LinkLost(
                f"serial port {self.settings.port!r} is lost; reconnecting in the background"
            )
        raise LinkLost(f"serial port {self.settings.port!r} is not open")

    # ---------------------------------------------------------------- transactions

    def _drain(self, link: _Link) -> None:
        """Drop what arrived since the last reply: by the protocol it answers nothing to come."""
        stale = link.port.read(4096)
        if stale:
            items = link.decoder.feed(stale)
            frames = sum(1 for x in items if not isinstance(x, mb.Rejected))
            self._event(
                "stale_bytes",
                f"discarded {len(stale)} byte(s) ({frames} frame(s)) before a request",
                logging.INFO,
            )
        link.decoder.reset()

    def _transact(
        self,
        link: _Link,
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
            self._drain(link)
            link.port.write(raw)
            with self._lock:
                self._counters["requests"] += 1
            now = time.monotonic()
            got = self._await(link, req, expect, now + min(timeout, max(end - now, 0.0)))
            if got is None:
                last_problem = "no reply"
                self._event(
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
                    f"the board at {self.settings.port!r} gave no valid reply to {name} after "
                    f"{attempt} attempt(s) in {1000 * (now - start):.1f} ms (last: {last_problem})"
                )
            with self._lock:
                self._counters["retries"] += 1

    def _judge(
        self, got: Any, req: mb.Request, name: str, accept_error: mb.ErrorCode | None
    ) -> tuple[mb.Reply | None, str]:
        """What one reply means: the answer to return (None: try again) and what was wrong.

        Raises :class:`BoardRefused` for an ERROR that a retry cannot fix.
        """
        if isinstance(got, mb.ErrorReply) and got.error == accept_error:
            return got, ""
        if isinstance(got, mb.ErrorReply):
            self._event("error_reply", f"the board answered {name} with {got.describe()}")
            if got.error == mb.ErrorCode.OUT_OF_RANGE:
                raise BoardRefused(f"the board refused {name} {req}: {got.describe()}")
            return None, got.describe()
        if got is _CORRUPT:
            return None, "a corrupted reply"
        with self._lock:
            self._counters["replies"] += 1
        if isinstance(got, (mb.AckReply, mb.DataReply)):
            self._note_status(Status(got.status & 0x0F), f"{mb.ReplyCode(got.code).name} to {name}")
        reply: mb.Reply = got
        return reply, ""

    def _await(self, link: _Link, req: mb.Request, expect: type, deadline: float) -> Any:
        """Read until a reply to ``req`` arrives; None at the deadline."""
        dec = link.decoder
        code: int = expect.code  # type: ignore[attr-defined]  # every reply class has its code
        before = (
            dec.stats.garbage_bytes,
            dec.stats.bad_checksum,
            dec.stats.truncated,
            dec.stats.unknown_codes,
        )
        try:
            while True:
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                chunk = link.read(dec.bytes_wanted() or (mb.REPLY_DATA_LEN[code] + 2), left)
                for item in dec.feed(chunk):
                    if isinstance(item, mb.Rejected):
                        if item.reason is mb.ErrorCode.BAD_CHECKSUM:
                            return _CORRUPT
                        continue
                    if isinstance(item, mb.ErrorReply):
                        return item
                    if not isinstance(item, expect):
                        self._event(
                            "stale_reply",
                            f"discarded a {type(item).__name__} while waiting for "
                            f"{expect.__name__}",
                            logging.INFO,
                        )
                        continue
                    if isinstance(item, mb.DataReply) and not self._accept_data(link, req, item):
                        continue
                    return item
        finally:
            after = (
                dec.stats.garbage_bytes,
                dec.stats.bad_checksum,
                dec.stats.truncated,
                dec.stats.unknown_codes,
            )
            g, c, t, u = (a - b for a, b in zip(after, before))
            if c:
                self._event("bad_checksum", f"dropped {c} reply frame(s) with a bad checksum")
            elif g:
                self._event(
                    "garbage",
                    f"skipped {g} byte(s) of garbage ({t} cut-off frame(s), {u} unknown code(s))",
                )

    def _accept_data(self, link: _Link, req: mb.Request, data: mb.DataReply) -> bool:
        """Whether a DATA reply answers ``req``: a SET_READ must be echoed; a repeated sequence is
        stale."""
        if isinstance(req, mb.SetReadRequest) and data.duty != req.duty:
            self._event(
                "stale_reply",
                f"discarded DATA seq {data.seq} echoing duty {data.duty}, sent {req.duty}",
                logging.INFO,
            )
            return False
        if link.last_seq is not None:
            step = mb.seq_distance(link.last_seq, data.seq)
            if step == 0:
                self._event(
                    "duplicate_reply", f"discarded DATA with the repeated sequence {data.seq}"
                )
                return False
            if step != 1:
                self._event(
                    "seq_jump",
                    f"sequence jumped {link.last_seq} -> {data.seq}: {step - 1} reply(ies) missed",
                )
        link.last_seq = data.seq
        return True

    def _cycle(self, req: mb.Request, expect: type) -> mb.Reply:
        """One request inside what is left of the cycle's budget.

        A failing port becomes :class:`LinkLost`.

        With no time left, a stop (STOP, or SET_READ with the pump disabled) is sent without
        waiting for its reply and anything else is not sent; both raise :class:`PlantTimeout`.
        """
        link = self._current()
        s = self.settings
        now = time.monotonic()
        left = (self._cycle_end if self._cycle_end is not None else now + self.budget_s) - now
        try:
            if left <= 0:
                self._budget_spent(link, req)
            return self._transact(link, req, expect, s.reply_timeout_ms / 1000.0, s.retries, left)
        except serial.SerialTimeoutException as exc:
            # the board reads nothing: drop what it did not take, so that it never gets a backlog
            # of old requests
            link.port.reset_output_buffer()
            self._event("timeout", f"the board takes no bytes: {exc}")
            raise PlantTimeout(
                f"the board at {s.port!r} takes no bytes (output buffer full): {exc}"
            ) from exc
        except (serial.SerialException, OSError) as exc:
            raise self._lose(link, exc) from exc

    def _budget_spent(self, link: _Link, req: mb.Request) -> NoReturn:
        """No time left in this cycle for ``req``: send it unawaited if it stops the pump, and raise
        PlantTimeout."""
        with self._lock:
            self._counters["budget_spent"] += 1
        stopping = isinstance(req, mb.StopRequest) or (
            isinstance(req, mb.SetReadRequest) and not req.enable
        )
        if stopping:
            self._drain(link)
            link.port.write(req.encode())
            with self._lock:
                self._counters["requests"] += 1
        raise PlantTimeout(
            f"the cycle's budget of {1000 * self.budget_s:.1f} ms was spent before "
            f"{mb.RequestCode(req.code).name}: "
            + ("sent without waiting for its reply" if stopping else "not sent")
        )

    # ---------------------------------------------------------------- cycle

    def read(self) -> Reading:
        """The kept DATA reply of the last SET_READ, or a fresh READ.

        Dead sensors raise :class:`SensorFault`.
        """
        self._cycle_end = time.monotonic() + self.budget_s  # the cycle's one budget starts here
        data = self._kept
        self._kept = None
        if data is None:
            got = self._cycle(mb.ReadRequest(), mb.DataReply)
            assert isinstance(got, mb.DataReply)
            data = got
        return self._reading(data)

    def _note_status(self, status: Status, where: str) -> None:
        """Log the status bits that just came on (watchdog trip, overflow, sensor fault)."""
        rising = status & ~self._last_status
        self._last_status = status
        for bit, (kind, text) in _EDGE_BITS.items():
            if rising & bit:
                self._event(kind, f"{text} ({where})")

    def _reading(self, data: mb.DataReply) -> Reading:
        status = Status(data.status & 0x0F)
        h = self.cal.to_metres(data.counts)
        reading = Reading(t=time.monotonic(), h=h, status=status, seq=data.seq)
        dead = tuple(i + 1 for i, c in enumerate(data.counts) if c == 0)
        if dead or status & Status.SENSOR_FAULT:
            names = ", ".join(f"H{c}" for c in dead) or "an unnamed channel"
            raise SensorFault(
                f"level sensor {names} is dead (count 0, DATA seq {data.seq})",
                channels=dead,
                reading=Reading(
                    t=reading.t, h=h, status=status | Status.SENSOR_FAULT, seq=data.seq
                ),
            )
        return reading

    def write(self, u: float) -> None:
        """SET_READ(duty of ``u``, pump enabled); keeps the DATA reply for the next ``read``."""
        if not (math.isfinite(u) and self.params.u_min <= u <= self.params.u_max):
            raise mb.ValueRangeError(
                f"pump command {u!r} V is outside the control range "
                f"{self.params.u_min}..{self.params.u_max} V"
            )
        duty = mb.volts_to_duty(u)
        self._kept = None
        try:
            got = self._cycle(mb.SetReadRequest(duty, mb.FLAG_PUMP_ENABLE), mb.DataReply)
        finally:
            self._cycle_end = None
        assert isinstance(got, mb.DataReply)
        self._kept = got
        self._stop_sent = False

    def stop(self) -> None:
        """STOP the first time (pump off at once); then SET_READ(0, enable cleared), which keeps the
        link alive."""
        self._kept = None
        try:
            if not self._stop_sent:
                got: mb.Reply = self._cycle(mb.StopRequest(), mb.AckReply)
                self._stop_sent = True
            else:
                got = self._cycle(mb.SetReadRequest(0, 0), mb.DataReply)
                assert isinstance(got, mb.DataReply)
                self._kept = got
        finally:
            self._cycle_end = None
        assert isinstance(got, (mb.AckReply, mb.DataReply))
        if got.status & Status.PUMP_ENABLED:
            self._stop_sent = False  # send STOP again next time
            self._event(
                "stop_ignored",
                "the board still reports the pump enabled after being told to stop",
                logging.ERROR,
            )
            raise ProtocolError(
                f"the board at {self.settings.port!r} still reports the pump enabled after a stop"
            )


def make(table: Mapping[str, Any], params: PlantParams) -> SerialBoardDriver:
    """Build the serial board driver from ``[driver.serial]``.

    Bad keys and values raise ``ConfigError``.
    """
    settings = load_section(SerialSettings, table, "driver.serial")
    if not settings.port:
        raise ConfigError(
            "driver.serial.port is not set: give the board's device (e.g. /dev/ttyACM0) or a "
            "pyserial URL (socket://host:port, rfc2217://host:port) in [driver.serial] or with "
            "--port"
        )
    return SerialBoardDriver(settings, params)
