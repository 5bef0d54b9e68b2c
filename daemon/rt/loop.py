"""The fixed-period control loop: read, check, compute, write, record; with interlocks.

One cycle (:meth:`ControlLoop.cycle`) is five stages, each with its own error path:
``_read`` (the driver's read, timed: ``read_us``; a plant fault becomes the cycle's
:class:`Fault`), ``_check`` (the reading's validity and the interlocks below), ``_compute``
(the controller's update, timed: ``compute_us``, and the clamp; a controller's error ends
the run), ``_write`` (the driver's write or stop, timed: ``write_us``; a failed write is a
bad cycle) and ``_record`` (the step record, the run's histograms, the snapshot). So an
operator who sees a late cycle can tell whether the driver or the controller took the time.

Timing. Cycle ``n`` is due at the absolute deadline ``t0 + n*Ts`` on the monotonic clock.
asyncio's own timers wake too late for 100 Hz (epoll takes millisecond timeouts), so the
real-time cycle runs in a dedicated thread that sleeps to each deadline with
``clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME)`` (timer slack lowered to 1 ns for that
thread) and spins the last ``spin_us`` (adaptive by default: see :class:`AbsoluteSleeper`).
With ``warm`` (the default) it wakes a learned budget earlier still and rehearses the
compute on the last cycle's input (:meth:`Controller.warm
<daemon.control.base.Controller.warm>`; :class:`~daemon.rt.sleep.Rehearsal`), skipped when
it would not end before the deadline: the host lets that code go cold while the thread
sleeps.
In real time the loop runs, by default, in a process of its own (``loop.process``;
:mod:`daemon.service.loop_process`), which polls the service's commands at
:attr:`ControlLoop.boundary` and hands its records and events to a shared-memory ring; with the loop
in the service's process, the service's asyncio loop keeps the control socket, signals, supervision
and shutdown; the two sides talk through a thread-safe queue of small frozen commands
(:class:`SetpointCommand`, :class:`ControllerCommand`; into the loop) and callbacks that the service
marshals with ``call_soon_threadsafe`` (out of it). A cycle that ends after the next deadline is an
overrun: it is counted and logged, and the missed ticks are skipped keeping the phase (never a burst
of catch-up cycles). ``tick = "asyncio"`` runs the same cycle on the event loop with
``asyncio.sleep`` (the naive tick, kept to measure against); ``fast`` runs without sleeping on
virtual time.

Interlocks (:mod:`daemon.rt.interlocks`): a level at the high limit stops the pump until the
levels are below it again; a bad reading or a failed write holds the last command for a
few cycles, then stops the pump; a fault that persists ``fault_timeout_s`` ends the run
with exit code :data:`EXIT_FAULT` (so that systemd restarts the service).

What the loop publishes. After every cycle the loop swaps in one :class:`LoopSnapshot`, a
small immutable object (the last step, the counters, the learned spin and a reference to
the run's :class:`LoopStats`); readers on other threads (the status reply, the status
line, exporters) take ``loop.snapshot`` and format it on their own side, so that nothing a
client asks costs the loop's thread more than that one reference swap.

The module is longer than 500 lines: the ``[loop]`` settings and one class whose parts (the
stages, the service's side, the runners) share the run's state; the states and commands
(:mod:`daemon.rt.state`), the interlocks (:mod:`daemon.rt.interlocks`) and the sleeper
(:mod:`daemon.rt.sleep`) live in modules of their own.
"""

from __future__ import annotations

import asyncio
import logging
import math
import queue
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

from daemon import sched
from daemon.control.base import Controller, Estimate
from daemon.model import Equilibrium, PlantParams, clamp_command
from daemon.rt.interlocks import Fault, FaultKind, Interlock, Interlocks
from daemon.rt.settings import LoopSettings
from daemon.rt.sleep import MAX_LEARNED_SPIN_NS, AbsoluteSleeper, Rehearsal
from daemon.rt.state import (
    ControllerCommand,
    LoopCounters,
    LoopSnapshot,
    LoopStats,
    RunResult,
    SetpointCommand,
)
from drivers.base import Driver, PlantFault, Reading, SensorFault, Status

__all__ = ["ControlLoop", "EXIT_OK", "EXIT_ERROR", "EXIT_FAULT", "EXACT_CLOCK_S", "start_thread"]

