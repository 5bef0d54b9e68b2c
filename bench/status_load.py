"""What a status client costs the loop: 100 Hz lateness with a client at 20 requests/s and without,
side by side.

Runs the real service (FMU, ADP-2, recorder on) in real time ``--repeats`` times in each
condition, alternating (``base``: socket idle; ``client``: a status client in a process of
its own asking ``status`` at ``--client-hz`` over one connection), and reports each run
and the medians' ratio of the p99 lateness.

    python bench/status_load.py                      # 3 x 30 s in each condition
    python bench/status_load.py --seconds 10 --repeats 2 --json status_load.json

Goal: with the client, p99 within max(2x, +20 µs) of the run without it; 0 overruns.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
from pathlib import Path
from typing import Any

from common import markdown_table
from loop_timing import run_once

#: the table's columns: ``(key, header, format)``
COLUMNS = [
    ("condition", "condition", "s"),
    ("steps", "steps", "d"),
    ("status_replies", "status replies", "d"),
    ("lateness_us_p50", "p50 µs", ".0f"),
    ("lateness_us_p99", "p99 µs", ".0f"),
    ("lateness_us_p99_9", "p99.9 µs", ".0f"),
    ("lateness_us_max", "max µs", ".0f"),
    ("overruns", "overruns", "d"),
    ("cpu_percent", "CPU %", ".1f"),
]


def _parser() -> argparse.ArgumentParser:
    """The command line of this benchmark."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--seconds", type=float, default=30.0, help="length of each run (s), default 30"
    )
    ap.add_argument("--repeats", type=int, default=3, help="runs per condition, default 3")
    ap.add_argument(
        "--client-hz", type=float, default=20.0, help="status requests per second, default 20"
    )
    ap.add_argument(
        "--priority", type=int, default=0, help="loop.realtime_priority (SCHED_FIFO), default 0"
    )
    ap.add_argument("--json", type=Path, help="write the rows as JSON to this file")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="tankd-status-") as tmpname:
        tmp = Path(tmpname)
        for i in range(args.repeats):
            for condition in ("base", "client"):
                print(
                    f"run {i + 1}/{args.repeats}: {condition} for {args.seconds:g} s ...",
                    file=sys.stderr,
                )
                loop = {"period": 0.01, "realtime_priority": args.priority}
                rows.append(
                    run_once(
                        tmp,
                        f"{condition}{i}",
                        loop,
                        args.seconds,
                        condition=condition,
                        client_hz=args.client_hz,
                    )
                )
    print(markdown_table(rows, COLUMNS))
    med = {
        c: statistics.median(r["lateness_us_p99"] for r in rows if r["condition"] == c)
        for c in ("base", "client")
    }
    print(
        f"p99 lateness, median of {args.repeats}: {med['base']:.0f} µs without, "
        f"{med['client']:.0f} µs with a "
        f"status client at {args.client_hz:g}/s: {med['client'] / max(med['base'], 1.0):.2f}x, "
        f"{med['client'] - med['base']:+.0f} µs"
    )
    if args.json:
        args.json.write_text(json.dumps({"rows": rows, "p99_median_us": med}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
