"""A bounded HTTP/1.1 server on the service's asyncio event loop, for a WSGI application
(the metrics endpoint: prometheus_client's own ``make_wsgi_app``).

No thread per connection, and no client holds anything for long: at most
``max_connections`` connections at once (one more is answered ``503`` and closed), a request
whose line and headers are not complete ``header_timeout_s`` after its first byte (or after
the connection opened) is answered ``408`` and closed, as is a keep-alive connection idle
for ``idle_timeout_s``; headers longer than :data:`MAX_HEADER_BYTES` are answered ``431``.
The application is called on the event loop for each complete request: it must be quick
(a scrape renders from the loop's published snapshot).
"""

from __future__ import annotations

import asyncio
import contextlib
import io
import logging
import socket
import sys
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any
from urllib.parse import unquote

__all__ = ["Limits", "HttpServer", "MAX_HEADER_BYTES", "bind"]

log = logging.getLogger("tankd")

#: the longest request line and headers together (bytes)
MAX_HEADER_BYTES = 16384
#: the request bodies the endpoint accepts (it has no use for any)
_MAX_BODY_BYTES = 0

WsgiApp = Callable[[dict[str, Any], Callable[..., Any]], Iterable[bytes]]


@dataclass(frozen=True)
class Limits:
    """The server's bounds, with the keys that set them (named in the refusals)."""

    max_connections: int
    header_timeout_s: float
    idle_timeout_s: float
    table: str = "metrics"


