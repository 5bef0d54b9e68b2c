"""When the loop's cycles run: the tick sources, the thread they run in, and the plant clock.

Cycle ``n`` is due at the absolute deadline ``t0 + n*Ts`` on the monotonic clock
(:class:`Deadlines`). asyncio's own timers wake too late for 100 Hz (epoll takes
millisecond timeouts), so the real-time cycle (:class:`RealTime`) runs in a dedicated
thread (:func:`start_thread`) that sleeps to each deadline with
``clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME)`` (timer slack lowered to 1 ns for that
thread) and spins the last ``spin_us`` (adaptive by default: see
:class:`~daemon.rt.sleep.AbsoluteSleeper`). With ``warm`` (the default) it wakes a learned
budget earlier still and rehearses the compute on the last cycle's input
(:meth:`Controller.warm <daemon.control.base.Controller.warm>`;
:class:`~daemon.rt.sleep.Rehearsal`), skipped when it would not end before the deadline:
the host lets that code go cold while the thread sleeps.

A cycle that ends after the next deadline is an overrun: the missed ticks are skipped
keeping the phase (never a burst of catch-up cycles), and the loop counts and logs it.
``tick = "asyncio"`` runs the same cycle on the event loop with ``asyncio.sleep``
(:class:`OnEventLoop`, the naive tick, kept to measure against); ``fast`` runs without
sleeping on virtual time (:func:`virtual`).

The tick sources drive any loop that meets :class:`Ticked`, so they know nothing of the
cycle's stages, and the loop only chooses among them.
"""

from __future__ import annotations

import asyncio
import logging
import math
import threading
import time
from collections.abc import Callable, Iterator
from typing import Protocol

from daemon import sched
from daemon.rt.result import RunResult
from daemon.rt.settings import LoopSettings
from daemon.rt.sleep import MAX_LEARNED_SPIN_NS, AbsoluteSleeper, Rehearsal

__all__ = [
    "Ticked",
    "Deadlines",
    "RealTime",
    "OnEventLoop",
    "virtual",
    "Runs",
    "start_thread",
    "EXACT_CLOCK_S",
    "exact_clock",
]

log = logging.getLogger(__name__)

#: plant times below this (s) have a float product ``tick * period`` within half a nanosecond of
#: ``tick * ns / 10**9``: the period's own rounding (2**-53 of it, so at most 2**-32 s over the
#: product) and the product's (half an ulp, at most 2**-33 s) add up to less than 5e-10 s
EXACT_CLOCK_S = 2.0**21


def exact_clock(period: float) -> tuple[int, int]:
    """``(ns, ticks)``: the period in whole nanoseconds, if it is the double nearest to such a
    whole number, and the ticks below :data:`EXACT_CLOCK_S` of plant time; else ``(0, 0)``.

    For such a period and tick ``n`` below that bound, ``round(n * period, 9)`` is the double
    nearest to the decimal ``n * ns / 10**9`` (the product is within half a nanosecond of it),
    which is what the integer division ``n * ns / 1_000_000_000`` gives.
    """
    ns = round(period * 1e9)
    if ns <= 0 or ns / 1e9 != period:
        return 0, 0
    return ns, math.ceil(EXACT_CLOCK_S / period)


class Ticked(Protocol):
    """What a tick source drives (:class:`daemon.rt.loop.ControlLoop` meets it)."""

    settings: LoopSettings
    period: float
    #: the tick due next (a skipped tick counts)
    tick: int
    #: the spin in force (µs), None off the real-time thread
    spin_us: float | None
    #: run by the real-time tick in the spin before each deadline (None: nothing)
    early_boundary: Callable[[], None] | None

    def cycle(self, lateness_us: float) -> None:
        """Run the cycle of tick :attr:`tick`, woken ``lateness_us`` after its deadline."""
        ...

    def finished(self) -> bool:
        """Whether the run is over (no more ticks)."""
        ...

    def skip(self, missed: int, late_ns: int) -> None:
        """After an overrun of ``late_ns`` past the next deadline: count and log it, and pass
        the ``missed`` ticks (:attr:`tick` moves past them)."""
        ...


