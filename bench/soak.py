"""Soak: the daemon in real time on the FMU for hours, with logging, a status client and set point
changes.

Starts ``tankd run`` (FMU plant, ADP-2, MCAP logging, ``--duration 0``) as a process of its
own, a status client at ``--client-hz`` in another process, and changes the set point every
``--setpoint-every-s`` over the control socket. Samples the daemon's RSS (``/proc/PID/status``)
every ``--sample-s``; at the end stops it over the socket and reads its log back. Reports:

- RSS (the daemon's processes summed) over time and its slope (least squares, bytes per
  hour) after the first ``--warmup-min`` minutes (at most half the run), and the same for
  each process (the service, the loop process, multiprocessing's resource tracker) and
  each part of its RSS (anonymous, file-backed, shared memory) in ``rss_by_process``;
- wake-up lateness p50/p99/p99.9/max per ``--window-min`` window (the logged
  ``lateness_us`` of each step, through :class:`daemon.metrics.histogram.Histogram`);
- overruns, dropped records, and the log's completeness (steps logged against steps run,
  gaps in ``k``, whether every file was finished), over all the files of the run (the
  recorder starts a new one every ``recorder.rotate_s``).

    python bench/soak.py                     # one hour
    python bench/soak.py --hours 0.1 --json soak.json
    python bench/soak.py --hours 0.2 --trace-dir trace   # where the Python heap grows

``--compare TREE`` runs this tree's daemon and another source tree's (a checkout of main,
say) at the same time, each from its own ``daemon`` package (``PYTHONPATH``), so that the
host's load falls on both alike; ``--repeats`` such pairs one after the other; then each
run and the medians per tree. Start each tree once before (a tree whose kernels are
compiled during the soak holds the compiler's memory in its heap):

    python bench/soak.py --compare /tmp/main --repeats 2 --hours 0.1333 --client-hz 1 \
        --rotate-s 60 --sample-s 5 --warmup-min 2 --json cmp.json

``--trace-dir`` puts ``bench/soak_trace/`` on the daemon's ``PYTHONPATH``: each of its
processes then traces its allocations after the warm-up (:mod:`tracemalloc`) and writes the
tracebacks whose held memory grew most to ``DIR/<pid>.txt`` every ``--trace-s``. Tracing
slows the daemon: its RSS and lateness are not the untraced daemon's.

Goals: RSS slope < 1 MB/h, 0 dropped records, 0 overruns, a complete log.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from contextlib import ExitStack
from pathlib import Path
from typing import IO, Any

import numpy as np
from common import markdown_table, status_client, stop_client, tree_medians

from daemon.logs.read import read_log
from daemon.metrics import event_metrics
from daemon.metrics.histogram import Histogram
from daemon.service.client import ClientError, request

SETPOINTS = ("H3=0.18", "H3=0.20")


def rss_bytes(pid: int) -> int:
    """Resident set size of process ``pid`` (bytes; 0 once it is gone)."""
    return rss_parts(pid).get("VmRSS", 0)


#: what :func:`rss_parts` reads, by the JSON key of its figures
PARTS = {
    "rss": "VmRSS",
    "rssanon": "RssAnon",
    "rssfile": "RssFile",
    "rssshmem": "RssShmem",
    "private_dirty": "Private_Dirty",
    "anonymous": "Anonymous",
}


def rss_parts(pid: int) -> dict[str, int]:
    """``VmRSS`` and its parts ``RssAnon`` (heap, arenas, stacks), ``RssFile`` (mapped files:
    libraries, compiled code) and ``RssShmem`` (shared memory: the ring) of process ``pid``
    (``/proc/PID/status``), and from ``/proc/PID/smaps_rollup`` its ``Private_Dirty`` (pages
    written by this process alone: its heaps, not the ring) and ``Anonymous`` (bytes; empty
    once it is gone)."""
    try:
        text = Path(f"/proc/{pid}/status").read_text()
        rollup = Path(f"/proc/{pid}/smaps_rollup").read_text()
    except (FileNotFoundError, ProcessLookupError):
        return {}
    found = re.findall(r"^(VmRSS|RssAnon|RssFile|RssShmem):\s+(\d+) kB", text, re.M)
    found += re.findall(r"^(Private_Dirty|Anonymous):\s+(\d+) kB", rollup, re.M)
    return {k: int(v) * 1024 for k, v in found}


def process_role(pid: int) -> str:
    """What a child of the daemon is, from its command line: ``"loop"`` (the loop process,
    started by multiprocessing's spawn), ``"tracker"`` (multiprocessing's resource tracker),
    else ``"child"``."""
    try:
        cmd = Path(f"/proc/{pid}/cmdline").read_bytes()
    except (FileNotFoundError, ProcessLookupError):
        return "child"
    if b"resource_tracker" in cmd:
        return "tracker"
    return "loop" if b"spawn_main" in cmd else "child"


def tree_rss(pid: int) -> dict[str, dict[str, int]]:
    """The RSS parts (:func:`rss_parts`) of ``pid`` (``"service"``) and of each of its child
    processes, by :func:`process_role`."""
    try:
        kids = Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
    except (FileNotFoundError, ProcessLookupError):
        kids = []
    out = {"service": rss_parts(pid)}
    for k in kids:
        role = process_role(int(k))
        out[role if role not in out else f"{role}-{k}"] = rss_parts(int(k))
    return out


def slope_per_hour(t_s: list[float], values: list[int]) -> float:
    """Least-squares slope of ``values`` over ``t_s`` (units per hour); NaN with fewer than 3
    points.
    """
    if len(t_s) < 3:
        return float("nan")
    return float(np.polyfit(np.asarray(t_s) / 3600.0, np.asarray(values, dtype=float), 1)[0])


def wait_socket(sock: Path, proc: subprocess.Popen[str], timeout: float = 120.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"tankd exited early: {proc.communicate()}")
        try:
            if request(sock, {"cmd": "status"}, timeout=5).get("k", 0) > 0:
                return
        except ClientError:
            pass
        time.sleep(0.2)
    raise RuntimeError("tankd did not start")


def windows(steps: list[dict[str, Any]], window_s: float) -> list[dict[str, Any]]:
    """Lateness percentiles of the steps in each window of plant time."""
    out: list[dict[str, Any]] = []
    h, start = Histogram(), 0.0
    for r in steps:
        while r["t"] >= start + window_s:
            if h.count:
                out.append(
                    {"window_min": start / 60.0, "steps": h.count, **h.summary("lateness_us")}
                )
            h, start = Histogram(), start + window_s
        h.add(r["lateness_us"])
    if h.count:
        out.append({"window_min": start / 60.0, "steps": h.count, **h.summary("lateness_us")})
    return out


#: the source tree this benchmark belongs to (its parent folder)
THIS_TREE = Path(__file__).resolve().parents[1]


def start_daemon(
    cmd: list[str], tree: Path | None, folder: Path, extra: dict[str, str], stderr: IO[str] | int
) -> subprocess.Popen[str]:
    """Start a soak's daemon (``cmd``) on ``tree``'s ``daemon`` package (this tree's if None),
    for the service and its spawned loop process alike: that tree first on ``PYTHONPATH``
    (after ``extra``'s, whose other variables are added), and the process started in
    ``folder``, outside any source tree, since ``python -m`` puts the working folder before
    ``PYTHONPATH`` and a daemon started in this checkout would import this tree whatever
    ``tree`` says."""
    env = {**os.environ, **extra}
    paths = [extra.get("PYTHONPATH"), str(tree or THIS_TREE), os.environ.get("PYTHONPATH")]
    env["PYTHONPATH"] = os.pathsep.join(p for p in paths if p)
    return subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=stderr, text=True, env=env, cwd=folder
    )


def _command(cfg: Path, sock: Path, tmp: Path) -> list[str]:
    """The daemon of the soak: ADP-2 on the FMU plant in real time, until stopped."""
    return [
        sys.executable,
        "-m",
        "daemon",
        "run",
        "--config",
        str(cfg),
        "--plant",
        "fmu",
        "--controller",
        "ADP-2",
        "--duration",
        "0",
        "--setpoint",
        SETPOINTS[0],
        "--log-dir",
        str(tmp / "logs"),
        "--socket",
        str(sock),
    ]


def _sample(
    proc: subprocess.Popen[str], sock: Path, args: argparse.Namespace, total: float
) -> tuple[list[tuple[float, int]], int, int]:
    """The daemon's RSS every ``--sample-s`` for ``total`` s, a set point change every
    ``--setpoint-every-s``; the samples ``(t, RSS parts by process)`` (:func:`tree_rss`),
    the changes accepted and those that got no reply within 60 s."""
    t0 = time.monotonic()
    samples: list[tuple[float, dict[str, dict[str, int]]]] = []
    changes, failed, next_change, n = 0, 0, args.setpoint_every_s, 1
    while (now := time.monotonic() - t0) < total:
        samples.append((now, tree_rss(proc.pid)))
        if now >= next_change:
            try:
                reply = request(sock, {"cmd": "setpoint", "spec": SETPOINTS[n % 2]}, timeout=60)
                changes += bool(reply.get("ok"))
            except ClientError:  # a slow reply is a result of the soak, not its end
                failed += 1
            n, next_change = n + 1, next_change + args.setpoint_every_s
        time.sleep(min(args.sample_s, max(0.05, total - now)))
    samples.append((time.monotonic() - t0, tree_rss(proc.pid)))
    return samples, changes, failed


def _log_fields(log_dir: Path, window_s: float) -> dict[str, Any]:
    """What the soak's MCAP logs say: steps, gaps, finished files, overruns, drops, windows."""
    logs = [read_log(p) for p in sorted(log_dir.glob("*.mcap"))]
    steps = [s for log in logs for s in log.steps]
    ks = [s["k"] for s in steps]
    ev = event_metrics([e for log in logs for e in log.events])
    return {
        "steps_logged": len(steps),
        "k_gaps": int(np.count_nonzero(np.diff(ks) != 1)) if len(ks) > 1 else 0,
        "logs_finished": all(log.complete for log in logs),
        "overruns": ev["overruns"],
        "dropped_records": ev["dropped_records"],
        "windows": windows(steps, window_s),
    }


def _rss_fields(
    samples: list[tuple[float, dict[str, dict[str, int]]]], warm: float
) -> dict[str, Any]:
    """The RSS of the daemon's processes summed and, in ``rss_by_process``, of each process
    (and each of its parts, :func:`rss_parts`): start, end and slope after ``warm`` s."""
    t = [ts for ts, _ in samples]
    late = [i for i, ts in enumerate(t) if ts >= warm]
    total = [sum(p.get("VmRSS", 0) for p in by.values()) for _, by in samples]
    by_process: dict[str, dict[str, float]] = {}
    for role in dict.fromkeys(r for _, by in samples for r in by):
        row: dict[str, float] = {}
        for key, part in PARTS.items():
            v = [by.get(role, {}).get(part, 0) for _, by in samples]
            row[f"{key}_start_mb"] = v[0] / 2**20
            row[f"{key}_end_mb"] = v[-1] / 2**20
            row[f"{key}_slope_bytes_per_h"] = slope_per_hour(
                [t[i] for i in late], [v[i] for i in late]
            )
        by_process[role] = row
    return {
        "rss_warmup_min": warm / 60.0,
        "rss_start_mb": total[0] / 2**20,
        "rss_end_mb": total[-1] / 2**20,
        "rss_slope_bytes_per_h": slope_per_hour([t[i] for i in late], [total[i] for i in late]),
        "rss_by_process": by_process,
        "rss_samples": [
            {
                "t_s": round(ts, 1),
                "rss_bytes": v,
                "by_process": {role: parts.get("VmRSS", 0) for role, parts in by.items()},
            }
            for (ts, by), v in zip(samples, total, strict=True)
        ],
    }


def soak(args: argparse.Namespace, tmp: Path, tree: Path | None = None) -> dict[str, Any]:
    """One soak (see the module's docstring) of this tree's daemon, or of ``tree``'s."""
    sock = tmp / "soak.sock"
    cfg = tmp / "soak.toml"
    rotate = f"[recorder]\nrotate_s = {args.rotate_s}\n" if args.rotate_s else ""
    cfg.write_text(
        f'[loop]\nrealtime_priority = {args.priority}\n[service]\nstatus_line = "off"\n{rotate}'
    )
    env: dict[str, str] = {}
    if args.trace_dir:  # every process of the daemon imports soak_trace/sitecustomize.py
        args.trace_dir.mkdir(parents=True, exist_ok=True)
        trace_code = str(Path(__file__).resolve().parent / "soak_trace")
        env["PYTHONPATH"] = trace_code
        env["TANKD_SOAK_TRACE_DIR"] = str(args.trace_dir.resolve())
        env["TANKD_SOAK_TRACE_S"] = str(args.trace_s)
        env["TANKD_SOAK_TRACE_WARMUP_S"] = str(args.warmup_min * 60.0)
    # its stderr to a file: a pipe read only at the end fills within minutes of log lines
    err_file = (tmp / "tankd.err").open("w")
    proc = start_daemon(_command(cfg, sock, tmp), tree, tmp, env, err_file)
    client = None
    requests = (0, 0, 0)
    try:
        wait_socket(sock, proc, timeout=900.0)  # a loaded host compiles slowly
        client = status_client(sock, args.client_hz)
        total = args.hours * 3600.0
        samples, changes, failed = _sample(proc, sock, args, total)
        try:  # a slow last reply (a traced daemon) costs its one field, not the soak
            final_status = request(sock, {"cmd": "status"}, timeout=60)
        except ClientError:
            final_status = {}
        requests = stop_client(client)  # before the stop: a client of a stopped daemon only fails
        client = None
        try:
            request(sock, {"cmd": "stop"}, timeout=60)
        except ClientError:  # no reply: SIGTERM stops it as documented, the samples stay
            proc.terminate()
        out, _ = proc.communicate(timeout=300)
    finally:
        if client is not None:
            stop_client(client)
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        err_file.close()
    err = (tmp / "tankd.err").read_text()
    if proc.returncode != 0:
        raise RuntimeError(f"tankd exited with {proc.returncode}: {err[-2000:]}")
    m = re.search(r"tankd: (\d+) steps", out)
    steps_run = int(m.group(1)) if m else -1
    warm = min(args.warmup_min * 60.0, total / 2)
    return {
        "hours": args.hours,
        "steps_run": steps_run,
        **_log_fields(tmp / "logs", args.window_min * 60.0),
        "status_dropped_records": final_status.get("dropped_records"),
        "setpoint_changes": changes,
        "setpoint_changes_failed": failed,
        "status_replies": requests[0],
        "status_rate_limited": requests[1],
        "status_failed": requests[2],
        **_rss_fields(samples, warm),
        "summary": out.strip(),
    }


def _parser() -> argparse.ArgumentParser:
    """The command line of this benchmark."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--hours", type=float, default=1.0, help="length of the soak (h), default 1")
    ap.add_argument(
        "--client-hz", type=float, default=10.0, help="status requests per second, default 10"
    )
    ap.add_argument(
        "--setpoint-every-s", type=float, default=60.0, help="a set point change this often (s)"
    )
    ap.add_argument("--window-min", type=float, default=10.0, help="lateness windows (min)")
    ap.add_argument(
        "--warmup-min", type=float, default=5.0, help="RSS samples before this are left out"
    )
    ap.add_argument("--sample-s", type=float, default=5.0, help="RSS sampling period (s)")
    ap.add_argument(
        "--priority", type=int, default=0, help="loop.realtime_priority (SCHED_FIFO), default 0"
    )
    ap.add_argument(
        "--rotate-s", type=float, default=0.0, help="recorder.rotate_s (0: the default)"
    )
    ap.add_argument(
        "--trace-dir",
        type=Path,
        help="trace the daemon's allocations (tracemalloc, in each of its processes) and write "
        "the tracebacks that grew since the warm-up to DIR/<pid>.txt (slows the daemon)",
    )
    ap.add_argument(
        "--trace-s", type=float, default=60.0, help="with --trace-dir: a dump this often (s)"
    )
    ap.add_argument("--compare", type=Path, help="soak this tree and TREE side by side")
    ap.add_argument(
        "--repeats", type=int, default=2, help="--compare: pairs of runs in turn, default 2"
    )
    ap.add_argument("--json", type=Path, help="write the result as JSON to this file")
    return ap


#: what ``--compare`` sets side by side: (key of a run's row, label, format)
_COMPARED = (
    ("slope_mb_h", "RSS slope summed, MB/h", "+.2f"),
    ("service_mb_h", "service RSS slope, MB/h", "+.2f"),
    ("loop_mb_h", "loop process RSS slope, MB/h", "+.2f"),
    ("service_dirty_mb_h", "service Private_Dirty slope, MB/h", "+.2f"),
    ("loop_dirty_mb_h", "loop Private_Dirty slope, MB/h", "+.2f"),
    ("dropped_records", "dropped records", ".0f"),
    ("overruns", "overruns", ".0f"),
)


def _row(r: dict[str, Any]) -> dict[str, Any]:
    """One run's figures for ``--compare`` (MB/h from the slopes after the warm-up)."""
    by = r["rss_by_process"]

    def mb_h(role: str, key: str) -> float:
        return float(by.get(role, {}).get(f"{key}_slope_bytes_per_h", float("nan"))) / 2**20

    return {
        "slope_mb_h": r["rss_slope_bytes_per_h"] / 2**20,
        "service_mb_h": mb_h("service", "rss"),
        "loop_mb_h": mb_h("loop", "rss"),
        "service_dirty_mb_h": mb_h("service", "private_dirty"),
        "loop_dirty_mb_h": mb_h("loop", "private_dirty"),
        **{k: r[k] for k in ("steps_run", "steps_logged", "k_gaps", "dropped_records")},
        **{k: r[k] for k in ("overruns", "status_replies", "status_failed", "logs_finished")},
    }


def compare_rows(args: argparse.Namespace) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """This tree's soak and ``--compare``'s at the same time, ``--repeats`` times (the tree
    started first alternating); each run's row (:func:`_row`) and its full result."""
    trees = {"this": Path(__file__).resolve().parents[1], "other": args.compare.resolve()}
    rows: list[dict[str, Any]] = []
    runs: list[dict[str, Any]] = []
    for r in range(1, args.repeats + 1):
        order = ("this", "other") if r % 2 else ("other", "this")
        with ExitStack() as stack:
            pool = stack.enter_context(ThreadPoolExecutor(2))
            futures = {}
            for name in order:
                tmp = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="tankd-soak-")))
                futures[name] = pool.submit(soak, args, tmp, trees[name])
                time.sleep(0.5)  # two socket files, two log folders: nothing shared
            for name, fut in futures.items():
                res = {**fut.result(), "tree": name, "round": r}
                runs.append(res)
                rows.append({**_row(res), "tree": name, "round": r})
    return rows, runs


