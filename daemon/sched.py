"""Real-time scheduling of the daemon's threads: the loop's, and the others' below it.

The loop thread runs at SCHED_FIFO ``loop.realtime_priority``, but its Python needs the
interpreter lock, and the daemon's other Python threads take that lock too: the event loop
answering clients, the recorder's writer handing each message to the MCAP file and to the
live view. An ordinary (SCHED_OTHER) thread that holds the lock can be preempted by any
process of the host for a whole time slice, and the loop then waits for the lock that long,
whatever its own priority. At SCHED_FIFO just below the loop (``loop.threads_priority``),
such a holder is preempted only by the loop and by other real-time work: it runs on, drops
the lock within the switch interval, and the loop goes on.

The service puts its own (main) thread there before it starts the recorder, the listeners
and the loop, so that every thread it starts inherits the policy (POSIX threads inherit
their creator's scheduling by default), and restores it when the run ends. Threads that do
long computations (a re-design on the estimated model) drop back to ordinary scheduling
with :func:`ordinary`, so that they cannot take a core from the rest of the host.

The service's busy threads also fault their C heap in when they start
(:func:`reserve_heap`, ``service.heap_reserve_kb``), as a real-time process does, and
both of the daemon's processes touch their Python object arenas once they are built
(:func:`reserve_objects`, ``service.object_reserve_kb``).
"""

from __future__ import annotations

import contextlib
import functools
import os
import threading
from dataclasses import dataclass
from typing import Any

__all__ = [
    "Scheduling",
    "current",
    "fifo",
    "libc",
    "name_thread",
    "ordinary",
    "pool_thread",
    "reserve_heap",
    "reserve_objects",
]

#: prctl's option that names the calling thread (Linux; at most 15 bytes)
_PR_SET_NAME = 15


@dataclass(frozen=True)
class Scheduling:
    """A thread's scheduling policy and priority, to restore later."""

    policy: int
    priority: int

    def restore(self) -> None:
        """Give the calling thread this policy again."""
        os.sched_setscheduler(0, self.policy, os.sched_param(self.priority))


def current() -> Scheduling:
    """The calling thread's scheduling."""
    return Scheduling(os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)


def fifo(priority: int) -> str | None:
    """Put the calling thread at SCHED_FIFO ``priority``; a warning text if not granted."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError as exc:
        return (
            f"SCHED_FIFO priority {priority} not granted ({exc}); running with the normal scheduler"
        )
    return None


def ordinary() -> None:
    """Put the calling thread back on the ordinary scheduler (a no-op where it already is)."""
    if os.sched_getscheduler(0) != os.SCHED_OTHER:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


@functools.cache
def libc() -> Any:
    """The C library through ctypes (``errno`` kept), loaded once for every call the daemon
    makes into it (``prctl``, the loop's ``clock_nanosleep``); None where it cannot be
    loaded."""
    import ctypes
    import ctypes.util

    try:
        return ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
    except OSError:
        return None


def name_thread() -> None:
    """Give the calling thread's Python name (``tankd-loop``, ``tankd-recorder``...) to the
    kernel too, cut to its 15 bytes, so that ``top -H``, ``ps -L``, ``chrt -p`` and the
    benchmarks that read ``/proc/PID/task/TID/comm`` tell the daemon's threads apart. A
    no-op where the C library has no ``prctl``."""
    import ctypes

    name = threading.current_thread().name.encode()[:15]
    with contextlib.suppress(AttributeError):  # not Linux: the name stays Python's
        libc().prctl(_PR_SET_NAME, ctypes.c_char_p(name), 0, 0, 0)


#: glibc's mallopt parameters: free memory at a heap's top that ``free`` leaves it (trim
#: threshold), and what a trim keeps there and every growth adds (top pad)
_M_TRIM_THRESHOLD, _M_TOP_PAD = -1, -2
#: the pieces a reserve is touched in: below malloc's mmap threshold (128 KiB), so that they
#: come from the calling thread's heap, not from mappings of their own
_PIECE = 64 * 1024


def reserve_heap(nbytes: int) -> None:
    """Fault ``nbytes`` of the calling thread's C heap in and keep them (glibc; a no-op for
    0 and where the C library has no ``mallopt``).

    Each thread allocates from a heap of its own (glibc's arena), which grows a page at a
    time towards the high-water mark of the thread's work (a rotation, a set point design,
    a burst of records) for many minutes of a run: RSS that looks like a leak, and page
    faults on paths the loop waits on. A real-time process faults its heap in at start
    instead; glibc is told to keep that much at the top of every heap (``M_TOP_PAD``,
    process-wide: the same ``nbytes`` for every thread that reserves), so that no trim hands
    it back."""
    if nbytes <= 0:
        return
    import ctypes

    c = libc()
    try:
        mallopt, malloc, free = c.mallopt, c.malloc, c.free
    except AttributeError:
        return
    malloc.restype = ctypes.c_void_p
    free.argtypes = [ctypes.c_void_p]
    mallopt(_M_TOP_PAD, nbytes)
    mallopt(_M_TRIM_THRESHOLD, 2 * nbytes)
    blocks = [malloc(_PIECE) for _ in range(-(-nbytes // _PIECE))]
    for b in blocks:
        if b:
            ctypes.memset(b, 0, _PIECE)
    for b in reversed(blocks):  # back into one free block at the heap's top, kept there
        free(b)


#: the sizes of the ``bytes`` objects :func:`reserve_objects` fills with (``bytes(n)`` takes
#: 33 + n): with ``object()`` (16 bytes) and ``float`` (24, in the 32-byte class), every class
#: of Python's small object allocator, 16-byte steps up to 512 bytes
_OBJECT_SIZES = range(48, 513, 16)


def reserve_objects(nbytes: int) -> None:
    """Allocate about ``nbytes`` of small Python objects of every size and free them again,
    so that every page of the object allocator's arenas is touched before the run (a no-op
    for 0).

    Python's small objects live in pools of 16 kB carved from 1 MiB arenas, and a new pool
    comes from the fullest arena, from its untouched end if it has no free pool, even where
    other arenas have free ones. So a process whose objects merely come and go touches new
    pages of its arenas for hours: growth that looks like a leak. After one fill the arenas
    that hold objects keep every pool carved, and of those the fill added the allocator
    keeps one, touched, for the next need. Call it once the process has built what it lives
    with; beyond the pages the run would have touched anyway, it costs that one arena."""
    if nbytes <= 0:
        return
    per_size = max(1, nbytes // (len(_OBJECT_SIZES) + 2))
    filler: list[object] = [object() for _ in range(per_size // 16)]
    filler.extend(float(i) for i in range(per_size // 32))
    for size in _OBJECT_SIZES:
        filler.extend(bytes(size - 33) for _ in range(per_size // size))
    del filler


def pool_thread(ordinary_scheduler: bool = False, heap_reserve: int = 0) -> None:
    """The initializer of the daemon's thread pools: the thread's name for the kernel
    (:func:`name_thread`), its heap reserved (:func:`reserve_heap`, bytes), and the
    ordinary scheduler if asked (:func:`ordinary`)."""
    name_thread()
    reserve_heap(heap_reserve)
    if ordinary_scheduler:
        ordinary()
