"""Cost of one plant step: the bare ``fmi2DoStep`` against the FMU driver's whole cycle.

The project's FMU and a foreign one (TankRig, built from ``plant_fmu/foreign``) side by
side, and ``daemon.model.step``. Each call is timed on its own (``time.perf_counter_ns``)
and every kind of call is interleaved in one loop, so that they see the same machine
load; the table reports the median and the 99th percentile per kind and the ratio of
medians. Absolute times depend on the machine and its load; compare the ratios.

    python bench/fmu_step.py [--n 20000] [--ts 0.01] [--substeps 10] [--hold 50] [--block 1]
                             [--json FILE]

Rows:
    fmu doStep (C)              ``fmi2DoStep`` through ctypes and nothing else, on an
                                instance of its own (Ts, nSubsteps RK4 sub-steps in C)
    fmu fmpy set+doStep+get     one cycle by hand through fmpy's wrappers: write u, step,
                                read H1..H3
    model.step (3,)             ``daemon.model.step`` on one state, same Ts and sub-steps
    rig doStep (C)              TankRig's bare ``fmi2DoStep`` (its own RK4 in cm, the same
                                number of steps)
    driver, project CS          one ``FmuDriver`` cycle (read + write) on the project's FMU,
                                its FMI calls in one C call (``drivers/fmi_cycle.c``)
    ... separate calls          the same with ``c_cycle = false``: one ctypes call per FMI
                                function (set the input, step, the levels, the flag)
    ... its C call alone        ``tankd_cs_cycle`` of a driver of its own called directly:
                                the FMU's four FMI functions and one call of the extension
                                module's ``cycle``, none of the driver's Python
    ... C call by ctypes        the same C call through ctypes (the fallback where the
                                extension module cannot be built), on a driver of its own
    driver, rig CS              the same on TankRig through the mapping (cm, % duty, start
                                parameters), in one C call
    ... separate calls          the same, one ctypes call per FMI function
    driver, rig ME cvode        TankRig Model Exchange only, integrated by fmpy's CVode
                                (rtol 1e-8)
    driver, rig ME euler        the same with fmpy's forward Euler, ``substeps`` steps per
                                period
    ... cvode, input changed    the CVode cycles in which the input changed (CVode restarts)
    ... cvode, input held       the other CVode cycles

The overhead of the driver is its cycle's median minus the bare doStep's median, per FMU
and per way of making the FMI calls (one C call, or separate ctypes calls); the C call
alone splits the first into the FMU's other three calls (with the call itself) and the
driver's Python. The bare doStep is a ctypes call and the C call alone is the extension
module's, which costs less than a ctypes call: the C call's part can come out below zero,
and the ctypes row beside it shows what the extension module saves.
With ``--block B`` each kind runs B calls in a row before the next kind (still side by
side at the scale of a few milliseconds), so that a call finds its code and data in the
caches as a cycle of the loop does; ``--block 1`` interleaves every call, and every kind
then pays for the caches the others used. The kinds run in a new random order each round
(seeded), so that no kind always follows the same one: a kind after its own kin (the
same driver code) would find it in the caches, one after ``model.step`` would not. The
driver rows hold each input for ``--hold`` cycles (the controllers hold theirs for seconds;
CVode restarts when the input changes).
The foreign FMU is built with the project's machinery into a temporary folder.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave

from daemon import model as m
from drivers.fmi_cycle import load_ctypes_cycle
from drivers.fmu import FmuDriver, make
from plant_fmu.build import build_fmu, ensure_built, foreign_source

H0 = (0.03, 0.05, 0.05)
#: the rows of the driver making its FMI calls one by one (``c_cycle = false``)
SEPARATE = {"project": "... project, separate calls", "rig": "... rig, separate calls"}
#: the rows of the one-call cycle's C function called directly
C_ALONE = {"project": "... project, its C call alone", "rig": "... rig, its C call alone"}
#: the row of the project's C call through ctypes instead of the extension module
C_CTYPES = "... project, C call by ctypes"


def _cm(name: str) -> dict[str, Any]:
    return {"name": name, "scale": 0.01}


#: TankRig's mapping (as in tests/test_fmu_mapping.py)
RIG = {
    "levels": [_cm("level_top"), _cm("level_mid"), _cm("level_bottom")],
    "input": {"name": "duty", "scale": 0.01},
    "overflow": "spilling",
    "start_levels": [_cm("level_top_start"), _cm("level_mid_start"), _cm("level_bottom_start")],
}


def _instance(path: Path, name: str) -> tuple[FMU2Slave, dict[str, int]]:
    """The FMU at ``path`` instantiated as ``name`` with its experiment set up, and its value
    references by variable name."""
    md = read_model_description(str(path))
    vr = {v.name: v.valueReference for v in md.modelVariables}
    fmu = FMU2Slave(
        guid=md.guid,
        unzipDirectory=extract(str(path)),
        modelIdentifier=md.coSimulation.modelIdentifier,
        instanceName=name,
    )
    fmu.instantiate()
    fmu.setupExperiment(startTime=0.0)
    return fmu, vr


def _open_fmu(path: Path, substeps: int) -> tuple[FMU2Slave, dict[str, int]]:
    fmu, vr = _instance(path, "bench")
    fmu.setReal([vr["H1_start"], vr["H2_start"], vr["H3_start"]], list(H0))
    fmu.setInteger([vr["nSubsteps"]], [substeps])
    fmu.enterInitializationMode()
    fmu.exitInitializationMode()
    return fmu, vr


def _open_rig(path: Path, ts: float, substeps: int) -> tuple[FMU2Slave, int]:
    fmu, vr = _instance(path, "bench-rig")
    fmu.setReal(
        [vr["level_top_start"], vr["level_mid_start"], vr["level_bottom_start"], vr["max_step"]],
        [100 * h for h in H0] + [ts / substeps],
    )
    fmu.enterInitializationMode()
    fmu.exitInitializationMode()
    fmu.setReal([vr["duty"]], [80.0])
    return fmu, vr["duty"]


def _bare_do_step(fmu: FMU2Slave) -> tuple[Any, ctypes.c_void_p]:
    """The FMU's own ``fmi2DoStep`` as a ctypes function that keeps the interpreter lock."""
    dll = fmu.dll
    fn = ctypes.PyDLL(dll._name, handle=dll._handle)["fmi2DoStep"]
    fn.restype = ctypes.c_int
    return fn, ctypes.c_void_p(fmu.component)


