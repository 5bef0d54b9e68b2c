"""Helpers shared by the benchmark scripts (run as ``python bench/NAME.py``)."""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

# the benchmarks share the harness of the hardware-in-the-loop tests (tests/hil.py: a real
# ``tankd emulate`` in a child process), which is not part of the installed package
sys.path.append(str(Path(__file__).resolve().parents[1] / "tests"))


def markdown_table(rows: list[dict[str, Any]], cols: list[tuple[str, str, str]]) -> str:
    """Rows as a Markdown table; ``cols`` are ``(key, header, format spec)``."""
    out = ["| " + " | ".join(h for _, h, _ in cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        out.append("| " + " | ".join(format(r[k], f) for k, _, f in cols) + " |")
    return "\n".join(out)


def status_client(sock: Path, hz: float) -> subprocess.Popen[str]:
    """A process that asks ``status`` at ``hz`` over one connection to ``sock`` until it is
    terminated.

    A process of its own, so that its interpreter is not the daemon's: what the daemon pays
    is its own side of the requests. It prints ``<ok> <limited> <errors>`` when terminated.
    """
    code = f"""
import json, signal, socket, sys, time
counts = [0, 0, 0]
def done(*_):
    print(*counts, flush=True)
    sys.exit(0)
signal.signal(signal.SIGTERM, done)
period = 1.0 / {hz!r}
s = None
next_t = time.monotonic()
while True:
    try:
        if s is None:
            s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            s.connect({str(sock)!r})
            f = s.makefile("rwb")
        f.write(b'{{"cmd": "status"}}\\n')
        f.flush()
        reply = json.loads(f.readline())
        counts[0 if reply.get("ok") else 1] += 1
    except (OSError, ValueError):
        counts[2] += 1
        s = None
    next_t += period
    time.sleep(max(0.0, next_t - time.monotonic()))
"""
    return subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)


def stop_client(proc: subprocess.Popen[str]) -> tuple[int, int, int]:
    """Terminate a :func:`status_client`; its (ok, rate-limited, failed) request counts."""
    proc.terminate()
    out, _ = proc.communicate(timeout=10)
    ok, limited, failed = (int(x) for x in (out.split() or ["0", "0", "0"]))
    return ok, limited, failed


def compared_trees(other: Path, repeats: int) -> Iterator[tuple[int, str, Path]]:
    """``(round, "this" | "other", tree)`` for ``--compare``: this source tree and ``other``
    in ``repeats`` rounds, the first of a round changing every round, so that the drift of a
    shared machine's load falls on both alike."""
    trees = {"this": Path(__file__).resolve().parents[1], "other": other.resolve()}
    for r in range(repeats):
        for name in ("this", "other") if r % 2 == 0 else ("other", "this"):
            yield r + 1, name, trees[name]


def tree_medians(rows: list[dict[str, Any]], key: str, **match: Any) -> dict[str, float]:
    """``--compare``: the median of ``key`` over each tree's rows (``"this"``, ``"other"``),
    among the rows whose fields equal ``match``."""
    return {
        t: statistics.median(
            r[key] for r in rows if r["tree"] == t and all(r[k] == v for k, v in match.items())
        )
        for t in ("this", "other")
    }


def run_in_tree(script: str, tree: Path, args: list[str]) -> dict[str, Any]:
    """Run ``script --worker ARGS`` in a process whose ``daemon`` package is ``tree``'s; its row:
    the JSON object on the last line of its output."""
    env = {**os.environ, "PYTHONPATH": str(tree)}
    cmd = [sys.executable, script, "--worker", *args]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise RuntimeError(f"the run of {tree} failed: {proc.stderr[-2000:]}")
    return dict(json.loads(proc.stdout.splitlines()[-1]))
