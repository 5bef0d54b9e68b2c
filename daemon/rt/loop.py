"""The fixed-period control loop: one run of cycles against a driver, with interlocks.

:class:`ControlLoop` is the loop the service runs, in the loop process or in a thread of
its own: the five stages of a cycle and the state they share come from
:class:`~daemon.rt.stages.CycleStages`; here are what makes them a run: the set point
schedule, the service's commands applied at the start of a cycle, the choice of tick
source (:mod:`daemon.rt.ticks`: real time in a thread, the naive asyncio tick, or virtual
time) and the end (the pump stopped, the :class:`~daemon.rt.result.RunResult`).

In real time the loop runs, by default, in a process of its own (``loop.process``;
:mod:`daemon.service.loop_process`), which polls the service's commands at
:attr:`ControlLoop.boundary` and hands its records and events to a shared-memory ring; with
the loop in the service's process, the service's asyncio loop keeps the control socket,
signals, supervision and shutdown; the two sides talk through a thread-safe queue of small
frozen commands (:class:`~daemon.rt.state.SetpointCommand`,
:class:`~daemon.rt.state.ControllerCommand`; into the loop) and callbacks that the service
marshals with ``call_soon_threadsafe`` (out of it).

Interlocks (:mod:`daemon.rt.interlocks`): a level at the high limit stops the pump until
the levels are below it again; a bad reading or a failed write holds the last command for
a few cycles, then stops the pump; a fault that persists ``fault_timeout_s`` ends the run
with exit code :data:`~daemon.rt.result.EXIT_FAULT` (so that systemd restarts the service).
"""

from __future__ import annotations

import logging
import math
import queue
import time
from collections.abc import Callable
from typing import Any

from daemon.control.base import Controller
from daemon.model import Equilibrium, PlantParams
from daemon.rt.interlocks import Interlock
from daemon.rt.result import RunResult, ending
from daemon.rt.settings import LoopSettings
from daemon.rt.sleep import Rehearsal
from daemon.rt.stages import Computed, CycleStages, EventSink
from daemon.rt.state import ControllerCommand, SetpointCommand
from daemon.rt.ticks import OnEventLoop, RealTime, virtual
from drivers.base import Driver, PlantFault

__all__ = ["ControlLoop"]

log = logging.getLogger(__name__)

#: the interlock state in which the cycle computes, as a module constant (a global is found
#: faster than an enum's member)
_OK = Interlock.OK


