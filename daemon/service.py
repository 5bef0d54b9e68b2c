"""``tankd run``: the service around the control loop.

Lifecycle (:class:`Lifecycle`, after ros2_control's hardware component states), one method
per transition, each undone by its twin: ``_configure`` (driver told the period and the time
base, opened; loop built) / ``_cleanup`` (driver closed), ``_activate`` (control socket,
live view and metrics listening, log opened, signals, the loop started in its real-time
thread or on virtual time with ``--fast``, READY=1) / ``_deactivate`` (the loop ended, which
stops the pump; STOPPING=1; log finished; listeners closed), and ``_run`` between them. A
failure in any step undoes the steps done. The asyncio event loop owns the
control socket, signals (SIGTERM/SIGINT: stop; SIGHUP: rotate the log), the systemd
watchdog and the status line; the control cycle never runs on it (except with the naive
``loop.tick = "asyncio"``, kept for comparison).

The status reply and the status line are built here, on the event loop, from the
snapshot the loop publishes after each cycle (:class:`daemon.loop.LoopSnapshot`): a
request never touches the loop's own state. Requests are rate-limited by token buckets,
per connection and over all connections (``service.request_rate_hz``,
``service.total_request_rate_hz``).

The module is over 500 lines because the control socket's request handlers share the
service's state (the loop, the switching lock, the notifier, the recorder) directly; they
are the seam to split along once that state has an interface of its own.

Exit codes: 0 after the duration or a stop request, 2 for bad configuration, 3 when a
plant fault persisted (systemd restarts the service), 1 for any other failure.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import enum
import gc
import json
import logging
import math
import os
import signal
import socket
import sys
import time
from collections.abc import Awaitable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, TypeVar

from daemon import rt
from daemon.client import MAX_REQUEST_BYTES
from daemon.config import ConfigError
from daemon.control.base import Controller, design_hash
from daemon.control.registry import CONTROLLERS, make_controller
from daemon.estimation.offset_free import DesignMode, with_estimator
from daemon.logschema import software_versions
from daemon.loop import EXIT_ERROR, EXIT_FAULT, ControlLoop, LoopSnapshot, RunResult, start_thread
from daemon.model import Equilibrium, SetpointError, setpoint_from_spec
from daemon.monitor import Monitoring
from daemon.notify import Notifier
from daemon.recorder import Recorder
from daemon.scenarios import SCENARIOS
from daemon.settings import Settings, load_settings
from drivers.base import Driver, PlantFault
from drivers.registry import DRIVERS, make_driver

__all__ = ["add_arguments", "main", "NotApplied", "Service", "TokenBucket"]

log = logging.getLogger("tankd")

T = TypeVar("T")

#: connections the control socket queues before accepting them: many ``tankd status`` at once
#: must all be answered, not refused with EAGAIN (the kernel caps it at net.core.somaxconn)
SOCKET_BACKLOG = 1024
#: at the end, how long the requests being answered get to send their replies (s; well
#: within deploy/tankd.service's TimeoutStopSec)
REPLY_GRACE_S = 2.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``tankd run`` (each overrides the configuration file)."""
    parser.add_argument(
        "--config", type=Path, help="TOML configuration file (see deploy/tankd.toml)"
    )
    parser.add_argument("--plant", choices=sorted(DRIVERS), help="plant driver (default fmu)")
    parser.add_argument("--port", help="serial device of the board (--plant serial)")
    parser.add_argument("--controller", help=f"controller: {', '.join(CONTROLLERS)}")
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


class TokenBucket:
    """A token bucket: ``rate`` tokens per second, at most ``burst`` saved up; a request takes one.

    ``clock`` is the monotonic time source (s), replaceable in tests.
    """

    def __init__(self, rate: float, burst: int, clock: Any = time.monotonic) -> None:
        self.rate = rate
        self.burst = float(burst)
        self._clock = clock
        self._tokens = float(burst)
        self._last = clock()

    def take(self) -> float:
        """Take a token: 0.0 when granted, else the seconds until one is due (nothing taken)."""
        now = self._clock()
        self._tokens = min(self.burst, self._tokens + (now - self._last) * self.rate)
        self._last = now
        if self._tokens >= 1.0:
            self._tokens -= 1.0
            return 0.0
        return (1.0 - self._tokens) / self.rate


def _under_systemd() -> bool:
    return bool(
        os.environ.get("INVOCATION_ID")
        or os.environ.get("NOTIFY_SOCKET")
        or os.environ.get("JOURNAL_STREAM")
    )


