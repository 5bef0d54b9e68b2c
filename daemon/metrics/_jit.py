"""The binning of the duration histograms, compiled once for every caller.

:class:`daemon.metrics.histogram.Histogram` keeps durations in log-linear bins;
:func:`bin_index` is the one definition of which bin a value falls in. :func:`add_value`
records one value in one histogram (what :meth:`~daemon.metrics.histogram.Histogram.add`
calls), and :func:`add_cycle` records the loop's five durations of a cycle (lateness, read,
compute, write, read + write) in the five rows of a
:class:`~daemon.metrics.histogram.HistogramSet` in one call, which costs less than five
calls from the interpreter.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numpy.typing import NDArray

from daemon._jitcache import ENABLED as JIT_CACHE

__all__ = ["ACC_COUNT", "ACC_MAX", "ACC_TOTAL", "bin_index", "add_value", "add_cycle"]

#: the accumulators of a histogram: values counted, the largest, their sum (µs)
ACC_COUNT, ACC_MAX, ACC_TOTAL = 0, 1, 2


@numba.njit(cache=JIT_CACHE)
def bin_index(v: int, sub_bits: int) -> int:
    """The bin of the whole number of microseconds ``v >= 0``, with no upper limit.

    Below ``2**sub_bits`` each value has its own bin; above, each power of two is split
    into ``2**(sub_bits - 1)`` equal bins.
    """
    lin = 1 << sub_bits
    if v < lin:
        return v
    n = 0  # v's bit length
    x = v
    while x:
        n += 1
        x >>= 1
    m = n - sub_bits
    half = 1 << (sub_bits - 1)
    return lin + (m - 1) * half + ((v >> m) - half)


@numba.njit(cache=JIT_CACHE)
def add_value(
    bins: NDArray[np.int64], acc: NDArray[np.float64], us: float, sub_bits: int, limit_us: int
) -> None:
    """One duration ``us`` into the histogram ``bins``, ``acc`` (negative: 0; NaN: not counted).

    Values at or above ``limit_us`` go to the last bin.
    """
    if math.isnan(us):
        return
    v = 0
    if us > 0.0:
        v = int(us)
        acc[ACC_TOTAL] += us
        if us > acc[ACC_MAX]:
            acc[ACC_MAX] = us
    i = bin_index(v, sub_bits) if v < limit_us else bins.shape[0] - 1
    bins[i] += 1
    acc[ACC_COUNT] += 1.0


@numba.njit(cache=JIT_CACHE)
def add_cycle(
    bins: NDArray[np.int64],
    acc: NDArray[np.float64],
    sub_bits: int,
    limit_us: int,
    v0: float,
    v1: float,
    v2: float,
    v3: float,
    v4: float,
) -> None:
    """One cycle's five durations (µs) into rows 0..4 of ``bins`` and ``acc`` (NaN: none)."""
    add_value(bins[0], acc[0], v0, sub_bits, limit_us)
    add_value(bins[1], acc[1], v1, sub_bits, limit_us)
    add_value(bins[2], acc[2], v2, sub_bits, limit_us)
    add_value(bins[3], acc[3], v3, sub_bits, limit_us)
    add_value(bins[4], acc[4], v4, sub_bits, limit_us)