class ControlLoop(CycleStages):
    """One run of the control cycle against a driver, with interlocks and recording.

    ``record`` takes each step record (non-blocking, returns False when dropped),
    ``event(kind, message, **fields)`` each event; both are the recorder's methods in the
    service. ``setpoints`` is the schedule ``[(t_from, Equilibrium), ...]`` (ascending,
    first at 0), already prepared on the controller. ``on_event`` (optional) is called
    with every event from the loop's thread as well (the service logs them).
    """

    def __init__(
        self,
        driver: Driver,
        controller: Controller,
        params: PlantParams,
        settings: LoopSettings,
        setpoints: list[tuple[float, Equilibrium]],
        record: Callable[[dict[str, Any]], bool],
        event: EventSink,
        duration: float | None = None,
        on_event: EventSink | None = None,
    ) -> None:
        if not setpoints:
            raise ValueError("the loop needs at least one set point")
        super().__init__(driver, controller, params, settings, record, event, on_event)
        self._schedule = list(setpoints)
        #: the time of the schedule's next entry after the set point in force (-inf: look)
        self._next_change = -math.inf
        self.ref = setpoints[0][1]
        self.end_tick = None if not duration else max(1, round(duration / settings.period))
        self.commands: queue.SimpleQueue[SetpointCommand | ControllerCommand] = queue.SimpleQueue()
        #: called at the start of every cycle, before the commands are applied (the loop
        #: process polls the service's commands there); None: nothing to poll
        self.boundary: Callable[[], None] | None = None
        #: in real time, run before the deadline in the time the tick would spin (the loop
        #: process does the part of its boundary that receives nothing there); None: nothing
        self.early_boundary: Callable[[], None] | None = None
        #: the ``done`` of commands applied this cycle, told once its snapshot is in place
        #: (and the release of the set points they replaced)
        self._applied: list[Callable[[int], None]] = []
        self.overruns = 0
        self.skipped_ticks = 0
        self._stop_reason: str | None = None
        self._cpu0 = 0.0
        self._rehearsal: Rehearsal | None = None

    # ---------------------------------------------------------------- the service's side

    def request_stop(self, reason: str) -> None:
        """Ask the loop to finish its cycle, stop the pump and end (thread-safe)."""
        if self._stop_reason is None:
            self._stop_reason = reason

    def submit_setpoint(
        self, ref: Equilibrium, spec: str, done: Callable[[int], None] | None = None
    ) -> None:
        """Swap in a prepared set point at the start of the next cycle; ``done(k)`` names it,
        called once that cycle's snapshot (what a status request reads) is in place.

        A manual set point replaces the scenario's schedule for the rest of the run; the
        controller forgets the set points replaced (:meth:`Controller.forget
        <daemon.control.base.Controller.forget>`).
        """
        self.commands.put(SetpointCommand(ref, spec, done))

    @property
    def schedule(self) -> list[tuple[float, Equilibrium]]:
        """The set point schedule in force (a manual set point replaces it)."""
        return list(self._schedule)

    def submit_controller(
        self, controller: Controller, done: Callable[[int], None] | None = None
    ) -> None:
        """Swap in another controller (already prepared for the current set point) next cycle;
        ``done(k)`` as for :meth:`submit_setpoint`."""
        self.commands.put(ControllerCommand(controller, done))

    # ---------------------------------------------------------------- one cycle

    def cycle(self, lateness_us: float) -> None:
        """One cycle at tick ``self.tick``: read, check (interlocks), compute, write, record.

        Each stage has its own error path: a fault of the read or a bad reading is booked
        by the check (hold, stop, or the end of the run); a failed write stops the pump; an
        error of the controller ends the run (:data:`~daemon.rt.result.EXIT_ERROR`).
        """
        t = self.plant_time()
        if self.boundary is not None:
            self.boundary()
        if not self.commands.empty():
            self._apply_commands()
        ref = self._ref_at(t)
        reading, fault, read_ns = self._read()
        h: list[Any] = reading.h.tolist() if reading is not None else [None, None, None]
        fault, u = self._check(reading, h, fault, t)
        computed: Computed
        if fault is None and self.interlocks.state is _OK:
            assert reading is not None
            computed = self._compute(reading, ref)
            u = computed[1]
        else:
            computed = (None, None, {}, None, 0.0)
        u, write_ns = self._write(u, fault is not None, t)
        self._record(t, ref, reading, h, u, computed, read_ns, write_ns, lateness_us)
        if self._applied:  # a status read after the reply sees what the reply says
            for done in self._applied:
                done(self.k - 1)
            self._applied.clear()

    def _apply_commands(self) -> None:
        while not self.commands.empty():
            cmd = self.commands.get_nowait()
            if isinstance(cmd, SetpointCommand):
                self._apply_setpoint(cmd)
            else:
                self._apply_controller(cmd)
            if cmd.done is not None:
                self._applied.append(cmd.done)

    def _apply_setpoint(self, cmd: SetpointCommand) -> None:
        ref, spec = cmd.ref, cmd.spec
        replaced = {self.ref, *(eq for _, eq in self._schedule)}
        self._schedule = [(0.0, ref)]
        self._next_change = -math.inf
        self.ref, self.setpoint_spec = ref, spec
        self._emit(
            cmd.kind,
            f"set point {spec} applied: {ref.describe()}",
            phase="applied",
            spec=spec,
            h_ref=list(ref.h),
            u_ref=ref.u,
            tank=ref.tank,
            design_key=self.controller.design_key(ref),
        )
        # the schedule and set point replaced can never be served again in this run: their
        # designs are released (a set point asked for again is prepared again), so that a
        # service whose set point changes for months keeps one design, not one per change;
        # at the end of this cycle, after its write, with the commands' ``done``
        self._applied.append(lambda _k: self._forget(replaced))

    def _forget(self, refs: set[Equilibrium]) -> None:
        """The controller forgets ``refs`` but for the set points in force now (a later command
        of the same cycle may have brought one back)."""
        reachable = {self.ref, *(eq for _, eq in self._schedule)}
        for old in refs - reachable:
            self.controller.forget(old)

    def _apply_controller(self, cmd: ControllerCommand) -> None:
        old, controller = self.controller.name, cmd.controller
        self.controller.bind_events(None)
        self.controller = controller
        controller.bind_events(self._emit)
        self._emit(
            cmd.kind,
            f"controller {old} -> {controller.name}",
            phase="applied",
            name=controller.name,
            previous=old,
        )

    def _ref_at(self, t: float) -> Equilibrium:
        if t + 1e-9 < self._next_change:  # nothing due before the schedule's next entry
            return self.ref
        ref = self._schedule[0][1]
        self._next_change = math.inf
        for t_from, eq in self._schedule:
            if t + 1e-9 >= t_from:
                ref = eq
            else:
                self._next_change = t_from
                break
        if ref is not self.ref:
            self.ref = ref
            self._emit(
                "setpoint",
                f"scheduled set point: {ref.describe()}",
                phase="applied",
                spec="schedule",
                h_ref=list(ref.h),
                u_ref=ref.u,
                tank=ref.tank,
                design_key=self.controller.design_key(ref),
            )
        return ref

    # ---------------------------------------------------------------- runners

    def finished(self) -> bool:
        """Whether the run is over: a stop asked for, a fatal fault or the duration reached."""
        return (
            self._stop_reason is not None
            or self.interlocks.fatal is not None
            or (self.end_tick is not None and self.tick >= self.end_tick)
        )

    def skip(self, missed: int, late_ns: int) -> None:
        """After a cycle that ended ``late_ns`` past the next deadline: count the overrun, log
        it and pass the ``missed`` ticks (a simulated plant passes them too)."""
        self.overruns += 1
        self.skipped_ticks += missed
        self.counters = self.counters._replace(
            overruns=self.overruns, skipped_ticks=self.skipped_ticks
        )
        self._emit(
            "overrun",
            f"cycle {self.k - 1} ended {late_ns / 1e3:.0f} µs past the next deadline: "
            f"{missed} tick(s) skipped",
            skipped=missed,
        )
        self.tick += missed
        self.driver.skip_ticks(missed)

    def run_thread(self) -> RunResult:
        """Real time in the calling thread (the service starts a dedicated one:
        :func:`daemon.rt.ticks.start_thread`)."""
        ticks = RealTime(self, self._rehearse)
        self._rehearsal = ticks.rehearsal
        return self._run(ticks)

    def run_fast(self) -> RunResult:
        """Virtual time: no sleeping, lateness 0 (each tick advances a simulated plant by Ts)."""
        return self._run(lambda: virtual(self))

    async def run_asyncio(self) -> RunResult:
        """Real time on the event loop with ``asyncio.sleep`` to each deadline (the naive tick)."""
        ticks = OnEventLoop(self)
        wall0 = self._start_clock()
        error: BaseException | None = None
        try:
            self._begin()
            await ticks()
        except BaseException as exc:
            error = exc
        finally:
            ticks.restore()
        return self._end(error, wall0)

    def _start_clock(self) -> float:
        """Start the run's wall and CPU clocks; returns the wall clock's start."""
        self._cpu0 = time.process_time()
        return time.perf_counter()

    def _begin(self) -> None:
        self.controller.bind_events(self._emit)
        self._emit(
            "start",
            f"loop started: Ts={self.period} s, controller {self.controller.name}, "
            f"set point {self.ref.describe()}",
            period=self.period,
            controller=self.controller.name,
            h_ref=list(self.ref.h),
            tank=self.ref.tank,
        )

    def _run(self, ticks: Callable[[], None]) -> RunResult:
        wall0 = self._start_clock()
        error: BaseException | None = None
        try:
            self._begin()
            ticks()
        except BaseException as exc:
            error = exc
        return self._end(error, wall0)

    # ---------------------------------------------------------------- the end

    def _end(self, error: BaseException | None, wall0: float) -> RunResult:
        """Stop the pump, log the stop and build the result."""
        try:
            self.driver.stop()
            pump = "stopped"
        except PlantFault as exc:
            pump = f"stop failed: {exc}"
        self._driver_events()
        code, reason, problem = ending(error, self.interlocks.fatal, self._stop_reason)
        if error is not None:
            log.error("control loop failed", exc_info=error)
        if problem is not None:
            self._emit("fault", reason, problem=problem)
        self._emit(
            "stop",
            f"loop stopped ({reason}); pump {pump}",
            reason=reason,
            pump=pump,
            exit_code=code,
            steps=self.k,
            overruns=self.overruns,
        )
        return self._result(code, reason, time.perf_counter() - wall0)

    def _result(self, code: int, reason: str, wall_s: float) -> RunResult:
        """The run's :class:`~daemon.rt.result.RunResult` from its statistics."""
        stats, rehearsal = self.stats, self._rehearsal
        return RunResult(
            exit_code=code,
            reason=reason,
            steps=self.k,
            overruns=self.overruns,
            skipped_ticks=self.skipped_ticks,
            lateness=stats.lateness.summary("lateness_us"),
            compute=stats.compute.summary("compute_us"),
            metrics=stats.tracking.metrics(),
            wall_s=wall_s,
            plant_s=self.tick * self.period,
            cpu_s=time.process_time() - self._cpu0,
            io=stats.io.summary("io_us"),
            read=stats.read.summary("read_us"),
            write=stats.write.summary("write_us"),
            spin_us=self.spin_us,
            rehearsals=None if rehearsal is None else rehearsal.runs,
            rehearsals_skipped=None if rehearsal is None else rehearsal.skipped,
            rehearsal_budget_us=None if rehearsal is None else rehearsal.budget_ns / 1000.0,
        )
