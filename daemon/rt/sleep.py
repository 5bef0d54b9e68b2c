"""Sleeping to absolute deadlines for the real-time loop thread: ``clock_nanosleep`` and a spin.

A Python thread woken by the kernel comes back late by the kernel's wake-up latency plus
the wait for the interpreter lock; :class:`AbsoluteSleeper` sleeps to a little before each
deadline (``TIMER_ABSTIME`` on the monotonic clock, so that the period never drifts) and
spins the rest, and can learn the spin that the host needs (bench/loop_timing.py measures
it). A :class:`Rehearsal` runs the compute once on the last state in the last part of the
wait: the host lets code go cold while the thread sleeps, and only running it again warms it.
"""

from __future__ import annotations

import contextlib
import ctypes
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from daemon import sched

__all__ = ["AbsoluteSleeper", "EARLY_MARGIN_NS", "MAX_LEARNED_SPIN_NS", "Rehearsal"]

#: the least time before the deadline for which the sleeper runs the early hook (ns): a hook
#: that would not end well before the deadline is left to the cycle itself
EARLY_MARGIN_NS = 50_000

#: the most spin the adaptive tick learns: a wake-up later than this is a descheduled thread
#: or a held interpreter lock, which a longer spin does not cure (bench/loop_timing.py)
MAX_LEARNED_SPIN_NS = 300_000


