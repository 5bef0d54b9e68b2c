"""Opening an MT-BOARD: the port, then the handshake that leaves the board ready, pump off.

Flush, IDENT (another protocol major is refused), INFO (protocol 1.1: whether the board
simulates its plant in lock-step, and with which period; a 1.0 board answers ERROR 2 and
is a real-time board), WATCHDOG, STOP. On virtual time (``loop.fast``) any board but a
lock-step one whose period equals the loop's is refused, right after INFO and before
anything that could enable the pump (:class:`VirtualTimeRefused`, exit code 2). The
driver (:mod:`drivers.serial_board`) opens through :func:`connect`, at first and on every
reconnect.
"""

from __future__ import annotations

import socket
from typing import Any

import serial

from daemon.config import ConfigError
from drivers import mtboard as mb
from drivers.base import LinkLost, ProtocolError, Status
from drivers.serial_link import EventLog, Link
from drivers.serial_settings import SerialSettings

__all__ = ["IncompatibleBoard", "VirtualTimeRefused", "connect"]


class IncompatibleBoard(ProtocolError):
    """The device is not an MT-BOARD, or speaks another protocol major version."""


class VirtualTimeRefused(ConfigError):
    """Virtual time (``loop.fast``) over a board whose plant does not advance in lock-step with
    the loop."""


def connect(
    s: SerialSettings, budget_s: float, period: float, virtual_time: bool, events: EventLog
) -> tuple[Link, mb.IdentReply, mb.InfoReply | None]:
    """Open the port, flush, IDENT, WATCHDOG and STOP: a board ready with its pump off.

    ``budget_s`` is the cycle's budget (the write timeout follows it), ``period`` and
    ``virtual_time`` the loop's; returns the link and the board's IDENT and INFO replies.
    """
    port, write_timeout = _open_port(s, budget_s)
    link = Link(port, s.port, events)
    try:
        port.reset_input_buffer()
        port.reset_output_buffer()
        # opening has no cycle to keep: pyserial reports a write that a loaded host delayed
        # past write_timeout as failed, so the open sequence writes with the open timeout
        port.write_timeout = max(write_timeout, s.open_timeout_ms / 1000.0)
        ident, info = _handshake(link, s, period, virtual_time)
        port.write_timeout = write_timeout
    except (serial.SerialException, OSError) as exc:
        link.close()
        raise LinkLost(f"serial port {s.port!r} failed while opening the board: {exc}") from exc
    except BaseException:
        link.close()
        raise
    return link, ident, info


def _open_port(s: SerialSettings, budget_s: float) -> tuple[serial.SerialBase, float]:
    """The open port (exclusive when local, no Nagle delay over TCP) and its write timeout."""
    # a board that stops reading fills the output buffer: a write must then fail within a cycle
    write_timeout = max(budget_s, s.reply_timeout_ms / 1000.0)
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


def _handshake(
    link: Link, s: SerialSettings, period: float, virtual_time: bool
) -> tuple[mb.IdentReply, mb.InfoReply | None]:
    """IDENT, INFO (none from a 1.0 board), WATCHDOG and STOP, each with the open timeout."""
    timeout = s.open_timeout_ms / 1000.0
    budget = timeout * (s.open_retries + 1)

    def ask(request: Any, want: type, **kw: Any) -> Any:
        return link.transact(request, want, timeout, s.open_retries, budget, **kw)

    ident = ask(mb.IdentRequest(), mb.IdentReply)
    assert isinstance(ident, mb.IdentReply)
    _check_ident(ident, s.port)
    reply = ask(mb.InfoRequest(), mb.InfoReply, accept_error=mb.ErrorCode.UNKNOWN_CODE)
    info = reply if isinstance(reply, mb.InfoReply) else None
    if virtual_time:
        _check_virtual_time(info, period, s.port)
    ask(mb.WatchdogRequest(s.watchdog_ms), mb.AckReply)
    ack = ask(mb.StopRequest(), mb.AckReply)
    assert isinstance(ack, mb.AckReply)
    if ack.status & Status.PUMP_ENABLED:
        raise ProtocolError(
            f"the board at {s.port!r} still reports the pump enabled after STOP: refusing to run it"
        )
    return ident, info


def _check_ident(ident: mb.IdentReply, where: str) -> None:
    if ident.name != mb.MAGIC:
        raise IncompatibleBoard(
            f"the device at {where!r} is not an MT-BOARD (it names itself "
            f"{ident.name!r}, expected {mb.MAGIC!r}); check driver.serial.port"
        )
    if ident.major != mb.PROTOCOL_MAJOR:
        raise IncompatibleBoard(
            f"the board at {where!r} speaks MT-BOARD protocol "
            f"{ident.major}.{ident.minor}, this driver speaks {mb.PROTOCOL_MAJOR}.x: use a "
            f"board (firmware) of protocol {mb.PROTOCOL_MAJOR}"
        )


def _check_virtual_time(info: mb.InfoReply | None, period: float, where: str) -> None:
    """Refuse (virtual time) any board but a lock-step one whose period is the loop's."""
    want_us = round(period * 1e6)
    if info is None:
        why = "it is a real-time board (protocol 1.0: it answers INFO with ERROR 2)"
    elif not info.lockstep:
        why = "it reports a plant that runs on the wall clock (INFO: lock-step flag clear)"
    elif info.period_us != want_us:
        why = f"its lock-step period is {info.period_us} µs, the loop's (loop.period) {want_us} µs"
    else:
        return
    raise VirtualTimeRefused(
        f"loop.fast = true (--fast) is refused for the board at {where!r}: {why}. "
        "Virtual time needs a lock-step board whose period equals loop.period (tankd emulate "
        "--lockstep with emulator.period = loop.period); on a real-time board run without "
        "--fast"
    )
