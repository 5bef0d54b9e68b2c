"""The ports the board emulator is served on: a pty behind a symlink, or a TCP port.

Both have the same small interface, which the serve loop of :mod:`drivers.emulator`
drives: ``plug`` and ``unplug`` (also the ``unplug`` fault of ``--faults``), ``fds`` to wait
on, ``readable`` for the bytes of a ready descriptor, ``send`` and ``describe``. The pty is
in raw mode, so that the host's serial driver sees the board's bytes as a real port carries
them; the symlink gives the host a fixed path (``--link``) while the device name changes at
each plug. The firmware on a simulated chip (:mod:`drivers.avrsim`) is served on the same
pty.
"""

from __future__ import annotations

import logging
import os
import socket
import tty
from pathlib import Path

from daemon.config import ConfigError

__all__ = ["PtyPort", "TcpPort"]

log = logging.getLogger(__name__)


class PtyPort:
    """A pseudo-terminal whose slave is reachable through a symlink at ``link``."""

    def __init__(self, link: Path) -> None:
        self.link = link
        self.master: int | None = None
        self._slave: int | None = None
        self.device = ""

    def plug(self) -> None:
        """Create the pty (raw mode, so no byte is translated) and the symlink to its slave."""
        if not self.link.parent.is_dir():
            raise ConfigError(
                f"--link {str(self.link)!r}: the folder {str(self.link.parent)!r} does not exist"
            )
        master, slave = os.openpty()
        tty.setraw(slave)
        os.set_blocking(master, False)
        self.master, self._slave = master, slave
        self.device = os.ttyname(slave)
        if self.link.is_symlink():
            self.link.unlink()
        elif self.link.exists():
            raise ConfigError(
                f"--link {str(self.link)!r} exists and is not a symlink: choose another path"
            )
        self.link.symlink_to(self.device)

    def unplug(self) -> None:
        """Close the pty (the host's reads and writes fail) and remove the link."""
        if self.link.is_symlink() and os.readlink(self.link) == self.device:
            self.link.unlink()
        for fd in (self.master, self._slave):
            if fd is not None:
                os.close(fd)
        self.master = self._slave = None

    def fds(self) -> list[int]:
        return [] if self.master is None else [self.master]

    def readable(self, fd: int) -> bytes:
        try:
            return os.read(fd, 4096)
        except BlockingIOError:
            return b""

    def send(self, data: bytes) -> None:
        if self.master is not None:
            os.write(self.master, data)

    def describe(self) -> str:
        return f"link={self.link} device={self.device}"


class TcpPort:
    """A TCP port on 127.0.0.1 that serves one host at a time (the newest connection wins)."""

    def __init__(self, port: int) -> None:
        self.port = port
        self.listener: socket.socket | None = None
        self.client: socket.socket | None = None

    def plug(self) -> None:
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(("127.0.0.1", self.port))
        s.listen(4)
        s.setblocking(False)
        self.port = s.getsockname()[1]
        self.listener = s

    def unplug(self) -> None:
        for s in (self.client, self.listener):
            if s is not None:
                s.close()
        self.client = self.listener = None

    def fds(self) -> list[int]:
        return [s.fileno() for s in (self.listener, self.client) if s is not None]

    def readable(self, fd: int) -> bytes:
        if self.listener is not None and fd == self.listener.fileno():
            conn, addr = self.listener.accept()
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            conn.setblocking(False)
            if self.client is not None:
                log.info("a new host connected from %s: the previous one is dropped", addr)
                self.client.close()
            self.client = conn
            return b""
        assert self.client is not None
        try:
            data = self.client.recv(4096)
        except (BlockingIOError, InterruptedError):
            return b""
        except OSError:
            data = b""
        if not data:
            self.client.close()
            self.client = None
        return data

    def send(self, data: bytes) -> None:
        if self.client is not None:
            try:
                self.client.sendall(data)
            except OSError:
                self.client.close()
                self.client = None

    def describe(self) -> str:
        return f"tcp=127.0.0.1:{self.port}"
