"""The paper's Table 1 on the standard scenarios: step time and tracking of NMPC and ADP-1/2/3.

Every method runs the same closed loop on the plant model (``daemon.tools.simulate``, loop
period 0.01 s, the solve or search every cycle), one after the other in one process.
Metrics come from ``SimResult.metrics()`` (``daemon/metrics/__init__.py``). The NMPC solves its NLP
every cycle: it is the honest baseline, and its time per step is what the table compares.

On a shared machine the load changes between runs, so the step times of runs made one
after the other are not strictly side by side. The speed ratios are therefore taken from
an interleaved pass: fresh controllers of every method are fed the same measured levels
(those of the first method's closed loop, noise included) in blocks of one second of
plant time, the methods taking turns block by block in shuffled order, for the first
``--interleave`` seconds of each scenario, and each ``update`` is timed. Blocks rather than
single steps, so that a fast method's caches are not evicted by a slow one before every
step (which would charge it a cost it does not have when running alone).

    python bench/table1.py                    # S1, S2, S3, all five methods (about 10-20 min)
    python bench/table1.py --quick            # S1 only, its first 40 s, all methods (< 1 min)
    python bench/table1.py --json table1.json --config deploy/tankd.toml

The problem (Δ, N, Q, R, terminal weight, U_v) is the ``[controller.adp]`` table of the
configuration (defaults without ``--config``), shared by the NMPC; ``[controller.nmpc]``
holds the NLP's own settings. Every method runs with the same estimator and target, the
daemon's default (``ekf``) unless ``--estimator`` or the file's ``[estimator]`` says otherwise.
Printed with the table: the ratios NMPC time / ADP time and
ADP ISE / NMPC ISE, and the goals (ADP-2 >= 100x faster than NMPC-sqp and >= 500x than
NMPC-ipopt, ADP-2 ISE within 2 % of NMPC's in S1 and S2, no steady offset and < 1 input
change per second in S3, where the ISE is only measurement noise).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from daemon.config import load_section, read_toml, section_to_dict
from daemon.control.adp_settings import load_settings as load_adp_settings
from daemon.control.base import Controller
from daemon.control.nmpc import NmpcSettings
from daemon.control.registry import make_controller
from daemon.estimation.estimator import EstimatorSettings
from daemon.estimation.offset_free import with_estimator
from daemon.model import PlantParams, clamp_command
from daemon.model.noise import MeasurementNoise
from daemon.model.scenarios import get_scenario
from daemon.tools.simulate import SimResult, run_closed_loop

METHODS = ("NMPC-ipopt", "NMPC-sqp", "ADP-1", "ADP-2", "ADP-3")
NMPCS = ("NMPC-ipopt", "NMPC-sqp")
ADPS = ("ADP-1", "ADP-2", "ADP-3")
QUICK_SECONDS = 40.0
QUICK_INTERLEAVE = 10.0
#: steps per turn of the interleaved timing pass (one second of plant time)
BLOCK = 100
#: "no steady offset" in S3: mean level error over the last 50 s below this (m)
OFFSET_GOAL_M = 1e-4
#: the level limit of the offset-free target (the daemon's loop.high_limit)
H_LIMIT = 0.34


def make(method: str, table: dict[str, Any], params: PlantParams) -> Controller:
    """``method`` with the estimator of ``table["estimator"]`` (the daemon's default:
    offset-free).
    """
    est = load_section(EstimatorSettings, table.get("estimator", {}), "estimator")
    return with_estimator(make_controller(method, table, params), est, params, 0.01, H_LIMIT)


def run_method(
    method: str, scenario: str, table: dict[str, Any], params: PlantParams, duration: float | None
) -> tuple[dict[str, Any], SimResult]:
    """One closed-loop run; the row of the table and the trajectory."""
    controller = make(method, table, params)
    sc = get_scenario(scenario)
    t0 = time.perf_counter()
    res = run_closed_loop(controller, sc, params, ts=0.01, duration=duration, keep_diagnostics=True)
    wall = time.perf_counter() - t0
    us = res.compute_s * 1e6
    m = res.metrics()
    row: dict[str, Any] = {
        "scenario": scenario,
        "method": method,
        "step_us_median": float(np.median(us)),
        "step_us_p99": float(np.percentile(us, 99)),
        "step_us_mean": float(np.mean(us)),
        **m,
        "seconds": float(res.t[-1] + 0.01) if len(res.t) else 0.0,
        "wall_s": wall,
    }
    if method in NMPCS:
        row["fallbacks"] = int(sum(1 for d in res.diagnostics if d.get("fallback")))
        row["solver_iterations_median"] = float(
            np.median([d.get("iterations", 0) for d in res.diagnostics])
        )
    return row, res


def interleaved_times(
    methods: list[str],
    scenario: str,
    table: dict[str, Any],
    params: PlantParams,
    ref: SimResult,
    seconds: float,
) -> dict[str, np.ndarray]:
    """Step times (µs) of every method on the same measurements, taking turns block by block.

    The measurements are ``ref``'s true levels plus the scenario's seeded noise (the
    stream ``run_closed_loop`` drew), so every controller sees exactly what the first
    method's controller saw, in order (warm starts stay valid). Each block of
    :data:`BLOCK` steps is run by every method in turn, in an order shuffled per block
    (seeded), so slow load changes hit all methods alike.
    """
    sc = get_scenario(scenario)
    schedule = sc.setpoints(params)
    ctls = [make(m, table, params) for m in methods]
    for c in ctls:
        for _, eq in schedule:
            c.prepare(eq)
        c.reset()
    noise = MeasurementNoise(sc.noise_std, sc.seed)
    n = min(len(ref.t), int(round(seconds / 0.01)))
    meas = np.array([ref.h[k] + noise.sample() for k in range(n)])
    eqs = [sc.setpoint_at(ref.t[k], schedule) for k in range(n)]
    out = np.empty((len(methods), n))
    rng = np.random.default_rng(0)
    for a in range(0, n, BLOCK):
        for i in rng.permutation(len(methods)):
            ctl, row = ctls[i], out[i]
            for k in range(a, min(a + BLOCK, n)):
                t0 = time.perf_counter()
                cmd = ctl.update(meas[k], eqs[k])
                ctl.applied(clamp_command(cmd.u, params))
                row[k] = time.perf_counter() - t0
    return {m: out[i] * 1e6 for i, m in enumerate(methods)}


def add_ratios(rows: list[dict[str, Any]]) -> None:
    """Per scenario, on each ADP row: NMPC time / ADP time and ADP ISE / NMPC ISE for each NMPC.

    ``speedup_vs_*`` uses the interleaved medians where there are any, else the closed
    loop's; ``speedup_closed_loop_vs_*`` is always the closed loops'.
    """
    by = {(r["scenario"], r["method"]): r for r in rows}
    for r in rows:
        if r["method"] not in ADPS:
            continue
        for n in NMPCS:
            ref = by.get((r["scenario"], n))
            if ref is None:
                continue
            key = (
                "step_us_median_interleaved"
                if "step_us_median_interleaved" in r
                else "step_us_median"
            )
            r[f"speedup_vs_{n}"] = ref[key] / r[key]
            r[f"speedup_closed_loop_vs_{n}"] = ref["step_us_median"] / r["step_us_median"]
            r[f"ise_ratio_vs_{n}"] = r["ise"] / ref["ise"] if ref["ise"] > 0 else float("nan")


def _fmt(v: Any, spec: str) -> str:
    return "-" if v is None else format(v, spec)


_HEAD = (
    f"{'method':<11} {'med µs':>9} {'p99 µs':>9} {'ISE':>9} {'IAE':>9} {'TV(u)':>7} {'chg':>6} "
    f"{'max h':>6} {'final off':>9} {'mean off':>9} {'chg/s':>6} {'x sqp':>7} {'x ipopt':>8} "
    f"{'ISE/ipopt':>9}"
)


def _row_line(r: dict[str, Any]) -> str:
    """One method's line of :func:`print_table`."""
    return (
        f"{r['method']:<11} {r['step_us_median']:>9.1f} {r['step_us_p99']:>9.1f} "
        f"{r['ise']:>9.4g} "
        f"{r['iae']:>9.3f} {r['tv_u']:>7.3f} {r['input_changes']:>6d} "
        f"{r['max_level_m']:>6.3f} "
        f"{r['final_offset_m'] * 1e3:>7.3f}mm {r['mean_offset_m'] * 1e3:>7.3f}mm "
        f"{r['input_changes_per_s']:>6.2f} "
        f"{_fmt(r.get('speedup_vs_NMPC-sqp'), '7.0f')} "
        f"{_fmt(r.get('speedup_vs_NMPC-ipopt'), '8.0f')} "
        f"{_fmt(r.get('ise_ratio_vs_NMPC-ipopt'), '9.4f')}"
    )


