"""The live view's inner port reachable by the gate alone.

The Foxglove SDK's server (:mod:`daemon.service.live`) listens on a loopback TCP port behind
the gate (:mod:`daemon.service.wsgate`), which counts clients against ``live.max_clients``.
The SDK can listen on nothing else (no Unix socket) and tells nothing of a client's
address, so any local process could connect to that port directly, uncounted. Here the
SDK's listening socket, an open file of this process, gets a socket filter (classic BPF,
``SO_ATTACH_FILTER``) that lets through only packets from ``127.0.0.1`` and from a source
port that one of the gate's own sockets holds: the gate binds each relay socket before it
connects (:meth:`InnerGuard.socket`), and the filter is replaced with the set of ports in
use. Any other connection attempt's SYN is dropped: it never connects. A port the gate
holds cannot be bound by another socket (the gate's sockets do not set ``SO_REUSEADDR``).
"""

from __future__ import annotations

import ctypes
import os
import socket
import struct

__all__ = ["InnerGuard", "listening_socket"]

_SO_ATTACH_FILTER = 26
_SKF_NET_OFF = -0x100000
_LOOPBACK = 0x7F000001
# classic BPF opcodes
_LD_W_ABS, _LD_H_ABS, _JEQ_K, _RET_K = 0x20, 0x28, 0x15, 0x06
_ACCEPT, _DROP = 0xFFFFFFFF, 0


class _Fprog(ctypes.Structure):
    _fields_ = [("len", ctypes.c_ushort), ("filter", ctypes.c_void_p)]


def _program(ports: set[int]) -> bytes:
    """The filter: packets from 127.0.0.1 whose TCP source port is in ``ports`` pass.

    On a TCP socket the program sees the packet from its TCP header (the IP header at
    ``SKF_NET_OFF``); loads are in host order."""
    ins = [
        (_LD_W_ABS, 0, 0, (_SKF_NET_OFF + 12) & 0xFFFFFFFF),  # the IPv4 source address
        (_JEQ_K, 1, 0, _LOOPBACK),
        (_RET_K, 0, 0, _DROP),
        (_LD_H_ABS, 0, 0, 0),  # the TCP source port
    ]
    for port in sorted(ports):
        ins += [(_JEQ_K, 0, 1, port), (_RET_K, 0, 0, _ACCEPT)]
    ins.append((_RET_K, 0, 0, _DROP))
    return b"".join(struct.pack("=HBBI", *i) for i in ins)


def listening_socket(port: int) -> socket.socket | None:
    """A duplicate of this process's TCP socket listening on ``127.0.0.1:port`` (the SDK's),
    or None if there is none."""
    for name in os.listdir("/proc/self/fd"):
        fd = int(name)
        try:
            if not os.readlink(f"/proc/self/fd/{fd}").startswith("socket:"):
                continue
            sock = socket.socket(fileno=os.dup(fd))
        except OSError:
            continue  # closed meanwhile
        try:
            if (
                sock.family == socket.AF_INET
                and sock.type == socket.SOCK_STREAM
                and sock.getsockname() == ("127.0.0.1", port)
                and sock.getsockopt(socket.SOL_SOCKET, socket.SO_ACCEPTCONN)
            ):
                return sock
        except OSError:
            pass
        sock.close()
    return None


class InnerGuard:
    """The filter on the SDK's listening socket ``listener`` (see the module docstring)."""

    def __init__(self, listener: socket.socket) -> None:
        self._listener = listener
        self._ports: set[int] = set()
        self._attach()

    def socket(self) -> socket.socket:
        """A non-blocking TCP socket bound to a loopback port the filter lets through."""
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        sock.bind(("127.0.0.1", 0))
        self._ports.add(sock.getsockname()[1])
        self._attach()
        return sock

    def release(self, port: int) -> None:
        """The gate's socket on ``port`` (from :meth:`socket`) is closed: let its port go."""
        self._ports.discard(port)
        self._attach()

    def close(self) -> None:
        """Drop this duplicate of the listening socket (the SDK closes its own)."""
        self._listener.close()

    def _attach(self) -> None:
        if self._listener.fileno() < 0:
            return
        code = _program(self._ports)
        buf = ctypes.create_string_buffer(code)
        prog = _Fprog(len(code) // 8, ctypes.cast(buf, ctypes.c_void_p))
        self._listener.setsockopt(socket.SOL_SOCKET, _SO_ATTACH_FILTER, bytes(prog))
