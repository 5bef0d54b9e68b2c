"""The streaming statistics against independent references: brute-force percentiles and the
batch metrics."""

from __future__ import annotations

import bisect
import itertools
import math
import threading
from pathlib import Path

import numpy as np
import pytest
from test_loop import run_fast

from daemon.control.registry import make_controller
from daemon.metrics import TrackingSums, tracking_metrics
from daemon.metrics.histogram import Histogram, HistogramSet
from daemon.model import PlantParams, setpoint_from_spec

P = PlantParams()


def brute_percentile(values: list[float], q: float) -> float:
    """The nearest-rank percentile of the sorted values (the definition the histogram
    approximates)."""
    v = sorted(values)
    return v[max(1, math.ceil(q / 100.0 * len(v))) - 1]


def brute_edges(sub_bits: int, limit_us: int) -> list[int]:
    """The lower edges of the bins up to the one that holds ``limit_us``, built from the
    definition: 1 µs bins up to ``2**sub_bits``, then each power of two cut into
    ``2**(sub_bits - 1)`` equal bins."""
    edges = list(range(1 << sub_bits))
    octave = 1 << sub_bits
    while octave <= limit_us:  # up to the octave that holds the limit
        width = octave >> (sub_bits - 1)
        edges += [octave + j * width for j in range(1 << (sub_bits - 1))]
        octave <<= 1
    return edges


def brute_bins(values: list[float], sub_bits: int = 9, limit_us: int = 100_000_000) -> list[int]:
    """Counts per bin by searching the edges: negative values as 0, NaN left out, values at or
    above the limit in the limit's bin, the last."""
    edges = brute_edges(sub_bits, limit_us)
    last = bisect.bisect_right(edges, limit_us) - 1
    counts = [0] * (last + 1)
    for v in values:
        if v == v:
            us = int(v) if v > 0 else 0
            counts[last if us >= limit_us else bisect.bisect_right(edges, us) - 1] += 1
    return counts


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_histogram_percentiles_are_exact_to_the_bin_width(seed: int) -> None:
    rng = np.random.default_rng(seed)
    # a body of small values, a long tail over five decades, and some beyond the limit
    values = np.concatenate(
        [rng.exponential(30.0, 20_000), rng.lognormal(8.0, 2.0, 2_000), [2e8, 5e8]]
    ).tolist()
    h = Histogram(limit_us=100_000_000)
    for v in values:
        h.add(v)
    assert h.count == len(values) and h.max_us == max(values)
    assert h.bins.tolist() == brute_bins(values)
    for q in (1, 25, 50, 90, 99, 99.9, 99.99, 100):
        exact = brute_percentile(values, q)
        got = h.percentile(q)
        if exact >= h.limit_us:  # the last bin: the histogram answers with the exact maximum
            assert got == max(values)
            continue
        # the bin's lower edge: at most one bin width (1 µs below 1024, 2^-9 of the value above)
        # under
        width = max(1.0, exact / 2 ** (h.sub_bits - 1))
        assert exact - width <= got <= exact, (q, exact, got)


def test_histogram_bins_partition_the_integers() -> None:
    h = Histogram(limit_us=1 << 20)
    idx = [h._index(v) for v in range(1 << 20)]
    ref = brute_edges(h.sub_bits, h.limit_us)
    assert idx == [bisect.bisect_right(ref, v) - 1 for v in range(1 << 20)]
    assert idx[0] == 0 and all(
        b - a in (0, 1) for a, b in itertools.pairwise(idx)
    )  # monotone, no gaps
    edges = h.lower_edge(np.arange(idx[-1] + 1))
    first = {i: v for v, i in reversed(list(enumerate(idx)))}  # the smallest value of each bin
    assert edges.tolist() == [first[i] for i in range(idx[-1] + 1)]


def test_the_compiled_set_and_the_single_add_bin_as_the_brute_force() -> None:
    rng = np.random.default_rng(5)
    values = np.concatenate(
        [rng.exponential(30.0, 4_997), rng.lognormal(8.0, 2.5, 1_000), [-3.0, 0.0, 2e8]]
    )
    rng.shuffle(values)
    rows = values.reshape(-1, 5)
    hs = HistogramSet()
    singles = [Histogram() for _ in range(5)]
    for row in rows.tolist():
        row[2] = math.nan if row[2] < 5.0 else row[2]  # a cycle that did not compute
        hs.add(*row)
        for h, v in zip(singles, row):
            h.add(v)  # NaN: not counted, as in the set
    for j, (got, ref) in enumerate(zip(hs.hists, singles)):
        col = [v for v in rows[:, j].tolist() if j != 2 or v >= 5.0]
        assert got.bins.tolist() == ref.bins.tolist() == brute_bins(col)
        assert got.count == ref.count == len(col)
        assert got.max_us == ref.max_us == max(col)
        assert got.total_us == pytest.approx(sum(max(v, 0.0) for v in col))
        for q in (50, 99, 99.9):
            exact = brute_percentile(col, q)
            width = max(1.0, exact / 2 ** (got.sub_bits - 1))
            assert exact - width <= got.percentile(q) <= max(exact, 0.0), (j, q)
    win = hs.hists[0].since(hs.hists[0].copy())  # a copy is frozen, the set's row is not
    assert win.count == 0 and hs.hists[0].count == len(rows)


