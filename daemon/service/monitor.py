"""The run's network listeners, live view (:mod:`daemon.service.live`) and metrics
(:mod:`daemon.service.prom`).

Both are off by default and bound to this host when on. :class:`Monitoring` starts them
when the service activates (after the control socket, before the recorder opens the log,
so that a port in use ends the start with exit code 2 before the loop runs) and stops
them at the end of the run, after the recorder has written its last record. They see the
run through the recorder's taps (the encoded messages, on the recorder's writer thread)
and, at scrape time, the loop's own statistics: neither adds work to the control cycle.

The service hands :class:`Monitoring` what the listeners use (the settings, the recorder,
the control socket's request handler and shared rate bucket, and a way to reach the loop),
so nothing here depends on the service itself.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable, Coroutine
from typing import Any

from daemon.config import ConfigError
from daemon.logs.recorder import Recorder
from daemon.service.control_socket import TokenBucket
from daemon.service.listen import exposure_warning
from daemon.service.live import CallLimits, LiveServer
from daemon.service.loop_view import LoopView
from daemon.service.prom import MetricsServer
from daemon.service.settings import Settings

__all__ = ["Monitoring"]

log = logging.getLogger("tankd")

#: the control socket's handler of one request line (the live view's set point calls go to it)
Handler = Callable[[bytes], Coroutine[Any, Any, dict[str, Any]]]


class Monitoring:
    """The live view and the metrics endpoint of one run of the service.

    ``handle`` is the control socket's request handler and ``all_requests`` the rate bucket
    its connections share (the live view's calls are limited as requests are); ``loop``
    returns the running loop, None before it is built. A scrape reads the loop and the
    recorder through this object (:class:`daemon.service.prom.Scraped`).
    """

    def __init__(
        self,
        settings: Settings,
        recorder: Recorder,
        handle: Handler,
        all_requests: TokenBucket,
        loop: Callable[[], LoopView | None],
    ) -> None:
        self.settings = settings
        self.recorder = recorder
        self._handle = handle
        self._all_requests = all_requests
        self._loop = loop
        self.live: LiveServer | None = None
        self.metrics: MetricsServer | None = None

    @property
    def loop(self) -> LoopView | None:
        """The running loop (None before it is built)."""
        return self._loop()

    def start(self, aio: asyncio.AbstractEventLoop) -> None:
        """Start the enabled listeners; raises :class:`ConfigError` when one cannot bind (none
        stays open)."""
        s = self.settings
        try:
            if s.metrics.enabled:
                self.metrics = MetricsServer(s.metrics, self)
                self.metrics.start(aio)
                self.recorder.taps.append(self.metrics.events.tap)
                log.info("metrics on %s", self.metrics.url)
            if s.live.enabled:
                self._start_live(aio)
        except ConfigError:
            self.stop()
            raise
        for table, server in (("metrics", self.metrics), ("live", self.live)):
            if server is not None and (
                warning := exposure_warning(table, server.host, server.port)
            ):
                log.warning(warning)

    def _start_live(self, aio: asyncio.AbstractEventLoop) -> None:
        """The live view, its set point calls limited as the control socket's requests are."""
        srv = self.settings.service
        limits = CallLimits(
            lambda: TokenBucket(srv.request_rate_hz, srv.request_burst),
            self._all_requests,
            srv.request_rate_hz,
            srv.total_request_rate_hz,
        )
        self.live = LiveServer(self.settings.live, self._handle, aio, limits)
        self.live.start()
        self.recorder.taps.append(self.live.publish)
        log.info("live view on %s (Foxglove: Open connection, Foxglove WebSocket)", self.live.url)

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
