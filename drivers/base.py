"""The driver lifecycle and the one exception family for plant faults.

A driver knows bytes and units, nothing of control. Its lifecycle follows ros2_control's
hardware interface: ``open`` (configure and activate), then per cycle exactly one
``read()`` followed by exactly one of ``write(u)`` or ``stop()``, and ``close`` at the end.
Every hook the service and the loop use is declared here with a default (as python-can's
``BusABC`` does), so that neither reaches past this interface: ``period`` and
``virtual_time`` (set before ``open``), ``event_sink`` (set by the loop),
``describe()``, ``drain_events()`` and ``skip_ticks()`` (called by the loop after an
overrun).

Cycle semantics (shared by every driver, so that runs are comparable bit for bit):

- ``read()`` returns the measurement for the current cycle.
- ``write(u)`` applies ``u`` volts for the coming period; ``stop()`` puts the pump in
  its safe state (off) for the coming period. Both end the cycle: a simulated plant
  advances by one period there, and a board that combines set and read in one round
  trip may do that round trip there and hand its reply to the next ``read()``.
- Faults raise a :class:`PlantFault` subclass; the loop decides what to do.

A public import path, kept stable for plug-ins (docs/plugins.md): :class:`Driver`,
:class:`Reading`, :class:`Status`, the :class:`PlantFault` family and :class:`DriverEvent`,
with the types a factory ``make(table, params)`` uses (:class:`~daemon.model.PlantParams`,
and :class:`~daemon.config.ConfigError` for a bad value of its table).
"""

from __future__ import annotations

import enum
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from daemon.config import ConfigError
from daemon.model import PlantParams

__all__ = [
    "ConfigError",
    "PlantParams",
    "Status",
    "Reading",
    "PlantFault",
    "PlantTimeout",
    "SensorFault",
    "LinkLost",
    "ProtocolError",
    "DriverEvent",
    "Driver",
]


class Status(enum.IntFlag):
    """Plant status bits (the serial board's status byte; simulation drivers set the same)."""

    NONE = 0
    PUMP_ENABLED = 1
    WATCHDOG_TRIPPED = 2
    OVERFLOW = 4
    SENSOR_FAULT = 8


class Reading(NamedTuple):
    """One measurement (immutable; a named tuple, which a driver builds each cycle several
    times faster than a frozen dataclass).

    Attributes:
        t: time of the sample (s): plant time for simulations, monotonic time for hardware.
        h: the three levels (m), top tank first; never contains a dead sensor's value.
        status: status bits.
        seq: the driver's sample counter (the board's DATA sequence, or the cycle index).
        h_true: the plant's true levels (m) where the driver knows them (a simulation with
            measurement noise), else None; metrics use them, controllers never see them.
    """

    t: float
    h: NDArray[np.float64]
    status: Status = Status.NONE
    seq: int = 0
    h_true: NDArray[np.float64] | None = None


class PlantFault(Exception):
    """Base of every fault of the plant or its link; the loop's interlocks catch this."""

    kind: str = "fault"


class PlantTimeout(PlantFault):
    """The plant did not answer in time."""

    kind = "timeout"


class SensorFault(PlantFault):
    """A level sensor is dead or invalid; ``channels`` (1-based) name which.

    ``reading`` carries the rest of the sample (with the dead channels as NaN) for the log.
    """

    kind = "sensor_fault"

    def __init__(
        self, message: str, channels: tuple[int, ...] = (), reading: Reading | None = None
    ) -> None:
        super().__init__(message)
        self.channels = channels
        self.reading = reading


class LinkLost(PlantFault):
    """The link to the plant is gone (port unplugged, FMU crashed)."""

    kind = "link_lost"


class ProtocolError(PlantFault):
    """The plant answered something the protocol does not allow."""

    kind = "protocol_error"


@dataclass(frozen=True)
class DriverEvent:
    """Something a driver noticed on its own.

    ``kind`` (``timeout``, ``link_lost``, ...), monotonic time ``t``, text ``message``.
    """

    t: float
    kind: str
    message: str


class Driver(ABC):
    """A plant behind the read/write lifecycle described in the module docstring."""

    #: name used in configuration and logs (``fmu``, ``serial``)
    name: str = "driver"

    #: the loop period (s), set by whoever opens the driver (the service, a campaign run) before
    #: ``open``: a simulated plant advances by exactly this much per cycle and plans its fault
    #: windows with it at ``open``; hardware may use it for its own watchdog
    period: float = 0.01

    #: set by the service before ``open`` when the loop runs on virtual time (``loop.fast``):
    #: without sleeping, one period of plant time per cycle. A driver whose plant cannot
    #: follow that (a board on the wall clock) must refuse in ``open`` with a
    #: :class:`~daemon.config.ConfigError`, before it enables the pump
    virtual_time: bool = False

    #: where a driver reports events of its own that belong on the loop's clock (a simulated
    #: plant's parameter changes): ``sink(kind, message, t=..., k=..., **fields)``, called on
    #: the loop's thread; set by the loop, None (the default) drops them
    event_sink: Callable[..., Any] | None = None

    def describe(self) -> dict[str, Any]:
        """What the log's metadata records about the plant behind this driver (``name`` at
        least)."""
        return {"name": self.name}

    @abstractmethod
    def open(self) -> None:
        """Connect and configure; after this, the pump is stopped until the first ``write``."""

    @abstractmethod
    def read(self) -> Reading:
        """The measurement for this cycle; raises :class:`PlantFault` on faults."""

    @abstractmethod
    def write(self, u: float) -> None:
        """Apply ``u`` volts for the coming period (the caller has clamped it)."""

    @abstractmethod
    def stop(self) -> None:
        """Put the pump in its safe state (off) for the coming period."""

    @abstractmethod
    def close(self) -> None:
        """Stop the pump and release the plant; safe to call twice."""

    def skip_ticks(self, ticks: int) -> None:  # noqa: B027 - optional hook
        """The loop skipped ``ticks`` ticks after the last cycle (an overrun), so no cycle
        reads or writes in them. A rig's time passes by itself, its board holding the last
        command (nothing to do: the default); a simulated plant passes them before its next
        reading, with the last command held (or the pump stopped, if it was)."""

    def drain_events(self) -> list[DriverEvent]:
        """The driver's own events since the last call, oldest first (none by default).

        The loop drains them after every cycle, so that each is logged at the cycle in
        which it happened.
        """
        return []

    def __enter__(self) -> Driver:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
