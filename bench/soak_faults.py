"""Where a running daemon's memory grows: RSS per mapping and page faults per thread.

Attaches to a ``tankd run`` (``--pid``, else the first ``python -m daemon run`` or ``tankd
run`` found) and samples, every ``--sample-s`` until it exits, each of its processes'
``/proc/PID/smaps`` (the resident kB of every mapping) and each thread's minor page faults
(``/proc/PID/task/TID/stat``). Then, over the samples after ``--warmup-s``, it prints each
RSS step (when, which process, which mappings moved, which threads faulted) and a table of
the growth per process and the faults per thread.

A thread's first touch of an anonymous page is a minor fault, so the faulting thread names
who grew a mapping: the recorder's writer, a work-pool thread, the event loop. glibc gives
each thread a heap of its own (an "arena": a 64 MiB-aligned anonymous mapping) and Python's
small objects live in 1 MiB arenas of their own; a step in one of those, by one thread, is
where to look. Run it beside ``bench/soak.py``:

    python bench/soak.py --hours 0.1333 --rotate-s 60 --setpoint-every-s 47 &
    python bench/soak_faults.py --warmup-s 120 --json faults.json

(a set point change every 47 s and a rotation every 60 s fall at different times, so that a
step can be told to be one's or the other's).
"""

from __future__ import annotations

import argparse
import itertools
import json
import re
import sys
import time
from pathlib import Path
from typing import Any

from common import markdown_table, process_tree

#: a mapping's first line in smaps: its address range, then perms, offset, device, inode, path
_MAPPING = re.compile(r"^([0-9a-f]+-[0-9a-f]+) \S+ \S+ \S+ \S+\s*(.*)$")


def find_daemon() -> int | None:
    """The pid of the first ``daemon run`` / ``tankd run`` process, or None."""
    for p in sorted(Path("/proc").iterdir(), key=lambda p: p.name):
        if not p.name.isdigit():
            continue
        try:
            argv = (p / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        names = [Path(a.decode(errors="replace")).name for a in argv[:3]]
        if b"run" in argv and ("daemon" in names or "tankd" in names):
            return int(p.name)
    return None


def mappings(pid: int) -> dict[str, int]:
    """Resident kB of each mapping of ``pid``, by "start-end path"."""
    out: dict[str, int] = {}
    key = ""
    for line in Path(f"/proc/{pid}/smaps").read_text().splitlines():
        m = _MAPPING.match(line)
        if m:
            key = f"{m.group(1)} {m.group(2)}".rstrip()
            out[key] = 0
        elif line.startswith("Rss:"):
            out[key] += int(line.split()[1])
    return out


def thread_faults(pid: int) -> dict[str, int]:
    """Minor page faults of each thread of ``pid``, by "tid name"."""
    out = {}
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            stat = (task / "stat").read_text()
        except OSError:
            continue
        name = stat[stat.index("(") + 1 : stat.rindex(")")]
        out[f"{task.name} {name}"] = int(stat[stat.rindex(")") + 2 :].split()[7])
    return out


def sample(pid: int, period_s: float) -> list[dict[str, Any]]:
    """Samples of ``pid`` and its children every ``period_s`` until it exits (it is gone, or
    half its RSS went at once: it is tearing its memory down)."""
    out: list[dict[str, Any]] = []
    t0 = time.monotonic()
    last = 0
    while True:
        try:
            procs = {
                str(p): {"maps": mappings(p), "faults": thread_faults(p)} for p in process_tree(pid)
            }
        except OSError:
            return out
        if str(pid) not in procs:
            return out
        rss = sum(procs[str(pid)]["maps"].values())
        if rss < last / 2:
            return out
        last = rss
        out.append({"t_s": round(time.monotonic() - t0, 2), "procs": procs})
        time.sleep(period_s)


def steps(samples: list[dict[str, Any]], after_s: float) -> list[dict[str, Any]]:
    """Each change of a process's RSS after ``after_s``: by how much, in which mappings (the
    four that moved most; a mapping whose end moved counts as the new one less the old),
    which threads faulted."""
    out: list[dict[str, Any]] = []
    for a, b in itertools.pairwise(samples):
        if b["t_s"] < after_s:
            continue
        for pid, now in b["procs"].items():
            was = a["procs"].get(pid)
            if was is None:
                continue
            delta = sum(now["maps"].values()) - sum(was["maps"].values())
            if not delta:
                continue
            moved = {k: v - was["maps"].get(k, 0) for k, v in now["maps"].items()}
            moved.update({k: -v for k, v in was["maps"].items() if k not in now["maps"]})
            most = sorted((kv for kv in moved.items() if kv[1]), key=lambda kv: -abs(kv[1]))
            faults = {t: n - was["faults"].get(t, 0) for t, n in now["faults"].items()}
            out.append(
                {
                    "t_s": b["t_s"],
                    "pid": pid,
                    "kb": delta,
                    "mappings": dict(most[:4]),
                    "faults": {t: n for t, n in faults.items() if n},
                }
            )
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--pid", type=int, help="the daemon's pid (default: the first found)")
    ap.add_argument("--sample-s", type=float, default=1.0, help="sampling period (s)")
    ap.add_argument("--warmup-s", type=float, default=120.0, help="steps before this are left out")
    ap.add_argument("--wait-s", type=float, default=120.0, help="how long to look for a daemon")
    ap.add_argument("--json", type=Path, help="write the steps and totals as JSON to this file")
    args = ap.parse_args(argv)
    deadline = time.monotonic() + args.wait_s
    pid = args.pid
    while pid is None and time.monotonic() < deadline:
        pid = find_daemon()
        time.sleep(0.2)
    if pid is None:
        print("no running tankd found: start one, or name it with --pid", file=sys.stderr)
        return 2
    samples = sample(pid, args.sample_s)
    if len(samples) < 2:
        print(f"process {pid} ended before two samples", file=sys.stderr)
        return 1
    found = steps(samples, args.warmup_s)
    for s in found:
        where = f"{s['t_s']:8.1f} s  pid {s['pid']}  {s['kb']:+6d} kB"
        print(f"{where}  {s['mappings']}  {s['faults']}")
    first = next(x for x in samples if x["t_s"] >= args.warmup_s) if found else samples[-1]
    rows: list[dict[str, Any]] = []
    for pid_s, last in samples[-1]["procs"].items():
        start = first["procs"].get(pid_s)
        if start is None:
            continue
        for tid, n in sorted(last["faults"].items()):
            grown = n - start["faults"].get(tid, 0)
            if grown:
                rows.append({"pid": pid_s, "thread": tid, "faults": str(grown), "kb": grown * 4})
        rss = sum(last["maps"].values()) - sum(start["maps"].values())
        rows.append({"pid": pid_s, "thread": "(the process's RSS)", "faults": "", "kb": rss})
    print(f"\nafter {args.warmup_s:g} s, to the end ({samples[-1]['t_s']:.0f} s):")
    cols = [("pid", "process", ""), ("thread", "thread", ""), ("faults", "minor faults", "")]
    print(markdown_table(rows, [*cols, ("kb", "kB (faults x 4 kB)", "+d")]))
    if args.json:
        args.json.write_text(json.dumps({"steps": found, "totals": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
