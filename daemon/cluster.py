"""The Dask engine of ``tankd campaign`` and ``tankd certify``: a local cluster or an existing one.

By default a :class:`distributed.LocalCluster` with one single-threaded worker process
per core (or ``--workers K``); ``--scheduler ADDRESS`` (or ``[cluster] scheduler``)
connects to a running ``dask scheduler`` whose ``dask worker`` processes have the same
tankd installed. Tasks are plain functions of plain data, so Dask re-runs the tasks of a
worker that dies on another worker, and a result does not depend on where it ran.

Dask is imported only when a cluster is opened, so that the daemon starts without it.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

from daemon.config import ConfigError, Section, check, setting

__all__ = [
    "ClusterSettings",
    "ClusterUnreachable",
    "open_client",
    "Progress",
    "resolve",
    "worker_config",
]


@dataclass(frozen=True)
class ClusterSettings(Section):
    """The ``[cluster]`` table (also read from a campaign file; one declaration per key
    below)."""

    SECTION = "cluster"

    scheduler: str = setting(
        "",
        flag="--scheduler",
        allowed="an address such as 'tcp://host:8786', or empty for a local cluster",
        doc='a running scheduler, "tcp://host:8786"; "" = a local cluster',
    )
    workers: int = setting(
        0,
        lo=0,
        flag="--workers",
        allowed="0 (one per core) or a number of processes >= 1",
        doc="worker processes of the local cluster, 0 = one per core",
    )
    timeout_s: float = setting(
        10.0,
        lo=0,
        lo_open=True,
        unit="s",
        allowed="a time in seconds > 0",
        doc="give up reaching the scheduler after this long (exit 2)",
    )
    dashboard: str = setting(
        ":0", doc='the local cluster\'s dashboard: ":0" a free port, ":8787" Dask\'s usual, "" off'
    )
    profile: bool = setting(
        False,
        doc="Dask's sampling profiler on the local cluster's workers (the dashboard's Profile "
        "page); off, it leaves the workers' CPU to the runs",
    )

    def validate(self) -> None:
        """A scheduler address names its port."""
        check(
            not self.scheduler or ":" in self.scheduler,
            "cluster.scheduler",
            self.scheduler,
            "an address such as 'tcp://host:8786', or empty for a local cluster",
        )


class ClusterUnreachable(ConfigError):
    """The scheduler named by ``--scheduler`` / ``cluster.scheduler`` did not answer in time (exit
    code 2).
    """


def resolve(
    settings: ClusterSettings, scheduler: str | None, workers: int | None
) -> ClusterSettings:
    """``settings`` with the command line's ``--scheduler`` / ``--workers`` on top (they exclude
    each other).
    """
    if scheduler and workers:
        raise ConfigError(
            f"--scheduler {scheduler!r} and --workers {workers!r} exclude each other: an existing "
            "cluster has its own workers; give one of them"
        )
    if workers is not None:
        check(workers >= 1, "--workers", workers, "a number of worker processes >= 1")
    return dataclasses.replace(
        settings,
        scheduler=scheduler if scheduler is not None else ("" if workers else settings.scheduler),
        workers=workers if workers is not None else settings.workers,
    )


#: glibc's thresholds for the workers (bytes): a worker keeps the heap it grew to, instead of
#: handing each freed temporary back to the kernel and faulting it in again on the next task
MALLOC_KEEP = 1 << 28
#: how often tankd's Dask servers measure their event loop's tick, poll memory and poll the
#: system (Dask's defaults: 20 ms, 100 ms, 500 ms); see :func:`worker_config`
QUIET_TICK, QUIET_MEMORY_POLL, QUIET_SYSTEM_POLL = "1s", "1s", "5s"


def worker_config(settings: ClusterSettings) -> dict[str, Any]:
    """The Dask configuration tankd gives the workers of its local cluster.

    - Dask's workers sample their computing thread's stack every 10 ms for the dashboard's
      Profile page: off unless ``[cluster] profile``.
    - Dask starts its workers with ``MALLOC_TRIM_THRESHOLD_=65536``, so that glibc returns
      freed memory to the kernel at once. A certificate chunk or a run allocates and frees
      tens of MB of numpy temporaries, so every task faulted them in again, page by page,
      in kernel time (``bench/campaign.py`` measures the difference). tankd's workers keep
      their heap (:data:`MALLOC_KEEP` for both thresholds) and Dask's limits of one thread
      for the numerical libraries.

    - Every Dask server (scheduler, nanny, worker) wakes its event loop every 20 ms to
      measure its own responsiveness, and nannies and workers poll memory every 100 ms and
      the system every 500 ms. On a machine whose cores all compute, each wake-up preempts
      a computing task and takes the interpreter lock from it. tankd's cluster measures
      its ticks every second, memory every second (a worker over its memory limit is
      stopped up to a second later) and the system every 5 s.

    The workers of an existing cluster take the same from ``deploy/dask/tankd-worker.yaml``
    (``DASK_CONFIG``, as ``deploy/tankd-worker.service`` sets it).
    """
    return {
        "distributed.admin.tick.interval": QUIET_TICK,
        "distributed.worker.memory.monitor-interval": QUIET_MEMORY_POLL,
        "distributed.admin.system-monitor.interval": QUIET_SYSTEM_POLL,
        "distributed.worker.profile.enabled": settings.profile,
        "distributed.nanny.pre-spawn-environ": {
            "MALLOC_TRIM_THRESHOLD_": MALLOC_KEEP,
            "MALLOC_MMAP_THRESHOLD_": MALLOC_KEEP,
            "OMP_NUM_THREADS": 1,
            "MKL_NUM_THREADS": 1,
            "OPENBLAS_NUM_THREADS": 1,
        },
    }


@contextmanager
def _environ_kept() -> Iterator[None]:
    """This process's environment as it was before, after the block.

    A nanny writes its worker's ``pre-spawn-environ`` into the environment of the process
    that starts it (so that the worker inherits it), and Dask then reads that environment
    before its configuration: without the restore, a local cluster's ``MALLOC_*`` would be
    the next one's too, and every process started later would inherit them. A nanny keeps
    its own copy for the workers it restarts (and writes it again when it restarts one).
    """
    saved = dict(os.environ)
    try:
        yield
    finally:
        for key in set(os.environ) - set(saved):
            del os.environ[key]
        for key, value in saved.items():
            if os.environ.get(key) != value:
                os.environ[key] = value


def _local_cluster(settings: ClusterSettings, tankd_config: bool) -> Any:
    """A :class:`distributed.LocalCluster` of ``settings.workers`` single-threaded worker
    processes (0: one per core), with tankd's :func:`worker_config` or, without
    ``tankd_config``, with Dask's own."""
    import dask
    from distributed import LocalCluster

    config = worker_config(settings) if tankd_config else {}
    # the nannies hand the configuration to their workers
    with dask.config.set(config), _environ_kept():
        return LocalCluster(
            n_workers=settings.workers or os.cpu_count() or 1,
            threads_per_worker=1,
            processes=True,
            dashboard_address=settings.dashboard or None,
            silence_logs=logging.ERROR,
        )


