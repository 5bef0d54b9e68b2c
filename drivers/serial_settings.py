"""``[driver.serial]``: the settings of the serial board driver (:mod:`drivers.serial_board`).

The board's port, the timing of its requests and retries, its watchdog, the level
calibration and the reconnect back-off, each declared once with
:func:`~daemon.config.setting` (``deploy/tankd.toml`` lists every key with its default).
"""

from __future__ import annotations

from dataclasses import dataclass

from daemon.config import ConfigError, Section, check, setting
from drivers import mtboard as mb
from drivers.mtboard_calibration import Calibration

__all__ = ["SerialSettings"]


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
        Calibration.gains, unit="m", doc="level calibration H = gain * (count - bias) (m)"
    )
    biases: tuple[float, float, float] = setting(
        Calibration.biases, doc="the calibration's bias of each channel (counts)"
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
            Calibration(self.gains, self.biases)
        except ValueError as exc:
            raise ConfigError(
                f"driver.serial.gains/biases = {list(self.gains)}/{list(self.biases)}: {exc}"
            ) from None
