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
The service's asyncio loop keeps the control socket, signals, supervision and shutdown;
the two sides talk through a thread-safe queue of small frozen commands
(:class:`SetpointCommand`, :class:`ControllerCommand`; into the loop) and callbacks that
the service marshals with ``call_soon_threadsafe`` (out of it). A cycle that ends after
the next deadline is an overrun: it is counted and logged, and the missed ticks are
skipped keeping the phase (never a burst of catch-up cycles). ``tick = "asyncio"`` runs
the same cycle on the event loop with ``asyncio.sleep`` (the naive tick, kept to measure
against); ``fast`` runs without sleeping on virtual time.

Interlocks (each logged as an ``interlock``/``fault``/``recovered`` event):

- a level at or above ``high_limit`` (or the driver's overflow flag) stops the pump
  (``driver.stop()``; a stop is not a command, ``u`` is logged as null) until every level
  is below ``high_limit - hysteresis``; then control resumes;
- a bad reading (sensor fault or other plant fault, NaN, out of ``[level_min, level_max]``,
  stale: no new sample, or, when ``stuck_cycles`` > 0, a channel frozen that long) holds
  the last valid command for at most ``hold_cycles`` cycles, then stops the pump and
  keeps trying; a failed write counts the same; a lost link (``LinkLost``) can carry no
  command, so it stops the pump at once (``u`` null) until readings are valid again;
- bad cycles that persist ``fault_timeout_s`` end the run: pump stopped, log finished,
  exit code :data:`EXIT_FAULT` (so that systemd restarts the service).

What the loop publishes. After every cycle the loop swaps in one :class:`LoopSnapshot`, a
small immutable object (the last step, the counters, the learned spin and a reference to
the run's :class:`LoopStats`); readers on other threads (the status reply, the status
line, exporters) take ``loop.snapshot`` and format it on their own side, so that nothing a
client asks costs the loop's thread more than that one reference swap.
"""

from __future__ import annotations

import asyncio
import contextlib
import ctypes
import ctypes.util
import logging
import math
import os
import queue
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from enum import StrEnum
from typing import Any, ClassVar, Literal, NamedTuple

import numpy as np

from daemon.config import check
from daemon.control.base import Controller, Estimate
from daemon.metrics import Histogram, TrackingSums
from daemon.model import Equilibrium, PlantParams, clamp_command
from drivers.base import (
    Driver,
    LinkLost,
    PlantFault,
    PlantTimeout,
    ProtocolError,
    Reading,
    SensorFault,
    Status,
)

__all__ = [
    "LoopSettings",
    "LoopStats",
    "LoopCounters",
    "LoopSnapshot",
    "AbsoluteSleeper",
    "ControlLoop",
    "RunResult",
    "Interlock",
    "FaultKind",
    "Fault",
    "LoopCommand",
    "SetpointCommand",
    "ControllerCommand",
    "EXIT_OK",
    "EXIT_ERROR",
    "EXIT_FAULT",
    "start_thread",
]

log = logging.getLogger(__name__)

EXIT_OK = 0
#: an unexpected error in the loop (a controller or driver bug): pump stopped, log finished
EXIT_ERROR = 1
#: a plant fault that persisted past ``fault_timeout_s``: pump stopped, log finished
EXIT_FAULT = 3

_OVERFLOW = int(Status.OVERFLOW)


class Interlock(StrEnum):
    """The interlock state of the loop (the ``/tank/step`` field ``interlock``)."""

    #: controlling
    OK = "ok"
    #: a bad cycle: the last valid command is held for at most ``hold_cycles``
    HOLD = "hold"
    #: bad cycles past the hold (or a lost link): pump stopped, retrying
    FAULT = "fault"
    #: a level at or above ``high_limit`` (or the overflow switch): pump stopped
    OVERFLOW = "overflow"


#: the states the cycle compares every time, as module constants (a global is found faster
#: than an enum's member)
_OK, _OVERFLOWING = Interlock.OK, Interlock.OVERFLOW


class FaultKind(StrEnum):
    """What made a cycle bad (the ``problem`` of a ``fault`` event).

    The loop's own checks of a reading, the kinds of the driver's
    :class:`~drivers.base.PlantFault` family, and the two ways a run ends in a fault.
    """

    STALE = "stale"
    NAN = "nan"
    OUT_OF_RANGE = "out_of_range"
    STUCK = "stuck"
    PLANT_FAULT = PlantFault.kind
    TIMEOUT = PlantTimeout.kind
    SENSOR_FAULT = SensorFault.kind
    LINK_LOST = LinkLost.kind
    PROTOCOL_ERROR = ProtocolError.kind
    #: the run ended on an unexpected error (a controller or driver bug)
    ERROR = "error"

    @classmethod
    def of(cls, exc: PlantFault) -> FaultKind:
        """The kind of a driver's fault; a kind this loop does not know counts as a plant fault."""
        try:
            return cls(exc.kind)
        except ValueError:
            return cls.PLANT_FAULT


@dataclass(frozen=True)
class Fault:
    """Why a cycle is bad: its kind and what happened (logged as ``"kind: detail"``)."""

    kind: FaultKind
    detail: str

    def __str__(self) -> str:
        return f"{self.kind}: {self.detail}"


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


@dataclass(frozen=True)
class LoopSettings:
    """The ``[loop]`` table.

    Attributes:
        period: loop period Ts (s), default 0.01 (100 Hz); 0.0001 .. 1.
        fast: run without sleeping on virtual time (the FMU, or a lock-step board emulator),
            default false.
        tick: ``"thread"`` (default: precise absolute sleeps in a real-time thread) or
            ``"asyncio"`` (``asyncio.sleep`` on the event loop; imprecise, for comparison).
        spin_us: the thread sleeps until this long before a deadline, then spins (µs);
            0 .. period fixes it; -1 (default) learns it: the loop measures its own
            wake-up latency and spins just enough to meet ``lateness_target_us``. The
            spin covers the wake-up latency of the sleep, and at 100 Hz each 100 µs of
            spin costs 1 % of a core.
        lateness_target_us: with the adaptive spin, the p99 wake-up lateness (µs) it
            aims at, default 100; 1 .. period.
        realtime_priority: SCHED_FIFO priority of the loop thread, 1..99, or 0 (default)
            for the normal scheduler; needs CAP_SYS_NICE (the systemd unit grants it).
        switch_interval_us: Python's thread switch interval in real time (µs), default 200:
            the longest the woken loop thread waits for the interpreter lock while another
            thread (recorder, event loop) holds it; 0 keeps Python's 5000.
        high_limit: level (m) at or above which the pump is stopped, default 0.34.
        hysteresis: control resumes once every level is below ``high_limit - hysteresis``
            (m), default 0.01.
        hold_cycles: bad readings during which the last valid command is held, default 10;
            then the pump is stopped.
        fault_timeout_s: bad cycles lasting this long (s) end the run with exit code 3,
            default 5.
        level_min, level_max: readings outside this range (m) are invalid, default
            -0.01 .. 0.40.
        stuck_cycles: a channel that repeats the same value this many cycles is faulty;
            0 (default) turns the check off (a quantised sensor may legitimately repeat).
    """

    period: float = 0.01
    fast: bool = False
    tick: Literal["thread", "asyncio"] = "thread"
    spin_us: float = -1.0
    lateness_target_us: float = 100.0
    realtime_priority: int = 0
    switch_interval_us: float = 200.0
    high_limit: float = 0.34
    hysteresis: float = 0.01
    hold_cycles: int = 10
    fault_timeout_s: float = 5.0
    level_min: float = -0.01
    level_max: float = 0.40
    stuck_cycles: int = 0

    def __post_init__(self) -> None:
        check(
            1e-4 <= self.period <= 1.0,
            "loop.period",
            self.period,
            "a period in seconds in [0.0001, 1]",
        )
        check(
            self.spin_us == -1.0 or 0.0 <= self.spin_us <= self.period * 1e6,
            "loop.spin_us",
            self.spin_us,
            "-1 (adaptive) or a fixed spin of 0 .. the period in µs",
        )
        check(
            1.0 <= self.lateness_target_us <= self.period * 1e6,
            "loop.lateness_target_us",
            self.lateness_target_us,
            "a lateness in µs from 1 to the period",
        )
        check(
            0 <= self.realtime_priority <= 99,
            "loop.realtime_priority",
            self.realtime_priority,
            "0 (off) or 1..99",
        )
        check(
            self.switch_interval_us == 0 or 10 <= self.switch_interval_us <= 100_000,
            "loop.switch_interval_us",
            self.switch_interval_us,
            "0 (Python's default) or 10 .. 100000 µs",
        )
        check(self.high_limit > 0, "loop.high_limit", self.high_limit, "a level in metres > 0")
        check(
            0 <= self.hysteresis < self.high_limit,
            "loop.hysteresis",
            self.hysteresis,
            "0 <= hysteresis < high_limit (m)",
        )
        check(
            self.hold_cycles >= 0,
            "loop.hold_cycles",
            self.hold_cycles,
            "a whole number of cycles >= 0",
        )
        check(
            self.fault_timeout_s > 0,
            "loop.fault_timeout_s",
            self.fault_timeout_s,
            "a time in seconds > 0",
        )
        check(
            self.level_min < self.level_max,
            "loop.level_min",
            self.level_min,
            "below loop.level_max",
        )
        check(
            self.level_max >= self.high_limit,
            "loop.level_max",
            self.level_max,
            "at or above loop.high_limit",
        )
        check(
            self.stuck_cycles >= 0,
            "loop.stuck_cycles",
            self.stuck_cycles,
            "0 (off) or a number of cycles",
        )


#: the most spin the adaptive tick learns: a wake-up later than this is a descheduled thread
#: or a held interpreter lock, which a longer spin does not cure (bench/loop_timing.py)
MAX_LEARNED_SPIN_NS = 300_000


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

    __slots__ = ("compute", "io", "lateness", "read", "tracking", "write")

    #: the per-stage time histograms, by the prefix their summaries and the step record use
    STAGES = ("read_us", "compute_us", "write_us")

    def __init__(self) -> None:
        self.lateness = Histogram()
        self.read = Histogram()
        self.compute = Histogram()
        self.write = Histogram()
        self.io = Histogram()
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


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


class AbsoluteSleeper:
    """Sleeps to absolute monotonic deadlines (``clock_nanosleep(TIMER_ABSTIME)``), then spins.

    Call :meth:`enter_thread` once in the thread that sleeps: it lowers that thread's timer
    slack (default 50 µs on Linux) to 1 ns. Without libc's ``clock_nanosleep`` it falls back
    to ``time.sleep`` of the remaining time, which the spin then corrects.

    Adaptive spin (``target_ns`` given): every sleep measures its wake-up latency (from the
    time it asked to wake, with the interpreter lock taken back); after each
    :data:`LEARN_WINDOW` sleeps the spin becomes the window's 99th percentile of that
    latency minus ``target_ns`` (never below 0, never above ``max_spin_ns``): the least
    spin, hence the least CPU, for which 99 % of the cycles start within ``target_ns`` of
    their deadline on the host as it is now.
    """

    #: sleeps per adaptation of the spin (10 s at 100 Hz)
    LEARN_WINDOW = 1000

    _CLOCK_MONOTONIC = 1
    _TIMER_ABSTIME = 1
    _PR_SET_TIMERSLACK = 29

    def __init__(self, spin_ns: int, target_ns: int | None = None, max_spin_ns: int = 0) -> None:
        self.spin_ns = int(spin_ns)
        self.target_ns = target_ns
        self.max_spin_ns = int(max_spin_ns) if max_spin_ns else self.spin_ns
        self._wake: list[int] = [0] * self.LEARN_WINDOW
        self._n = 0
        self._libc: Any = None
        try:
            libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
            fn = libc.clock_nanosleep
            fn.argtypes = [
                ctypes.c_int,
                ctypes.c_int,
                ctypes.POINTER(_Timespec),
                ctypes.POINTER(_Timespec),
            ]
            fn.restype = ctypes.c_int
            self._libc = libc
            self._sleep_abs = fn
        except (OSError, AttributeError):
            self._libc = None
        self._ts = _Timespec()

    def enter_thread(self, priority: int = 0) -> str | None:
        """Prepare the calling thread; returns a warning text when ``priority`` could not be set."""
        if self._libc is not None:
            with contextlib.suppress(AttributeError):  # a libc without prctl
                self._libc.prctl(self._PR_SET_TIMERSLACK, ctypes.c_ulong(1), 0, 0, 0)
        if priority:
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            except (PermissionError, OSError, AttributeError) as exc:
                return (
                    f"SCHED_FIFO priority {priority} not granted ({exc}); "
                    "running with the normal scheduler"
                )
        return None

    def sleep_until(self, deadline_ns: int) -> None:
        """Return at (just after) monotonic time ``deadline_ns``."""
        target = deadline_ns - self.spin_ns
        now = time.monotonic_ns()
        if target > now:
            if self._libc is not None:
                ts = self._ts
                ts.tv_sec, ts.tv_nsec = divmod(target, 1_000_000_000)
                while (
                    self._sleep_abs(self._CLOCK_MONOTONIC, self._TIMER_ABSTIME, ts, None) == 4
                ):  # EINTR
                    pass
            else:
                time.sleep((target - now) / 1e9)
            if self.target_ns is not None:
                self._learn(time.monotonic_ns() - target)
        while time.monotonic_ns() < deadline_ns:
            pass

    def _learn(self, wake_ns: int) -> None:
        n = self._n
        self._wake[n % self.LEARN_WINDOW] = wake_ns
        self._n = n + 1
        if self._n % self.LEARN_WINDOW == 0:
            assert self.target_ns is not None
            p99 = float(np.percentile(self._wake, 99))
            self.spin_ns = int(min(max(0.0, p99 - self.target_ns), self.max_spin_ns))


@dataclass
class RunResult:
    """What a run did: its end, the statistics and the metrics for the summary."""

    exit_code: int
    reason: str
    steps: int
    overruns: int
    skipped_ticks: int
    lateness: dict[str, float]
    compute: dict[str, float]
    metrics: dict[str, Any]
    wall_s: float
    plant_s: float
    #: CPU time of the whole process (all threads) while the loop ran (s)
    cpu_s: float = 0.0
    #: the driver's read plus write per cycle (µs percentiles)
    io: dict[str, float] | None = None
    #: the driver's read, and its write (or stop), per cycle (µs percentiles)
    read: dict[str, float] | None = None
    write: dict[str, float] | None = None
    #: the spin at the end of the run (µs; learned unless ``loop.spin_us`` fixes it), None off
    #: the thread tick
    spin_us: float | None = None

    @property
    def cpu_percent(self) -> float:
        """CPU use of the process during the run, in % of one core."""
        return 100.0 * self.cpu_s / self.wall_s if self.wall_s > 0 else math.nan


EventSink = Callable[..., Any]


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
        self._sink = record
        self._event = event
        self._on_event = on_event
        self.period = settings.period
        driver.event_sink = (
            self._emit
        )  # e.g. a simulated plant's parameter changes, on this loop's clock
        self.end_tick = None if not duration else max(1, round(duration / settings.period))
        self.commands: queue.SimpleQueue[SetpointCommand | ControllerCommand] = queue.SimpleQueue()
        self.k = 0
        self.tick = 0
        self.ref = setpoints[0][1]
        self.setpoint_spec = ""
        self.interlock = Interlock.OK
        self.overruns = 0
        self.skipped_ticks = 0
        self.dropped_records = 0
        self.stats = LoopStats()
        self.counters = LoopCounters()
        self.spin_us: float | None = None
        #: the last published :class:`LoopSnapshot` (None before the first cycle)
        self.snapshot: LoopSnapshot | None = None
        self._stop_reason: str | None = None
        self._last_u: float | None = None
        self._bad_cycles = 0
        self._bad_since: float | None = None
        self._bad_kind: FaultKind | None = None
        self._fatal: str | None = None
        self._last_seq: int | None = None
        self._same = [0, 0, 0]
        self._prev_h: list[float] | None = None
        self._pump_stopped = True
        self._cpu0 = 0.0

    # ---------------------------------------------------------------- the service's side

    def request_stop(self, reason: str) -> None:
        """Ask the loop to finish its cycle, stop the pump and end (thread-safe)."""
        if self._stop_reason is None:
            self._stop_reason = reason

    def submit_setpoint(
        self, ref: Equilibrium, spec: str, done: Callable[[int], None] | None = None
    ) -> None:
        """Swap in a prepared set point at the start of the next cycle; ``done(k)`` names it.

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
        """Swap in another controller (already prepared for the current set point) next cycle."""
        self.commands.put(ControllerCommand(controller, done))

    # ---------------------------------------------------------------- events

    def _emit(self, kind: str, message: str, **fields: Any) -> None:
        fields.setdefault("t", round(self.tick * self.period, 9))
        fields.setdefault("k", self.k)
        self._event(kind, message, **fields)
        if self._on_event is not None:
            self._on_event(kind, message, **fields)

    # ---------------------------------------------------------------- one cycle

    def _apply_commands(self) -> None:
        while not self.commands.empty():
            cmd = self.commands.get_nowait()
            if isinstance(cmd, SetpointCommand):
                self._apply_setpoint(cmd)
            else:
                self._apply_controller(cmd)
            if cmd.done is not None:
                cmd.done(self.k)

    def _apply_setpoint(self, cmd: SetpointCommand) -> None:
        ref, spec = cmd.ref, cmd.spec
        self._schedule = [(0.0, ref)]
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
        ref = self._schedule[0][1]
        for t_from, eq in self._schedule:
            if t + 1e-9 >= t_from:
                ref = eq
            else:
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

    def _validate(self, reading: Reading, h: list[float]) -> Fault | None:
        """Why the reading (levels ``h``) is not valid, or None."""
        s = self.settings
        if self._last_seq is not None and reading.seq == self._last_seq:
            return Fault(FaultKind.STALE, f"no new sample since seq {reading.seq}")
        self._last_seq = reading.seq
        for i, v in enumerate(h):
            if v != v:
                return Fault(FaultKind.NAN, f"level sensor H{i + 1} reads NaN")
            if not s.level_min <= v <= s.level_max:
                return Fault(
                    FaultKind.OUT_OF_RANGE,
                    f"H{i + 1} = {v:.4f} m is outside [{s.level_min}, {s.level_max}] m",
                )
        if s.stuck_cycles:
            prev = self._prev_h
            self._prev_h = h
            if prev is not None:
                for i in range(3):
                    self._same[i] = self._same[i] + 1 if h[i] == prev[i] else 0
                    if self._same[i] >= s.stuck_cycles:
                        return Fault(
                            FaultKind.STUCK,
                            f"H{i + 1} repeated {h[i]:.5f} m for {self._same[i]} cycles",
                        )
        return None

    def _driver_events(self) -> None:
        """Log the driver's own events (timeouts, a lost and a restored link) at this (t, k)."""
        for e in self.driver.drain_events():
            kind = "recovered" if e.kind == "reconnected" else "fault"
            self._emit(
                kind, f"{self.driver.name} driver: {e.message}", source="driver", problem=e.kind
            )

    def _bad(self, fault: Fault, t: float) -> tuple[float | None, Interlock]:
        """Book one bad cycle; returns the voltage to apply (None: stop) and the interlock state."""
        s = self.settings
        self._bad_cycles += 1
        if self._bad_since is None:
            self._bad_since = t
        if fault.kind != self._bad_kind:  # one event per episode and per change of the problem
            self._bad_kind = fault.kind
            self._emit("fault", str(fault), problem=fault.kind)
        if t - self._bad_since >= s.fault_timeout_s - 1e-9:
            self._fatal = (
                f"fault persisted {t - self._bad_since:.2f} s (timeout {s.fault_timeout_s} s): "
                f"{fault}"
            )
            return None, Interlock.FAULT
        link_lost = fault.kind is FaultKind.LINK_LOST  # nothing reaches the plant: nothing to hold
        # once stopped in this episode (a lost link, or the hold ran out) the pump stays off
        # until readings are valid
        stopped = self.interlock in (Interlock.OVERFLOW, Interlock.FAULT)
        if (
            not stopped
            and not link_lost
            and self._last_u is not None
            and self._bad_cycles <= s.hold_cycles
        ):
            return self._hold(fault), Interlock.HOLD
        if not stopped:
            self._emit("interlock", self._stop_message(fault, link_lost), state=Interlock.FAULT)
        if self.interlock is Interlock.OVERFLOW:
            return None, Interlock.OVERFLOW
        return None, Interlock.FAULT

    def _hold(self, fault: Fault) -> float | None:
        """The last valid command, held; the hold is logged when it starts."""
        if self.interlock is not Interlock.HOLD:
            self._emit(
                "interlock",
                f"holding the last command {self._last_u:.4f} V for at most "
                f"{self.settings.hold_cycles} cycles: {fault}",
                state=Interlock.HOLD,
                u=self._last_u,
            )
        return self._last_u

    def _stop_message(self, fault: Fault, link_lost: bool) -> str:
        if link_lost:
            return (
                f"pump stopped (u null): {fault}; a lost link carries no command, control "
                "resumes once readings are valid again"
            )
        return f"pump stopped after {self._bad_cycles} bad cycle(s), retrying: {fault}"

    def cycle(self, lateness_us: float) -> None:
        """One cycle at tick ``self.tick``: read, check (interlocks), compute, write, record.

        Each stage has its own error path: a fault of the read or a bad reading is booked
        by the check (hold, stop, or the end of the run); a failed write stops the pump; an
        error of the controller ends the run (:data:`EXIT_ERROR`).
        """
        t = round(self.tick * self.period, 9)  # short decimals: 0.57, not 0.5700000000000001
        if not self.commands.empty():
            self._apply_commands()
        ref = self._ref_at(t)
        reading, fault, read_ns = self._read()
        h: list[Any] = reading.h.tolist() if reading is not None else [None, None, None]
        fault, u = self._check(reading, h, fault, t)
        computed: Computed = (None, None, {}, None, 0.0)
        if fault is None and self.interlock is _OK:
            assert reading is not None
            computed = self._compute(reading, ref)
            u = computed[1]
        u, write_ns = self._write(u, fault is not None, t)
        self._record(t, ref, reading, h, u, computed, read_ns, write_ns, lateness_us)

    def _read(self) -> tuple[Reading | None, Fault | None, int]:
        """The driver's read, timed (ns); a fault of the plant becomes the cycle's fault."""
        r0 = time.perf_counter_ns()
        try:
            reading: Reading | None = self.driver.read()
            fault = None
        except SensorFault as exc:  # the rest of the sample is still logged
            reading, fault = exc.reading, Fault(FaultKind.of(exc), str(exc))
        except PlantFault as exc:
            reading, fault = None, Fault(FaultKind.of(exc), str(exc))
        return reading, fault, time.perf_counter_ns() - r0

    def _check(
        self, reading: Reading | None, h: list[Any], fault: Fault | None, t: float
    ) -> tuple[Fault | None, float | None]:
        """The interlocks: a bad cycle is booked (hold or stop: returns its fault and the
        voltage to apply, None to stop); a valid one ends a bad episode and is held against
        the high limit. The controller computes when no fault and no interlock hold it."""
        if fault is None and reading is not None:
            fault = self._validate(reading, h)
        if fault is not None or reading is None:
            assert fault is not None
            u, self.interlock = self._bad(fault, t)
            return fault, u
        if self._bad_since is not None:
            self._emit(
                "recovered",
                f"readings valid again after {self._bad_cycles} bad cycle(s)",
                cycles=self._bad_cycles,
            )
            self._bad_since, self._bad_cycles, self._bad_kind = None, 0, None
            if self.interlock in (Interlock.HOLD, Interlock.FAULT):
                self.interlock = Interlock.OK
        hmax, overflow = max(h), int(reading.status) & _OVERFLOW
        if self.interlock is _OVERFLOWING or hmax >= self.settings.high_limit or overflow:
            self._high_limit(hmax, overflow)
        return None, None

    def _high_limit(self, hmax: float, overflow: int) -> None:
        """Enter the overflow interlock at the high limit; leave it below the hysteresis."""
        s = self.settings
        if self.interlock is Interlock.OVERFLOW:
            if hmax < s.high_limit - s.hysteresis and not overflow:
                self.interlock = Interlock.OK
                self._emit(
                    "interlock",
                    f"levels below {s.high_limit - s.hysteresis:.3f} m again: control resumes",
                    state=Interlock.OK,
                )
        elif hmax >= s.high_limit or overflow:
            self.interlock = Interlock.OVERFLOW
            why = (
                f"level {hmax:.4f} m at or above the high limit {s.high_limit} m"
                if hmax >= s.high_limit
                else f"the plant's overflow switch is on (highest level read {hmax:.4f} m)"
            )
            self._emit("interlock", f"{why}: pump stopped", state=Interlock.OVERFLOW, level=hmax)

    def _compute(self, reading: Reading, ref: Equilibrium) -> Computed:
        """The controller's update (timed) and the clamp; a controller's error ends the run."""
        c0 = time.perf_counter_ns()
        cmd = self.controller.update(reading.h, ref)
        compute_us = round((time.perf_counter_ns() - c0) / 1000.0, 2)
        self.stats.compute.add(compute_us)
        u_cmd = float(cmd.u)
        u = clamp_command(u_cmd, self.params)
        self._last_u = u
        return u_cmd, u, dict(cmd.diagnostics), self.controller.estimate(), compute_us

    def _write(self, u: float | None, bad: bool, t: float) -> tuple[float | None, int]:
        """The driver's write of ``u`` (a stop for None), timed (ns); a failed write books a
        bad cycle (unless the cycle is ``bad`` already) and counts as a stopped pump. Returns
        the voltage applied (None: stopped) and the time."""
        w0 = time.perf_counter_ns()
        try:
            if u is None:
                self.driver.stop()
            else:
                self.driver.write(u)
        except PlantFault as exc:
            if not bad:
                _, self.interlock = self._bad(Fault(FaultKind.of(exc), f"write failed: {exc}"), t)
            u = None
        write_ns = time.perf_counter_ns() - w0
        self.controller.applied(u)
        self._pump_stopped = u is None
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
            "lateness_us": round(lateness_us, 2),
            "interlock": self.interlock,
            "status": int(reading.status) if reading is not None else int(Status.NONE),
            "diag": diag,
            "h_est": None if est is None else est.h,
            "d_est": None if est is None else est.d,
            "h_target": None if est is None else est.h_target,
            "u_target": None if est is None else est.u_target,
        }
        if not self._sink(rec):
            self.dropped_records += 1
            self.counters = self.counters._replace(dropped_records=self.dropped_records)
        self._publish(rec, ref, read_ns, write_ns, lateness_us)

    def _publish(
        self, rec: dict[str, Any], ref: Equilibrium, read_ns: int, write_ns: int, lateness_us: float
    ) -> None:
        """Add the cycle to the run's statistics and swap in the new :class:`LoopSnapshot`."""
        stats = self.stats
        stats.lateness.add(lateness_us)
        stats.read.add(read_ns / 1000.0)
        stats.write.add(write_ns / 1000.0)
        stats.io.add((read_ns + write_ns) / 1000.0)
        h, h_true, u = rec["h"], rec["h_true"], rec["u"]
        level_src = h_true if h_true is not None else h
        if None not in level_src:
            stats.tracking.add(level_src, ref.h, math.nan if u is None else u)
        self.k += 1
        self.snapshot = LoopSnapshot(
            self.k,
            rec["t"],
            h,
            h_true,
            u,
            ref,
            self.setpoint_spec,
            self.controller.name,
            self.interlock,
            rec["lateness_us"],
            rec["compute_us"],
            self.counters,
            self.spin_us,
            stats,
            rec["read_us"],
            rec["write_us"],
        )

    # ---------------------------------------------------------------- runners

    def _done(self) -> bool:
        return (
            self._stop_reason is not None
            or self._fatal is not None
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

        def ticks() -> None:
            for deadline in self._deadlines():
                sleeper.sleep_until(deadline)
                self.spin_us = sleeper.spin_ns / 1000.0

        return self._run(ticks)

    def _deadlines(self) -> Iterator[int]:
        """The real-time ticks: yields each cycle's deadline (monotonic ns) for the caller to
        sleep to, then runs the cycle with its lateness and skips the ticks an overrun missed."""
        period_ns = round(self.period * 1e9)
        t0 = time.monotonic_ns() + period_ns
        while not self._done():
            deadline = t0 + self.tick * period_ns
            yield deadline
            self.cycle((time.monotonic_ns() - deadline) / 1000.0)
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
        policy = os.sched_getscheduler(0), os.sched_getparam(0)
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
        except BaseException as exc:
            error = exc
        finally:
            os.sched_setscheduler(0, *policy)
        return self._end(error, wall0)

    def _start_clock(self) -> float:
        """Start the run's wall and CPU clocks; returns the wall clock's start."""
        self._cpu0 = time.process_time()
        return time.perf_counter()

    def _begin(self) -> None:
        self.driver.period = self.period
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
        elif self._fatal is not None:
            code, reason = EXIT_FAULT, self._fatal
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
        )


def start_thread(loop: ControlLoop, done: Callable[[RunResult], None]) -> threading.Thread:
    """Run ``loop`` (real time or fast, per its settings) in a dedicated thread; then call
    ``done(result)``."""

    def main() -> None:
        done(loop.run_fast() if loop.settings.fast else loop.run_thread())

    th = threading.Thread(target=main, name="tankd-loop", daemon=True)
    th.start()
    return th
