"""Abuse: the real-time loop's timing while the daemon's servers are abused, beside a quiet run.

Starts ``tankd run`` (FMU plant, ADP-2, real time at 100 Hz, MCAP logging, metrics and the
live view on free ports of their own, ``loop.realtime_priority`` at SCHED_FIFO
``--priority``) as a child process, in up to three conditions, ``--repeats`` rounds of
them, the first of a round changing every round, so that the drift of a shared machine's
load falls on all alike:

- ``quiet``: nothing but the loop;
- ``busy``: ``--burners`` busy processes beside it for the whole window, no abuse (what
  the busy processes alone cost the loop: the abuse's own share is ``abused`` against it);
- ``abused``: the busy processes beside it for the whole window, and, over and
  over until the window ends: 100 connections to ``/metrics`` that send a request line and
  never finish their headers, then all closed at once; 50 Foxglove WebSocket clients
  (``websockets``, in a process of their own) connecting at once, then all closed; a
  control-socket client killed by SIGKILL in the middle of a request.

Each run measures over a window of ``--seconds`` after the first cycle, from the run's
MCAP log: the cycles more than 2 ms late (the logged ``lateness_us``), the worst lateness,
and the overruns and skipped ticks (the status reply's counters at the window's ends);
from ``/proc``, sampled every 20 ms: the most threads in the daemon's processes at once
(``/proc/PID/task`` summed over the process tree); every 0.5 s: whether the loop process
holds a listening socket (its socket inodes against the listening entries of
``/proc/net/tcp``, ``tcp6`` and ``unix``).

    python bench/abuse.py --seconds 40 --repeats 3 --json abuse.json

Goals (issue 24): abused, no more late cycles than the quiet run of the same round (noise:
2), worst lateness within 1 ms of it, at most 40 threads in the daemon's processes, and no
listening socket in the loop process. The verdicts are printed against ``quiet`` (the goal)
and against ``busy`` (the abuse alone).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from common import markdown_table, process_tree
from proc_tables import listening_inodes, loop_process, socket_inodes
from soak import wait_socket

from daemon.logs.read import read_log
from daemon.service.client import request

#: a cycle later than this is late (µs)
LATE_US = 2000.0
#: the goals: extra late cycles allowed (noise), extra worst lateness (µs), threads
NOISE_LATE, WORST_MARGIN_US, MAX_THREADS = 2, 1000.0, 40
SLOW_LORIS, WS_CLIENTS = 100, 50
#: the runs of a round: nothing beside the loop; the busy processes alone; busy and abused
CONDITIONS = ("quiet", "busy", "abused")

#: 50 Foxglove clients at once, in a process of their own: prints ``<served> <refused> <failed>``
WS_CROWD = """
import asyncio, sys
import websockets
url, n, hold = sys.argv[1], int(sys.argv[2]), float(sys.argv[3])
async def one():
    try:
        ws = await websockets.connect(url, subprotocols=["foxglove.websocket.v1",
            "foxglove.sdk.v1"], compression=None, open_timeout=30)
    except websockets.InvalidStatus as exc:
        return ("refused" if exc.response.status_code == 503 else "failed"), None
    except (OSError, TimeoutError, websockets.WebSocketException):
        return "failed", None
    try:
        await asyncio.wait_for(ws.recv(), 10)  # the server's info
        return "served", ws
    except (TimeoutError, websockets.WebSocketException):
        return "failed", ws
async def main():
    got = await asyncio.gather(*(one() for _ in range(n)))
    await asyncio.sleep(hold)
    await asyncio.gather(*(ws.close() for _, ws in got if ws is not None))
    print(*(sum(1 for g, _ in got if g == k) for k in ("served", "refused", "failed")))
asyncio.run(main())
"""

#: a control-socket client that sends half a request, says so and waits to be killed
HALF_REQUEST = """
import socket, sys, time
s = socket.socket(socket.AF_UNIX)
s.connect(sys.argv[1])
s.sendall(b'{"cmd": "status", "pad": "' + b"x" * 4000)
print("sent", flush=True)
time.sleep(600)
"""

BURNER = "while True:\n    pass\n"


# ------------------------------------------------------------------ the daemon's processes


def thread_count(pid: int) -> int:
    """The threads of ``pid``'s process tree now (its ``/proc`` tasks, summed)."""
    n = 0
    for p in process_tree(pid):
        with contextlib.suppress(FileNotFoundError):
            n += len(os.listdir(f"/proc/{p}/task"))
    return n