log = logging.getLogger(__name__)

EXIT_OK = 0
#: an unexpected error in the loop (a controller or driver bug): pump stopped, log finished
EXIT_ERROR = 1
#: a plant fault that persisted past ``fault_timeout_s``: pump stopped, log finished
EXIT_FAULT = 3


EventSink = Callable[..., Any]

#: plant times below this (s) have a float product ``tick * period`` within half a nanosecond of
#: ``tick * ns / 10**9``: the period's own rounding (2**-53 of it, so at most 2**-32 s over the
#: product) and the product's (half an ulp, at most 2**-33 s) add up to less than 5e-10 s
EXACT_CLOCK_S = 2.0**21


def _exact_clock(period: float) -> tuple[int, int]:
    """``(ns, ticks)``: the period in whole nanoseconds, if it is the double nearest to such a
    whole number, and the ticks below :data:`EXACT_CLOCK_S` of plant time; else ``(0, 0)``.

    For such a period and tick ``n`` below that bound, ``round(n * period, 9)`` is the double
    nearest to the decimal ``n * ns / 10**9`` (the product is within half a nanosecond of it),
    which is what the integer division ``n * ns / 1_000_000_000`` gives.
    """
    ns = round(period * 1e9)
    if ns <= 0 or ns / 1e9 != period:
        return 0, 0
    return ns, math.ceil(EXACT_CLOCK_S / period)


#: builds the snapshot of every cycle without the named tuple's keyword handling
_new_snapshot = tuple.__new__


#: the interlock state in which the cycle computes, as a module constant (a global is found
#: faster than an enum's member)
_OK = Interlock.OK

#: the stages' clock (ns), looked up once
_now_ns = time.perf_counter_ns

#: the step record's estimate fields of a cycle without an estimate
_NO_ESTIMATE = (None, None, None, None)

#: what the compute stage hands on: (u_cmd, u, diagnostics, estimate, compute_us); a plain
#: tuple, the cheapest object to hand from stage to stage at every cycle
Computed = tuple[float | None, float | None, dict[str, Any], Estimate | None, float]


