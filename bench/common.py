"""Helpers shared by the benchmark scripts (run as ``python bench/NAME.py``)."""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

# the benchmarks share the harness of the hardware-in-the-loop tests (tests/hil.py: a real
# ``tankd emulate`` in a child process), which is not part of the installed package
sys.path.append(str(Path(__file__).resolve().parents[1] / "tests"))


def markdown_table(rows: list[dict[str, Any]], cols: list[tuple[str, str, str]]) -> str:
    """Rows as a Markdown table; ``cols`` are ``(key, header, format spec)``."""
    out = ["| " + " | ".join(h for _, h, _ in cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        out.append("| " + " | ".join(format(r[k], f) for k, _, f in cols) + " |")
    return "\n".join(out)


def status_client(sock: Path, hz: float) -> subprocess.Popen[str]:
    """A process that asks ``status`` at ``hz`` over one connection to ``sock`` until it is
    terminated.

    A process of its own, so that its interpreter is not the daemon's: what the daemon pays
    is its own side of the requests. It prints ``<ok> <limited> <errors>`` when terminated.
    """
    code = f"""
import json, signal, socket, sys, time
counts = [0, 0, 0]
def done(*_):
    print(*counts, flush=True)
    sys.exit(0)
signal.signal(signal.SIGTERM, done)
period = 1.0 / {hz!r}
s = None
next_t = time.monotonic()
while True:
    try:
        if s is None:
            s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            s.connect({str(sock)!r})
            f = s.makefile("rwb")
        f.write(b'{{"cmd": "status"}}\\n')
        f.flush()
        reply = json.loads(f.readline())
        counts[0 if reply.get("ok") else 1] += 1
    except (OSError, ValueError):
        counts[2] += 1
        s = None
    next_t += period
    time.sleep(max(0.0, next_t - time.monotonic()))
"""
    return subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)


def stop_client(proc: subprocess.Popen[str]) -> tuple[int, int, int]:
    """Terminate a :func:`status_client`; its (ok, rate-limited, failed) request counts."""
    proc.terminate()
    out, _ = proc.communicate(timeout=10)
    ok, limited, failed = (int(x) for x in (out.split() or ["0", "0", "0"]))
    return ok, limited, failed


def compared_trees(other: Path, repeats: int) -> Iterator[tuple[int, str, Path]]:
    """``(round, "this" | "other", tree)`` for ``--compare``: this source tree and ``other``
    in ``repeats`` rounds, the first of a round changing every round, so that the drift of a
    shared machine's load falls on both alike."""
    trees = {"this": Path(__file__).resolve().parents[1], "other": other.resolve()}
    for r in range(repeats):
        for name in ("this", "other") if r % 2 == 0 else ("other", "this"):
            yield r + 1, name, trees[name]


def tree_medians(rows: list[dict[str, Any]], key: str, **match: Any) -> dict[str, float]:
    """``--compare``: the median of ``key`` over each tree's rows (``"this"``, ``"other"``),
    among the rows whose fields equal ``match``."""
    return {
        t: statistics.median(
            r[key] for r in rows if r["tree"] == t and all(r[k] == v for k, v in match.items())
        )
        for t in ("this", "other")
    }


def run_in_tree(
    script: str,
    tree: Path,
    args: list[str],
    watch: Callable[[int], Any] | None = None,
) -> dict[str, Any]:
    """Run ``script --worker ARGS`` in a process whose ``daemon`` package is ``tree``'s; its row:
    the JSON object on the last line of its output.

    ``watch(pid)``, if given, is started on the worker's pid from outside it (a
    :class:`TreeCpu`, say); its ``stop()`` after the worker ends gives more fields of the row.
    """
    env = {**os.environ, "PYTHONPATH": str(tree)}
    cmd = [sys.executable, script, "--worker", *args]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    watcher = watch(proc.pid) if watch is not None else None
    out, err = proc.communicate()
    extra = watcher.stop() if watcher is not None else {}
    if proc.returncode != 0:
        raise RuntimeError(f"the run of {tree} failed: {err[-2000:]}")
    return {**json.loads(out.splitlines()[-1]), **extra}


def process_tree(pid: int) -> list[int]:
    """``pid`` and its descendants (``/proc/PID/task/TID/children``; gone ones left out)."""
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        try:
            kids = [
                int(k)
                for t in os.listdir(f"/proc/{p}/task")
                for k in Path(f"/proc/{p}/task/{t}/children").read_text().split()
            ]
        except (FileNotFoundError, ProcessLookupError):
            continue
        out.append(p)
        todo += kids
    return out


def _process_cpu_s(pid: int) -> float:
    """CPU seconds process ``pid`` has used, all its threads (ended ones too): utime + stime."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _fifo_threads(pid: int, priority: int) -> list[tuple[int, int]]:
    """The ``(pid, tid)`` of ``pid``'s threads at SCHED_FIFO ``priority``."""
    out = []
    for t in os.listdir(f"/proc/{pid}/task"):
        try:
            tid = int(t)
            fifo = os.sched_getscheduler(tid) == os.SCHED_FIFO
            if fifo and os.sched_getparam(tid).sched_priority == priority:
                out.append((pid, tid))
        except (ProcessLookupError, PermissionError):
            continue
    return out


def _thread_cpu_s(pid: int, tid: int) -> float:
    """CPU seconds of thread ``tid`` (its ``schedstat``: time on a CPU, ns)."""
    return int(Path(f"/proc/{pid}/task/{tid}/schedstat").read_text().split()[0]) / 1e9


class TreeCpu(threading.Thread):
    """From outside a daemon: the CPU of its real-time loop's thread and of all its processes
    while the loop runs.

    The loop's thread is the one thread of the process tree at SCHED_FIFO ``priority`` (it
    raises itself there as its loop starts, wherever it runs: a thread of the service, or
    the loop process). Sampled every ``every_s``; the window runs from ``skip_s`` after the
    thread is first seen to the last sample that saw it, so that neither the daemon's start
    nor its end is counted. :meth:`stop` gives ``loop_thread_cpu_percent`` and
    ``daemon_cpu_percent`` (percent of one core) and ``cpu_window_s``.
    """

    def __init__(self, pid: int, priority: int, every_s: float = 0.25, skip_s: float = 1.0):
        super().__init__(daemon=True)
        self.pid, self.priority, self.every_s, self.skip_s = pid, priority, every_s, skip_s
        self._samples: list[tuple[float, float, float]] = []  # (wall, loop thread, all)
        self._end = threading.Event()
        self.start()

    def _sample(self) -> tuple[float, float, float] | None:
        procs = process_tree(self.pid)
        loop = [pt for p in procs for pt in _fifo_threads(p, self.priority)]
        if len(loop) != 1:
            return None
        now = time.monotonic()
        return now, _thread_cpu_s(*loop[0]), sum(_process_cpu_s(p) for p in procs)

    def run(self) -> None:
        first: float | None = None
        while not self._end.wait(self.every_s):
            try:
                sample = self._sample()
            except (FileNotFoundError, ProcessLookupError, ValueError, IndexError):
                continue  # a process or thread ended while it was read
            if sample is None:
                continue
            first = sample[0] if first is None else first
            if sample[0] - first >= self.skip_s:
                self._samples.append(sample)

    def stop(self) -> dict[str, float]:
        """End the sampling; the CPU figures (NaN when the loop's thread was never seen)."""
        self._end.set()
        self.join()
        nan = float("nan")
        if len(self._samples) < 2:
            return {"loop_thread_cpu_percent": nan, "daemon_cpu_percent": nan, "cpu_window_s": 0}
        (w0, l0, a0), (w1, l1, a1) = self._samples[0], self._samples[-1]
        return {
            "loop_thread_cpu_percent": 100.0 * (l1 - l0) / (w1 - w0),
            "daemon_cpu_percent": 100.0 * (a1 - a0) / (w1 - w0),
            "cpu_window_s": w1 - w0,
        }
