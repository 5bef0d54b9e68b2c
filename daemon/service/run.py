"""``tankd run``: the service around the control loop.

Lifecycle (:class:`Lifecycle`, after ros2_control's hardware component states), one method
per transition, each undone by its twin: ``_configure`` (the loop process started, which
opens the driver; or, with the loop in this process, the driver opened and the loop built)
/ ``_cleanup`` (the loop process joined, or the driver closed), ``_activate`` (control
socket, live view and metrics listening, log opened, signals, the loop started, READY=1) /
``_deactivate`` (the loop ended, which stops the pump; STOPPING=1; log finished; listeners
closed), and ``_run`` between them. A failure in any step undoes the steps done.

Where the loop runs (``loop.process``): in real time, by default, in a process of its own
(:mod:`daemon.service.loop_process`, started and watched by :mod:`daemon.service.loop_link`), which
serves no client; on virtual time (``--fast``, campaigns) in a thread of this process, the same loop
code. The asyncio event loop here owns the control socket (:mod:`daemon.service.control_socket`),
the live view and the metrics, signals (SIGTERM/SIGINT: stop; SIGHUP: rotate the log), the systemd
watchdog (pinged only while the loop's cycles advance), the status line and the recorder. The status
reply and the status line (:mod:`daemon.service.status_reply`) are built from the snapshot of the
loop's last cycle: a request never touches the loop's own state.

Exit codes: 0 after the duration or a stop request, 2 for bad configuration, 3 when a
plant fault persisted or the loop process died (systemd restarts the service), 1 for any
other failure.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import enum
import gc
import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

from daemon import sched
from daemon.config import ConfigError
from daemon.control.base import Controller
from daemon.control.registry import controllers
from daemon.logs.recorder import Recorder
from daemon.model.scenarios import SCENARIOS
from daemon.rt.loop import ControlLoop
from daemon.rt.result import EXIT_ERROR, EXIT_FAULT, RunResult
from daemon.rt.ticks import start_thread
from daemon.service.control_socket import ControlSocket, TokenBucket
from daemon.service.loop_link import LoopProcess
from daemon.service.monitor import Monitoring
from daemon.service.notify import Notifier
from daemon.service.parts import build
from daemon.service.settings import Settings, load_settings
from daemon.service.status_reply import status_reply, status_text, summary
from daemon.service.stderr_log import queued_logging
from drivers.base import Driver, PlantFault
from drivers.registry import drivers

__all__ = ["add_arguments", "main", "Lifecycle", "Service", "WORK_THREADS"]

log = logging.getLogger("tankd")

#: threads of the service's work pool (equilibria, designs, re-designs, a controller's
#: start): a loop's re-design can run beside a switch's design. A fixed pool, made once:
#: asyncio's default one grows to cores + 4 threads over a long run (it starts a thread
#: when a job comes while the last one's thread is still finishing), each with a stack and
#: a heap of its own
WORK_THREADS = 2


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``tankd run`` (each overrides the configuration file)."""
    parser.add_argument(
        "--config", type=Path, help="TOML configuration file (see deploy/tankd.toml)"
    )
    parser.add_argument(
        "--plant", choices=drivers.names(), help=f"plant driver: {drivers.choices()} (default fmu)"
    )
    parser.add_argument("--port", help="serial device of the board (--plant serial)")
    parser.add_argument("--controller", help=f"controller: {controllers.choices()}")
    parser.add_argument("--estimator", help="offset-free estimator: ekf (default), lowpass or none")
    parser.add_argument(
        "--scenario", choices=sorted(SCENARIOS), type=str.upper, help="scenario (default S1)"
    )
    parser.add_argument(
        "--setpoint", help="fixed set point instead of the scenario's: H3=0.20 or H1,H2,H3"
    )
    parser.add_argument(
        "--duration", type=float, help="run length in s (0: until stopped; default the scenario's)"
    )
    parser.add_argument(
        "--fast",
        action="store_true",
        help="no sleeping: virtual time (the FMU plant, or a lock-step board at loop.period)",
    )
    parser.add_argument("--log-dir", type=Path, help="folder of the MCAP logs (default logs)")
    parser.add_argument("--socket", help="control socket path")
    parser.add_argument(
        "--live", metavar="[HOST:]PORT", help="serve the live view to Foxglove there ([live])"
    )
    parser.add_argument(
        "--metrics", metavar="[HOST:]PORT", help="serve Prometheus /metrics there ([metrics])"
    )