def _timing_notes(sub: list[dict[str, Any]], out: Any) -> None:
    """Below one scenario's table: where the speed-ups come from, and the interleaved pass."""
    interleaved = "step_us_median_interleaved" in sub[0]
    print(
        "x sqp, x ipopt: NMPC median step time / ADP median step time"
        + (" (interleaved pass)" if interleaved else " (closed loops)"),
        file=out,
    )
    cl = [
        r
        for r in sub
        if "speedup_closed_loop_vs_NMPC-sqp" in r or "speedup_closed_loop_vs_NMPC-ipopt" in r
    ]
    if cl and interleaved:
        print(
            "the same from the closed loops' medians: "
            + ", ".join(
                f"{r['method']} x{_fmt(r.get('speedup_closed_loop_vs_NMPC-sqp'), '.0f')} sqp, "
                f"x{_fmt(r.get('speedup_closed_loop_vs_NMPC-ipopt'), '.0f')} ipopt"
                for r in cl
            ),
            file=out,
        )
    inter = [r for r in sub if "step_us_median_interleaved" in r]
    if inter:
        print(
            f"interleaved timing, first {inter[0]['interleaved_steps']} steps on the same "
            "measurements: "
            + ", ".join(
                f"{r['method']} {r['step_us_median_interleaved']:.1f} µs "
                f"(p99 {r['step_us_p99_interleaved']:.1f})"
                for r in inter
            ),
            file=out,
        )


