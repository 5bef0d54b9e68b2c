"""The serial board driver: an MT-BOARD (``docs/protocol.md``) behind the driver lifecycle.

Configuration: ``[driver.serial]``, :class:`~drivers.serial_settings.SerialSettings`
(``deploy/tankd.toml`` lists every key with its default).

Opening (:mod:`drivers.serial_open`): flush, IDENT (another protocol major is refused), INFO
(whether the board simulates its plant in lock-step), WATCHDOG, STOP; on virtual time
(``loop.fast``) any board but a lock-step one whose period equals the loop's is refused
(:class:`~drivers.serial_open.VirtualTimeRefused`, exit code 2).

Cycle (see :mod:`drivers.base`): ``write(u)`` sends SET_READ(duty, enable) and keeps the
DATA reply for the next ``read()``; the first ``stop()`` after running sends STOP (pump off
at once), later stopped cycles send SET_READ(0, enable cleared), which keeps the link, the
board's watchdog and a lock-step emulator's clock going; ``read()`` returns the kept
reply, or does a READ when there is none (the first cycle, after a STOP or a fault).

Robustness: every request waits at most ``reply_timeout_ms`` and is retried while the
cycle budget allows; all requests of one cycle (``read`` then ``write``/``stop``) share that
one budget, which ``read`` starts. A stop whose cycle has no time left is sent without
waiting for its reply (the pump-off request must get its chance); a ``write`` is then not
sent at all (a command the driver cannot confirm would make the log lie). Which replies
answer a request, and what the link counts, is :mod:`drivers.serial_link`. When the port
disappears the driver raises :class:`~drivers.base.LinkLost` and reconnects in a background
thread with exponential backoff; until then ``read``/``write``/``stop`` raise ``LinkLost`` at
once, so the loop keeps its cadence with the pump in its safe state (the board's own
watchdog stops the pump meanwhile). Every event is logged and kept in
:meth:`SerialBoardDriver.drain_events` and :meth:`SerialBoardDriver.counters`.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Mapping
from typing import Any, NoReturn

import serial

from daemon.config import ConfigError, load_section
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
from drivers.mtboard_calibration import Calibration, volts_to_duty
from drivers.serial_link import EventLog, Link
from drivers.serial_open import IncompatibleBoard, VirtualTimeRefused, connect
from drivers.serial_settings import SerialSettings

__all__ = ["SerialBoardDriver", "make"]

log = logging.getLogger(__name__)


class SerialBoardDriver(Driver):
    """The MT-BOARD over pyserial (see the module docstring)."""

    name = "serial"

    def __init__(self, settings: SerialSettings, params: PlantParams) -> None:
        self.settings = settings
        self.params = params
        self.cal = Calibration(settings.gains, settings.biases)
        self.ident: mb.IdentReply | None = None
        #: the board's INFO reply; None for a 1.0 board (ERROR 2 to INFO): a real-time board
        self.info: mb.InfoReply | None = None
        self._cycle_end: float | None = None
        self._link: Link | None = None
        self._kept: mb.DataReply | None = None
        self._stop_sent = True
        self._events = EventLog(log)
        self._lock = self._events.lock  # also guards the current link
        self._closing = threading.Event()
        self._reconnector: threading.Thread | None = None
        self._fatal: ProtocolError | None = None

    # ---------------------------------------------------------------- events

    def drain_events(self) -> list[DriverEvent]:
        """The events since the last call (oldest first; at most the last 1000)."""
        return self._events.drain()

    def counters(self) -> dict[str, int]:
        """How often each event kind happened, plus requests, replies and decoder drops."""
        return self._events.counters()

    # ---------------------------------------------------------------- connection

    @property
    def budget_s(self) -> float:
        """Time all requests of one cycle (with retries) may take together."""
        if self.settings.cycle_budget_ms > 0:
            return self.settings.cycle_budget_ms / 1000.0
        return 0.8 * self.period

    def _connect(self) -> Link:
        """Open the port and the board (:func:`drivers.serial_open.connect`)."""
        link, ident, info = connect(
            self.settings, self.budget_s, self.period, self.virtual_time, self._events
        )
        self.ident, self.info = ident, info
        return link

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
            link.transact(mb.StopRequest(), mb.AckReply, timeout, 1, 2 * timeout)
        except Exception as exc:
            log.warning(
                "serial: STOP on close failed (%s); the board's watchdog will stop the pump", exc
            )
        link.close()

    def _lose(self, link: Link, exc: BaseException) -> LinkLost:
        """The port failed: drop it, start reconnecting in the background; the error to raise."""
        with self._lock:
            if self._link is link:
                self._link = None
        link.close()
        self._kept = None
        self._events.event(
            "link_lost",
            f"serial port {self.settings.port!r} lost ({exc}); reconnecting in the background",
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
                self._events.event("incompatible_board", str(exc))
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
            self._events.event(
                "reconnected",
                f"{s.port} is back after {attempt} attempt(s); the pump is stopped",
            )
            return

    def _current(self) -> Link:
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
            return link.transact(req, expect, s.reply_timeout_ms / 1000.0, s.retries, left)
        except serial.SerialTimeoutException as exc:
            # the board reads nothing: drop what it did not take, so that it never gets a backlog
            # of old requests
            link.port.reset_output_buffer()
            self._events.event("timeout", f"the board takes no bytes: {exc}")
            raise PlantTimeout(
                f"the board at {s.port!r} takes no bytes (output buffer full): {exc}"
            ) from exc
        except (serial.SerialException, OSError) as exc:
            raise self._lose(link, exc) from exc

    def _budget_spent(self, link: Link, req: mb.Request) -> NoReturn:
        """No time left in this cycle for ``req``: send it unawaited if it stops the pump, and raise
        PlantTimeout."""
        self._events.count("budget_spent")
        stopping = isinstance(req, mb.StopRequest) or (
            isinstance(req, mb.SetReadRequest) and not req.enable
        )
        if stopping:
            link.drain()
            link.port.write(req.encode())
            self._events.count("requests")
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
        duty = volts_to_duty(u)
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
            self._events.event(
                "stop_ignored",
                "the board still reports the pump enabled after being told to stop",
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
