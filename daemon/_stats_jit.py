"""The loop's per-cycle statistics in one compiled call: every time histogram of a cycle at once.

The loop adds five durations a cycle (lateness, read, compute, write, read + write) to the
log-linear histograms of :class:`daemon.metrics.Histogram`; one compiled call for all five
costs less than five interpreted :meth:`~daemon.metrics.Histogram.add` calls. The binning
is that method's, written here once more for the compiled code; tests check the two agree.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numpy.typing import NDArray

from daemon._jitcache import ENABLED as JIT_CACHE

__all__ = ["ACC_COUNT", "ACC_MAX", "ACC_TOTAL", "add_row", "add_cycle"]

#: the columns of the accumulator rows: values counted, the largest, their sum (µs)
ACC_COUNT, ACC_MAX, ACC_TOTAL = 0, 1, 2


@numba.njit(cache=JIT_CACHE)
def add_row(
    bins: NDArray[np.int64],
    acc: NDArray[np.float64],
    row: int,
    us: float,
    sub_bits: int,
    limit_us: int,
) -> None:
    """One duration ``us`` into histogram ``row`` (negative: 0; NaN: not counted)."""
    if math.isnan(us):
        return
    lin = 1 << sub_bits
    half = 1 << (sub_bits - 1)
    v = 0
    if us > 0.0:
        v = int(us)
        acc[row, ACC_TOTAL] += us
        if us > acc[row, ACC_MAX]:
            acc[row, ACC_MAX] = us
    if v < lin:
        i = v
    elif v < limit_us:
        n = 0  # v's bit length
        x = v
        while x:
            n += 1
            x >>= 1
        m = n - sub_bits
        i = lin + (m - 1) * half + ((v >> m) - half)
    else:
        i = bins.shape[1] - 1
    bins[row, i] += 1
    acc[row, ACC_COUNT] += 1.0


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
    add_row(bins, acc, 0, v0, sub_bits, limit_us)
    add_row(bins, acc, 1, v1, sub_bits, limit_us)
    add_row(bins, acc, 2, v2, sub_bits, limit_us)
    add_row(bins, acc, 3, v3, sub_bits, limit_us)
    add_row(bins, acc, 4, v4, sub_bits, limit_us)