def print_table(rows: list[dict[str, Any]], out: Any = sys.stdout) -> None:
    """The table per scenario, ratios on the ADP rows."""
    for sc in dict.fromkeys(r["scenario"] for r in rows):
        sub = [r for r in rows if r["scenario"] == sc]
        print(f"\n{sc} ({sub[0]['seconds']:.0f} s, {sub[0]['steps']} steps)", file=out)
        print(_HEAD, file=out)
        for r in sub:
            print(_row_line(r), file=out)
        fb = [f"{r['method']}: {r['fallbacks']}" for r in sub if r.get("fallbacks")]
        if fb:
            print(f"NMPC solves that failed (previous command held): {', '.join(fb)}", file=out)
        _timing_notes(sub, out)


def goals(rows: list[dict[str, Any]]) -> list[tuple[str, bool, str]]:
    """The issue's goals, each with the measured number."""
    out: list[tuple[str, bool, str]] = []
    for r in rows:
        if r["method"] != "ADP-2":
            continue
        sc = r["scenario"]
        for n, need in (("NMPC-sqp", 100.0), ("NMPC-ipopt", 500.0)):
            s = r.get(f"speedup_vs_{n}")
            if s is not None:
                out.append((f"{sc}: ADP-2 >= {need:.0f}x faster than {n}", s >= need, f"{s:.0f}x"))
        for n in NMPCS:
            q = r.get(f"ise_ratio_vs_{n}")
            # S3 holds the set point: its ISE is noise (1e-5), judged by offset and chatter instead
            if q is not None and sc != "S3":
                out.append(
                    (
                        f"{sc}: ADP-2 ISE within 2% of {n}",
                        abs(q - 1.0) <= 0.02,
                        f"{(q - 1) * 100:+.2f}%",
                    )
                )
        if sc == "S3":
            out.append(
                (
                    f"S3: ADP-2 no steady offset (< {OFFSET_GOAL_M * 1e3:.1f} mm)",
                    r["mean_offset_m"] < OFFSET_GOAL_M,
                    f"{r['mean_offset_m'] * 1e3:.4f} mm",
                )
            )
            out.append(
                (
                    "S3: ADP-2 < 1 input change per second",
                    r["input_changes_per_s"] < 1.0,
                    f"{r['input_changes_per_s']:.2f}/s",
                )
            )
    return out


