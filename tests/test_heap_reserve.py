"""The memory the daemon touches at start so that a long run does not: the C heap of a service
thread (:func:`daemon.sched.reserve_heap`) and the Python object arenas of each process
(:func:`daemon.sched.reserve_objects`).

A thread's heap otherwise grows a page at a time to the high-water mark of its work, and
Python's object allocator carves new pools from the untouched end of an arena; with the
reserve made, the same work touches no new page. The reference is the kernel's count of
minor faults (``/proc/thread-self/stat``), in a process of its own so that no other test's
memory is in the way.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from hil import Daemon
from proc_tables import loop_process, task_minor_faults, thread_minor_faults

from daemon import sched
from daemon.service.run import WORK_THREADS


def _huge_pages_always() -> bool:
    """Whether the kernel backs anonymous memory with 2 MB pages unasked: a fault then maps
    512 pages at once, and faults no longer count pages."""
    thp = Path("/sys/kernel/mm/transparent_hugepage/enabled")
    return thp.exists() and "[always]" in thp.read_text()


pytestmark = pytest.mark.skipif(
    _huge_pages_always(), reason="transparent huge pages are set to always"
)
needs_mallopt = pytest.mark.skipif(
    not hasattr(sched.libc(), "mallopt"), reason="the C library has no mallopt (not glibc)"
)

#: a thread, with or without a reserve, then 1 MB of C-heap blocks made and freed
CHILD = textwrap.dedent(
    """
    import sys
    import threading

    from daemon import sched

    def minor_faults():
        with open("/proc/thread-self/stat") as fh:
            return int(fh.read().rsplit(")", 1)[1].split()[7])

    def work(reserve_kb, out):
        sched.reserve_heap(reserve_kb * 1024)
        before = minor_faults()
        for _ in range(4):  # made and freed four times: the second round on needs no new page
            held = [bytes(4000) for _ in range(256)]  # each from malloc, in this thread's heap
            del held
        out.append(minor_faults() - before)

    faults = []
    for reserve_kb in map(int, sys.argv[1:]):
        t = threading.Thread(target=work, args=(reserve_kb, faults))
        t.start()
        t.join()
    print(*faults)
    """
)


@needs_mallopt
def test_a_reserved_heap_takes_no_new_page_for_work_within_it() -> None:
    out = subprocess.run(
        [sys.executable, "-c", CHILD, "0", "2048"],
        capture_output=True,
        text=True,
        check=True,
        timeout=60,
    )
    unreserved, reserved = map(int, out.stdout.split())
    # 1 MB is 256 pages: a fresh heap faults most of them in, a reserved one next to none
    assert unreserved > 128, (unreserved, reserved)
    assert reserved < 16, (unreserved, reserved)


@needs_mallopt
def test_the_service_threads_reserve_their_heaps_before_the_run_needs_them(
    tmp_path: Path,
) -> None:
    """Every work thread exists from the start (not from the first overlap of two designs,
    minutes in), and it, the recorder's writer and the sender of the loop's commands have
    faulted their reserve in: at least its pages, where a thread that only waits has taken
    a few dozen faults."""
    reserve_kb = 4096
    config = f"[service]\nheap_reserve_kb = {reserve_kb}\n"
    with Daemon(tmp_path, "--duration", "0", config=config) as d:
        assert d.proc is not None
        # the loop has run: the sender's "go" reached it, so that thread is up; the work
        # threads and the recorder's writer were up before the service answered at all
        d.wait_k(50)
        faults = thread_minor_faults(d.proc.pid)
        code, _, err = d.stop()
    assert code == 0, err
    pages = reserve_kb // 4
    workers = [f"tankd-work_{i}" for i in range(WORK_THREADS)]
    for name in ["tankd-recorder", "tankd-command_0", *workers]:
        assert faults.get(name, 0) >= pages, (name, faults)


#: a process that has built something (numpy, scipy), with or without the objects reserved,
#: then 512 kB of new small objects (the list that holds them made beforehand)
OBJECTS_CHILD = textwrap.dedent(
    """
    import resource
    import sys

    import numpy
    import scipy.optimize

    from daemon import sched

    sched.reserve_objects(int(sys.argv[1]) * 1024)
    n = 512 * 1024 // 48
    held = [None] * n
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for i in range(n):
        held[i] = bytes(15)  # 48 bytes, from Python's object allocator
    print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
    """
)


def test_reserved_object_arenas_take_no_new_page_for_new_objects() -> None:
    faults = []
    for reserve_kb in (0, 8192):
        out = subprocess.run(
            [sys.executable, "-c", OBJECTS_CHILD, str(reserve_kb)],
            capture_output=True,
            text=True,
            check=True,
            timeout=120,
        )
        faults.append(int(out.stdout))
    unreserved, reserved = faults
    # 512 kB is 128 pages: new pools from an arena's untouched end fault most of them in;
    # after the reserve they come from pools already touched
    assert unreserved > 64, faults
    assert reserved < 16, faults


@pytest.mark.slow
def test_both_processes_reserve_their_object_arenas_in_real_time(tmp_path: Path) -> None:
    """The service's and the loop process's main threads fault ``service.object_reserve_kb``
    in before the run: a daemon with 64 MB reserved has taken at least 12 000 more faults in
    each (of the 16 384 pages) than the same daemon with none, started the same way."""
    faults: dict[int, tuple[int, int]] = {}
    for reserve_kb in (0, 65536):
        config = f"[service]\nobject_reserve_kb = {reserve_kb}\n"
        folder = tmp_path / str(reserve_kb)
        folder.mkdir()
        with Daemon(folder, "--duration", "0", config=config) as d:
            assert d.proc is not None
            d.wait_k(50)  # the loop runs: both processes have made their reserve
            service = task_minor_faults(d.proc.pid)
            faults[reserve_kb] = (service, task_minor_faults(loop_process(d.proc.pid)))
            code, _, err = d.stop()
        assert code == 0, err
    for i, process in enumerate(("service", "loop process")):
        assert faults[65536][i] - faults[0][i] >= 12_000, (process, faults)
