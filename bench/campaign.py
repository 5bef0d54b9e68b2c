"""Scale-out on Dask: a Monte Carlo S1 campaign on 1 and 2 local workers, the certificate through
Dask.

Side by side in one run:

1. a Monte Carlo S1 campaign on the FMU plant (``--runs`` draws of kq, C and u0) on a
   local cluster of 1 worker, then of 2: wall time, speed-up, and the engine's overhead
   per run (the campaign's wall time times the workers, less the runs' own time, per
   run, as a share of a run); the rows of both must be identical;
2. one fast S1 run in this process, with and without its MCAP log: times real time;
3. the certificate of the H1=0.10 design on ``--cert-points`` points through today's
   multiprocessing path and through a 2-worker Dask cluster: points per second;
4. from those costs, on paper: a 10 000-run campaign and the 27-set-point envelope
   (27 x 10^9 points) on 64 workers.

    python bench/campaign.py                       # 16 runs, 2 M certificate points
    python bench/campaign.py --runs 200 --json campaign.json

Goals (issue 14): 2 workers >= 1.8x one; engine overhead < 5 % of a run; the certificate
through Dask >= 95 % of the multiprocessing path's points per second.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import markdown_table

from daemon.campaign import Campaign, Task, load_campaign
from daemon.campaign_runs import execute, run_on_cluster
from daemon.cluster import ClusterSettings, open_client
from daemon.control.certify import Grid, certify
from daemon.control.design import AdpSettings, get_design
from daemon.model import PlantParams, setpoint_from_spec

CAMPAIGN = """
[campaign]
runs = {runs}
seed = 1
scenarios = ["S1"]
controllers = ["{controller}"]
estimators = ["{estimator}"]
plant = "fmu"
duration = {duration}
[campaign.perturb]
kq = {{ rel_std = 0.03 }}
C = {{ rel_std = 0.05 }}
u0 = {{ abs_std = 0.01 }}
"""

PAPER_RUNS = 10_000
ENVELOPE_SETPOINTS = 27
ENVELOPE_POINTS = 10**9
PAPER_WORKERS = 64


def _strip(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [{k: v for k, v in r.items() if k not in ("wall_s", "cpu_s")} for r in rows]


def _warm(client: Any, task: Task) -> None:
    """One short run on every worker: kernels, FMU and design loaded before the clock starts."""
    workers = list(client.scheduler_info()["workers"])
    client.gather([client.submit(execute, task, workers=[w], pure=False) for w in workers])


def _campaign_on(workers: int, campaign: Campaign, warm: Task) -> dict[str, Any]:
    with open_client(ClusterSettings(workers=workers, dashboard=""), announce=False) as client:
        _warm(client, warm)
        t0 = time.perf_counter()
        rows = run_on_cluster(client, campaign)
        wall = time.perf_counter() - t0
    run_s = [r["wall_s"] for r in rows]
    per_run = statistics.mean(run_s)
    overhead = (wall * workers - sum(run_s)) / len(rows)
    plant_s = sum(r["plant_s"] for r in rows)
    return {
        "workers": workers,
        "runs": len(rows),
        "wall_s": wall,
        "run_s_mean": per_run,
        "run_cpu_s_mean": statistics.mean(r["cpu_s"] for r in rows),
        "overhead_s_per_run": overhead,
        "overhead_pct": 100.0 * overhead / per_run,
        "x_real_time": plant_s / wall,
        "rows": rows,
    }


def _fast_run(task: Task, logs: Path | None) -> dict[str, Any]:
    t = Task(
        task.run,
        {**task.tables, "recorder": {"dir": str(logs)}} if logs else task.tables,
        task.plant,
        task.offset_tank,
        task.window_s,
        logs is not None,
    )
    row = execute(t)
    return {
        "log": logs is not None,
        "plant_s": row["plant_s"],
        "wall_s": row["wall_s"],
        "cpu_s": row["cpu_s"],
        "x_real_time": row["plant_s"] / row["wall_s"],
        "x_real_time_cpu": row["plant_s"] / row["cpu_s"],
    }


def _parser() -> argparse.ArgumentParser:
    """The command line of this benchmark."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--runs", type=int, default=16, help="Monte Carlo draws of the campaign (default 16)"
    )
    ap.add_argument(
        "--duration", type=float, default=250.0, help="plant seconds per run (default 250, S1's)"
    )
    ap.add_argument(
        "--controller", default="ADP-2", help="controller of the campaign (default ADP-2)"
    )
    ap.add_argument(
        "--estimator", default="none", help="[estimator] kind of the runs (default none)"
    )
    ap.add_argument(
        "--cert-points", type=int, default=2_000_000, help="certificate grid points (default 2 M)"
    )
    ap.add_argument("--json", type=Path, help="write the results as JSON to this file")
    return ap


