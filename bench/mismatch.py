"""Offset-free control on plants that differ from the model: every controller with and without an
estimator.

Each run is a closed loop on the plant model (``daemon.tools.simulate``, loop period 0.01 s) whose
*true* parameters differ from the controllers' model (the default ``[plant]``):

- ``hold``: H1 = 0.10 held for 600 s from the model's equilibrium, 0.5 mm measurement
  noise (the S3 set-up, longer so that the slow bottom tank settles); the offset of the
  named tank and the input changes per second are taken over the last 100 s;
- ``S1``: the S1 scenario (start far below, H1 = 0.10 then 0.15 at 125 s, no noise); its
  ISE is taken against the *true* plant's equilibria at the named level, the levels the
  plant can really hold there.

Estimators: ``none`` (the controllers of today), ``lowpass`` (the baseline: the model run
open loop, output disturbances low-passed with tau = 20 s, target re-designed) and ``ekf``
(the default: the levels and the errors of kq, C2, C3). The oracle is the same controller
designed on the true plant's parameters, without an estimator. The drift case ramps the
pump gain down by 30 % over 60 s from t = 100 s, in the hold only (the weakened pump cannot
reach S1's H1 = 0.15).

    python bench/mismatch.py                       # every case (tens of minutes)
    python bench/mismatch.py --quick               # ADP-2 only, hold and S1, every plant
    python bench/mismatch.py --controllers ADP-2,NMPC-sqp --plants kq-5,C2-10 --json out.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import markdown_table

from daemon.control.base import Controller
from daemon.control.registry import make_controller
from daemon.estimation.estimator import EstimatorKind, EstimatorSettings
from daemon.estimation.offset_free import with_estimator
from daemon.metrics import INPUT_CHANGE_V, tracking_metrics
from daemon.model import PlantParams, equilibrium
from daemon.model.scenarios import Scenario, get_scenario
from daemon.tools.simulate import SimResult, run_closed_loop

TS = 0.01
H_LIMIT = 0.34
NOMINAL = PlantParams()
HOLD = Scenario("hold", "H1=0.10", ((0.0, "H1=0.10"),), noise_std=0.5e-3, seed=3, duration=600.0)
WINDOW_S = 100.0
DRIFT = (100.0, 60.0, 0.70)  # start (s), length (s), final factor of kq


def _scaled(**factors: Any) -> PlantParams:
    p = NOMINAL
    fields: dict[str, Any] = {}
    for name, f in factors.items():
        if name == "C":
            fields["C"] = tuple(c * g for c, g in zip(p.C, f))
        elif name == "u0":
            fields["u0"] = p.u0 + f
        else:
            fields[name] = getattr(p, name) * f
    return dataclasses.replace(p, **fields)


PLANTS: dict[str, PlantParams] = {
    "nominal": NOMINAL,
    "kq-5": _scaled(kq=0.95),
    "kq+5": _scaled(kq=1.05),
    "C2-10": _scaled(C=(1.0, 0.9, 1.0)),
    "u0+20mV": _scaled(u0=0.02),
    "C+5": _scaled(C=(1.05, 1.05, 1.05)),
    "drift kq-30": NOMINAL,
}


def _plant_of(name: str) -> PlantParams | Callable[[float], PlantParams]:
    if name != "drift kq-30":
        return PLANTS[name]
    t0, length, factor = DRIFT
    memo: dict[int, PlantParams] = {}

    def at(t: float) -> PlantParams:
        frac = min(max((t - t0) / length, 0.0), 1.0)
        key = round(frac * 600)  # the ramp in 600 steps of 0.1 s
        if key not in memo:
            memo[key] = dataclasses.replace(
                NOMINAL, kq=NOMINAL.kq * (1.0 - (1.0 - factor) * key / 600)
            )
        return memo[key]

    return at


def _true_final(name: str) -> PlantParams:
    return (
        dataclasses.replace(NOMINAL, kq=NOMINAL.kq * DRIFT[2])
        if name == "drift kq-30"
        else PLANTS[name]
    )


def _controller(method: str, estimator: str, model: PlantParams) -> Controller:
    inner = make_controller(method, {}, model)
    if estimator in ("none", "oracle"):
        return inner
    return with_estimator(
        inner, EstimatorSettings(kind=EstimatorKind(estimator)), model, TS, H_LIMIT
    )


def _run(method: str, estimator: str, plant: str, scenario: Scenario) -> dict[str, Any]:
    model = _true_final(plant) if estimator == "oracle" else NOMINAL
    ctl = _controller(method, estimator, model)
    redesigns = []
    ctl.bind_events(
        lambda kind, msg, **f: redesigns.append(1) if f.get("phase") == "applied" else None
    )
    t0 = time.perf_counter()
    res = run_closed_loop(ctl, scenario, model, ts=TS, plant=_plant_of(plant))
    wall = time.perf_counter() - t0
    return _row(method, estimator, plant, scenario, res, len(redesigns), wall)


def _true_refs(res: SimResult, scenario: Scenario, plant: str) -> np.ndarray:
    """The true plant's equilibrium at the named level of each step's set point."""
    true = _true_final(plant)
    out = np.empty_like(res.h_ref)
    for t_from, spec in scenario.schedule:
        tank, level = spec.split("=")
        out[res.t + 1e-9 >= t_from] = np.asarray(equilibrium(true, int(tank[1]), float(level)).h)
    return out


def _row(
    method: str, est: str, plant: str, sc: Scenario, res: SimResult, redesigns: int, wall: float
) -> dict[str, Any]:
    refs = _true_refs(res, sc, plant)
    last = res.t >= sc.duration - WINDOW_S - 1e-9
    offset = float(np.mean(res.h[last, 0] - refs[last, 0]))
    du = np.abs(np.diff(res.u[last]))
    m = tracking_metrics(res.h, refs, res.u)
    return {
        "scenario": sc.name,
        "plant": plant,
        "controller": method,
        "estimator": est,
        "offset_mm": offset * 1e3,
        "changes_per_s": float(np.count_nonzero(du > INPUT_CHANGE_V)) / WINDOW_S,
        "ise": m["ise"],
        "tv_u": m["tv_u"],
        "max_level": m["max_level_m"],
        "redesigns": redesigns,
        "step_us": float(np.median(res.compute_s)) * 1e6,
        "wall_s": wall,
    }


COLS = [
    ("scenario", "scen", "s"),
    ("plant", "plant", "s"),
    ("controller", "controller", "s"),
    ("estimator", "estimator", "s"),
    ("offset_mm", "H1 offset mm", "+.4f"),
    ("changes_per_s", "changes/s", ".2f"),
    ("ise", "ISE", ".1f"),
    ("redesigns", "re-designs", "d"),
    ("step_us", "step µs", ".1f"),
]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--controllers", default="ADP-1,ADP-2,ADP-3,NMPC-sqp")
    ap.add_argument("--estimators", default="none,lowpass,ekf,oracle")
    ap.add_argument("--plants", default=",".join(PLANTS))
    ap.add_argument("--scenarios", default="hold,S1")
    ap.add_argument("--quick", action="store_true", help="ADP-2 only")
    ap.add_argument("--json", type=Path, help="write the rows and the goals to this file")
    args = ap.parse_args()
    methods = ["ADP-2"] if args.quick else args.controllers.split(",")
    scenarios = {"hold": HOLD, "S1": get_scenario("S1")}
    rows = []
    for sc_name in args.scenarios.split(","):
        for plant in args.plants.split(","):
            for method in methods:
                for est in args.estimators.split(","):
                    if est == "oracle" and plant in ("nominal", "drift kq-30"):
                        continue  # the nominal oracle is `none`; a drifting plant has no one design
                    if sc_name == "S1" and plant == "drift kq-30":
                        # the drift is a hold case: S1's H1 = 0.15 is out of the weakened pump's
                        # reach
                        continue
                    row = _run(method, est, plant, scenarios[sc_name])
                    rows.append(row)
                    print(markdown_table([row], COLS).splitlines()[-1], flush=True)
    print()
    print(markdown_table(rows, COLS))
    if args.json:
        args.json.write_text(json.dumps({"rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
