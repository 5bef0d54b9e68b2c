"""``tankd campaign``: the command on top of the campaign (:mod:`daemon.tools.campaign`), its runs
on a Dask cluster (:mod:`daemon.tools.campaign_runs`) and its outputs
(:mod:`daemon.tools.campaign_report`).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from daemon.cluster import Progress, open_client, resolve
from daemon.tools.campaign import CampaignError, load_campaign
from daemon.tools.campaign_report import format_table, summarise, write_csv, write_plot
from daemon.tools.campaign_runs import run_on_cluster

__all__ = ["add_arguments", "main"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``tankd campaign``."""
    parser.add_argument(
        "file", type=Path, metavar="FILE.toml", help="campaign file: [campaign] plus daemon tables"
    )
    where = parser.add_mutually_exclusive_group()
    where.add_argument(
        "--scheduler", metavar="ADDR", help="address of a running Dask scheduler (tcp://host:8786)"
    )
    where.add_argument(
        "--workers",
        type=int,
        metavar="K",
        help="worker processes of a local cluster (default: one per core)",
    )
    parser.add_argument(
        "--json", type=Path, metavar="OUT", help="write {runs: [...], summary: {...}} here"
    )
    parser.add_argument("--csv", type=Path, metavar="OUT", help="write one line per run here")
    parser.add_argument(
        "--plot", type=Path, metavar="OUT.png", help="histograms and offset vs parameter error"
    )
    parser.add_argument(
        "--logs", type=Path, metavar="DIR", help="an MCAP log per run in DIR/run-NNNNN/"
    )


def main(args: argparse.Namespace) -> int:
    """``tankd campaign``: 0 when every run was carried out (a run's own faults are results), 1
    otherwise.
    """
    campaign = load_campaign(args.file)
    cluster = resolve(campaign.cluster, args.scheduler, args.workers)
    n = len(campaign.runs())
    print(f"tankd campaign: {n} runs ({campaign.settings.plant.value} plant)", file=sys.stderr)
    t0 = time.perf_counter()
    try:
        with open_client(cluster) as client:
            rows = run_on_cluster(client, campaign, args.logs, Progress(n, "runs"))
    except CampaignError as exc:
        print(f"tankd campaign: error: {exc}", file=sys.stderr)
        return 1
    wall = time.perf_counter() - t0
    summary = summarise(rows)
    print(format_table(summary))
    plant_s = sum(r["plant_s"] for r in rows)
    print(
        f"{len(rows)} runs, {plant_s:.0f} plant seconds in {wall:.1f} s ({plant_s / wall:.1f}x "
        "real time)"
    )
    if args.json:
        args.json.write_text(json.dumps({"runs": rows, "summary": summary}, indent=1))
    if args.csv:
        write_csv(rows, args.csv)
    if args.plot:
        write_plot(rows, campaign, args.plot)
    return 0
