"""Throughput of the stability certificate (``tankd certify``) against the paper's 10^9 points.

Runs the certificate of the default design (or ``--config``) at the set point H1=0.10
on a grid of about ``--points`` points over [0, hmax]^3 with each worker count of
``--workers``, one after the other in one process, and reports points per second, the
speed-up of more workers, and the time 10^9 points would take at that rate. The grid has
the rows of the paper's: 1000 points along h3, as on the 1000^3 grid, and k x k such rows
spread over the box (the kernel integrates the upper two tanks once per row, so the row
length matters to the rate). ``--full`` then runs the paper's grid itself (10^9 points)
with the largest worker count.

    python bench/certify.py                         # 4 M points with 1 and 2 workers
    python bench/certify.py --points 20000000 --json certify.json
    python bench/certify.py --full                  # the whole 10^9 grid (long)

Goal: 10^9 points in under 10 minutes on 2 cores, i.e. >= 1.67 M points/s.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from daemon.config import read_toml
from daemon.control.adp_settings import load_settings
from daemon.control.design import get_design
from daemon.model import PlantParams, setpoint_from_spec
from daemon.tools.certify import certify
from daemon.tools.certify_chunks import Grid

PAPER_POINTS = 10**9
PAPER_ROW = 1000  # points per axis of the paper's grid
GOAL_S = 600.0


def _parser() -> argparse.ArgumentParser:
    """The command line of this benchmark."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", type=Path, help="TOML file with [plant] and [controller.adp]")
    ap.add_argument("--setpoint", default="H1=0.10", help="set point (default H1=0.10)")
    ap.add_argument(
        "--points", type=int, default=4_000_000, help="grid points per run (default 4 M)"
    )
    ap.add_argument("--workers", default="1,2", help="comma-separated worker counts (default 1,2)")
    ap.add_argument(
        "--method",
        choices=("ADP-1", "ADP-2", "ADP-3"),
        default="ADP-1",
        help="which ADP law is certified (default ADP-1, as tankd certify)",
    )
    ap.add_argument(
        "--full", action="store_true", help="also run the paper's 1000^3 grid with the most workers"
    )
    ap.add_argument("--json", type=Path, help="write the rows as JSON to this file")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    data = read_toml(args.config) if args.config else {}
    params = PlantParams.from_mapping(data.get("plant", {}))
    design = get_design(
        params, setpoint_from_spec(args.setpoint, params), load_settings(data.get("controller", {}))
    )
    lo, hi = (0.0, 0.0, 0.0), (params.hmax, params.hmax, params.hmax)
    counts = [int(w) for w in args.workers.split(",") if w.strip()]
    print(f"command: {' '.join(sys.argv)}")
    print(
        f"design mu={design.mu}, M={len(design.u_levels)}, N={design.settings.horizon}, "
        f"delta={design.settings.delta} s, method={args.method}, "
        f"predictor={design.settings.predictor} ({design.settings.substeps} RK4 sub-steps)"
    )
    k = max(1, round((args.points / PAPER_ROW) ** 0.5))
    grid = Grid(lo, hi, (k, k, PAPER_ROW))
    print(f"grid {k}x{k}x{PAPER_ROW} over [0, {params.hmax}] m per axis")
    rows = _per_worker_count(design, grid, counts, args.method)
    if args.full:
        full = Grid.from_points(lo, hi, PAPER_POINTS)
        res = certify(
            design, full, workers=max(counts), method=args.method, progress=sys.stderr.isatty()
        )
        rows.append({**res.to_dict(), "paper_grid_s": res.seconds})
        print(
            f"paper grid {full.n}: {res.seconds / 60:.1f} min, {res.points_per_s / 1e6:.3f} M "
            "points/s, "
            f"max c = {res.max_c:.6g} (c2 = {res.c2:.6g}), share c < 0 = "
            f"{100 * res.share_negative:.4f} %"
        )
    best = max(r["points_per_s"] for r in rows)
    print(
        f"goal >= {PAPER_POINTS / GOAL_S / 1e6:.2f} M points/s: "
        f"{'met' if best >= PAPER_POINTS / GOAL_S else 'MISSED'} "
        f"(best {best / 1e6:.3f} M points/s)"
    )
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0


def _per_worker_count(
    design: Any, grid: Grid, counts: list[int], method: str
) -> list[dict[str, Any]]:
    """The certificate of ``grid`` with each worker count, one after the other, and speed-ups."""
    rows = []
    for w in counts:
        res = certify(design, grid, workers=w, method=method, progress=sys.stderr.isatty())
        row = {**res.to_dict(), "paper_grid_s": PAPER_POINTS / res.points_per_s}
        rows.append(row)
        print(
            f"workers={w}: {res.points} points in {res.seconds:.1f} s = "
            f"{res.points_per_s / 1e6:.3f} M points/s; "
            f"10^9 points would take {row['paper_grid_s'] / 60:.1f} min (goal {GOAL_S / 60:.0f} "
            "min); "
            f"max c = {res.max_c:.6g} at h = {tuple(round(v, 4) for v in res.worst_h)}"
        )
    if len(rows) > 1:
        base = rows[0]["points_per_s"]
        for r in rows[1:]:
            print(
                f"speed-up {r['workers']} vs {rows[0]['workers']} worker(s): "
                f"{r['points_per_s'] / base:.2f}x"
            )
        if len({r["max_c"] for r in rows}) != 1:
            print("WARNING: worker counts disagree on max c", file=sys.stderr)
    return rows


if __name__ == "__main__":
    sys.exit(main())
