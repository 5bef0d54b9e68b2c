"""Cost of one plant step: the FMU's Co-Simulation ``doStep`` through fmpy, beside ``daemon.model.step``.

Each call is timed on its own (``time.perf_counter_ns``) and the three kinds of call are
interleaved in one loop, so that they see the same machine load; the table reports the
median and the 99th percentile per kind and the ratio of medians. Absolute times depend
on the machine and its load; the ratios are what to compare between runs.

    python bench/fmu_step.py [--n 20000] [--ts 0.01] [--json FILE]

Rows:
    fmu doStep                  ``FMU2Slave.doStep`` alone (Ts, nSubsteps RK4 sub-steps in C)
    fmu setReal+doStep+getReal  one driver cycle: write u, step, read H1..H3
    model.step (3,)             ``daemon.model.step`` on one state, same Ts and sub-steps
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np
from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave

from daemon import model as m
from plant_fmu.build import ensure_built

H0 = (0.03, 0.05, 0.05)


def _open_fmu(path: Path, substeps: int) -> tuple[FMU2Slave, dict[str, int]]:
    md = read_model_description(str(path))
    vr = {v.name: v.valueReference for v in md.modelVariables}
    fmu = FMU2Slave(
        guid=md.guid, unzipDirectory=extract(str(path)), modelIdentifier=md.coSimulation.modelIdentifier, instanceName="bench"
    )
    fmu.instantiate()
    fmu.setupExperiment(startTime=0.0)
    fmu.setReal([vr["H1_start"], vr["H2_start"], vr["H3_start"]], list(H0))
    fmu.setInteger([vr["nSubsteps"]], [substeps])
    fmu.enterInitializationMode()
    fmu.exitInitializationMode()
    return fmu, vr


def run(n: int, ts: float, substeps: int) -> dict[str, dict[str, float]]:
    """Time ``n`` calls of each kind, interleaved; returns median and p99 in microseconds per kind."""
    p = m.PlantParams()
    fmu, vr = _open_fmu(ensure_built(), substeps)
    vr_u, vr_h = [vr["u"]], [vr["H1"], vr["H2"], vr["H3"]]
    h = np.asarray(H0, dtype=float)
    m.step(h, 0.8, ts, p, substeps=substeps)  # compile / warm caches outside the timing
    times = {name: np.empty(n, dtype=np.int64) for name in ("fmu doStep", "fmu setReal+doStep+getReal", "model.step (3,)")}
    t_sim = 0.0
    clock = time.perf_counter_ns
    fmu.setReal(vr_u, [0.8])
    try:
        for k in range(n):
            u = 0.8 + 0.05 * np.sin(k * 1e-3)
            t0 = clock()
            fmu.doStep(t_sim, ts)
            t1 = clock()
            t_sim += ts
            fmu.setReal(vr_u, [u])
            fmu.doStep(t_sim, ts)
            fmu.getReal(vr_h)
            t2 = clock()
            t_sim += ts
            h = m.step(h, u, ts, p, substeps=substeps)
            t3 = clock()
            times["fmu doStep"][k] = t1 - t0
            times["fmu setReal+doStep+getReal"][k] = t2 - t1
            times["model.step (3,)"][k] = t3 - t2
    finally:
        fmu.terminate()
        fmu.freeInstance()
    return {
        name: {"median_us": float(np.median(t)) / 1e3, "p99_us": float(np.percentile(t, 99)) / 1e3}
        for name, t in times.items()
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--n", type=int, default=20000, help="calls of each kind (default 20000)")
    parser.add_argument("--ts", type=float, default=0.01, help="step length in seconds (default 0.01, the loop period)")
    parser.add_argument("--substeps", type=int, default=10, help="RK4 sub-steps per step (default 10, the FMU's default)")
    parser.add_argument("--json", type=Path, help="also write the summary to this file")
    args = parser.parse_args(argv)
    if args.n < 100 or not args.ts > 0 or args.substeps < 1:
        parser.error("--n must be >= 100, --ts > 0 and --substeps >= 1")
    stats = run(args.n, args.ts, args.substeps)
    ref = stats["fmu doStep"]["median_us"]
    print(f"plant step, Ts={args.ts} s, {args.substeps} RK4 sub-steps, {args.n} calls each (interleaved)")
    print(f"{'call':<30} {'median [us]':>12} {'p99 [us]':>10} {'median / doStep':>16}")
    for name, s in stats.items():
        print(f"{name:<30} {s['median_us']:>12.2f} {s['p99_us']:>10.2f} {s['median_us'] / ref:>16.2f}")
    if args.json is not None:
        summary = {
            "benchmark": "fmu_step",
            "n": args.n,
            "ts": args.ts,
            "substeps": args.substeps,
            "python": sys.version.split()[0],
            "machine": platform.machine(),
            "results": stats,
            "ratio_model_step_to_fmu_doStep": stats["model.step (3,)"]["median_us"] / ref,
        }
        args.json.write_text(json.dumps(summary, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
