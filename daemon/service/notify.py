"""systemd notifications (``sd_notify``) over ``NOTIFY_SOCKET``: READY, WATCHDOG, STATUS, STOPPING.

The protocol is one datagram of ``KEY=value`` lines to the AF_UNIX socket named by
``NOTIFY_SOCKET`` (a leading ``@`` means the abstract namespace). Without that variable
every call is a no-op, so the daemon runs the same outside systemd.
"""

from __future__ import annotations

import os
import socket

__all__ = ["Notifier"]


class Notifier:
    """Sends notifications to systemd when it asked for them (``NOTIFY_SOCKET`` set)."""

    def __init__(self, enabled: bool = True, environ: dict[str, str] | None = None) -> None:
        env = os.environ if environ is None else environ
        path = env.get("NOTIFY_SOCKET", "") if enabled else ""
        self.address = "\0" + path[1:] if path.startswith("@") else path
        self._sock: socket.socket | None = None
        if self.address:
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            # the event loop sends these: a receiver that falls behind must cost a dropped
            # notification (send returns False), never a blocked event loop
            self._sock.setblocking(False)
        usec = env.get("WATCHDOG_USEC", "")
        pid = env.get("WATCHDOG_PID", "")
        mine = not pid or pid == str(os.getpid())
        #: the watchdog timeout systemd expects pings within (s), or None
        self.watchdog_s = (
            int(usec) / 1e6 if enabled and usec.isdigit() and int(usec) > 0 and mine else None
        )

    @property
    def active(self) -> bool:
        """Whether notifications go anywhere."""
        return self._sock is not None

    def send(self, **fields: str | int) -> bool:
        """Send ``KEY=value`` lines (``ready=1`` becomes ``READY=1``); False if not sent."""
        if self._sock is None:
            return False
        data = "\n".join(f"{k.upper()}={v}" for k, v in fields.items()).encode()
        try:
            self._sock.sendto(data, self.address)
        except OSError:
            return False
        return True

    def close(self) -> None:
        """Release the socket."""
        if self._sock is not None:
            self._sock.close()
            self._sock = None
