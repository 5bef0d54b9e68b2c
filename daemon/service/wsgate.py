"""The live view's front door: a TCP gate on the service's event loop before the Foxglove
WebSocket server.

The Foxglove SDK's server takes every client that connects and has no limit of its own. So
the live view's address is served here: a connection beyond ``live.max_clients`` is
answered ``503`` naming the key and closed; one whose WebSocket handshake (the HTTP
upgrade request) is not complete within ``live.header_timeout_s`` is answered ``408`` and
closed; any other is relayed, handshake and then frames both ways, to the SDK's server on
a loopback port of its own, which only the gate's sockets can reach
(:mod:`daemon.service.inner_port`). No thread per client: each relay is two coroutines, and
back-pressure passes through (a client that stops reading stops the relay's reads from
the SDK, whose bounded per-client backlog then drops that client's oldest messages).
"""

from __future__ import annotations

import asyncio
import contextlib
import socket
from typing import Any

from daemon.service.httpd import MAX_HEADER_BYTES, bind
from daemon.service.inner_port import InnerGuard

__all__ = ["Gate", "RELAY_BUFFER_BYTES", "CLIENT_SNDBUF_BYTES", "HELD_BYTES"]

#: the relay's read size, its write buffers' high mark and its loopback socket's receive
#: buffer (bytes)
RELAY_BUFFER_BYTES = 65536
#: the send buffer of a client's socket (bytes; fixed, not grown by the kernel): ample for the
#: live view's stream, and small, so that a stalled client still loses its oldest messages
#: in the SDK's backlog rather than queueing seconds of them here
CLIENT_SNDBUF_BYTES = 262144
#: the most a relay holds towards a client that does not read: the kernel doubles each
#: buffer it is given (the client's send buffer, the loopback receive buffer), plus a read
#: and the write buffer
HELD_BYTES = 2 * CLIENT_SNDBUF_BYTES + 2 * RELAY_BUFFER_BYTES + 2 * RELAY_BUFFER_BYTES


