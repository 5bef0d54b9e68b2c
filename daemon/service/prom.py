"""Prometheus metrics of the running daemon: ``/metrics`` in the text format (prometheus-client).

Every metric is named ``tankd_*``. Nothing is computed per cycle for them: a custom
collector reads, at scrape time, the loop's own statistics (its counters, its last record
and its latency histograms) through one function, :func:`read_snapshot`, and the event
counts that :class:`EventCounts` keeps from the events the recorder writes (a tap on the
recorder's writer thread; events are rare). The counters belong to the run, not to a log
file, so they keep growing across log rotations; a restart of the daemon starts them
again from zero, which Prometheus takes as a counter reset.

Histograms come from the loop's 1 µs bins: a bucket ``le`` counts the values below it to
the microsecond; ``_sum`` is the loop's own sum.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections import Counter
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from daemon.config import Section, check, setting
from daemon.logs.schema import EVENT_TOPIC
from daemon.rt.interlocks import Interlock
from daemon.service.httpd import HttpServer, Limits, bind
from daemon.service.listen import listen_error

if TYPE_CHECKING:
    from daemon.metrics.histogram import Histogram as LoopHistogram
    from daemon.service.live import LiveServer
    from daemon.service.loop_view import LoopView

__all__ = [
    "MetricsSettings",
    "MetricsServer",
    "EventCounts",
    "Snapshot",
    "Scraped",
    "read_snapshot",
    "TankdCollector",
    "LATENESS_BUCKETS_US",
    "DURATION_BUCKETS_US",
]

#: bucket bounds (µs) of ``tankd_lateness_seconds``
LATENESS_BUCKETS_US = (10, 25, 50, 100, 150, 250, 500, 1000, 2500, 5000, 10000, 25000, 100000)
#: bucket bounds (µs) of the read, compute, write and I/O time histograms
DURATION_BUCKETS_US = (5, 10, 25, 50, 100, 250, 500, 1000, 2500, 5000, 10000, 100000)


@dataclass(frozen=True)
class MetricsSettings(Section):
    """The ``[metrics]`` table: Prometheus ``/metrics`` (one declaration per key below)."""

    SECTION = "metrics"

    enabled: bool = setting(False, doc="serve them; --metrics [HOST:]PORT turns it on there")
    host: str = setting(
        "127.0.0.1",
        doc="listen address: this host only; any other is logged as a warning (no authentication)",
    )
    port: int = setting(
        9108,
        lo=0,
        hi=65535,
        allowed="a TCP port 1..65535 (0: any free port)",
        doc="TCP port (0 = any free port, logged at start)",
    )

    max_connections: int = setting(
        16,
        lo=1,
        hi=1024,
        allowed="a number of connections in 1..1024",
        doc="scrape connections open at once; one more is answered 503 and closed",
    )
    header_timeout_s: float = setting(
        5.0,
        lo=0,
        lo_open=True,
        hi=300,
        unit="s",
        doc="a request's line and headers must be complete this long after its first byte (or "
        "after the connection opened), else 408 and the connection closed",
    )
    idle_timeout_s: float = setting(
        60.0,
        lo=0,
        lo_open=True,
        hi=3600,
        unit="s",
        doc="a keep-alive connection without a new request this long is closed",
    )

    def validate(self) -> None:
        """An empty address is no address."""
        check(
            bool(self.host), "metrics.host", self.host, "an address of this host, e.g. '127.0.0.1'"
        )


class EventCounts:
    """Counts of the run's events by kind, interlocks by state, faults by problem, reconnects
    and design swaps."""

    def __init__(self) -> None:
        self.events: Counter[str] = Counter()
        self.interlocks: Counter[str] = Counter()
        self.faults: Counter[str] = Counter()
        self.swaps: Counter[str] = Counter()
        self.reconnects = 0

    def tap(self, topic: str, data: bytes, ns: int, payload: Any) -> None:
        """Recorder tap: count one written event (steps are ignored)."""
        if topic != EVENT_TOPIC:
            return
        kind = payload.get("kind")
        self.events[kind] += 1
        if kind == "interlock" and payload.get("state") != "ok":
            self.interlocks[str(payload.get("state"))] += 1
        elif kind == "fault":
            self.faults[str(payload.get("problem", "unknown"))] += 1
        elif kind == "recovered" and payload.get("problem") == "reconnected":
            self.reconnects += 1
        elif kind in ("setpoint", "controller") and payload.get("phase") == "applied":
            self.swaps[kind] += 1


@dataclass(frozen=True)
class Histogram:
    """Cumulative bucket counts ``[(le in s, count), ..., ("+Inf", count)]`` and the sum (s)."""

    buckets: list[tuple[str, float]]
    sum_s: float


@dataclass(frozen=True)
class Snapshot:
    """What one scrape reports of the loop and the recorder."""

    steps: int
    overruns: int
    skipped_ticks: int
    dropped_steps: int
    dropped_events: int
    period_s: float
    h: Sequence[float | None]
    h_true: Sequence[float | None] | None
    h_ref: Sequence[float]
    u_ref: float
    u: float | None
    interlock: Interlock
    controller: str
    lateness: Histogram
    read: Histogram
    compute: Histogram
    write: Histogram
    io: Histogram


def _histogram(stats: LoopHistogram, bounds_us: Sequence[int]) -> Histogram:
    """Cumulative buckets of one of the loop's histograms
    (:class:`daemon.metrics.histogram.Histogram`).

    One running sum over a copy of the bins (the loop may add meanwhile); a bucket counts
    the bins below its bound, exact to the histogram's bin width.
    """
    cum = np.cumsum(stats.bins)
    total = int(cum[-1])
    counts = [int(cum[stats._index(b) - 1]) if b > 0 else 0 for b in bounds_us]
    buckets = [(repr(b / 1e6), float(c)) for b, c in zip(bounds_us, counts)] + [
        ("+Inf", float(total))
    ]
    return Histogram(buckets, stats.total_us / 1e6)


class Counted(Protocol):
    """What a scrape reads of the recorder: the records it dropped."""

    @property
    def dropped_steps(self) -> int: ...

    @property
    def dropped_events(self) -> int: ...


class Scraped(Protocol):
    """What a scrape reads of the run: the loop, the recorder's drops and the listeners
    (the service's :class:`~daemon.service.monitor.Monitoring` meets it)."""

    @property
    def loop(self) -> LoopView | None: ...

    @property
    def recorder(self) -> Counted: ...

    @property
    def live(self) -> LiveServer | None: ...

    @property
    def metrics(self) -> MetricsServer | None: ...


def read_snapshot(run: Scraped) -> Snapshot | None:
    """The loop's and the recorder's statistics now (None before the loop's first cycle).

    The one place that reads the running loop for the metrics: the snapshot the loop
    publishes once per cycle (one reference read) and its histograms, so a scrape never
    holds the loop up.
    """
    loop = run.loop
    if loop is None:
        return None
    snap = loop.snapshot
    if snap is None:
        return None
    recorder = run.recorder
    stats = snap.stats
    return Snapshot(
        steps=snap.k,
        overruns=snap.counters.overruns,
        skipped_ticks=snap.counters.skipped_ticks,
        dropped_steps=recorder.dropped_steps,
        dropped_events=recorder.dropped_events,
        period_s=loop.period,
        h=snap.h,
        h_true=snap.h_true,
        h_ref=tuple(snap.ref.h),
        u_ref=float(snap.ref.u),
        u=snap.u,
        interlock=snap.interlock,
        controller=snap.controller,
        lateness=_histogram(stats.lateness, LATENESS_BUCKETS_US),
        read=_histogram(stats.read, DURATION_BUCKETS_US),
        compute=_histogram(stats.compute, DURATION_BUCKETS_US),
        write=_histogram(stats.write, DURATION_BUCKETS_US),
        io=_histogram(stats.io, DURATION_BUCKETS_US),
    )


def _num(v: float | None) -> float:
    return math.nan if v is None else float(v)


class TankdCollector:
    """A ``prometheus_client`` collector: one scrape's families, from :func:`read_snapshot`."""

    def __init__(self, run: Scraped, events: EventCounts) -> None:
        self.run = run
        self.events = events
        self.started = time.monotonic()

    def collect(self) -> Iterator[Any]:
        """Yield the metric families (called on the event loop at each scrape)."""
        from prometheus_client.core import GaugeMetricFamily

        yield GaugeMetricFamily(
            "tankd_uptime_seconds",
            "time since the service activated (s)",
            value=time.monotonic() - self.started,
        )
        s = read_snapshot(self.run)
        if s is None:
            return
        yield from self._counters(s)
        yield from self._plant(s)
        yield from self._live()
        yield from self._refused()
        yield from _histograms(s)

    def _counters(self, s: Snapshot) -> Iterator[Any]:
        """The run's counters: cycles, overruns, drops, events by kind, interlocks, faults."""
        from prometheus_client.core import CounterMetricFamily

        counters = (
            ("tankd_steps", "control cycles run", s.steps),
            ("tankd_overruns", "cycles that ended past the next deadline", s.overruns),
            ("tankd_skipped_ticks", "ticks skipped after overruns", s.skipped_ticks),
            (
                "tankd_reconnects",
                "links to the plant restored by the driver",
                self.events.reconnects,
            ),
        )
        for name, doc, value in counters:
            yield CounterMetricFamily(name, doc, value=value)
        dropped = CounterMetricFamily(
            "tankd_dropped_records", "records the recorder dropped (queue full)", labels=["kind"]
        )
        dropped.add_metric(["step"], s.dropped_steps)
        dropped.add_metric(["event"], s.dropped_events)
        yield dropped
        for name, doc, label, counts in (
            ("tankd_events", "events written to the log, by kind", "kind", self.events.events),
            ("tankd_interlocks", "interlocks entered, by state", "state", self.events.interlocks),
            ("tankd_faults", "faults, by problem", "problem", self.events.faults),
            (
                "tankd_design_swaps",
                "set points and controllers swapped in, by kind",
                "kind",
                self.events.swaps,
            ),
        ):
            family = CounterMetricFamily(name, doc, labels=[label])
            for key, value in sorted(dict(counts).items()):
                family.add_metric([key], value)
            yield family

    def _plant(self, s: Snapshot) -> Iterator[Any]:
        """The gauges of the plant and the loop: levels, set point, pump, period, states."""
        from prometheus_client.core import GaugeMetricFamily

        levels = GaugeMetricFamily(
            "tankd_level_meters", "measured levels (m); NaN when not a number", labels=["tank"]
        )
        setpoint = GaugeMetricFamily(
            "tankd_setpoint_meters", "set point in force (m)", labels=["tank"]
        )
        for i in range(3):
            levels.add_metric([str(i + 1)], _num(s.h[i]))
            setpoint.add_metric([str(i + 1)], s.h_ref[i])
        yield levels
        yield setpoint
        if s.h_true is not None:
            true = GaugeMetricFamily(
                "tankd_true_level_meters",
                "true levels (m), when the plant knows them (FMU)",
                labels=["tank"],
            )
            for i in range(3):
                true.add_metric([str(i + 1)], _num(s.h_true[i]))
            yield true
        yield GaugeMetricFamily(
            "tankd_setpoint_volts", "equilibrium pump voltage of the set point (V)", value=s.u_ref
        )
        yield GaugeMetricFamily(
            "tankd_pump_volts",
            "applied pump voltage (V); NaN while the pump is stopped",
            value=_num(s.u),
        )
        yield GaugeMetricFamily("tankd_period_seconds", "loop period (s)", value=s.period_s)
        state = GaugeMetricFamily(
            "tankd_interlock_state", "1 for the interlock state in force", labels=["state"]
        )
        for name in Interlock:
            state.add_metric([name], 1.0 if s.interlock == name else 0.0)
        yield state
        info = GaugeMetricFamily(
            "tankd_controller_info", "the controller in force", labels=["controller"]
        )
        info.add_metric([s.controller], 1.0)
        yield info

    def _live(self) -> Iterator[Any]:
        """The live view's counters, when it is on."""
        from prometheus_client.core import CounterMetricFamily

        live = self.run.live
        if live is None:
            return
        sent = CounterMetricFamily(
            "tankd_live_messages",
            "messages handed to the live view's clients, by topic",
            labels=["topic"],
        )
        for topic, count in dict(live.sent).items():
            sent.add_metric([topic], count)
        yield sent
        yield CounterMetricFamily(
            "tankd_live_downsampled",
            "/tank/step messages left out by live.max_rate_hz",
            value=live.downsampled,
        )
        yield CounterMetricFamily(
            "tankd_live_failures", "messages the live view failed to send", value=live.failures
        )

    def _refused(self) -> Iterator[Any]:
        """The connections and requests the bounded servers refused, by server and reason."""
        from prometheus_client.core import CounterMetricFamily

        run = self.run
        family = CounterMetricFamily(
            "tankd_refused",
            "connections and requests refused by a server's limits, by server and reason",
            labels=["server", "reason"],
        )
        httpd = run.metrics.httpd if run.metrics is not None else None
        gate = run.live.gate if run.live is not None else None
        for server, counts in (("metrics", httpd), ("live", gate)):
            if counts is not None:
                for reason, value in sorted(counts.refused.items()):
                    family.add_metric([server, reason], value)
        yield family


def _histograms(s: Snapshot) -> Iterator[Any]:
    """The loop's time histograms: lateness and each stage of the cycle."""
    from prometheus_client.core import HistogramMetricFamily

    for name, doc, hist in (
        ("tankd_lateness_seconds", "wake-up time after the cycle's deadline (s)", s.lateness),
        ("tankd_read_seconds", "time in the driver's read of a cycle (s)", s.read),
        ("tankd_compute_seconds", "time in the controller's update (s)", s.compute),
        ("tankd_write_seconds", "time in the driver's write (or stop) of a cycle (s)", s.write),
        ("tankd_io_seconds", "time in the driver's read and write of a cycle (s)", s.io),
    ):
        family = HistogramMetricFamily(name, doc)
        family.add_metric([], hist.buckets, hist.sum_s)
        yield family


class MetricsServer:
    """``/metrics`` over HTTP on the service's event loop (:mod:`daemon.service.httpd`), rendered by
    ``prometheus_client``'s own WSGI application from a registry of its own: no thread per
    connection, and every connection bounded by the ``[metrics]`` limits."""

    def __init__(self, settings: MetricsSettings, run: Scraped) -> None:
        self.settings = settings
        self.run = run
        self.events = EventCounts()
        self.host = settings.host
        self.port = settings.port
        self._httpd: HttpServer | None = None

    @property
    def url(self) -> str:
        """The scrape address."""
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/metrics"

    @property
    def httpd(self) -> HttpServer | None:
        """The HTTP server while serving (its connections and refusals)."""
        return self._httpd

    def start(self, aio: asyncio.AbstractEventLoop) -> None:
        """Listen and serve on ``aio``; raises :class:`~daemon.config.ConfigError` when the
        address cannot be bound."""
        from prometheus_client import CollectorRegistry, make_wsgi_app

        s = self.settings
        registry = CollectorRegistry(auto_describe=False)
        registry.register(TankdCollector(self.run, self.events))
        try:
            sock = bind(s.host, s.port)
        except OSError as exc:
            raise listen_error("metrics", s.host, s.port, exc.strerror or str(exc), "") from None
        self.port = sock.getsockname()[1]
        limits = Limits(s.max_connections, s.header_timeout_s, s.idle_timeout_s, "metrics")
        self._httpd = HttpServer(make_wsgi_app(registry), limits)
        self._httpd.start(sock, aio)

    def stop(self) -> None:
        """Stop serving and close the socket and the connections."""
        if self._httpd is not None:
            self._httpd.stop()
            self._httpd = None
