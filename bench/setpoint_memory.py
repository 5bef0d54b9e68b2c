"""Memory a run keeps per manual set point change: released, or kept as a controller without
``forget`` keeps it.

The loop runs in this process in virtual time on the FMU plant with the configured ADP
controller (default settings, the default design cache), and an operator changes its set
point ``--changes`` times, each one prepared first as the control socket does. tracemalloc's
current size is taken once the design memo is full and at the end: the slope is what each
further change leaves in memory (the absolute sizes are not compared: the first run also
holds what compiling and computing the designs left). Side by side, the same run with a
controller whose ``forget`` does nothing, so that it keeps every set point it was prepared
for (the design memo's bound applies to both).

    python bench/setpoint_memory.py                  # 64 changes, ADP-2
    python bench/setpoint_memory.py --changes 100 --json setpoint_memory.json

Goal: the released run's slope under 1 kB per change (a served design is tens of kB).
"""

from __future__ import annotations

import argparse
import gc
import json
import sys
import tracemalloc
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common import markdown_table

from daemon.control import design
from daemon.control.adp import AdpController
from daemon.control.adp_settings import AdpSettings
from daemon.model import Equilibrium, PlantParams, setpoint_from_spec
from daemon.rt.loop import ControlLoop
from daemon.rt.settings import LoopSettings
from daemon.service.parts import ready_controller
from drivers.fmu import make
from plant_fmu.build import ensure_built

P = PlantParams()
#: changes before the first measurement: the design memo is full, the kernels compiled
WARM = design.MEMO_DESIGNS + 2


class Keeping(AdpController):
    """An ADP controller that keeps every set point it was prepared for (no ``forget``)."""

    def forget(self, ref: Equilibrium) -> None:
        pass


def specs(n: int) -> list[str]:
    """``n`` distinct set points on tank 1."""
    return [f"H1={0.080 + 0.0015 * i:.4f}" for i in range(n)]


def measure(cls: type[AdpController], name: str, changes: int) -> dict[str, Any]:
    """What one run's memory grows by from :data:`WARM` changes to ``changes``, and the set
    points its controller serves at the end."""
    design.clear_memory_cache()
    first = setpoint_from_spec("H1=0.10", P)
    ctl = cls(name, AdpSettings(), P)
    ready_controller(ctl, [first])
    drv = make({"fmu": str(ensure_built())}, P)
    drv.period = 0.01
    drv.open()
    cl = ControlLoop(
        drv, ctl, P, LoopSettings(fast=True), [(0.0, first)], lambda r: True, lambda *a, **f: True
    )
    sizes = []
    refs = [first]
    tracemalloc.start()
    try:
        for i, spec in enumerate(specs(changes)):
            ref = setpoint_from_spec(spec, P)
            refs.append(ref)
            ctl.prepare(ref)
            cl.submit_setpoint(ref, spec)
            for _ in range(3):
                cl.cycle(0.0)
                cl.tick += 1
            if i + 1 in (WARM, changes):
                gc.collect()
                sizes.append(tracemalloc.get_traced_memory()[0])
    finally:
        tracemalloc.stop()
        drv.close()
    slope = (sizes[1] - sizes[0]) / (changes - WARM)
    return {
        "controller": f"{name} ({'released' if cls is AdpController else 'kept'})",
        "growth_kb": (sizes[1] - sizes[0]) / 1024,
        "slope_kb": slope / 1024,
        "served": sum(ctl.is_prepared(r) for r in refs),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--changes", type=int, default=WARM + 30, help="set point changes per run")
    parser.add_argument("--controller", default="ADP-2", help="ADP-1, ADP-2 or ADP-3")
    parser.add_argument("--json", type=Path, help="write the rows here")
    args = parser.parse_args()
    if args.changes <= WARM:
        parser.error(f"--changes must be more than {WARM}")
    rows = [measure(cls, args.controller, args.changes) for cls in (AdpController, Keeping)]
    cols = [
        ("controller", "controller", "s"),
        ("growth_kb", f"growth from change {WARM} to {args.changes} (kB)", ".1f"),
        ("slope_kb", "kept per change (kB)", ".2f"),
        ("served", "set points served at the end", "d"),
    ]
    print(markdown_table(rows, cols))
    if args.json:
        args.json.write_text(json.dumps({"changes": args.changes, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