def _drivers(folder: Path, ts: float, substeps: int) -> dict[str, FmuDriver]:
    rig, rig_me = (
        build_fmu(foreign_source(), folder),
        build_fmu(foreign_source(me_only=True), folder),
    )
    rig_cs: dict[str, Any] = {
        "fmu": str(rig),
        "variables": RIG,
        "parameters": {"max_step": ts / substeps},
    }
    project = {"fmu": str(ensure_built())}
    tables: dict[str, dict[str, Any]] = {
        "driver, project CS": project,
        SEPARATE["project"]: {**project, "c_cycle": False},
        C_ALONE["project"]: project,
        C_CTYPES: project,
        "driver, rig CS": rig_cs,
        SEPARATE["rig"]: {**rig_cs, "c_cycle": False},
        C_ALONE["rig"]: rig_cs,
        "driver, rig ME cvode": {"fmu": str(rig_me), "variables": RIG},
        "driver, rig ME euler": {"fmu": str(rig_me), "variables": RIG, "me_solver": "euler"},
    }
    out = {}
    for name, table in tables.items():
        d = make({"h0": list(H0), "substeps": substeps, **table}, m.PlantParams())
        d.period = ts
        d.open()
        out[name] = d
    for name in ("driver, project CS", "driver, rig CS", *C_ALONE.values(), C_CTYPES):
        if not out[name].one_call:
            raise SystemExit(f"{name}: the one-call cycle did not build (see the warning above)")
    cs = out[C_CTYPES]._cs
    assert cs is not None  # checked above
    cs.call = load_ctypes_cycle()
    return out


