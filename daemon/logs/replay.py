"""``tankd replay``: read MCAP logs (finished or cut by a crash), compute metrics, plot, verify.

Reading (:mod:`daemon.logs.read`): a finished log through its summary and index, an
unfinished one record by record up to the cut; replay says how many records it recovered
and at which byte offset the cut is. ``--recover`` writes a finished copy of what was
recovered.

``--verify`` (:mod:`daemon.logs.verify`) rebuilds the controller from the configuration in the
log's metadata, feeds it the logged measurements with the logged set points, and reports
the largest difference between its commands and the logged ``u_cmd``: a deterministic
controller (ADP) gives 0.

Exit codes: 0 done; 1 a verification failed or could not be done; 2 bad input (not an
MCAP file, an empty file, a log of another format version, bad options).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from daemon.logs.figures import save_figure
from daemon.logs.mcapwrite import McapWriter
from daemon.logs.read import Log, LogError, read_log
from daemon.logs.schema import METADATA_NAME
from daemon.logs.verify import verify_log
from daemon.metrics import event_metrics, named_offset, run_metrics

#: the log reading and verification live in daemon.logs.read and daemon.logs.verify; replay's own
#: part is the metrics, the copies (CSV, --recover), the figure, the table and the CLI
__all__ = ["log_metrics", "step_arrays", "recover_log", "write_csv", "plot_logs", "format_table"]
__all__ += ["add_arguments", "main"]

# ----------------------------------------------------------------------------- metrics


def _num(v: Any) -> float:
    return float("nan") if v is None else float(v)


def _triples(rows: Sequence[Any]) -> np.ndarray:
    return np.array(
        [[_num(x) for x in r] if r is not None else [math.nan] * 3 for r in rows], dtype=float
    ).reshape(-1, 3)


def step_arrays(log: Log) -> dict[str, np.ndarray]:
    """The step records as arrays (NaN for null or absent): k, t, h, h_true, h_ref, u, u_cmd and
    the times compute_us, read_us, write_us, lateness_us."""
    s = log.steps
    return {
        "k": np.array([r["k"] for r in s], dtype=np.int64),
        "t": np.array([r["t"] for r in s], dtype=float),
        "h": _triples([r["h"] for r in s]),
        "h_true": _triples([r.get("h_true") for r in s]),
        "h_ref": _triples([r["h_ref"] for r in s]),
        "u": np.array([_num(r["u"]) for r in s], dtype=float),
        "u_cmd": np.array([_num(r["u_cmd"]) for r in s], dtype=float),
        "compute_us": np.array([_num(r["compute_us"]) for r in s], dtype=float),
        "read_us": np.array([_num(r.get("read_us")) for r in s], dtype=float),
        "write_us": np.array([_num(r.get("write_us")) for r in s], dtype=float),
        "lateness_us": np.array([_num(r["lateness_us"]) for r in s], dtype=float),
    }


#: the metrics of a log without steps
_NO_STEPS: dict[str, Any] = {
    "steps": 0,
    "ise": math.nan,
    "iae": math.nan,
    "tv_u": 0.0,
    "final_offset_m": math.nan,
    "duration_s": 0.0,
    "lateness_us_p99": math.nan,
    "compute_us_p50": math.nan,
}


def log_metrics(log: Log) -> dict[str, Any]:
    """The metrics of one log (:func:`daemon.metrics.run_metrics` and
    :func:`~daemon.metrics.event_metrics`).

    ISE, IAE, ITAE and the step responses use the true levels when every step has them
    (``levels: "true"``), else the measured ones (``levels: "measured"``), as docs/plant.md asks.
    """
    out: dict[str, Any] = {"log": str(log.path), "complete": log.complete}
    if not log.complete:
        out["cut_offset"] = log.cut_offset
        out["recovered_records"] = log.records
    a = step_arrays(log)
    has_true = len(log.steps) > 0 and all(r.get("h_true") is not None for r in log.steps)
    out["levels"] = "true" if has_true else "measured"
    ts = (log.metadata.get("config") or {}).get("loop", {}).get("period")
    if len(log.steps):
        out.update(
            run_metrics(
                a["t"],
                a["h_true"] if has_true else a["h"],
                a["h_ref"],
                a["u"],
                a["u_cmd"],
                a["compute_us"],
                a["lateness_us"],
                ts=ts,
                read_us=a["read_us"],
                write_us=a["write_us"],
            )
        )
        tanks = [
            ev.get("tank", 0)
            for ev in log.events
            if ev.get("kind") == "start"
            or (ev.get("kind") == "setpoint" and ev.get("phase") == "applied")
        ]
        out["named_tank"] = tanks[-1] if tanks else 0
        out["named_offset_m"] = named_offset(
            a["t"], a["h_true"] if has_true else a["h"], a["h_ref"], out["named_tank"]
        )
    else:
        out.update({**_NO_STEPS, "responses": []})
    k = a["k"]
    out["k_gaps"] = int(np.count_nonzero(np.diff(k) != 1)) if len(k) > 1 else 0
    out.update(event_metrics(log.events))
    out["controllers"] = sorted({r["controller"] for r in log.steps})
    out["design_hash"] = log.metadata.get("design_hash")
    return out


# ----------------------------------------------------------------------------- recover, csv


def recover_log(log: Log, out: Path) -> Path:
    """Write a finished copy (summary, index) of ``log``'s readable records to ``out``."""
    try:
        fh = open(out, "xb")  # noqa: SIM115  # closed by the with below; open's errors named apart
    except FileExistsError:
        raise LogError(f"--recover {out}: the file exists; give a new file name") from None
    except OSError as exc:
        raise LogError(f"--recover {out}: {exc.strerror or exc}") from None
    with fh:
        w = McapWriter(fh, compression="zstd")
        w.start(profile="", library="tankd replay --recover")
        w.add_metadata(METADATA_NAME, log.raw_metadata)
        w.add_metadata(
            "tankd.recovery",
            {
                "source": log.path.name,
                "cut_offset": str(log.cut_offset),
                "source_size": str(log.size),
                "records": str(log.records),
            },
        )
        schema_ids = {s.id: w.register_schema(s.name, s.encoding, s.data) for s in log.schemas}
        channel_ids = {
            c.id: w.register_channel(
                c.topic, c.message_encoding, schema_ids.get(c.schema_id, 0), dict(c.metadata)
            )
            for c in log.channels
        }
        for m in log.messages:
            w.add_message(
                channel_ids[m.channel_id],
                log_time=m.log_time,
                data=m.data,
                publish_time=m.publish_time,
                sequence=m.sequence,
            )
        w.finish()
    return out