class Watcher(threading.Thread):
    """Samples the daemon's thread count every 20 ms and the loop process's listening
    sockets every 0.5 s until :meth:`stop`."""

    def __init__(self, service: int, loop: int) -> None:
        super().__init__(daemon=True)
        self.service, self.loop = service, loop
        self.max_threads = 0
        self.loop_listening: set[str] = set()
        self.socket_checks = 0
        self._end = threading.Event()

    def run(self) -> None:
        next_check = 0.0
        while not self._end.wait(0.02):
            self.max_threads = max(self.max_threads, thread_count(self.service))
            if time.monotonic() >= next_check:
                next_check = time.monotonic() + 0.5
                try:
                    self.loop_listening |= socket_inodes(self.loop) & listening_inodes(self.loop)
                    self.socket_checks += 1
                except FileNotFoundError:
                    pass

    def stop(self) -> None:
        self._end.set()
        self.join()


# ------------------------------------------------------------------ the abuse


def slow_loris(port: int, hold_s: float) -> int:
    """:data:`SLOW_LORIS` connections to ``/metrics`` that send a request line and never
    finish their headers, held ``hold_s`` s and then all closed at once; how many were
    answered (503 beyond the cap, 408 at the header timeout) meanwhile."""
    crowd = []
    for _ in range(SLOW_LORIS):
        s = socket.create_connection(("127.0.0.1", port), timeout=10)
        s.sendall(b"GET /metrics HTTP/1.1\r\nHost: 127.0.0.1\r\n")
        crowd.append(s)
    time.sleep(hold_s)
    answered = 0
    for s in crowd:
        s.setblocking(False)
        with contextlib.suppress(BlockingIOError, OSError):
            answered += bool(s.recv(4096))
    for s in crowd:
        s.close()
    return answered


def ws_crowd(port: int, hold_s: float) -> tuple[int, int, int]:
    """:data:`WS_CLIENTS` Foxglove clients connecting at once (a process of their own),
    held ``hold_s`` s and closed; (served, refused with 503, failed)."""
    url = f"ws://127.0.0.1:{port}"
    out = subprocess.run(
        [sys.executable, "-c", WS_CROWD, url, str(WS_CLIENTS), str(hold_s)],
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    ).stdout
    served, refused, failed = (int(x) for x in out.split())
    return served, refused, failed


def killed_client(sock: Path) -> None:
    """A control-socket client killed (SIGKILL) in the middle of its request."""
    child = subprocess.Popen(
        [sys.executable, "-c", HALF_REQUEST, str(sock)], stdout=subprocess.PIPE, text=True
    )
    assert child.stdout is not None
    if child.stdout.readline().strip() != "sent":
        raise RuntimeError("the half-request client did not connect")
    child.send_signal(signal.SIGKILL)
    child.wait()


class Abuse:
    """The abuse, round after round, and when each burst of it ran (``phases``: name, start
    and end in s after ``t0``, monotonic), to tell the late cycles in a burst from the rest."""

    def __init__(self, ports: dict[str, int], sock: Path, t0: float) -> None:
        self.ports, self.sock, self.t0 = ports, sock, t0
        self.phases: list[tuple[str, float, float]] = []
        keys = ("rounds", "loris_answered", "ws_served", "ws_refused", "ws_failed")
        self.seen = dict.fromkeys(keys, 0)

    def _burst(self, name: str, fn: Any, *fargs: Any) -> Any:
        start = time.monotonic() - self.t0
        out = fn(*fargs)
        self.phases.append((name, start, time.monotonic() - self.t0))
        return out

    def run(self, until: float) -> None:
        """Round after round until ``until`` (monotonic), then wait for it."""
        seen = self.seen
        while time.monotonic() + 12.0 < until:
            seen["loris_answered"] += self._burst(
                "slow-loris", slow_loris, self.ports["metrics"], 3.0
            )
            time.sleep(1.0)
            served, refused, failed = self._burst("ws-crowd", ws_crowd, self.ports["live"], 2.0)
            seen["ws_served"] += served
            seen["ws_refused"] += refused
            seen["ws_failed"] += failed
            time.sleep(1.0)
            self._burst("killed-client", killed_client, self.sock)
            seen["rounds"] += 1
            time.sleep(1.0)
        time.sleep(max(0.0, until - time.monotonic()))

    def in_burst(self, t: float) -> bool:
        """Whether ``t`` (s after ``t0``) falls in a burst (from 0.2 s before it to 0.5 s
        after it)."""
        return any(a - 0.2 <= t <= b + 0.5 for _, a, b in self.phases)


