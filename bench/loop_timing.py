"""Loop timing against the FMU with the recorder on: the precise tick thread versus asyncio.

Runs the real service (``daemon.service.run.Service``: FMU driver, MCAP recorder, control
socket, asyncio supervision) in real time at each rate, once with the default tick
source (``loop.tick = "thread"``: absolute ``clock_nanosleep`` deadlines in a dedicated
thread) and once with ``loop.tick = "asyncio"`` (``asyncio.sleep`` to each deadline on
the event loop), one after the other in the same process, and reports per run: wake-up
lateness p50/p99/p99.9/max, overruns, controller compute time, the driver's read and
write times, CPU % of one core used by the process the loop runs in (all its threads) while
the loop ran: in real time the loop process (``loop.process = "auto"``), with the loop in the
service's process (fast mode, ``"inline"``, a tree from before the loop process) the whole
daemon; and dropped records. Then S1 in fast mode (virtual time, logging on): its speed as a
multiple of real time (median of ``--fast-repeats`` runs).

The thread tick runs once per ``--spins`` entry: ``adaptive`` (the default ``spin_us = -1``,
learned against ``loop.lateness_target_us``) and fixed spins in µs, side by side.
``--tail`` adds, at the first rate, one run per condition with one source of work taken
away or added, to find where the lateness tail comes from: ``no-recorder`` (no writer
thread, records discarded), ``status-line`` (the terminal status line on), ``client``
(a status client at ``--client-hz`` in a process of its own), against ``base`` (recorder
on, socket idle, status line off), and ``bare``: only the sleeper, in this process with no
other thread, no driver and no controller (the floor the host gives a sleeping thread).

    python bench/loop_timing.py                       # 60 s per run at 100 Hz and 1 kHz
    python bench/loop_timing.py --seconds 10 --json timing.json
    python bench/loop_timing.py --rates 100 --seconds 30 --priority 10 --tail --split
    python bench/loop_timing.py --rates 100 --ticks thread --spins adaptive --priority 10 \
        --seconds 15 --warm on off --repeats 3 --fast-repeats 1   # loop.warm on and off

``--warm on off`` runs the thread tick with the rehearsal of the compute before each
deadline (``loop.warm``) and without, alternating within each of ``--repeats`` rounds, and
prints the medians per setting side by side: compute, read and write times, lateness, CPU.

``--split`` times each wake-up in two parts with a small C helper (built with the plant's
compiler): the kernel's (from the time asked to the return of ``clock_nanosleep``, stamped
in C) and the interpreter lock's (from that return until Python runs again): a tail in the
first is the host's scheduling, in the second another thread of the daemon. The stamped
sleeper is put in this process, so ``--split`` runs the loop here (``loop.process =
"inline"``), beside the service's threads, as a single process did.
    python bench/loop_timing.py --live --seconds 30   # live view and metrics on and off

With ``--live`` the runs are at 100 Hz, thread tick, one after the other: live view and
metrics off; both on with one Foxglove client subscribed and reading and ``/metrics``
scraped every second (bench/live_client.py, in a process of its own, as a remote client
would be); both on with a client that subscribes and then stops reading for the whole
run; ``--repeats`` times in turn, so that the drift of a shared machine's load falls on
all alike; the medians per mode are compared. A fourth run, "off again", repeats "off":
its difference from "off" is the comparison's noise floor on this host, measured in the same
rounds. ``--attribute`` runs the reading
client's two parts apart instead: the client reading without scrapes, and the scrapes
alone (live view on, no client). Each row adds the daemon's resident
memory growth during the run and what the client received.

``--compare TREE`` sets this tree's loop beside another source tree's (a checkout of main,
say): per round one S1 fast run and one ``--seconds`` run at 100 Hz (thread tick, recorder
on) for each tree, each in a process of its own whose ``daemon`` package is that tree's,
the trees alternating; then the medians per tree and their ratios. With ``--priority`` > 0
each real-time run is also watched from outside (:class:`common.TreeCpu`): the CPU of the
loop's own thread (the one at SCHED_FIFO ``--priority``) and of all the daemon's processes,
measured alike whether the loop is a thread of the service or the loop process:

    python bench/loop_timing.py --compare /tmp/main --seconds 20 --repeats 5 --priority 10 \
        --json cmp.json

(The script is longer than 500 lines: one command line for the loop's timing runs, whose
modes share :func:`run_once` and its rows.)

Goals: p99 lateness <= 100 µs and no overrun at 100 Hz; 1 kHz sustained; < 3 % of one
core at 100 Hz; S1 fast >= 100x real time.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from common import (
    TreeCpu,
    compared_trees,
    markdown_table,
    run_in_tree,
    status_client,
    stop_client,
    tree_medians,
)

try:
    import daemon.rt.ticks as daemon_ticks
    from daemon.logs.recorder import Recorder
    from daemon.metrics.histogram import Histogram
    from daemon.rt.settings import LoopSettings
    from daemon.rt.sleep import AbsoluteSleeper, Rehearsal
    from daemon.service.parts import build
    from daemon.service.run import Service
    from daemon.service.settings import load_settings
except ModuleNotFoundError:  # --compare's other tree is from before the daemon's subpackages
    import daemon.loop as daemon_ticks
    from daemon.loop import AbsoluteSleeper, LoopSettings
    from daemon.recorder import Recorder
    from daemon.rtsleep import Rehearsal
    from daemon.settings import load_settings

    from daemon.metrics import Histogram
    from daemon.service import Service, build

CONDITIONS = ("base", "no-recorder", "status-line", "client", "bare")


class NoRecorder(Recorder):
    """The recorder taken out: no file, no writer thread; records are accepted and discarded."""

    def open(self, inline: bool = False) -> Path:
        return self.path

    def step(self, record: dict[str, Any]) -> bool:
        return True

    def event(self, kind: str, message: str, **fields: Any) -> bool:
        return True


def _settings(
    tmp: Path,
    tag: str,
    loop: dict[str, Any],
    duration: float,
    fast: bool,
    status_line: str = "off",
    extra: str = "",
) -> Any:
    cfg = tmp / f"{tag}.toml"
    lines = ["[loop]"] + [f"{k} = {json.dumps(v)}" for k, v in loop.items()]
    lines += [
        "[service]",
        f'socket = "{tmp / (tag + ".sock")}"',
        f'status_line = "{status_line}"',
        "notify = false",
        extra,
    ]
    cfg.write_text("\n".join(lines) + "\n")
    args = argparse.Namespace(
        config=cfg,
        plant="fmu",
        port=None,
        controller=None,
        scenario="S1",
        setpoint=None,
        duration=duration,
        fast=fast,
        log_dir=tmp / tag,
        socket=None,
    )
    return load_settings(args)


_SPLIT_C = r"""
#include <errno.h>
#include <time.h>
long long sleep_abs_stamp(long long target_ns) {
    struct timespec ts = {target_ns / 1000000000LL, target_ns % 1000000000LL}, now;
    while (clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &ts, NULL) == EINTR) {}
    clock_gettime(CLOCK_MONOTONIC, &now);
    return now.tv_sec * 1000000000LL + now.tv_nsec;
}
"""


def split_sleeper_class(tmp: Path) -> type[AbsoluteSleeper]:
    """An :class:`AbsoluteSleeper` whose wake-ups are stamped in C: the kernel's and the
    interpreter lock's parts apart."""
    import ctypes

    from plant_fmu.build import find_compiler

    src, lib = tmp / "split.c", tmp / "split.so"
    src.write_text(_SPLIT_C)
    subprocess.run(
        [*find_compiler(), "-O2", "-shared", "-fPIC", "-o", str(lib), str(src)], check=True
    )
    fn = ctypes.CDLL(str(lib)).sleep_abs_stamp
    fn.argtypes, fn.restype = [ctypes.c_longlong], ctypes.c_longlong

    class SplitSleeper(AbsoluteSleeper):
        kernel = Histogram()
        lock = Histogram()

        def sleep_until(
            self,
            deadline_ns: int,
            rehearsal: Rehearsal | None = None,
            early: Any = None,  # --split runs the loop inline, which has no early hook
        ) -> None:
            lead = 0 if rehearsal is None else self._lead(rehearsal.budget_ns)
            target = deadline_ns - self.spin_ns - lead
            if target > time.monotonic_ns():
                woke = fn(target)  # the GIL is released during the call and taken back after it
                back = time.monotonic_ns()
                self.kernel.add((woke - target) / 1000.0)
                self.lock.add((back - woke) / 1000.0)
                if self.target_ns is not None:
                    self._learn(back - target)
            if rehearsal is not None:
                rehearsal.run(deadline_ns)
            while time.monotonic_ns() < deadline_ns:
                pass

    return SplitSleeper


