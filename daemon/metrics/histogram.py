"""Durations in fixed log-linear bins (HDR-style): memory independent of a run's length, the
percentiles exact to the bin width; the loop's five histograms filled by one compiled call
per cycle (:mod:`daemon.metrics._jit`)."""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any

import numpy as np

from daemon.metrics import _jit as _stats_jit

__all__ = ["Histogram", "HistogramSet"]


class Histogram:
    """Durations in microseconds in fixed log-linear bins (HDR-style), with the exact maximum.

    Values below ``2**sub_bits`` µs get 1 µs bins; above, each power of two is split into
    ``2**(sub_bits - 1)`` equal bins, so a bin is never wider than ``2**(1 - sub_bits)`` of
    its value. Values at or above ``limit_us`` share the last bin. A percentile is the
    lower edge of the bin that holds it (the exact maximum when that is the last non-empty
    bin), so it is exact to the bin width. :meth:`add` is one compiled call (the binning
    of :mod:`daemon.metrics._jit`); the percentiles read a copy of the bins, so another thread
    may read while the loop records (at worst one value behind).
    """

    def __init__(
        self,
        limit_us: int = 100_000_000,
        sub_bits: int = 9,
        bins: np.ndarray | None = None,
        acc: np.ndarray | None = None,
    ) -> None:
        self.sub_bits = sub_bits
        self._lin = 1 << sub_bits
        self._half = 1 << (sub_bits - 1)
        self.limit_us = int(limit_us)
        self._nbins = self._index(self.limit_us) + 1
        #: the counts per bin; ``bins`` and ``acc`` given: rows of a :class:`HistogramSet`'s
        #: arrays, which its compiled call fills for all its histograms at once
        self.bins = np.zeros(self._nbins, dtype=np.int64) if bins is None else bins
        #: the count, the maximum and the sum (µs), as floats
        self.acc = np.zeros(3) if acc is None else acc
        if self.bins.shape != (self._nbins,) or self.acc.shape != (3,):
            raise ValueError(f"a histogram needs {self._nbins} bins and 3 accumulators")
        #: the accumulators as a memoryview: the properties read them through it, faster than
        #: through numpy's indexing (typed Any: typeshed types its items as int, these are
        #: float64)
        self._acc: Any = self.acc.data
        # compile (or load) the kernel now, not at the first add (a timed thread, say): NaN
        # adds nothing
        self.add(math.nan)

    @property
    def count(self) -> int:
        """How many values were recorded."""
        return int(self._acc[_stats_jit.ACC_COUNT])

    @property
    def max_us(self) -> float:
        """The largest value recorded (µs; 0 when none)."""
        return float(self._acc[_stats_jit.ACC_MAX])

    @property
    def total_us(self) -> float:
        """The sum of the values recorded (µs; negative ones count as 0)."""
        return float(self._acc[_stats_jit.ACC_TOTAL])

    def _index(self, v: int) -> int:
        """The bin of ``v`` µs (a whole number >= 0), ignoring the limit."""
        return int(_stats_jit.bin_index(v, self.sub_bits))

    def lower_edge(self, i: int | np.ndarray) -> np.ndarray:
        """The smallest value (µs) that lands in bin ``i``."""
        i = np.asarray(i, dtype=np.int64)
        j = i - self._lin
        m = np.maximum(j // self._half + 1, 1)
        high = (j % self._half + self._half) << m
        return np.where(i < self._lin, i, high)

    def add(self, us: float) -> None:
        """Record one duration (µs); negative values count as 0, NaN is not counted.

        One compiled call (:func:`daemon.metrics._jit.add_value`), the binning of the loop's
        :class:`HistogramSet`.
        """
        _stats_jit.add_value(self.bins, self.acc, float(us), self.sub_bits, self.limit_us)

    def copy(self) -> Histogram:
        """A frozen copy (for windows: ``later.since(earlier)``)."""
        h = Histogram(self.limit_us, self.sub_bits, self.bins.copy(), self.acc.copy())
        h.acc[_stats_jit.ACC_COUNT] = float(h.bins.sum())
        return h

    def since(self, earlier: Histogram) -> Histogram:
        """The values recorded after ``earlier`` (a :meth:`copy` of this histogram); the maximum
        is the bin's edge."""
        h = self.copy()
        h.bins -= earlier.bins
        h.acc[_stats_jit.ACC_COUNT] = float(h.bins.sum())
        h.acc[_stats_jit.ACC_TOTAL] = self.total_us - earlier.total_us
        nz = np.flatnonzero(h.bins)
        h.acc[_stats_jit.ACC_MAX] = float(
            self.max_us if self.max_us > earlier.max_us or not len(nz) else self.lower_edge(nz[-1])
        )
        return h

    def percentiles(self, qs: Iterable[float]) -> list[float]:
        """The ``q``-th percentiles (0..100) in µs, to the bin; NaN when empty.

        One pass over the bins (their running sum), so that a reader on another thread
        holds the interpreter lock briefly.
        """
        qs = list(qs)
        cum = np.cumsum(self.bins)  # a consistent copy: the writer may add meanwhile
        n = int(cum[-1])
        if n == 0:
            return [math.nan] * len(qs)
        ranks = [max(1, math.ceil(q / 100.0 * n)) for q in qs]
        idx = np.searchsorted(cum, ranks)
        last = int(np.searchsorted(cum, n))  # the last non-empty bin
        edges = self.lower_edge(idx).tolist()
        return [float(self.max_us) if i >= last else float(e) for i, e in zip(idx.tolist(), edges)]

    def percentile(self, q: float) -> float:
        """The ``q``-th percentile (0..100) in µs, to the bin; NaN when empty."""
        return self.percentiles([q])[0]

    def summary(self, prefix: str) -> dict[str, float]:
        """p50, p99, p99.9 and max under ``<prefix>_p50`` etc."""
        p50, p99, p999 = self.percentiles([50, 99, 99.9])
        return {
            f"{prefix}_p50": p50,
            f"{prefix}_p99": p99,
            f"{prefix}_p99_9": p999,
            f"{prefix}_max": float(self.max_us) if self.count else math.nan,
        }


class HistogramSet:
    """:data:`SIZE` :class:`Histogram` whose bins are the rows of one array, filled by one
    compiled call per cycle (:meth:`add`): the loop's histograms, cheaper than five
    :meth:`Histogram.add` calls. Each histogram in :attr:`hists` reads (percentiles, copies)
    as any other.
    """

    #: the histograms of a set: one per duration of a cycle (the compiled add takes five)
    SIZE = 5

    def __init__(self, limit_us: int = 100_000_000, sub_bits: int = 9) -> None:
        nbins = Histogram(limit_us, sub_bits)._nbins
        self.bins = np.zeros((self.SIZE, nbins), dtype=np.int64)
        # written once, so that its pages are resident now: a block this large is mapped
        # lazily, and each page would otherwise be faulted in inside the cycle whose value
        # first lands on it (rare lateness values: an RSS that creeps for hours)
        self.bins.fill(0)
        self.acc = np.zeros((self.SIZE, 3))
        self.hists = tuple(
            Histogram(limit_us, sub_bits, self.bins[i], self.acc[i]) for i in range(self.SIZE)
        )
        self._sub_bits, self._limit_us = sub_bits, int(limit_us)
        # compile (or load) the kernel now, not in the loop's first cycle: NaN adds nothing
        self.add(math.nan, math.nan, math.nan, math.nan, math.nan)

    def add(self, v0: float, v1: float, v2: float, v3: float, v4: float) -> None:
        """One value (µs) into each histogram, in the order of :attr:`hists` (NaN: none)."""
        _stats_jit.add_cycle(
            self.bins, self.acc, self._sub_bits, self._limit_us, v0, v1, v2, v3, v4
        )
