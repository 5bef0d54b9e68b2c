"""Bounded servers of a running ``tankd run`` child process, abused from real sockets and
child processes: a slow-loris crowd on ``/metrics`` (closed at the header timeout, no thread
more in the daemon), connections and live-view clients beyond their caps (refused with the
key named), clients killed in the middle of a request, and the live view's set point
calls under the control socket's rate limit.

Nothing here waits on the clock: each step waits for what the daemon sends (a reply, a
refusal, the connection's end); the timeouts only stop a hang.
"""

from __future__ import annotations

import asyncio
import os
import signal
import socket
import subprocess
import sys
import textwrap
import urllib.error
import urllib.request
from pathlib import Path

import pytest
import websockets
from foxglove_client import SUBPROTOCOLS, FoxgloveClient
from hil import Daemon
from proc_tables import listening_ports
from test_live import free_port, scrape

from daemon.service.client import request


def threads(pid: int) -> int:
    """The threads of process ``pid`` now (its /proc tasks)."""
    return len(os.listdir(f"/proc/{pid}/task"))


def read_all(sock: socket.socket) -> bytes:
    """Everything the peer sends until it closes the connection."""
    out = b""
    while chunk := sock.recv(65536):
        out += chunk
    return out


@pytest.mark.slow
def test_a_slow_loris_crowd_is_closed_at_the_header_timeout_without_a_thread_each(
    tmp_path: Path,
) -> None:
    port = free_port()
    cfg = (
        f"[metrics]\nenabled = true\nport = {port}\nmax_connections = 200\nheader_timeout_s = 2.0\n"
    )
    with Daemon(tmp_path, "--duration", "0", config=cfg) as d:
        assert d.proc is not None
        scrape(port)
        before = threads(d.proc.pid)
        crowd = []
        for _ in range(100):  # a request line, headers never finished
            s = socket.create_connection(("127.0.0.1", port), timeout=60)
            s.sendall(b"GET /metrics HTTP/1.1\r\nHost: tankd\r\n")
            crowd.append(s)
        metrics = scrape(port)  # served meanwhile
        during = threads(d.proc.pid)
        answers = [read_all(s) for s in crowd]  # each closed by the daemon
        for s in crowd:
            s.close()
        after = threads(d.proc.pid)
        counted = scrape(port)[
            "tankd_refused_total", (("reason", "header_timeout"), ("server", "metrics"))
        ]
        code, _, err = d.stop()
    assert code == 0, err
    assert metrics["tankd_steps_total", ()] > 0
    # the old server had a thread per connection: 100 more
    assert during <= before + 2 and after <= before + 2, (before, during, after)
    for answer in answers:
        assert answer.startswith(b"HTTP/1.1 408 "), answer[:80]
        assert b"metrics.header_timeout_s" in answer
    assert counted == len(answers) == 100


@pytest.mark.slow
def test_metrics_connections_beyond_the_cap_are_refused_naming_the_key(tmp_path: Path) -> None:
    port = free_port()
    cfg = (
        f"[metrics]\nenabled = true\nport = {port}\nmax_connections = 4\nheader_timeout_s = 120.0\n"
    )
    with Daemon(tmp_path, "--duration", "0", config=cfg) as d:
        held = [socket.create_connection(("127.0.0.1", port), timeout=60) for _ in range(4)]
        with pytest.raises(urllib.error.HTTPError) as refused:
            urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=30)
        body = refused.value.read().decode()
        for s in held:
            s.close()
        deadline_tries = 600  # the daemon sees the four close in its own time
        for _ in range(deadline_tries):
            try:
                metrics = scrape(port)
                break
            except urllib.error.HTTPError as exc:
                assert exc.code == 503
        else:
            raise AssertionError("no scrape was served after the held connections closed")
        code, _, err = d.stop()
    assert code == 0, err
    assert refused.value.code == 503 and "metrics.max_connections" in body
    assert metrics["tankd_steps_total", ()] > 0
    assert metrics["tankd_refused_total", (("reason", "connections"), ("server", "metrics"))] >= 1


