"""A posteriori stability certificate of an ADP design (the paper's section 6), ``tankd certify``.

With the design's value ``J*(x) = min_v [L(x, v) + min_i x̄₊ᵀ P̄_i x̄₊]`` (``x₊ = f(x, v)``,
the controller's own prediction over Δ) as the candidate Lyapunov function, evaluate on a
grid of the state box (levels, minus the set point; ``x = 0`` excluded)::

    c(x) = (J*(f(x, v*)) - J*(x)) / ||x||²

and report ``max c(x) = -c2`` (negative: ``J*`` decreases along the closed loop on the
grid, so it is a Lyapunov function there up to the grid's resolution), the worst state,
the share of points with ``c < 0`` and the throughput. The grid is cut into chunks of
flat indices, each chunk generated and evaluated in a worker process with the ADP's
vectorised evaluation (bit-identical to the online step); results merge
deterministically (ties go to the lowest grid index), so any number of workers gives the
same answer. The chunks run in local worker processes (multiprocessing) or as tasks of a
Dask cluster (``--scheduler``; :mod:`daemon.cluster`): one chunking, two executors.
``--setpoints`` certifies the design of every set point of a range, the designs computed
by tasks as well on a cluster.

The step at the successor ``f(x, v*)`` is half the work of ``c(x)``, and it is needed
only near the maximum: an upper bound of ``J*(f(x, v*))`` (one candidate's cost, one
prediction) settles every other state as negative and below the maximum
(:func:`~daemon.tools.certify_chunks.reduce_c`). The counts and the maximum are exactly those
of evaluating ``c`` everywhere.

The grid, the chunks, their evaluation and merge are :mod:`daemon.tools.certify_chunks`;
the Dask executor and the envelope :mod:`daemon.tools.certify_dask`; the command,
``tankd certify``, is :mod:`daemon.tools.certify_cli`.
"""

from __future__ import annotations

import math
import multiprocessing as mp
import time
from concurrent.futures import ProcessPoolExecutor
from typing import Any

from daemon.cluster import Progress
from daemon.config import ConfigError
from daemon.control.design_file import Design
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
from daemon.tools.certify_dask import certify_on_cluster

__all__ = ["certify", "setpoint_range"]


def certify(
    design: Design,
    grid: Grid,
    workers: int = 1,
    method: str = "ADP-1",
    progress: bool = False,
    chunk: int = CHUNK,
    client: Any = None,
) -> CertificateResult:
    """Evaluate ``c(x)`` over ``grid`` and reduce to the certificate.

    First the exact maximum over a sub-grid (:func:`~daemon.tools.certify_chunks.subgrid_max`), then
    every chunk through :func:`~daemon.tools.certify_chunks.reduce_c` with it, so that most states
    need no step at their successor. The chunks run in ``workers`` local processes, or as tasks of
    the Dask ``client``'s cluster: the same chunks and the same merge, so the same result.
    """
    if client is not None:
        return certify_on_cluster(client, design, grid, method, progress, chunk)
    if workers < 1:
        raise ConfigError(f"--workers {workers!r} is not allowed: use a number of processes >= 1")
    spans = list(grid.chunks(chunk))
    acc: list[Any] = new_tally()
    # compile in this process first: forked workers inherit the compiled kernels
    init_worker(design, grid, method)
    if workers == 1:
        t0 = time.perf_counter()
        bar = Progress(grid.size, "points", progress)
        reached = worker_subgrid_max()
        for a, b in spans:
            merge_chunk(acc, evaluate_chunk((a, b, reached)))
            bar.update(acc[0])
    else:
        ctx = mp.get_context("fork") if "fork" in mp.get_all_start_methods() else mp.get_context()
        with ProcessPoolExecutor(
            workers, mp_context=ctx, initializer=init_worker, initargs=(design, grid, method)
        ) as pool:
            # start the workers (and their compilation) before the clock starts
            list(pool.map(_noop, range(workers)))
            t0 = time.perf_counter()
            bar = Progress(grid.size, "points", progress)
            reached = worker_subgrid_max()
            for part in pool.map(evaluate_chunk, [(a, b, reached) for a, b in spans], chunksize=1):
                merge_chunk(acc, part)
                bar.update(acc[0])
    return certificate_result(design, grid, method, acc, time.perf_counter() - t0, workers)


def _noop(_: int) -> None:
    return None


def setpoint_range(spec: str) -> list[str]:
    """``H1=0.05:0.18:0.005`` -> ``["H1=0.05", "H1=0.055", ..., "H1=0.18"]`` (both ends
    included).
    """
    allowed = "a tank and a range 'Hk=FROM:TO:STEP' in metres, e.g. H1=0.05:0.18:0.005"
    try:
        name, rng = spec.split("=", 1)
        lo, hi, step = (float(v) for v in rng.split(":"))
    except ValueError:
        raise ConfigError(f"--setpoints {spec!r} is not allowed: {allowed}") from None
    if name.strip().upper() not in ("H1", "H2", "H3") or not (step > 0 and lo <= hi and lo > 0):
        raise ConfigError(
            f"--setpoints {spec!r} is not allowed: {allowed} (FROM > 0, FROM <= TO, STEP > 0)"
        )
    n = int(math.floor((hi - lo) / step + 1e-9)) + 1
    return [f"{name.strip().upper()}={round(lo + k * step, 9)!r}" for k in range(n)]
