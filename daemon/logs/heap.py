"""Giving the C heap's free pages back to the system, at a point where the recorder has just
freed a file's worth of memory.

glibc's ``malloc`` keeps what a thread frees in that thread's arena, and returns a page to
the system only when it lies at the top of the arena's heap beyond a threshold. The
recorder's writer thread allocates buffers of changing size every chunk (the chunk's
records, its copy, its compressed form, the JSON of each record) and, at a rotation, frees
the finished file's index and statistics: the free space is scattered between blocks still
in use, so its pages stay resident, and the arena's resident size ratchets up whenever a
chunk needs a larger free block than the scattered ones. ``malloc_trim(0)`` hands every
whole free page of every arena back (``madvise``), which keeps the resident size at what is
in use. It costs a walk of the free lists (well under a millisecond here) and is called
once per rotated file, on the writer's thread, never on the loop's.
"""

from __future__ import annotations

import ctypes
import ctypes.util
from collections.abc import Callable

__all__ = ["release_free_memory"]


def _malloc_trim() -> Callable[[int], int] | None:
    """glibc's ``malloc_trim``, or None where the C library has none (musl, macOS)."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or None)
        fn = libc.malloc_trim
    except (OSError, AttributeError):
        return None
    fn.argtypes = [ctypes.c_size_t]
    fn.restype = ctypes.c_int
    return fn


_TRIM = _malloc_trim()


def release_free_memory() -> bool:
    """Return the C heap's whole free pages to the system; whether any was returned (False
    also where the C library cannot do it)."""
    return bool(_TRIM(0)) if _TRIM is not None else False