def _sample(
    k0: int, k1: int, hold: int, calls: dict[str, Any], times: dict[str, Any], order: list[str]
) -> None:
    """Time calls ``k0..k1-1`` of every kind, kind after kind in ``order`` (one block each)."""
    clock = time.perf_counter_ns
    u = [0.8 + 0.05 * np.sin(k * 1e-3) for k in range(k0, k1)]
    held = [0.8 + 0.05 * np.sin((k // hold) * hold * 1e-3) for k in range(k0, k1)]
    for name in order:
        call, out = calls[name], times[name]
        for j in range(k1 - k0):
            t0 = clock()
            call(u[j], held[j])
            out[k0 + j] = clock() - t0


def _calls(ts: float, substeps: int, folder: Path, drivers: dict[str, FmuDriver]) -> Any:
    """The timed calls: each takes (u, held) and does one step of its kind."""
    p = m.PlantParams()
    fmu, vr = _open_fmu(ensure_built(), substeps)
    rig_fmu, _ = _open_rig(build_fmu(foreign_source(), folder), ts, substeps)
    bare, c = _bare_do_step(fmu)
    rig_bare, rig_c = _bare_do_step(rig_fmu)
    vr_u, vr_h = [vr["u"]], [vr["H1"], vr["H2"], vr["H3"]]
    state: dict[str, Any] = {"t": 0.0, "rig_t": 0.0, "h": np.asarray(H0, dtype=float)}
    m.step(state["h"], 0.8, ts, p, substeps=substeps)  # compile / warm caches outside the timing
    fmu.setReal(vr_u, [0.8])
    dbl = ctypes.c_double

    def bare_step(u: float, held: float) -> None:
        if bare(c, dbl(state["t"]), dbl(ts), 1) != 0:
            raise RuntimeError("the project FMU's doStep failed")
        state["t"] += ts

    def fmpy_cycle(u: float, held: float) -> None:
        fmu.setReal(vr_u, [u])
        fmu.doStep(state["t"], ts)
        fmu.getReal(vr_h)
        state["t"] += ts

    def model_step(u: float, held: float) -> None:
        state["h"] = m.step(state["h"], u, ts, p, substeps=substeps)

    def rig_step(u: float, held: float) -> None:
        if rig_bare(rig_c, dbl(state["rig_t"]), dbl(ts), 1) != 0:
            raise RuntimeError("TankRig's doStep failed")
        state["rig_t"] += ts

    calls: dict[str, Any] = {
        "fmu doStep (C)": bare_step,
        "fmu fmpy set+doStep+get": fmpy_cycle,
        "model.step (3,)": model_step,
        "rig doStep (C)": rig_step,
    }
    for name, d in drivers.items():
        alone = name in C_ALONE.values() or name == C_CTYPES
        calls[name] = _c_call(d, ts) if alone else _driver_cycle(d)
    return calls, (fmu, rig_fmu)


def _c_call(d: FmuDriver, ts: float) -> Any:
    """The driver's ``tankd_cs_cycle`` on its own (the driver is not used otherwise)."""
    cs = d._cs
    assert cs is not None  # checked in _drivers
    state = {"t": 0.0}

    def call(u: float, held: float) -> None:
        if cs.call(cs.arg, held, state["t"], ts) != 0:
            raise RuntimeError("tankd_cs_cycle failed")
        state["t"] += ts

    return call


def _driver_cycle(d: FmuDriver) -> Any:
    def cycle(u: float, held: float) -> None:
        d.read()
        d.write(held)

    return cycle


def run(
    n: int, ts: float, substeps: int, hold: int = 50, block: int = 1
) -> dict[str, dict[str, float]]:
    """Time ``n`` calls of each kind, interleaved in blocks of ``block`` calls of one kind, the
    kinds in a new (seeded) random order each round; median and p99 (µs) per kind."""
    folder = Path(tempfile.mkdtemp(prefix="tankd-bench-fmu-"))
    drivers = _drivers(folder, ts, substeps)
    calls, fmus = _calls(ts, substeps, folder, drivers)
    times = {name: np.empty(n, dtype=np.int64) for name in calls}
    rng = np.random.default_rng(0)
    try:
        for k in range(0, n, block):
            order = [str(name) for name in rng.permutation(list(calls))]
            _sample(k, min(n, k + block), hold, calls, times, order)
    finally:
        for fmu in fmus:
            fmu.terminate()
            fmu.freeInstance()
            shutil.rmtree(fmu.unzipDirectory, ignore_errors=True)
        for d in drivers.values():
            d.close()
        shutil.rmtree(folder, ignore_errors=True)
    changed = np.arange(n) % hold == 0
    cvode = times["driver, rig ME cvode"]
    times["... cvode, input changed"] = cvode[changed]
    times["... cvode, input held"] = cvode[~changed]
    return {
        name: {"median_us": float(np.median(t)) / 1e3, "p99_us": float(np.percentile(t, 99)) / 1e3}
        for name, t in times.items()
    }


def _overhead(stats: dict[str, dict[str, float]]) -> dict[str, dict[str, float]]:
    """Per FMU: the bare doStep, the driver's cycle (one C call, separate calls) and the
    differences (medians, µs)."""
    out = {}
    for fmu, bare, cycle in (
        ("project", "fmu doStep (C)", "driver, project CS"),
        ("rig", "rig doStep (C)", "driver, rig CS"),
    ):
        b, c = stats[bare]["median_us"], stats[cycle]["median_us"]
        sep = stats[SEPARATE[fmu]]["median_us"]
        alone = stats[C_ALONE[fmu]]["median_us"]
        out[fmu] = {
            "do_step_us": b,
            "cycle_us": c,
            "overhead_us": c - b,
            "c_call_alone_us": alone,
            "c_call_over_do_step_us": alone - b,
            "python_us": c - alone,
            "separate_cycle_us": sep,
            "separate_overhead_us": sep - b,
        }
    ctypes_alone = stats[C_CTYPES]["median_us"]
    out["project"]["c_call_ctypes_us"] = ctypes_alone
    out["project"]["c_call_ctypes_over_extension_us"] = (
        ctypes_alone - out["project"]["c_call_alone_us"]
    )
    return out


def _parser() -> argparse.ArgumentParser:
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
    parser.add_argument(
        "--block",
        type=int,
        default=1,
        help="consecutive calls of one kind before the next kind (default 1: every call "
        "interleaved; more: each kind runs warm, as a cycle does in the loop)",
    )
    parser.add_argument("--json", type=Path, help="also write the summary to this file")
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    if args.n < 100 or not args.ts > 0 or args.substeps < 1 or args.hold < 1 or args.block < 1:
        parser.error("--n must be >= 100, --ts > 0, --substeps >= 1, --hold >= 1 and --block >= 1")
    stats = run(args.n, args.ts, args.substeps, args.hold, args.block)
    overhead = _overhead(stats)
    _print(stats, overhead, args)
    if args.json is not None:
        summary = {
            "benchmark": "fmu_step",
            "n": args.n,
            "ts": args.ts,
            "substeps": args.substeps,
            "hold": args.hold,
            "block": args.block,
            "python": sys.version.split()[0],
            "machine": platform.machine(),
            "results": stats,
            "ratio_model_step_to_fmu_doStep": (
                stats["model.step (3,)"]["median_us"] / stats["fmu doStep (C)"]["median_us"]
            ),
            "driver_overhead_us": overhead,
        }
        args.json.write_text(json.dumps(summary, indent=2) + "\n")
    return 0


def _print(
    stats: dict[str, dict[str, float]],
    overhead: dict[str, dict[str, float]],
    args: argparse.Namespace,
) -> None:
    ref = stats["fmu doStep (C)"]["median_us"]
    print(
        f"plant step, Ts={args.ts} s, {args.substeps} RK4 sub-steps, {args.n} calls each "
        "(interleaved)"
    )
    print(f"{'call':<30} {'median [us]':>12} {'p99 [us]':>10} {'median / doStep':>16}")
    for name, s in stats.items():
        med, p99 = s["median_us"], s["p99_us"]
        print(f"{name:<30} {med:>12.2f} {p99:>10.2f} {med / ref:>16.2f}")
    print()
    print(
        "driver cycle over the bare doStep (medians, us): one C call (of which the C call alone "
        "over doStep, and the driver's Python) | separate calls"
    )
    print(
        f"{'FMU':<8} {'doStep':>7} {'cycle':>7} {'overhead':>9} {'C':>6} {'Python':>7} | "
        f"{'cycle':>7} {'overhead':>9}"
    )
    for fmu, o in overhead.items():
        print(
            f"{fmu:<8} {o['do_step_us']:>7.2f} {o['cycle_us']:>7.2f} {o['overhead_us']:>9.2f} "
            f"{o['c_call_over_do_step_us']:>6.2f} {o['python_us']:>7.2f} | "
            f"{o['separate_cycle_us']:>7.2f} {o['separate_overhead_us']:>9.2f}"
        )


if __name__ == "__main__":
    raise SystemExit(main())