def bind(host: str, port: int, backlog: int = 128) -> socket.socket:
    """A listening TCP socket on ``host``:``port`` (IPv4 or IPv6 as the address is); raises
    :class:`OSError`."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    infos = socket.getaddrinfo(host, port, family, socket.SOCK_STREAM, 0, socket.AI_PASSIVE)
    sock = socket.socket(infos[0][0], socket.SOCK_STREAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(infos[0][4])
        sock.listen(backlog)
        sock.setblocking(False)
    except OSError:
        sock.close()
        raise
    return sock


class _Refused(Exception):
    """A request answered with an error status and the connection closed."""

    def __init__(self, status: str, text: str) -> None:
        super().__init__(text)
        self.status = status
        self.text = text


class HttpServer:
    """Serves ``app`` on a socket of :func:`bind`, within ``limits``, on event loop ``aio``."""

    def __init__(self, app: WsgiApp, limits: Limits) -> None:
        self.app = app
        self.limits = limits
        self._server: asyncio.AbstractServer | None = None
        self._starting: asyncio.Task[Any] | None = None
        self._sock: socket.socket | None = None
        self._writers: set[asyncio.StreamWriter] = set()
        #: connections refused at the cap, requests refused for their headers or timeouts
        self.refused = {"connections": 0, "header_timeout": 0, "idle_timeout": 0, "too_large": 0}

    def start(self, sock: socket.socket, aio: asyncio.AbstractEventLoop) -> None:
        """Serve on ``sock`` (already listening: clients queue in its backlog until the event
        loop takes them)."""

        async def serve() -> None:
            self._server = await asyncio.start_server(
                self._connection, sock=sock, limit=MAX_HEADER_BYTES
            )

        self._sock = sock
        self._starting = aio.create_task(serve())

    def stop(self) -> None:
        """Close the listening socket and every connection."""
        if self._starting is not None and not self._starting.done():
            self._starting.cancel()
        if self._server is not None:
            self._server.close()
            self._server = None
        elif self._sock is not None:  # stopped before it served
            self._sock.close()
        self._sock = None
        for writer in list(self._writers):
            writer.close()

    async def _connection(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        lim = self.limits
        if len(self._writers) >= lim.max_connections:
            self.refused["connections"] += 1
            text = (
                f"more than {lim.max_connections} connections at once "
                f"({lim.table}.max_connections); retry later\n"
            )
            with contextlib.suppress(ConnectionError):
                await self._send(writer, "503 Service Unavailable", [("Retry-After", "1")], text)
            writer.close()
            return
        self._writers.add(writer)
        try:
            await self._requests(reader, writer)
        except _Refused as exc:
            with contextlib.suppress(ConnectionError):
                await self._send(writer, exc.status, [], exc.text)
        except (ConnectionError, asyncio.IncompleteReadError):
            pass
        except asyncio.CancelledError:  # the server stops with this client connected
            pass
        finally:
            self._writers.discard(writer)
            writer.close()

    async def _requests(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        """Answer requests on one connection until it closes, asks to, or times out."""
        first = True
        while True:
            head = await self._head(reader, first)
            if head is None:
                return
            first = False
            status, headers, body, keep = self._respond(head, writer)
            await self._send(writer, status, headers, body, keep=keep)
            if not keep:
                return

    async def _head(self, reader: asyncio.StreamReader, first: bool) -> bytes | None:
        """The next request's line and headers; None when the client closed between requests.

        The first request of a connection has ``header_timeout_s`` from the connection's
        start; a later one ``idle_timeout_s`` for its first byte, then ``header_timeout_s``.
        """
        lim = self.limits
        aio = asyncio.get_running_loop()
        start = b""
        if not first:
            try:
                async with asyncio.timeout(lim.idle_timeout_s):
                    start = await reader.read(1)
            except TimeoutError:
                self.refused["idle_timeout"] += 1
                return None  # an idle keep-alive connection: closed without a word
            if not start:
                return None
        try:
            async with asyncio.timeout_at(aio.time() + lim.header_timeout_s):
                rest = await reader.readuntil(b"\r\n\r\n")
        except TimeoutError:
            self.refused["header_timeout"] += 1
            raise _Refused(
                "408 Request Timeout",
                f"the request's headers were not complete within {lim.header_timeout_s:g} s "
                f"({lim.table}.header_timeout_s)\n",
            ) from None
        except asyncio.LimitOverrunError:
            self.refused["too_large"] += 1
            raise _Refused(
                "431 Request Header Fields Too Large",
                f"request line and headers longer than {MAX_HEADER_BYTES} bytes\n",
            ) from None
        except asyncio.IncompleteReadError as exc:
            if first and not exc.partial:
                return None  # connected and closed without a request
            raise
        return start + rest

    def _respond(
        self, head: bytes, writer: asyncio.StreamWriter
    ) -> tuple[str, list[tuple[str, str]], bytes, bool]:
        """Status, headers, body and keep-alive of one request (the application's answer)."""
        lines = head.decode("latin-1").split("\r\n")
        parts = lines[0].split(" ")
        if len(parts) != 3 or not parts[2].startswith("HTTP/1."):
            raise _Refused("400 Bad Request", "not an HTTP/1.x request line\n")
        method, target, version = parts
        fields: dict[str, str] = {}
        for line in lines[1:]:
            name, sep, value = line.partition(":")
            if sep:
                fields[name.strip().lower()] = value.strip()
        length = fields.get("content-length", "0")
        if fields.get("transfer-encoding") or not length.isdigit() or int(length) > _MAX_BODY_BYTES:
            raise _Refused("413 Content Too Large", "this endpoint takes no request body\n")
        conn = fields.get("connection", "").lower()
        keep = conn != "close" if version == "HTTP/1.1" else conn == "keep-alive"
        status, headers, body = self._call(method, target, fields, writer)
        return status, headers, body, keep

    def _call(
        self, method: str, target: str, fields: dict[str, str], writer: asyncio.StreamWriter
    ) -> tuple[str, list[tuple[str, str]], bytes]:
        """The WSGI application's status, headers and body for one request."""
        path, _, query = target.partition("?")
        peer = writer.get_extra_info("peername") or ("", 0)
        sockname = writer.get_extra_info("sockname") or ("", 0)
        environ: dict[str, Any] = {
            "REQUEST_METHOD": method,
            "PATH_INFO": unquote(path),
            "QUERY_STRING": query,
            "SERVER_NAME": str(sockname[0]),
            "SERVER_PORT": str(sockname[1]),
            "REMOTE_ADDR": str(peer[0]),
            "SERVER_PROTOCOL": "HTTP/1.1",
            "wsgi.version": (1, 0),
            "wsgi.url_scheme": "http",
            "wsgi.input": io.BytesIO(),
            "wsgi.errors": sys.stderr,
            "wsgi.multithread": False,
            "wsgi.multiprocess": False,
            "wsgi.run_once": False,
        }
        for name, value in fields.items():
            environ["HTTP_" + name.upper().replace("-", "_")] = value
        answer: list[Any] = []

        def start_response(status: str, headers: list[tuple[str, str]], *_: Any) -> None:
            answer[:] = [status, headers]

        body = b"".join(self.app(environ, start_response))
        status, headers = answer
        return status, list(headers), body

    @staticmethod
    async def _send(
        writer: asyncio.StreamWriter,
        status: str,
        headers: list[tuple[str, str]],
        body: bytes | str,
        keep: bool = False,
    ) -> None:
        """One response, with its length, and whether the connection stays open."""
        data = body.encode() if isinstance(body, str) else body
        if not any(k.lower() == "content-type" for k, _ in headers) and data:
            headers = [*headers, ("Content-Type", "text/plain; charset=utf-8")]
        lines = [f"HTTP/1.1 {status}", *(f"{k}: {v}" for k, v in headers)]
        lines += [
            f"Content-Length: {len(data)}",
            f"Connection: {'keep-alive' if keep else 'close'}",
        ]
        writer.write(("\r\n".join(lines) + "\r\n\r\n").encode("latin-1") + data)
        await writer.drain()
