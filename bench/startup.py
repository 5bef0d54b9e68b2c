"""Start-up time of the light commands beside a bare interpreter: ``tankd --help``,
``tankd status`` and ``tankd setpoint`` (against a socket that does not exist, so that the
time is the start-up and the error, no daemon), and ``python -c pass``.

Each command runs as ``python -m daemon ...`` in a fresh process, ``--repeats`` times,
interleaved command by command so that the drift of a shared machine's load falls on all
alike. The table gives each command's median and best wall time, its median excess over
the bare interpreter's median, and the number of modules it imported (``sys.modules`` at
exit, from a separate run).

    python bench/startup.py
    python bench/startup.py --repeats 20 --json startup.json
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from common import markdown_table

#: the light commands: name -> arguments after ``tankd`` ({sock}: a socket that does not exist)
COMMANDS: dict[str, list[str]] = {
    "--help": ["--help"],
    "status": ["status", "--socket", "{sock}"],
    "setpoint": ["setpoint", "H1=0.10", "--socket", "{sock}"],
}

#: counts the modules a command imported: runs the command line in-process, then reports
_COUNT = """
import sys
from daemon.cli import main
sys.argv = ["tankd", *sys.argv[1:]]
try:
    main()
except SystemExit:
    pass
print(len(sys.modules), file=sys.__stderr__)
"""


def _argv(name: str, sock: Path) -> list[str]:
    if name == "bare":
        return [sys.executable, "-c", "pass"]
    return [sys.executable, "-m", "daemon", *(a.format(sock=sock) for a in COMMANDS[name])]


def _wall(argv: list[str]) -> float:
    t0 = time.perf_counter()
    subprocess.run(argv, capture_output=True, check=False)
    return time.perf_counter() - t0


def _modules(name: str, sock: Path) -> int:
    if name == "bare":
        code = "import sys; print(len(sys.modules), file=sys.stderr)"
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    else:
        args = [a.format(sock=sock) for a in COMMANDS[name]]
        out = subprocess.run(
            [sys.executable, "-c", _COUNT, *args], capture_output=True, text=True, check=False
        )
    return int(out.stderr.strip().splitlines()[-1])


def measure(repeats: int) -> list[dict[str, Any]]:
    """One row per command (and the bare interpreter): wall times in ms, modules imported."""
    names = ["bare", *COMMANDS]
    with tempfile.TemporaryDirectory() as tmp:
        sock = Path(tmp) / "absent.sock"
        times: dict[str, list[float]] = {n: [] for n in names}
        for _ in range(repeats):
            for n in names:
                times[n].append(_wall(_argv(n, sock)))
        modules = {n: _modules(n, sock) for n in names}
    bare = statistics.median(times["bare"])
    return [
        {
            "command": "python -c pass" if n == "bare" else f"tankd {n}",
            "median_ms": 1e3 * statistics.median(times[n]),
            "best_ms": 1e3 * min(times[n]),
            "excess_ms": 1e3 * (statistics.median(times[n]) - bare),
            "ratio": statistics.median(times[n]) / bare,
            "modules": modules[n],
            "repeats": repeats,
        }
        for n in names
    ]


COLUMNS = [
    ("command", "command", "s"),
    ("median_ms", "median (ms)", ".0f"),
    ("best_ms", "best (ms)", ".0f"),
    ("excess_ms", "over bare (ms)", ".0f"),
    ("ratio", "x bare", ".2f"),
    ("modules", "modules", "d"),
]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=10, help="runs per command, default 10")
    ap.add_argument("--json", type=Path, help="write the rows as a JSON list to this file")
    args = ap.parse_args(argv)
    rows = measure(args.repeats)
    print(markdown_table(rows, COLUMNS))
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