def _print_compare(rows: list[dict[str, Any]], repeats: int) -> None:
    cols = [("round", "round", "d"), ("tree", "tree", "s")]
    cols += [(k, label, f) for k, label, f in _COMPARED]
    cols += [("steps_run", "steps run", "d"), ("steps_logged", "logged", "d")]
    print(markdown_table(rows, [*cols, ("status_failed", "status failed", "d")]))
    print()
    summary = []
    for key, label, _ in _COMPARED:
        med = tree_medians(rows, key)
        summary.append({"what": label, "this": med["this"], "other": med["other"]})
    cols = [("what", f"median of {repeats}", "s"), ("this", "this tree", ".2f")]
    print(markdown_table(summary, [*cols, ("other", "other tree", ".2f")]))


def _print_run(r: dict[str, Any]) -> None:
    """One soak's tables: lateness per window, the RSS, the log, the RSS per process."""
    print(
        markdown_table(
            r["windows"],
            [
                ("window_min", "from min", ".0f"),
                ("steps", "steps", "d"),
                ("lateness_us_p50", "p50 µs", ".0f"),
                ("lateness_us_p99", "p99 µs", ".0f"),
                ("lateness_us_p99_9", "p99.9 µs", ".0f"),
                ("lateness_us_max", "max µs", ".0f"),
            ],
        )
    )
    print(
        f"RSS {r['rss_start_mb']:.1f} -> {r['rss_end_mb']:.1f} MB; slope after "
        f"{r['rss_warmup_min']:.1f} min: "
        f"{r['rss_slope_bytes_per_h'] / 2**20:+.3f} MB/h ({len(r['rss_samples'])} samples)"
    )
    print(
        f"steps run {r['steps_run']}, logged {r['steps_logged']} (k gaps {r['k_gaps']}, files "
        f"finished {r['logs_finished']}); overruns {r['overruns']}; dropped records "
        f"{r['dropped_records']} (status: {r['status_dropped_records']}); set point changes "
        f"{r['setpoint_changes']}; status replies {r['status_replies']} "
        f"({r['status_rate_limited']} rate-limited, {r['status_failed']} failed)"
    )
    print(
        markdown_table(
            [{"process": k, **v} for k, v in r["rss_by_process"].items()],
            [
                ("process", "process", "s"),
                ("rss_start_mb", "RSS start MB", ".1f"),
                ("rss_end_mb", "RSS end MB", ".1f"),
                ("rss_slope_bytes_per_h", "slope B/h", "+.0f"),
                ("rssanon_slope_bytes_per_h", "anon B/h", "+.0f"),
                ("rssfile_slope_bytes_per_h", "file B/h", "+.0f"),
                ("rssshmem_slope_bytes_per_h", "shmem B/h", "+.0f"),
                ("private_dirty_slope_bytes_per_h", "private dirty B/h", "+.0f"),
            ],
        )
    )


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.compare:
        rows, runs = compare_rows(args)
        _print_compare(rows, args.repeats)
        result: dict[str, Any] = {"rows": rows, "runs": runs}
    else:
        with tempfile.TemporaryDirectory(prefix="tankd-soak-") as tmpname:
            result = soak(args, Path(tmpname))
        _print_run(result)
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