#: the scalar step fields of a CSV row (``read_us`` and ``write_us`` empty in older logs)
_FLAT_FIELDS = (
    "u",
    "u_cmd",
    "controller",
    "compute_us",
    "read_us",
    "write_us",
    "lateness_us",
    "interlock",
    "status",
)


def _flat(rec: Mapping[str, Any]) -> dict[str, Any]:
    row: dict[str, Any] = {"k": rec["k"], "t": rec["t"]}
    for name in ("h", "h_true", "h_ref"):
        vals = rec.get(name) or [None] * 3
        for i, v in enumerate(vals, 1):
            row[f"{name}{i}"] = v
    for name in _FLAT_FIELDS:
        row[name] = rec.get(name)
    for key, v in (rec.get("diag") or {}).items():
        row[f"diag.{key}"] = json.dumps(v) if isinstance(v, (list, dict)) else v
    return row


def write_csv(logs: Sequence[Log], path: Path) -> int:
    """The step records as a flat CSV table (one column per level and per diagnostic; a
    ``log`` column when there are several logs). Returns the number of rows."""
    rows = []
    for log in logs:
        for rec in log.steps:
            row = _flat(rec)
            if len(logs) > 1:
                row = {"log": log.path.name, **row}
            rows.append(row)
    columns: dict[str, None] = {}
    for row in rows:
        columns.update(dict.fromkeys(row))
    try:
        with open(path, "w", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=list(columns), restval="")
            writer.writeheader()
            writer.writerows(rows)
    except OSError as exc:
        raise LogError(f"--csv {path}: {exc.strerror or exc}") from None
    return len(rows)


# ----------------------------------------------------------------------------- plot


