"""The report of a HIL test's run: its log read back with the project's own reader
(:mod:`daemon.logs.read`) and metrics (:func:`daemon.logs.replay.log_metrics`, the figures of
``tankd replay --json``), as arrays and figures.

The figures are numbers that know their name and their run (:class:`Figure`,
:class:`Count`), so a failed bound says the figure, the bound and where the log is, in a
plain ``assert`` (:func:`compare_lines`, pytest's ``pytest_assertrepr_compare``) or in
:meth:`Report.assert_within` and :meth:`Report.assert_between`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import numpy as np

__all__ = ["Figure", "Count", "Report", "RunFailed", "read_report", "compare_lines"]


class RunFailed(AssertionError):
    """``tankd run`` ended with an error (its exit code and the end of its stderr)."""


class Figure(float):
    """A float figure of a report that knows its name and its run, for failure messages."""

    name: str
    where: str

    def __new__(cls, value: float, name: str, where: str) -> Figure:
        self = super().__new__(cls, value)
        self.name, self.where = name, where
        return self


class Count(int):
    """A whole-number figure of a report (steps, overruns...) with its name and its run."""

    name: str
    where: str

    def __new__(cls, value: int, name: str, where: str) -> Count:
        self = super().__new__(cls, value)
        self.name, self.where = name, where
        return self


def _figures(metrics: Mapping[str, Any], where: str) -> dict[str, Any]:
    """``metrics`` with its numbers as :class:`Figure` / :class:`Count`."""
    out: dict[str, Any] = {}
    for key, value in metrics.items():
        if isinstance(value, float):
            out[key] = Figure(value, key, where)
        elif isinstance(value, int) and not isinstance(value, bool):
            out[key] = Count(value, key, where)
        else:
            out[key] = value
    return out


def _describe(fig: Any) -> str:
    return f"{fig.name} = {float(fig):.6g}" if isinstance(fig, Figure) else f"{fig.name} = {fig}"


def compare_lines(op: str, left: Any, right: Any) -> list[str] | None:
    """The failure message of ``assert left OP right`` when either side is a report figure
    (pytest's ``pytest_assertrepr_compare``): the figure, the bound and the log."""
    figs = [x for x in (left, right) if isinstance(x, (Figure, Count))]
    if not figs:
        return None
    lhs = _describe(left) if isinstance(left, (Figure, Count)) else repr(left)
    rhs = _describe(right) if isinstance(right, (Figure, Count)) else repr(right)
    lines = [f"tankd: {lhs}, not {op} {rhs}"]
    for where in dict.fromkeys(f.where for f in figs):
        lines.append(f"  run: {where}")
    return lines


@dataclass(repr=False)
class Report:
    """One run read back from its log.

    Attributes:
        log: the MCAP log (the first file when the run rotated; ``logs`` are all of them).
        metrics: the figures of ``tankd replay --json`` (numbers as :class:`Figure`).
        t: plant time of each step (s), N.
        levels: measured levels, N x 3 (m).
        true_levels: the simulated plant's true levels, N x 3, or None on hardware.
        u: the applied pump voltage, N (NaN where the pump was stopped).
        h_ref: the set point of each step, N x 3; u_cmd: the controller's command, N.
        interlock: the interlock state of each step, N strings (``ok``, ``hold``, ``fault``,
            ``overflow``): a step without a valid reading is never ``ok``.
        events: the ``/tank/event`` records (dicts with ``kind``, ``t``, ``message``...).
        config: the run's resolved configuration (the log's metadata).
        exit_code, stdout, stderr: the daemon's (stdout ends with its summary).
    """

    log: Path
    logs: list[Path]
    metrics: dict[str, Any]
    t: np.ndarray
    levels: np.ndarray
    true_levels: np.ndarray | None
    u: np.ndarray
    h_ref: np.ndarray
    u_cmd: np.ndarray
    interlock: np.ndarray
    events: list[dict[str, Any]]
    config: dict[str, Any]
    exit_code: int = 0
    stdout: str = ""
    stderr: str = ""
    where: str = field(default="")

    @property
    def ise(self) -> Figure:
        """Integral of squared errors over the run (true levels where logged), m^2 steps."""
        ise: Figure = self.metrics["ise"]  # a Figure by _figures
        return ise

    def figure(self, name: str) -> Any:
        """The figure ``name``: a :attr:`metrics` key or ``ise``; ValueError naming the
        choices for any other."""
        if name not in self.metrics:
            raise ValueError(
                f"the report has no figure {name!r}; choose one of {', '.join(self.metrics)}"
            )
        return self.metrics[name]

    def assert_within(self, name: str, bound: float) -> None:
        """Assert ``|figure| <= bound``; the failure names the figure, the bound and the log."""
        __tracebackhide__ = True  # pytest shows the test's line, not this one
        value = self.figure(name)
        if not _finite(value) or abs(float(value)) > bound:
            raise AssertionError(
                f"tankd: {name} = {_fmt(value)}, not within {bound:g} (|{name}| <= {bound:g})\n"
                f"  run: {self.where}"
            )

    def assert_between(self, name: str, lo: float, hi: float) -> None:
        """Assert ``lo <= figure <= hi``; the failure names the figure, the range and the log."""
        __tracebackhide__ = True
        value = self.figure(name)
        if not _finite(value) or not lo <= float(value) <= hi:
            raise AssertionError(
                f"tankd: {name} = {_fmt(value)}, not between {lo:g} and {hi:g}\n  run: {self.where}"
            )

    def events_of(self, kind: str) -> list[dict[str, Any]]:
        """The events of one kind (``setpoint``, ``interlock``, ``fault``, ``overrun``...)."""
        return [e for e in self.events if e.get("kind") == kind]

    def __repr__(self) -> str:
        return f"<tankd Report of {self.log}>"


def _finite(value: Any) -> bool:
    return isinstance(value, (int, float)) and math.isfinite(value)


def _fmt(value: Any) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "not available (no finite value in the log)"
    return f"{float(value):.6g}" if isinstance(value, float) else str(value)


def _run_label(metadata: Mapping[str, Any], logs: list[Path]) -> str:
    cfg = metadata.get("config") or {}
    svc, loop = cfg.get("service", {}), cfg.get("loop", {})
    what = svc.get("setpoint") or f"scenario {svc.get('scenario', '?')}"
    mode = "fast" if loop.get("fast") else "real time"
    return (
        f"{what}, controller {metadata.get('controller', '?')}, plant {svc.get('plant', '?')} "
        f"({mode}); log {logs[0]} (tankd replay {logs[0]} shows every figure)"
    )


def read_report(logs: list[Path], exit_code: int = 0, stdout: str = "", stderr: str = "") -> Report:
    """The report of one run from its log files (in order), read by :mod:`daemon.logs.read`."""
    import numpy as np

    from daemon.logs.read import Log, read_log
    from daemon.logs.replay import log_metrics, step_arrays

    parts = [read_log(p) for p in logs]
    whole = Log(
        path=parts[0].path,
        metadata=parts[0].metadata,
        steps=[s for p in parts for s in p.steps],
        events=[e for p in parts for e in p.events],
        complete=all(p.complete for p in parts),
        size=sum(p.size for p in parts),
    )
    a = step_arrays(whole)
    where = _run_label(whole.metadata, logs)
    true = a["h_true"] if len(a["t"]) and bool(np.all(np.isfinite(a["h_true"]))) else None
    return Report(
        log=logs[0],
        logs=logs,
        metrics=_figures(log_metrics(whole), where),
        t=a["t"],
        levels=a["h"],
        true_levels=true,
        u=a["u"],
        h_ref=a["h_ref"],
        u_cmd=a["u_cmd"],
        interlock=np.array([str(s["interlock"]) for s in whole.steps], dtype=str),
        events=whole.events,
        config=whole.metadata.get("config") or {},
        exit_code=exit_code,
        stdout=stdout,
        stderr=stderr,
        where=where,
    )