def steal_ticks() -> tuple[int, int]:
    """The host's CPU time stolen by the hypervisor, and all CPU time (``/proc/stat``
    ticks)."""
    fields = [int(x) for x in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    return fields[7], sum(fields[:8])


# ------------------------------------------------------------------ one run


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _start(tmp: Path, priority: int) -> tuple[subprocess.Popen[str], dict[str, int]]:
    """``tankd run``: ADP-2 on the FMU in real time until stopped, metrics and live view on."""
    ports = {"metrics": _free_port(), "live": _free_port()}
    cfg = tmp / "run.toml"
    cfg.write_text(
        f'[loop]\nrealtime_priority = {priority}\n[service]\nstatus_line = "off"\n'
        f"[metrics]\nenabled = true\nport = {ports['metrics']}\n"
        f"[live]\nenabled = true\nport = {ports['live']}\n"
    )
    cmd = [sys.executable, "-m", "daemon", "run", "--config", str(cfg), "--plant", "fmu"]
    cmd += ["--controller", "ADP-2", "--duration", "0", "--log-dir", str(tmp / "logs")]
    cmd += ["--socket", str(tmp / "s.sock")]
    with (tmp / "tankd.err").open("w") as err:  # a file: a pipe read only at the end fills up
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=err, text=True)
    return proc, ports


def _window_steps(log_dir: Path, k0: int, k1: int) -> list[tuple[float, float]]:
    """``(t, lateness_us)`` of the cycles ``k0 <= k < k1`` (plant time, s)."""
    out = []
    for path in sorted(log_dir.glob("*.mcap")):
        out += [(s["t"], s["lateness_us"]) for s in read_log(path).steps if k0 <= s["k"] < k1]
    return out


def _window(
    proc: subprocess.Popen[str], sock: Path, ports: dict[str, int], condition: str, args: Any
) -> dict[str, Any]:
    """The measured window of a started daemon: the status at both ends, the watcher's
    counts, the abuse (if abused) and the host's load and steal."""
    watcher = Watcher(proc.pid, loop_process(proc.pid))
    watcher.start()
    n = args.burners if condition in ("busy", "abused") else 0
    burners = [subprocess.Popen([sys.executable, "-c", BURNER]) for _ in range(n)]
    try:
        load0, steal0 = os.getloadavg()[0], steal_ticks()
        s0, t0 = request(sock, {"cmd": "status"}, timeout=30), time.monotonic()
        attack = Abuse(ports, sock, t0)
        if condition == "abused":
            attack.run(t0 + args.seconds)
        else:
            time.sleep(args.seconds)
        s1 = request(sock, {"cmd": "status"}, timeout=30)
        steal1 = steal_ticks()
    finally:
        for b in burners:
            b.kill()
            b.wait()
        watcher.stop()
    return {
        "s0": s0,
        "s1": s1,
        "attack": attack,
        "watcher": watcher,
        "load_start": load0,
        "load_end": os.getloadavg()[0],
        "steal_percent": 100.0 * (steal1[0] - steal0[0]) / max(1, steal1[1] - steal0[1]),
    }


def run_once(tmp: Path, condition: str, args: argparse.Namespace) -> dict[str, Any]:
    """One daemon run under ``condition`` (one of :data:`CONDITIONS`); its row."""
    sock = tmp / "s.sock"
    proc, ports = _start(tmp, args.priority)
    try:
        wait_socket(sock, proc, timeout=900.0)
        w = _window(proc, sock, ports, condition, args)
        request(sock, {"cmd": "stop"}, timeout=30)
        proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    if proc.returncode != 0:
        err = (tmp / "tankd.err").read_text()
        raise RuntimeError(f"tankd exited with {proc.returncode}: {err[-2000:]}")
    s0, s1, attack, watcher = w["s0"], w["s1"], w["attack"], w["watcher"]
    steps = _window_steps(tmp / "logs", s0["k"], s1["k"])
    late = [(t - s0["t"], v) for t, v in steps if v > LATE_US]
    lateness = [v for _, v in steps]
    return {
        "condition": condition,
        "steps": len(steps),
        "late_2ms": len(late),
        "late_in_bursts": sum(1 for t, _ in late if attack.in_burst(t)),
        "burst_s": sum(b - a + 0.7 for _, a, b in attack.phases),
        "late_cycles": [{"t_s": round(t, 2), "lateness_us": v} for t, v in late],
        "phases": [
            {"what": n, "from_s": round(a, 2), "to_s": round(b, 2)} for n, a, b in attack.phases
        ],
        "worst_us": max(lateness) if lateness else float("nan"),
        "p99_us": statistics.quantiles(lateness, n=100)[98]
        if len(lateness) > 100
        else float("nan"),
        "overruns": s1["overruns"] - s0["overruns"],
        "skipped_ticks": s1["skipped_ticks"] - s0["skipped_ticks"],
        "dropped_records": s1["dropped_records"],
        "max_threads": watcher.max_threads,
        "loop_listening": len(watcher.loop_listening),
        "socket_checks": watcher.socket_checks,
        **{k: w[k] for k in ("load_start", "load_end", "steal_percent")},
        **attack.seen,
    }


# ------------------------------------------------------------------ the report


