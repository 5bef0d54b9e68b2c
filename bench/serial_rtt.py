"""Serial path timing: SET_READ round trips over a pty and over localhost TCP, and the loop's
lateness.

Part 1 starts two real ``tankd emulate`` processes (real time, no trace), one on a
pseudo-terminal and one on a TCP port on 127.0.0.1, opens the serial driver on each and
times ``write(u)`` (one SET_READ round trip, including encoding, decoding and the
driver's checks) ``--n`` times, alternating between the two links so that both see the
same machine load. It reports median, p99 and max per link and the ratio of medians.

Part 2 runs the real service (loop thread, MCAP recorder, control socket; the fixed-voltage
controller, so that the numbers are the loop's and the driver's) in real time at 100 Hz for
``--seconds``, once with the serial driver against a real-time emulator on a
pty and once with the FMU driver, one after the other, and reports the wake-up lateness
of the cycles (p50/p99/max), overruns and the driver's timeouts and retries.

Part 3 times the driver's cycle (``read()`` then ``stop()``, the loop's cycle with the pump
stopped) against a board that hears nothing (a lock-step emulator gone deaf), with the
default settings: every request of the cycle shares one budget (80 % of the 10 ms
period), so the cycle must end within the period; it reports median and max cycle time
and how many cycles took longer than the period.

    python bench/serial_rtt.py [--n 10000] [--seconds 20] [--deaf-cycles 200] [--json FILE]

Absolute times depend on the machine and its load; compare the ratios.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import platform
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from common import markdown_table
from hil import Emulator

from daemon.model import PlantParams
from daemon.service.parts import build
from daemon.service.run import Service
from daemon.service.settings import load_settings
from drivers.base import PlantTimeout
from drivers.serial_board import SerialBoardDriver, make


def _stats(us: list[float]) -> dict[str, float]:
    a = np.asarray(us)
    return {
        "n": int(a.size),
        "median_us": float(np.median(a)),
        "p99_us": float(np.percentile(a, 99)),
        "max_us": float(a.max()),
    }


def round_trips(tmp: Path, n: int) -> list[dict[str, Any]]:
    """Time ``n`` SET_READ round trips per link, interleaved."""
    p = PlantParams()
    with (
        Emulator(tmp, name="pty", trace=False) as pty,
        Emulator(tmp, where="tcp", name="tcp", trace=False) as tcp,
    ):
        drivers: dict[str, SerialBoardDriver] = {}
        for label, emu in (("pty", pty), ("tcp", tcp)):
            d = make({"port": emu.port, "reply_timeout_ms": 100.0, "cycle_budget_ms": 200.0}, p)
            d.open()
            d.read()
            drivers[label] = d
        times: dict[str, list[float]] = {k: [] for k in drivers}
        u = np.linspace(p.u_min, p.u_max, 97)
        for i in range(n):
            for label, d in drivers.items():
                t0 = time.perf_counter_ns()
                d.write(float(u[i % len(u)]))
                times[label].append((time.perf_counter_ns() - t0) / 1000.0)
                d.read()
        rows = []
        for label, d in drivers.items():
            d.close()
            c = d.counters()
            rows.append(
                {
                    "link": label,
                    "port": (pty if label == "pty" else tcp).port,
                    **_stats(times[label]),
                    "timeouts": c.get("timeout", 0),
                    "retries": c.get("retries", 0),
                }
            )
    return rows


def deaf_cycles(tmp: Path, n: int) -> dict[str, Any]:
    """Time ``n`` cycles (read, then stop) of the default driver against a deaf board."""
    with Emulator(tmp, "--lockstep", "--faults", "deaf@0.05", name="deaf", trace=False) as emu:
        d = make({"port": emu.port}, PlantParams())
        d.open()
        d.read()
        for _ in range(5):  # board time 0.05 s: deaf from now on
            d.write(0.7)
            d.read()
        times = []
        for _ in range(n):
            t0 = time.perf_counter_ns()
            for call in (d.read, d.stop):
                with contextlib.suppress(PlantTimeout):
                    call()
            times.append((time.perf_counter_ns() - t0) / 1000.0)
        d.close()
    period_us = 1e6 * d.period
    return {
        **_stats(times),
        "budget_us": 1e6 * d.budget_s,
        "period_us": period_us,
        "over_period": int(sum(t > period_us for t in times)),
        "budget_spent": d.counters().get("budget_spent", 0),
    }


def loop_run(tmp: Path, plant: str, seconds: float, port: str = "") -> dict[str, Any]:
    """One real-time service run at 100 Hz; its lateness row."""
    cfg = tmp / f"{plant}.toml"
    cfg.write_text('[service]\nstatus_line = "off"\nnotify = false\n')
    args = argparse.Namespace(
        config=cfg,
        plant=plant,
        port=port or None,
        controller="fixed",
        scenario="S1",
        setpoint=None,
        duration=seconds,
        fast=False,
        log_dir=tmp / f"log-{plant}",
        socket=str(tmp / f"{plant}.sock"),
    )
    settings = load_settings(args)
    controller, driver, recorder = build(settings)
    code, result = asyncio.run(Service(settings, controller, driver, recorder).run())
    if result is None or code != 0:
        raise RuntimeError(f"the {plant} run failed with exit code {code}")
    counters = driver.counters() if isinstance(driver, SerialBoardDriver) else {}
    lat = result.lateness
    return {
        "plant": plant,
        "steps": result.steps,
        "lateness_us_p50": lat["lateness_us_p50"],
        "lateness_us_p99": lat["lateness_us_p99"],
        "lateness_us_max": lat["lateness_us_max"],
        "overruns": result.overruns,
        "timeouts": counters.get("timeout", 0),
        "retries": counters.get("retries", 0),
    }


#: the tables' columns: ``(key, header, format)``
RTT_COLUMNS = [
    ("link", "link", "s"),
    ("n", "n", "d"),
    ("median_us", "median µs", ".0f"),
    ("p99_us", "p99 µs", ".0f"),
    ("max_us", "max µs", ".0f"),
    ("timeouts", "timeouts", "d"),
]
LOOP_COLUMNS = [
    ("plant", "driver", "s"),
    ("steps", "steps", "d"),
    ("lateness_us_p50", "p50 µs", ".0f"),
    ("lateness_us_p99", "p99 µs", ".0f"),
    ("lateness_us_max", "max µs", ".0f"),
    ("overruns", "overruns", "d"),
    ("timeouts", "timeouts", "d"),
    ("retries", "retries", "d"),
]
DEAF_COLUMNS = [
    ("n", "cycles", "d"),
    ("budget_us", "budget µs", ".0f"),
    ("median_us", "median µs", ".0f"),
    ("p99_us", "p99 µs", ".0f"),
    ("max_us", "max µs", ".0f"),
    ("over_period", "> period", "d"),
]


def _parser() -> argparse.ArgumentParser:
    """The command line of this benchmark."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=10000, help="round trips per link (default 10000)")
    ap.add_argument(
        "--seconds", type=float, default=20.0, help="length of each 100 Hz loop run (s), default 20"
    )
    ap.add_argument(
        "--deaf-cycles",
        type=int,
        default=200,
        help="driver cycles against a deaf board (default 200)",
    )
    ap.add_argument("--json", type=Path, help="write the results as JSON to this file")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="tankd-serial-bench-") as name:
        tmp = Path(name)
        print(f"timing {args.n} SET_READ round trips per link ...", file=sys.stderr)
        rtt = round_trips(tmp, args.n)
        print(
            f"running the 100 Hz loop for {args.seconds:g} s on the serial board, then on the FMU "
            "...",
            file=sys.stderr,
        )
        with Emulator(tmp, name="loop", trace=False) as emu:
            loops = [loop_run(tmp, "serial", args.seconds, emu.port)]
        loops.append(loop_run(tmp, "fmu", args.seconds))
        print(f"timing {args.deaf_cycles} driver cycles against a deaf board ...", file=sys.stderr)
        deaf = deaf_cycles(tmp, args.deaf_cycles)
    print("SET_READ round trip (driver.write), interleaved:")
    print(
        markdown_table(
            rtt,
            RTT_COLUMNS,
        )
    )
    ratio = rtt[1]["median_us"] / rtt[0]["median_us"]
    print(f"tcp / pty median: {ratio:.2f}")
    print("\nloop lateness at 100 Hz (real time, recorder on):")
    print(
        markdown_table(
            loops,
            LOOP_COLUMNS,
        )
    )
    print("\ndriver cycle (read, stop) against a deaf board, one budget per cycle:")
    print(
        markdown_table(
            [deaf],
            DEAF_COLUMNS,
        )
    )
    if args.json:
        doc = {"round_trip": rtt, "tcp_over_pty_median": ratio, "loop": loops, "deaf": deaf}
        doc.update(machine=platform.platform(), python=sys.version.split()[0])
        args.json.write_text(json.dumps(doc, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
