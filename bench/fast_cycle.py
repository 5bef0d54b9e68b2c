"""The fast cycle's cost: µs per step of ``ControlLoop.run_fast`` on S1 with the FMU, no log.

The daemon's own path (settings, ``build``, the loop on the FMU driver on virtual time) with
the records discarded, so that what is timed is the plant, the control and the loop's own
Python. ``--repeats`` runs of S1 (25 000 steps each); the median µs per step.

``--compare TREE`` sets this tree's cycle beside another source tree's (a checkout of main,
say): the trees alternate run by run, each run in a process of its own whose ``daemon``
package is that tree's, so that the drift of a shared machine's load falls on both alike.
``--profile`` runs S1 once under cProfile and prints the functions by their own time.

    python bench/fast_cycle.py --repeats 5
    python bench/fast_cycle.py --compare /tmp/main --repeats 6 --json fast_cycle.json
    python bench/fast_cycle.py --profile
"""

from __future__ import annotations

import argparse
import cProfile
import json
import os
import pstats
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from common import markdown_table


def _discard(_rec: dict[str, Any]) -> bool:
    return True


def _event(_kind: str, _message: str, **_fields: Any) -> bool:
    return True


def run_s1(profile: bool = False) -> dict[str, Any]:
    """One S1 run on the FMU in fast mode without a log: its steps, wall time and µs per step."""
    from daemon.loop import ControlLoop
    from daemon.service import build
    from daemon.settings import load_settings

    s = load_settings(argparse.Namespace(plant="fmu", scenario="S1", fast=True))
    controller, driver, _ = build(s)
    driver.period = s.loop.period
    driver.open()
    try:
        loop = ControlLoop(
            driver,
            controller,
            s.plant,
            s.loop,
            s.setpoints,
            _discard,
            _event,
            duration=s.duration,
        )
        prof = cProfile.Profile() if profile else None
        t0 = time.perf_counter()
        if prof is not None:
            prof.enable()
        result = loop.run_fast()
        if prof is not None:
            prof.disable()
        wall = time.perf_counter() - t0
    finally:
        driver.close()
    if prof is not None:
        pstats.Stats(prof).sort_stats("tottime").print_stats(25)
    return {"steps": result.steps, "wall_s": wall, "us_per_step": 1e6 * wall / result.steps}


def _worker(tree: Path) -> dict[str, Any]:
    env = {**os.environ, "PYTHONPATH": str(tree)}
    proc = subprocess.run(
        [sys.executable, __file__, "--worker"], env=env, capture_output=True, text=True, check=False
    )
    if proc.returncode != 0:
        raise RuntimeError(f"the run of {tree} failed: {proc.stderr[-2000:]}")
    return dict(json.loads(proc.stdout.splitlines()[-1]))


def compare(other: Path, repeats: int) -> list[dict[str, Any]]:
    """This tree's S1 fast cycle against ``other``'s, alternating, ``repeats`` runs each."""
    trees = {"this": Path(__file__).resolve().parents[1], "other": other.resolve()}
    rows = []
    for r in range(repeats):
        for name in ("this", "other") if r % 2 == 0 else ("other", "this"):
            print(f"round {r + 1}: {name} tree ({trees[name]}) ...", file=sys.stderr)
            rows.append({**_worker(trees[name]), "tree": name, "round": r + 1})
    cols = [("round", "round", "d"), ("tree", "tree", "s"), ("steps", "steps", "d")]
    print(markdown_table(rows, [*cols, ("us_per_step", "µs/step", ".2f")]))
    med = {
        t: statistics.median(x["us_per_step"] for x in rows if x["tree"] == t)
        for t in ("this", "other")
    }
    print(
        f"median µs per step over {repeats}: this {med['this']:.2f}, other {med['other']:.2f}, "
        f"ratio {med['this'] / med['other']:.3f}"
    )
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=3, help="S1 runs (per tree), default 3")
    ap.add_argument("--compare", type=Path, metavar="TREE", help="another source tree")
    ap.add_argument("--profile", action="store_true", help="one run under cProfile")
    ap.add_argument("--json", type=Path, help="write the rows as a JSON list to this file")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        print(json.dumps(run_s1()))
        return 0
    if args.profile:
        rows = [run_s1(profile=True)]
    elif args.compare:
        rows = compare(args.compare, args.repeats)
    else:
        rows = [run_s1() for _ in range(args.repeats)]
        print(markdown_table(rows, [("steps", "steps", "d"), ("us_per_step", "µs/step", ".2f")]))
        print(f"median µs per step: {statistics.median(r['us_per_step'] for r in rows):.2f}")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