class Rehearsal:
    """Runs a rehearsal (the compute's warm-up) before a deadline only when it ends before it.

    The sleeper wakes :attr:`budget_ns` earlier than its spin alone would have it, so that
    the rehearsal fits. :meth:`run` times each rehearsal; the budget is the 95th percentile
    of the last completed :data:`WINDOW` rehearsals plus a quarter (during the first window,
    while the cost is unknown, the longest seen so far): a rehearsal that the host
    preempted now and then does not make the thread wake milliseconds early. A wake-up too
    late for the budget skips the rehearsal (counted in :attr:`skipped`), so that the cycle
    does not start later for it.
    """

    #: rehearsals per update of the budget
    WINDOW = 100

    def __init__(self, action: Callable[[], object], budget_ns: int = 200_000) -> None:
        self.action = action
        self.budget_ns = int(budget_ns)
        self.runs = 0
        self.skipped = 0
        self._costs = [0] * self.WINDOW

    def run(self, deadline_ns: int) -> None:
        """Rehearse now if the budget ends before ``deadline_ns`` (monotonic ns)."""
        t0 = time.monotonic_ns()
        if t0 + self.budget_ns > deadline_ns:
            self.skipped += 1
            return
        self.action()
        cost = time.monotonic_ns() - t0
        n = self.runs
        self.runs = n + 1
        self._costs[n % self.WINDOW] = cost
        if self.runs < self.WINDOW:
            self.budget_ns = max(self.budget_ns, cost)
        elif self.runs % self.WINDOW == 0:
            p95 = sorted(self._costs)[(self.WINDOW * 95) // 100]
            self.budget_ns = p95 + p95 // 4


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


class AbsoluteSleeper:
    """Sleeps to absolute monotonic deadlines (``clock_nanosleep(TIMER_ABSTIME)``), then spins.

    Call :meth:`enter_thread` once in the thread that sleeps: it lowers that thread's timer
    slack (default 50 µs on Linux) to 1 ns. Without libc's ``clock_nanosleep`` it falls back
    to ``time.sleep`` of the remaining time, which the spin then corrects.

    Adaptive spin (``target_ns`` given): every sleep measures its wake-up latency (from the
    time it asked to wake, with the interpreter lock taken back); after each
    :data:`LEARN_WINDOW` sleeps the spin becomes the window's 99th percentile of that
    latency minus ``target_ns`` (never below 0, never above ``max_spin_ns``): the least
    spin, hence the least CPU, for which 99 % of the cycles start within ``target_ns`` of
    their deadline on the host as it is now.
    """

    #: sleeps per adaptation of the spin (10 s at 100 Hz)
    LEARN_WINDOW = 1000

    _CLOCK_MONOTONIC = 1
    _TIMER_ABSTIME = 1
    _PR_SET_TIMERSLACK = 29

    def __init__(self, spin_ns: int, target_ns: int | None = None, max_spin_ns: int = 0) -> None:
        self.spin_ns = int(spin_ns)
        self.target_ns = target_ns
        self.max_spin_ns = int(max_spin_ns) if max_spin_ns else self.spin_ns
        self._wake: list[int] = [0] * self.LEARN_WINDOW
        self._n = 0
        self._libc: Any = None
        try:
            libc = sched.libc()
            fn = libc.clock_nanosleep  # AttributeError: no C library, or one without it
            fn.argtypes = [
                ctypes.c_int,
                ctypes.c_int,
                ctypes.POINTER(_Timespec),
                ctypes.POINTER(_Timespec),
            ]
            fn.restype = ctypes.c_int
            self._libc = libc
            self._sleep_abs = fn
        except AttributeError:
            self._libc = None
        self._ts = _Timespec()

    def enter_thread(self, priority: int = 0) -> str | None:
        """Prepare the calling thread; returns a warning text when ``priority`` could not be set."""
        if self._libc is not None:
            with contextlib.suppress(AttributeError):  # a libc without prctl
                self._libc.prctl(self._PR_SET_TIMERSLACK, ctypes.c_ulong(1), 0, 0, 0)
        return sched.fifo(priority) if priority else None

    def sleep_until(
        self,
        deadline_ns: int,
        rehearsal: Rehearsal | None = None,
        early: Callable[[], object] | None = None,
    ) -> None:
        """Return at (just after) monotonic time ``deadline_ns``; with a ``rehearsal``, wake its
        budget earlier and run it (if it fits) before the spin. ``early`` (if given) runs
        after the rehearsal, in the time the thread would otherwise spin, when at least
        :data:`EARLY_MARGIN_NS` are left: work the cycle would do anyway, done where it
        costs no more CPU than the spin it replaces."""
        lead = 0 if rehearsal is None else self._lead(rehearsal.budget_ns)
        target = deadline_ns - self.spin_ns - lead
        now = time.monotonic_ns()
        if target > now:
            if self._libc is not None:
                ts = self._ts
                ts.tv_sec, ts.tv_nsec = divmod(target, 1_000_000_000)
                while (
                    self._sleep_abs(self._CLOCK_MONOTONIC, self._TIMER_ABSTIME, ts, None) == 4
                ):  # EINTR
                    pass
            else:
                time.sleep((target - now) / 1e9)
            if self.target_ns is not None:
                self._learn(time.monotonic_ns() - target)
        if rehearsal is not None:
            rehearsal.run(deadline_ns)
        if early is not None and time.monotonic_ns() + EARLY_MARGIN_NS < deadline_ns:
            early()
        while time.monotonic_ns() < deadline_ns:
            pass

    def _lead(self, budget_ns: int) -> int:
        """How much earlier than the spin alone to wake for a rehearsal of ``budget_ns``.

        The rehearsal runs once the thread is back, so the wake-up must leave it its
        budget: a learned spin lets wake-ups come up to ``target_ns`` late, so the lead is
        the budget plus that target (a fixed spin: the budget alone). A lead that shared
        the target with the spin cost less CPU but, measured side by side, let the
        rehearsal's own tail into the cycles' lateness.
        """
        return budget_ns + (self.target_ns or 0)

    def _learn(self, wake_ns: int) -> None:
        n = self._n
        self._wake[n % self.LEARN_WINDOW] = wake_ns
        self._n = n + 1
        if self._n % self.LEARN_WINDOW == 0:
            assert self.target_ns is not None
            p99 = float(np.percentile(self._wake, 99))
            self.spin_ns = int(min(max(0.0, p99 - self.target_ns), self.max_spin_ns))