class ControlLoop:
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
        self.driver = driver
        self.controller = controller
        self.params = params
        self.settings = settings
        self._schedule = list(setpoints)
        #: the time of the schedule's next entry after the set point in force (-inf: look)
        self._next_change = -math.inf
        self._sink = record
        self._event = event
        self._on_event = on_event
        self.period = settings.period
        #: the period in whole nanoseconds and the ticks below which :meth:`plant_time` uses it
        #: (0: the period is not a whole number of nanoseconds)
        self._period_ns, self._exact_ticks = _exact_clock(settings.period)
        driver.event_sink = (
            self._emit
        )  # e.g. a simulated plant's parameter changes, on this loop's clock
        #: whether the driver has events of its own to drain after each cycle: one that keeps
        #: the base class's drain_events (which has none) is not asked at every cycle
        self._drains = type(driver).drain_events is not Driver.drain_events
        self.end_tick = None if not duration else max(1, round(duration / settings.period))
        self.commands: queue.SimpleQueue[SetpointCommand | ControllerCommand] = queue.SimpleQueue()
        #: called at the start of every cycle, before the commands are applied (the loop
        #: process polls the service's commands there); None: nothing to poll
        self.boundary: Callable[[], None] | None = None
        #: the ``done`` of commands applied this cycle, told once its snapshot is in place
        self._applied: list[Callable[[int], None]] = []
        self.k = 0
        self.tick = 0
        self.ref = setpoints[0][1]
        self.setpoint_spec = ""
        self.interlocks = Interlocks(settings, self._emit)
        self.overruns = 0
        self.skipped_ticks = 0
        self.dropped_records = 0
        self.stats = LoopStats()
        self.counters = LoopCounters()
        self.spin_us: float | None = None
        #: the last published :class:`LoopSnapshot` (None before the first cycle)
        self.snapshot: LoopSnapshot | None = None
        self._stop_reason: str | None = None
        #: when the real-time tick woke for the cycle due now (monotonic ns)
        self._woke_ns = 0
        self._cpu0 = 0.0
        #: the last computed cycle's (levels, set point): what the rehearsal runs on
        self._last_input: tuple[Any, Equilibrium] | None = None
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

        A manual set point replaces the scenario's schedule for the rest of the run.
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

    # ---------------------------------------------------------------- events

    def _emit(self, kind: str, message: str, **fields: Any) -> None:
        fields.setdefault("t", self.plant_time())
        fields.setdefault("k", self.k)
        self._event(kind, message, **fields)
        if self._on_event is not None:
            self._on_event(kind, message, **fields)

    # ---------------------------------------------------------------- one cycle

    def plant_time(self) -> float:
        """The plant time of tick ``self.tick`` (s), ``round(tick * period, 9)``: in short
        decimals, 0.57 and not 0.5700000000000001.

        Below :func:`_exact_clock`'s bound the same double comes from integers (one correctly
        rounded division), without ``round``'s decimal conversion at every cycle.
        """
        tick = self.tick
        if tick < self._exact_ticks:
            return tick * self._period_ns / 1_000_000_000
        return round(tick * self.period, 9)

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

    def _driver_events(self) -> None:
        """Log the driver's own events (timeouts, a lost and a restored link) at this (t, k)."""
        for e in self.driver.drain_events():
            kind = "recovered" if e.kind == "reconnected" else "fault"
            self._emit(
                kind, f"{self.driver.name} driver: {e.message}", source="driver", problem=e.kind
            )

    def cycle(self, lateness_us: float) -> None:
        """One cycle at tick ``self.tick``: read, check (interlocks), compute, write, record.

        Each stage has its own error path: a fault of the read or a bad reading is booked
        by the check (hold, stop, or the end of the run); a failed write stops the pump; an
        error of the controller ends the run (:data:`EXIT_ERROR`).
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
        """Add the cycle to the run's statistics and swap in the new :class:`LoopSnapshot`,
        then tell the commands applied this cycle (``done``)."""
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
        if self._applied:  # a status read after the reply sees what the reply says
            for done in self._applied:
                done(self.k - 1)
            self._applied.clear()

    # ---------------------------------------------------------------- runners

    def _done(self) -> bool:
        return (
            self._stop_reason is not None
            or self.interlocks.fatal is not None
            or (self.end_tick is not None and self.tick >= self.end_tick)
        )

    def _overrun(self, t0_ns: int, end_ns: int) -> None:
        """After a cycle that ended past the next deadline: skip the missed ticks, keeping the
        phase."""
        period_ns = round(self.period * 1e9)
        if end_ns > t0_ns + self.tick * period_ns:
            next_tick = (end_ns - t0_ns) // period_ns + 1
            missed = next_tick - self.tick
            self.overruns += 1
            self.skipped_ticks += missed
            self.counters = self.counters._replace(
                overruns=self.overruns, skipped_ticks=self.skipped_ticks
            )
            self._emit(
                "overrun",
                f"cycle {self.k - 1} ended {(end_ns - t0_ns - self.tick * period_ns) / 1e3:.0f} µs "
                f"past the next deadline: {missed} tick(s) skipped",
                skipped=missed,
            )
            self.tick = next_tick
            self.driver.skip_ticks(missed)  # a simulated plant passes them too

    def run_thread(self) -> RunResult:
        """Real time in the calling thread (the service starts a dedicated one)."""
        s = self.settings
        if s.spin_us < 0:  # adaptive: start at the earlier fixed default, learn from there
            sleeper = AbsoluteSleeper(
                150_000,
                target_ns=round(s.lateness_target_us * 1000),
                max_spin_ns=min(round(self.period * 1e9 / 2), MAX_LEARNED_SPIN_NS),
            )
        else:
            sleeper = AbsoluteSleeper(round(s.spin_us * 1000))
        self.spin_us = sleeper.spin_ns / 1000.0
        warning = sleeper.enter_thread(s.realtime_priority)
        if warning:
            log.warning(warning)
        rehearsal = self._rehearsal = Rehearsal(self._rehearse) if s.warm else None

        def ticks() -> None:
            for deadline in self._deadlines():
                sleeper.sleep_until(deadline, rehearsal)
                self._woke_ns = time.monotonic_ns()
                self.spin_us = sleeper.spin_ns / 1000.0

        return self._run(ticks)

    def _rehearse(self) -> None:
        """The controller's :meth:`~daemon.control.base.Controller.warm` on the last computed
        cycle's input (nothing before the first)."""
        last = self._last_input
        if last is not None:
            self.controller.warm(last[0], last[1])

    def _deadlines(self) -> Iterator[int]:
        """The real-time ticks: yields each cycle's deadline (monotonic ns) for the caller to
        sleep to; the caller stamps ``_woke_ns`` as it wakes (before anything else, so that
        the lateness is the wake-up's alone); then runs the cycle with its lateness and skips
        the ticks an overrun missed."""
        period_ns = round(self.period * 1e9)
        t0 = time.monotonic_ns() + period_ns
        while not self._done():
            deadline = t0 + self.tick * period_ns
            yield deadline
            self.cycle((self._woke_ns - deadline) / 1000.0)
            self.tick += 1
            self._overrun(t0, time.monotonic_ns())

    def run_fast(self) -> RunResult:
        """Virtual time: no sleeping, lateness 0 (each tick advances a simulated plant by Ts)."""

        def ticks() -> None:
            while not self._done():
                self.cycle(0.0)
                self.tick += 1

        return self._run(ticks)

    async def run_asyncio(self) -> RunResult:
        """Real time on the event loop with ``asyncio.sleep`` to each deadline (the naive tick)."""
        scheduling = sched.current()
        # the same chance as the thread
        warning = AbsoluteSleeper(0).enter_thread(self.settings.realtime_priority)
        if warning:
            log.warning(warning)
        wall0 = self._start_clock()
        error: BaseException | None = None
        try:
            self._begin()
            for deadline in self._deadlines():
                await asyncio.sleep(max(0.0, (deadline - time.monotonic_ns()) / 1e9))
                self._woke_ns = time.monotonic_ns()
        except BaseException as exc:
            error = exc
        finally:
            scheduling.restore()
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

    def _end(self, error: BaseException | None, wall0: float) -> RunResult:
        """Stop the pump, log the stop and build the result."""
        try:
            self.driver.stop()
            pump = "stopped"
        except PlantFault as exc:
            pump = f"stop failed: {exc}"
        self._driver_events()
        if error is not None:
            code, reason = EXIT_ERROR, f"error: {type(error).__name__}: {error}"
            log.error("control loop failed", exc_info=error)
            self._emit("fault", reason, problem="error")
        elif self.interlocks.fatal is not None:
            code, reason = EXIT_FAULT, self.interlocks.fatal
            self._emit("fault", reason, problem="timeout")
        elif self._stop_reason is not None:
            code, reason = EXIT_OK, self._stop_reason
        else:
            code, reason = EXIT_OK, "duration reached"
        self._emit(
            "stop",
            f"loop stopped ({reason}); pump {pump}",
            reason=reason,
            pump=pump,
            exit_code=code,
            steps=self.k,
            overruns=self.overruns,
        )
        return RunResult(
            exit_code=code,
            reason=reason,
            steps=self.k,
            overruns=self.overruns,
            skipped_ticks=self.skipped_ticks,
            lateness=self.stats.lateness.summary("lateness_us"),
            compute=self.stats.compute.summary("compute_us"),
            metrics=self.stats.tracking.metrics(),
            wall_s=time.perf_counter() - wall0,
            plant_s=self.tick * self.period,
            cpu_s=time.process_time() - self._cpu0,
            io=self.stats.io.summary("io_us"),
            read=self.stats.read.summary("read_us"),
            write=self.stats.write.summary("write_us"),
            spin_us=self.spin_us,
            rehearsals=None if self._rehearsal is None else self._rehearsal.runs,
            rehearsals_skipped=None if self._rehearsal is None else self._rehearsal.skipped,
            rehearsal_budget_us=None
            if self._rehearsal is None
            else self._rehearsal.budget_ns / 1000.0,
        )


def start_thread(loop: ControlLoop, done: Callable[[RunResult], object]) -> threading.Thread:
    """Run ``loop`` (real time or fast, per its settings) in a dedicated thread; then call
    ``done(result)``."""

    def main() -> None:
        done(loop.run_fast() if loop.settings.fast else loop.run_thread())

    th = threading.Thread(target=main, name="tankd-loop", daemon=True)
    th.start()
    return th
