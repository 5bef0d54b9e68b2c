"""Scale-out on Dask: a Monte Carlo S1 campaign on 1 and 2 local workers, the certificate through
Dask.

Side by side in one run:

1. a Monte Carlo S1 campaign on the FMU plant (``--runs`` draws of kq, C and u0) on a
   local cluster of 1 worker, then of 2, then of 2 with Dask's own worker configuration
   (its sampling profiler on, freed memory returned to the kernel at once): wall time,
   speed-up, and the engine's overhead per run
   (the campaign's wall time times the workers, less the runs' own time, per run, as a
   share of a run); the rows of all must be identical;
2. one fast S1 run in this process, with and without its MCAP log: times real time;
3. the certificate of the H1=0.10 design on ``--cert-points`` points through today's
   multiprocessing path and through a 2-worker Dask cluster, with tankd's worker
   configuration and with Dask's defaults: points per second;

``--repeats R`` runs 1, 2 and 3 in R interleaved rounds and reports the median round and the
median of the rounds' ratios (the host drifts; a ratio within a round does not).
4. from those costs, on paper: a 10 000-run campaign and the 27-set-point envelope
   (27 x 10^9 points) on 64 workers.

    python bench/campaign.py                       # 16 runs, 2 M certificate points
    python bench/campaign.py --runs 200 --json campaign.json
    python bench/campaign.py --runs 12 --cert-points 20000000 --repeats 3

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

from daemon.cluster import ClusterSettings, open_client
from daemon.control.adp_settings import AdpSettings
from daemon.control.design import get_design
from daemon.model import PlantParams, setpoint_from_spec
from daemon.tools.campaign import Campaign, Task, load_campaign
from daemon.tools.campaign_runs import execute, run_on_cluster
from daemon.tools.certify import certify
from daemon.tools.certify_chunks import Grid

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
#: the campaign's clusters of a round: (workers, Dask's own worker configuration)
CAMPAIGN_CASES = ((1, False), (2, False), (2, True))


def _strip(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [{k: v for k, v in r.items() if k not in ("wall_s", "cpu_s")} for r in rows]


def _warm(client: Any, task: Task) -> None:
    """One short run on every worker: kernels, FMU and design loaded before the clock starts."""
    workers = list(client.scheduler_info()["workers"])
    client.gather([client.submit(execute, task, workers=[w], pure=False) for w in workers])


def _campaign_on(
    workers: int, campaign: Campaign, warm: Task, dask_defaults: bool
) -> dict[str, Any]:
    settings = ClusterSettings(workers=workers, dashboard="")
    with open_client(settings, announce=False, tankd_config=not dask_defaults) as client:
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
        "configuration": "Dask's defaults" if dask_defaults else "tankd's",
        "runs": len(rows),
        "wall_s": wall,
        "run_s_mean": per_run,
        "run_cpu_s_mean": statistics.mean(r["cpu_s"] for r in rows),
        "overhead_s_per_run": overhead,
        "overhead_pct": 100.0 * overhead / per_run,
        "x_real_time": plant_s / wall,
        "rows": rows,
    }


def _median_row(rows: list[dict[str, Any]], key: str = "wall_s") -> dict[str, Any]:
    """The row of the round with the median ``key`` (its other columns from that round)."""
    return sorted(rows, key=lambda r: r[key])[len(rows) // 2]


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
    ap.add_argument(
        "--repeats",
        type=int,
        default=1,
        help="rounds of the side-by-side runs; medians and the median of the rounds' ratios",
    )
    ap.add_argument("--json", type=Path, help="write the results as JSON to this file")
    return ap


#: the tables' columns: ``(key, header, format)``
CAMPAIGN_COLUMNS = [
    ("workers", "workers", "d"),
    ("configuration", "workers' configuration", ""),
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
        fast_rounds = [  # interleaved, as the campaign's rounds
            [
                _fast_run(campaign.tasks()[0], None),
                _fast_run(campaign.tasks()[0], Path(tmp) / f"logs-{i}"),
            ]
            for i in range(args.repeats)
        ]
        fast = [_median_row([r[i] for r in fast_rounds]) for i in range(2)]
        log_cost = statistics.median(r[1]["wall_s"] / r[0]["wall_s"] for r in fast_rounds)
    rounds = []
    for _ in range(args.repeats):  # interleaved, so that the host's drift hits each alike
        rounds.append([_campaign_on(w, campaign, warm, p) for w, p in CAMPAIGN_CASES])
    one, two, two_dask_defaults = (_median_row([r[i] for r in rounds]) for i in range(3))
    identical = all(_strip(r[0]["rows"]) == _strip(x["rows"]) for r in rounds for x in r)
    speedup = statistics.median(r[0]["wall_s"] / r[1]["wall_s"] for r in rounds)
    speedup_dask_defaults = statistics.median(r[0]["wall_s"] / r[2]["wall_s"] for r in rounds)

    print(
        f"\n## Monte Carlo S1 campaign: {args.runs} runs of {args.duration:g} s, "
        f"{args.controller}, "
        f"estimator {args.estimator}, FMU plant\n"
    )
    print(markdown_table([one, two, two_dask_defaults], CAMPAIGN_COLUMNS))
    print(
        f"\nspeed-up of 2 workers (median of {args.repeats} round(s)): {speedup:.2f}x "
        f"(goal >= 1.8x); with Dask's defaults: {speedup_dask_defaults:.2f}x; "
        f"rows identical: {identical}"
    )

    print(f"\n## One fast S1 run in this process (median of {args.repeats} round(s))\n")
    print(markdown_table(fast, FAST_COLUMNS))
    print(
        f"\nwith the log: {fast[1]['x_real_time']:.0f}x real time (goal >= 400x); the log "
        f"multiplies a run's wall time by {log_cost:.2f} (median of the rounds' ratios)"
    )
    return {
        "one": one,
        "two": two,
        "two_dask_defaults": two_dask_defaults,
        "fast": fast,
        "fast_rounds": fast_rounds,
        "log_cost": log_cost,
        "identical": identical,
        "speedup": speedup,
        "speedup_dask_defaults": speedup_dask_defaults,
    }


def _cert_row(path: str, res: Any) -> dict[str, Any]:
    return {
        "path": path,
        "points": res.points,
        "seconds": res.seconds,
        "mpps": res.points_per_s / 1e6,
        "result": {
            k: v
            for k, v in res.to_dict().items()
            if k not in ("seconds", "points_per_s", "workers")
        },
    }


def _cert_round(design: Any, grid: Grid) -> list[dict[str, Any]]:
    """One round: the multiprocessing path, then Dask with tankd's worker configuration, then
    with Dask's own (the sampling profiler on, freed memory returned to the kernel at once)."""
    rows = [_cert_row("multiprocessing, 2 processes", certify(design, grid, workers=2))]
    settings = ClusterSettings(workers=2, dashboard="")
    for tankd_config, name in ((True, "tankd's configuration"), (False, "Dask's defaults")):
        with open_client(settings, announce=False, tankd_config=tankd_config) as client:
            rows.append(_cert_row(f"Dask, 2 workers, {name}", certify(design, grid, client=client)))
    return rows


