"""The real-time loop process: the driver, the interlocks, the estimator, the controller and
the clamp, and nothing a client can reach.

The service (:mod:`daemon.service.loop_link`) starts it with multiprocessing's ``spawn`` context: a
fresh interpreter that inherits none of the service's threads, locks or sockets (a fork of
the service would copy its listeners and the state of its threads' locks). Here it builds
the driver and the controller from the run's settings, serves the designs the service
computed (as data: :meth:`~daemon.control.base.Controller.import_design`), opens the driver
and waits for the service's go; then it runs :class:`~daemon.rt.loop.ControlLoop` (real time,
or virtual time in lock step) with every record and event going into the shared-memory
:class:`~daemon.rt.ring.Ring`. At each cycle boundary it reads the command pipe (set points,
controllers, finished re-designs, stop) without waiting when the service's count of
commands sent (the ring's ``SENT`` word) is ahead of those received, and checks that the
service is still its parent: if the service is gone, the loop stops the pump and ends.

SIGTERM, SIGINT and SIGHUP are the service's to handle (systemd signals the whole control
group): this process ignores them and ends when the service tells it, or dies.
"""

from __future__ import annotations

import contextlib
import gc
import itertools
import logging
import os
import select
import signal
import sys
import threading
from concurrent.futures import Future
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import Any

from daemon import sched
from daemon.control.base import Controller
from daemon.model import Equilibrium, PlantParams
from daemon.rt.interlocks import Interlock
from daemon.rt.loop import ControlLoop
from daemon.rt.ring import ALIVE, CYCLES, OVERRUNS, SENT, SKIPPED, SPIN_NS, TICK, Ring
from daemon.rt.state import ControllerCommand, SetpointCommand
from daemon.service.parts import make_run_controller, ready_controller
from daemon.service.settings import Settings
from daemon.service.stderr_log import queued_logging
from drivers.base import PlantFault
from drivers.registry import make_driver

__all__ = ["LoopSpec", "main"]

log = logging.getLogger("tankd")

#: each interlock state's plain str, what a step record carries (marshal's type, and the
#: log's): a lookup, cheaper than the enum's ``value`` at every cycle
_INTERLOCK_VALUES = {state: state.value for state in Interlock}


@dataclass
class LoopSpec:
    """What the loop process is started with (pickled by ``spawn``)."""

    settings: Settings
    #: the shared-memory ring's name
    ring: str
    #: commands from the service (read here), results to it (written here)
    commands: Connection
    results: Connection
    #: the service's pid: a different parent means the service is gone
    parent: int
    #: the scheduled set points with the service's designs for them (None: prepare here)
    designs: list[tuple[Equilibrium, object | None]]


class RemoteDesigner:
    """The re-design worker of an offset-free controller in this process: each request goes
    to the service through the ring and comes back as data through the command pipe."""

    def __init__(self, ring: Ring) -> None:
        self._ring = ring
        self._ids = itertools.count(1)
        self._waiting: dict[int, tuple[Future[None], Controller, Equilibrium]] = {}

    def submit(self, fn: Any, params: PlantParams, target: Equilibrium) -> Future[None]:
        """``fn`` is the inner controller's ``prepare_adapted``: asked of the service instead."""
        fut: Future[None] = Future()
        ident = next(self._ids)
        self._waiting[ident] = (fut, fn.__self__, target)
        if not self._ring.put(("d", ident, params, target)):
            del self._waiting[ident]
            fut.set_exception(RuntimeError("the ring to the service is full"))
        return fut

    def complete(self, ident: int, design: object, error: str | None) -> None:
        """A design the service finished (or its error): served, then the request is done."""
        entry = self._waiting.pop(ident, None)
        if entry is None:
            return
        fut, owner, target = entry
        if error is None:
            owner.import_design(target, design)
            fut.set_result(None)
        else:
            fut.set_exception(RuntimeError(error))


