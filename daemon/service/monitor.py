"""The run's network listeners, live view (:mod:`daemon.service.live`) and metrics
(:mod:`daemon.service.prom`).

Both are off by default and bound to this host when on. :class:`Monitoring` starts them
when the service activates (after the control socket, before the recorder opens the log,
so that a port in use ends the start with exit code 2 before the loop runs) and stops
them at the end of the run, after the recorder has written its last record. They see the
run through the recorder's taps (the encoded messages, on the recorder's writer thread)
and, at scrape time, the loop's own statistics: neither adds work to the control cycle.
"""

from __future__ import annotations

import ipaddress
import logging
from typing import TYPE_CHECKING

from daemon.config import ConfigError

if TYPE_CHECKING:
    import asyncio

    from daemon.service.live import LiveServer
    from daemon.service.prom import MetricsServer
    from daemon.service.run import Service

__all__ = ["Monitoring", "is_local", "exposure_warning", "listen_error"]

log = logging.getLogger("tankd")


def is_local(host: str) -> bool:
    """True when ``host`` is a loopback address (or ``localhost``): nothing outside this
    machine reaches it."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def exposure_warning(table: str, host: str, port: int) -> str | None:
    """The start-up warning for a listener on an address that other machines reach, or None."""
    if is_local(host):
        return None
    return (
        f"[{table}] listens on {host}:{port}, which other machines can reach (no authentication); "
        f'set {table}.host = "127.0.0.1" and connect through an SSH tunnel or a reverse proxy '
        "(docs/operations.md)"
    )


def listen_error(table: str, host: str, port: int, reason: str, flag: str) -> ConfigError:
    """The configuration error of a listener that cannot bind (port in use, address not on
    this host)."""
    return ConfigError(
        f"{table}.host = {host!r}, {table}.port = {port}: cannot listen there ({reason}); "
        f"choose a free port or an address of this host ([{table}] host/port{flag}), or stop the "
        f"program that holds the port"
    )


class Monitoring:
    """The live view and the metrics endpoint of one :class:`~daemon.service.run.Service` run."""

    def __init__(self, service: Service) -> None:
        self.service = service
        self.live: LiveServer | None = None
        self.metrics: MetricsServer | None = None

    def start(self, aio: asyncio.AbstractEventLoop) -> None:
        """Start the enabled listeners; raises :class:`ConfigError` when one cannot bind (none
        stays open)."""
        s = self.service.settings
        try:
            if s.metrics.enabled:
                from daemon.service.prom import MetricsServer

                self.metrics = MetricsServer(s.metrics, self.service)
                self.metrics.start(aio)
                self.service.recorder.taps.append(self.metrics.events.tap)
                log.info("metrics on %s", self.metrics.url)
            if s.live.enabled:
                from daemon.service.live import CallLimits, LiveServer
                from daemon.service.run import TokenBucket

                srv = s.service
                limits = CallLimits(
                    lambda: TokenBucket(srv.request_rate_hz, srv.request_burst),
                    self.service._all_requests,
                    srv.request_rate_hz,
                    srv.total_request_rate_hz,
                )
                self.live = LiveServer(s.live, self.service._handle, aio, limits)
                self.live.start()
                self.service.recorder.taps.append(self.live.publish)
                log.info(
                    "live view on %s (Foxglove: Open connection, Foxglove WebSocket)", self.live.url
                )
        except ConfigError:
            self.stop()
            raise
        for table, server in (("metrics", self.metrics), ("live", self.live)):
            if server is not None and (
                warning := exposure_warning(table, server.host, server.port)
            ):
                log.warning(warning)

    def stop(self) -> None:
        """Close the listeners (after the recorder's last record, so clients see the stop event)."""
        if self.live is not None:
            self.live.stop()
        if self.metrics is not None:
            self.metrics.stop()

    async def wait_closed(self) -> None:
        """After :meth:`stop`: the live view's clients given what was still on its way to
        them, and their connections closed."""
        if self.live is not None:
            await self.live.wait_closed()