def _write_now(text: str) -> None:
    sys.stderr.write(text)
    sys.stderr.flush()


def _under_systemd() -> bool:
    return bool(
        os.environ.get("INVOCATION_ID")
        or os.environ.get("NOTIFY_SOCKET")
        or os.environ.get("JOURNAL_STREAM")
    )


class Lifecycle(enum.StrEnum):
    """The service's states, after ros2_control's primary states of a hardware component."""

    #: built, nothing opened
    UNCONFIGURED = "unconfigured"
    #: driver open and loop built; not controlling
    INACTIVE = "inactive"
    #: listeners, log and loop running
    ACTIVE = "active"
    #: the run is over; nothing is open
    FINALIZED = "finalized"


class Service(ControlSocket):
    """One configured run: owns the loop, the driver, the recorder, the socket and notifications."""

    def __init__(
        self,
        settings: Settings,
        controller: Controller,
        driver: Driver,
        recorder: Recorder,
        stderr: Callable[[str], None] | None = None,
    ) -> None:
        """``stderr`` takes the text the service writes there besides its log (the status line,
        errors): a :class:`~daemon.service.stderr_log.StderrWriter`'s ``write`` in ``tankd
        run``, so that a stderr nobody reads never holds the event loop; default: written
        at once."""
        self.settings = settings
        self._stderr = stderr or _write_now
        self.controller = controller
        self.driver = driver
        self.recorder = recorder
        self.notifier = Notifier(settings.service.notify)
        self.loop: ControlLoop | LoopProcess | None = None
        self.state = Lifecycle.UNCONFIGURED
        self._aio: asyncio.AbstractEventLoop | None = None
        self._driver_open = False
        self._switch_interval: float | None = None  # Python's, while the run sets its own
        self._scheduling: sched.Scheduling | None = (
            None  # this thread's, while the run sets its own
        )
        self._done: asyncio.Future[RunResult] | None = None  # the loop's result
        self._tasks: list[asyncio.Task[Any]] = []  # watchdog and status line
        self._server: asyncio.AbstractServer | None = None
        self._switching = asyncio.Lock()
        self._stopping_sent = False
        self._overrun_logged = -1.0
        self._overruns_unlogged = 0
        srv = settings.service
        self._all_requests = TokenBucket(srv.total_request_rate_hz, 4 * srv.request_burst)
        self.monitoring = Monitoring(
            settings, recorder, self._handle, self._all_requests, lambda: self.loop
        )
        self._connections: dict[asyncio.Task[Any], asyncio.StreamWriter] = {}
        #: one future per request being answered now, done with its reply
        self._answering: set[asyncio.Future[None]] = set()

    # ------------------------------------------------------------------ events

    def _log_event(self, kind: str, message: str, **fields: Any) -> None:
        """Called from the loop thread: log on the event loop (the loop thread never writes stderr).

        Overruns are logged at most once a second (each one is in the MCAP log regardless).
        """
        aio = self._aio
        if kind == "overrun":
            now = time.monotonic()
            self._overruns_unlogged += 1
            if now - self._overrun_logged < 1.0:
                return
            if self._overruns_unlogged > 1:
                message = f"{message} ({self._overruns_unlogged} overruns since the last report)"
            self._overrun_logged, self._overruns_unlogged = now, 0
        if aio is not None and not aio.is_closed():
            level = (
                logging.WARNING
                if kind in ("fault", "interlock", "overrun", "dropped")
                else logging.INFO
            )
            with contextlib.suppress(RuntimeError):  # the event loop closed meanwhile
                aio.call_soon_threadsafe(log.log, level, "%s: %s", kind, message)

    def _event(self, kind: str, message: str, **fields: Any) -> None:
        """An event from the service side, on the loop's clock."""
        loop = self.loop
        if loop is not None:
            fields.setdefault("t", loop.plant_time())
            fields.setdefault("k", loop.k)
        self.recorder.event(kind, message, **fields)
        log.info("%s: %s", kind, message)

    def status(self) -> dict[str, Any]:
        """The status reply (:func:`daemon.service.status_reply.status_reply`)."""
        assert self.loop is not None
        return status_reply(self.loop, self.recorder, self.settings.loop.fast)

    def _status_text(self) -> str:
        assert self.loop is not None
        return status_text(self.loop)

    # ------------------------------------------------------------------ supervision

    async def _watchdog(self) -> None:
        """Ping systemd's watchdog while the loop makes progress (a stuck loop gets restarted)."""
        assert self.loop is not None and self.notifier.watchdog_s
        last = -1
        while True:
            await asyncio.sleep(self.notifier.watchdog_s / 3)
            # the cycles the loop has done (its process's, from shared memory), once a first
            # cycle's snapshot is in
            if self.loop.k != last and self.loop.snapshot is not None:
                last = self.loop.k
                self.notifier.send(watchdog=1, status=self._status_text())

    async def _status_line(self) -> None:
        # log lines first clear the status line, which is then redrawn below them
        for handler in logging.getLogger().handlers:
            handler.setFormatter(logging.Formatter("\r\x1b[Ktankd: %(message)s"))
        try:
            while True:
                await asyncio.sleep(self.settings.service.status_interval_s)
                self._stderr("\r" + self._status_text() + "\x1b[K")
        finally:
            self._stderr("\n")

    def _want_status_line(self) -> bool:
        mode = self.settings.service.status_line
        return mode == "on" or (mode == "auto" and sys.stderr.isatty() and not _under_systemd())

    def _stop(self, reason: str) -> None:
        """SIGTERM/SIGINT: the loop finishes its cycle, stops the pump and ends."""
        assert self.loop is not None
        self.loop.request_stop(reason)
        self._notify_stopping()

    def _notify_stopping(self) -> None:
        if not self._stopping_sent:
            self._stopping_sent = True
            self.notifier.send(stopping=1, status="stopping")

    def _rotate(self) -> None:
        path = self.recorder.rotate()
        log.info("rotate: logging continues in %s", path)

    # ------------------------------------------------------------------ lifecycle

    async def run(self) -> tuple[int, RunResult | None]:
        """Configure, activate, run until the end or a stop; returns the exit code and the result.

        Whatever step fails, the steps done are undone in reverse (the loop stopped, which
        puts the pump in its safe state; the log finished; the driver closed) and the
        failure is logged before it propagates.
        """
        self._aio = asyncio.get_running_loop()
        try:
            try:
                self._configure()
            except PlantFault as exc:
                self._stderr(
                    f"tankd run: error: the {self.settings.service.plant} plant cannot be opened: "
                    f"{exc}\n"
                )
                return EXIT_FAULT, None
            except Exception as exc:
                self._failed(exc)
                raise
            try:
                await self._activate()
                result = await self._run()
            except Exception as exc:
                self._failed(exc)
                raise
            finally:
                await self._deactivate()
        finally:
            self._cleanup()
            self.state = Lifecycle.FINALIZED
        return self._exit_code(result)

    def _failed(self, exc: Exception) -> None:
        """Log a failed step (configuration errors are reported by the command line)."""
        if not isinstance(exc, ConfigError):
            log.error("the run failed in state %s: %s; undoing the steps done", self.state, exc)

    def _enter_threads_priority(self) -> None:
        """Real time: this thread, and so every thread started from it (recorder, listeners,
        the loop before it raises itself), at ``loop.threads_priority`` (:mod:`daemon.sched`)."""
        priority = self.settings.loop.others_priority
        if self.settings.loop.fast or not priority:
            return
        self._scheduling = sched.current()
        warning = sched.fifo(priority)
        if warning:
            log.warning("loop.threads_priority: %s", warning)
            self._scheduling = None

    def _start_work_pool(self) -> None:
        """The event loop's executor: :data:`WORK_THREADS` threads. Work handed to it (designs
        for a new set point) is long: under raised threads it runs on the normal scheduler,
        so that it cannot hold a core from the host.

        Every thread is started here, each with its heap reserved, not when work first
        overlaps: a pool thread started minutes into the run makes its stack and its heap
        then, which is RSS growth at a time nobody can tell from a leak."""
        pool = ThreadPoolExecutor(
            WORK_THREADS,
            thread_name_prefix="tankd-work",
            initializer=sched.pool_thread,
            initargs=(self._scheduling is not None, self.settings.service.heap_reserve),
        )
        all_started = threading.Barrier(WORK_THREADS)  # each task waits for the others' threads
        for started in [pool.submit(all_started.wait, 30.0) for _ in range(WORK_THREADS)]:
            started.result()
        asyncio.get_running_loop().set_default_executor(pool)

    def _configure(self) -> None:
        """UNCONFIGURED -> INACTIVE: the loop process started (it opens the driver, told the
        period and the time base), or, for a loop in this process, the driver opened and the
        loop built (the controller was prepared by :func:`build`)."""
        s = self.settings
        sched.reserve_heap(s.service.heap_reserve)
        self._enter_threads_priority()
        self._start_work_pool()
        if s.loop.in_child:
            self.loop = LoopProcess(s, self.controller, self.recorder, self._log_event)
            self.loop.wait_ready()
            self.state = Lifecycle.INACTIVE
            return
        self.driver.period = s.loop.period
        self.driver.virtual_time = s.loop.fast  # a driver that cannot follow it refuses in open
        if s.loop.switch_interval_us and not s.loop.fast:
            # a thread waiting for the GIL gets it within this bound instead of Python's 5 ms
            self._switch_interval = sys.getswitchinterval()
            sys.setswitchinterval(s.loop.switch_interval_us / 1e6)
        self.driver.open()
        self._driver_open = True
        self.loop = ControlLoop(
            self.driver,
            self.controller,
            s.plant,
            s.loop,
            s.setpoints,
            record=self.recorder.step,
            event=self.recorder.event,
            duration=s.duration,
            on_event=self._log_event,
        )
        if s.service.setpoint:
            self.loop.setpoint_spec = s.service.setpoint
        self.state = Lifecycle.INACTIVE

    async def _activate(self) -> None:
        """INACTIVE -> ACTIVE: the listeners (control socket, live view, metrics), then the log,
        the signals, the loop started, READY=1 and the supervision tasks.

        The listeners come first so that a port or a socket in use is refused before a log
        file exists.
        """
        s, aio = self.settings, self._aio
        assert aio is not None and self.loop is not None
        socket_path = await self._start_socket()
        self.monitoring.start(aio)
        path = self.recorder.open(inline=s.loop.fast)  # virtual time waits for the writer anyway
        log.info("logging to %s; control socket %s", path, socket_path)
        for sig in (signal.SIGTERM, signal.SIGINT):
            aio.add_signal_handler(sig, self._stop, f"signal {sig.name}")
        aio.add_signal_handler(signal.SIGHUP, self._rotate)
        # everything built so far lives for the whole run: keep it out of the collector's
        # scans, so that a collection (which holds the interpreter lock) stays short
        gc.collect()
        gc.freeze()
        if not s.loop.fast:  # a run of hours: its object arenas touched now, not over them
            sched.reserve_objects(s.service.object_reserve)
        self.state = Lifecycle.ACTIVE
        self._done = self._start_loop(aio)
        what = s.scenario.name if not s.service.setpoint else s.service.setpoint
        self.notifier.send(
            ready=1, status=f"running {what} with {self.controller.name}, log {path.name}"
        )
        if self.notifier.watchdog_s:
            self._tasks.append(aio.create_task(self._watchdog()))
        if self._want_status_line():
            self._tasks.append(aio.create_task(self._status_line()))

    def _start_loop(self, aio: asyncio.AbstractEventLoop) -> asyncio.Future[RunResult]:
        """The loop started: in its process, on the event loop (the naive tick) or in a thread
        of this process; the future is its result."""
        loop = self.loop
        if isinstance(loop, LoopProcess):
            return loop.start(aio)
        assert loop is not None
        if self.settings.loop.tick == "asyncio" and not self.settings.loop.fast:
            return aio.create_task(loop.run_asyncio())
        done: asyncio.Future[RunResult] = aio.create_future()

        def finished(result: RunResult) -> None:  # on the loop's thread
            aio.call_soon_threadsafe(done.set_result, result)

        start_thread(loop, finished)
        return done

    async def _run(self) -> RunResult:
        """ACTIVE: the loop runs until its duration, a stop request or a persistent fault."""
        assert self._done is not None
        return await self._done

    async def _deactivate(self) -> None:
        """Undo :meth:`_activate` as far as it got: the loop ended (it stops the pump), the
        tasks cancelled, the signals released, the log finished, the listeners closed."""
        self._notify_stopping()
        for task in self._tasks:
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        self._tasks.clear()
        if self._done is not None and not self._done.done() and self.loop is not None:
            self.loop.request_stop("the service is stopping")
            await asyncio.gather(self._done, return_exceptions=True)
        gc.unfreeze()
        if self._aio is not None:
            for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
                self._aio.remove_signal_handler(sig)
        if self.recorder.path != Path():
            self.recorder.close()
        self.monitoring.stop()  # after the log's last record, so that clients see the stop
        await self.monitoring.wait_closed()
        if self._server is not None:
            self._server.close()
            await self._close_connections()
            self.settings.service.socket_path.unlink(missing_ok=True)
            self._server = None
        if self.state is Lifecycle.ACTIVE:
            self.state = Lifecycle.INACTIVE

    def _cleanup(self) -> None:
        """Undo :meth:`_configure`: the loop process joined or the driver closed, Python's
        switch interval restored, the notification socket closed."""
        if isinstance(self.loop, LoopProcess):
            self.loop.close()
        if self._driver_open:
            self.driver.close()
            self._driver_open = False
        if self._switch_interval is not None:
            sys.setswitchinterval(self._switch_interval)
            self._switch_interval = None
        if self._scheduling is not None:
            self._scheduling.restore()
            self._scheduling = None
        self.notifier.close()
        self.state = Lifecycle.UNCONFIGURED

    def _exit_code(self, result: RunResult) -> tuple[int, RunResult]:
        """The loop's exit code, raised to an error when the log may be incomplete."""
        if self.recorder.error is not None:
            self._stderr(
                f"tankd run: error: the log {self.recorder.path} may be incomplete: "
                f"{self.recorder.error}\n"
            )
            return max(result.exit_code, EXIT_ERROR), result
        return result.exit_code, result


def main(args: argparse.Namespace) -> int:
    """``tankd run``."""
    # the log through a thread of its own: a stderr nobody reads must not hold the event loop
    with queued_logging("tankd: %(message)s") as stderr:
        settings = load_settings(args)
        controller, driver, recorder = build(settings)
        service = Service(settings, controller, driver, recorder, stderr.write)
        code, result = asyncio.run(service.run())
    if result is not None:
        loop = service.loop
        name = loop.controller.name if loop else controller.name
        print(summary(result, recorder, name, loop.snapshot if loop else None))
    return code