def _scenario_rows(
    sc: str,
    methods: list[str],
    table: dict[str, Any],
    params: PlantParams,
    duration: float | None,
    interleave: float,
) -> list[dict[str, Any]]:
    """Every method's closed loop on ``sc``, then the interleaved timing pass (``interleave`` s)."""
    rows: list[dict[str, Any]] = []
    first: SimResult | None = None
    for m in methods:
        row, res = run_method(m, sc, table, params, duration)
        first = first or res
        rows.append(row)
        print(
            f"  {sc} {m}: {row['wall_s']:.1f} s wall, median {row['step_us_median']:.1f} µs",
            file=sys.stderr,
            flush=True,
        )
    if interleave > 0 and first is not None:
        times = interleaved_times(methods, sc, table, params, first, interleave)
        for row in rows:
            t = times[row["method"]]
            row["step_us_median_interleaved"] = float(np.median(t))
            row["step_us_p99_interleaved"] = float(np.percentile(t, 99))
            row["interleaved_steps"] = int(len(t))
        print(f"  {sc} interleaved timing: {len(t)} steps", file=sys.stderr, flush=True)
    return rows


def _parser() -> argparse.ArgumentParser:
    """The command line of this benchmark."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--config",
        type=Path,
        help="TOML file with [plant] and [controller] tables (default: defaults)",
    )
    ap.add_argument(
        "--quick", action="store_true", help=f"S1 only, its first {QUICK_SECONDS:.0f} s"
    )
    ap.add_argument(
        "--scenarios", default="S1,S2,S3", help="comma-separated scenarios (default S1,S2,S3)"
    )
    ap.add_argument(
        "--methods", default=",".join(METHODS), help="comma-separated methods (default: all five)"
    )
    ap.add_argument("--duration", type=float, help="shorten every scenario to this many seconds")
    ap.add_argument(
        "--interleave",
        type=float,
        default=None,
        help="seconds of each scenario for the interleaved timing pass (default 30, --quick "
        f"{QUICK_INTERLEAVE:.0f}; 0: off)",
    )
    ap.add_argument(
        "--estimator", help="estimator kind: ekf (the daemon's default), lowpass or none"
    )
    ap.add_argument("--json", type=Path, help="write the rows as a JSON list to this file")
    return ap


def main(argv: list[str] | None = None) -> int:
    ap = _parser()
    args = ap.parse_args(argv)
    data = read_toml(args.config) if args.config else {}
    params = PlantParams.from_mapping(data.get("plant", {}))
    table = {k: v for k, v in data.get("controller", {}).items() if k != "name"}
    table["estimator"] = {
        **data.get("estimator", {}),
        **({"kind": args.estimator} if args.estimator else {}),
    }
    scenarios = (
        ["S1"]
        if args.quick
        else [s.strip().upper() for s in args.scenarios.split(",") if s.strip()]
    )
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    unknown = sorted(set(methods) - set(METHODS))
    if unknown:
        ap.error(f"unknown method(s) {unknown}; choose from {', '.join(METHODS)}")
    duration = QUICK_SECONDS if args.quick else args.duration
    interleave = (
        args.interleave
        if args.interleave is not None
        else (QUICK_INTERLEAVE if args.quick else 30.0)
    )
    adp = load_adp_settings(table)
    nmpc = load_section(NmpcSettings, table.get("nmpc", {}), "controller.nmpc")
    print("settings: [controller.adp]", json.dumps(adp.to_dict(), sort_keys=True))
    print("          [controller.nmpc]", json.dumps(section_to_dict(nmpc), sort_keys=True))
    print(
        "          [estimator]", json.dumps(table["estimator"] or {"kind": "ekf"}, sort_keys=True)
    )
    print(f"command: {' '.join(sys.argv)}")
    rows: list[dict[str, Any]] = []
    for sc in scenarios:
        rows += _scenario_rows(sc, methods, table, params, duration, interleave)
    add_ratios(rows)
    print_table(rows)
    print("\ngoals:")
    for text, ok, value in goals(rows):
        print(f"  [{'met' if ok else 'MISSED'}] {text}: {value}")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
