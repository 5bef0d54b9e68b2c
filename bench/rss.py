"""Memory against run length: the peak RSS of a short and a ten times longer fast run, side by side.

Runs ``tankd run --fast`` (FMU plant, ADP-2, logging on) for ``--steps`` and for ten times
as many steps, each in a process of its own, ``--repeats`` times alternately, and reports
each run's peak resident set size (``ru_maxrss`` from ``wait4``) and the median of the
differences, after one uncounted warm-up run (the first run on a machine fills the design
and compile caches, which takes memory of its own). A daemon whose memory does not grow with the
run's length shows the same
peak for both.

    python bench/rss.py                          # 30 000 and 300 000 steps
    python bench/rss.py --steps 3000 --json rss.json

Goal: the long run's peak within 8 MB of the short one's.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

from common import markdown_table


def run(steps: int, tmp: Path, tag: str, queue_size: int | None = None) -> dict[str, Any]:
    """One fast run of ``steps`` steps at 100 Hz; its steps and peak RSS (MB)."""
    extra: list[str] = []
    if queue_size is not None:
        cfg = tmp / f"{tag}.toml"
        cfg.write_text(f"[recorder]\nqueue_size = {queue_size}\n")
        extra = ["--config", str(cfg)]
    cmd = [
        sys.executable,
        "-m",
        "daemon",
        "run",
        *extra,
        "--plant",
        "fmu",
        "--controller",
        "ADP-2",
        "--fast",
        "--duration",
        str(steps * 0.01),
        "--log-dir",
        str(tmp / tag),
        "--socket",
        str(tmp / f"{tag}.sock"),
    ]
    out_path, err_path = tmp / f"{tag}.out", tmp / f"{tag}.err"
    with open(out_path, "w") as out, open(err_path, "w") as err:
        proc = subprocess.Popen(cmd, stdout=out, stderr=err, text=True)
        _, status, usage = os.wait4(proc.pid, 0)  # the child's own peak RSS, not the benchmark's
        proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0:
        raise RuntimeError(f"tankd exited with {proc.returncode}: {err_path.read_text()[-2000:]}")
    m = re.search(r"tankd: (\d+) steps", out_path.read_text())
    return {"steps": int(m.group(1)) if m else -1, "peak_rss_mb": usage.ru_maxrss / 1024.0}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--steps", type=int, default=30_000, help="steps of the short run (the long one: 10x)"
    )
    ap.add_argument(
        "--repeats", type=int, default=3, help="pairs of runs (the median difference is reported)"
    )
    ap.add_argument(
        "--queue-size",
        type=int,
        help="recorder.queue_size (default: the recorder's): in fast mode "
        "the loop outruns the writer and the queue's depth sets the peak",
    )
    ap.add_argument("--json", type=Path, help="write the rows as JSON to this file")
    args = ap.parse_args(argv)
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="tankd-rss-") as tmpname:
        tmp = Path(tmpname)
        print(
            "warm-up run (not counted: the first run fills the design and compile caches) ...",
            file=sys.stderr,
        )
        run(1000, tmp, "warmup")
        for i in range(args.repeats):
            for n in (args.steps, 10 * args.steps):
                print(f"fast run of {n} steps ({i + 1}/{args.repeats}) ...", file=sys.stderr)
                rows.append({"pair": i + 1, **run(n, tmp, f"r{i}-{n}", args.queue_size)})
    short = [r["peak_rss_mb"] for r in rows if r["steps"] == args.steps]
    long = [r["peak_rss_mb"] for r in rows if r["steps"] == 10 * args.steps]
    diff = statistics.median(b - a for a, b in zip(short, long))
    print(
        markdown_table(
            rows,
            [("pair", "pair", "d"), ("steps", "steps", "d"), ("peak_rss_mb", "peak RSS MB", ".1f")],
        )
    )
    print(
        f"peak RSS, {10 * args.steps} steps minus {args.steps} steps: median {diff:+.1f} MB "
        f"over {args.repeats} pair(s) (goal: within 8 MB)"
    )
    if args.json:
        args.json.write_text(
            json.dumps({"rows": rows, "median_difference_mb": diff}, indent=2) + "\n"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