def run_bare(loop: dict[str, Any], duration: float) -> dict[str, Any]:
    """The sleeper alone in the calling thread at the loop's period, spin and priority:
    wake-up lateness only."""
    settings = LoopSettings(**{k: v for k, v in loop.items() if k != "tick"})
    spin_ns = 150_000 if settings.spin_us < 0 else round(settings.spin_us * 1000)
    sleeper = AbsoluteSleeper(spin_ns)
    policy = os.sched_getscheduler(0), os.sched_getparam(0)
    sleeper.enter_thread(settings.realtime_priority)
    period_ns = round(settings.period * 1e9)
    late = Histogram()
    n = round(duration / settings.period)
    cpu0, wall0 = time.process_time(), time.perf_counter()
    try:
        t0 = time.monotonic_ns() + period_ns
        for k in range(n):
            deadline = t0 + k * period_ns
            sleeper.sleep_until(deadline)
            late.add((time.monotonic_ns() - deadline) / 1000.0)
    finally:
        os.sched_setscheduler(0, *policy)
    cpu = 100.0 * (time.process_time() - cpu0) / (time.perf_counter() - wall0)
    nan = float("nan")
    return {
        "tick": "bare",
        "spin": f"{spin_ns / 1000:g}",
        "condition": "bare",
        "status_replies": 0,
        "kernel_us_p99": nan,
        "kernel_us_p99_9": nan,
        "lock_us_p99": nan,
        "lock_us_p99_9": nan,
        "lock_us_max": nan,
        "spin_us_end": spin_ns / 1000,
        "rate_hz": round(1.0 / settings.period),
        "steps": n,
        **late.summary("lateness_us"),
        "overruns": 0,
        "compute_us_p50": nan,
        "compute_us_p99": nan,
        "io_us_p50": nan,
        "read_us_p50": nan,
        "write_us_p50": nan,
        "cpu_percent": cpu,
        "dropped_records": 0,
        "speed_x": nan,
        "speed_x_per_cpu": nan,
    }


