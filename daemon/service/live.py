"""Live view: the running loop in Foxglove, over the Foxglove WebSocket protocol (``foxglove-sdk``).

The server offers exactly the log's channels, ``/tank/step`` and ``/tank/event`` with the
log's JSON schemas (:mod:`daemon.logs.schema`), and sends the very bytes the recorder writes
to the MCAP file, with the same log time: :meth:`LiveServer.publish` is one of the
recorder's taps, called on the recorder's writer thread with each message it has just
encoded. So a Foxglove layout made for a log works live, and the loop never waits for a
client: the writer thread hands each message to the SDK, which queues it per client in a
bounded backlog (``backlog`` messages); a client that reads too slowly or not at all loses
its oldest queued messages, never the loop's time or the log's records.

``max_rate_hz`` thins ``/tank/step`` for every client (events always pass) on the
messages' log times. With ``allow_commands`` a client may change the set point through the
``/tank/setpoint`` service (request ``{"spec": "H3=0.20"}``), which goes through the
control socket's own request handling; without it the service refuses every call.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import json
import logging
import math
from collections import OrderedDict
from collections.abc import Callable, Coroutine
from dataclasses import dataclass
from typing import Any, Protocol

from daemon.config import Section, apply_listen_flag, check, setting
from daemon.logs.schema import (
    EVENT_SCHEMA_JSON,
    EVENT_SCHEMA_NAME,
    EVENT_TOPIC,
    STEP_SCHEMA_JSON,
    STEP_SCHEMA_NAME,
    STEP_TOPIC,
    encode_json,
)
from daemon.service.inner_port import InnerGuard, listening_socket
from daemon.service.listen import listen_error
from daemon.service.wsgate import Gate

__all__ = [
    "LiveSettings",
    "LiveServer",
    "Decimator",
    "SetpointRefused",
    "CallLimits",
    "Bucket",
    "apply_live_flag",
    "SETPOINT_SERVICE",
    "SETPOINT_REQUEST_SCHEMA",
]

log = logging.getLogger("tankd")

#: the service through which a Foxglove client changes the set point (with ``allow_commands``)
SETPOINT_SERVICE = "/tank/setpoint"
SETPOINT_REQUEST_SCHEMA: dict[str, Any] = {
    "title": "tankd.SetpointRequest",
    "type": "object",
    "properties": {
        "spec": {
            "type": "string",
            "description": "one level (H3=0.20) or a full equilibrium "
            "(0.10,0.173,0.182), as for tankd setpoint",
        }
    },
    "required": ["spec"],
}
#: how long a set point call may take (the design runs on a worker thread first)
_CALL_TIMEOUT_S = 300.0


@dataclass(frozen=True)
class LiveSettings(Section):
    """The ``[live]`` table: the Foxglove live view over WebSocket (one declaration per key
    below)."""

    SECTION = "live"

    enabled: bool = setting(False, doc="serve it; --live [HOST:]PORT turns it on there")
    host: str = setting(
        "127.0.0.1",
        allowed="an address of this host, e.g. '127.0.0.1'",
        doc="listen address: this host only; any other is logged as a warning (no authentication)",
    )
    port: int = setting(
        8765,
        lo=0,
        hi=65535,
        allowed="a TCP port 1..65535 (0: any free port)",
        doc="TCP port (0 = any free port, logged at start); Foxglove: ws://HOST:PORT",
    )
    max_rate_hz: float = setting(
        0.0,
        lo=0,
        unit="Hz",
        allowed="0 (every step) or a rate in Hz > 0",
        doc="at most this many /tank/step messages per second to the clients; 0 = every "
        "step (events are never thinned)",
    )
    allow_commands: bool = setting(
        False, doc="let clients change the set point through the /tank/setpoint service"
    )
    backlog: int = setting(
        1024,
        lo=1,
        allowed="a number of messages >= 1",
        doc="messages queued per client; a slow client loses its oldest beyond this",
    )
    max_clients: int = setting(
        8,
        lo=1,
        hi=256,
        allowed="a number of clients in 1..256",
        doc="clients connected at once; one more is answered 503 and closed",
    )
    header_timeout_s: float = setting(
        5.0,
        lo=0,
        lo_open=True,
        hi=300,
        unit="s",
        doc="a client's WebSocket handshake must be complete this long after it connects, else "
        "408 and the connection closed",
    )

    def validate(self) -> None:
        """An empty address is no address."""
        check(bool(self.host), "live.host", self.host, "an address of this host, e.g. '127.0.0.1'")


def apply_live_flag(table: dict[str, Any], value: str | None) -> None:
    """``--live [HOST:]PORT``: turn the live view on in ``table`` (the ``[live]`` table) at
    that address (:func:`daemon.config.apply_listen_flag`)."""
    apply_listen_flag(table, "--live", value, LiveSettings.port)


class Bucket(Protocol):
    """A token bucket (:class:`daemon.service.control_socket.TokenBucket`): ``take()`` is 0.0
    when granted, else the seconds until a token is due."""

    def take(self) -> float: ...


@dataclass(frozen=True)
class CallLimits:
    """The control socket's request rate limits, applied to the set point calls: a bucket per
    client (made by ``per_client``) and the bucket shared with the control socket's
    connections (``total``); ``rate_hz`` and ``total_hz`` for the message."""

    per_client: Callable[[], Bucket]
    total: Bucket
    rate_hz: float
    total_hz: float


class SetpointRefused(Exception):
    """A set point call not carried out: the client gets a call failure
    ``SetpointRefused: <reason>``."""


class Decimator:
    """Keeps at most ``rate_hz`` of a stream of time stamps (ns) per second, on a fixed grid.

    A stamp passes when it reaches the next grid point; the grid then advances by one
    interval, so the kept stamps average exactly the rate. A stamp a whole interval past
    the grid point (after a pause) restarts the grid at itself, so a burst never follows.
    """

    def __init__(self, rate_hz: float) -> None:
        self.interval_ns = round(1e9 / rate_hz) if rate_hz > 0 else 0
        self._next_ns = 0
        self.dropped = 0

    def keep(self, ns: int) -> bool:
        """True when the message stamped ``ns`` is to be sent."""
        iv = self.interval_ns
        if not iv:
            return True
        if ns < self._next_ns:
            self.dropped += 1
            return False
        self._next_ns = (ns if ns - self._next_ns >= iv else self._next_ns) + iv
        return True


class LiveServer:
    """A Foxglove WebSocket server with the log's channels and the set point service.

    ``handle`` is the control socket's request handler (one JSON request line in, the reply
    out), run on the service's event loop ``aio``.
    """

    def __init__(
        self,
        settings: LiveSettings,
        handle: Callable[[bytes], Coroutine[Any, Any, dict[str, Any]]],
        aio: asyncio.AbstractEventLoop,
        limits: CallLimits,
    ) -> None:
        self.settings = settings
        self._handle = handle
        self._aio = aio
        self._limits = limits
        #: the buckets of the clients that called lately (the oldest forgotten first)
        self._buckets: OrderedDict[int, Bucket] = OrderedDict()
        self._gate: Gate | None = None
        self._decimator = Decimator(settings.max_rate_hz)
        self._server: Any = None
        self._ctx: Any = None
        self._step: Any = None
        self._event: Any = None
        self.host = settings.host
        self.port = settings.port
        self.sent = {STEP_TOPIC: 0, EVENT_TOPIC: 0}
        self.failures = 0
        self._pending: set[concurrent.futures.Future[dict[str, Any]]] = set()

    @property
    def url(self) -> str:
        """The address to give Foxglove (``ws://HOST:PORT``)."""
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"ws://{host}:{self.port}"

    @property
    def downsampled(self) -> int:
        """``/tank/step`` messages left out by ``max_rate_hz``."""
        return self._decimator.dropped

    def start(self) -> None:
        """Listen; raises :class:`ConfigError` when the address cannot be bound."""
        import foxglove
        from foxglove.websocket import Capability

        # its warnings (a client's outbox full) join the daemon's log
        foxglove.set_log_level("WARNING")
        # a context of its own: these channels go to this server only (and close when it is
        # dropped)
        self._ctx = ctx = foxglove.Context()
        self._channels(ctx)
        s = self.settings
        try:
            # the clients' address is the gate's; the SDK serves a loopback port behind it
            self._gate = Gate(s.host, s.port, s.max_clients, s.header_timeout_s)
            self._server = foxglove.start_server(
                name="tankd",
                host="127.0.0.1",
                port=0,
                context=ctx,
                capabilities=[Capability.Services],
                supported_encodings=["json"],
                services=[self._setpoint_service()],
                message_backlog_size=s.backlog,
            )
        except (OSError, RuntimeError) as exc:
            if self._gate is not None:
                self._gate.stop()
                self._gate = None
            reason = exc.strerror if isinstance(exc, OSError) else None
            reason = reason or str(exc).split("FoxgloveError: ", 1)[-1]
            raise listen_error("live", s.host, s.port, reason, " or --live HOST:PORT") from None
        listener = listening_socket(self._server.port)
        if listener is None:
            log.warning(
                "live view: the SDK's loopback port %d was not found among this process's "
                "sockets; it is reachable directly, outside live.max_clients",
                self._server.port,
            )
        guard = InnerGuard(listener) if listener is not None else None
        self._gate.start(self._server.port, guard, self._aio)
        self.port = self._gate.port

    def _channels(self, ctx: Any) -> None:
        """The step and event channels, with the log's JSON schemas."""
        import foxglove

        self._step = foxglove.Channel(
            STEP_TOPIC,
            message_encoding="json",
            context=ctx,
            schema=foxglove.Schema(
                name=STEP_SCHEMA_NAME, encoding="jsonschema", data=STEP_SCHEMA_JSON
            ),
        )
        self._event = foxglove.Channel(
            EVENT_TOPIC,
            message_encoding="json",
            context=ctx,
            schema=foxglove.Schema(
                name=EVENT_SCHEMA_NAME, encoding="jsonschema", data=EVENT_SCHEMA_JSON
            ),
        )

    def _setpoint_service(self) -> Any:
        """The ``/tank/setpoint`` service (:meth:`_call`)."""
        import foxglove

        request = foxglove.MessageSchema(
            encoding="json",
            schema=foxglove.Schema(
                name="tankd.SetpointRequest",
                encoding="jsonschema",
                data=encode_json(SETPOINT_REQUEST_SCHEMA),
            ),
        )
        return foxglove.Service(
            SETPOINT_SERVICE,
            schema=foxglove.ServiceSchema("tankd.Setpoint", request=request),
            handler=self._call,
        )

    def publish(self, topic: str, data: bytes, ns: int, payload: Any) -> None:
        """Recorder tap: send one encoded log message (on the recorder's thread; never raises,
        never waits)."""
        try:
            if topic == STEP_TOPIC:
                if not self._decimator.keep(ns):
                    return
                self._step.log(data, log_time=ns)
            else:
                self._event.log(data, log_time=ns)
            self.sent[topic] += 1
        except Exception:
            self.failures += 1
            if self.failures == 1:
                log.exception(
                    "live view: a message could not be sent (further failures are only counted)"
                )

    def _call(self, request: Any) -> bytes:
        """``/tank/setpoint`` (on an SDK thread): the control socket's set point request, or a
        refusal."""
        if not self.settings.allow_commands:
            raise SetpointRefused(
                "set point changes from the live view are off: set [live] allow_commands = true "
                "in the configuration to allow them"
            )
        try:
            body = json.loads(request.payload)
        except (json.JSONDecodeError, UnicodeDecodeError):
            raise SetpointRefused('the request is not JSON; send {"spec": "H3=0.20"}') from None
        spec = body.get("spec") if isinstance(body, dict) else None
        line = encode_json({"cmd": "setpoint", "spec": spec})
        try:
            pending: concurrent.futures.Future[dict[str, Any]] = asyncio.run_coroutine_threadsafe(
                self._limited(int(request.client_id), line), self._aio
            )
        except RuntimeError:  # the event loop closed: the run is ending
            raise SetpointRefused("the daemon is stopping") from None
        self._pending.add(pending)
        try:
            reply = pending.result(_CALL_TIMEOUT_S)
        except TimeoutError:
            raise SetpointRefused(
                f"the set point was not applied within {_CALL_TIMEOUT_S:.0f} s"
            ) from None
        except concurrent.futures.CancelledError:  # stop() while the call waited
            raise SetpointRefused("the daemon is stopping") from None
        finally:
            self._pending.discard(pending)
        if not reply.get("ok"):
            raise SetpointRefused(str(reply.get("error")))
        return encode_json(reply)

    async def _limited(self, client: int, line: bytes) -> dict[str, Any]:
        """The request, unless the client or all clients together are over the control
        socket's rate (on the event loop, where the control socket takes its tokens)."""
        lim = self._limits
        bucket = self._buckets.pop(client, None) or lim.per_client()
        self._buckets[client] = bucket
        while len(self._buckets) > 4 * self.settings.max_clients:
            self._buckets.popitem(last=False)
        wait = bucket.take() or lim.total.take()
        if wait:
            return {
                "ok": False,
                "code": "rate_limited",
                "error": f"rate_limited: more than {lim.rate_hz:g} requests/s from this client "
                f"or {lim.total_hz:g}/s in all (service.request_rate_hz, "
                f"service.total_request_rate_hz); retry in {math.ceil(wait * 1e4) / 1e4:g} s",
            }
        return await self._handle(line)

    @property
    def gate(self) -> Gate | None:
        """The clients' front door while serving (its clients and refusals)."""
        return self._gate

    def stop(self) -> None:
        """Close the server and its connections; a set point call still waiting is refused.

        The clients get what the server still had for them: :meth:`wait_closed` lets the
        gate relay it."""
        for pending in list(self._pending):
            pending.cancel()
        if self._server is not None:
            self._server.stop()
            self._server = None
        if self._gate is not None:
            self._gate.stop()

    async def wait_closed(self, timeout: float = 2.0) -> None:
        """After :meth:`stop`: the clients' connections closed (at most ``timeout`` s)."""
        if self._gate is not None:
            await self._gate.wait_closed(timeout)
            self._gate = None