COLS = [
    ("round", "round", "d"),
    ("condition", "condition", "s"),
    ("steps", "cycles", "d"),
    ("late_2ms", "> 2 ms late", "d"),
    ("worst_us", "worst µs", ".0f"),
    ("p99_us", "p99 µs", ".0f"),
    ("overruns", "overruns", "d"),
    ("skipped_ticks", "skipped", "d"),
    ("max_threads", "max threads", "d"),
    ("loop_listening", "loop listens", "d"),
    ("late_in_bursts", "late in bursts", "d"),
    ("burst_s", "burst s", ".0f"),
    ("load_start", "load avg", ".1f"),
    ("steal_percent", "steal %", ".1f"),
]


def verdicts(rows: list[dict[str, Any]], base: str) -> list[dict[str, Any]]:
    """Per round, the abused run against the ``base`` run beside it: the four goals."""
    out = []
    for r in sorted({row["round"] for row in rows}):
        q = next(x for x in rows if x["round"] == r and x["condition"] == base)
        a = next(x for x in rows if x["round"] == r and x["condition"] == "abused")
        out.append(
            {
                "round": r,
                "against": base,
                "late": f"{a['late_2ms']} vs {q['late_2ms']}",
                "late_ok": a["late_2ms"] <= q["late_2ms"] + NOISE_LATE,
                "worst": f"{a['worst_us']:.0f} vs {q['worst_us']:.0f}",
                "worst_ok": a["worst_us"] <= q["worst_us"] + WORST_MARGIN_US,
                "threads_ok": max(a["max_threads"], q["max_threads"]) <= MAX_THREADS,
                "listen_ok": a["loop_listening"] == q["loop_listening"] == 0,
            }
        )
    return out


def _medians(rows: list[dict[str, Any]], conditions: list[str]) -> list[dict[str, Any]]:
    keys = ("late_2ms", "worst_us", "p99_us", "overruns", "skipped_ticks", "max_threads")
    out = []
    for key in keys:
        med = {
            c: statistics.median(float(r[key]) for r in rows if r["condition"] == c)
            for c in conditions
        }
        out.append({"what": key, **med})
    return out


def _report(rows: list[dict[str, Any]], conditions: list[str], repeats: int) -> list[Any]:
    """Print the runs, the medians per condition and the verdicts; the verdicts."""
    print(markdown_table(rows, COLS))
    print()
    cols = [("what", f"median of {repeats}", "s"), *((c, c, ".0f") for c in conditions)]
    print(markdown_table(_medians(rows, conditions), cols))
    ver: list[Any] = []
    for base in (c for c in ("quiet", "busy") if c in conditions and "abused" in conditions):
        ver += verdicts(rows, base)
    vcols = [("round", "round", "d"), ("against", "abused against", "s")]
    vcols += [("late", "late", "s"), ("late_ok", "ok", ""), ("worst", "worst µs", "s")]
    vcols += [("worst_ok", "ok", ""), ("threads_ok", "threads <= 40", "")]
    print()
    print(markdown_table(ver, [*vcols, ("listen_ok", "loop listens on nothing", "")]))
    abused = [r for r in rows if r["condition"] == "abused"]
    if abused:
        print(
            f"abuse per run: {abused[0]['rounds']} rounds; live view clients served "
            f"{[r['ws_served'] for r in abused]}, refused {[r['ws_refused'] for r in abused]}, "
            f"failed {[r['ws_failed'] for r in abused]}; slow-loris connections answered "
            f"{[r['loris_answered'] for r in abused]}"
        )
    return ver


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=40.0, help="measured window per run (s)")
    ap.add_argument("--repeats", type=int, default=3, help="rounds of the conditions")
    ap.add_argument(
        "--conditions",
        nargs="+",
        choices=CONDITIONS,
        default=list(CONDITIONS),
        help="runs of a round",
    )
    ap.add_argument("--priority", type=int, default=10, help="loop.realtime_priority (FIFO)")
    ap.add_argument("--burners", type=int, default=2, help="busy processes (busy, abused)")
    ap.add_argument("--json", type=Path, help="write the rows and verdicts as JSON here")
    args = ap.parse_args(argv)
    rows = []
    with tempfile.TemporaryDirectory(prefix="tankd-abuse-") as tmpname:
        for r in range(args.repeats):
            n = len(args.conditions)
            for cond in [args.conditions[(i + r) % n] for i in range(n)]:
                print(f"round {r + 1}: {cond} for {args.seconds:g} s ...", file=sys.stderr)
                run_dir = Path(tmpname) / f"{cond}{r}"
                run_dir.mkdir()
                rows.append({"round": r + 1, **run_once(run_dir, cond, args)})
    ver = _report(rows, args.conditions, args.repeats)
    if args.json:
        args.json.write_text(json.dumps({"rows": rows, "verdicts": ver}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
