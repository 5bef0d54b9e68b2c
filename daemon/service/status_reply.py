"""What the service tells of the run: the status reply, the status line and the end-of-run
summary, all built from the snapshot the loop publishes (never from the loop's own state)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from pathlib import Path

    from daemon.logs.recorder import Recorder
    from daemon.rt.result import RunResult
    from daemon.rt.state import LoopSnapshot
    from daemon.service.loop_view import LoopView

__all__ = ["setpoint_line", "status_reply", "status_text", "summary"]


def status_reply(loop: LoopView, recorder: Recorder, fast: bool) -> dict[str, Any]:
    """The status reply, from the loop's last published snapshot and the recorder's counters."""
    snap = loop.snapshot
    rec = recorder
    out: dict[str, Any] = {
        "ok": True,
        "period": loop.period,
        "fast": fast,
        "dropped_records": rec.dropped,
        "log": str(rec.path),
        "recorder": rec.health(),
        **loop.stats.stage_percentiles(),
    }
    if snap is None:  # before the first cycle
        return {**out, **_status_before_first_cycle(loop)}
    p50, p99, p999 = snap.stats.lateness.percentiles([50, 99, 99.9])
    return {
        **out,
        "k": snap.k,
        "t": snap.t,
        "h": snap.h,
        "h_true": snap.h_true,
        "h_ref": list(snap.ref.h),
        "u_ref": snap.ref.u,
        "setpoint": snap.setpoint,
        "u": snap.u,
        "controller": snap.controller,
        "interlock": snap.interlock,
        "overruns": snap.counters.overruns,
        "skipped_ticks": snap.counters.skipped_ticks,
        "lateness_us_p50": _finite_or_none(p50),
        "lateness_us_p99": _finite_or_none(p99),
        "lateness_us_p99_9": _finite_or_none(p999),
        "lateness_us_max": _finite_or_none(snap.stats.lateness.max_us)
        if snap.stats.lateness.count
        else None,
        "spin_us": snap.spin_us,
    }


def status_text(loop: LoopView) -> str:
    """The one-line status (the status line, systemd's STATUS)."""
    snap = loop.snapshot
    if snap is None:
        return "starting"
    h = " ".join("  -   " if v is None else f"{v:.4f}" for v in snap.h)
    u = "stopped" if snap.u is None else f"{snap.u:.3f}V"
    return (
        f"t={snap.t:8.2f}s h=[{h}] ref H3={snap.ref.h[2]:.4f} u={u} "
        f"late={snap.lateness_us:5.0f}us {snap.interlock}"
    )


def _status_before_first_cycle(loop: LoopView) -> dict[str, Any]:
    """The loop's part of the status reply while no cycle has run yet."""
    return {
        "k": 0,
        "t": 0.0,
        "h": None,
        "h_true": None,
        "h_ref": list(loop.ref.h),
        "u_ref": loop.ref.u,
        "setpoint": loop.setpoint_spec,
        "u": None,
        "controller": loop.controller.name,
        "interlock": loop.interlock,
        "overruns": 0,
        "lateness_us_p50": None,
        "lateness_us_p99": None,
        "spin_us": loop.spin_us,
    }


def _finite_or_none(value: float) -> float | None:
    """JSON has no NaN: an empty statistic is null."""
    return value if value == value else None


def _fmt(value: Any, spec: str) -> str:
    return "-" if value is None or value != value else format(value, spec)


def setpoint_line(last: LoopSnapshot | None) -> str:
    """The summary's line on the set point at the end: the tank it names and that tank's
    offset (true level where the plant has one), which is what an offset-free controller
    holds; the other tanks follow the plant and may still be settling."""
    if last is None:
        return ""
    levels = last.h_true if last.h_true is not None else last.h
    if any(v is None for v in levels):
        return f"  set point {last.setpoint or last.ref.describe()}: no level at the last step"
    err = [float(v) - r for v, r in zip(levels, last.ref.h)]  # type: ignore[arg-type]  # no None
    tank = last.ref.tank
    if tank in (1, 2, 3):
        return (
            f"  set point H{tank}={last.ref.h[tank - 1]:.4f} m: offset of H{tank} at the end "
            f"{err[tank - 1]:+.5f} m (the other tanks follow the plant)"
        )
    worst = max(range(3), key=lambda i: abs(err[i]))
    return (
        f"  set point H1,H2,H3={','.join(f'{v:.4f}' for v in last.ref.h)} m: largest offset "
        f"at the end {err[worst]:+.5f} m (H{worst + 1})"
    )


#: the summary names every log file of a run up to this many, else the first and the last
NAMED_FILES = 4


def log_files(files: list[Path], opened: int) -> str:
    """The run's log files for the summary (``opened`` of them, ``files`` the recorder's list
    of them): a service that rotates for months made thousands, so past :data:`NAMED_FILES`
    only the first, the last and their number."""
    if opened > NAMED_FILES:
        return f"{files[0]} ... {files[-1]} ({opened} files)"
    return ", ".join(str(p) for p in files) or "-"


def summary(
    result: RunResult, recorder: Recorder, controller: str, last: LoopSnapshot | None = None
) -> str:
    """The end-of-run summary (text); ``last`` is the loop's last snapshot, for the set
    point's line."""
    m = result.metrics
    speed = result.plant_s / result.wall_s if result.wall_s > 0 else float("nan")
    lat, comp = result.lateness, result.compute
    rd, wr = result.read or {}, result.write or {}
    spin = "-" if result.spin_us is None else f"{result.spin_us:.0f} µs"
    lost = f" ({recorder.lost} lost to write errors)" if recorder.lost else ""
    lines = [
        f"tankd: {result.steps} steps, plant time {result.plant_s:.2f} s in "
        f"{result.wall_s:.2f} s ({speed:.1f}x real time, CPU {result.cpu_percent:.1f} % of one "
        f"core); ended: {result.reason}",
        f"  controller {controller}; ISE {_fmt(m.get('ise'), '.4e')}  "
        f"IAE {_fmt(m.get('iae'), '.4e')}  TV(u) {_fmt(m.get('tv_u'), '.4f')} V  "
        f"input changes {m.get('input_changes', '-')}  "
        f"max level {_fmt(m.get('max_level_m'), '.4f')} m  "
        f"largest final error of the three tanks {_fmt(m.get('final_offset_m'), '.5f')} m",
        setpoint_line(last),
        f"  overruns {result.overruns} ({result.skipped_ticks} ticks skipped); "
        f"lateness p50 {_fmt(lat['lateness_us_p50'], '.0f')} µs "
        f"p99 {_fmt(lat['lateness_us_p99'], '.0f')} µs "
        f"max {_fmt(lat['lateness_us_max'], '.0f')} µs; "
        f"compute p50 {_fmt(comp['compute_us_p50'], '.0f')} µs "
        f"p99 {_fmt(comp['compute_us_p99'], '.0f')} µs; spin {spin}; "
        f"dropped records {recorder.dropped}{lost}",
        f"  driver read p50 {_fmt(rd.get('read_us_p50'), '.0f')} µs "
        f"p99 {_fmt(rd.get('read_us_p99'), '.0f')} µs; "
        f"write p50 {_fmt(wr.get('write_us_p50'), '.0f')} µs "
        f"p99 {_fmt(wr.get('write_us_p99'), '.0f')} µs",
        f"  log: {log_files(recorder.files, recorder.files_opened)}",
    ]
    return "\n".join(line for line in lines if line)