class NotApplied(RuntimeError):
    """A set point or controller request that the run ended before applying (reply code
    ``not_applied``)."""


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


class Service:
    """One configured run: owns the loop, the driver, the recorder, the socket and notifications."""

    def __init__(
        self, settings: Settings, controller: Controller, driver: Driver, recorder: Recorder
    ) -> None:
        self.settings = settings
        self.controller = controller
        self.driver = driver
        self.recorder = recorder
        self.notifier = Notifier(settings.service.notify)
        self.monitoring = Monitoring(self)
        self.loop: ControlLoop | None = None
        self.state = Lifecycle.UNCONFIGURED
        self._aio: asyncio.AbstractEventLoop | None = None
        self._driver_open = False
        self._switch_interval: float | None = None  # Python's, while the run sets its own
        self._scheduling: rt.Scheduling | None = None  # this thread's, while the run sets its own
        self._done: asyncio.Future[RunResult] | None = None  # the loop's result
        self._tasks: list[asyncio.Task[Any]] = []  # watchdog and status line
        self._server: asyncio.AbstractServer | None = None
        self._switching = asyncio.Lock()
        self._stopping_sent = False
        self._overrun_logged = -1.0
        self._overruns_unlogged = 0
        srv = settings.service
        self._all_requests = TokenBucket(srv.total_request_rate_hz, 4 * srv.request_burst)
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

    # ------------------------------------------------------------------ socket

    async def _start_socket(self) -> Path:
        path = self.settings.service.socket_path
        if path.exists():
            probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            try:
                probe.connect(str(path))
            except OSError:
                path.unlink()  # stale socket of a dead daemon
            else:
                raise ConfigError(
                    f"service.socket = {str(path)!r} is in use by a running tankd; stop it or "
                    "choose another path (--socket)"
                )
            finally:
                probe.close()
        old = os.umask(0o777 & ~self.settings.service.mode)
        try:
            self._server = await asyncio.start_unix_server(
                self._client, path=str(path), limit=MAX_REQUEST_BYTES, backlog=SOCKET_BACKLOG
            )
        except OSError as exc:
            raise ConfigError(
                f"service.socket = {str(path)!r} cannot be created ({exc.strerror or exc}); choose "
                "another path (--socket)"
            ) from None
        finally:
            os.umask(old)
        os.chmod(path, self.settings.service.mode)
        return path

    async def _client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        srv = self.settings.service
        bucket = TokenBucket(srv.request_rate_hz, srv.request_burst)
        task = asyncio.current_task()
        assert task is not None
        self._connections[task] = writer
        try:
            while True:
                try:
                    line = await reader.readline()
                except (ValueError, asyncio.LimitOverrunError):
                    await self._reply(
                        writer,
                        {
                            "ok": False,
                            "code": "bad_request",
                            "error": f"request longer than {MAX_REQUEST_BYTES} bytes",
                        },
                    )
                    break
                if not line:
                    break
                wait = bucket.take() or self._all_requests.take()
                if wait:
                    await self._reply(
                        writer,
                        {
                            "ok": False,
                            "code": "rate_limited",
                            "retry_after_s": math.ceil(wait * 1e4) / 1e4,
                            "error": f"more than {srv.request_rate_hz:g} requests/s on this "
                            f"connection or {srv.total_request_rate_hz:g}/s in all "
                            "(service.request_rate_hz, service.total_request_rate_hz); retry later",
                        },
                    )
                    continue
                answered = asyncio.get_running_loop().create_future()
                self._answering.add(answered)
                try:
                    await self._reply(writer, await self._handle(line))
                finally:
                    self._answering.discard(answered)
                    answered.set_result(None)
        except (ConnectionError, asyncio.IncompleteReadError):
            pass
        except asyncio.CancelledError:
            # the service is shutting down with this client connected: end quietly (Python 3.11's
            # stream protocol would otherwise print the cancelled task's traceback on stderr)
            pass
        finally:
            self._connections.pop(task, None)
            writer.close()

    async def _close_connections(self) -> None:
        """At the end: let the requests being answered get their replies (a set point or a
        swap that the run ended before applying says so), then close the clients'
        connections so that their handlers end (not cancelled mid-read)."""
        if self._answering:
            await asyncio.wait(list(self._answering), timeout=REPLY_GRACE_S)
        for writer in list(self._connections.values()):
            writer.close()
        if self._connections:
            await asyncio.wait(list(self._connections), timeout=2.0)

    @staticmethod
    async def _reply(writer: asyncio.StreamWriter, reply: dict[str, Any]) -> None:
        writer.write(json.dumps(reply).encode() + b"\n")
        await writer.drain()

    async def _handle(self, line: bytes) -> dict[str, Any]:
        """Answer one request line; every failure becomes an error reply."""

        def bad(msg: str) -> dict[str, Any]:
            return {"ok": False, "code": "bad_request", "error": msg}

        try:
            req = json.loads(line)
        except (json.JSONDecodeError, UnicodeDecodeError):
            return bad('the request is not JSON; send one object per line, e.g. {"cmd": "status"}')
        except RecursionError:
            return bad(
                "the request nests too deeply to parse; send one flat object, "
                'e.g. {"cmd": "status"}'
            )
        if not isinstance(req, dict) or not isinstance(req.get("cmd"), str):
            return bad(
                "the request must be a JSON object with a string 'cmd': status, setpoint, "
                "controller or stop"
            )
        cmd = req["cmd"]
        try:
            if cmd == "status":
                return self.status()
            if cmd == "setpoint":
                spec = req.get("spec")
                if not isinstance(spec, str):
                    return bad(
                        "setpoint needs 'spec': a string such as 'H3=0.20' or '0.10,0.173,0.182'"
                    )
                return await self._setpoint(spec)
            if cmd == "controller":
                name = req.get("name")
                if name not in CONTROLLERS:
                    return bad(
                        f"controller needs 'name', one of {', '.join(CONTROLLERS)}; got {name!r}"
                    )
                return await self._controller(name)
            if cmd == "stop":
                assert self.loop is not None
                self._stop("stop request on the control socket")
                return {"ok": True, "k": self.loop.k}
        except (SetpointError, ConfigError) as exc:
            return bad(str(exc))
        except NotApplied as exc:
            return {"ok": False, "code": "not_applied", "error": f"{cmd}: {exc}"}
        except Exception as exc:
            log.exception("request %r failed", cmd)
            return {"ok": False, "code": "failed", "error": f"{type(exc).__name__}: {exc}"}
        return bad(f"unknown cmd {cmd!r}; choose status, setpoint, controller or stop")

    def status(self) -> dict[str, Any]:
        """The status reply, from the loop's last published snapshot and the recorder's counters."""
        loop = self.loop
        assert loop is not None
        snap = loop.snapshot
        rec = self.recorder
        out: dict[str, Any] = {
            "ok": True,
            "period": loop.period,
            "fast": self.settings.loop.fast,
            "dropped_records": rec.dropped,
            "log": str(rec.path),
            "recorder": rec.health(),
            **loop.stats.stage_percentiles(),
        }
        if snap is None:  # before the first cycle
            return {**out, **_status_before_first_cycle(loop)}
        p50, p99, p999 = snap.stats.lateness.percentiles([50, 99, 99.9])
        return {
            **out,
            "k": snap.k,
            "t": snap.t,
            "h": snap.h,
            "h_true": snap.h_true,
            "h_ref": list(snap.ref.h),
            "u_ref": snap.ref.u,
            "setpoint": snap.setpoint,
            "u": snap.u,
            "controller": snap.controller,
            "interlock": snap.interlock,
            "overruns": snap.counters.overruns,
            "skipped_ticks": snap.counters.skipped_ticks,
            "lateness_us_p50": _finite_or_none(p50),
            "lateness_us_p99": _finite_or_none(p99),
            "lateness_us_p99_9": _finite_or_none(p999),
            "lateness_us_max": _finite_or_none(snap.stats.lateness.max_us)
            if snap.stats.lateness.count
            else None,
            "spin_us": snap.spin_us,
        }

    async def _wait_applied(self, submit: Any) -> int:
        """Submit a command to the loop and wait for the cycle that applies it."""
        aio = asyncio.get_running_loop()
        fut: asyncio.Future[int] = aio.create_future()

        def applied(k: int) -> None:  # on the event loop
            if not fut.done():
                fut.set_result(k)

        submit(lambda k: aio.call_soon_threadsafe(applied, k))
        return await self._unless_ended(fut)

    async def _unless_ended(self, work: Awaitable[T]) -> T:
        """``work``'s result, or :class:`NotApplied` as soon as the run ends first: the loop
        would never apply what a request prepares or submits, and its client would wait out
        its timeout. (A design already running in a worker thread runs on to its end; its
        result is dropped.)"""
        fut = asyncio.ensure_future(work)
        ended = self._done
        if ended is not None:
            await asyncio.wait((fut, ended), return_when=asyncio.FIRST_COMPLETED)
            if not fut.done():
                fut.cancel()
                raise NotApplied("the run ended before a cycle could apply it; nothing was changed")
        return await fut

    async def _setpoint(self, spec: str) -> dict[str, Any]:
        loop = self.loop
        assert loop is not None
        aio = asyncio.get_running_loop()
        ref = setpoint_from_spec(spec, self.settings.plant, h_limit=self.settings.loop.high_limit)
        async with self._switching:
            requested_k = loop.k
            self._event(
                "setpoint",
                f"set point {spec} requested: {ref.describe()}",
                phase="requested",
                spec=spec,
                h_ref=list(ref.h),
                u_ref=ref.u,
            )
            controller = loop.controller
            if not controller.is_prepared(ref):
                await self._unless_ended(aio.run_in_executor(None, controller.prepare, ref))
            applied_k = await self._wait_applied(lambda done: loop.submit_setpoint(ref, spec, done))
        return {
            "ok": True,
            "spec": spec,
            "requested_k": requested_k,
            "applied_k": applied_k,
            "h_ref": list(ref.h),
            "u_ref": ref.u,
        }

    async def _controller(self, name: str) -> dict[str, Any]:
        loop = self.loop
        assert loop is not None
        aio = asyncio.get_running_loop()
        s = self.settings
        async with self._switching:
            self._event("controller", f"controller {name} requested", phase="requested", name=name)
            new = await self._unless_ended(aio.run_in_executor(None, make_run_controller, name, s))
            refs = list(dict.fromkeys([loop.ref, *(ref for _, ref in loop.schedule)]))
            await self._unless_ended(aio.run_in_executor(None, ready_controller, new, refs))
            applied_k = await self._wait_applied(lambda done: loop.submit_controller(new, done))
        return {"ok": True, "name": name, "applied_k": applied_k}

    # ------------------------------------------------------------------ supervision

    async def _watchdog(self) -> None:
        """Ping systemd's watchdog while the loop makes progress (a stuck loop gets restarted)."""
        assert self.loop is not None and self.notifier.watchdog_s
        last = -1
        while True:
            await asyncio.sleep(self.notifier.watchdog_s / 3)
            if self.loop.k != last:
                last = self.loop.k
                self.notifier.send(watchdog=1, status=self._status_text())

    def _status_text(self) -> str:
        loop = self.loop
        assert loop is not None
        snap = loop.snapshot
        if snap is None:
            return "starting"
        h = " ".join("  -   " if v is None else f"{v:.4f}" for v in snap.h)
        u = "stopped" if snap.u is None else f"{snap.u:.3f}V"
        return (
            f"t={snap.t:8.2f}s h=[{h}] ref H3={snap.ref.h[2]:.4f} u={u} "
            f"late={snap.lateness_us:5.0f}us {snap.interlock}"
        )

    async def _status_line(self) -> None:
        # log lines first clear the status line, which is then redrawn below them
        for handler in logging.getLogger().handlers:
            handler.setFormatter(logging.Formatter("\r\x1b[Ktankd: %(message)s"))
        try:
            while True:
                await asyncio.sleep(self.settings.service.status_interval_s)
                sys.stderr.write("\r" + self._status_text() + "\x1b[K")
                sys.stderr.flush()
        finally:
            sys.stderr.write("\n")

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
                print(
                    f"tankd run: error: the {self.settings.service.plant} plant cannot be opened: "
                    f"{exc}",
                    file=sys.stderr,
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
        the loop before it raises itself), at ``loop.threads_priority`` (:mod:`daemon.rt`)."""
        priority = self.settings.loop.others_priority
        if self.settings.loop.fast or not priority:
            return
        self._scheduling = rt.current()
        warning = rt.fifo(priority)
        if warning:
            log.warning("loop.threads_priority: %s", warning)
            self._scheduling = None
            return
        # work handed to the event loop's executor (designs for a new set point) is long:
        # it runs on the normal scheduler, so that it cannot hold a core from the host
        asyncio.get_running_loop().set_default_executor(
            ThreadPoolExecutor(thread_name_prefix="tankd-work", initializer=rt.ordinary)
        )

    def _configure(self) -> None:
        """UNCONFIGURED -> INACTIVE: the driver told the period and the time base and opened,
        the loop built (the controller was prepared by :func:`build`)."""
        s = self.settings
        self.driver.period = s.loop.period
        self.driver.virtual_time = s.loop.fast  # a driver that cannot follow it refuses in open
        if s.loop.switch_interval_us and not s.loop.fast:
            # a thread waiting for the GIL gets it within this bound instead of Python's 5 ms
            self._switch_interval = sys.getswitchinterval()
            sys.setswitchinterval(s.loop.switch_interval_us / 1e6)
        self._enter_threads_priority()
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
        s, aio, loop = self.settings, self._aio, self.loop
        assert aio is not None and loop is not None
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
        self.state = Lifecycle.ACTIVE
        if s.loop.tick == "asyncio" and not s.loop.fast:
            self._done = aio.create_task(loop.run_asyncio())
        else:
            self._done = done = aio.create_future()

            def finished(result: RunResult) -> None:  # on the loop's thread
                aio.call_soon_threadsafe(done.set_result, result)

            start_thread(loop, finished)
        what = s.scenario.name if not s.service.setpoint else s.service.setpoint
        self.notifier.send(
            ready=1, status=f"running {what} with {self.controller.name}, log {path.name}"
        )
        if self.notifier.watchdog_s:
            self._tasks.append(aio.create_task(self._watchdog()))
        if self._want_status_line():
            self._tasks.append(aio.create_task(self._status_line()))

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
        if self._server is not None:
            self._server.close()
            await self._close_connections()
            self.settings.service.socket_path.unlink(missing_ok=True)
            self._server = None
        if self.state is Lifecycle.ACTIVE:
            self.state = Lifecycle.INACTIVE

    def _cleanup(self) -> None:
        """Undo :meth:`_configure`: the driver closed, Python's switch interval restored, the
        notification socket closed."""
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
            print(
                f"tankd run: error: the log {self.recorder.path} may be incomplete: "
                f"{self.recorder.error}",
                file=sys.stderr,
            )
            return max(result.exit_code, EXIT_ERROR), result
        return result.exit_code, result


def _status_before_first_cycle(loop: ControlLoop) -> dict[str, Any]:
    """The loop's part of the status reply while no cycle has run yet."""
    return {
        "k": 0,
        "t": 0.0,
        "h": None,
        "h_true": None,
        "h_ref": list(loop.ref.h),
        "u_ref": loop.ref.u,
        "setpoint": loop.setpoint_spec,
        "u": None,
        "controller": loop.controller.name,
        "interlock": loop.interlock,
        "overruns": 0,
        "lateness_us_p50": None,
        "lateness_us_p99": None,
        "spin_us": loop.spin_us,
    }


