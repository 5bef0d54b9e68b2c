"""The soak's allocation trace: ``python bench/soak.py --trace-dir DIR`` puts this folder first
on the daemon's ``PYTHONPATH``, so that every Python process of the daemon (the service, the
loop process, multiprocessing's resource tracker) imports it at start.

With ``TANKD_SOAK_TRACE_DIR`` set, it starts a daemon thread that waits
``TANKD_SOAK_TRACE_WARMUP_S`` seconds (default 120: start-up and compilation are neither
slowed nor counted), then starts :mod:`tracemalloc` (``TANKD_SOAK_TRACE_FRAMES`` frames a
traceback, default 8) and every ``TANKD_SOAK_TRACE_S`` seconds (default 60) appends to
``DIR/<pid>.txt`` (which starts with the process's command line) the traced total and the
25 tracebacks whose live allocations grew most since tracing started: what was allocated
after the warm-up and is still held. Without the variable it does nothing. The bench,
never the daemon, carries it.
"""

from __future__ import annotations

import linecache
import os
import threading
import time
import tracemalloc
from pathlib import Path

_TOP = 25


def _snapshot() -> tracemalloc.Snapshot:
    """A snapshot without the tracer's own allocations (the source lines its dumps read)."""
    own = (tracemalloc.__file__, linecache.__file__, __file__)
    return tracemalloc.take_snapshot().filter_traces(
        [tracemalloc.Filter(False, name, all_frames=True) for name in own]
    )


def _cmdline() -> str:
    """This process's command line, as ``/proc`` has it (spaces between the arguments)."""
    try:
        return Path("/proc/self/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return "?"


def _dump(out: Path, base: tracemalloc.Snapshot, n: int, t0: float) -> None:
    """Append one dump: the traced total and the tracebacks that grew most since ``base``."""
    snap = _snapshot()
    held = sum(s.size for s in snap.statistics("filename"))
    lines = [f"== dump {n} t={time.monotonic() - t0:.0f}s held={held}"]
    for stat in snap.compare_to(base, "traceback")[:_TOP]:
        lines.append(f"{stat.size_diff:+d} B {stat.count_diff:+d} blocks (now {stat.size} B)")
        lines.extend("    " + line for line in stat.traceback.format(limit=8))
    with out.open("a") as f:
        f.write("\n".join(lines) + "\n")


def _watch(folder: Path, period: float, warmup: float) -> None:
    """The dump thread: a base snapshot after ``warmup``, then a dump every ``period``."""
    t0 = time.monotonic()
    out = folder / f"{os.getpid()}.txt"
    out.write_text(_cmdline() + "\n")
    time.sleep(warmup)
    tracemalloc.start(int(os.environ.get("TANKD_SOAK_TRACE_FRAMES", "8")))
    base = _snapshot()
    n = 0
    while True:
        time.sleep(period)
        n += 1
        _dump(out, base, n, t0)


def _start() -> None:
    folder = os.environ.get("TANKD_SOAK_TRACE_DIR")
    if not folder:
        return
    period = float(os.environ.get("TANKD_SOAK_TRACE_S", "60"))
    warmup = float(os.environ.get("TANKD_SOAK_TRACE_WARMUP_S", "120"))
    threading.Thread(
        target=_watch, args=(Path(folder), period, warmup), name="soak-trace", daemon=True
    ).start()


_start()
