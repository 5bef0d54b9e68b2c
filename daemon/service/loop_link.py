"""The service's handle on the real-time loop process (:mod:`daemon.service.loop_process`).

:class:`LoopProcess` starts the process (``spawn``), hands it the run's settings and the
designs prepared here, and then stands in for :class:`~daemon.rt.loop.ControlLoop` on the
service's side: the same attributes the status reply, the metrics and the control
socket's handlers read (``snapshot``, ``stats``, ``k``, ``ref``, ...) and the same calls
(``submit_setpoint``, ``submit_controller``, ``request_stop``). Its view of the loop is
rebuilt from the step records it drains from the shared-memory ring on the event loop,
which also hands them to the recorder; counters that must be live even when no record
comes (the cycles, which systemd's watchdog follows) are read from the ring's header.

Commands go to the loop process through a pipe that the loop polls at its cycle boundary,
sent from one thread of their own so that a large design never blocks the event loop. A
re-design the loop asks for is computed here on a worker (the service's own copy of the
controller) and sent back as data. If the loop process dies, :meth:`LoopProcess.start`'s
future ends with exit code 3 (:data:`~daemon.rt.result.EXIT_FAULT`) after the ring is drained.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import logging
import math
import multiprocessing
import os
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any

from daemon import sched
from daemon.control.base import Controller
from daemon.logs.recorder import Recorder
from daemon.model import Equilibrium, PlantParams
from daemon.rt.interlocks import Interlock
from daemon.rt.result import EXIT_FAULT, RunResult
from daemon.rt.ring import (
    ALIVE,
    CYCLES,
    DROPPED_OTHER,
    DROPPED_STEPS,
    OVERRUNS,
    SENT,
    SKIPPED,
    SPIN_NS,
    TICK,
    Ring,
)
from daemon.rt.state import LoopCounters, LoopSnapshot, LoopStats
from daemon.service.loop_process import LoopSpec, main
from daemon.service.settings import Settings
from drivers.base import PlantFault

__all__ = ["LoopProcess", "RING_SLOTS", "RING_SLOT_BYTES"]

log = logging.getLogger("tankd")

#: the ring's slots (records and events the service may fall behind by: 40 s at 100 Hz)
RING_SLOTS = 4096
#: one slot: a step record with its diagnostics, or an event with its fields
RING_SLOT_BYTES = 2048
#: how often the service drains the ring (s)
DRAIN_S = 0.01
#: how long the loop process gets to end after its stop before it is killed (s)
JOIN_S = 10.0

EventLog = Callable[..., Any]


class LoopProcess:
    """The loop process of one run, seen from the service (see the module docstring)."""

    def __init__(
        self, settings: Settings, controller: Controller, recorder: Recorder, on_event: EventLog
    ) -> None:
        self.settings = settings
        self.controller = controller  # the service's copy: designs are prepared on it
        self.recorder = recorder
        self._on_event = on_event
        self.period = settings.loop.period
        self._schedule = list(settings.setpoints)
        self.ref: Equilibrium = self._schedule[0][1]
        #: every set point the loop may serve, by its levels (what a step record names)
        self._known = {tuple(ref.h): ref for _, ref in self._schedule}
        self.setpoint_spec = settings.service.setpoint or ""
        self.interlock = Interlock.OK
        self.stats = LoopStats()
        self.snapshot: LoopSnapshot | None = None
        self._counters = LoopCounters()
        self._ids = itertools.count(1)
        self._applied: dict[int, Callable[[int], None]] = {}
        self._dropped = [0, 0]
        self._ring = Ring.create(RING_SLOTS, RING_SLOT_BYTES)
        self._sender = ThreadPoolExecutor(  # it pickles designs: a heap of its own to reserve
            1,
            thread_name_prefix="tankd-command",
            initializer=sched.pool_thread,
            initargs=(False, settings.service.heap_reserve),
        )
        self._done: asyncio.Future[RunResult] | None = None
        self._drainer: asyncio.Task[None] | None = None
        self._proc = self._spawn()

    # ---------------------------------------------------------------- start and end

    def _spawn(self) -> multiprocessing.process.BaseProcess:
        ctx = multiprocessing.get_context("spawn")
        commands, self._commands = ctx.Pipe(duplex=False)
        self._results, results = ctx.Pipe(duplex=False)
        designs = [(ref, self.controller.export_design(ref)) for _, ref in self._schedule]
        spec = LoopSpec(self.settings, self._ring.name, commands, results, os.getpid(), designs)
        proc = ctx.Process(target=main, args=(spec,), name="tankd-loop")
        proc.start()
        commands.close()
        results.close()
        return proc

    @property
    def pid(self) -> int | None:
        """The loop process's pid."""
        return self._proc.pid

    def wait_ready(self) -> None:
        """Block until the loop process has opened the driver; a plant that cannot be opened
        raises :class:`~drivers.base.PlantFault`, anything else :class:`RuntimeError`."""
        try:
            msg = self._results.recv()
        except EOFError:
            self._proc.join()
            raise RuntimeError(
                f"the loop process ended while starting (exit code {self._proc.exitcode})"
            ) from None
        if msg[0] == "plant_fault":
            raise PlantFault(msg[1])
        if msg[0] != "ready":
            raise RuntimeError(f"the loop process could not start: {msg[1]}")

    def start(self, aio: asyncio.AbstractEventLoop) -> asyncio.Future[RunResult]:
        """Let the loop run; the future is its result (or exit code 3 if it dies)."""
        self._done = aio.create_future()
        aio.add_reader(self._results.fileno(), self._on_result)
        self._drainer = aio.create_task(self._drain_forever())
        self._send(("go",))
        return self._done

    def close(self) -> None:
        """After the run: the process joined (killed if it hangs), the ring unlinked."""
        self._ring.header[ALIVE] = 0
        with contextlib.suppress(OSError):
            self._commands.close()
        self._proc.join(JOIN_S)
        if self._proc.is_alive():
            log.error("the loop process did not end within %.0f s: killed", JOIN_S)
            self._proc.kill()
            self._proc.join()
        self._sender.shutdown(wait=True)
        self._results.close()
        self._ring.close()

    def _on_result(self) -> None:
        """The result pipe is readable: the run's result, or the loop process's death."""
        assert self._done is not None
        aio = asyncio.get_running_loop()
        aio.remove_reader(self._results.fileno())
        try:
            msg = self._results.recv()
        except (EOFError, OSError):
            msg = ("died",)
        self.drain()
        if self._drainer is not None:
            self._drainer.cancel()
        if msg[0] == "result":
            self._done.set_result(msg[1])
        else:
            self._done.set_result(self._death())

    def _death(self) -> RunResult:
        """The loop process died: say so in the log and end with exit code 3."""
        self._proc.join(JOIN_S)
        code = self._proc.exitcode
        how = f"signal {-code}" if code is not None and code < 0 else f"exit code {code}"
        reason = f"the loop process died ({how})"
        log.error("%s; the log is finished and the service exits %d", reason, EXIT_FAULT)
        self._event("fault", reason, problem="loop_process")
        return RunResult(
            exit_code=EXIT_FAULT,
            reason=reason,
            steps=self.snapshot.k if self.snapshot else 0,
            overruns=self._counters.overruns,
            skipped_ticks=self._counters.skipped_ticks,
            lateness=self.stats.lateness.summary("lateness_us"),
            compute=self.stats.compute.summary("compute_us"),
            metrics=self.stats.tracking.metrics(),
            wall_s=0.0,
            plant_s=self.plant_time(),
        )

    # ---------------------------------------------------------------- the ring

    async def _drain_forever(self) -> None:
        while True:
            await asyncio.sleep(DRAIN_S)
            self.drain()

    def drain(self) -> None:
        """Everything the loop wrote since the last drain, in its order."""
        for msg in self._ring.drain():
            tag = msg[0]
            if tag == "s":
                self._step(msg[1])
            elif tag == "e":
                self._event(msg[1], msg[2], **msg[3])
            elif tag == "a":
                done = self._applied.pop(msg[1], None)
                if done is not None:
                    done(msg[2])
            elif tag == "d":
                asyncio.get_running_loop().create_task(self._redesign(*msg[1:]))
        self._count_drops()

    def _count_drops(self) -> None:
        """The ring's drops, added to the recorder's (one count of what the log lost)."""
        header = self._ring.header
        steps, other = int(header[DROPPED_STEPS]), int(header[DROPPED_OTHER])
        self.recorder.dropped_steps += steps - self._dropped[0]
        self.recorder.dropped_events += other - self._dropped[1]
        self._dropped = [steps, other]

    def _event(self, kind: str, message: str, **fields: Any) -> None:
        self.recorder.event(kind, message, **fields)
        self._on_event(kind, message, **fields)

    def _step(self, rec: dict[str, Any]) -> None:
        rec["interlock"] = self.interlock = Interlock(rec["interlock"])
        self.recorder.step(rec)
        h, h_true, u = rec["h"], rec["h_true"], rec["u"]
        read_us, write_us, compute_us = rec["read_us"], rec["write_us"], rec["compute_us"]
        stats = self.stats
        computed = compute_us if rec["u_cmd"] is not None else math.nan
        stats.add(rec["lateness_us"], read_us, computed, write_us, read_us + write_us)
        ref = self._known.get(tuple(rec["h_ref"]), self.ref)
        level_src = h_true if h_true is not None else h
        if None not in level_src:
            stats.tracking.add(level_src, ref.h, math.nan if u is None else u)
        header = self._ring.header
        self._counters = LoopCounters(int(header[OVERRUNS]), int(header[SKIPPED]), 0)
        spin = int(header[SPIN_NS])
        self.spin_us = None if spin < 0 else spin / 1000.0
        self.snapshot = LoopSnapshot(
            rec["k"] + 1,
            rec["t"],
            h,
            h_true,
            u,
            ref,
            self.setpoint_spec,
            rec["controller"],
            self.interlock,
            rec["lateness_us"],
            compute_us,
            self._counters,
            self.spin_us,
            stats,
            read_us,
            write_us,
        )

    # ---------------------------------------------------------------- the loop's interface

    spin_us: float | None = None

    @property
    def k(self) -> int:
        """Cycles the loop has done (live, from the ring's header)."""
        return int(self._ring.header[CYCLES])

    def plant_time(self) -> float:
        """The loop's plant time now (s), as the loop computes it."""
        return round(int(self._ring.header[TICK]) * self.period, 9)

    @property
    def schedule(self) -> list[tuple[float, Equilibrium]]:
        """The set point schedule in force (a manual set point replaces it)."""
        return list(self._schedule)

    def request_stop(self, reason: str) -> None:
        """Ask the loop to finish its cycle, stop the pump and end."""
        self._send(("stop", reason))

    def submit_setpoint(
        self, ref: Equilibrium, spec: str, done: Callable[[int], None] | None = None
    ) -> None:
        """Send a set point prepared here (its design as data); ``done(k)`` once applied.

        The set points it replaces are forgotten here once the design is on its way, as the
        loop forgets them once it applies it: neither process keeps a design per change.
        """
        ident = self._expect(done)
        replaced = {self.ref, *(eq for _, eq in self._schedule)} - {ref}
        self._schedule = [(0.0, ref)]
        self.ref, self.setpoint_spec = ref, spec
        # the records still in the ring name a replaced set point at most
        self._known = {tuple(eq.h): eq for eq in (*replaced, ref)}
        self._send(("setpoint", ident, ref, spec, self.controller.export_design(ref)))
        for old in replaced:
            self.controller.forget(old)

    def submit_controller(
        self, controller: Controller, done: Callable[[int], None] | None = None
    ) -> None:
        """Send another controller (by name, with its designs as data); ``done(k)`` once
        applied."""
        ident = self._expect(done)
        refs = list(dict.fromkeys([self.ref, *(ref for _, ref in self._schedule)]))
        designs = [(ref, controller.export_design(ref)) for ref in refs]
        self.controller = controller
        self._send(("controller", ident, controller.name, designs))

    def _expect(self, done: Callable[[int], None] | None) -> int:
        ident = next(self._ids)
        if done is not None:
            self._applied[ident] = done
        return ident

    def _send(self, msg: tuple[Any, ...]) -> None:
        def send() -> None:
            # counted first: a message larger than the pipe's buffer is read while it is sent
            self._ring.header[SENT] += 1
            with contextlib.suppress(OSError):  # the loop process is gone: its death is seen
                self._commands.send(msg)

        self._sender.submit(send)

    async def _redesign(self, ident: int, params: PlantParams, target: Equilibrium) -> None:
        """A re-design the loop asked for, computed on a worker, sent back as data."""
        inner = getattr(self.controller, "inner", self.controller)

        def work() -> object | None:
            inner.prepare_adapted(params, target)
            design = inner.export_design(target)
            inner.forget(target)
            return design

        try:
            design = await asyncio.get_running_loop().run_in_executor(None, work)
        except Exception as exc:
            self._send(("design", ident, None, f"{type(exc).__name__}: {exc}"))
        else:
            self._send(("design", ident, design, None))