class Deadlines:
    """The real-time ticks of one run: iterating yields each cycle's deadline (monotonic ns)
    for the caller to sleep to; the caller stamps :attr:`woke_ns` as it wakes (before anything
    else, so that the lateness is the wake-up's alone); then the cycle runs with its lateness
    and the ticks an overrun missed are skipped, keeping the phase."""

    def __init__(self, loop: Ticked) -> None:
        self.loop = loop
        #: when the tick woke for the cycle due now (monotonic ns)
        self.woke_ns = 0

    def __iter__(self) -> Iterator[int]:
        loop = self.loop
        period_ns = round(loop.period * 1e9)
        t0 = time.monotonic_ns() + period_ns
        while not loop.finished():
            deadline = t0 + loop.tick * period_ns
            yield deadline
            loop.cycle((self.woke_ns - deadline) / 1000.0)
            loop.tick += 1
            end_ns = time.monotonic_ns()
            due = t0 + loop.tick * period_ns
            if end_ns > due:
                loop.skip((end_ns - t0) // period_ns + 1 - loop.tick, end_ns - due)


class RealTime:
    """Real time in the calling thread: sleep to each deadline, spin, rehearse.

    Built before the run starts: it makes the sleeper (a learned spin for ``spin_us = -1``,
    else the fixed one), raises the calling thread to ``loop.realtime_priority`` (a warning
    when it cannot) and, with ``warm``, prepares the :class:`~daemon.rt.sleep.Rehearsal` of
    ``rehearse``; calling it runs the ticks.
    """

    def __init__(self, loop: Ticked, rehearse: Callable[[], None]) -> None:
        s = loop.settings
        if s.spin_us < 0:  # adaptive: start at the earlier fixed default, learn from there
            sleeper = AbsoluteSleeper(
                150_000,
                target_ns=round(s.lateness_target_us * 1000),
                max_spin_ns=min(round(loop.period * 1e9 / 2), MAX_LEARNED_SPIN_NS),
            )
        else:
            sleeper = AbsoluteSleeper(round(s.spin_us * 1000))
        loop.spin_us = sleeper.spin_ns / 1000.0
        warning = sleeper.enter_thread(s.realtime_priority)
        if warning:
            log.warning(warning)
        self.loop = loop
        self.sleeper = sleeper
        #: the compute's rehearsal before each deadline (None without ``warm``)
        self.rehearsal = Rehearsal(rehearse) if s.warm else None

    def __call__(self) -> None:
        loop, sleeper, rehearsal = self.loop, self.sleeper, self.rehearsal
        deadlines = Deadlines(loop)
        for deadline in deadlines:
            sleeper.sleep_until(deadline, rehearsal, loop.early_boundary)
            deadlines.woke_ns = time.monotonic_ns()
            loop.spin_us = sleeper.spin_ns / 1000.0


class OnEventLoop:
    """Real time on the event loop with ``asyncio.sleep`` to each deadline (the naive tick).

    Built before the run starts: it raises the event loop's thread to
    ``loop.realtime_priority``, the same chance as the thread tick, until :meth:`restore`.
    """

    def __init__(self, loop: Ticked) -> None:
        self.loop = loop
        self._scheduling = sched.current()
        warning = AbsoluteSleeper(0).enter_thread(loop.settings.realtime_priority)
        if warning:
            log.warning(warning)

    async def __call__(self) -> None:
        deadlines = Deadlines(self.loop)
        for deadline in deadlines:
            await asyncio.sleep(max(0.0, (deadline - time.monotonic_ns()) / 1e9))
            deadlines.woke_ns = time.monotonic_ns()

    def restore(self) -> None:
        """The event loop's thread back on the scheduling it had."""
        self._scheduling.restore()


def virtual(loop: Ticked) -> None:
    """Virtual time: no sleeping, lateness 0 (each tick advances a simulated plant by Ts)."""
    while not loop.finished():
        loop.cycle(0.0)
        loop.tick += 1


class Runs(Protocol):
    """A loop that runs in real time or on virtual time (:class:`daemon.rt.loop.ControlLoop`)."""

    settings: LoopSettings

    def run_thread(self) -> RunResult:
        """Real time in the calling thread."""
        ...

    def run_fast(self) -> RunResult:
        """Virtual time."""
        ...


def start_thread(loop: Runs, done: Callable[[RunResult], object]) -> threading.Thread:
    """Run ``loop`` (real time or fast, per its settings) in a dedicated thread; then call
    ``done(result)``."""

    def main() -> None:
        sched.name_thread()
        done(loop.run_fast() if loop.settings.fast else loop.run_thread())

    th = threading.Thread(target=main, name="tankd-loop", daemon=True)
    th.start()
    return th
