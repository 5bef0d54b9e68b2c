"""What the kernel's own tables (``/proc``) say about the daemon's processes: which child is the
loop process, which sockets a process holds, which sockets listen.

Read from the kernel rather than asked of tankd, so that a check cannot take the daemon's word
for itself. The tests and the benchmarks (``bench/abuse.py``) share it.
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = [
    "loop_process",
    "socket_inodes",
    "listening_inodes",
    "listening_ports",
    "thread_names",
    "task_minor_faults",
    "thread_minor_faults",
]


def loop_process(pid: int) -> int:
    """The loop process among the service ``pid``'s children: the one multiprocessing spawned
    (the other child is its resource tracker). Raises ``RuntimeError`` unless there is exactly
    one.
    """
    kids = Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
    found = [int(k) for k in kids if b"spawn_main" in Path(f"/proc/{k}/cmdline").read_bytes()]
    if len(found) != 1:
        raise RuntimeError(f"{len(found)} loop processes among the children {kids} of {pid}")
    return found[0]


def thread_names(pid: int) -> list[str]:
    """The names the kernel has for process ``pid``'s threads (``/proc/PID/task/TID/comm``)."""
    return [(t / "comm").read_text().strip() for t in Path(f"/proc/{pid}/task").iterdir()]


def task_minor_faults(pid: int, tid: int | None = None) -> int:
    """The minor faults thread ``tid`` of process ``pid`` has taken (its main thread by
    default): field 10 of ``/proc/PID/task/TID/stat``."""
    stat = Path(f"/proc/{pid}/task/{tid or pid}/stat").read_text()
    return int(stat.rsplit(")", 1)[1].split()[7])


def thread_minor_faults(pid: int) -> dict[str, int]:
    """Each thread of process ``pid`` by its kernel name: the minor faults it has taken."""
    out = {}
    for task in Path(f"/proc/{pid}/task").iterdir():
        out[(task / "comm").read_text().strip()] = task_minor_faults(pid, int(task.name))
    return out


def socket_inodes(pid: int) -> set[str]:
    """The inodes of the sockets process ``pid`` holds open (its ``/proc/PID/fd`` links)."""
    out = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = os.readlink(fd)
        except OSError:  # closed since the listing
            continue
        if target.startswith("socket:["):
            out.add(target[len("socket:[") : -1])
    return out


def _listening_tcp(pid: int, table: str) -> list[list[str]]:
    """The rows of ``pid``'s ``/proc/PID/net/<table>`` (tcp or tcp6) in state LISTEN (0A)."""
    rows = [line.split() for line in Path(f"/proc/{pid}/net/{table}").read_text().splitlines()]
    return [fields for fields in rows[1:] if fields[3] == "0A"]


def listening_ports(pid: int) -> set[int]:
    """The TCP ports process ``pid`` itself listens on over IPv4 (its socket inodes matched
    against the kernel's table)."""
    held = socket_inodes(pid)
    return {int(f[1].split(":")[1], 16) for f in _listening_tcp(pid, "tcp") if f[9] in held}


def listening_inodes(pid: int) -> set[str]:
    """Inodes of the listening sockets in ``pid``'s network namespace: TCP in state LISTEN
    (0A), Unix sockets accepting connections (flag ``__SO_ACCEPTCON``).
    """
    out = set()
    for table in ("tcp", "tcp6"):
        out.update(fields[9] for fields in _listening_tcp(pid, table))
    for line in Path(f"/proc/{pid}/net/unix").read_text().splitlines()[1:]:
        fields = line.split()
        if int(fields[3], 16) & 0x10000:
            out.add(fields[6])
    return out