_NO_SPLIT = ("kernel_us_p99", "kernel_us_p99_9", "lock_us_p99", "lock_us_p99_9", "lock_us_max")


def run_once(
    tmp: Path,
    tag: str,
    loop: dict[str, Any],
    duration: float,
    fast: bool = False,
    condition: str = "base",
    client_hz: float = 20.0,
    split: bool = False,
    extra: str = "",
) -> dict[str, Any]:
    """One service run under ``condition`` (one of :data:`CONDITIONS`; ``extra``: more TOML
    tables); its timing row."""
    if condition == "bare":
        return run_bare(loop, duration)
    if split:  # the stamped sleeper is put in this process: the loop runs here
        loop = {**loop, "process": "inline"}
    settings = _settings(
        tmp, tag, loop, duration, fast, "on" if condition == "status-line" else "off", extra
    )
    controller, driver, recorder = build(settings)
    if condition == "no-recorder":
        recorder = NoRecorder(settings.recorder, {})
    service = Service(settings, controller, driver, recorder)
    client = (
        status_client(settings.service.socket_path, client_hz) if condition == "client" else None
    )
    sleeper = split_sleeper_class(tmp) if split else None
    try:
        if sleeper is not None:
            daemon_ticks.AbsoluteSleeper = sleeper  # type: ignore[misc]  # the C-stamped sleeper
        code, result = asyncio.run(service.run())
    finally:
        daemon_ticks.AbsoluteSleeper = AbsoluteSleeper  # type: ignore[misc]  # put back
        requests = stop_client(client) if client is not None else (0, 0, 0)
    if result is None or code != 0:
        raise RuntimeError(f"run {tag} failed with exit code {code}")
    spin = loop.get("spin_us", -1.0)
    return {
        **_split_parts(sleeper),
        "tick": "fast" if fast else loop.get("tick", "thread"),
        "spin": "-"
        if fast or loop.get("tick") == "asyncio"
        else ("adaptive" if spin < 0 else f"{spin:g}"),
        "condition": condition,
        "status_replies": requests[0],
        "rate_hz": round(1.0 / settings.loop.period),
        "dropped_records": recorder.dropped,
        **_result_row(result),
    }


