"""The control socket protocol's client side, and the operator commands ``tankd status``,
``tankd setpoint``, ``tankd controller`` and ``tankd stop``.

Protocol: newline-delimited JSON over a Unix stream socket. A request is an object with
``cmd`` (``status``, ``setpoint``, ``controller`` or ``stop``) and its arguments
(``spec`` for ``setpoint``, ``name`` for ``controller``); the reply is one object with
``ok`` (true or false) and either the result or ``error``.

:func:`status`, :func:`setpoint`, :func:`controller` and :func:`stop` are the same requests
for programs (the HIL test fixtures use them). The module imports only the standard
library, so that the commands start fast.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import sys
import time
from pathlib import Path
from typing import Any

__all__ = [
    "MAX_REQUEST_BYTES",
    "default_socket_path",
    "ClientError",
    "RequestRefused",
    "request",
    "call",
    "status",
    "setpoint",
    "controller",
    "stop",
    "add_status_arguments",
    "status_main",
    "add_setpoint_arguments",
    "setpoint_main",
    "add_controller_arguments",
    "controller_main",
    "add_stop_arguments",
    "stop_main",
]

#: the longest request line the daemon reads; longer ones get an error reply
MAX_REQUEST_BYTES = 4096


def default_socket_path() -> Path:
    """The control socket's default path.

    ``$RUNTIME_DIRECTORY/tankd.sock`` under systemd, else ``$XDG_RUNTIME_DIR/tankd.sock``,
    else ``/tmp/tankd-<uid>.sock``.
    """
    for var in ("RUNTIME_DIRECTORY", "XDG_RUNTIME_DIR"):
        base = os.environ.get(var, "").split(":")[0]
        if base and os.path.isdir(base):
            return Path(base) / "tankd.sock"
    return Path(f"/tmp/tankd-{os.getuid()}.sock")


class ClientError(RuntimeError):
    """The daemon could not be reached or answered garbage."""


class RequestRefused(ClientError):
    """The daemon answered ``ok: false``: ``code`` is the reply's (``bad_request``,
    ``not_applied``, ``failed``, ``rate_limited``), the message its ``error``."""

    def __init__(self, cmd: str, reply: dict[str, Any]) -> None:
        super().__init__(f"{cmd}: {reply.get('error', 'unknown error')}")
        self.code = str(reply.get("code", ""))
        self.reply = reply


def request(path: Path, message: dict[str, Any], timeout: float = 30.0) -> dict[str, Any]:
    """Send one request to the daemon at socket ``path`` and return its reply."""
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as sock:
            sock.settimeout(timeout)
            sock.connect(str(path))
            sock.sendall(json.dumps(message).encode() + b"\n")
            buf = b""
            while not buf.endswith(b"\n"):
                chunk = sock.recv(65536)
                if not chunk:
                    break
                buf += chunk
    except FileNotFoundError:
        raise ClientError(
            f"no tankd is running at {path} (no such socket); start one with 'tankd run' "
            "or give its socket with --socket"
        ) from None
    except ConnectionRefusedError:
        raise ClientError(f"no tankd is listening on {path} (a stale socket?)") from None
    except OSError as exc:
        raise ClientError(f"cannot talk to tankd at {path}: {exc}") from None
    try:
        reply = json.loads(buf)
    except json.JSONDecodeError:
        raise ClientError(
            f"tankd at {path} answered something that is not JSON: {buf[:200]!r}"
        ) from None
    if not isinstance(reply, dict):
        raise ClientError(f"tankd at {path} answered {reply!r}, not a JSON object")
    return reply


def _add_common(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--socket",
        type=Path,
        default=None,
        help=f"the daemon's control socket (default {default_socket_path()})",
    )
    parser.add_argument("--json", action="store_true", help="print the raw JSON reply")


#: how often a request the daemon rate-limited is sent again (after the wait it names)
RATE_LIMIT_RETRIES = 20


def call(path: Path, message: dict[str, Any], timeout: float = 30.0) -> dict[str, Any]:
    """:func:`request`, sent again after the wait the daemon names while it rate-limits
    (up to :data:`RATE_LIMIT_RETRIES` times); the last reply, whatever its ``ok``."""
    reply = request(path, message, timeout)
    for _ in range(RATE_LIMIT_RETRIES):
        if reply.get("code") != "rate_limited":
            break
        # many clients at once: wait for a token
        time.sleep(float(reply.get("retry_after_s", 0.05)))
        reply = request(path, message, timeout)
    return reply


def _ok(path: Path | None, message: dict[str, Any], timeout: float) -> dict[str, Any]:
    reply = call(path or default_socket_path(), message, timeout)
    if not reply.get("ok"):
        raise RequestRefused(str(message["cmd"]), reply)
    return reply


def status(path: Path | None = None, timeout: float = 30.0) -> dict[str, Any]:
    """The daemon's status reply (as ``tankd status --json``); :class:`ClientError` if it
    cannot be reached, :class:`RequestRefused` if it refuses."""
    return _ok(path, {"cmd": "status"}, timeout)


def setpoint(spec: str, path: Path | None = None, timeout: float = 300.0) -> dict[str, Any]:
    """Change the set point (``H3=0.20`` or ``H1,H2,H3``); returns once a cycle applies it
    (``applied_k``, ``h_ref``, ``u_ref``). The timeout covers a new design."""
    return _ok(path, {"cmd": "setpoint", "spec": spec}, timeout)


def controller(name: str, path: Path | None = None, timeout: float = 300.0) -> dict[str, Any]:
    """Swap the running controller for ``name``; returns once a cycle applies it
    (``applied_k``). The timeout covers its designs."""
    return _ok(path, {"cmd": "controller", "name": name}, timeout)


def stop(path: Path | None = None, timeout: float = 30.0) -> dict[str, Any]:
    """Ask the daemon to stop (it finishes its cycle, stops the pump and finishes its log);
    the reply has the cycle ``k`` of the request."""
    return _ok(path, {"cmd": "stop"}, timeout)


def _run(
    args: argparse.Namespace, message: dict[str, Any], timeout: float = 30.0
) -> tuple[int, dict[str, Any] | None]:
    try:
        reply = call(args.socket or default_socket_path(), message, timeout)
    except ClientError as exc:
        print(f"tankd {message['cmd']}: error: {exc}", file=sys.stderr)
        return 1, None
    if args.json:
        print(json.dumps(reply, indent=2))
    if not reply.get("ok"):
        print(
            f"tankd {message['cmd']}: error: {reply.get('error', 'unknown error')}", file=sys.stderr
        )
        return 2 if reply.get("code") == "bad_request" else 1, None
    return 0, reply


def add_status_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``tankd status``."""
    _add_common(parser)


