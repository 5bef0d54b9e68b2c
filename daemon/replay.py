"""``tankd replay``: read MCAP logs (finished or cut by a crash), compute metrics, plot, verify.

A finished log is read with mcap's seeking reader (summary and index). An unfinished one
(the process was killed, the disk filled up) has no summary: it is streamed record by
record up to the cut, the end of the last complete record, and replay says how many
records it recovered and at which byte offset the cut is. ``--recover`` writes a finished
copy of what was recovered.

``--verify`` rebuilds the controller from the configuration in the log's metadata, feeds
it the logged measurements with the logged set points, and reports the largest difference
between its commands and the logged ``u_cmd``: a deterministic controller (ADP) gives 0.

Exit codes: 0 done; 1 a verification failed or could not be done; 2 bad input (not an
MCAP file, an empty file, a log of another format version, bad options).
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
import struct
import sys
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from mcap.exceptions import McapError
from mcap.reader import FOOTER_SIZE, make_reader
from mcap.records import Channel, Chunk, Message, Metadata, Schema
from mcap.stream_reader import MAGIC_SIZE, StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

from daemon.config import ConfigError, load_section
from daemon.logschema import EVENT_TOPIC, METADATA_NAME, SCHEMA_VERSION, STEP_TOPIC, decode_metadata
from daemon.metrics import event_metrics, named_offset, run_metrics

__all__ = [
    "LogError",
    "Log",
    "read_log",
    "log_metrics",
    "verify_log",
    "recover_log",
    "write_csv",
    "plot_logs",
    "format_table",
    "add_arguments",
    "main",
]

_MAGIC = b"\x89MCAP0\r\n"
_RECORD_HEADER = struct.Struct("<BQ")


class LogError(ConfigError):
    """A file that replay cannot read as a tankd log (exit code 2); the message says why."""


@dataclass
class Log:
    """One log read back.

    Attributes:
        path: the file.
        metadata: the decoded ``tankd`` metadata (``config``, ``design_hash``, ``versions``, ...).
        steps: the ``/tank/step`` records in file order.
        events: the ``/tank/event`` records in file order.
        complete: whether the file was finished (has its summary).
        size: file size in bytes.
        cut_offset: for an unfinished file, the byte offset where the readable part ends.
        schemas, channels: the MCAP schema and channel records (for ``--recover``).
        messages: the raw messages (channel id, log time, publish time, sequence, data).
    """

    path: Path
    metadata: dict[str, Any]
    steps: list[dict[str, Any]]
    events: list[dict[str, Any]]
    complete: bool
    size: int
    cut_offset: int | None = None
    schemas: list[Schema] = field(default_factory=list)
    channels: list[Channel] = field(default_factory=list)
    messages: list[Message] = field(default_factory=list)
    raw_metadata: dict[str, str] = field(default_factory=dict)

    @property
    def records(self) -> int:
        """Messages read (steps and events)."""
        return len(self.steps) + len(self.events)

    def describe_cut(self) -> str:
        """One line on an unfinished log: what was recovered and where the cut is."""
        return (
            f"{self.path}: unfinished log (no summary): recovered {self.records} records "
            f"({len(self.steps)} steps, {len(self.events)} events) up to byte offset {self.cut_offset} "
            f"of {self.size} (the cut; {self.size - (self.cut_offset or 0)} bytes after it unreadable)"
        )


# ----------------------------------------------------------------------------- reading


def _scan_complete_records(data: bytes) -> Iterator[tuple[int, int]]:
    """``(offset, end)`` of each complete top-level record after the magic, in order."""
    pos = MAGIC_SIZE
    while pos + _RECORD_HEADER.size <= len(data):
        _, length = _RECORD_HEADER.unpack_from(data, pos)
        end = pos + _RECORD_HEADER.size + length
        if end > len(data):
            return
        yield pos, end
        pos = end


def _stream_records(data: bytes) -> tuple[list[Any], int]:
    """Every record of an unfinished file up to the cut, and the cut's byte offset.

    Each top-level record is parsed on its own, so a record that was only partly written
    (or whose chunk does not decompress) ends the readable part at its own offset.
    """
    out: list[Any] = []
    cut = MAGIC_SIZE
    for start, end in _scan_complete_records(data):
        try:
            record = next(
                StreamReader(io.BytesIO(data[start:end]), skip_magic=True, emit_chunks=True).records
            )
            records = breakup_chunk(record) if isinstance(record, Chunk) else [record]
        except (McapError, struct.error, ValueError, EOFError):
            break
        except Exception as exc:  # a chunk's decompressor names its own errors
            if type(exc).__module__.split(".")[0] not in ("zstandard", "lz4", "zstd"):
                raise
            break
        out.extend(records)
        cut = end
    return out, cut


def _check_header(path: Path, data_head: bytes, size: int) -> None:
    if size == 0:
        raise LogError(
            f"{path} is empty (0 bytes): not a tankd log; give an MCAP file written by tankd run"
        )
    if not data_head.startswith(_MAGIC):
        raise LogError(
            f"{path} is not an MCAP file (it does not start with the MCAP magic); give a tankd .mcap log"
        )


def _read_finished(fh: Any) -> list[Any] | None:
    """Metadata, schemas, channels and messages through the seeking reader; None without a footer."""
    fh.seek(0, io.SEEK_END)
    if fh.tell() < 2 * MAGIC_SIZE + FOOTER_SIZE:
        return None
    fh.seek(-MAGIC_SIZE, io.SEEK_END)
    if fh.read(MAGIC_SIZE) != _MAGIC:
        return None
    fh.seek(0)
    reader = make_reader(fh)
    try:
        summary = reader.get_summary()
    except (McapError, struct.error, ValueError, EOFError):
        return None
    records: list[Any] = list(reader.iter_metadata())
    if summary is not None:
        records += [*summary.schemas.values(), *summary.channels.values()]
        records += [m for _, _, m in reader.iter_messages(log_time_order=False)]
    else:  # finished without a summary: the reader scans the data section
        fh.seek(0)
        records += [
            r for r in StreamReader(fh).records if isinstance(r, (Schema, Channel, Message))
        ]
    return records


def read_log(path: str | Path) -> Log:
    """Read one tankd log, finished or unfinished.

    Raises :class:`LogError` for a missing, empty or non-MCAP file, a file without tankd
    metadata, or a log of another format version than :data:`~daemon.logschema.SCHEMA_VERSION`.
    """
    path = Path(path)
    try:
        size = path.stat().st_size
        with open(path, "rb") as fh:
            _check_header(path, fh.read(len(_MAGIC)), size)
            fh.seek(0)
            records = _read_finished(fh)
            log = Log(
                path=path, metadata={}, steps=[], events=[], complete=records is not None, size=size
            )
            if records is None:
                fh.seek(0)
                records, log.cut_offset = _stream_records(fh.read())
    except OSError as exc:
        raise LogError(f"cannot read {path}: {exc.strerror or exc}") from None
    raw: dict[str, str] = {}
    for rec in records:
        if isinstance(rec, Metadata):
            if rec.name == METADATA_NAME:
                raw = dict(rec.metadata)
        elif isinstance(rec, Schema):
            log.schemas.append(rec)
        elif isinstance(rec, Channel):
            log.channels.append(rec)
        elif isinstance(rec, Message):
            log.messages.append(rec)
    if not raw and not log.complete:
        raise LogError(
            f"{path} is cut before its '{METADATA_NAME}' metadata record ({size} bytes readable up to "
            f"offset {log.cut_offset}): nothing to recover"
        )
    if not raw:
        raise LogError(
            f"{path} has no '{METADATA_NAME}' metadata record: it is an MCAP file but not a tankd log"
        )
    log.raw_metadata = raw
    try:
        log.metadata = decode_metadata(raw)
    except ValueError as exc:
        raise LogError(f"{path}: {exc}") from None
    version = log.metadata.get("schema_version")
    if version != SCHEMA_VERSION:
        raise LogError(
            f"{path} is a log of format version {version!r}; this tankd reads version {SCHEMA_VERSION}. "
            f"Analyse it with the tankd version that wrote it ({log.metadata.get('versions', {}).get('tankd', '?')})"
        )
    topics = {c.id: c.topic for c in log.channels}
    sinks = {STEP_TOPIC: log.steps, EVENT_TOPIC: log.events}
    for i, m in enumerate(log.messages):
        sink = sinks.get(topics.get(m.channel_id, ""))
        if sink is not None:
            try:
                sink.append(json.loads(m.data))
            except ValueError as exc:
                raise LogError(
                    f"{path}: message {i} on {topics[m.channel_id]} is not valid JSON ({exc}): "
                    f"the file is damaged"
                ) from None
    return log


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


def log_metrics(log: Log) -> dict[str, Any]:
    """The metrics of one log (:func:`daemon.metrics.run_metrics` and :func:`~daemon.metrics.event_metrics`).

    ISE, IAE, ITAE and the step responses use the true levels when every step has them
    (``levels: "true"``), else the measured ones (``levels: "measured"``), as PLANT.md asks.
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
        out.update(
            {
                "steps": 0,
                "ise": math.nan,
                "iae": math.nan,
                "tv_u": 0.0,
                "final_offset_m": math.nan,
                "duration_s": 0.0,
                "lateness_us_p99": math.nan,
                "compute_us_p50": math.nan,
                "responses": [],
            }
        )
    k = a["k"]
    out["k_gaps"] = int(np.count_nonzero(np.diff(k) != 1)) if len(k) > 1 else 0
    out.update(event_metrics(log.events))
    out["controllers"] = sorted({r["controller"] for r in log.steps})
    out["design_hash"] = log.metadata.get("design_hash")
    return out