def _finite_or_none(value: float) -> float | None:
    """JSON has no NaN: an empty statistic is null."""
    return value if value == value else None


def _fmt(value: Any, spec: str) -> str:
    return "-" if value is None or value != value else format(value, spec)


def setpoint_line(last: LoopSnapshot | None) -> str:
    """The summary's line on the set point at the end: the tank it names and that tank's
    offset (true level where the plant has one), which is what an offset-free controller
    holds; the other tanks follow the plant and may still be settling."""
    if last is None:
        return ""
    levels = last.h_true if last.h_true is not None else last.h
    if any(v is None for v in levels):
        return f"  set point {last.setpoint or last.ref.describe()}: no level at the last step"
    err = [float(v) - r for v, r in zip(levels, last.ref.h)]  # type: ignore[arg-type]  # no None
    tank = last.ref.tank
    if tank in (1, 2, 3):
        return (
            f"  set point H{tank}={last.ref.h[tank - 1]:.4f} m: offset of H{tank} at the end "
            f"{err[tank - 1]:+.5f} m (the other tanks follow the plant)"
        )
    worst = max(range(3), key=lambda i: abs(err[i]))
    return (
        f"  set point H1,H2,H3={','.join(f'{v:.4f}' for v in last.ref.h)} m: largest offset "
        f"at the end {err[worst]:+.5f} m (H{worst + 1})"
    )


