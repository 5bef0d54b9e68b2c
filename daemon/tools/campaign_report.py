"""The outputs of ``tankd campaign``: per-controller statistics, the table, CSV and plot.

Pure functions of the result rows (:func:`daemon.tools.campaign_runs.execute`'s dicts), so that a
campaign's numbers can be summarised again from its CSV without running anything.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from daemon.tools.campaign import Campaign

__all__ = ["METRICS", "summarise", "write_csv", "write_plot", "format_table"]

#: the per-run metrics that the summary, the CSV and the plot cover
METRICS = (
    "ise",
    "iae",
    "tv_u",
    "input_changes",
    "max_level_m",
    "offset_m",
    "interlocks",
    "overruns",
)


def _stats(values: Sequence[float]) -> dict[str, float]:
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    if len(v) == 0:
        return {"mean": math.nan, "p5": math.nan, "p50": math.nan, "p95": math.nan}
    p5, p50, p95 = np.percentile(v, [5, 50, 95])
    return {"mean": float(np.mean(v)), "p5": float(p5), "p50": float(p50), "p95": float(p95)}


def _group(rows: Sequence[Mapping[str, Any]]) -> dict[str, list[Mapping[str, Any]]]:
    """Rows per controller, or per controller and estimator (``ADP-2/ekf``) when the estimators
    differ.
    """
    several = len({r["estimator"] for r in rows}) > 1
    out: dict[str, list[Mapping[str, Any]]] = {}
    for r in rows:
        out.setdefault(
            f"{r['controller']}/{r['estimator']}" if several else r["controller"], []
        ).append(r)
    return out


def summarise(rows: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Per controller (and estimator): the statistics of each of :data:`METRICS` and the worst run
    (largest ISE).
    """
    out: dict[str, Any] = {}
    for name, mine in _group(rows).items():
        entry: dict[str, Any] = {
            "runs": len(mine),
            "failed_runs": [r["index"] for r in mine if r["exit_code"] != 0],
        }
        for key in METRICS:
            entry[key] = _stats([r[key] for r in mine])
        finite = [r for r in mine if math.isfinite(r["ise"])]
        worst = max(finite, key=lambda r: (r["ise"], -r["index"])) if finite else mine[0]
        entry["worst"] = {
            "index": worst["index"],
            "scenario": worst["scenario"],
            "case": worst["case"],
            "ise": worst["ise"],
            "offset_m": worst["offset_m"],
            "params": worst["params"],
        }
        out[name] = entry
    return out


def _flat_params(params: Mapping[str, Any]) -> dict[str, float]:
    out = {}
    for name, v in params.items():
        if isinstance(v, list):
            out.update({f"{name}{i + 1}": x for i, x in enumerate(v)})
        else:
            out[name] = v
    return out


_CSV_KEYS = (
    "index",
    "scenario",
    "controller",
    "estimator",
    "case",
    "draw",
    "seed",
    "fault",
    "ise",
    "iae",
    "tv_u",
    "input_changes",
    "max_level_m",
    "final_offset_m",
    "mean_offset_m",
    "ripple_m",
    "offset_m",
    "interlocks",
    "faults",
    "overruns",
    "exit_code",
    "plant_s",
    "wall_s",
    "cpu_s",
)


def write_csv(rows: Sequence[Mapping[str, Any]], path: Path) -> None:
    """One line per run: its description, metrics and every drawn parameter (C1, C2, C3, ...)."""
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        pnames = list(_flat_params(rows[0]["params"])) if rows else []
        w.writerow([*_CSV_KEYS, *pnames])
        for r in rows:
            w.writerow([*(r[k] for k in _CSV_KEYS), *_flat_params(r["params"]).values()])


def write_plot(rows: Sequence[Mapping[str, Any]], campaign: Campaign, path: Path) -> None:
    """Histograms of ISE and offset per controller, and the offset against each drawn parameter's
    error.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    nominal = _flat_params(campaign.nominal.to_dict())
    drawn = [
        k
        for k in nominal
        if any(k == f or (k[:-1] == f and k[-1] in "123") for f in campaign.perturb)
    ]
    ncols = 2 + len(drawn)
    fig, axes = plt.subplots(1, ncols, figsize=(4.0 * ncols, 3.6), squeeze=False)
    tank = campaign.settings.offset_tank
    for name, mine in _group(rows).items():
        axes[0][0].hist([r["ise"] for r in mine], bins=20, alpha=0.6, label=name)
        axes[0][1].hist([1e3 * r["offset_m"] for r in mine], bins=20, alpha=0.6, label=name)
        for ax, key in zip(axes[0][2:], drawn):
            err = [
                100.0 * (_flat_params(r["params"])[key] / nominal[key] - 1.0)
                if nominal[key]
                else _flat_params(r["params"])[key]
                for r in mine
            ]
            ax.scatter(err, [1e3 * r["offset_m"] for r in mine], s=10, alpha=0.7, label=name)
    axes[0][0].set(title="ISE", xlabel="ISE (m² steps)", ylabel="runs")
    axes[0][1].set(title=f"offset of tank {tank}", xlabel="offset (mm)", ylabel="runs")
    for ax, key in zip(axes[0][2:], drawn):
        ax.set(
            title=f"offset vs {key}",
            xlabel=f"{key} error (% of nominal)",
            ylabel=f"offset H{tank} (mm)",
        )
        ax.axhline(0.0, color="0.6", lw=0.8)
    axes[0][0].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def format_table(summary: Mapping[str, Any]) -> str:
    lines = [
        f"{'controller':<10} {'runs':>5} {'ISE p50':>10} {'ISE p95':>10} {'offset p5':>10} "
        f"{'offset p95':>10} "
        f"{'interlocks':>10}  worst run"
    ]
    for name, e in summary.items():
        w = e["worst"]
        lines.append(
            f"{name:<10} {e['runs']:>5} {e['ise']['p50']:>10.4g} {e['ise']['p95']:>10.4g} "
            f"{e['offset_m']['p5']:>10.3g} {e['offset_m']['p95']:>10.3g} "
            f"{e['interlocks']['mean']:>10.3g}  "
            f"#{w['index']} ({w['scenario']}, {w['case']}) ISE {w['ise']:.4g}"
        )
    return "\n".join(lines)