# ----------------------------------------------------------------------------- verify


def _rebuild_setpoints(log: Log, params: Any) -> tuple[dict[tuple[float, ...], Any], bool]:
    """The Equilibrium behind every logged set point, and whether each was rebuilt exactly.

    Candidates: the scenario schedule and fixed set point of the configuration, the set
    point specs of the events and an equilibrium through each tank's logged level; a
    candidate is exact when its levels (and the event's ``u_ref``, when logged) equal the
    logged ones bit for bit.
    """
    from daemon.model import (
        Equilibrium,
        equilibrium,
        equilibrium_from_levels,
        inflow,
        setpoint_from_spec,
    )
    from daemon.scenarios import get_scenario

    service = (log.metadata.get("config") or {}).get("service", {})
    specs = [ev.get("spec") for ev in log.events if ev.get("kind") == "setpoint"]
    specs.append(service.get("setpoint"))
    u_refs = {
        tuple(ev["h_ref"]): ev.get("u_ref")
        for ev in log.events
        if ev.get("kind") == "setpoint" and "h_ref" in ev
    }
    candidates: list[Any] = []
    if service.get("scenario"):
        try:
            candidates += [eq for _, eq in get_scenario(service["scenario"]).setpoints(params)]
        except ValueError:
            pass
    for spec in specs:
        if spec and spec != "schedule":
            try:
                candidates.append(setpoint_from_spec(spec, params))
            except ValueError:
                pass
    wanted = {tuple(r["h_ref"]) for r in log.steps}
    out: dict[tuple[float, ...], Any] = {}
    exact = True
    for h_ref in wanted:
        u_ref = u_refs.get(h_ref)
        local = list(candidates)
        for tank in (1, 2, 3):
            try:
                local.append(equilibrium(params, tank, h_ref[tank - 1]))
            except ValueError:
                pass
        match = next(
            (eq for eq in local if eq.h == h_ref and (u_ref is None or eq.u == u_ref)), None
        )
        if match is None:
            exact = False
            if u_ref is not None:
                match = Equilibrium(h=h_ref, u=u_ref, q=float(inflow(u_ref, params)))  # type: ignore[arg-type]
            else:
                match = equilibrium_from_levels(params, h_ref)
        out[h_ref] = match
    return out, exact


