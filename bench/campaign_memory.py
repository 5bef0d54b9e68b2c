"""Memory of a campaign's runs against their number: made one at a time, or held in a list.

For each size, a campaign file of that many Monte Carlo draws (two perturbed parameters, one
scenario, one controller) is loaded, and tracemalloc's peak is taken while every run (its
drawn plant) is made and dropped, as ``tankd campaign`` does, and, side by side, while
every run is made and kept in a list, as the campaign held them before. The lazy peak stays
the same whatever the size; the list's grows with it.

    python bench/campaign_memory.py                       # 1 000, 10 000 and 100 000 draws
    python bench/campaign_memory.py --sizes 1000,5000 --json campaign_memory.json

Goal: the lazy peak of 100 000 draws within 16 kB of that of 1 000.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
import tracemalloc
from collections.abc import Callable
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common import markdown_table

from daemon.tools.campaign import Campaign, load_campaign

CAMPAIGN = """
[campaign]
runs = {runs}
seed = 7
controllers = ["ADP-2"]
estimators = ["none"]
[campaign.perturb]
kq = {{ rel_std = 0.03 }}
C = {{ rel_std = 0.05 }}
"""


def peak(work: Callable[[], Any]) -> tuple[int, float]:
    """tracemalloc's peak (bytes) while ``work`` runs, and its wall time (s)."""
    tracemalloc.start()
    t0 = time.perf_counter()
    try:
        work()
        return tracemalloc.get_traced_memory()[1], time.perf_counter() - t0
    finally:
        tracemalloc.stop()


def measure(campaign: Campaign) -> dict[str, Any]:
    """The lazy and the list peaks of one campaign's runs."""
    n = len(campaign.runs())
    lazy, lazy_s = peak(lambda: sum(1 for _ in campaign.runs()))
    held, held_s = peak(lambda: len(list(campaign.runs())))
    return {
        "runs": n,
        "lazy_peak_kb": lazy / 1024,
        "list_peak_kb": held / 1024,
        "ratio": held / lazy,
        "lazy_s": lazy_s,
        "list_s": held_s,
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", default="1000,10000,100000", help="draws, comma-separated")
    parser.add_argument("--json", type=Path, help="write the rows here")
    args = parser.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for size in (int(s) for s in args.sizes.split(",")):
            path = Path(tmp) / f"c{size}.toml"
            path.write_text(CAMPAIGN.format(runs=size))
            rows.append(measure(load_campaign(path)))
    cols = [
        ("runs", "runs", "d"),
        ("lazy_peak_kb", "made one at a time: peak (kB)", ".1f"),
        ("list_peak_kb", "held in a list: peak (kB)", ".1f"),
        ("ratio", "list / one at a time", ".1f"),
        ("lazy_s", "one at a time (s)", ".2f"),
    ]
    print(markdown_table(rows, cols))
    growth = (rows[-1]["lazy_peak_kb"] - rows[0]["lazy_peak_kb"]) * 1024
    print(f"\nlazy peak growth from {rows[0]['runs']} to {rows[-1]['runs']} runs: {growth:.0f} B")
    if args.json:
        args.json.write_text(json.dumps({"rows": rows, "lazy_growth_bytes": growth}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