def plot_logs(logs: Sequence[Log], path: Path) -> Path:
    """One figure in the style of the paper's figures 2-4: levels with set points, the
    control signal, the value function along the trajectory (the controllers' ``cost``
    diagnostic) and a lateness histogram; several logs are overlaid."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise LogError(
            "--plot needs matplotlib: install it with pip install 'tankd[plot]'"
        ) from None
    fig, axes = plt.subplots(4, 1, figsize=(9, 11), constrained_layout=True)
    axes[1].sharex(axes[0])
    axes[2].sharex(axes[0])
    for i, log in enumerate(logs):
        _plot_log(
            axes, log, ["-", "--", ":", "-."][i % 4], f" ({log.path.stem})" if len(logs) > 1 else ""
        )
    _label_axes(axes)
    return save_figure(fig, path, LogError)


def _plot_log(axes: Any, log: Log, ls: str, tag: str) -> None:
    """One log's curves: levels and set points, u, the value function, lateness."""
    ax_h, ax_u, ax_v, ax_l = axes
    a = step_arrays(log)
    levels = a["h_true"] if np.all(np.isfinite(a["h_true"])) and len(a["t"]) else a["h"]
    for j in range(3):
        (line,) = ax_h.plot(a["t"], levels[:, j], ls, lw=1.2, label=f"H{j + 1}{tag}")
        ax_h.plot(a["t"], a["h_ref"][:, j], ":", lw=0.9, color=line.get_color())
    ax_u.plot(a["t"], a["u"], ls, lw=1.0, label=f"u applied{tag}")
    ax_u.plot(a["t"], a["u_cmd"], ls, lw=0.6, alpha=0.6, label=f"u_cmd{tag}")
    cost = np.array([_num((r.get("diag") or {}).get("cost")) for r in log.steps], dtype=float)
    if np.any(np.isfinite(cost)):
        ax_v.plot(a["t"], cost, ls, lw=1.0, label=f"V(x){tag}")
    lat = a["lateness_us"][np.isfinite(a["lateness_us"])]
    if len(lat):
        ax_l.hist(lat, bins=60, histtype="step", label=f"{log.path.stem}", log=True)


def _label_axes(axes: Any) -> None:
    ax_h, ax_u, ax_v, ax_l = axes
    ax_h.set(ylabel="level (m)", title="levels (solid) and set points (dotted)")
    ax_u.set(ylabel="pump (V)", title="control signal")
    ax_v.set(ylabel="cost", xlabel="t (s)", title="value function along the trajectory")
    if not ax_v.lines:
        ax_v.text(
            0.5,
            0.5,
            "no 'cost' in the controller diagnostics",
            ha="center",
            va="center",
            transform=ax_v.transAxes,
        )
    ax_l.set(xlabel="lateness (µs)", ylabel="cycles", title="wake-up lateness")
    for ax in axes:
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7, ncol=3)
        ax.grid(alpha=0.3)


# ----------------------------------------------------------------------------- table


def _cell(v: Any, digits: int = 4) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "-"
        return (
            f"{v:.{digits}g}"
            if abs(v) < 1e-3 or abs(v) >= 1e5
            else f"{v:.{digits}f}".rstrip("0").rstrip(".")
        )
    if isinstance(v, dict):
        return ", ".join(f"{k} {n}" for k, n in v.items()) or "none"
    if isinstance(v, list):
        return ", ".join(map(str, v)) or "-"
    return str(v)


_ROWS = [
    ("complete", "finished file"),
    ("cut_offset", "cut at byte"),
    ("recovered_records", "records recovered"),
    ("controllers", "controller"),
    ("steps", "steps"),
    ("duration_s", "duration (s)"),
    ("levels", "levels used"),
    ("ise", "ISE (m^2)"),
    ("iae", "IAE (m)"),
    ("itae", "ITAE (m s)"),
    ("final_offset_m", "final offset (m)"),
    ("named_tank", "named tank (0: all)"),
    ("named_offset_m", "named tank offset, last 100 s (m)"),
    ("max_level_m", "highest level (m)"),
    ("tv_u", "TV(u) (V)"),
    ("input_changes", "input changes"),
    ("clamped_steps", "clamped steps"),
    ("compute_us_p50", "compute p50 (us)"),
    ("compute_us_p99", "compute p99 (us)"),
    ("compute_us_max", "compute max (us)"),
    ("read_us_p50", "driver read p50 (us)"),
    ("read_us_p99", "driver read p99 (us)"),
    ("read_us_max", "driver read max (us)"),
    ("write_us_p50", "driver write p50 (us)"),
    ("write_us_p99", "driver write p99 (us)"),
    ("write_us_max", "driver write max (us)"),
    ("lateness_us_p50", "lateness p50 (us)"),
    ("lateness_us_p99", "lateness p99 (us)"),
    ("lateness_us_max", "lateness max (us)"),
    ("overruns", "overruns"),
    ("dropped_records", "dropped records"),
    ("k_gaps", "gaps in k"),
    ("interlocks", "interlocks"),
    ("faults", "faults"),
]


