"""The cost of recording a duration: ``Histogram.add`` (one value) and ``HistogramSet.add``
(the loop's five of a cycle), in ns per call.

Both record into the log-linear bins of :mod:`daemon.metrics`; the values cover the
1 µs bins, several octaves and the last bin. ``--repeats`` rounds of ``timeit`` (the median
of each round's repeats, and their best: the least disturbed by the other processes of a
shared machine). ``--compare TREE`` alternates this tree with another source tree
round by round, each round in a process whose ``daemon`` package is that tree's (any tree
with ``Histogram`` and ``HistogramSet``), and prints the median ratio.

    python bench/histogram_add.py
    python bench/histogram_add.py --compare /tmp/main --repeats 6 --json histogram_add.json
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import timeit
from pathlib import Path
from typing import Any

from common import compared_trees, markdown_table, run_in_tree, tree_medians

#: durations (µs) recorded in turn: a 1 µs bin, two octaves, a long stall, beyond the limit
VALUES = (3.0, 250.0, 1500.0, 48_000.0, 7.5e6, 2e8)


def time_adds(number: int = 20_000, repeat: int = 7) -> dict[str, Any]:
    """ns per ``Histogram.add`` and per ``HistogramSet.add`` (the median of ``repeat``)."""
    from daemon.metrics.histogram import Histogram, HistogramSet

    h, hs = Histogram(), HistogramSet()

    def single() -> None:
        for v in VALUES:
            h.add(v)

    def cycle() -> None:
        hs.add(3.0, 250.0, 1500.0, 48_000.0, 7.5e6)

    row = {}
    for name, f, n in (("single", single, len(VALUES)), ("cycle", cycle, 1)):
        ns = [t / (number * n) * 1e9 for t in timeit.repeat(f, number=number, repeat=repeat)]
        row[f"{name}_ns"], row[f"{name}_best_ns"] = statistics.median(ns), min(ns)
    return row


COLUMNS = [
    ("single_ns", "Histogram.add (ns)", ".0f"),
    ("single_best_ns", "best", ".0f"),
    ("cycle_ns", "HistogramSet.add (ns)", ".0f"),
    ("cycle_best_ns", "best", ".0f"),
]


def compare(other: Path, repeats: int) -> list[dict[str, Any]]:
    """This tree against ``other``, alternating, ``repeats`` rounds each."""
    rows = []
    for r, name, tree in compared_trees(other, repeats):
        print(f"round {r}: {name} tree ({tree}) ...", file=sys.stderr)
        rows.append({**run_in_tree(__file__, tree, []), "tree": name, "round": r})
    print(markdown_table(rows, [("round", "round", "d"), ("tree", "tree", "s"), *COLUMNS]))
    for key, _, _ in COLUMNS:
        med = tree_medians(rows, key)
        print(
            f"{key}: median this {med['this']:.0f}, other {med['other']:.0f}, "
            f"ratio {med['this'] / med['other']:.3f}"
        )
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=3, help="rounds (per tree), default 3")
    ap.add_argument("--compare", type=Path, metavar="TREE", help="another source tree")
    ap.add_argument("--json", type=Path, help="write the rows as a JSON list to this file")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        print(json.dumps(time_adds()))
        return 0
    if args.compare:
        rows = compare(args.compare, args.repeats)
    else:
        rows = [time_adds() for _ in range(args.repeats)]
        print(markdown_table(rows, COLUMNS))
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
