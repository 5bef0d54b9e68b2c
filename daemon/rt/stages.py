"""The five stages of one control cycle, and the state of the run they share.

:meth:`ControlLoop.cycle <daemon.rt.loop.ControlLoop.cycle>` runs them in order, each with
its own error path: :meth:`~CycleStages._read` (the driver's read, timed: ``read_us``; a
plant fault becomes the cycle's :class:`~daemon.rt.interlocks.Fault`),
:meth:`~CycleStages._check` (the reading's validity and the interlocks,
:mod:`daemon.rt.interlocks`), :meth:`~CycleStages._compute` (the controller's update,
timed: ``compute_us``, and the clamp; a controller's error ends the run),
:meth:`~CycleStages._write` (the driver's write or stop, timed: ``write_us``; a failed write
is a bad cycle) and :meth:`~CycleStages._record` (the step record, the run's histograms,
the snapshot). So an operator who sees a late cycle can tell whether the driver or the
controller took the time.

What the loop publishes. After every cycle the loop swaps in one
:class:`~daemon.rt.state.LoopSnapshot`, a small immutable object (the last step, the
counters, the learned spin and a reference to the run's
:class:`~daemon.rt.state.LoopStats`); readers on other threads (the status reply, the
status line, exporters) take ``loop.snapshot`` and format it on their own side, so that
nothing a client asks costs the loop's thread more than that one reference swap.

:class:`~daemon.rt.loop.ControlLoop` is a :class:`CycleStages` with what makes a run of
cycles: the set point schedule, the service's commands, the tick sources and the end.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

from daemon.control.base import Controller, Estimate
from daemon.model import Equilibrium, PlantParams, clamp_command
from daemon.rt.interlocks import Fault, FaultKind, Interlock, Interlocks
from daemon.rt.settings import LoopSettings
from daemon.rt.state import LoopCounters, LoopSnapshot, LoopStats
from daemon.rt.ticks import exact_clock
from drivers.base import Driver, PlantFault, Reading, SensorFault, Status

__all__ = ["CycleStages", "Computed", "EventSink"]

#: ``event(kind, message, **fields)``: where the loop's events go
EventSink = Callable[..., Any]

#: builds the snapshot of every cycle without the named tuple's keyword handling
_new_snapshot = tuple.__new__

#: the stages' clock (ns), looked up once
_now_ns = time.perf_counter_ns

#: the step record's estimate fields of a cycle without an estimate
_NO_ESTIMATE = (None, None, None, None)

#: what the compute stage hands on: (u_cmd, u, diagnostics, estimate, compute_us); a plain
#: tuple, the cheapest object to hand from stage to stage at every cycle
Computed = tuple[float | None, float | None, dict[str, Any], Estimate | None, float]


class CycleStages:
    """The stages of one cycle against a driver and a controller, with interlocks.

    ``record`` takes each step record (non-blocking, returns False when dropped),
    ``event(kind, message, **fields)`` each event; ``on_event`` (optional) is called with
    every event from the loop's thread as well (the service logs them).
    """

    def __init__(
        self,
        driver: Driver,
        controller: Controller,
        params: PlantParams,
        settings: LoopSettings,
        record: Callable[[dict[str, Any]], bool],
        event: EventSink,
        on_event: EventSink | None = None,
    ) -> None:
        self.driver = driver
        self.controller = controller
        self.params = params
        self.settings = settings
        self._sink = record
        self._event = event
        self._on_event = on_event
        self.period = settings.period
        #: the period in whole nanoseconds and the ticks below which :meth:`plant_time` uses it
        #: (0: the period is not a whole number of nanoseconds)
        self._period_ns, self._exact_ticks = exact_clock(settings.period)
        # e.g. a simulated plant's parameter changes, on this loop's clock
        driver.event_sink = self._emit
        #: whether the driver has events of its own to drain after each cycle: one that keeps
        #: the base class's drain_events (which has none) is not asked at every cycle
        self._drains = type(driver).drain_events is not Driver.drain_events
        self.k = 0
        self.tick = 0
        self.setpoint_spec = ""
        self.interlocks = Interlocks(settings, self._emit)
        self.dropped_records = 0
        self.stats = LoopStats()
        self.counters = LoopCounters()
        self.spin_us: float | None = None
        #: the last published :class:`LoopSnapshot` (None before the first cycle)
        self.snapshot: LoopSnapshot | None = None
        #: the last computed cycle's (levels, set point): what the rehearsal runs on
        self._last_input: tuple[Any, Equilibrium] | None = None

    # ---------------------------------------------------------------- the clock and events

    def plant_time(self) -> float:
        """The plant time of tick ``self.tick`` (s), ``round(tick * period, 9)``: in short
        decimals, 0.57 and not 0.5700000000000001.

        Below :func:`~daemon.rt.ticks.exact_clock`'s bound the same double comes from integers
        (one correctly rounded division), without ``round``'s decimal conversion at every cycle.
        """
        tick = self.tick
        if tick < self._exact_ticks:
            return tick * self._period_ns / 1_000_000_000
        return round(tick * self.period, 9)

    def _emit(self, kind: str, message: str, **fields: Any) -> None:
        fields.setdefault("t", self.plant_time())
        fields.setdefault("k", self.k)
        self._event(kind, message, **fields)
        if self._on_event is not None:
            self._on_event(kind, message, **fields)

    def _driver_events(self) -> None:
        """Log the driver's own events (timeouts, a lost and a restored link) at this (t, k)."""
        for e in self.driver.drain_events():
            kind = "recovered" if e.kind == "reconnected" else "fault"
            self._emit(
                kind, f"{self.driver.name} driver: {e.message}", source="driver", problem=e.kind
            )

    # ---------------------------------------------------------------- the stages

    def _read(self) -> tuple[Reading | None, Fault | None, int]:
        """The driver's read, timed (ns); a fault of the plant becomes the cycle's fault."""
        r0 = _now_ns()
        try:
            reading: Reading | None = self.driver.read()
            fault = None
        except SensorFault as exc:  # the rest of the sample is still logged
            reading, fault = exc.reading, Fault(FaultKind.of(exc), str(exc))
        except PlantFault as exc:
            reading, fault = None, Fault(FaultKind.of(exc), str(exc))
        return reading, fault, _now_ns() - r0

    def _check(
        self, reading: Reading | None, h: list[Any], fault: Fault | None, t: float
    ) -> tuple[Fault | None, float | None]:
        """The interlocks (:meth:`Interlocks.check <daemon.rt.interlocks.Interlocks.check>`): the
        cycle's fault and the voltage a bad cycle applies (None: stop)."""
        return self.interlocks.check(reading, h, fault, t)

    @property
    def interlock(self) -> Interlock:
        """The interlock state in force."""
        return self.interlocks.state

    def _compute(self, reading: Reading, ref: Equilibrium) -> Computed:
        """The controller's update (timed) and the clamp; a controller's error ends the run."""
        c0 = _now_ns()
        cmd = self.controller.update(reading.h, ref)
        compute_us = (_now_ns() - c0 + 5) // 10 / 100  # µs to 0.01 (see _record)
        self._last_input = (reading.h, ref)
        u_cmd = float(cmd.u)
        u = clamp_command(u_cmd, self.params)
        self.interlocks.last_u = u
        diag = cmd.diagnostics  # a fresh dict per update as a rule: copied only if it is not one
        return (
            u_cmd,
            u,
            diag if type(diag) is dict else dict(diag),
            self.controller.estimate(),
            compute_us,
        )

    def _write(self, u: float | None, bad: bool, t: float) -> tuple[float | None, int]:
        """The driver's write of ``u`` (a stop for None), timed (ns); a failed write books a
        bad cycle (unless the cycle is ``bad`` already) and counts as a stopped pump. Returns
        the voltage applied (None: stopped) and the time."""
        w0 = _now_ns()
        try:
            if u is None:
                self.driver.stop()
            else:
                self.driver.write(u)
        except PlantFault as exc:
            if not bad:
                self.interlocks.bad(Fault(FaultKind.of(exc), f"write failed: {exc}"), t)
            u = None
        write_ns = _now_ns() - w0
        self.controller.applied(u)
        if self._drains:
            self._driver_events()
        return u, write_ns

    def _record(
        self,
        t: float,
        ref: Equilibrium,
        reading: Reading | None,
        h: list[Any],
        u: float | None,
        computed: Computed,
        read_ns: int,
        write_ns: int,
        lateness_us: float,
    ) -> None:
        """The step record to the recorder (a refused record is counted), then the run's
        statistics and the snapshot."""
        u_cmd, _, diag, est, compute_us = computed
        h_est, d_est, h_target, u_target = _NO_ESTIMATE if est is None else est
        h_true = (
            reading.h_true.tolist() if reading is not None and reading.h_true is not None else None
        )
        rec = {
            "k": self.k,
            "t": t,
            "h": h,
            "h_true": h_true,
            "h_ref": list(ref.h),
            "u": u,
            "u_cmd": u_cmd,
            "controller": self.controller.name,
            "compute_us": compute_us,
            "read_us": (read_ns + 5) // 10 / 100,  # µs to 0.01, as round(x, 2) but faster
            "write_us": (write_ns + 5) // 10 / 100,
            "lateness_us": round(lateness_us, 2) if lateness_us else 0.0,  # 0: virtual time
            "interlock": self.interlocks.state,
            "status": int(reading.status) if reading is not None else int(Status.NONE),
            "diag": diag,
            "h_est": h_est,
            "d_est": d_est,
            "h_target": h_target,
            "u_target": u_target,
        }
        if not self._sink(rec):
            self.dropped_records += 1
            self.counters = self.counters._replace(dropped_records=self.dropped_records)
        self._publish(rec, ref, read_ns, write_ns, lateness_us, u_cmd is not None)

    def _publish(
        self,
        rec: dict[str, Any],
        ref: Equilibrium,
        read_ns: int,
        write_ns: int,
        lateness_us: float,
        computed: bool,
    ) -> None:
        """Add the cycle to the run's statistics and swap in the new :class:`LoopSnapshot`."""
        stats = self.stats
        compute_us = rec["compute_us"]
        stats.add(
            lateness_us,
            read_ns / 1000.0,
            compute_us if computed else math.nan,
            write_ns / 1000.0,
            (read_ns + write_ns) / 1000.0,
        )
        h, h_true, u = rec["h"], rec["h_true"], rec["u"]
        level_src = h_true if h_true is not None else h
        if None not in level_src:
            stats.tracking.add(level_src, ref.h, math.nan if u is None else u)
        self.k += 1
        self.snapshot = _new_snapshot(
            LoopSnapshot,
            (
                self.k,
                rec["t"],
                h,
                h_true,
                u,
                ref,
                self.setpoint_spec,
                self.controller.name,
                self.interlocks.state,
                rec["lateness_us"],
                compute_us,
                self.counters,
                self.spin_us,
                stats,
                rec["read_us"],
                rec["write_us"],
            ),
        )

    def _rehearse(self) -> None:
        """The controller's :meth:`~daemon.control.base.Controller.warm` on the last computed
        cycle's input (nothing before the first)."""
        last = self._last_input
        if last is not None:
            self.controller.warm(last[0], last[1])
