"""The daemon's threads and their scheduling, read from the kernel (``/proc``), not from tankd.

In real time with ``loop.realtime_priority`` set, the loop process's thread runs at that
SCHED_FIFO priority and every thread of the service process (main/event loop, recorder,
listeners) at ``loop.threads_priority`` (default one below); ``threads_priority = 0``
leaves them ordinary.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from hil import Daemon
from proc_tables import loop_process

from daemon.config import ConfigError, load_section
from daemon.rt.settings import LoopSettings

pytestmark = pytest.mark.slow  # every test here is slow

SCHED_FIFO = 1


def _fifo_allowed() -> bool:
    try:
        before = os.sched_getscheduler(0), os.sched_getparam(0)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
        os.sched_setscheduler(0, *before)
    except OSError:
        return False
    return True


needs_fifo = pytest.mark.skipif(not _fifo_allowed(), reason="SCHED_FIFO not permitted here")


def threads(pid: int) -> dict[int, tuple[int, int]]:
    """Every thread of ``pid``: tid -> (policy, real-time priority), from /proc/PID/task/*/stat."""
    out = {}
    for task in Path(f"/proc/{pid}/task").iterdir():
        fields = task.joinpath("stat").read_text().rsplit(")", 1)[1].split()
        # after the name: field 3 (state) is fields[0]; rt_priority is 40, policy is 41
        out[int(task.name)] = (int(fields[38]), int(fields[37]))
    return out


def _scheduling_of(
    tmp: Path, config: str
) -> tuple[int, dict[int, tuple[int, int]], int, dict[int, tuple[int, int]]]:
    with Daemon(tmp, "--duration", "0", config=config) as d:
        assert d.proc is not None
        d.wait_k(50)
        pid = d.proc.pid
        seen = threads(pid)
        child = loop_process(pid)
        in_loop = threads(child)
        code, _, err = d.stop()
    assert code == 0, err
    return pid, seen, child, in_loop


@needs_fifo
def test_other_threads_run_just_below_the_loop(tmp_path: Path) -> None:
    pid, seen, child, in_loop = _scheduling_of(tmp_path, "[loop]\nrealtime_priority = 10\n")
    # the loop process: its one thread that runs the loop, at the loop's priority
    assert in_loop[child] == (SCHED_FIFO, 10)
    assert not [tid for tid, s in seen.items() if s == (SCHED_FIFO, 10)]
    below = [tid for tid, s in seen.items() if s == (SCHED_FIFO, 9)]
    assert pid in below and len(below) >= 2  # the event loop and the recorder at least


@needs_fifo
def test_threads_priority_zero_leaves_the_others_ordinary(tmp_path: Path) -> None:
    pid, seen, child, in_loop = _scheduling_of(
        tmp_path, "[loop]\nrealtime_priority = 10\nthreads_priority = 0\n"
    )
    fifo = {tid: s for tid, s in {**seen, **in_loop}.items() if s[0] == SCHED_FIFO}
    assert fifo == {child: (SCHED_FIFO, 10)}
    assert seen[pid] == (0, 0)


def test_threads_priority_must_stay_below_the_loop() -> None:
    with pytest.raises(ConfigError, match="loop.threads_priority"):
        load_section(LoopSettings, {"realtime_priority": 5, "threads_priority": 5}, "loop")
    assert load_section(LoopSettings, {"realtime_priority": 5}, "loop").others_priority == 4
    assert load_section(LoopSettings, {"realtime_priority": 0}, "loop").others_priority == 0
