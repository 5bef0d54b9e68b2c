"""The running loop as the service reads and commands it, wherever the loop runs.

With the loop in this process the service holds the :class:`~daemon.rt.loop.ControlLoop`
itself; with the loop in a process of its own it holds the
:class:`~daemon.service.loop_link.LoopProcess` that stands in for it. The parts that only
read the loop's published state or submit commands to it (the control socket's handlers,
the status reply, the metrics) depend on :class:`LoopView`, which both meet, and so on
neither of them.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

from daemon.control.base import Controller
from daemon.model import Equilibrium
from daemon.rt.interlocks import Interlock
from daemon.rt.state import LoopSnapshot, LoopStats

__all__ = ["LoopView"]


class LoopView(Protocol):
    """What the service reads of a running loop and asks of it (thread-safe on its side)."""

    @property
    def period(self) -> float:
        """The loop's period (s)."""
        ...

    @property
    def k(self) -> int:
        """Cycles done."""
        ...

    @property
    def ref(self) -> Equilibrium:
        """The set point in force."""
        ...

    @property
    def setpoint_spec(self) -> str:
        """The spec of a manual set point ("" for the schedule's)."""
        ...

    @property
    def controller(self) -> Controller:
        """The controller in force (in the loop process: the service's copy)."""
        ...

    @property
    def interlock(self) -> Interlock:
        """The interlock state in force."""
        ...

    @property
    def spin_us(self) -> float | None:
        """The spin in force (µs; None off the real-time thread)."""
        ...

    @property
    def stats(self) -> LoopStats:
        """The run's statistics."""
        ...

    @property
    def snapshot(self) -> LoopSnapshot | None:
        """The last cycle's snapshot (None before the first)."""
        ...

    @property
    def schedule(self) -> list[tuple[float, Equilibrium]]:
        """The set point schedule in force."""
        ...

    def plant_time(self) -> float:
        """The loop's plant time now (s)."""
        ...

    def request_stop(self, reason: str) -> None:
        """Ask the loop to finish its cycle, stop the pump and end."""
        ...

    def submit_setpoint(
        self, ref: Equilibrium, spec: str, done: Callable[[int], None] | None = None
    ) -> None:
        """Swap in a prepared set point at a cycle boundary; ``done(k)`` once applied."""
        ...

    def submit_controller(
        self, controller: Controller, done: Callable[[int], None] | None = None
    ) -> None:
        """Swap in a prepared controller at a cycle boundary; ``done(k)`` once applied."""
        ...
