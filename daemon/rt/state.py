"""What the control loop takes in and gives out while it runs: its commands, statistics and
snapshot.

Commands go into the running loop through its queue as small frozen objects
(:class:`SetpointCommand`, :class:`ControllerCommand`); out of it come the run's
:class:`LoopStats` (streaming histograms and sums, one metrics module:
:mod:`daemon.metrics`) and the :class:`LoopSnapshot` it swaps in after each cycle for
readers on other threads. What a run returns at its end is :mod:`daemon.rt.result`'s.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from enum import StrEnum
from typing import ClassVar, NamedTuple

from daemon.control.base import Controller
from daemon.metrics import TrackingSums
from daemon.metrics.histogram import HistogramSet
from daemon.model import Equilibrium
from daemon.rt.interlocks import Interlock

__all__ = [
    "LoopCommand",
    "SetpointCommand",
    "ControllerCommand",
    "LoopStats",
    "LoopCounters",
    "LoopSnapshot",
]


class LoopCommand(StrEnum):
    """What the service asks of the running loop (also the kind of the event it logs)."""

    SETPOINT = "setpoint"
    CONTROLLER = "controller"


@dataclass(frozen=True)
class SetpointCommand:
    """Swap in a prepared set point; ``done(k)`` names the cycle it took effect in."""

    kind: ClassVar[LoopCommand] = LoopCommand.SETPOINT
    ref: Equilibrium
    spec: str
    done: Callable[[int], None] | None = None


@dataclass(frozen=True)
class ControllerCommand:
    """Swap in a prepared controller; ``done(k)`` names the cycle it took effect in."""

    kind: ClassVar[LoopCommand] = LoopCommand.CONTROLLER
    controller: Controller
    done: Callable[[int], None] | None = None


class LoopStats:
    """The run's statistics, updated by the loop's thread only, readable from any thread.

    Attributes:
        lateness: wake-up lateness of each cycle past its deadline (µs).
        read: the driver's read of each cycle (µs).
        compute: the controller's ``update`` (µs), for the cycles that computed.
        write: the driver's write (or stop) of each cycle (µs).
        io: the driver's read plus write (or stop) of each cycle (µs).
        tracking: the running ISE/IAE/TV(u) sums of :func:`daemon.metrics.tracking_metrics`.
    """

    __slots__ = ("add", "compute", "io", "lateness", "read", "tracking", "write")

    #: the per-stage time histograms, by the prefix their summaries and the step record use
    STAGES = ("read_us", "compute_us", "write_us")

    def __init__(self) -> None:
        times = HistogramSet()
        self.lateness, self.read, self.compute, self.write, self.io = times.hists
        #: ``add(lateness, read, compute, write, io)``: one cycle's times (µs; compute NaN for
        #: a cycle that did not compute) in one compiled call
        self.add = times.add
        self.tracking = TrackingSums()

    def stage_percentiles(self) -> dict[str, float | None]:
        """p50 and p99 of the read, compute and write times (``read_us_p50``, ...; None when
        empty): what the status reply reports of the cycle's stages."""
        out: dict[str, float | None] = {}
        for prefix, hist in zip(self.STAGES, (self.read, self.compute, self.write)):
            p50, p99 = hist.percentiles([50, 99])
            out[f"{prefix}_p50"] = p50 if p50 == p50 else None
            out[f"{prefix}_p99"] = p99 if p99 == p99 else None
        return out


class LoopCounters(NamedTuple):
    """The loop's event counters (a new tuple each time one changes)."""

    overruns: int = 0
    skipped_ticks: int = 0
    dropped_records: int = 0


class LoopSnapshot(NamedTuple):
    """What the loop publishes after each cycle (immutable; ``loop.snapshot`` swaps it whole).

    Attributes:
        k: steps done (the index of the next step).
        t: plant time of the last step (s).
        h, h_true: measured and true levels of the last step (m; None where missing).
        u: the applied voltage (None: pump stopped).
        ref: the set point in force; ``setpoint`` its spec ("" for the schedule's).
        controller: the controller's name.
        interlock: the interlock state.
        lateness_us, compute_us: the last cycle's.
        counters: overruns, skipped ticks and records the recorder refused.
        spin_us: the spin in force (learned or fixed; None off the real-time thread).
        stats: the run's live :class:`LoopStats` (histograms and running sums).
    """

    k: int
    t: float
    h: list[float | None]
    h_true: list[float] | None
    u: float | None
    ref: Equilibrium
    setpoint: str
    controller: str
    interlock: Interlock
    lateness_us: float
    compute_us: float
    counters: LoopCounters
    spin_us: float | None
    stats: LoopStats
    #: the last cycle's driver read and write (or stop) times (µs)
    read_us: float
    write_us: float