def _split_parts(sleeper: Any) -> dict[str, float]:
    """``--split``: the kernel's and the interpreter lock's parts of the wake-ups (else NaN)."""
    if sleeper is None:
        return dict.fromkeys(_NO_SPLIT, float("nan"))
    return {
        "kernel_us_p99": sleeper.kernel.percentile(99),
        "kernel_us_p99_9": sleeper.kernel.percentile(99.9),
        "lock_us_p99": sleeper.lock.percentile(99),
        "lock_us_p99_9": sleeper.lock.percentile(99.9),
        "lock_us_max": sleeper.lock.max_us,
    }


def _result_row(result: Any) -> dict[str, Any]:
    """The timing columns of one run's :class:`~daemon.rt.result.RunResult` (a tree from before the
    read and write were timed apart has no ``read``/``write``: NaN)."""
    nan = float("nan")
    lat, comp = result.lateness, result.compute
    read, write = getattr(result, "read", None) or {}, getattr(result, "write", None) or {}
    return {
        "spin_us_end": result.spin_us if result.spin_us is not None else nan,
        "rehearsals_skipped": getattr(result, "rehearsals_skipped", None) or 0,
        "rehearsal_budget_us": getattr(result, "rehearsal_budget_us", None) or 0.0,
        "steps": result.steps,
        "lateness_us_p50": lat["lateness_us_p50"],
        "lateness_us_p99": lat["lateness_us_p99"],
        "lateness_us_p99_9": lat["lateness_us_p99_9"],
        "lateness_us_max": lat["lateness_us_max"],
        "overruns": result.overruns,
        "compute_us_p50": comp["compute_us_p50"],
        "compute_us_p99": comp["compute_us_p99"],
        "io_us_p50": (result.io or {}).get("io_us_p50", nan),
        "read_us_p50": read.get("read_us_p50", nan),
        "write_us_p50": write.get("write_us_p50", nan),
        "cpu_percent": result.cpu_percent,
        "speed_x": result.plant_s / result.wall_s,
        # plant seconds per CPU second of the process: the speed on a core of its own
        "speed_x_per_cpu": result.plant_s / result.cpu_s if result.cpu_s > 0 else nan,
    }


def _table(rows: list[dict[str, Any]]) -> str:
    cols = [
        ("tick", "tick", "s"),
        ("spin", "spin", "s"),
        ("condition", "condition", "s"),
        ("rate_hz", "Hz", "d"),
        ("warm", "warm", "s"),
        ("spin_us_end", "spin µs (end)", ".0f"),
        ("steps", "steps", "d"),
        ("lateness_us_p50", "p50 µs", ".0f"),
        ("lateness_us_p99", "p99 µs", ".0f"),
        ("lateness_us_p99_9", "p99.9 µs", ".0f"),
        ("lateness_us_max", "max µs", ".0f"),
        ("overruns", "overruns", "d"),
        ("compute_us_p50", "compute µs", ".0f"),
        ("read_us_p50", "read µs", ".0f"),
        ("write_us_p50", "write µs", ".0f"),
        ("io_us_p50", "I/O µs", ".0f"),
        ("cpu_percent", "CPU %", ".1f"),
        ("dropped_records", "dropped", "d"),
    ]
    if any(r.get("kernel_us_p99") == r.get("kernel_us_p99") for r in rows):  # --split: not NaN
        cols += [
            ("kernel_us_p99", "kernel p99 µs", ".0f"),
            ("kernel_us_p99_9", "kernel p99.9 µs", ".0f"),
            ("lock_us_p99", "GIL p99 µs", ".0f"),
            ("lock_us_p99_9", "GIL p99.9 µs", ".0f"),
            ("lock_us_max", "GIL max µs", ".0f"),
        ]
    return markdown_table(rows, cols)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


#: "off again" is the same run as "off": what the comparison reports when nothing differs
#: (the host's own run-to-run spread), side by side with the real differences
LIVE_MODES = ("off", "reading client", "stalled client", "off again")
#: ``--attribute``: the reading client's two parts on their own
ATTRIBUTE_MODES = ("off", "reading, no scrape", "scrape only", "off again")
_CLIENT_FLAGS = {
    "stalled client": ["--stall"],
    "reading, no scrape": ["--no-scrape"],
    "scrape only": ["--no-live"],
}


