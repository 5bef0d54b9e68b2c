"""The compiled kernels' own time: the certificate's block kernels, the online step, the EKF
predict and the target, called directly on fixed inputs.

    python bench/kernels.py [--repeats K] [--json FILE]
    python bench/kernels.py --compare /tmp/base --repeats 15

``--compare TREE`` loads the kernel modules of another source tree (``_adp_jit``,
``_certify_jit``, ``_estimator_jit``) beside this tree's in the same process, under other
names, and times the two versions of each kernel in alternation (the order swapped every
repeat), so that the load of a shared machine falls on both alike. The other tree's
modules import the rest of the package from this tree: the comparison is of the kernels'
own code, and holds where the trees share what the kernels call. Each pair's outputs are
compared bit for bit (column ``same``). Times are medians over the repeats, per point
(state) or per call.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common import markdown_table

from daemon.control import _adp_jit, _certify_jit
from daemon.control.adp_settings import AdpSettings
from daemon.control.design import get_design
from daemon.estimation import _estimator_jit
from daemon.model import PlantParams, setpoint_from_spec
from daemon.model import _jit as model_jit
from daemon.tools.certify_chunks import Grid, evaluator

KERNELS = {
    "adp": "daemon/control/_adp_jit.py",
    "certify": "daemon/control/_certify_jit.py",
    "estimator": "daemon/estimation/_estimator_jit.py",
}


def _load(tree: Path) -> dict[str, ModuleType]:
    """The kernel modules of ``tree``, as modules of their own names."""
    mods = {}
    for key, rel in KERNELS.items():
        spec = importlib.util.spec_from_file_location(f"_bench_other_{key}", tree / rel)
        if spec is None or spec.loader is None:
            raise SystemExit(f"--compare: {tree / rel} is not a kernel module")
        mod = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = mod  # numba's cache finds a kernel's module by its name
        spec.loader.exec_module(mod)
        mods[key] = mod
    return mods


def _cases(m: dict[str, ModuleType]) -> dict[str, tuple[int, Callable[[], Any]]]:
    """Each case: ``(points per call, call)``; the call returns its output array."""
    P = PlantParams()
    design = get_design(P, setpoint_from_spec("H1=0.10", P), AdpSettings())
    rows = Grid((0.0, 0.0, 0.0), (P.hmax,) * 3, (12, 12, 1000))
    H = rows.points(0, rows.size)
    Hr = np.random.default_rng(3).uniform(0.0, P.hmax, (20_000, 3))
    cases: dict[str, tuple[int, Callable[[], Any]]] = {}
    for method in ("ADP-1", "ADP-2"):
        fv, iv, tab = evaluator(design, method)._get(design.ref).args

        def block(h: np.ndarray, fv: Any = fv, iv: Any = iv, tab: Any = tab) -> np.ndarray:
            out = np.empty((len(h), 9))
            m["certify"].solve_block(h, fv, iv, tab, out)
            return out

        def solve(fv: Any = fv, iv: Any = iv, tab: Any = tab) -> np.ndarray:
            out = np.empty((len(Hr), 9))
            m["adp"].solve(Hr, fv, iv, tab, out)
            return out

        buf = _adp_jit.pack_point(fv, iv, tab)

        def point(buf: np.ndarray = buf) -> np.ndarray:
            return np.array([m["adp"].solve_point(Hr[i], buf, np.nan, 0.0) for i in range(2000)])

        cases[f"solve_block {method}, grid rows"] = (len(H), lambda b=block: b(H))
        cases[f"solve_block {method}, random"] = (len(Hr), lambda b=block: b(Hr))
        cases[f"solve {method}, random"] = (len(Hr), solve)
        cases[f"solve_point {method}"] = (2000, point)
    fv, iv, tab = evaluator(design, "ADP-1")._get(design.ref).args
    U = np.full(len(H), design.ref.u)

    def value() -> np.ndarray:
        out = np.empty(len(H))
        m["certify"].value_block(H, U, fv, iv, tab, out)
        return out

    cases["value_block, grid rows"] = (len(H), value)
    cases.update(_estimator_cases(m["estimator"], P))
    return cases


def _estimator_cases(est: ModuleType, P: PlantParams) -> dict[str, tuple[int, Callable[[], Any]]]:
    pp = model_jit.pack(P)

    def predict() -> np.ndarray:
        buf = np.zeros(est.N_EKF)
        buf[:3] = 0.1
        buf[est.EKF_P : est.EKF_P + 36] = (np.eye(6) * 1e-4).ravel()
        buf[est.EKF_SETTINGS : est.EKF_SETTINGS + 5] = (1e-6, 1e-7, 1e-8, -0.5, 0.5)
        for k in range(5000):
            est.ekf_predict(buf, 0.7 + 0.1 * np.sin(k / 50), 0.01, pp)
        return buf

    def target() -> np.ndarray:
        r = [0.1, 0.17, 0.19, 0.0, 0.0, 0.0, P.u_min, P.u_max, 0.34]
        return np.array([est.target(pp, 0.01, 0.02, -0.01, 0, *r) for _ in range(2000)])

    return {"ekf_predict": (5000, predict), "target (all three levels)": (2000, target)}


def _time(call: Callable[[], Any]) -> tuple[float, Any]:
    t0 = time.perf_counter()
    out = call()
    return time.perf_counter() - t0, out


def run(repeats: int, other: Path | None) -> list[dict[str, Any]]:
    trees = {"this": {"adp": _adp_jit, "certify": _certify_jit, "estimator": _estimator_jit}}
    if other is not None:
        trees["other"] = _load(other)
    cases = {t: _cases(m) for t, m in trees.items()}
    rows = []
    for name, (points, _) in cases["this"].items():
        times: dict[str, list[float]] = {t: [] for t in trees}
        outs = {t: cases[t][name][1]() for t in trees}  # compiles (or loads the cache)
        for r in range(repeats):
            for t in list(trees) if r % 2 == 0 else list(trees)[::-1]:
                times[t].append(_time(cases[t][name][1])[0])
        row: dict[str, Any] = {"kernel": name, "points": points}
        for t in trees:
            row[f"{t}_us"] = statistics.median(times[t]) / points * 1e6
        if other is not None:
            row["ratio"] = row["this_us"] / row["other_us"]
            row["same"] = np.asarray(outs["this"]).tobytes() == np.asarray(outs["other"]).tobytes()
        rows.append(row)
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=9, help="timed calls per kernel (default 9)")
    ap.add_argument("--compare", type=Path, metavar="TREE", help="another source tree")
    ap.add_argument("--json", type=Path, help="write the rows as a JSON list to this file")
    args = ap.parse_args(argv)
    rows = run(args.repeats, args.compare)
    cols = [("kernel", "kernel", "s"), ("this_us", "µs per point (this)", ".3f")]
    if args.compare:
        cols += [("other_us", "µs per point (other)", ".3f"), ("ratio", "this/other", ".3f")]
        cols += [("same", "same bits", "")]
    print(f"command: {' '.join(sys.argv)}")
    print(markdown_table(rows, cols))
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