def _logged_redesigns(log: Log) -> dict[int, list[tuple[Any, Any]]]:
    """The re-designs the run swapped in, by cycle: ``k -> [(estimated model, target), ...]``."""
    from daemon.model import Equilibrium, PlantParams

    out: dict[int, list[tuple[Any, Any]]] = {}
    for ev in log.events:
        if ev.get("kind") == "redesign" and ev.get("phase") == "applied":
            target = Equilibrium(
                h=tuple(ev["h_target"]), u=ev["u_target"], q=ev["q_target"], tank=ev["tank"]
            )
            out.setdefault(int(ev["k"]), []).append(
                (PlantParams.from_mapping(ev["params"]), target)
            )
    return out


def verify_log(log: Log, tolerance: float = 1e-9) -> dict[str, Any]:
    """Re-run the logged controller(s) on the logged measurements; compare with the logged ``u_cmd``.

    Returns ``ok`` (largest difference within ``tolerance`` V), ``max_abs_diff_v``,
    ``steps_compared``, ``first_mismatch_k``, ``setpoints_exact`` and, when the design
    cannot be rebuilt, ``reason`` (``ok`` false).
    """
    from daemon.control.registry import make_controller
    from daemon.estimation.estimator import EstimatorSettings
    from daemon.estimation.offset_free import DesignMode, OffsetFreeController, with_estimator
    from daemon.model import PlantParams

    result: dict[str, Any] = {
        "ok": False,
        "max_abs_diff_v": None,
        "steps_compared": 0,
        "first_mismatch_k": None,
    }
    config = log.metadata.get("config") or {}
    if "controller" not in config or "plant" not in config:
        result["reason"] = (
            "the log's metadata has no [controller] or [plant] configuration to rebuild the controller from"
        )
        return result
    t0 = time.perf_counter()
    try:
        params = PlantParams.from_mapping(config["plant"])
        names = sorted({r["controller"] for r in log.steps if r.get("u_cmd") is not None})
        est = load_section(
            EstimatorSettings, config.get("estimator", {"kind": "none"}), "estimator"
        )
        loop_t = config.get("loop", {})
        period, h_limit = float(loop_t.get("period", 0.01)), float(loop_t.get("high_limit", 0.34))
        controllers = {
            name: with_estimator(
                make_controller(name, config["controller"], params),
                est,
                params,
                period,
                h_limit,
                DesignMode.SCRIPTED,
            )
            for name in names
        }
        redesigns = _logged_redesigns(log)
        refs, exact = _rebuild_setpoints(log, params)
        for ctrl in controllers.values():
            for ref in refs.values():
                ctrl.prepare(ref)
            ctrl.reset()
    except Exception as exc:  # any failure to rebuild is the answer, with its reason
        result["reason"] = (
            f"the design cannot be rebuilt from the log's configuration: {type(exc).__name__}: {exc}"
        )
        return result
    for ev in log.events:
        logged_key = ev.get("design_key") if ev.get("kind") == "setpoint" else None
        ref = refs.get(tuple(ev.get("h_ref") or ()))
        if not logged_key or ref is None:
            continue
        for name, ctrl in controllers.items():
            rebuilt = ctrl.design_key(ref)
            if rebuilt is not None and rebuilt != logged_key:
                result["reason"] = (
                    f"the design of {name} for set point {ref.describe()} differs from the logged run's "
                    f"(log {logged_key[:16]}, rebuilt {rebuilt[:16]}): the design code or its settings changed "
                    "since the run, so its commands cannot be reproduced"
                )
                return result
    result["setpoints_exact"] = exact
    worst = 0.0
    current: str | None = None
    for r in log.steps:
        ctrl = controllers.get(r["controller"])
        if ctrl is None:
            continue
        if r["controller"] != current and current is not None:
            ctrl.reset()
        current = r["controller"]
        for p_est, target in redesigns.get(r["k"], ()):
            assert isinstance(ctrl, OffsetFreeController)
            ctrl.install(p_est, target)
        if r.get("u_cmd") is None:
            ctrl.applied(r.get("u"))
            continue
        cmd = ctrl.update(np.asarray(r["h"], dtype=float), refs[tuple(r["h_ref"])])
        ctrl.applied(r.get("u"))
        diff = abs(float(cmd.u) - float(r["u_cmd"]))
        if not math.isfinite(diff):
            diff = math.inf
        if diff > tolerance and result["first_mismatch_k"] is None:
            result["first_mismatch_k"] = r["k"]
        worst = max(worst, diff)
        result["steps_compared"] += 1
    result["max_abs_diff_v"] = worst
    result["ok"] = result["steps_compared"] > 0 and worst <= tolerance
    result["seconds"] = time.perf_counter() - t0
    if result["steps_compared"] == 0:
        result["reason"] = "no step of the log has a controller command to compare"
    return result


