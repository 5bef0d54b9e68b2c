"""Identification from logs: the plant's parameters recovered by ``tankd identify`` from S1/S2 logs.

Each log is a real run of the daemon on the FMU (``tankd run --plant fmu --scenario S1|S2
--fast``, 250 s, ADP-2 with the default estimator) whose plant is the "true" one of the
row, given as ``[plant]`` in a ``--config`` file; the fit starts from another plant given
by a second ``--config``. S2 is S1 with 0.5 mm of measurement noise. For every row the
table gives the largest relative error of C1..C3, kq and u0 against the true plant, the
error of each, u0's reported relative standard error, the residual RMS, the fit's
condition number, the kq/u0 correlation and the time: the whole ``tankd identify``
command (a new process: start, reading the log, fit) and the fit alone (``time_s`` of
its JSON), medians of ``--repeats`` runs with the compiled simulation kernel cached (the
first run, which compiles it, is timed on its own).

    python bench/identify.py [--repeats 3] [--json FILE] [--keep DIR]

True plants: "nominal" is the default ``[plant]``, fitted from a start with C1..C3
+5/-4/+6 %, kq -5 % and u0 +20 mV; "mixed" is that plant, fitted from the default.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import markdown_table

from daemon.model import PlantParams

NAMES = ("C1", "C2", "C3", "kq", "u0")
NOMINAL = PlantParams()
MIXED = PlantParams(
    C=(NOMINAL.C[0] * 1.05, NOMINAL.C[1] * 0.96, NOMINAL.C[2] * 1.06),
    kq=NOMINAL.kq * 0.95,
    u0=NOMINAL.u0 + 0.02,
)
#: (row name, true plant, start plant)
PLANTS = (("nominal", NOMINAL, MIXED), ("mixed", MIXED, NOMINAL))


def _value(p: PlantParams, name: str) -> float:
    return p.C[int(name[1]) - 1] if name[0] == "C" else float(getattr(p, name))


def _config(path: Path, p: PlantParams) -> Path:
    path.write_text(
        f"[plant]\nC = [{', '.join(repr(c) for c in p.C)}]\nkq = {p.kq!r}\nu0 = {p.u0!r}\n"
    )
    return path


def _tankd(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "daemon", *args],
        capture_output=True,
        text=True,
        timeout=900,
        env=env,
    )


def make_log(folder: Path, scenario: str, true: PlantParams, env: dict[str, str]) -> Path:
    """One 250 s fast run of the daemon on the FMU with ``true`` as its plant; returns the log."""
    folder.mkdir(parents=True, exist_ok=True)
    out = _tankd(
        "run",
        "--plant",
        "fmu",
        "--scenario",
        scenario,
        "--fast",
        "--log-dir",
        str(folder),
        "--socket",
        str(folder / "tankd.sock"),
        "--config",
        str(_config(folder / "true.toml", true)),
        env=env,
    )
    if out.returncode != 0:
        raise SystemExit(f"tankd run failed ({out.returncode}): {out.stderr[-2000:]}")
    return next(folder.glob("*.mcap"))


def fit(
    logs: list[Path], start: Path, repeats: int, env: dict[str, str]
) -> tuple[dict[str, Any], float, float]:
    """``tankd identify --json`` ``repeats`` times; the last document and the median command and fit
    times.
    """
    walls, fits = [], []
    doc: dict[str, Any] = {}
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = _tankd("identify", *map(str, logs), "--config", str(start), "--json", env=env)
        walls.append(time.perf_counter() - t0)
        if out.returncode != 0:
            raise SystemExit(f"tankd identify failed ({out.returncode}): {out.stderr[-2000:]}")
        doc = json.loads(out.stdout)
        fits.append(doc["time_s"])
    return doc, statistics.median(walls), statistics.median(fits)


def row(
    name: str, scenario: str, true: PlantParams, doc: dict[str, Any], wall: float, fit_s: float
) -> dict[str, Any]:
    errors = {n: 100 * (doc["params"][n]["value"] / _value(true, n) - 1) for n in NAMES}
    r: dict[str, Any] = {
        "plant": name,
        "log": scenario,
        "max_err_pct": max(abs(e) for e in errors.values()),
    }
    for n in NAMES:
        r[f"err_{n}_pct"] = errors[n]
        r[f"sd_{n}_pct"] = 100 * doc["params"][n]["rel_stderr"]
    r.update(
        residual_rms_mm=1e3 * doc["residual_rms_m"],
        condition=doc["condition"],
        corr_kq_u0=doc["correlation"]["kq"]["u0"],
        samples=doc["n_samples"],
        iterations=doc["iterations"],
        command_s=wall,
        fit_s=fit_s,
    )
    return r


def _parser() -> argparse.ArgumentParser:
    """The command line of this benchmark."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--repeats", type=int, default=1, help="identify runs per row; the median time is reported"
    )
    parser.add_argument(
        "--json", type=Path, metavar="FILE", help="also write the rows as JSON to this file"
    )
    parser.add_argument(
        "--keep", type=Path, metavar="DIR", help="make the logs in DIR and keep them"
    )
    return parser