def test_histogram_windows_and_empty() -> None:
    h = Histogram()
    assert math.isnan(h.percentile(50)) and math.isnan(h.summary("x")["x_max"])
    for v in range(100):
        h.add(float(v))
    mark = h.copy()
    for v in range(300, 400):
        h.add(float(v))
    win = h.since(mark)
    assert win.count == 100 and win.percentile(50) == brute_percentile(list(range(300, 400)), 50)
    assert win.max_us == 399.0 and h.count == 200


def test_histogram_read_while_another_thread_records() -> None:
    h = Histogram()
    stop = threading.Event()

    def writer() -> None:
        v = 0
        while not stop.is_set():
            h.add(float(v % 5000))
            v += 1

    th = threading.Thread(target=writer)
    th.start()
    try:
        for _ in range(200):
            p50, p99 = h.percentiles([50, 99])
            assert (math.isnan(p50) and math.isnan(p99)) or 0 <= p50 <= p99 <= 5000
    finally:
        stop.set()
        th.join()


def test_tracking_sums_equal_the_batch_metrics_on_random_rows() -> None:
    rng = np.random.default_rng(7)
    n = 5000
    h = rng.uniform(0.0, 0.3, (n, 3))
    h[rng.integers(0, n, 40), rng.integers(0, 3, 40)] = np.nan  # failed readings
    ref = np.repeat(rng.uniform(0.05, 0.25, (5, 3)), n // 5, axis=0)
    u = rng.uniform(0.54, 1.0, n)
    u[rng.integers(0, n, 100)] = np.nan  # pump stopped
    u[1000:1200] = 0.75  # a stretch without input changes
    sums = TrackingSums()
    for i in range(n):
        sums.add(tuple(h[i]), tuple(ref[i]), float(u[i]))
    batch, stream = tracking_metrics(h, ref, u), sums.metrics()
    assert stream.keys() == batch.keys()
    for key in batch:
        assert stream[key] == pytest.approx(batch[key], rel=1e-9, abs=1e-15), key
    assert TrackingSums().metrics() == {}


@pytest.mark.slow
def test_the_loops_summary_equals_the_batch_metrics_of_its_records(fmu_path: Path) -> None:
    """A real FMU run with a set point change: the summary's running sums against the records'
    batch metrics."""
    ctrl = make_controller("ADP-2", {}, P)
    first, second = setpoint_from_spec("H1=0.10", P), setpoint_from_spec("H1=0.11", P)
    for ref in (first, second):
        ctrl.prepare(ref)
    result, sink, _ = run_fast(
        fmu_path,
        ctrl,
        30.0,
        setpoints=[(0.0, first), (10.0, second)],
        noise_std=0.001,
        h0=list(first.h),
    )
    steps = sink.steps
    h = np.array([r["h_true"] for r in steps], dtype=float)
    h_ref = np.array([r["h_ref"] for r in steps], dtype=float)
    u = np.array([math.nan if r["u"] is None else r["u"] for r in steps])
    batch = tracking_metrics(h, h_ref, u)
    assert batch["steps"] == 3000 and batch["ise"] > 0 and batch["tv_u"] > 0
    for key, value in batch.items():
        assert result.metrics[key] == pytest.approx(value, rel=1e-9, abs=1e-15), key


def _resident_pages(a: np.ndarray) -> tuple[int, int]:
    """(resident, all) pages of ``a``'s buffer, as the kernel's page tables say (mincore)."""
    import ctypes
    import mmap

    libc = ctypes.CDLL(None, use_errno=True)
    page = mmap.PAGESIZE
    addr = a.__array_interface__["data"][0]
    start = addr - addr % page
    n = (addr + a.nbytes - start + page - 1) // page
    vec = (ctypes.c_ubyte * n)()
    libc.mincore.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_void_p]
    assert libc.mincore(ctypes.c_void_p(start), ctypes.c_size_t(n * page), vec) == 0
    return sum(v & 1 for v in vec), n


def test_histogram_set_pages_are_resident_from_the_start() -> None:
    # the loop's histograms (200 kB, mapped lazily): every page in memory before the first
    # cycle, so that no value faults one in later and the RSS does not creep
    hs = HistogramSet()
    resident, pages = _resident_pages(hs.bins)
    assert pages >= 40
    assert resident == pages


def test_a_failed_first_reading_leaves_the_step_response_defined() -> None:
    """A step whose reading failed has NaN levels; the response is read from the readings there
    are: known answer, levels 0.05 m from the second step and 0.10 m from the sixth, set point
    0.10 m, so settled at t = 5 s, no overshoot, and no warning on the way."""
    import warnings

    from daemon.metrics import step_responses

    t = np.arange(10.0)
    h = np.full((10, 3), 0.10)
    h[0] = np.nan
    h[1:5] = 0.05
    h[7, 1] = np.nan  # a failed reading counts as outside the band: settled from t = 8 s
    h_ref = np.full((10, 3), 0.10)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        settled_then_lost = step_responses(t, h, h_ref)
        h[7, 1] = 0.10
        (response,) = step_responses(t, h, h_ref)
    assert response["from"] == [0.05, 0.05, 0.05] and response["settling_time_s"] == 5.0
    assert response["overshoot_m"] == 0.0 and response["overshoot_pct"] == 0.0
    assert settled_then_lost[0]["settling_time_s"] == 8.0
