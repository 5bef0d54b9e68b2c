"""The control socket: one JSON request per line on a Unix socket, one reply per line.

Requests are rate-limited by token buckets, per connection and over all connections
(``service.request_rate_hz``, ``service.total_request_rate_hz``). A set point or a
controller is prepared off the event loop (a worker), then submitted to the loop, and the
reply names the cycle that applied it. :class:`ControlSocket` is the service's part that
serves it; it reads the service's state (the loop, the switching lock, the run's end)
through the attributes declared on it.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import os
import socket
import time
from collections.abc import Awaitable
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

from daemon.config import ConfigError, SetpointError
from daemon.control.registry import controllers
from daemon.model import setpoint_from_spec
from daemon.service.client import MAX_REQUEST_BYTES
from daemon.service.parts import make_run_controller, ready_controller

if TYPE_CHECKING:
    from daemon.rt.result import RunResult
    from daemon.service.loop_view import LoopView
    from daemon.service.settings import Settings

__all__ = ["ControlSocket", "NotApplied", "TokenBucket", "SOCKET_BACKLOG", "REPLY_GRACE_S"]

log = logging.getLogger("tankd")

T = TypeVar("T")

#: connections the control socket queues before accepting them: many ``tankd status`` at once
#: must all be answered, not refused with EAGAIN (the kernel caps it at net.core.somaxconn)
SOCKET_BACKLOG = 1024
#: at the end, how long the requests being answered get to send their replies (s; well
#: within deploy/tankd.service's TimeoutStopSec)
REPLY_GRACE_S = 2.0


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


class NotApplied(RuntimeError):
    """A set point or controller request that the run ended before applying (reply code
    ``not_applied``)."""


class ControlSocket:
    """The control socket's server and request handlers, a part of the service."""

    settings: Settings
    loop: LoopView | None
    _server: asyncio.AbstractServer | None
    _switching: asyncio.Lock
    _done: asyncio.Future[RunResult] | None
    _all_requests: TokenBucket
    _connections: dict[asyncio.Task[Any], asyncio.StreamWriter]
    _answering: set[asyncio.Future[None]]

    def status(self) -> dict[str, Any]:
        raise NotImplementedError

    def _stop(self, reason: str) -> None:
        raise NotImplementedError

    def _event(self, kind: str, message: str, **fields: Any) -> None:
        raise NotImplementedError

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
                    await self._reply(writer, self._rate_limited(wait))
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

    def _rate_limited(self, wait: float) -> dict[str, Any]:
        """The reply to a request over the rate limits, due again in ``wait`` s."""
        srv = self.settings.service
        return {
            "ok": False,
            "code": "rate_limited",
            "retry_after_s": math.ceil(wait * 1e4) / 1e4,
            "error": f"more than {srv.request_rate_hz:g} requests/s on this "
            f"connection or {srv.total_request_rate_hz:g}/s in all "
            "(service.request_rate_hz, service.total_request_rate_hz); retry later",
        }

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
                if not controllers.knows(name):
                    return bad(
                        f"controller needs 'name', one of {controllers.choices()}; got {name!r}"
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
        # a full equilibrium is a least-squares fit (scipy's import the first time): on a worker
        s = self.settings
        ref = await aio.run_in_executor(None, setpoint_from_spec, spec, s.plant, s.loop.high_limit)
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
            # said as the design goes to the worker (which runs it to its end, whatever follows)
            log.info("controller: %s designing %d set point(s) on a worker", name, len(refs))
            await self._unless_ended(aio.run_in_executor(None, ready_controller, new, refs))
            applied_k = await self._wait_applied(lambda done: loop.submit_controller(new, done))
        return {"ok": True, "name": name, "applied_k": applied_k}