def _columns() -> list[tuple[str, str, str]]:
    """The table's columns: ``(key, header, format)``."""
    return [
        ("plant", "true plant", "s"),
        ("log", "log", "s"),
        ("max_err_pct", "max error %", ".3g"),
        *((f"err_{n}_pct", f"{n} err %", "+.3f") for n in NAMES),
        ("sd_u0_pct", "u0 sd %", ".3f"),
        ("residual_rms_mm", "resid. mm", ".3g"),
        ("condition", "cond.", ".3g"),
        ("corr_kq_u0", "corr kq/u0", "+.3f"),
        ("command_s", "command s", ".1f"),
        ("fit_s", "fit s", ".2f"),
    ]


def main() -> None:
    args = _parser().parse_args()
    work = args.keep or Path(tempfile.mkdtemp(prefix="tankd-identify-"))
    work.mkdir(parents=True, exist_ok=True)
    # a compiled-kernel cache of this benchmark's own: a shared one may be pruned by other
    # code versions between the runs, and the timings would then include compiling
    env = {**os.environ, "TANKD_JIT_CACHE": os.environ.get("TANKD_JIT_CACHE") or str(work / "jit")}
    rows: list[dict[str, Any]] = []
    cold: float | None = None
    for name, true, start in PLANTS:
        start_cfg = _config(work / f"start-{name}.toml", start)
        logs = {sc: make_log(work / f"{name}-{sc}", sc, true, env) for sc in ("S1", "S2")}
        if cold is None:  # the first identify compiles the simulation kernel into the cache
            cold = fit([logs["S1"]], start_cfg, 1, env)[1]
            print(
                f"first tankd identify (compiling the simulation kernel): {cold:.1f} s",
                file=sys.stderr,
            )
        for scenario, paths in (
            ("S1", [logs["S1"]]),
            ("S2", [logs["S2"]]),
            ("S1+S2", [logs["S1"], logs["S2"]]),
        ):
            doc, wall, fit_s = fit(paths, start_cfg, args.repeats, env)
            rows.append(row(name, scenario, true, doc, wall, fit_s))
            print(
                f"{name} {scenario}: max error {rows[-1]['max_err_pct']:.3g} % in {wall:.1f} s",
                file=sys.stderr,
            )
    print(markdown_table(rows, _columns()))
    print(
        f"\nfirst run, compiling the simulation kernel: {cold:.1f} s; command and fit times are "
        "medians of "
        f"{args.repeats} run(s) with the kernel cached"
    )
    if args.json:
        args.json.write_text(
            json.dumps({"rows": rows, "first_command_s": cold, "repeats": args.repeats}, indent=2)
            + "\n"
        )


if __name__ == "__main__":
    main()
