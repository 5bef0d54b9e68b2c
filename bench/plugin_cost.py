"""A plug-in controller's cost to the loop: the same law built in and as a plug-in, side by side.

The law is the example lab's PI (``examples/tankd-lab``, ``tankd_lab.pi``). As a plug-in it is
named ``tankd_lab.pi:make`` (the loader of the installed entry points); built in, it is an entry
of :data:`daemon.control.registry.CONTROLLERS`, as tankd's own controllers are. Each run is S3
on the FMU in fast mode without a log (the daemon's path: settings, ``build``, the loop), in a
process of its own, the two alternating run by run so that the drift of a shared machine's
load falls on both alike. Per run: µs per step of the whole loop, and µs per call of the
controller's ``update`` (the offset-free wrapper around the law, as the loop calls it) timed
after the run.

    python bench/plugin_cost.py --repeats 6
    python bench/plugin_cost.py --repeats 6 --estimator none --json plugin_cost.json
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
import timeit
from pathlib import Path
from typing import Any

from common import markdown_table

ROOT = Path(__file__).resolve().parents[1]
LAB_SRC = ROOT / "examples" / "tankd-lab" / "src"
#: how each path names the same law
NAMES = {"plug-in": "tankd_lab.pi:make", "built-in": "PI-builtin"}


def _discard(*_args: Any, **_fields: Any) -> bool:
    return True


def run_s3(path: str, estimator: str) -> dict[str, Any]:
    """One S3 run with the PI reached by ``path``; steps, µs per step, µs per ``update``."""
    sys.path.insert(0, str(LAB_SRC))
    from daemon.control.registry import CONTROLLERS, controllers
    from daemon.service.settings import load_settings
    from daemon.tools.campaign_runs import fast_loop

    CONTROLLERS["PI-builtin"] = "tankd_lab.pi"
    name = NAMES[path]
    args = argparse.Namespace(
        plant="fmu", scenario="S3", fast=True, controller=name, estimator=estimator
    )
    s = load_settings(args)
    origin = controllers.plugin(name)[0].origin
    with fast_loop(s, _discard, _discard) as (loop, _):
        t0 = time.perf_counter()
        result = loop.run_fast()
        wall = time.perf_counter() - t0
        ctl, ref = loop.controller, loop.ref
        h = loop.driver.read().h
        n = 20_000
        update = min(timeit.repeat(lambda: ctl.update(h, ref), number=n, repeat=5)) / n
    return {
        "path": path,
        "origin": origin,
        "steps": result.steps,
        "us_per_step": 1e6 * wall / result.steps,
        "update_us": 1e6 * update,
    }


def _worker(path: str, estimator: str) -> dict[str, Any]:
    cmd = [sys.executable, __file__, "--worker", path, "--estimator", estimator]
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise RuntimeError(f"the {path} run failed: {proc.stderr[-2000:]}")
    return dict(json.loads(proc.stdout.splitlines()[-1]))


def compare(repeats: int, estimator: str) -> list[dict[str, Any]]:
    """``repeats`` rounds of both paths, the first of a round changing every round."""
    rows = []
    for r in range(repeats):
        order = ("plug-in", "built-in") if r % 2 == 0 else ("built-in", "plug-in")
        for path in order:
            print(f"round {r + 1}: {path} ...", file=sys.stderr)
            rows.append({**_worker(path, estimator), "round": r + 1})
    cols = [("round", "round", "d"), ("path", "path", "s"), ("origin", "origin", "s")]
    cols += [("steps", "steps", "d"), ("us_per_step", "µs/step", ".2f")]
    print(markdown_table(rows, [*cols, ("update_us", "update µs", ".2f")]))
    for key, what in (("us_per_step", "µs per loop step"), ("update_us", "µs per update")):
        med = {p: statistics.median(x[key] for x in rows if x["path"] == p) for p in NAMES}
        print(
            f"median {what} over {repeats}: plug-in {med['plug-in']:.2f}, built-in "
            f"{med['built-in']:.2f}, ratio {med['plug-in'] / med['built-in']:.3f}"
        )
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=4, help="rounds of both paths, default 4")
    ap.add_argument(
        "--estimator", default="ekf", help="[estimator] kind around the law: ekf (default), none"
    )
    ap.add_argument("--json", type=Path, help="write the rows as a JSON list to this file")
    ap.add_argument("--worker", choices=sorted(NAMES), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        print(json.dumps(run_s3(args.worker, args.estimator)))
        return 0
    rows = compare(args.repeats, args.estimator)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