def format_table(results: Sequence[Mapping[str, Any]]) -> str:
    """Metrics for people: one row per metric, one column per log, side by side."""
    header = ["", *(Path(r["log"]).name for r in results)]
    rows = [header]
    for key, label in _ROWS:
        if any(key in r for r in results):
            rows.append([label, *(_cell(r.get(key)) for r in results)])
    n_resp = max((len(r.get("responses", [])) for r in results), default=0)
    for i in range(n_resp):
        for label, what in (
            (f"set point {i + 1} at t (s)", "t"),
            ("  settling time (s)", "settling_time_s"),
            ("  overshoot (%)", "overshoot_pct"),
        ):
            rows.append([label, *(_response_cell(r, i, what) for r in results)])
    for r in results:
        if "verify" in r:
            rows.append(["verify", *(_verify_cell(x.get("verify")) for x in results)])
            break
    widths = [max(len(row[c]) for row in rows) for c in range(len(header))]
    lines = [
        "  ".join(
            cell.ljust(w) if c == 0 else cell.rjust(w)
            for c, (cell, w) in enumerate(zip(row, widths))
        )
        for row in rows
    ]
    lines.insert(1, "-" * len(lines[0]))
    return "\n".join(lines)


def _response_cell(r: Mapping[str, Any], i: int, what: str) -> str:
    """Field ``what`` of the ``i``-th set point response of one log ("" when it has fewer)."""
    rs = r.get("responses", [])
    return _cell(rs[i][what]) if i < len(rs) else ""


def _verify_cell(v: Mapping[str, Any] | None) -> str:
    if not v:
        return "-"
    if not v["steps_compared"]:
        return "not possible"
    return f"{'ok' if v['ok'] else 'FAILED'} (max |du| {_cell(v['max_abs_diff_v'])} V)"


# ----------------------------------------------------------------------------- CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``tankd replay``."""
    parser.add_argument("logs", nargs="+", type=Path, metavar="LOG.mcap", help="tankd MCAP log(s)")
    parser.add_argument(
        "--json", action="store_true", help="print JSON (one object per log, a list for several)"
    )
    parser.add_argument(
        "--plot", type=Path, metavar="FILE.png", help="save a figure (needs matplotlib)"
    )
    parser.add_argument(
        "--csv", type=Path, metavar="FILE", help="write the step records as a flat CSV table"
    )
    parser.add_argument(
        "--verify",
        action="store_true",
        help="re-run the logged controller on the logged measurements and compare the commands",
    )
    parser.add_argument(
        "--tolerance",
        type=float,
        default=1e-9,
        metavar="V",
        help="largest command difference --verify accepts (V), default 1e-9",
    )
    parser.add_argument(
        "--recover",
        type=Path,
        metavar="OUT.mcap",
        help="write a finished copy of an unfinished log",
    )


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    return obj


def main(args: argparse.Namespace) -> int:
    """Run ``tankd replay``; returns the exit code (1 when a verification fails)."""
    if args.recover is not None and len(args.logs) != 1:
        raise LogError(f"--recover takes exactly one log, got {len(args.logs)}")
    if not (args.tolerance >= 0):
        raise LogError(
            f"--tolerance {args.tolerance} is not allowed: give a difference in volts >= 0"
        )
    logs = [read_log(p) for p in args.logs]
    code = 0
    for log in logs:
        if not log.complete:
            print(log.describe_cut(), file=sys.stderr)
        if log.damaged:  # records lost inside the file: an error, whatever else is asked
            print(log.describe_damage(), file=sys.stderr)
            code = 1
    results = [log_metrics(log) for log in logs]
    for log, res in zip(logs, results):
        if log.damaged:
            res["damage"] = log.damage
    if args.verify:
        for log, res in zip(logs, results):
            res["verify"] = verify_log(log, args.tolerance)
            if not res["verify"]["ok"]:
                code = 1
                print(
                    f"{log.path}: verify: {res['verify'].get('reason') or 'commands differ'}"
                    f" (largest difference {res['verify']['max_abs_diff_v']} V, first at k="
                    f"{res['verify']['first_mismatch_k']})",
                    file=sys.stderr,
                )
    if args.recover is not None:
        out = recover_log(logs[0], args.recover)
        print(f"wrote a finished copy of {logs[0].records} records to {out}", file=sys.stderr)
    if args.csv is not None:
        n = write_csv(logs, args.csv)
        print(f"wrote {n} step rows to {args.csv}", file=sys.stderr)
    if args.plot is not None:
        print(f"wrote the figure {plot_logs(logs, args.plot)}", file=sys.stderr)
    if args.json:
        doc = _jsonable(results[0] if len(results) == 1 else results)
        print(json.dumps(doc, indent=2))
    else:
        print(format_table(results))
    return code
