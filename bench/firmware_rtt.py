"""SET_READ round trip at 100 Hz: the firmware on the simulated ATmega2560 beside the Python board.

Starts two real ``tankd emulate`` processes on pseudo-terminals: the Python emulator (real
time) and ``--firmware`` (the MT-BOARD ELF on simavr, real time; ``make -C firmware``
first), opens the serial driver on each and times ``write(u)`` (one SET_READ round trip:
encoding, the pty, the board, the reply, decoding and the driver's checks) at 100 Hz,
the two boards served in turn within each 10 ms period so that both see the same machine
load. Reports p50, p99 and max per board and the ratio of medians. The firmware's reply
(16 bytes) is paced by the simulated UART at 115200 baud, 1.4 ms on the wire, as on a
real board; the Python board writes its reply at once.

    python bench/firmware_rtt.py [--n 3000] [--priority 30] [--json FILE]

With ``--priority P`` (default 30; 0 leaves it out) a third board runs the firmware at
SCHED_FIFO P (``tankd emulate --firmware --priority``), as independent hardware would be.

Absolute times depend on the machine and its load; compare the two boards.
"""

from __future__ import annotations

import argparse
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
from drivers.avrsim import build
from drivers.base import PlantFault
from drivers.serial_board import SerialBoardDriver, make

COLUMNS = [
    ("board", "board", "s"),
    ("n", "n", "d"),
    ("p50_us", "p50 [µs]", ".0f"),
    ("p99_us", "p99 [µs]", ".0f"),
    ("max_us", "max [µs]", ".0f"),
    ("timeouts", "timeouts", "d"),
]


def _stats(label: str, us: list[float], timeouts: int) -> dict[str, Any]:
    a = np.asarray(us)
    return {
        "board": label,
        "n": int(a.size),
        "p50_us": float(np.median(a)),
        "p99_us": float(np.percentile(a, 99)),
        "max_us": float(a.max()),
        "timeouts": timeouts,
    }


def round_trips(tmp: Path, n: int, priority: int) -> list[dict[str, Any]]:
    """``n`` SET_READ round trips per board at 100 Hz, the boards in turn each period.

    With ``priority`` > 0 a third board runs the firmware with ``--priority``: the simulated
    chip at SCHED_FIFO, out of reach of the host's other load.
    """
    elf = build("avr")
    build("sim")
    p = PlantParams()
    boards = {
        "python emulator": Emulator(tmp, name="python", trace=False),
        "firmware on simavr": Emulator(tmp, "--firmware", str(elf), name="firmware", trace=False),
    }
    if priority:
        boards[f"firmware, SCHED_FIFO {priority}"] = Emulator(
            tmp, "--firmware", str(elf), "--priority", str(priority), name="fifo", trace=False
        )
    with contextlib.ExitStack() as stack:
        drivers: dict[str, SerialBoardDriver] = {}
        for label, emu in boards.items():
            stack.enter_context(emu)
            d = make(
                {
                    "port": emu.port,
                    "reply_timeout_ms": 100.0,
                    "cycle_budget_ms": 200.0,
                    "watchdog_ms": 2000,
                },
                p,
            )
            d.open()
            d.read()
            drivers[label] = d
        times: dict[str, list[float]] = {k: [] for k in drivers}
        timeouts = dict.fromkeys(drivers, 0)
        u = np.linspace(p.u_min, p.u_max, 97)
        due = time.monotonic()
        for i in range(n):
            due += 0.01
            time.sleep(max(0.0, due - time.monotonic()))
            for label, d in drivers.items():
                t0 = time.perf_counter_ns()
                try:
                    d.write(float(u[i % len(u)]))
                except PlantFault:  # a late reply is counted, not fatal: the timing is measured
                    timeouts[label] += 1
                    continue
                times[label].append((time.perf_counter_ns() - t0) / 1000.0)
        for d in drivers.values():
            d.stop()
            d.close()
    return [_stats(k, v, timeouts[k]) for k, v in times.items()]


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=3000, help="round trips per board (at 100 Hz)")
    ap.add_argument(
        "--priority",
        type=int,
        default=30,
        help="also time the firmware at this SCHED_FIFO priority (0: not)",
    )
    ap.add_argument("--json", type=Path, help="write the results here")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="tankd-firmware-bench-") as name:
        print(f"timing {args.n} SET_READ round trips per board at 100 Hz ...", file=sys.stderr)
        rows = round_trips(Path(name), args.n, args.priority)
    print("SET_READ round trip (driver.write) at 100 Hz, the boards in turn:")
    print(markdown_table(rows, COLUMNS))
    ratio = rows[1]["p50_us"] / rows[0]["p50_us"]
    print(f"firmware / python emulator median: {ratio:.2f}")
    if args.json:
        doc = {"round_trip": rows, "firmware_over_python_median": ratio}
        doc.update(machine=platform.platform(), python=sys.version.split()[0])
        args.json.write_text(json.dumps(doc, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