def _levels(values: Any) -> str:
    if not values:
        return "-"
    return " ".join("  -   " if v is None else f"{v:.4f}" for v in values)


def _us(value: float | None) -> str:
    return "-" if value is None else f"{value:.0f}"


def status_main(args: argparse.Namespace) -> int:
    """Print a running daemon's status."""
    code, reply = _run(args, {"cmd": "status"})
    if reply is None or args.json:
        return code
    u = reply.get("u")
    print(
        f"k={reply['k']}  t={reply['t']:.2f} s  controller={reply['controller']}  "
        f"interlock={reply['interlock']}"
    )
    print(f"h     = {_levels(reply.get('h'))} m")
    print(
        f"h_ref = {_levels(reply.get('h_ref'))} m   "
        f"({reply.get('setpoint') or 'scenario schedule'})"
    )
    print(f"u     = {'stopped' if u is None else f'{u:.4f} V'}")
    p50, p99 = (reply.get(k) for k in ("lateness_us_p50", "lateness_us_p99"))
    print(
        f"overruns={reply['overruns']}  lateness p50={'-' if p50 is None else f'{p50:.0f}'} µs "
        f"p99={'-' if p99 is None else f'{p99:.0f}'} µs  dropped={reply['dropped_records']}"
    )
    stages = (
        f"{name} p50={_us(reply.get(f'{name}_us_p50'))} p99={_us(reply.get(f'{name}_us_p99'))} µs"
        for name in ("read", "compute", "write")
    )
    print("  ".join(stages))
    spin = reply.get("spin_us")
    rec = reply.get("recorder") or {}
    print(
        f"spin={'-' if spin is None else f'{spin:.0f}'} µs  recorder={rec.get('state', '-')}"
        + (
            f" (lost {rec.get('lost')}: {rec.get('last_error')})"
            if rec.get("lost") or rec.get("last_error")
            else ""
        )
    )
    print(f"log: {reply['log']}")
    return 0


def add_setpoint_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``tankd setpoint``."""
    parser.add_argument(
        "spec", help="one tank's level, e.g. H3=0.20, or a full equilibrium 'H1,H2,H3' (m)"
    )
    _add_common(parser)


def setpoint_main(args: argparse.Namespace) -> int:
    """Change a running daemon's set point; returns once the loop uses it."""
    code, reply = _run(args, {"cmd": "setpoint", "spec": args.spec})
    if reply is not None and not args.json:
        print(
            f"set point {args.spec} applied at cycle {reply['applied_k']}: "
            f"h_ref = {_levels(reply['h_ref'])} m, u_ref = {reply['u_ref']:.4f} V"
        )
    return code


def add_controller_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``tankd controller``."""
    parser.add_argument(
        "name", help="the controller to swap in, e.g. ADP-1 (tankd run --help lists them)"
    )
    _add_common(parser)


def controller_main(args: argparse.Namespace) -> int:
    """Swap a running daemon's controller; returns once the loop uses it."""
    code, reply = _run(args, {"cmd": "controller", "name": args.name}, timeout=300.0)
    if reply is not None and not args.json:
        print(f"controller {reply['name']} applied at cycle {reply['applied_k']}")
    return code


def add_stop_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``tankd stop``."""
    _add_common(parser)


def stop_main(args: argparse.Namespace) -> int:
    """Ask a running daemon to stop: it finishes the cycle, stops the pump and its log."""
    code, reply = _run(args, {"cmd": "stop"})
    if reply is not None and not args.json:
        print(f"stop requested at cycle {reply['k']}: the daemon stops the pump and ends")
    return code
