"""The C heap a service thread faults in at start (:func:`daemon.sched.reserve_heap`).

A thread's heap otherwise grows a page at a time to the high-water mark of its work; with
its heap reserved, the same work touches no new page. The reference is the kernel's count
of the thread's minor faults (``/proc/thread-self/stat``), in a process of its own so that
no other test's heap is in the way.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from hil import Daemon
from proc_tables import thread_minor_faults

from daemon import sched
from daemon.service.run import WORK_THREADS


def _huge_pages_always() -> bool:
    """Whether the kernel backs anonymous memory with 2 MB pages unasked: a fault then maps
    512 pages at once, and faults no longer count pages."""
    thp = Path("/sys/kernel/mm/transparent_hugepage/enabled")
    return thp.exists() and "[always]" in thp.read_text()


pytestmark = [
    pytest.mark.skipif(
        not hasattr(sched.libc(), "mallopt"), reason="the C library has no mallopt (not glibc)"
    ),
    pytest.mark.skipif(_huge_pages_always(), reason="transparent huge pages are set to always"),
]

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