def live_rows(
    tmp: Path,
    seconds: float,
    priority: int,
    repeats: int,
    client_nice: int,
    modes: tuple[str, ...] = LIVE_MODES,
    split: bool = False,
) -> list[dict[str, Any]]:
    """The ``--live`` comparison: off, on with a reading client, on with a stalled client,
    ``repeats`` times.

    ``client_nice``: the client process's nice value (it shares this machine's cores with
    the daemon, which a client on another machine does not).
    """
    rows = []
    loop: dict[str, Any] = {"period": 0.01, "realtime_priority": priority}
    for n, mode in enumerate(modes * repeats):
        print(
            f"running 100 Hz for {seconds:g} s, live view and metrics: {mode} ...", file=sys.stderr
        )
        if mode in ("off", "off again"):
            rows.append({**run_once(tmp, f"l{n}", loop, seconds, split=split), "mode": mode})
            continue
        live, metrics = _free_port(), _free_port()
        extra = (
            f"[live]\nenabled = true\nport = {live}\n[metrics]\nenabled = true\nport = {metrics}\n"
        )
        client = _live_client(mode, live, metrics, seconds, client_nice)
        row = run_once(tmp, f"l{n}", loop, seconds, split=split, extra=extra)
        out, _ = client.communicate(timeout=60)
        seen = json.loads(out)
        rows.append(
            {
                **row,
                "mode": mode,
                "client_messages": seen["messages"],
                "scrapes": seen["scrapes"],
                "rss_growth_mb": (seen["rss_end_kb"] - seen["rss_start_kb"]) / 1024,
            }
        )
    return rows


def _live_client(
    mode: str, live: int, metrics: int, seconds: float, nice: int
) -> subprocess.Popen[str]:
    """bench/live_client.py in a process of its own, as a remote client would be."""
    return subprocess.Popen(
        [
            sys.executable,
            str(Path(__file__).with_name("live_client.py")),
            *("--url", f"ws://127.0.0.1:{live}"),
            *("--metrics", f"http://127.0.0.1:{metrics}/metrics"),
            *("--pid", str(os.getpid()), "--seconds", str(seconds - 2)),
            *_CLIENT_FLAGS.get(mode, []),
        ],
        stdout=subprocess.PIPE,
        text=True,
        preexec_fn=lambda: os.nice(nice),
    )


def _live_table(rows: list[dict[str, Any]]) -> str:
    for r in rows:
        r.setdefault("client_messages", 0)
        r.setdefault("scrapes", 0)
        r.setdefault("rss_growth_mb", float("nan"))
    cols = [
        ("mode", "live view and metrics", "s"),
        ("steps", "steps", "d"),
        ("lateness_us_p50", "p50 µs", ".0f"),
        ("lateness_us_p99", "p99 µs", ".0f"),
        ("lateness_us_p99_9", "p99.9 µs", ".0f"),
        ("lateness_us_max", "max µs", ".0f"),
        ("overruns", "overruns", "d"),
        ("dropped_records", "dropped", "d"),
        ("cpu_percent", "CPU %", ".1f"),
        ("client_messages", "client msgs", "d"),
        ("scrapes", "scrapes", "d"),
        ("rss_growth_mb", "RSS growth MB", ".1f"),
    ]
    if any(r.get("kernel_us_p99") == r.get("kernel_us_p99") for r in rows):  # --split: not NaN
        cols += [
            ("kernel_us_p99", "kernel p99 µs", ".0f"),
            ("lock_us_p99", "GIL p99 µs", ".0f"),
            ("lock_us_max", "GIL max µs", ".0f"),
        ]
    return markdown_table(rows, cols)


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--seconds", type=float, default=60.0, help="length of each real-time run (s), default 60"
    )
    ap.add_argument(
        "--rates", type=float, nargs="+", default=[100.0, 1000.0], help="loop rates (Hz)"
    )
    ap.add_argument(
        "--spins",
        nargs="+",
        default=["adaptive", "150"],
        help="thread tick spins side by side: 'adaptive' and/or fixed µs (default: adaptive 150)",
    )
    ap.add_argument(
        "--ticks", nargs="+", choices=["thread", "asyncio"], default=["thread", "asyncio"]
    )
    ap.add_argument(
        "--tail", action="store_true", help="also the runs of each condition at the first rate"
    )
    ap.add_argument(
        "--split",
        action="store_true",
        help="time the kernel's and the interpreter lock's part "
        "of each wake-up apart (builds a small C helper)",
    )
    ap.add_argument(
        "--client-hz", type=float, default=20.0, help="status requests/s of the 'client' condition"
    )
    ap.add_argument(
        "--priority", type=int, default=0, help="loop.realtime_priority (SCHED_FIFO), default 0"
    )
    ap.add_argument(
        "--fast-repeats", type=int, default=3, help="S1 fast-mode runs (the median is reported)"
    )
    ap.add_argument(
        "--warm",
        nargs="+",
        choices=["on", "off"],
        default=["on"],
        help="loop.warm of the thread tick's runs; 'on off': both, interleaved per round "
        "(--repeats rounds), and their medians side by side",
    )
    ap.add_argument("--json", type=Path, help="write the rows as a JSON list to this file")
    _mode_arguments(ap)
    return ap