#: the tables' columns: ``(key, header, format)``
CAMPAIGN_COLUMNS = [
    ("workers", "workers", "d"),
    ("wall_s", "wall (s)", ".2f"),
    ("run_s_mean", "run (s, mean)", ".3f"),
    ("run_cpu_s_mean", "run CPU (s, mean)", ".3f"),
    ("overhead_s_per_run", "engine overhead (s/run)", ".4f"),
    ("overhead_pct", "overhead (% of a run)", ".2f"),
    ("x_real_time", "campaign x real time", ".0f"),
]
FAST_COLUMNS = [
    ("log", "MCAP log", ""),
    ("plant_s", "plant (s)", ".0f"),
    ("wall_s", "wall (s)", ".3f"),
    ("cpu_s", "CPU (s)", ".3f"),
    ("x_real_time", "x real time", ".0f"),
    ("x_real_time_cpu", "x real time per CPU second", ".0f"),
]


def _campaign_rows(args: argparse.Namespace) -> dict[str, Any]:
    """The campaign on 1 and 2 workers and one fast run in this process; printed as tables."""
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "c.toml"
        path.write_text(
            CAMPAIGN.format(
                runs=args.runs,
                controller=args.controller,
                estimator=args.estimator,
                duration=args.duration,
            )
        )
        campaign = load_campaign(path)
        warm_path = Path(tmp) / "w.toml"
        warm_path.write_text(
            CAMPAIGN.format(
                runs=1, controller=args.controller, estimator=args.estimator, duration=1.0
            )
        )
        warm = load_campaign(warm_path).tasks()[0]
        execute(warm)
        fast = [
            _fast_run(campaign.tasks()[0], None),
            _fast_run(campaign.tasks()[0], Path(tmp) / "logs"),
        ]
    one = _campaign_on(1, campaign, warm)
    two = _campaign_on(2, campaign, warm)
    identical = _strip(one["rows"]) == _strip(two["rows"])
    speedup = one["wall_s"] / two["wall_s"]

    print(
        f"\n## Monte Carlo S1 campaign: {args.runs} runs of {args.duration:g} s, "
        f"{args.controller}, "
        f"estimator {args.estimator}, FMU plant\n"
    )
    print(markdown_table([one, two], CAMPAIGN_COLUMNS))
    print(f"\nspeed-up of 2 workers: {speedup:.2f}x (goal >= 1.8x); rows identical: {identical}")

    print("\n## One fast S1 run in this process\n")
    print(markdown_table(fast, FAST_COLUMNS))
    return {"one": one, "two": two, "fast": fast, "identical": identical, "speedup": speedup}