def _certificate_rows(args: argparse.Namespace) -> dict[str, Any]:
    """The certificate on 2 processes and on 2 Dask workers, side by side; printed as a table."""
    params = PlantParams()
    design = get_design(params, setpoint_from_spec("H1=0.10", params), AdpSettings())
    k = max(1, round((args.cert_points / 1000) ** 0.5))
    grid = Grid((0.0,) * 3, (params.hmax,) * 3, (k, k, 1000))  # the paper's rows of 1000 points
    rounds = [_cert_round(design, grid) for _ in range(args.repeats)]
    same = all(x["result"] == r[0]["result"] for r in rounds for x in r)
    cert = [_median_row([r[i] for r in rounds], "seconds") for i in range(3)]
    ratio = statistics.median(r[1]["mpps"] / r[0]["mpps"] for r in rounds)
    ratio_dask_defaults = statistics.median(r[2]["mpps"] / r[0]["mpps"] for r in rounds)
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
        f"\nDask / multiprocessing (median of {args.repeats} round(s)): {100 * ratio:.1f} % "
        f"(goal >= 95 %); with Dask's defaults: {100 * ratio_dask_defaults:.1f} %; "
        f"results identical: {same}"
    )
    return {
        "cert": cert,
        "ratio": ratio,
        "ratio_dask_defaults": ratio_dask_defaults,
        "same": same,
        "per_worker_pps": cert[1]["mpps"] * 1e6 / 2.0,
        "design": design,
    }


def _on_paper(args: argparse.Namespace, c: dict[str, Any], d: dict[str, Any]) -> dict[str, Any]:
    """The per-worker costs measured above, spread over :data:`PAPER_WORKERS` workers."""
    one, speedup, design = c["one"], c["speedup"], d["design"]
    scale = 250.0 / args.duration  # per 250 s S1 run
    # one worker's wall seconds per run, on this host as it is, and its CPU seconds (the
    # wall time on a core of its own)
    run_cost = one["wall_s"] / one["runs"] * scale
    run_cpu = one["run_cpu_s_mean"] * scale
    efficiency = speedup / 2.0
    campaign_s = PAPER_RUNS * run_cost / PAPER_WORKERS / efficiency
    campaign_cpu_s = PAPER_RUNS * run_cpu / PAPER_WORKERS
    per_worker_pps = d["per_worker_pps"]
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
    one, two, two_dask_defaults = c["one"], c["two"], c["two_dask_defaults"]
    if args.json:
        for r in (one, two, two_dask_defaults):
            r.pop("rows", None)
        args.json.write_text(
            json.dumps(
                {
                    "campaign": [one, two, two_dask_defaults],
                    "speedup": c["speedup"],
                    "speedup_dask_defaults": c["speedup_dask_defaults"],
                    "identical": c["identical"],
                    "fast_run": c["fast"],
                    "fast_run_rounds": c["fast_rounds"],
                    "log_cost": c["log_cost"],
                    "certificate": d["cert"],
                    "dask_over_mp": d["ratio"],
                    "dask_over_mp_dask_defaults": d["ratio_dask_defaults"],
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