def _mode_arguments(ap: argparse.ArgumentParser) -> None:
    """The options of the other modes: ``--live`` and ``--compare``."""
    ap.add_argument(
        "--live", action="store_true", help="compare live view and metrics on and off instead"
    )
    ap.add_argument(
        "--repeats",
        type=int,
        default=1,
        help="--live: rounds of the three runs; --compare: rounds of the pairs; otherwise: "
        "rounds of the base runs (default 1)",
    )
    ap.add_argument(
        "--attribute",
        action="store_true",
        help="--live: run the reading client without scrapes and the scrapes alone instead",
    )
    ap.add_argument(
        "--client-nice",
        type=int,
        default=0,
        help="--live: nice value of the client process (default 0)",
    )
    ap.add_argument(
        "--compare",
        type=Path,
        metavar="TREE",
        help="compare this tree's loop with the one of another source tree (e.g. a checkout "
        "of main): S1 fast and --seconds at 100 Hz, alternating, --repeats rounds",
    )
    ap.add_argument("--worker", choices=["fast", "realtime"], help=argparse.SUPPRESS)


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.worker:
        return _worker(args)
    if args.compare:
        rows = compare_rows(args.compare, args.seconds, args.priority, args.repeats)
    elif args.live:
        rows = _live_main(args)
    else:
        rows = _timing_main(args)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2) + "\n")
    return 0


def _live_main(args: argparse.Namespace) -> list[dict[str, Any]]:
    with tempfile.TemporaryDirectory(prefix="tankd-bench-") as tmpname:
        modes = ATTRIBUTE_MODES if args.attribute else LIVE_MODES
        rows = live_rows(
            Path(tmpname),
            args.seconds,
            args.priority,
            args.repeats,
            args.client_nice,
            modes,
            args.split,
        )
    print(_live_table(rows))
    p99 = {
        m: statistics.median(r["lateness_us_p99"] for r in rows if r["mode"] == m) for m in modes
    }
    for mode in modes[1:]:
        print(
            f"{mode}: median p99 lateness {p99[mode]:.0f} µs, "
            f"{p99[mode] - p99['off']:+.0f} µs against off "
            f"({p99['off']:.0f} µs), over {args.repeats} run(s) each"
        )
    return rows


def _plan(args: argparse.Namespace) -> list[tuple[float, str, str, str, str]]:
    """The real-time runs: (rate, tick, spin, condition, warm); with ``--repeats`` rounds of
    the base runs, each warm setting in turn within a round (the first changing every
    round), so that the drift of a shared machine's load falls on all alike."""
    plan: list[tuple[float, str, str, str, str]] = []
    for r in range(args.repeats):
        warms = args.warm if r % 2 == 0 else args.warm[::-1]
        for rate in args.rates:
            for tick in args.ticks:
                for spin in args.spins if tick == "thread" else ["-"]:
                    plan += [(rate, tick, spin, "base", w) for w in warms]
    if args.tail:
        plan += [
            (args.rates[0], "thread", args.spins[0], c, args.warm[0])
            for c in CONDITIONS
            if c not in ("base", "bare")
        ]
        plan.append((args.rates[0], "thread", args.spins[-1], "bare", "-"))
    return plan