class Gate:
    """Accepts the live view's clients on ``host``:``port`` within the limits and relays them
    to the SDK's server at ``127.0.0.1:inner_port`` (:meth:`start` once that port is known)."""

    def __init__(self, host: str, port: int, max_clients: int, header_timeout_s: float) -> None:
        self.max_clients = max_clients
        self.header_timeout_s = header_timeout_s
        self.sock = bind(host, port)
        self.port: int = self.sock.getsockname()[1]
        self.inner_port = 0
        self._guard: InnerGuard | None = None
        self._server: asyncio.AbstractServer | None = None
        self._starting: asyncio.Task[Any] | None = None
        self._clients: set[asyncio.StreamWriter] = set()
        self._relays: set[asyncio.Future[Any]] = set()
        self._handlers: set[asyncio.Task[Any]] = set()
        #: connections refused: beyond the cap, handshake not complete in time
        self.refused = {"max_clients": 0, "header_timeout": 0}

    def start(
        self, inner_port: int, guard: InnerGuard | None, aio: asyncio.AbstractEventLoop
    ) -> None:
        """Serve on the bound socket (clients queue in its backlog until the loop takes them);
        ``guard``, if given, is the inner port's filter, whose sockets the relays use."""
        self.inner_port = inner_port
        self._guard = guard

        async def serve() -> None:
            self._server = await asyncio.start_server(
                self._client, sock=self.sock, limit=MAX_HEADER_BYTES
            )

        self._starting = aio.create_task(serve())

    def stop(self) -> None:
        """Take no more clients; the relays end as the SDK's server closes their connections
        (:meth:`wait_closed`), after what it still had to send."""
        if self._starting is not None and not self._starting.done():
            self._starting.cancel()
        if self._server is not None:
            self._server.close()
            self._server = None
        else:
            self.sock.close()

    async def wait_closed(self, timeout: float) -> None:
        """Wait up to ``timeout`` s for the relays to end, then close those left."""
        if self._handlers:
            await asyncio.wait(list(self._handlers), timeout=timeout)
        for task in list(self._relays):
            task.cancel()
        for writer in list(self._clients):
            writer.close()
        if self._guard is not None:
            self._guard.close()
            self._guard = None

    async def _client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        assert task is not None
        self._handlers.add(task)
        try:
            await self._serve(reader, writer)
        finally:
            self._handlers.discard(task)

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        if len(self._clients) >= self.max_clients:
            self.refused["max_clients"] += 1
            await _refuse(
                writer,
                "503 Service Unavailable",
                f"the live view has {self.max_clients} clients, its limit (live.max_clients); "
                "retry later or raise live.max_clients\n",
            )
            return
        self._clients.add(writer)
        try:
            try:
                async with asyncio.timeout(self.header_timeout_s):
                    head = await reader.readuntil(b"\r\n\r\n")
            except TimeoutError:
                self.refused["header_timeout"] += 1
                await _refuse(
                    writer,
                    "408 Request Timeout",
                    f"the WebSocket handshake was not complete within {self.header_timeout_s:g} s "
                    "(live.header_timeout_s)\n",
                )
                return
            except asyncio.LimitOverrunError:
                await _refuse(
                    writer,
                    "431 Request Header Fields Too Large",
                    f"handshake longer than {MAX_HEADER_BYTES} bytes\n",
                )
                return
            client_sock = writer.get_extra_info("socket")
            if client_sock is not None:
                client_sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, CLIENT_SNDBUF_BYTES)
            await self._relay(head, reader, writer)
        except (ConnectionError, asyncio.IncompleteReadError, asyncio.CancelledError):
            pass
        finally:
            self._clients.discard(writer)
            writer.close()

    async def _relay(
        self, head: bytes, reader: asyncio.StreamReader, writer: asyncio.StreamWriter
    ) -> None:
        """Relay the client to the SDK's server until either side closes."""
        guard = self._guard
        sock = guard.socket() if guard else socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        port = sock.getsockname()[1]
        try:
            await self._connect_inner(sock, head, reader, writer)
        finally:
            if guard is not None and self._guard is guard:
                guard.release(port)

    async def _connect_inner(
        self,
        sock: socket.socket,
        head: bytes,
        reader: asyncio.StreamReader,
        writer: asyncio.StreamWriter,
    ) -> None:
        """Connect ``sock`` to the SDK's server and relay until either side closes (the
        connection's transport owns ``sock`` from then on)."""
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RELAY_BUFFER_BYTES)
            sock.setblocking(False)
            await asyncio.get_running_loop().sock_connect(sock, ("127.0.0.1", self.inner_port))
            inner_r, inner_w = await asyncio.open_connection(sock=sock, limit=RELAY_BUFFER_BYTES)
        except OSError:
            sock.close()
            await _refuse(writer, "502 Bad Gateway", "the live view is not serving\n")
            return
        except BaseException:
            sock.close()
            raise
        for w in (inner_w, writer):
            w.transport.set_write_buffer_limits(high=RELAY_BUFFER_BYTES)
        inner_w.write(head)
        pumps = [
            asyncio.ensure_future(_pump(reader, inner_w)),
            asyncio.ensure_future(_pump(inner_r, writer)),
        ]
        self._relays.update(pumps)
        try:
            await asyncio.wait(pumps, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for task in pumps:
                task.cancel()
                self._relays.discard(task)
            await asyncio.gather(*pumps, return_exceptions=True)
            inner_w.close()


async def _pump(src: asyncio.StreamReader, dst: asyncio.StreamWriter) -> None:
    """Copy ``src`` to ``dst`` until the end of ``src`` or an error on either."""
    with contextlib.suppress(ConnectionError, asyncio.IncompleteReadError):
        while data := await src.read(RELAY_BUFFER_BYTES):
            dst.write(data)
            await dst.drain()


async def _refuse(writer: asyncio.StreamWriter, status: str, text: str) -> None:
    """Answer ``status`` with ``text`` and close the connection."""
    body = text.encode()
    head = (
        f"HTTP/1.1 {status}\r\nContent-Type: text/plain; charset=utf-8\r\n"
        f"Content-Length: {len(body)}\r\nConnection: close\r\n\r\n"
    )
    with contextlib.suppress(ConnectionError):
        writer.write(head.encode() + body)
        await writer.drain()
    writer.close()