def summary(
    result: RunResult, recorder: Recorder, controller: str, last: LoopSnapshot | None = None
) -> str:
    """The end-of-run summary (text); ``last`` is the loop's last snapshot, for the set
    point's line."""
    m = result.metrics
    speed = result.plant_s / result.wall_s if result.wall_s > 0 else float("nan")
    lat, comp = result.lateness, result.compute
    rd, wr = result.read or {}, result.write or {}
    spin = "-" if result.spin_us is None else f"{result.spin_us:.0f} µs"
    lost = f" ({recorder.lost} lost to write errors)" if recorder.lost else ""
    lines = [
        f"tankd: {result.steps} steps, plant time {result.plant_s:.2f} s in "
        f"{result.wall_s:.2f} s ({speed:.1f}x real time, CPU {result.cpu_percent:.1f} % of one "
        f"core); ended: {result.reason}",
        f"  controller {controller}; ISE {_fmt(m.get('ise'), '.4e')}  "
        f"IAE {_fmt(m.get('iae'), '.4e')}  TV(u) {_fmt(m.get('tv_u'), '.4f')} V  "
        f"input changes {m.get('input_changes', '-')}  "
        f"max level {_fmt(m.get('max_level_m'), '.4f')} m  "
        f"largest final error of the three tanks {_fmt(m.get('final_offset_m'), '.5f')} m",
        setpoint_line(last),
        f"  overruns {result.overruns} ({result.skipped_ticks} ticks skipped); "
        f"lateness p50 {_fmt(lat['lateness_us_p50'], '.0f')} µs "
        f"p99 {_fmt(lat['lateness_us_p99'], '.0f')} µs "
        f"max {_fmt(lat['lateness_us_max'], '.0f')} µs; "
        f"compute p50 {_fmt(comp['compute_us_p50'], '.0f')} µs "
        f"p99 {_fmt(comp['compute_us_p99'], '.0f')} µs; spin {spin}; "
        f"dropped records {recorder.dropped}{lost}",
        f"  driver read p50 {_fmt(rd.get('read_us_p50'), '.0f')} µs "
        f"p99 {_fmt(rd.get('read_us_p99'), '.0f')} µs; "
        f"write p50 {_fmt(wr.get('write_us_p50'), '.0f')} µs "
        f"p99 {_fmt(wr.get('write_us_p99'), '.0f')} µs",
        f"  log: {', '.join(str(p) for p in recorder.files) or '-'}",
    ]
    return "\n".join(line for line in lines if line)


