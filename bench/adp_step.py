"""ADP-1/2/3 side by side: online step time, closed-loop metrics on S1 and S3, design sizes and
time.

    python bench/adp_step.py [--config FILE] [--json FILE] [--repeat K]

Step times are medians of ``update`` calls measured in this one process, the three
variants interleaved on the same states (every 50th state of an ADP-2 run of the
scenario, with the set point of that moment), so that their ratios are meaningful on a
loaded machine; absolute microseconds are not. ``ADP-2 all`` is ADP-2 with the skip of
candidates by their stage cost disabled (every candidate predicted), timed in the same
interleaving: the skip's gain, side by side. The closed loops run
on the model (:func:`daemon.tools.simulate.run_closed_loop`); metrics come from
:meth:`SimResult.metrics`. The design (``[controller.adp]`` of ``--config``, or the
defaults) is computed without the cache so that its time is measured.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from daemon.config import read_toml
from daemon.control import _adp_pack
from daemon.control.adp import AdpController
from daemon.control.adp_settings import load_settings
from daemon.control.design import compute_design
from daemon.model import PlantParams
from daemon.model.scenarios import get_scenario
from daemon.tools.simulate import run_closed_loop

NAMES = ("ADP-1", "ADP-2", "ADP-3")
METRICS = (
    "ise",
    "iae",
    "tv_u",
    "input_changes",
    "max_level_m",
    "final_offset_m",
    "mean_offset_m",
    "input_changes_per_s",
)


def _step_times(
    ctls: dict[str, AdpController], states: np.ndarray, refs: list[Any], repeat: int
) -> dict[str, np.ndarray]:
    """Per-call ``update`` times (s), the variants interleaved state by state."""
    out: dict[str, list[float]] = {n: [] for n in ctls}
    clock = time.perf_counter
    for _ in range(repeat):
        for h, ref in zip(states, refs):
            for name, c in ctls.items():
                t0 = clock()
                c.update(h, ref)
                out[name].append(clock() - t0)
    return {n: np.asarray(v) for n, v in out.items()}


def _visit_every_candidate(c: AdpController) -> None:
    """Disable the step's skip of candidates by their stage cost (slack ``inf`` in its packed
    data).
    """
    for online in c._online.values():
        fv = online.args[0]
        fv[_adp_pack.FX_SLACK] = np.inf
        online.point[:] = _adp_pack.pack_point(*online.args)  # the one-vector form, repacked


def _parser() -> argparse.ArgumentParser:
    """The command line of this benchmark."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--config", help="TOML with [plant] and [controller.adp] (default: built-in defaults)"
    )
    ap.add_argument("--json", metavar="FILE", help="write the rows and the design summary as JSON")
    ap.add_argument(
        "--repeat", type=int, default=3, help="passes over the timing states (default 3)"
    )
    return ap


def _scenario_rows(
    sc: str,
    params: PlantParams,
    settings: Any,
    designs: dict[Any, Any],
    ctls: dict[str, AdpController],
    repeat: int,
) -> list[dict[str, Any]]:
    """One row per variant on scenario ``sc``: closed-loop metrics and interleaved step times."""
    scen = get_scenario(sc)
    schedule = scen.setpoints(params)
    for _, ref in schedule:
        if ref not in designs:
            designs[ref] = compute_design(params, ref, settings)
    every = AdpController("ADP-2", settings, params)
    for c in (*ctls.values(), every):
        for d in designs.values():
            c.use_design(d)
    _visit_every_candidate(every)
    # timing states: the trajectory of an ADP-2 run of the scenario, every 50th step
    run = run_closed_loop(ctls["ADP-2"], scen, params)
    refs = [scen.setpoint_at(t, schedule) for t in run.t[::50]]
    times = _step_times({**ctls, "ADP-2 all": every}, run.h[::50], refs, repeat)
    base = float(np.median(times["ADP-1"]))
    rows = []
    for name, c in {**ctls, "ADP-2 all": every}.items():
        m = run_closed_loop(c, scen, params).metrics()
        row = {"scenario": sc, "method": name, **{k: m[k] for k in METRICS}}
        row["step_us_median"] = float(np.median(times[name]) * 1e6)
        row["step_us_p99"] = float(np.percentile(times[name], 99) * 1e6)
        row["step_vs_adp1"] = float(np.median(times[name])) / base
        rows.append(row)
    return rows


def _design_row(d: Any) -> dict[str, Any]:
    """The sizes and design time of one set point's design."""
    return {
        "setpoint": list(d.ref.h),
        "u_eq": d.ref.u,
        "level_sizes": d.meta["level_sizes"],
        "level_candidates": d.meta["level_candidates"],
        "mu": d.mu,
        "mu_adp3": d.meta["mu_adp3"],
        "region_sizes": d.meta["region_sizes"],
        "design_time_s": d.meta["design_time_s"],
    }


def _print_tables(rows: list[dict[str, Any]], design_rows: list[dict[str, Any]]) -> None:
    head = (
        f"{'scen':4s} {'method':9s} {'step µs':>8s} {'p99 µs':>8s} {'/ADP-1':>6s} {'ISE':>9s} "
        f"{'IAE':>9s} {'TV(u)':>7s} {'changes':>7s} {'max h':>6s} {'offset mm':>9s} {'chg/s':>6s}"
    )
    print(head)
    for r in rows:
        print(
            f"{r['scenario']:4s} {r['method']:9s} {r['step_us_median']:8.2f} "
            f"{r['step_us_p99']:8.2f} {r['step_vs_adp1']:6.2f} "
            f"{r['ise']:9.3f} {r['iae']:9.2f} {r['tv_u']:7.2f} {r['input_changes']:7d} "
            f"{r['max_level_m']:6.3f} "
            f"{r['mean_offset_m'] * 1e3:9.4f} {r['input_changes_per_s']:6.2f}"
        )
    print()
    for d in design_rows:
        print(
            "design at H=({:.3f}, {:.3f}, {:.3f}) m: ".format(*d["setpoint"])
            + f"kept per level {d['level_sizes']}, mu {d['mu']}, ADP-3 {d['mu_adp3']} "
            f"(regions {d['region_sizes']}), {d['design_time_s']:.2f} s"
        )


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    cfg = read_toml(args.config) if args.config else {}
    params = PlantParams.from_mapping(cfg.get("plant", {}))
    settings = load_settings(cfg.get("controller", {}))
    with tempfile.TemporaryDirectory() as tmp:
        settings = replace(settings, cache_dir=tmp)
        # compile the pruning kernel first, so that the design times below are the computation's
        compute_design(
            params,
            next(iter(get_scenario("S1").setpoints(params)))[1],
            replace(settings, horizon=2),
        )
        designs: dict[Any, Any] = {}
        ctls = {name: AdpController(name, settings, params) for name in NAMES}
        rows: list[dict[str, Any]] = []
        for sc in ("S1", "S3"):
            rows += _scenario_rows(sc, params, settings, designs, ctls, args.repeat)
    design_rows = [_design_row(d) for d in designs.values()]
    print(
        "settings: [controller.adp]",
        json.dumps(
            {k: v for k, v in settings.to_dict().items() if k != "cache_dir"}, sort_keys=True
        ),
    )
    print()
    _print_tables(rows, design_rows)
    if args.json:
        Path(args.json).write_text(
            json.dumps(
                {"rows": rows, "designs": design_rows, "settings": settings.to_dict()}, indent=1
            )
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