class LoopSide:
    """The loop's ends of the ring and the pipes: its record and event sinks, and the poll
    at each cycle boundary."""

    def __init__(self, spec: LoopSpec, ring: Ring) -> None:
        self.spec = spec
        self.ring = ring
        self.lockstep = spec.settings.loop.fast
        self.designer = RemoteDesigner(ring)
        self.loop: ControlLoop | None = None
        self._gone = False
        #: the commands received so far; the pipe is asked only while the service's count of
        #: those sent (the ring's ``SENT`` word) is ahead: no system call at a quiet boundary
        self._received = 0
        #: whether the boundary's checks were done before this cycle's deadline (:meth:`early`)
        self._checked = False
        # the command pipe's readiness: one poll(2) on a poller made once (Connection.poll
        # builds a selector each call, about ten times the cost)
        self._commands = select.poll()
        self._commands.register(spec.commands.fileno(), select.POLLIN)

    def step(self, rec: dict[str, Any]) -> bool:
        rec["interlock"] = _INTERLOCK_VALUES[rec["interlock"]]
        return self.ring.put(("s", rec), step=True, wait=self.lockstep)

    def event(self, kind: str, message: str, **fields: Any) -> bool:
        return self.ring.put(("e", kind, message, fields), wait=self.lockstep)

    def publish_counters(self) -> None:
        """The loop's counters into the ring's header (the service's watchdog follows them)."""
        loop, words = self.loop, self.ring.words
        assert loop is not None
        words[TICK] = loop.tick
        words[OVERRUNS] = loop.overruns
        words[SKIPPED] = loop.skipped_ticks
        words[SPIN_NS] = -1 if loop.spin_us is None else round(loop.spin_us * 1000)
        words[CYCLES] = loop.k

    def early(self) -> None:
        """Before the deadline, in the time the tick would spin: the boundary's counters and
        its check of the service's life (the same values as at the cycle's start: nothing
        changes in between); what the service sent is still received at the start."""
        self._check()
        self._checked = True

    def _check(self) -> None:
        self.publish_counters()
        if not self._gone and (os.getppid() != self.spec.parent or not self.ring.words[ALIVE]):
            self._service_gone()

    def boundary(self) -> None:
        """At the start of each cycle: the service's commands, without waiting, and its life."""
        if self._checked:
            self._checked = False
        else:
            self._check()
        if self._gone or self.ring.words[SENT] == self._received:
            return
        conn = self.spec.commands
        try:
            while self._commands.poll(0):  # readable, or the service's end closed (EOF)
                msg = conn.recv()
                self._received += 1
                self._handle(msg)
        except (EOFError, OSError):
            self._service_gone()

    def _service_gone(self) -> None:
        assert self.loop is not None
        self._gone = True
        self.loop.request_stop("the service process ended")

    def _done(self, ident: int) -> Any:
        ring = self.ring
        return lambda k: ring.put(("a", ident, k), wait=self.lockstep)

    def _handle(self, msg: tuple[Any, ...]) -> None:
        loop = self.loop
        assert loop is not None
        tag = msg[0]
        if tag == "stop":
            loop.request_stop(msg[1])
        elif tag == "setpoint":
            _, ident, ref, spec, design = msg
            _serve(loop.controller, [(ref, design)])
            loop.commands.put(SetpointCommand(ref, spec, self._done(ident)))
        elif tag == "controller":
            _, ident, name, designs = msg
            new = self.controller(name, designs)
            loop.commands.put(ControllerCommand(new, self._done(ident)))
        elif tag == "design":
            self.designer.complete(msg[1], msg[2], msg[3])

    def controller(self, name: str, designs: list[tuple[Equilibrium, object | None]]) -> Controller:
        """Controller ``name`` of the run's settings, serving ``designs``, warmed up."""
        s = self.spec.settings
        controller = make_run_controller(name, s, None if s.loop.fast else self.designer)
        _serve(controller, designs)
        ready_controller(controller, [ref for ref, _ in designs])
        return controller

    def wait_go(self) -> bool:
        """Before the first cycle: wait for the service's go (False: it stopped or is gone)."""
        try:
            msg = self.spec.commands.recv()
        except (EOFError, OSError):
            return False
        self._received += 1
        return bool(msg[0] == "go")


def _serve(controller: Controller, designs: list[tuple[Equilibrium, object | None]]) -> None:
    """Serve each set point with the service's design, or prepare it here when there is none."""
    for ref, design in designs:
        if design is not None:
            controller.import_design(ref, design)
        elif not controller.is_prepared(ref):
            controller.prepare(ref)


#: the signal the kernel sends this process when the service dies (``PR_SET_PDEATHSIG``)
PARENT_DEATH_SIGNAL = signal.SIGUSR1
_PR_SET_PDEATHSIG = 1


def _watch_parent(spec: LoopSpec, side: LoopSide) -> None:
    """SIGTERM, SIGINT and SIGHUP are the service's; the service's death ends this process
    while it starts (the loop itself checks its parent at every cycle boundary)."""
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, signal.SIG_IGN)

    def parent_died(signum: int, frame: Any) -> None:
        if side.loop is None:  # still starting: nothing to stop yet
            raise SystemExit(1)

    signal.signal(PARENT_DEATH_SIGNAL, parent_died)
    with contextlib.suppress(AttributeError):  # no C library, or one without prctl
        sched.libc().prctl(_PR_SET_PDEATHSIG, int(PARENT_DEATH_SIGNAL), 0, 0, 0)
    if os.getppid() != spec.parent:  # died before the request took effect
        raise SystemExit(1)


def main(spec: LoopSpec) -> None:
    """The loop process's entry point (see the module docstring)."""
    # the log through a thread of its own: a stderr nobody reads must not hold the loop
    with queued_logging("tankd: %(message)s"):
        ring = Ring.attach(spec.ring, spec.parent)
        side = LoopSide(spec, ring)
        try:
            _watch_parent(spec, side)
            _run(spec, side)
        finally:
            ring.close()


def _run(spec: LoopSpec, side: LoopSide) -> None:
    s, results = spec.settings, spec.results
    try:
        driver = make_driver(s.service.plant, s.driver_table, s.plant)
        controller = side.controller(s.controller_name, spec.designs)
        driver.period, driver.virtual_time = s.loop.period, s.loop.fast
        driver.open()
    except PlantFault as exc:
        results.send(("plant_fault", str(exc)))
        return
    except Exception as exc:
        results.send(("failed", f"{type(exc).__name__}: {exc}"))
        return
    try:
        loop = ControlLoop(
            driver, controller, s.plant, s.loop, s.setpoints, side.step, side.event, s.duration
        )
        loop.setpoint_spec = s.service.setpoint or ""
        side.loop, loop.boundary, loop.early_boundary = loop, side.boundary, side.early
        if not s.loop.fast:  # built: its object arenas touched now, not over hours of the run
            sched.reserve_objects(s.service.object_reserve)
        results.send(("ready",))
        if not side.wait_go():
            return
        if s.loop.switch_interval_us and not s.loop.fast:
            sys.setswitchinterval(s.loop.switch_interval_us / 1e6)
        gc.collect()
        gc.freeze()  # what is built lives for the whole run: kept out of the collector's scans
        threading.current_thread().name = "tankd-loop"  # this process's main thread runs it
        sched.name_thread()
        result = loop.run_fast() if s.loop.fast else loop.run_thread()
        side.publish_counters()
    finally:
        driver.close()
    with contextlib.suppress(OSError):  # the service is gone: nobody to tell
        results.send(("result", result))