def _timing_main(args: argparse.Namespace) -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="tankd-bench-") as tmpname:
        tmp = Path(tmpname)
        for n, (rate, tick, spin, condition, warm) in enumerate(_plan(args), 1):
            loop: dict[str, Any] = {
                "period": 1.0 / rate,
                "tick": tick,
                "realtime_priority": args.priority,
            }
            if spin not in ("-", "adaptive"):
                loop["spin_us"] = float(spin)
            if warm != "-":
                loop["warm"] = warm == "on"
            print(
                f"running {tick} tick ({spin}, {condition}, warm {warm}) at {rate:g} Hz "
                f"for {args.seconds:g} s ...",
                file=sys.stderr,
            )
            row = run_once(
                tmp,
                f"r{n}",
                loop,
                args.seconds,
                condition=condition,
                client_hz=args.client_hz,
                split=args.split,
            )
            rows.append({**row, "warm": warm})
        fast = [run_once(tmp, f"f{i}", {}, 250.0, fast=True) for i in range(args.fast_repeats)]
    rows.append({**_median_fast(fast), "warm": "-"})
    print(_table(rows))
    _print_ratios(rows, args)
    if len(args.warm) > 1:
        print(_warm_table(rows, args.repeats))
    return rows


#: what the warm comparison sets side by side: (row key, label)
_WARMED = (
    ("compute_us_p50", "compute µs p50"),
    ("compute_us_p99", "compute µs p99"),
    ("read_us_p50", "read µs p50"),
    ("write_us_p50", "write µs p50"),
    ("lateness_us_p99", "lateness µs p99"),
    ("lateness_us_p99_9", "lateness µs p99.9"),
    ("cpu_percent", "CPU % of one core"),
    ("rehearsals_skipped", "rehearsals skipped"),
    ("rehearsal_budget_us", "rehearsal budget µs (end)"),
)


def _warm_table(rows: list[dict[str, Any]], repeats: int) -> str:
    """Medians per warm setting of the base runs (the first rate, tick and spin) and ratios."""
    base = [r for r in rows if r["condition"] == "base" and r["warm"] in ("on", "off")]
    first = base[0]
    same = [
        r
        for r in base
        if (r["rate_hz"], r["tick"], r["spin"]) == (first["rate_hz"], first["tick"], first["spin"])
    ]
    out = []
    for key, label in _WARMED:
        med = {
            w: statistics.median(float(r[key]) for r in same if r["warm"] == w)
            for w in ("on", "off")
        }
        ratio = med["on"] / med["off"] if med["off"] else float("nan")
        out.append({"what": label, "on": med["on"], "off": med["off"], "r": ratio})
    cols = [("what", f"median of {repeats}", "s"), ("on", "warm on", ".1f")]
    return markdown_table(out, [*cols, ("off", "warm off", ".1f"), ("r", "on/off", ".3f")])


def _median_fast(fast: list[dict[str, Any]]) -> dict[str, Any]:
    """The first fast run's row with the medians of the speeds and the CPU of all."""
    return {
        **fast[0],
        "speed_x": statistics.median(r["speed_x"] for r in fast),
        "speed_x_per_cpu": statistics.median(r["speed_x_per_cpu"] for r in fast),
        "cpu_percent": statistics.median(r["cpu_percent"] for r in fast),
    }


def _print_ratios(rows: list[dict[str, Any]], args: argparse.Namespace) -> None:
    for rate in args.rates if "asyncio" in args.ticks and "thread" in args.ticks else []:
        th = next(r for r in rows if r["tick"] == "thread" and r["rate_hz"] == round(rate))
        ai = next(r for r in rows if r["tick"] == "asyncio" and r["rate_hz"] == round(rate))
        print(
            f"{rate:g} Hz: asyncio.sleep tick / thread tick lateness: p50 "
            f"{ai['lateness_us_p50'] / max(th['lateness_us_p50'], 1):.0f}x, p99 "
            f"{ai['lateness_us_p99'] / max(th['lateness_us_p99'], 1):.1f}x"
        )
    print(
        f"S1 fast mode with logging: {rows[-1]['speed_x']:.0f}x real time on the wall clock, "
        f"{rows[-1]['speed_x_per_cpu']:.0f}x per CPU second of the process "
        f"(median of {args.fast_repeats}, {rows[-1]['steps']} steps)"
    )


# ------------------------------------------------------------------ --compare: two trees


def _worker(args: argparse.Namespace) -> int:
    """One run of ``--compare`` in a process whose ``daemon`` package is the tree under test:
    its row as JSON on stdout."""
    with tempfile.TemporaryDirectory(prefix="tankd-bench-") as tmpname:
        if args.worker == "fast":
            row = run_once(Path(tmpname), "f", {}, 250.0, fast=True)
        else:
            loop = {"period": 0.01, "tick": "thread", "realtime_priority": args.priority}
            row = run_once(Path(tmpname), "r", loop, args.seconds)
    print(json.dumps(row))
    return 0


