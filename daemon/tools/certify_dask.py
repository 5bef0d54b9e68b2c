"""The stability certificate on a Dask cluster: the same chunks as tasks, the design (and its
sub-grid maximum) as data, and the envelope of many set points (``tankd certify
--setpoints``).

The chunks and their merge are :mod:`daemon.tools.certify_chunks`'s, so a cluster gives the
result of the local processes bit for bit; only where the chunks run differs.
"""

from __future__ import annotations

import time
from typing import Any

from daemon.cluster import Progress
from daemon.control.adp_settings import load_settings
from daemon.control.design import get_design
from daemon.control.design_file import Design
from daemon.model import PlantParams, setpoint_from_spec
from daemon.tools.certify_chunks import (
    CHUNK,
    CertificateResult,
    Grid,
    certificate_result,
    evaluate_chunk,
    init_worker,
    merge_chunk,
    new_tally,
    worker_subgrid_max,
)

__all__ = ["certify_on_cluster", "certify_envelope"]


def _design_task(params: PlantParams, spec: str, table: dict[str, Any]) -> Design:
    """A design on a worker (``tankd certify --setpoints``): the cache there, or computed there."""
    return get_design(params, setpoint_from_spec(spec, params), load_settings(table))


def _reached_task(design: Design, grid: Grid, method: str) -> float:
    init_worker(design, grid, method)
    return worker_subgrid_max()


def _chunk_task(
    span: tuple[int, int], design: Design, grid: Grid, method: str, reached: float
) -> tuple[int, int, int, float, int]:
    init_worker(design, grid, method)
    return evaluate_chunk((span[0], span[1], reached))


def _submit(
    client: Any, design: Any, grid: Grid, method: str, chunk: int
) -> tuple[list[Any], dict[str, int]]:
    """The futures of one certificate's chunks, and each one's points by its key (for the
    progress, without fetching results); ``design`` is a Design or the future of one."""
    reached = client.submit(_reached_task, design, grid, method, pure=False)
    spans = list(grid.chunks(chunk))
    futures = client.map(
        _chunk_task, spans, design=design, grid=grid, method=method, reached=reached, pure=False
    )
    return futures, {f.key: b - a for f, (a, b) in zip(futures, spans, strict=True)}


def certify_on_cluster(
    client: Any, design: Design, grid: Grid, method: str, progress: bool, chunk: int
) -> CertificateResult:
    """The certificate of ``design`` over ``grid``, its chunks of ``chunk`` points run as tasks of
    the Dask ``client``'s cluster (:func:`daemon.tools.certify.certify` with ``client``).
    """
    from distributed import as_completed

    workers = list(client.scheduler_info()["workers"])
    # a key of its own (hash=False): the same design scattered by an earlier call on this client
    # shares a content key that the release of that call's future can take away under this one
    remote = client.scatter(design, broadcast=True, hash=False)
    # set every worker up (compilation included) before the clock starts, as the local path does
    client.gather(
        [
            client.submit(
                _reached_task,
                remote,
                Grid(grid.lo, grid.hi, (1, 1, 1)),
                method,
                workers=[w],
                pure=False,
            )
            for w in workers
        ]
    )
    t0 = time.perf_counter()
    bar = Progress(grid.size, "points", progress)
    acc: list[Any] = new_tally()
    futures, points = _submit(client, remote, grid, method, chunk)
    done = 0
    for fut in as_completed(futures, loop=client.loop):  # the bar only: no result fetched
        done += points[fut.key]
        bar.update(done)
    for part in client.gather(futures):  # one fetch for all (one by one cost a round trip each)
        merge_chunk(acc, part)
    return certificate_result(design, grid, method, acc, time.perf_counter() - t0, len(workers))


def certify_envelope(
    client: Any,
    params: PlantParams,
    specs: list[str],
    table: dict[str, Any],
    grid: Grid,
    method: str = "ADP-1",
    progress: bool = False,
    chunk: int = CHUNK,
) -> list[CertificateResult]:
    """The certificate of every set point of ``specs`` on the Dask ``client``'s cluster.

    Each design is computed by a task (on a worker), then its chunks are tasks like those of
    :func:`daemon.tools.certify.certify`; all set points are submitted at once, so the cluster is
    busy until the last chunk. A result's ``seconds`` is the time from the submission to its last
    chunk.
    """
    from distributed import as_completed

    t0 = time.perf_counter()
    designs = [client.submit(_design_task, params, spec, table, pure=False) for spec in specs]
    owner: dict[str, int] = {}
    size: dict[str, int] = {}
    futures: list[Any] = []
    for i, d in enumerate(designs):
        chunks, points = _submit(client, d, grid, method, chunk)
        futures += chunks
        size.update(points)
        owner.update({f.key: i for f in chunks})
    ends = [0.0] * len(specs)
    bar = Progress(grid.size * len(specs), "points", progress)
    done = 0
    for fut in as_completed(futures, loop=client.loop):  # times and the bar: no result fetched
        ends[owner[fut.key]] = time.perf_counter() - t0
        done += size[fut.key]
        bar.update(done)
    accs: list[list[Any]] = [new_tally() for _ in specs]
    for fut, part in zip(futures, client.gather(futures), strict=True):  # one fetch for all
        merge_chunk(accs[owner[fut.key]], part)
    workers = len(client.scheduler_info()["workers"])
    return [
        certificate_result(d.result(), grid, method, acc, end, workers)
        for d, acc, end in zip(designs, accs, ends)
    ]
