"""The fast cycle's cost: µs per step of ``ControlLoop.run_fast`` on S1 with the FMU, no log.

The daemon's own path (settings, ``build``, the loop on the FMU driver on virtual time) with
the records discarded, so that what is timed is the plant, the control and the loop's own
Python. ``--repeats`` runs of S1 (25 000 steps each); the median µs per step.

``--compare TREE`` sets this tree's cycle beside another source tree's (a checkout of main,
say): the trees alternate run by run, each run in a process of its own whose ``daemon``
package is that tree's, so that the drift of a shared machine's load falls on both alike
(the other tree needs :func:`daemon.tools.campaign_runs.fast_loop`, which this script runs).
``--profile`` runs S1 once under cProfile and prints the functions by their own time;
``--parts`` (with ``--compare``) also times the loop's parts after each run, in a steady
state (:func:`time_parts`), and prints their medians per tree.

    python bench/fast_cycle.py --repeats 5
    python bench/fast_cycle.py --compare /tmp/main --repeats 6 --json fast_cycle.json
    python bench/fast_cycle.py --compare /tmp/main --repeats 3 --parts
    python bench/fast_cycle.py --profile
"""

from __future__ import annotations

import argparse
import cProfile
import json
import pstats
import statistics
import sys
import time
import timeit
from pathlib import Path
from typing import Any

from common import compared_trees, markdown_table, run_in_tree, tree_medians


def _discard(_rec: dict[str, Any]) -> bool:
    return True


def _event(_kind: str, _message: str, **_fields: Any) -> bool:
    return True


def run_s1(profile: bool = False, parts: bool = False) -> dict[str, Any]:
    """One S1 run on the FMU in fast mode without a log: its steps, wall time and µs per step
    (``parts``: then :func:`time_parts`)."""
    from daemon.service.settings import load_settings
    from daemon.tools.campaign_runs import fast_loop

    s = load_settings(argparse.Namespace(plant="fmu", scenario="S1", fast=True))
    with fast_loop(s, _discard, _event) as (loop, _):
        prof = cProfile.Profile() if profile else None
        t0 = time.perf_counter()
        if prof is not None:
            prof.enable()
        result = loop.run_fast()
        if prof is not None:
            prof.disable()
        wall = time.perf_counter() - t0
        row: dict[str, Any] = {"steps": result.steps, "wall_s": wall}
        row["us_per_step"] = 1e6 * wall / result.steps
        if parts:
            row["parts"] = time_parts(loop, loop.driver)
    if prof is not None:
        pstats.Stats(prof).sort_stats("tottime").print_stats(25)
    return row


#: ``--parts``: the loop's parts timed in a steady state (µs per call)
PARTS = ("cycle", "record", "compute", "estimate", "ref_at", "read")


def time_parts(loop: Any, driver: Any, number: int = 20_000) -> dict[str, float]:
    """The loop's parts after S1 (best of 5 x ``number`` calls each, µs): one whole cycle,
    ``_record``, ``_compute``, the controller's ``estimate``, ``_ref_at`` and the driver's
    read (for scale). The calls keep their effects (the steps count on); only their time
    is kept."""
    t = round(loop.tick * loop.period, 9)
    ref = loop._ref_at(t)
    reading = driver.read()
    h = reading.h.tolist()
    computed = loop._compute(reading, ref)

    def cycle() -> None:
        loop.cycle(0.0)
        loop.tick += 1

    calls = {
        "cycle": cycle,
        "record": lambda: loop._record(t, ref, reading, h, computed[1], computed, 12000, 4000, 0.0),
        "compute": lambda: loop._compute(reading, ref),
        "estimate": loop.controller.estimate,
        "ref_at": lambda: loop._ref_at(t),
        "read": driver.read,
    }
    return {
        name: min(timeit.repeat(calls[name], number=number, repeat=5)) / number * 1e6
        for name in PARTS
    }


def compare(other: Path, repeats: int, parts: bool = False) -> list[dict[str, Any]]:
    """This tree's S1 fast cycle against ``other``'s, alternating, ``repeats`` runs each
    (``parts``: and the loop's parts after each run)."""
    rows = []
    for r, name, tree in compared_trees(other, repeats):
        print(f"round {r}: {name} tree ({tree}) ...", file=sys.stderr)
        row = run_in_tree(__file__, tree, ["--parts"] if parts else [])
        rows.append({**row, "tree": name, "round": r})
    cols = [("round", "round", "d"), ("tree", "tree", "s"), ("steps", "steps", "d")]
    print(markdown_table(rows, [*cols, ("us_per_step", "µs/step", ".2f")]))
    med = tree_medians(rows, "us_per_step")
    print(
        f"median µs per step over {repeats}: this {med['this']:.2f}, other {med['other']:.2f}, "
        f"ratio {med['this'] / med['other']:.3f}"
    )
    if parts:
        _print_parts(rows, repeats)
    return rows


def _print_parts(rows: list[dict[str, Any]], repeats: int) -> None:
    out = []
    for name in PARTS:
        med = {
            t: statistics.median(x["parts"][name] for x in rows if x["tree"] == t)
            for t in ("this", "other")
        }
        out.append({"part": name, **med, "r": med["this"] / med["other"]})
    cols = [("part", f"µs per call, median of {repeats}", "s"), ("other", "other tree", ".2f")]
    print(markdown_table(out, [*cols, ("this", "this tree", ".2f"), ("r", "ratio", ".3f")]))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=3, help="S1 runs (per tree), default 3")
    ap.add_argument("--compare", type=Path, metavar="TREE", help="another source tree")
    ap.add_argument("--profile", action="store_true", help="one run under cProfile")
    ap.add_argument(
        "--parts", action="store_true", help="--compare: also time the loop's parts after each run"
    )
    ap.add_argument("--json", type=Path, help="write the rows as a JSON list to this file")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        print(json.dumps(run_s1(parts=args.parts)))
        return 0
    if args.profile:
        rows = [run_s1(profile=True)]
    elif args.compare:
        rows = compare(args.compare, args.repeats, args.parts)
    else:
        rows = [run_s1() for _ in range(args.repeats)]
        print(markdown_table(rows, [("steps", "steps", "d"), ("us_per_step", "µs/step", ".2f")]))
        print(f"median µs per step: {statistics.median(r['us_per_step'] for r in rows):.2f}")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