def compare_rows(other: Path, seconds: float, priority: int, repeats: int) -> list[dict[str, Any]]:
    """This tree's loop against ``other``'s: one S1 fast run and one real-time run at 100 Hz
    (thread tick, recorder on) per tree and round, the trees alternating (the first of a
    round changes every round), so that the drift of a shared machine's load falls on both
    alike. Prints each run, the medians per tree and their ratios (this / other)."""
    rows: list[dict[str, Any]] = []
    for r, name, tree in compared_trees(other, repeats):
        for mode in ("fast", "realtime"):
            print(f"round {r}: {name} tree ({tree}), {mode} ...", file=sys.stderr)
            args = [mode, "--seconds", str(seconds), "--priority", str(priority)]
            watch = _cpu_watch(priority) if mode == "realtime" else None
            row = {**_NO_WATCH, **run_in_tree(__file__, tree, args, watch)}
            rows.append({**row, "tree": name, "round": r})
    _print_compare(rows, repeats)
    return rows


#: the fields of the outside CPU watch (:class:`common.TreeCpu`), NaN where there is none
_NO_WATCH = dict.fromkeys(("loop_thread_cpu_percent", "daemon_cpu_percent"), float("nan"))


def _cpu_watch(priority: int) -> Any:
    """``--compare``'s real-time runs: the daemon's CPU watched from outside, when its loop's
    thread can be told from the others by its SCHED_FIFO priority (else no watch)."""
    return (lambda pid: TreeCpu(pid, priority)) if priority > 0 else None


#: what ``--compare`` sets side by side: (row key, which runs, label)
_COMPARED = (
    ("speed_x", "fast", "S1 fast: x real time (wall)"),
    ("speed_x_per_cpu", "fast", "S1 fast: x real time per CPU second"),
    ("lateness_us_p50", "thread", "100 Hz: lateness p50 µs"),
    ("lateness_us_p99", "thread", "100 Hz: lateness p99 µs"),
    ("lateness_us_p99_9", "thread", "100 Hz: lateness p99.9 µs"),
    ("lateness_us_max", "thread", "100 Hz: lateness max µs"),
    ("overruns", "thread", "100 Hz: overruns"),
    ("compute_us_p50", "thread", "100 Hz: compute p50 µs"),
    ("io_us_p50", "thread", "100 Hz: read + write p50 µs"),
    ("cpu_percent", "thread", "100 Hz: CPU % of the loop's process"),
    ("loop_thread_cpu_percent", "thread", "100 Hz: CPU % of the loop's thread"),
    ("daemon_cpu_percent", "thread", "100 Hz: CPU % of all the daemon's processes"),
)


def _print_compare(rows: list[dict[str, Any]], repeats: int) -> None:
    cols = [
        ("round", "round", "d"),
        ("tree", "tree", "s"),
        ("tick", "tick", "s"),
        ("steps", "steps", "d"),
        ("speed_x", "x real time", ".1f"),
        ("lateness_us_p50", "p50 µs", ".0f"),
        ("lateness_us_p99", "p99 µs", ".0f"),
        ("overruns", "overruns", "d"),
        ("compute_us_p50", "compute µs", ".0f"),
        ("read_us_p50", "read µs", ".0f"),
        ("write_us_p50", "write µs", ".0f"),
        ("cpu_percent", "CPU %", ".1f"),
        ("loop_thread_cpu_percent", "loop thread CPU %", ".1f"),
        ("daemon_cpu_percent", "daemon CPU %", ".1f"),
    ]
    print(markdown_table(rows, cols))
    print()
    summary = []
    for key, tick, label in _COMPARED:
        med = tree_medians(rows, key, tick=tick)
        ratio = med["this"] / med["other"] if med["other"] else float("nan")
        summary.append({"what": label, "this": med["this"], "other": med["other"], "r": ratio})
    cols = [("what", f"median of {repeats}", "s"), ("this", "this tree", ".1f")]
    print(markdown_table(summary, [*cols, ("other", "other tree", ".1f"), ("r", "ratio", ".3f")]))


if __name__ == "__main__":
    raise SystemExit(main())