@contextmanager
def open_client(
    settings: ClusterSettings, announce: bool = True, tankd_config: bool = True
) -> Iterator[Any]:
    """A :class:`distributed.Client` on the configured cluster, closed (with its local cluster) at
    the end.

    ``announce`` prints the cluster and its dashboard's address on stderr.
    ``tankd_config=False`` starts a local cluster with Dask's own worker configuration
    instead of :func:`worker_config` (what ``bench/campaign.py`` sets beside it).
    Raises :class:`ClusterUnreachable` when the scheduler cannot be reached within
    ``settings.timeout_s``.
    """
    from distributed import Client

    if settings.scheduler:
        try:
            client = Client(
                settings.scheduler, timeout=f"{settings.timeout_s}s", set_as_default=False
            )
        except (OSError, TimeoutError) as exc:
            raise ClusterUnreachable(
                f"cluster.scheduler = {settings.scheduler!r}: no Dask scheduler answered within "
                f"{settings.timeout_s:g} s "
                f"({type(exc).__name__}: {exc}); start one with 'dask scheduler' and workers with "
                f"'dask worker {settings.scheduler}', or omit --scheduler for a local cluster"
            ) from None
        cluster = None
    else:
        cluster = _local_cluster(settings, tankd_config)
        client = Client(cluster, set_as_default=False)
    try:
        if announce:
            workers = len(client.scheduler_info().get("workers", {}))
            where = f"scheduler {settings.scheduler}" if settings.scheduler else "local cluster"
            dash = client.dashboard_link if (settings.scheduler or settings.dashboard) else "off"
            print(
                f"tankd: Dask {where}, {workers} worker process(es); dashboard {dash}",
                file=sys.stderr,
            )
        yield client
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


class Progress:
    """A one-line progress bar on stderr, drawn only when ``enabled`` (a terminal)."""

    def __init__(self, total: int, unit: str, enabled: bool | None = None) -> None:
        self.total, self.unit = total, unit
        self.enabled = sys.stderr.isatty() if enabled is None else enabled
        self.t0 = time.perf_counter()
        self.last = 0.0

    def update(self, done: int) -> None:
        """Redraw for ``done`` of ``total`` finished (at most five times a second, and at the
        end).
        """
        now = time.perf_counter()
        if not self.enabled or (now - self.last < 0.2 and done < self.total):
            return
        self.last = now
        rate = done / max(now - self.t0, 1e-9)
        eta = (self.total - done) / rate if rate > 0 else float("inf")
        width = 30
        fill = int(width * done / max(self.total, 1))
        sys.stderr.write(
            f"\r[{'#' * fill}{'.' * (width - fill)}] {done}/{self.total} {self.unit}  "
            f"{rate:7.2f}/s  ETA {eta:6.0f} s"
        )
        if done >= self.total:
            sys.stderr.write("\n")
        sys.stderr.flush()