#: a client that connects to the three servers, sends the first half of a request to each,
#: says so, and waits to be killed
HALF_REQUESTS = textwrap.dedent(
    """
    import socket, sys, time
    sock_path, mport, lport = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
    unix = socket.socket(socket.AF_UNIX)
    unix.connect(sock_path)
    unix.sendall(b'{"cmd": "setpoint", "spec": "H3=0.')
    m = socket.create_connection(("127.0.0.1", mport))
    m.sendall(b"GET /metrics HTTP/1.1\\r\\nHost: t")
    live = socket.create_connection(("127.0.0.1", lport))
    live.sendall(b"GET / HTTP/1.1\\r\\nUpgrade: websocket\\r\\n")
    print("sent", flush=True)
    time.sleep(600)
    """
)


@pytest.mark.slow
def test_a_client_killed_mid_request_costs_the_run_nothing(tmp_path: Path) -> None:
    mport, lport = free_port(), free_port()
    cfg = (
        f"[metrics]\nenabled = true\nport = {mport}\n"
        f"[live]\nenabled = true\nport = {lport}\nmax_clients = 1\n"
    )
    with Daemon(tmp_path, "--duration", "0", config=cfg) as d:
        k0 = d.status()["k"]
        for _ in range(3):  # again and again: nothing accumulates
            child = subprocess.Popen(
                [sys.executable, "-c", HALF_REQUESTS, str(d.sock), str(mport), str(lport)],
                stdout=subprocess.PIPE,
                text=True,
            )
            assert child.stdout is not None and child.stdout.readline().strip() == "sent"
            child.send_signal(signal.SIGKILL)
            child.wait()
        d.wait_k(k0 + 50)
        metrics = scrape(mport)

        async def live_client() -> int:  # the one live-view slot is free again
            for _ in range(600):
                try:
                    client = await FoxgloveClient.connect(f"ws://127.0.0.1:{lport}")
                except websockets.InvalidStatus as exc:
                    assert exc.response.status_code == 503
                    continue
                await client.close()
                return len(client.channels)
            raise AssertionError("the killed client's live-view slot was never given back")

        channels = asyncio.run(live_client())
        status = d.status()
        code, out, err = d.stop()
    assert code == 0, err
    assert "dropped records 0" in out
    assert status["setpoint"] != "H3=0." and metrics["tankd_steps_total", ()] > 0
    assert channels == 2


@pytest.mark.slow
def test_live_view_clients_beyond_the_cap_are_refused_naming_the_key(tmp_path: Path) -> None:
    port, mport = free_port(), free_port()
    cfg = (
        f"[live]\nenabled = true\nport = {port}\nmax_clients = 3\n"
        f"[metrics]\nenabled = true\nport = {mport}\n"
    )
    counted: dict[tuple[str, tuple[tuple[str, str], ...]], float] = {}
    with Daemon(tmp_path, "--duration", "0", config=cfg) as d:

        async def crowd() -> tuple[list[int], list[bytes], int]:
            clients = [await FoxgloveClient.connect(f"ws://127.0.0.1:{port}") for _ in range(3)]
            codes, bodies = [], []
            for _ in range(20):  # many more at once: each refused
                try:
                    extra = await websockets.connect(
                        f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS, open_timeout=30
                    )
                except websockets.InvalidStatus as exc:
                    codes.append(exc.response.status_code)
                    bodies.append(exc.response.body or b"")
                else:
                    await extra.close()
                    codes.append(101)
            await clients[0].subscribe("/tank/step")
            assert await clients[0].receive(30)  # the clients in are served meanwhile
            counted.update(scrape(mport))
            for c in clients:
                await c.close()
            return codes, bodies, len(clients[0].messages)

        codes, bodies, received = asyncio.run(crowd())
        code, _, err = d.stop()
    assert code == 0, err
    assert codes == [503] * 20 and received >= 1
    assert all(b"live.max_clients" in b for b in bodies)
    assert counted["tankd_refused_total", (("reason", "max_clients"), ("server", "live"))] == 20