def ready_controller(controller: Controller, refs: list[Equilibrium]) -> None:
    """Prepare ``controller`` for every set point in ``refs`` and run one ``update`` at each.

    The update call is a warm-up: a compiled controller compiles on its first call, and
    that must happen before the loop runs, not in its first cycle. ``reset()`` then
    forgets the warm-up.
    """
    for ref in refs:
        controller.prepare(ref)
        controller.update(ref.h_arr, ref)
        controller.applied(ref.u)
    controller.reset()


def make_run_controller(name: str, settings: Settings) -> Controller:
    """Controller ``name`` of the configuration, made offset-free by its ``[estimator]``.

    Re-designs are computed at once on virtual time (deterministic) and on a worker thread
    in real time.
    """
    s = settings
    inner = make_controller(name, s.controller_table, s.plant)
    mode = DesignMode.NOW if s.loop.fast else DesignMode.THREAD
    return with_estimator(inner, s.estimator, s.plant, s.loop.period, s.loop.high_limit, mode)


def build(settings: Settings) -> tuple[Controller, Driver, Recorder]:
    """The run's parts: the controller (prepared for every scheduled set point), the driver and
    the recorder (neither opened: :meth:`Service.run` does that)."""
    s = settings
    driver = make_driver(
        s.service.plant, s.driver_table, s.plant
    )  # first: it checks its table at once
    controller = make_run_controller(s.controller_name, s)
    ready_controller(controller, [ref for _, ref in s.setpoints])
    metadata = {
        "config": s.to_dict(),
        "design_hash": design_hash(controller, [ref for _, ref in s.setpoints]),
        "versions": software_versions(),
        "scenario": s.scenario.name,
        "controller": controller.name,
        # the plant behind the driver ([plant] in config is the controller's model)
        "driver": driver.describe(),
    }
    return controller, driver, Recorder(s.recorder, metadata)


def main(args: argparse.Namespace) -> int:
    """``tankd run``."""
    logging.basicConfig(level=logging.INFO, format="tankd: %(message)s", stream=sys.stderr)
    settings = load_settings(args)
    controller, driver, recorder = build(settings)
    service = Service(settings, controller, driver, recorder)
    code, result = asyncio.run(service.run())
    if result is not None:
        loop = service.loop
        name = loop.controller.name if loop else controller.name
        print(summary(result, recorder, name, loop.snapshot if loop else None))
    return code