def _certificate_rows(args: argparse.Namespace) -> dict[str, Any]:
    """The certificate on 2 processes and on 2 Dask workers, side by side; printed as a table."""
    params = PlantParams()
    design = get_design(params, setpoint_from_spec("H1=0.10", params), AdpSettings())
    k = max(1, round((args.cert_points / 1000) ** 0.5))
    grid = Grid((0.0,) * 3, (params.hmax,) * 3, (k, k, 1000))  # the paper's rows of 1000 points
    mp_res = certify(design, grid, workers=2)
    with open_client(ClusterSettings(workers=2, dashboard=""), announce=False) as client:
        dask_res = certify(design, grid, client=client)
    same = {
        k: v for k, v in mp_res.to_dict().items() if k not in ("seconds", "points_per_s", "workers")
    } == {
        k: v
        for k, v in dask_res.to_dict().items()
        if k not in ("seconds", "points_per_s", "workers")
    }
    cert = [
        {
            "path": "multiprocessing, 2 processes",
            "points": mp_res.points,
            "seconds": mp_res.seconds,
            "mpps": mp_res.points_per_s / 1e6,
        },
        {
            "path": "Dask, 2 worker processes",
            "points": dask_res.points,
            "seconds": dask_res.seconds,
            "mpps": dask_res.points_per_s / 1e6,
        },
    ]
    ratio = dask_res.points_per_s / mp_res.points_per_s
    print(f"\n## Certificate of H1=0.10 on a {k}x{k}x1000 grid\n")
    print(
        markdown_table(
            cert,
            [
                ("path", "path", ""),
                ("points", "points", "d"),
                ("seconds", "s", ".2f"),
                ("mpps", "M points/s", ".3f"),
            ],
        )
    )
    print(
        f"\nDask / multiprocessing: {100 * ratio:.1f} % (goal >= 95 %); results identical: {same}"
    )

    return {"cert": cert, "ratio": ratio, "same": same, "dask_res": dask_res, "design": design}


def _on_paper(args: argparse.Namespace, c: dict[str, Any], d: dict[str, Any]) -> dict[str, Any]:
    """The per-worker costs measured above, spread over :data:`PAPER_WORKERS` workers."""
    one, speedup, dask_res, design = c["one"], c["speedup"], d["dask_res"], d["design"]
    scale = 250.0 / args.duration  # per 250 s S1 run
    # one worker's wall seconds per run, on this host as it is, and its CPU seconds (the
    # wall time on a core of its own)
    run_cost = one["wall_s"] / one["runs"] * scale
    run_cpu = one["run_cpu_s_mean"] * scale
    efficiency = speedup / 2.0
    campaign_s = PAPER_RUNS * run_cost / PAPER_WORKERS / efficiency
    campaign_cpu_s = PAPER_RUNS * run_cpu / PAPER_WORKERS
    per_worker_pps = dask_res.points_per_s / 2.0
    design_s = float(design.meta.get("design_time_s", 0.0))
    # the 27 designs run side by side on 27 of the workers
    envelope_s = (
        ENVELOPE_SETPOINTS * ENVELOPE_POINTS / (per_worker_pps * PAPER_WORKERS) / efficiency
        + design_s
    )
    paper = {
        "run_cost_s": run_cost,
        "run_cpu_s": run_cpu,
        "campaign_10000_cpu_s": campaign_cpu_s,
        "two_worker_efficiency": efficiency,
        "campaign_10000_s": campaign_s,
        "per_worker_points_per_s": per_worker_pps,
        "design_s": design_s,
        "envelope_s": envelope_s,
        "chunks_per_setpoint": -(-ENVELOPE_POINTS // (1 << 17)),
    }
    print(f"\n## On paper: {PAPER_WORKERS} workers\n")
    print(
        f"10 000-run S1 campaign: {run_cost:.3f} s per run x 10 000 / 64 / {efficiency:.2f} = "
        f"{campaign_s / 60:.1f} min"
        f" (with this host's load); {run_cpu:.3f} CPU s per run x 10 000 / 64 = "
        f"{campaign_cpu_s / 60:.1f} min on "
        "64 dedicated cores"
    )
    print(
        f"27-set-point envelope: 2.7e10 points / ({per_worker_pps / 1e6:.3f} M points/s x 64) / "
        f"{efficiency:.2f} "
        f"+ one design ({design_s:.1f} s) = {envelope_s / 60:.1f} min"
    )
    return paper


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    print(f"command: {' '.join(sys.argv)}")
    c = _campaign_rows(args)
    d = _certificate_rows(args)
    paper = _on_paper(args, c, d)
    one, two = c["one"], c["two"]
    if args.json:
        for r in (one, two):
            r.pop("rows")
        args.json.write_text(
            json.dumps(
                {
                    "campaign": [one, two],
                    "speedup": c["speedup"],
                    "identical": c["identical"],
                    "fast_run": c["fast"],
                    "certificate": d["cert"],
                    "dask_over_mp": d["ratio"],
                    "certificate_identical": d["same"],
                    "paper": paper,
                    "args": vars(args),
                },
                indent=1,
                default=str,
            )
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