@pytest.mark.slow
def test_live_view_set_points_are_under_the_control_sockets_rate_limit(tmp_path: Path) -> None:
    port = free_port()
    # one request per 1000 s per connection: the second call in a row is over the rate
    cfg = (
        f"[live]\nenabled = true\nport = {port}\nallow_commands = true\n"
        "[service]\nrequest_rate_hz = 0.001\nrequest_burst = 1\n"
    )
    with Daemon(tmp_path, "--duration", "0", config=cfg) as d:

        async def calls() -> tuple[dict[str, object], ...]:
            a = await FoxgloveClient.connect(f"ws://127.0.0.1:{port}")
            b = await FoxgloveClient.connect(f"ws://127.0.0.1:{port}")
            first = await a.call("/tank/setpoint", {"spec": "H3=0.20"}, call_id=1)
            second = await a.call("/tank/setpoint", {"spec": "H3=0.19"}, call_id=2)
            other = await b.call("/tank/setpoint", {"spec": "H3=0.18"}, call_id=1)
            await a.close()
            await b.close()
            return first, second, other

        first, second, other = asyncio.run(calls())
        status = d.status()
        socket_first = request(d.sock, {"cmd": "status"}, timeout=30)
        code, _, err = d.stop()
    assert code == 0, err
    assert "ok" in first and "ok" in other  # each client has a bucket of its own
    failure = str(second.get("failure"))
    assert failure.startswith("SetpointRefused: rate_limited"), second
    assert "service.request_rate_hz" in failure
    assert status["setpoint"] == "H3=0.18" and socket_first["ok"] is True


@pytest.mark.slow
def test_the_sdks_inner_port_takes_no_client_but_the_gates(tmp_path: Path) -> None:
    port = free_port()
    cfg = f"[live]\nenabled = true\nport = {port}\nmax_clients = 2\n"
    with Daemon(tmp_path, "--duration", "0", config=cfg) as d:
        assert d.proc is not None
        (inner,) = listening_ports(d.proc.pid) - {port}  # the SDK's server

        async def attempts() -> tuple[list[str], list[int], int]:
            clients = [await FoxgloveClient.connect(f"ws://127.0.0.1:{port}") for _ in range(2)]
            direct = []
            # straight to the SDK's port: the handshake never completes (a connection to this
            # host's loopback that the filter let in would complete in milliseconds)
            for _ in range(3):
                try:
                    ws = await websockets.connect(
                        f"ws://127.0.0.1:{inner}", subprotocols=SUBPROTOCOLS, open_timeout=1
                    )
                except (TimeoutError, OSError) as exc:
                    direct.append(type(exc).__name__)
                else:
                    await ws.close()
                    direct.append("connected")
            codes = []
            try:  # the cap still holds at the gate
                extra = await websockets.connect(
                    f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS, open_timeout=30
                )
            except websockets.InvalidStatus as exc:
                codes.append(exc.response.status_code)
            else:
                await extra.close()
                codes.append(101)
            await clients[1].close()  # a place freed: a new client through the gate is served
            again = await FoxgloveClient.connect(f"ws://127.0.0.1:{port}")
            await again.subscribe("/tank/step")
            await clients[0].subscribe("/tank/step")
            assert await again.receive(30) and await clients[0].receive(30)
            received = len(again.messages)
            await again.close()
            await clients[0].close()
            return direct, codes, received

        direct, codes, received = asyncio.run(attempts())
        with socket.socket() as raw:  # nor a plain TCP connection
            raw.settimeout(1)
            with pytest.raises(OSError):
                raw.connect(("127.0.0.1", inner))
        code, _, err = d.stop()
    assert code == 0, err
    assert "connected" not in direct and len(direct) == 3, direct
    assert codes == [503] and received >= 1


def test_the_inner_ports_filter_lets_in_only_the_guards_own_sockets() -> None:
    from daemon.service.inner_port import InnerGuard, listening_socket

    with socket.socket() as srv:
        srv.bind(("127.0.0.1", 0))
        srv.listen(8)
        port = srv.getsockname()[1]
        listener = listening_socket(port)
        assert listener is not None and listener.fileno() != srv.fileno()
        guard = InnerGuard(listener)
        own = guard.socket()
        own.settimeout(10)
        own.connect(("127.0.0.1", port))
        conn, _ = srv.accept()
        conn.sendall(b"both ways")
        assert own.recv(64) == b"both ways"
        with socket.socket() as squatter:  # the guard's port cannot be taken meanwhile
            squatter.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            with pytest.raises(OSError):
                squatter.bind(("127.0.0.1", own.getsockname()[1]))
        with socket.socket() as other:
            other.settimeout(2)  # the kernel answers a loopback SYN at once: 2 s is ample
            with pytest.raises(OSError):  # its SYN is dropped: no connection
                other.connect(("127.0.0.1", port))
        own_port = own.getsockname()[1]
        own.close()
        conn.close()
        guard.release(own_port)
        guard.close()