# ----------------------------------------------------------------------------- recover, csv


def recover_log(log: Log, out: Path) -> Path:
    """Write a finished copy (summary, index) of ``log``'s readable records to ``out``."""
    try:
        fh = open(out, "xb")
    except FileExistsError:
        raise LogError(f"--recover {out}: the file exists; give a new file name") from None
    except OSError as exc:
        raise LogError(f"--recover {out}: {exc.strerror or exc}") from None
    with fh:
        w = Writer(fh, compression=CompressionType.ZSTD)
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
    ax_h, ax_u, ax_v, ax_l = axes
    ax_u.sharex(ax_h)
    ax_v.sharex(ax_h)
    styles = ["-", "--", ":", "-."]
    for i, log in enumerate(logs):
        a = step_arrays(log)
        ls = styles[i % len(styles)]
        tag = f" ({log.path.stem})" if len(logs) > 1 else ""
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
    try:
        fig.savefig(path, dpi=110)
    except OSError as exc:
        raise LogError(f"--plot {path}: {exc.strerror or exc}") from None
    finally:
        plt.close(fig)
    return path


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

        def resp(r: Mapping[str, Any], what: str) -> str:
            rs = r.get("responses", [])
            return _cell(rs[i][what]) if i < len(rs) else ""

        rows.append([f"set point {i + 1} at t (s)", *(resp(r, "t") for r in results)])
        rows.append(["  settling time (s)", *(resp(r, "settling_time_s") for r in results)])
        rows.append(["  overshoot (%)", *(resp(r, "overshoot_pct") for r in results)])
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
    for log in logs:
        if not log.complete:
            print(log.describe_cut(), file=sys.stderr)
    results = [log_metrics(log) for log in logs]
    code = 0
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
