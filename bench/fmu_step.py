"""Cost of one plant step: the project's FMU and a foreign one (TankRig) side by side, and ``daemon.model.step``.

Each call is timed on its own (``time.perf_counter_ns``) and every kind of call is
interleaved in one loop, so that they see the same machine load; the table reports the
median and the 99th percentile per kind and the ratio of medians. Absolute times depend
on the machine and its load; the ratios are what to compare between runs.

    python bench/fmu_step.py [--n 20000] [--ts 0.01] [--substeps 10] [--hold 50] [--json FILE]

Rows:
    fmu doStep                  ``FMU2Slave.doStep`` alone (Ts, nSubsteps RK4 sub-steps in C)
    fmu setReal+doStep+getReal  one cycle by hand: write u, step, read H1..H3
    model.step (3,)             ``daemon.model.step`` on one state, same Ts and sub-steps
    rig doStep                  TankRig's ``doStep`` alone (its own RK4 in cm, the same number of steps)
    driver, project CS          one ``FmuDriver`` cycle (read + write) on the project's FMU
    driver, rig CS              the same on TankRig through the mapping (cm, % duty, start parameters)
    driver, rig ME cvode        TankRig Model Exchange only, integrated by fmpy's CVode (rtol 1e-8)
    driver, rig ME euler        the same with fmpy's forward Euler, ``substeps`` steps per period
    ... cvode, input changed    the CVode cycles in which the input changed (CVode restarts there)
    ... cvode, input held       the other CVode cycles

The driver rows hold each input for ``--hold`` cycles (the controllers hold theirs for
seconds; CVode restarts when the input changes). The foreign FMU is built with the
project's machinery into a temporary folder.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave

from daemon import model as m
from drivers.fmu import FmuDriver, make
from plant_fmu.build import build_fmu, ensure_built, foreign_source

H0 = (0.03, 0.05, 0.05)


def _cm(name: str) -> dict[str, Any]:
    return {"name": name, "scale": 0.01}


#: TankRig's mapping (as in tests/test_fmu_mapping.py)
RIG = {
    "levels": [_cm("level_top"), _cm("level_mid"), _cm("level_bottom")],
    "input": {"name": "duty", "scale": 0.01},
    "overflow": "spilling",
    "start_levels": [_cm("level_top_start"), _cm("level_mid_start"), _cm("level_bottom_start")],
}


def _open_fmu(path: Path, substeps: int) -> tuple[FMU2Slave, dict[str, int]]:
    md = read_model_description(str(path))
    vr = {v.name: v.valueReference for v in md.modelVariables}
    fmu = FMU2Slave(
        guid=md.guid,
        unzipDirectory=extract(str(path)),
        modelIdentifier=md.coSimulation.modelIdentifier,
        instanceName="bench",
    )
    fmu.instantiate()
    fmu.setupExperiment(startTime=0.0)
    fmu.setReal([vr["H1_start"], vr["H2_start"], vr["H3_start"]], list(H0))
    fmu.setInteger([vr["nSubsteps"]], [substeps])
    fmu.enterInitializationMode()
    fmu.exitInitializationMode()
    return fmu, vr


def _open_rig(path: Path, ts: float, substeps: int) -> tuple[FMU2Slave, int]:
    md = read_model_description(str(path))
    vr = {v.name: v.valueReference for v in md.modelVariables}
    fmu = FMU2Slave(
        guid=md.guid,
        unzipDirectory=extract(str(path)),
        modelIdentifier=md.coSimulation.modelIdentifier,
        instanceName="bench-rig",
    )
    fmu.instantiate()
    fmu.setupExperiment(startTime=0.0)
    fmu.setReal(
        [vr["level_top_start"], vr["level_mid_start"], vr["level_bottom_start"], vr["max_step"]],
        [100 * h for h in H0] + [ts / substeps],
    )
    fmu.enterInitializationMode()
    fmu.exitInitializationMode()
    fmu.setReal([vr["duty"]], [80.0])
    return fmu, vr["duty"]


def _drivers(folder: Path, ts: float, substeps: int) -> dict[str, FmuDriver]:
    rig, rig_me = (
        build_fmu(foreign_source(), folder),
        build_fmu(foreign_source(me_only=True), folder),
    )
    rig_cs = {"fmu": str(rig), "variables": RIG, "parameters": {"max_step": ts / substeps}}
    tables = {
        "driver, project CS": {"fmu": str(ensure_built())},
        "driver, rig CS": rig_cs,
        "driver, rig ME cvode": {"fmu": str(rig_me), "variables": RIG},
        "driver, rig ME euler": {"fmu": str(rig_me), "variables": RIG, "me_solver": "euler"},
    }
    out = {}
    for name, table in tables.items():
        d = make({"h0": list(H0), "substeps": substeps, **table}, m.PlantParams())
        d.period = ts
        d.open()
        out[name] = d
    return out


def run(n: int, ts: float, substeps: int, hold: int = 50) -> dict[str, dict[str, float]]:
    """Time ``n`` calls of each kind, interleaved; returns median and p99 in microseconds per kind."""
    p = m.PlantParams()
    fmu, vr = _open_fmu(ensure_built(), substeps)
    vr_u, vr_h = [vr["u"]], [vr["H1"], vr["H2"], vr["H3"]]
    h = np.asarray(H0, dtype=float)
    m.step(h, 0.8, ts, p, substeps=substeps)  # compile / warm caches outside the timing
    folder = Path(tempfile.mkdtemp(prefix="tankd-bench-fmu-"))
    rig = build_fmu(foreign_source(), folder)
    rig_fmu, _ = _open_rig(rig, ts, substeps)
    drivers = _drivers(folder, ts, substeps)
    kinds = ("fmu doStep", "fmu setReal+doStep+getReal", "model.step (3,)", "rig doStep", *drivers)
    times = {name: np.empty(n, dtype=np.int64) for name in kinds}
    t_sim = 0.0
    clock = time.perf_counter_ns
    fmu.setReal(vr_u, [0.8])
    try:
        for k in range(n):
            u = 0.8 + 0.05 * np.sin(k * 1e-3)
            held = 0.8 + 0.05 * np.sin((k // hold) * hold * 1e-3)
            t0 = clock()
            fmu.doStep(t_sim, ts)
            t1 = clock()
            fmu.setReal(vr_u, [u])
            fmu.doStep(t_sim + ts, ts)
            fmu.getReal(vr_h)
            t2 = clock()
            h = m.step(h, u, ts, p, substeps=substeps)
            t3 = clock()
            rig_fmu.doStep(t_sim, ts)
            t4 = clock()
            t_sim += 2 * ts
            times["fmu doStep"][k] = t1 - t0
            times["fmu setReal+doStep+getReal"][k] = t2 - t1
            times["model.step (3,)"][k] = t3 - t2
            times["rig doStep"][k] = t4 - t3
            for name, d in drivers.items():
                t5 = clock()
                d.read()
                d.write(held)
                times[name][k] = clock() - t5
    finally:
        fmu.terminate()
        fmu.freeInstance()
        rig_fmu.terminate()
        rig_fmu.freeInstance()
        for d in drivers.values():
            d.close()
    changed = np.arange(n) % hold == 0
    cvode = times["driver, rig ME cvode"]
    times["... cvode, input changed"] = cvode[changed]
    times["... cvode, input held"] = cvode[~changed]
    return {
        name: {"median_us": float(np.median(t)) / 1e3, "p99_us": float(np.percentile(t, 99)) / 1e3}
        for name, t in times.items()
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--n", type=int, default=20000, help="calls of each kind (default 20000)")
    parser.add_argument(
        "--ts",
        type=float,
        default=0.01,
        help="step length in seconds (default 0.01, the loop period)",
    )
    parser.add_argument(
        "--substeps",
        type=int,
        default=10,
        help="RK4 sub-steps per step (default 10, the FMU's default)",
    )
    parser.add_argument(
        "--hold",
        type=int,
        default=50,
        help="cycles each input is held in the driver rows (default 50)",
    )
    parser.add_argument("--json", type=Path, help="also write the summary to this file")
    args = parser.parse_args(argv)
    if args.n < 100 or not args.ts > 0 or args.substeps < 1 or args.hold < 1:
        parser.error("--n must be >= 100, --ts > 0, --substeps >= 1 and --hold >= 1")
    stats = run(args.n, args.ts, args.substeps, args.hold)
    ref = stats["fmu doStep"]["median_us"]
    print(
        f"plant step, Ts={args.ts} s, {args.substeps} RK4 sub-steps, {args.n} calls each (interleaved)"
    )
    print(f"{'call':<30} {'median [us]':>12} {'p99 [us]':>10} {'median / doStep':>16}")
    for name, s in stats.items():
        print(
            f"{name:<30} {s['median_us']:>12.2f} {s['p99_us']:>10.2f} {s['median_us'] / ref:>16.2f}"
        )
    overhead = {
        "project": stats["driver, project CS"]["median_us"] - ref,
        "rig": stats["driver, rig CS"]["median_us"] - stats["rig doStep"]["median_us"],
    }
    print(
        f"driver cycle minus the FMU's own doStep (medians): project {overhead['project']:.2f} us, "
        f"rig {overhead['rig']:.2f} us"
    )
    if args.json is not None:
        summary = {
            "benchmark": "fmu_step",
            "n": args.n,
            "ts": args.ts,
            "substeps": args.substeps,
            "hold": args.hold,
            "python": sys.version.split()[0],
            "machine": platform.machine(),
            "results": stats,
            "ratio_model_step_to_fmu_doStep": stats["model.step (3,)"]["median_us"] / ref,
            "driver_overhead_us": overhead,
        }
        args.json.write_text(json.dumps(summary, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
